"""ACT: the CVAE action-chunking transformer (Zhao et al., RSS 2023) as a pure flax.linen module.

Data flow (LeRobot-style shape comments, B batch, N cameras, K chunk, D hidden):
  CVAE encoder (training only): [CLS, qpos, actions(K)] + fixed 1D sinusoid positions, padding masked
      -> CLS output -> mean, log-variance of the style latent z (32) -> reparameterised sample.
      At inference (actions None) or with use_cvae=False, z = 0 (the prior mean).
  Observation encoder: ResNet-18 (frozen BN, shared by all cameras) -> 1x1 conv to D -> cameras side by
      side along width, 2D sine positions; tokens [latent, proprio] + image tokens, 4 post-norm layers.
  Decoder: K learned query embeddings, zero targets, cross-attention to the encoder memory.
  Action head: D -> action_dim for every chunk step.

Variables: ``'params'`` (trainable, includes the backbone convolutions) and ``'frozen_bn'`` (the
backbone's batch-norm statistics and affine terms; constant, never updated, excluded from
:func:`count_params` as buffers are in the original). Rngs: ``'dropout'`` (train=True) and ``'latent'``
(whenever the CVAE encoder runs, i.e. actions are given and use_cvae is True — also at validation, as in
the original, which samples z whenever actions are passed).

Deliberate differences from tonyzhaozh/act, all documented in docs/notes/model.md: the decoder applies all
``dec_layers`` layers (the original returned the first layer's output, tonyzhaozh/act issue 25; the default is 1 layer so
the computation is identical); no is_pad head (the original's is unused by its loss: 513 parameters); one
backbone is built and shared by all cameras (the original indexes ``backbones[0]`` for every camera).
"""

from __future__ import annotations

import contextlib
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from act_jax.backbone import (
  CONV_IMPLS,
  FROZEN_BN_COLLECTION,
  MAXPOOL_IMPLS,
  ResNet18,
  per_model_active,
  pointwise_conv,
)
from act_jax.transformer import (
  TransformerDecoder,
  TransformerEncoder,
  normal_embedding,
  sine_position_embedding_2d,
  sinusoid_table,
  torch_dense,
  torch_linear_bias,
  torch_linear_kernel,
)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONE_CHANNELS = 512
BACKBONE_STRIDE = 32
_DTYPES = {'float32': jnp.float32, 'bfloat16': jnp.bfloat16}


MATMUL_PRECISIONS = ('default', 'tensorfloat32', 'float32')


def precision_scope(config: ml_collections.ConfigDict):
  """Context manager applying config.matmul_precision to everything traced inside it."""
  p = config.matmul_precision
  return contextlib.nullcontext() if p == 'default' else jax.default_matmul_precision(p)


def default_config() -> ml_collections.ConfigDict:
  """The paper's ACT sizes (sim tasks, one 'top' camera)."""
  c = ml_collections.ConfigDict()
  c.hidden_dim = 512
  c.nheads = 8
  c.dim_feedforward = 3200
  c.enc_layers = 4
  c.dec_layers = 1  # the original's 7 effectively used 1 (see TransformerDecoder)
  c.cvae_enc_layers = 4
  c.chunk_size = 100
  c.latent_dim = 32
  c.dropout = 0.1
  c.state_dim = 14
  c.action_dim = 14
  c.camera_names = ('top',)
  c.use_cvae = True
  c.dtype = 'float32'  # compute dtype, 'float32' or 'bfloat16'; parameters are always float32
  # Arithmetic of float32 convolutions and matmuls on GPUs with tensor cores (no effect on CPU or in
  # bfloat16): 'tensorfloat32' is what the original's PyTorch does for its convolutions by default
  # (torch.backends.cudnn.allow_tf32 = True); 'float32' forces full precision; 'default' leaves XLA's.
  c.matmul_precision = 'tensorfloat32'
  # Fold each frozen batch norm into its convolution (the same function; fewer passes over the
  # activations on GPU, see BUILD_NOTES "Training speed"). Changes no parameter, so checkpoints move freely.
  c.fold_frozen_bn = False
  # The stem's 7x7 stride-2 conv as a space-to-depth 2x2 and a 4x4 conv on 12 channels, and its max
  # pool's implementation ('reduce_window' | 'strided_max' | 'separable'): see act_jax.backbone.ResNet18. The same
  # function and the same parameters either way (off / 'reduce_window' by default).
  c.stem_space_to_depth = False
  c.maxpool_impl = 'reduce_window'
  # The stem's ReLU after its max pool (bit-identical values and gradients, a quarter of the elements).
  c.stem_relu_after_pool = False
  # How the backbone's convolutions are computed ('auto' | 'xla' | 'patches', act_jax.backbone.conv2d):
  # 'auto' is im2col patches + one matmul for the small late-stage maps on the CPU backend, where XLA's
  # convolution is slow on them, and XLA's convolution for everything else. The same function and
  # parameters whichever.
  c.conv_impl = 'auto'
  c.kl_weight = 10.0
  return c


def validate_config(config: ml_collections.ConfigDict) -> None:
  """Raises ValueError for sizes the model cannot be built with."""
  for key in (
    'hidden_dim',
    'nheads',
    'dim_feedforward',
    'enc_layers',
    'dec_layers',
    'chunk_size',
    'latent_dim',
    'state_dim',
    'action_dim',
  ):
    if int(config[key]) < 1:
      raise ValueError(f'config.{key} must be a positive integer, got {config[key]!r}.')
  if config.use_cvae and int(config.cvae_enc_layers) < 1:
    raise ValueError(f'config.cvae_enc_layers must be >= 1 with use_cvae=True, got {config.cvae_enc_layers}.')
  if config.hidden_dim % config.nheads:
    raise ValueError(
      f'config.hidden_dim ({config.hidden_dim}) must be divisible by config.nheads ({config.nheads}).'
    )
  if config.hidden_dim % 2:
    raise ValueError(
      f'config.hidden_dim must be even (half per image axis in the 2D sine embedding), '
      f'got {config.hidden_dim}.'
    )
  if not 0.0 <= float(config.dropout) < 1.0:
    raise ValueError(f'config.dropout must be in [0, 1), got {config.dropout}.')
  if config.matmul_precision not in MATMUL_PRECISIONS:
    raise ValueError(
      f'config.matmul_precision must be one of {MATMUL_PRECISIONS}, got {config.matmul_precision!r}.'
    )
  if config.dtype not in _DTYPES:
    raise ValueError(f'config.dtype must be one of {sorted(_DTYPES)}, got {config.dtype!r}.')
  if config.maxpool_impl not in MAXPOOL_IMPLS:
    raise ValueError(f'config.maxpool_impl must be one of {MAXPOOL_IMPLS}, got {config.maxpool_impl!r}.')
  if config.conv_impl not in CONV_IMPLS:
    raise ValueError(f'config.conv_impl must be one of {CONV_IMPLS}, got {config.conv_impl!r}.')


class ACT(nn.Module):
  """Action Chunking Transformer. Build with ``ACT(config)`` where config is :func:`default_config`-like."""

  config: ml_collections.ConfigDict

  def __post_init__(self) -> None:
    # A frozen (hashable) copy, so the module can be a static field/argument under jax.jit (TrainState's
    # apply_fn, static_argnums); the caller's ConfigDict stays untouched and mutable.
    if not isinstance(self.config, ml_collections.FrozenConfigDict):
      object.__setattr__(self, 'config', ml_collections.FrozenConfigDict(self.config))
    super().__post_init__()

  @nn.compact
  def __call__(
    self,
    qpos: jnp.ndarray,
    images: jnp.ndarray,
    actions: jnp.ndarray | None = None,
    is_pad: jnp.ndarray | None = None,
    *,
    train: bool,
    latent_on: jnp.ndarray | None = None,
  ) -> tuple[jnp.ndarray, tuple[jnp.ndarray | None, jnp.ndarray | None]]:
    """Predicts a chunk of actions.

    Args:
      qpos: (B, state_dim) normalised joint positions.
      images: (B, N_cam, H, W, 3) float in [0, 1] (uint8 0..255 is also accepted and divided by 255);
        N_cam == len(config.camera_names), all cameras of one size, H and W multiples of 32 ideally.
      actions: (B, chunk_size, action_dim) normalised target chunk, or None at inference.
      is_pad: (B, chunk_size) bool, True where the chunk runs past the episode end (masked in the CVAE
        encoder); None means nothing is padded.
      train: enables dropout (rng 'dropout').
      latent_on: optional () bool, possibly traced: False computes what use_cvae=False computes (z = 0)
        inside a use_cvae=True graph, with mu = logvar = 0 (so the KL term is exactly 0 and gives no
        gradient). Lets models with and without the CVAE train in one vmapped program
        (act_jax.multi_model); None = on.
    Returns:
      a_hat (B, chunk_size, action_dim) float32 and (mu, logvar) each (B, latent_dim) float32, or
      (None, None) when the CVAE encoder did not run.
    """
    cfg = self.config
    validate_config(cfg)
    dtype = _DTYPES[cfg.dtype]
    d, k_len, n_cam = int(cfg.hidden_dim), int(cfg.chunk_size), len(tuple(cfg.camera_names))
    self._check_inputs(qpos, images, actions, is_pad)
    bsz = qpos.shape[0]
    qpos = qpos.astype(jnp.float32)

    # ---- CVAE encoder: style latent z from the action chunk ----
    mu = logvar = None
    if cfg.use_cvae and actions is not None:
      if not self.has_rng('latent'):
        raise ValueError(
          "ACT: sampling the style latent needs an rng: pass rngs={'latent': key} "
          "(and 'dropout' when train=True) to apply()."
        )
      action_embed = torch_dense(d, cfg.action_dim, name='cvae_action_proj', dtype=dtype)(
        actions.astype(jnp.float32)
      )  # (B, K, D)
      qpos_embed = torch_dense(d, cfg.state_dim, name='cvae_qpos_proj', dtype=dtype)(qpos)[
        :, None
      ]  # (B, 1, D)
      cls = self.param('cvae_cls_embed', normal_embedding, (1, d), jnp.float32)
      cls = jnp.broadcast_to(cls.astype(dtype)[None], (bsz, 1, d))  # (B, 1, D)
      cvae_in = jnp.concatenate([cls, qpos_embed, action_embed], axis=1)  # (B, K+2, D)
      pad = jnp.zeros((bsz, k_len), bool) if is_pad is None else is_pad.astype(bool)
      cvae_mask = jnp.concatenate([jnp.zeros((bsz, 2), bool), pad], axis=1)  # (B, K+2); CLS, qpos kept
      cvae_pos = jnp.asarray(sinusoid_table(k_len + 2, d), dtype)[None]  # (1, K+2, D) fixed
      cvae_out = TransformerEncoder(
        cfg.cvae_enc_layers,
        d,
        cfg.nheads,
        cfg.dim_feedforward,
        cfg.dropout,
        xavier=False,
        dtype=dtype,
        name='cvae_encoder',
      )(cvae_in, cvae_pos, cvae_mask, train=train)  # (B, K+2, D)
      latent_info = torch_dense(2 * cfg.latent_dim, d, name='cvae_latent_proj', dtype=jnp.float32)(
        cvae_out[:, 0].astype(jnp.float32)
      )  # (B, 2*latent)
      mu, logvar = latent_info[:, : cfg.latent_dim], latent_info[:, cfg.latent_dim :]
      eps = jax.random.normal(self.make_rng('latent'), mu.shape, jnp.float32)
      z = mu + jnp.exp(0.5 * logvar) * eps  # (B, latent)
      if latent_on is not None:
        z = jnp.where(latent_on, z, 0.0)
        mu, logvar = jnp.where(latent_on, mu, 0.0), jnp.where(latent_on, logvar, 0.0)
    else:
      z = jnp.zeros((bsz, cfg.latent_dim), jnp.float32)  # prior mean
    latent_token = torch_dense(d, cfg.latent_dim, name='latent_out_proj', dtype=dtype)(z)  # (B, D)
    proprio_token = torch_dense(d, cfg.state_dim, name='qpos_proj', dtype=dtype)(qpos)  # (B, D)

    # ---- transformer input: [latent, proprio] + image tokens ----
    extra_pos = self.param('additional_pos_embed', normal_embedding, (2, d), jnp.float32)  # latent, proprio
    src = jnp.concatenate([latent_token[:, None], proprio_token[:, None]], axis=1)  # (B, 2, D)
    pos = extra_pos  # (2, D)
    if n_cam:
      img_tokens, img_pos = self._image_tokens(images, bsz, n_cam, d, dtype)  # (B, h*N*w, D), (h*N*w, D)
      src = jnp.concatenate([src, img_tokens.astype(dtype)], axis=1)
      pos = jnp.concatenate([pos, jnp.asarray(img_pos)], axis=0)
    # With no camera (camera_names=()) the memory is the two state tokens alone: a state-only ACT, as
    # LeRobot's ACT allows, used by the object-state diagnostic (config.data.object_state).
    pos = pos.astype(dtype)[None]  # (1, 2+hNw, D)
    memory = TransformerEncoder(
      cfg.enc_layers,
      d,
      cfg.nheads,
      cfg.dim_feedforward,
      cfg.dropout,
      xavier=True,
      dtype=dtype,
      name='encoder',
    )(src, pos, None, train=train)
    query_embed = self.param('query_embed', normal_embedding, (k_len, d), jnp.float32)  # (K, D)
    query_pos = query_embed.astype(dtype)[None]  # (1, K, D)
    tgt = jnp.zeros((bsz, k_len, d), dtype)  # (B, K, D)
    hs = TransformerDecoder(
      cfg.dec_layers, d, cfg.nheads, cfg.dim_feedforward, cfg.dropout, dtype=dtype, name='decoder'
    )(tgt, memory, pos, query_pos, train=train)  # (B, K, D)
    a_hat = torch_dense(cfg.action_dim, d, name='action_head', dtype=dtype)(hs)  # (B, K, action_dim)
    return a_hat.astype(jnp.float32), (mu, logvar)

  def _image_tokens(
    self, images: jnp.ndarray, bsz: int, n_cam: int, d: int, dtype: Any
  ) -> tuple[jnp.ndarray, np.ndarray]:
    """Shared backbone over every camera, cameras side by side along width, with 2D sine positions."""
    cfg = self.config
    _, _, height, width, _ = images.shape
    x = images.astype(jnp.float32)
    if images.dtype == jnp.uint8:
      x = x / 255.0
    x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
    x = x.reshape((bsz * n_cam, height, width, 3))  # (B*N, H, W, 3)
    feat = ResNet18(
      dtype=dtype,
      fold_bn=bool(cfg.fold_frozen_bn),
      stem_space_to_depth=bool(cfg.stem_space_to_depth),
      maxpool_impl=cfg.maxpool_impl,
      stem_relu_after_pool=bool(cfg.stem_relu_after_pool),
      conv_impl=cfg.conv_impl,
      name='backbone',
    )(x)  # (B*N, h, w, 512)
    feat = nn.Conv(
      d,
      (1, 1),
      kernel_init=torch_linear_kernel,
      bias_init=torch_linear_bias(BACKBONE_CHANNELS),
      dtype=dtype,
      param_dtype=jnp.float32,
      conv_general_dilated=pointwise_conv if per_model_active() else None,
      name='input_proj',
    )(feat)  # (B*N, h, w, D)
    fh, fw = feat.shape[1], feat.shape[2]
    feat = feat.reshape((bsz, n_cam, fh, fw, d)).transpose(0, 2, 1, 3, 4)  # (B, h, N, w, D)
    img_tokens = feat.reshape((bsz, fh * n_cam * fw, d))  # (B, h*N*w, D), row-major over (h, N*w)
    img_pos = sine_position_embedding_2d(fh, fw, d // 2)  # (h, w, D), per camera as in the original
    img_pos = np.tile(img_pos, (1, n_cam, 1)).reshape((fh * n_cam * fw, d))  # (h*N*w, D)
    return img_tokens, img_pos

  def _check_inputs(self, qpos: Any, images: Any, actions: Any, is_pad: Any) -> None:
    cfg = self.config
    n_cam = len(tuple(cfg.camera_names))
    if qpos.ndim != 2 or qpos.shape[1] != cfg.state_dim:
      raise ValueError(f'ACT: qpos must be (B, {cfg.state_dim}), got {qpos.shape}.')
    bsz = qpos.shape[0]
    if images.ndim != 5 or images.shape[0] != bsz or images.shape[1] != n_cam or images.shape[-1] != 3:
      raise ValueError(
        f'ACT: images must be (B={bsz}, N_cam={n_cam}, H, W, 3) NHWC for cameras '
        f'{tuple(cfg.camera_names)}, got {images.shape}.'
      )
    if n_cam and (images.shape[2] < BACKBONE_STRIDE or images.shape[3] < BACKBONE_STRIDE):
      raise ValueError(
        f'ACT: images must be at least {BACKBONE_STRIDE}x{BACKBONE_STRIDE}, got '
        f'{images.shape[2]}x{images.shape[3]}.'
      )
    if actions is not None and actions.shape != (bsz, cfg.chunk_size, cfg.action_dim):
      raise ValueError(
        f'ACT: actions must be (B={bsz}, chunk_size={cfg.chunk_size}, {cfg.action_dim}), '
        f'got {actions.shape}; pad or cut the target chunk to chunk_size.'
      )
    if is_pad is not None and is_pad.shape != (bsz, cfg.chunk_size):
      raise ValueError(f'ACT: is_pad must be (B={bsz}, chunk_size={cfg.chunk_size}), got {is_pad.shape}.')


def init_params(
  config: ml_collections.ConfigDict, rng: jax.Array, image_shape: tuple[int, int] = (480, 640)
) -> dict[str, Any]:
  """Initialises every variable of ACT(config) (CVAE encoder included) for images of ``image_shape``.

  Returns {'params': ..., 'frozen_bn': ...}; pass the whole dict (with updated 'params') to apply().
  The values do not depend on ``image_shape`` (no parameter does); it only sets the dummy input size.
  """
  validate_config(config)
  h, w = image_shape
  n_cam = len(tuple(config.camera_names))
  model = ACT(config)
  p_rng, d_rng, l_rng = jax.random.split(rng, 3)
  qpos = jnp.zeros((1, config.state_dim), jnp.float32)
  images = jnp.zeros((1, n_cam, h, w, 3), jnp.float32)
  actions = jnp.zeros((1, config.chunk_size, config.action_dim), jnp.float32)
  is_pad = jnp.zeros((1, config.chunk_size), bool)
  variables = model.init(
    {'params': p_rng, 'dropout': d_rng, 'latent': l_rng}, qpos, images, actions, is_pad, train=False
  )
  return dict(variables)


def count_params(params: Any) -> int:
  """Number of scalars in a parameter tree (pass variables['params'] for the trainable count)."""
  return int(sum(np.prod(x.shape, dtype=np.int64) for x in jax.tree_util.tree_leaves(params)))


__all__ = [
  'ACT',
  'default_config',
  'validate_config',
  'init_params',
  'count_params',
  'FROZEN_BN_COLLECTION',
  'IMAGENET_MEAN',
  'IMAGENET_STD',
]
