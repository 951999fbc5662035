"""ResNet-18 image backbone with frozen batch norm (torchvision layout, NHWC).

ACT uses torchvision's ResNet-18 (ImageNet weights in the original) with every batch norm replaced by a
frozen one, and keeps only the last stage (stride 32: a 480x640 image becomes 15x20x512). Here the
convolution kernels live in the ``'params'`` collection (trainable, as in the original, whose per-layer
freezing loop is commented out) and the four batch-norm vectors live in the separate, never-updated
``'frozen_bn'`` collection (buffers in the original, so not counted and not trained).

Module names mirror torchvision's state-dict keys so that :mod:`act_jax.convert` is a pure renaming:
``conv1``, ``bn1``, ``layer{1..4}_{0,1}`` each with ``conv1``, ``bn1``, ``conv2``, ``bn2`` and, where the
block changes stride or width, ``downsample_conv`` / ``downsample_bn``.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
from typing import Any, Callable, Iterator

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import custom_batching

# torchvision FrozenBatchNorm2d / DETR's copy use this epsilon.
FROZEN_BN_EPS = 1e-5
FROZEN_BN_COLLECTION = 'frozen_bn'
# Naming this (empty) collection mutable as well is what switches a pass to calibration: a plain
# apply(..., mutable=['frozen_bn']) leaves the statistics as they are.
CALIBRATE_COLLECTION = 'calibrate_frozen_bn'

# (width, stride of the first block) for layer1..layer4; two BasicBlocks per stage in ResNet-18.
RESNET18_STAGES = ((64, 1), (128, 2), (256, 2), (512, 2))
BLOCKS_PER_STAGE = 2
# ResNet18.maxpool_impl choices (see max_pool_3x3_s2)
MAXPOOL_IMPLS = ('reduce_window', 'strided_max', 'separable')
# ResNet18.conv_impl choices (see conv2d): XLA's convolution, im2col patches and one matmul, or 'auto'
# (patches on the CPU backend for output maps of at most PATCHES_MAX_POSITIONS positions, where XLA's
# CPU convolution is slowest; XLA's convolution everywhere else).
CONV_IMPLS = ('auto', 'xla', 'patches')
# XLA's CPU convolution is slowest on the tiniest maps (3x3 512->512, fwd+bwd: 2x2 45x, 2x3 55x, 3x4 2.6x
# slower than patches); larger maps gain less, and each im2col adds compile time. At 64x80 this is layer4.
PATCHES_MAX_POSITIONS = 12

# torchvision's init for ResNet convolutions: kaiming_normal_(mode='fan_out', nonlinearity='relu').
_conv_init = nn.initializers.variance_scaling(2.0, 'fan_out', 'normal')


class FrozenBatchNorm(nn.Module):
  """Batch norm with fixed statistics and affine terms: y = (x - mean) / sqrt(var + eps) * scale + bias.

  All four vectors are variables of the ``'frozen_bn'`` collection, initialised to the identity
  (mean 0, var 1, scale 1, bias 0) and only ever replaced by :mod:`act_jax.convert` (pretrained
  statistics) or by :func:`calibrate_frozen_bn` (statistics of training images, for random init).
  """

  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jnp.ndarray | None, channels: int | None = None) -> Any:
    """Normalises ``x``; with ``x=None`` returns the float32 (multiplier, shift) of ``channels``
    channels instead, for folding into the preceding convolution (:class:`ResNet18` ``fold_bn``)."""
    c = x.shape[-1] if x is not None else channels
    col = FROZEN_BN_COLLECTION
    scale = self.variable(col, 'scale', lambda: jnp.ones((c,), jnp.float32)).value
    bias = self.variable(col, 'bias', lambda: jnp.zeros((c,), jnp.float32)).value
    mean_v = self.variable(col, 'mean', lambda: jnp.zeros((c,), jnp.float32))
    var_v = self.variable(col, 'var', lambda: jnp.ones((c,), jnp.float32))
    if x is not None and self.is_mutable_collection(CALIBRATE_COLLECTION) and not self.is_initializing():
      # Calibration pass (see calibrate_frozen_bn): store this
      # batch's per-channel statistics and normalise with them, like one train-mode BN pass, so
      # every later layer is calibrated on already-normalised inputs.
      xf = x.astype(jnp.float32)
      axes = tuple(range(x.ndim - 1))
      mean_v.value = jnp.mean(xf, axis=axes)
      var_v.value = jnp.var(xf, axis=axes)
    mean, var = mean_v.value, var_v.value
    # Fold into one multiply-add, computed in float32 then cast to the compute dtype.
    mult = scale * jnp.reciprocal(jnp.sqrt(var + FROZEN_BN_EPS))
    add = bias - mean * mult
    if x is None:
      return mult, add
    return x * mult.astype(self.dtype) + add.astype(self.dtype)


class _ConvKernel(nn.Module):
  """Just the 'kernel' parameter of an ``nn.Conv`` of the same name (same path, shape and init), so that
  a folded pass keeps the unfolded pass's variables."""

  shape: tuple[int, ...]

  @nn.compact
  def __call__(self) -> jnp.ndarray:
    return self.param('kernel', _conv_init, self.shape, jnp.float32)


def resolve_conv_impl(impl: str, out_positions: int) -> str:
  """'xla' or 'patches' for a convolution whose output map has ``out_positions`` = Ho * Wo positions.

  'auto' is 'patches' on the CPU backend for maps of at most :data:`PATCHES_MAX_POSITIONS` positions
  (ResNet-18's last stage at small image sizes, where XLA's CPU convolution is slowest) and 'xla'
  otherwise.
  """
  if impl not in CONV_IMPLS:
    raise ValueError(f'conv_impl must be one of {CONV_IMPLS}, got {impl!r}.')
  if impl == 'auto':
    small = out_positions <= PATCHES_MAX_POSITIONS
    return 'patches' if small and jax.default_backend() == 'cpu' else 'xla'
  return impl


# Set while a function is traced inside per_model_convolutions().
_PER_MODEL = contextvars.ContextVar('act_jax_per_model_convolutions', default=False)


@contextlib.contextmanager
def per_model_convolutions() -> Iterator[None]:
  """While a function is traced in this context, the backbone's XLA convolutions are :func:`looped_conv`
  and ACT's 1x1 input projection :func:`pointwise_conv`: a vmap over models (act_jax.multi_model,
  multi_impl='conv_loop') then keeps every model's convolution a plain one instead of one grouped
  convolution. The same values either way."""
  token = _PER_MODEL.set(True)
  try:
    yield
  finally:
    _PER_MODEL.reset(token)


def per_model_active() -> bool:
  """Whether the code being traced runs inside :func:`per_model_convolutions`."""
  return _PER_MODEL.get()


def _xla_conv(x: jnp.ndarray, w: jnp.ndarray, stride: int, pad: int) -> jnp.ndarray:
  return jax.lax.conv_general_dilated(
    x, w, (stride, stride), ((pad, pad), (pad, pad)), dimension_numbers=('NHWC', 'HWIO', 'NHWC')
  )


def _per_model(fn: Callable) -> Callable:
  """FN as a custom_vmap function whose batching rule calls FN once per index of the vmapped axis
  (a Python loop: N independent convolutions XLA schedules as it likes) and stacks the results."""
  batched_fn = custom_batching.custom_vmap(fn)

  @batched_fn.def_vmap
  def _rule(axis_size, in_batched, *args):
    outs = [fn(*(a[i] if b else a for a, b in zip(args, in_batched))) for i in range(axis_size)]
    out = jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
    return out, jax.tree.map(lambda _: True, out)

  return batched_fn


@functools.lru_cache(maxsize=None)
def _looped_conv_fn(stride: int, pad: int) -> Callable:
  """looped_conv for one (stride, pad): a custom_vjp whose forward and backward (the convolution and
  its two transposes, from jax.vjp of XLA's convolution) are each :func:`_per_model` functions, so
  vmap(grad(...)) never builds a grouped convolution."""
  conv = functools.partial(_xla_conv, stride=stride, pad=pad)
  forward = _per_model(conv)
  backward = _per_model(lambda x, w, g: jax.vjp(conv, x, w)[1](g))

  @jax.custom_vjp
  def f(x, w):
    return forward(x, w)

  def f_fwd(x, w):
    return forward(x, w), (x, w)

  def f_bwd(res, g):
    x, w = res
    return backward(x, w, g)

  f.defvjp(f_fwd, f_bwd)
  return f


def looped_conv(x: jnp.ndarray, w: jnp.ndarray, stride: int, pad: int) -> jnp.ndarray:
  """XLA's NHWC x HWIO convolution (as :func:`conv2d` with impl='xla'), which under ``jax.vmap`` runs
  one convolution per index of the vmapped axis, forward and backward, instead of the grouped
  convolution vmap makes of a batched kernel (slow on GPUs). Reverse-mode differentiable (custom_vjp);
  not forward-mode."""
  return _looped_conv_fn(int(stride), int(pad))(x, w)


def pointwise_conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                   dimension_numbers=None, feature_group_count=1, precision=None, **_):  # fmt: skip
  """A drop-in ``conv_general_dilated`` for ``nn.Conv`` with a 1x1 kernel, stride 1, NHWC x HWIO: one
  matmul over the channels (the same sum), which a vmap over models batches as a batched matmul
  instead of a grouped convolution (ACT's input projection inside :func:`per_model_convolutions`)."""
  del padding, lhs_dilation, rhs_dilation, dimension_numbers  # a 1x1, stride-1 kernel reads no neighbours
  if rhs.shape[:2] != (1, 1) or tuple(window_strides) != (1, 1) or feature_group_count != 1:
    raise ValueError(f'pointwise_conv takes 1x1 stride-1 kernels, got {rhs.shape} stride {window_strides}.')
  return jnp.einsum('...c,co->...o', lhs, rhs[0, 0], precision=precision)


def conv2d(x: jnp.ndarray, w: jnp.ndarray, stride: int, pad: int, impl: str = 'xla') -> jnp.ndarray:
  """NHWC x HWIO convolution with symmetric zero padding ``pad``: (N, H, W, C) -> (N, Ho, Wo, O).

  impl='xla' is ``lax.conv_general_dilated``. impl='patches' computes the same sum as an im2col: the
  k*k strided shifts of the padded input side by side in the channels, (N, Ho, Wo, k*k*C), times the
  kernel reshaped to (k*k*C, O), one matmul. XLA's CPU convolution runs ResNet-18's small late-stage
  maps far below the machine's matmul speed (a 3x3 512->512 conv on 2x3 maps: ~1 GFLOP/s, forward
  and backward); the matmul does not. On larger maps the gain shrinks or turns into a loss (XLA's
  forward alone is faster on 4x4 and 8x10 maps) and every im2col costs compile time, hence 'auto' (see
  :func:`resolve_conv_impl`; ``python -m experiments.bench conv``, BUILD_NOTES "CPU convolutions").

  Traced inside :func:`per_model_convolutions`, XLA's convolution is :func:`looped_conv`: the same
  values, but one plain convolution per model under a vmap over models instead of a grouped one.
  """
  n, h, wd, c = x.shape
  k, o = w.shape[0], w.shape[-1]
  ho, wo = (h + 2 * pad - k) // stride + 1, (wd + 2 * pad - k) // stride + 1
  if resolve_conv_impl(impl, ho * wo) == 'xla':
    return looped_conv(x, w, stride, pad) if _PER_MODEL.get() else _xla_conv(x, w, stride, pad)
  xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0))) if pad else x
  # tap (i, j) reads xp[stride*r + i, stride*s + j] for output (r, s); taps in the kernel's (i, j, C) order
  cols = [
    xp[:, i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :]
    for i in range(k)
    for j in range(k)
  ]
  cols = cols[0] if len(cols) == 1 else jnp.concatenate(cols, axis=-1)  # (N, Ho, Wo, k*k*C)
  return jnp.einsum('nhwq,qo->nhwo', cols, w.reshape(k * k * c, o))


def _conv_bn(
  x: jnp.ndarray,
  features: int,
  kernel: int,
  stride: int,
  conv_name: str,
  bn_name: str,
  dtype: Any,
  fold: bool,
  calibrating: bool,
  space_to_depth: bool = False,
  conv_impl: str = 'xla',
) -> jnp.ndarray:
  """Convolution then frozen batch norm, inside a compact ``__call__`` (variables named as in torchvision).

  fold=True scales the kernel's output channels by the BN multiplier and adds the BN shift as a bias:
  the same function in exact arithmetic, but one convolution + bias for XLA/cuDNN instead of a
  convolution and a separate multiply-add pass over the activations, forward and backward.
  Calibration passes (which need the convolution's raw statistics) never fold.
  space_to_depth=True (stride 2 only) computes the same convolution as :func:`_s2d_conv`. The kernel
  variable is the same on every path (the path and shape an ``nn.Conv`` would give), and the plain
  path is the convolution ``nn.Conv(use_bias=False, dtype=dtype)`` computes, so checkpoints and
  torchvision state dicts load the same way whichever switches are on. conv_impl picks how each
  convolution is computed (:func:`conv2d`), again the same function and variables.
  """
  w = _ConvKernel((kernel, kernel, x.shape[-1], features), name=conv_name)()  # (k, k, C_in, C_out) float32
  bn = FrozenBatchNorm(dtype, name=bn_name)
  pad = kernel // 2

  def conv(w_eff: jnp.ndarray) -> jnp.ndarray:
    if space_to_depth:
      return _s2d_conv(x.astype(dtype), w_eff.astype(dtype), stride, pad, conv_impl)
    return conv2d(x.astype(dtype), w_eff.astype(dtype), stride, pad, conv_impl)

  if not fold or calibrating:
    return bn(conv(w))
  mult, add = bn(None, channels=features)  # (C_out,) each
  return conv(w * mult) + add.astype(dtype)


def _s2d_conv(x: jnp.ndarray, w: jnp.ndarray, stride: int, pad: int, conv_impl: str = 'xla') -> jnp.ndarray:
  """A stride-2 convolution with symmetric zero padding ``pad``, computed as a space-to-depth 2x2 of
  the padded input followed by a stride-1 VALID convolution (the same function).

  With the k x k kernel zero-padded to an even size 2t (t = ceil(k/2)), output row i is
  sum_{u<2t} xpad[2i+u] w[u]; writing u = 2a+b (a < t, b < 2) makes it sum_a s[i+a, b] w[2a+b], a t-tap
  stride-1 convolution over s = xpad reshaped to (H/2, 2, ...), with the b's moved into the channels;
  likewise for columns. For a 3-channel stem this trades a 7x7 conv on 3 channels (poor for tensor
  cores) for a 4x4 conv on 12. Works for any H, W: the bottom/right padding is whatever makes the
  padded size even and long enough (the extra rows/columns are zeros met only by zero kernel taps
  or by no output), so odd sizes need no fallback.
  """
  if stride != 2:
    raise ValueError(f'_s2d_conv is a stride-2 convolution, got stride {stride}.')
  n, h, wd, c = x.shape
  k = w.shape[0]
  t = (k + 1) // 2
  ho, wo = (h + 2 * pad - k) // 2 + 1, (wd + 2 * pad - k) // 2 + 1
  hp, wp = 2 * (ho + t - 1), 2 * (wo + t - 1)  # padded sizes the t-tap stride-1 conv needs
  # Lower-right padding is at least `pad` whenever the original conv reads there; cropping instead
  # of padding is never needed for the stem's sizes, but handle it for generality.
  xp = jnp.pad(x, ((0, 0), (pad, max(hp - h - pad, 0)), (pad, max(wp - wd - pad, 0)), (0, 0)))[:, :hp, :wp]
  s = xp.reshape(n, hp // 2, 2, wp // 2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, hp // 2, wp // 2, 4 * c)
  w2 = jnp.pad(w, ((0, 2 * t - k), (0, 2 * t - k), (0, 0), (0, 0)))  # (2t, 2t, C, O)
  o = w.shape[-1]
  # (2a+b_h, 2a'+b_w, C, O) -> (a, a', (b_h, b_w, C), O): the same channel order as s above
  w2 = w2.reshape(t, 2, t, 2, c, o).transpose(0, 2, 1, 3, 4, 5).reshape(t, t, 4 * c, o)
  return conv2d(s, w2, 1, 0, conv_impl)  # stride-1 VALID


def max_pool_3x3_s2(x: jnp.ndarray, impl: str = 'reduce_window') -> jnp.ndarray:
  """The stem's 3x3, stride-2, pad-1 max pool (NHWC), as ``nn.max_pool`` ('reduce_window') or as
  ``jnp.maximum`` over the 9 strided slices of the -inf padded input ('strided_max'), or as a 3-tap
  stride-2 max over rows followed by one over columns ('separable': a max over a box is a max of
  maxes, so 3 + 3 slices instead of 9, the second three on an input of half the rows).

  Both give exactly the same values. Their gradients differ only where a window's maximum is tied:
  reduce_window's select-and-scatter sends the whole gradient to one of the tied entries, jnp.maximum
  splits it between them (both are valid subgradients, with the same sum). In the stem the pool follows
  a ReLU, so ties at 0 get zero gradient through the ReLU either way; ties between equal positive
  values (more likely in bfloat16) are split. 'strided_max' differentiates to elementwise selects,
  which XLA fuses, instead of a select-and-scatter kernel; 'separable' likewise, with 6 selects on
  smaller arrays (ties split the same way, per stage).
  """
  if impl == 'reduce_window':
    return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
  if impl not in MAXPOOL_IMPLS:
    raise ValueError(f"maxpool_impl must be one of {MAXPOOL_IMPLS}, got {impl!r}.")
  n, h, w, c = x.shape
  ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
  xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
  if impl == 'separable':

    def taps(a, axis, size_out):  # max over 3 taps at stride 2 along one axis
      out = None
      for d in range(3):
        sl = jax.lax.slice_in_dim(a, d, d + 2 * (size_out - 1) + 1, stride=2, axis=axis)
        out = sl if out is None else jnp.maximum(out, sl)
      return out

    return taps(taps(xp, 1, ho), 2, wo)  # (N, H+2, W+2, C) -> (N, Ho, W+2, C) -> (N, Ho, Wo, C)
  out = None
  for dy in range(3):
    for dx in range(3):
      sl = jax.lax.slice(
        xp, (0, dy, dx, 0), (n, dy + 2 * (ho - 1) + 1, dx + 2 * (wo - 1) + 1, c), (1, 2, 2, 1)
      )
      out = sl if out is None else jnp.maximum(out, sl)
  return out


class BasicBlock(nn.Module):
  """torchvision BasicBlock: 3x3 conv (stride) - BN - ReLU - 3x3 conv - BN, + shortcut, ReLU."""

  features: int
  stride: int = 1
  dtype: Any = jnp.float32
  fold_bn: bool = False
  conv_impl: str = 'auto'

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    cb = lambda v, k, s, conv, bn: _conv_bn(
      v,
      self.features,
      k,
      s,
      conv,
      bn,
      self.dtype,
      self.fold_bn,
      self.is_mutable_collection(CALIBRATE_COLLECTION),
      conv_impl=self.conv_impl,
    )
    shortcut = x
    y = nn.relu(cb(x, 3, self.stride, 'conv1', 'bn1'))
    y = cb(y, 3, 1, 'conv2', 'bn2')
    if self.stride != 1 or x.shape[-1] != self.features:
      shortcut = cb(x, 1, self.stride, 'downsample_conv', 'downsample_bn')
    return nn.relu(y + shortcut)


class ResNet18(nn.Module):
  """ResNet-18 trunk without avgpool/fc. Input (N, H, W, 3) already ImageNet-normalised.

  Attributes:
    stages: how many residual stages to build (4 = the full network, stride 32, 512 channels). Fewer
      stages exist only so a partial torchvision state dict (the test fixture) can be checked.
    dtype: compute dtype; parameters and frozen statistics stay float32.
    fold_bn: fold each frozen BN into its convolution (same variables, same function; fewer passes
      over the activations on GPU). Off by default.
    stem_space_to_depth: compute the 7x7 stride-2 stem conv as a space-to-depth 2x2 and a 4x4 conv
      on 12 channels (:func:`_s2d_conv`; same kernel variable, same function, any H and W). Off by
      default. Composes with fold_bn and with calibration passes.
    maxpool_impl: the stem max pool's implementation, see :func:`max_pool_3x3_s2` (same values).
    stem_relu_after_pool: apply the stem's ReLU after its max pool instead of before. ReLU and max
      commute exactly (both are monotone selections, no rounding), so values and gradients are
      bit-identical; the ReLU and its backward select then run on a quarter of the elements. Off by
      default.
    conv_impl: how every convolution is computed, one of :data:`CONV_IMPLS` (see :func:`conv2d`); the
      same function and parameters whichever. 'auto' (the default) is im2col patches and a matmul for
      the small maps on the CPU backend and XLA's convolution for everything else.
  """

  stages: int = 4
  dtype: Any = jnp.float32
  fold_bn: bool = False
  stem_space_to_depth: bool = False
  maxpool_impl: str = 'reduce_window'
  stem_relu_after_pool: bool = False
  conv_impl: str = 'auto'

  @nn.compact
  def __call__(self, x: jnp.ndarray, *, return_stages: bool = False) -> Any:
    """Returns the last stage's features (N, H/32, W/32, 512) for the full network, or with
    ``return_stages`` a dict {'stem', 'layer1', ...} of every stage output (for tests)."""
    if not 1 <= self.stages <= 4:
      raise ValueError(f'ResNet18.stages must be in 1..4, got {self.stages}.')
    if x.ndim != 4 or x.shape[-1] != 3:
      raise ValueError(f'ResNet18 expects NHWC images with 3 channels, got shape {x.shape}.')
    outs = {}
    x = x.astype(self.dtype)
    x = _conv_bn(
      x,
      64,
      7,
      2,
      'conv1',
      'bn1',
      self.dtype,
      self.fold_bn,
      self.is_mutable_collection(CALIBRATE_COLLECTION),
      self.stem_space_to_depth,
      self.conv_impl,
    )  # (N, H/2, W/2, 64)
    if self.stem_relu_after_pool:
      x = nn.relu(max_pool_3x3_s2(x, self.maxpool_impl))  # (N, H/4, W/4, 64)
    else:
      x = max_pool_3x3_s2(nn.relu(x), self.maxpool_impl)
    outs['stem'] = x
    for s, (width, stride) in enumerate(RESNET18_STAGES[: self.stages], start=1):
      for b in range(BLOCKS_PER_STAGE):
        x = BasicBlock(
          width, stride if b == 0 else 1, self.dtype, self.fold_bn, self.conv_impl, name=f'layer{s}_{b}'
        )(x)
      outs[f'layer{s}'] = x
    return outs if return_stages else x


def calibrate_frozen_bn(apply_fn: Any, variables: dict, *args: Any, **kwargs: Any) -> dict:
  """Variables whose frozen batch-norm mean/var are the statistics of one forward pass.

  For a randomly initialised backbone the identity statistics leave ResNet-18 un-normalised (each
  stage's scale is whatever the random kernels and the residual sums give); one pass over a batch
  of training images, in which each batch norm normalises with and stores its batch's statistics,
  gives frozen statistics that play the part ImageNet's play in the original.
  ``apply_fn(variables, *args, **kwargs)`` is the model's apply (e.g. ACT's, with train=False);
  scale and bias stay as they are. Returns a new variables dict; ``variables`` is not changed.
  """
  _, updates = apply_fn(variables, *args, mutable=[FROZEN_BN_COLLECTION, CALIBRATE_COLLECTION], **kwargs)
  if FROZEN_BN_COLLECTION not in updates:
    raise ValueError('calibrate_frozen_bn: the model has no frozen batch norms to calibrate.')
  return {**variables, FROZEN_BN_COLLECTION: updates[FROZEN_BN_COLLECTION]}
