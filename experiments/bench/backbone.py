"""ResNet-18 training throughput, ours against torchvision's on the same device: the MFU ceiling.

  python -m experiments.bench backbone [--batches=8,64,128] [--dtypes=float32,bfloat16]
      [--height=480 --width=640] [--steps=10] [--torch=auto|off|only]

Times one forward + backward pass (gradients of every convolution kernel, input not differentiated,
frozen batch norm) of the ACT backbone, `act_jax.backbone.ResNet18`, jitted, and of torchvision's
`resnet18(norm_layer=FrozenBatchNorm2d)` trunk (avgpool and fc removed, as ACT does) in PyTorch on the
same device, inputs and dtype: eager PyTorch, channels-last, `cudnn.benchmark`, bf16 by autocast,
float32 with TF32 allowed (PyTorch's default for convolutions, and our `matmul_precision`). Both rows
get the same FLOP count, the convolution FLOPs of our pass's jaxpr, so their MFU columns compare
directly and the ratio column is ours / torchvision's step time. The backbone is most of the paper
model's FLOPs at 480x640, so what cuDNN reaches here through either framework bounds the model FLOP
utilisation `bench train` can report. PyTorch is optional (not a dependency): without it the
torchvision rows are skipped and said so.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
from absl import flags

from act_jax.backbone import ResNet18
from experiments.lib import cli
from experiments.bench.common import (
  FP32_PRECISION,
  init_backbone,
  is_out_of_memory,
  jaxpr_flops,
  peak_flops,
  time_back_to_back,
)

TORCH_MODES = ('auto', 'off', 'only')


def jax_backbone_pass(
  batch: int, height: int, width: int, dtype: str, fold_bn: bool = False, fast_stem: bool = False
):
  """(jitted fn, args, FLOPs) of ResNet18's forward + backward w.r.t. its kernels; ``fast_stem`` computes
  the stem with the space-to-depth conv and the separable pool, the fastest pool on an H100 (the same
  function; FLOPs are still the 7x7 stem's)."""

  compute = jnp.bfloat16 if dtype == 'bfloat16' else jnp.float32
  plain = ResNet18(dtype=compute, fold_bn=fold_bn)
  net = (
    ResNet18(dtype=compute, fold_bn=fold_bn, stem_space_to_depth=True, maxpool_impl='separable')
    if fast_stem
    else plain
  )
  params, frozen, x = init_backbone(net, batch, height, width)

  def loss_of(model):
    return lambda p, x: jnp.sum(model.apply({'params': p, **frozen}, x).astype(jnp.float32))

  with jax.default_matmul_precision(FP32_PRECISION.get(dtype)):  # TF32 for float32, as bench train
    grad = jax.jit(jax.grad(loss_of(net)))
    flops = jaxpr_flops(
      jax.make_jaxpr(jax.grad(loss_of(plain)))(params, x)
    )  # the model's, not s2d's zero taps
    compiled = grad.lower(params, x).compile()
  return compiled, (params, x), flops


def time_torch(batch: int, height: int, width: int, dtype: str, steps: int) -> float:
  """Seconds per forward + backward of torchvision's ResNet-18 trunk, back to back (CUDA synced)."""
  import torch  # noqa: PLC0415  (optional dependency, not in pyproject)
  import torchvision  # noqa: PLC0415  (optional dependency, not in pyproject)
  from torchvision.ops.misc import FrozenBatchNorm2d  # noqa: PLC0415  (optional dependency)

  if not torch.cuda.is_available():
    raise RuntimeError('PyTorch sees no CUDA device')
  torch.backends.cudnn.benchmark = True
  torch.backends.cudnn.allow_tf32 = True
  torch.backends.cuda.matmul.allow_tf32 = True
  net = torchvision.models.resnet18(weights=None, norm_layer=FrozenBatchNorm2d)
  trunk = torch.nn.Sequential(*list(net.children())[:-2]).cuda().to(memory_format=torch.channels_last)
  x = torch.randn(batch, 3, height, width, device='cuda').to(memory_format=torch.channels_last)
  bf16 = dtype == 'bfloat16'

  def step():
    for p in trunk.parameters():
      p.grad = None
    with torch.autocast('cuda', dtype=torch.bfloat16, enabled=bf16):
      y = trunk(x)
    y.float().sum().backward()

  for _ in range(3):  # cudnn.benchmark picks its algorithms on the first calls
    step()
  torch.cuda.synchronize()
  t = time.perf_counter()
  for _ in range(steps):
    step()
  torch.cuda.synchronize()
  out = (time.perf_counter() - t) / steps
  trunk = x = None  # frees the CUDA memory before empty_cache
  torch.cuda.empty_cache()
  return out


def torch_available() -> str | None:
  """None if PyTorch + torchvision with CUDA can run the reference, else why not."""
  try:
    import torch  # noqa: PLC0415  (optional dependency, not in pyproject)
    import torchvision  # noqa: F401, PLC0415  (optional dependency, not in pyproject)
  except ImportError as e:
    return f'PyTorch/torchvision not importable ({e})'
  if not torch.cuda.is_available():
    return 'PyTorch sees no CUDA device'
  return None


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('batches', '8,64,128', 'comma-separated')
  flags.DEFINE_string('dtypes', 'float32,bfloat16', 'float32 (TF32) and/or bfloat16')
  flags.DEFINE_integer('height', 480, 'image height')
  flags.DEFINE_integer('width', 640, 'image width')
  flags.DEFINE_integer('steps', 10, 'timed passes per row')
  flags.DEFINE_bool('fold_bn', False, 'fold the frozen BNs into their convolutions')
  flags.DEFINE_bool(
    'fast_stem',
    False,
    'space-to-depth stem conv and separable stem pool (model.stem_space_to_depth, model.maxpool_impl=separable)',
  )
  flags.DEFINE_enum(
    'torch',
    'auto',
    list(TORCH_MODES),
    'auto: torchvision rows where PyTorch with CUDA is importable; off; only',
  )
  flags.DEFINE_float('peak_tflops', 0.0, 'peak FLOP/s for MFU on unknown devices')


def main(argv: list[str]) -> list[dict]:
  cli.no_positional(argv)
  a = flags.FLAGS
  batches = [int(b) for b in a.batches.split(',') if b]
  dtypes = [d for d in a.dtypes.split(',') if d]
  bad = [d for d in dtypes if d not in ('float32', 'bfloat16')]
  if bad or not dtypes or not batches or min(batches) < 1 or a.steps < 1:
    raise ValueError(
      f'--dtypes takes float32 and/or bfloat16 (got {a.dtypes!r}); --batches '
      f'positive integers (got {a.batches!r}); --steps >= 1 (got {a.steps}).'
    )
  # both frameworks share the GPU: XLA must not take 75 % of its memory up front
  os.environ.setdefault('XLA_PYTHON_CLIENT_PREALLOCATE', 'false')

  why_not = torch_available() if a.torch != 'off' else 'switched off (--torch=off)'
  if a.torch == 'only' and why_not:
    raise ValueError(f'--torch=only but {why_not}.')
  kind = jax.devices()[0].device_kind
  print(
    f'bench_backbone: ResNet-18 trunk forward+backward, {a.height}x{a.width}, {kind} '
    f'({jax.default_backend()}), jax {jax.__version__}, frozen BN {"folded" if a.fold_bn else "separate"}, '
    f'stem {"space-to-depth + separable max" if a.fast_stem else "7x7 conv + reduce_window"}',
    flush=True,
  )
  if why_not:
    print(f'torchvision reference skipped: {why_not}', flush=True)
  else:
    import torch  # noqa: PLC0415  (optional dependency, not in pyproject)
    import torchvision  # noqa: PLC0415  (optional dependency, not in pyproject)

    print(
      f'torchvision reference: torch {torch.__version__} (CUDA {torch.version.cuda}, cuDNN '
      f'{torch.backends.cudnn.version()}), torchvision {torchvision.__version__}',
      flush=True,
    )
  print(
    f'{"dtype":9} {"batch":>5} {"impl":12} {"step_ms":>9} {"img/s":>9} {"GFLOP":>9} {"TFLOP/s":>8} '
    f'{"MFU%":>6} {"x torch":>8}',
    flush=True,
  )
  rows = []
  for dtype in dtypes:
    for b in batches:
      try:
        fn, args, flops = jax_backbone_pass(b, a.height, a.width, dtype, a.fold_bn, a.fast_stem)
        t_jax = None if a.torch == 'only' else time_back_to_back(fn, args, a.steps)
        del fn, args
        t_torch = None if why_not else time_torch(b, a.height, a.width, dtype, a.steps)
      except Exception as e:  # pylint: disable=broad-except
        if is_out_of_memory(e):
          print(f'{dtype:9} {b:5d}  out of memory: the largest batch that fits is the row above', flush=True)
          break
        raise
      peak = peak_flops(kind, dtype, a.peak_tflops)
      for impl, t in (('act_jax', t_jax), ('torchvision', t_torch)):
        if t is None:
          continue
        ratio = f'{t / t_torch:8.2f}' if t_torch else f'{"n/a":>8}'
        mfu = f'{100 * flops / t / peak:6.2f}' if peak else f'{"n/a":>6}'
        print(
          f'{dtype:9} {b:5d} {impl:12} {1e3 * t:9.2f} {b / t:9.1f} {flops / 1e9:9.1f} '
          f'{flops / t / 1e12:8.1f} {mfu} {ratio}',
          flush=True,
        )
        rows.append(dict(dtype=dtype, batch=b, impl=impl, step_s=t, flops=flops))
  print(
    'x torch: step time over torchvision\'s in the same run (below 1: ours is faster). FLOPs: '
    'convolution FLOPs of the pass counted from our jaxpr, used for both rows.'
  )
  return rows


if __name__ == '__main__':
  cli.run(main, define_flags)
