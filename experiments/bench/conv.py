"""The backbone's convolution implementations against XLA's convolution, on this machine's device.

  python -m experiments.bench conv [--batch=16] [--height=64 --width=80] [--impls=xla,patches]
      [--steps=5] [--layers=on|off] [--json=PATH]

Times, jitted and back to back, the forward pass and the forward + backward pass (gradients of the
input and of the kernel) of every distinct convolution of ResNet-18 at the given image size, then the
whole backbone's forward (as in a rollout) and forward + backward (kernel gradients, as in training),
once per implementation of
:func:`act_jax.backbone.conv2d`. The first implementation is the baseline (XLA's convolution by
default): every other row prints its time as a ratio of the baseline's, measured in the same run, and
the largest difference of its outputs from the baseline's, relative to the baseline's largest output,
as evidence that it computes the same function.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from act_jax.backbone import CONV_IMPLS, RESNET18_STAGES, ResNet18, conv2d
from experiments.lib import cli
from act_jax.atomic_io import write_json_atomic
from experiments.bench.common import init_backbone, time_back_to_back


def resnet18_convs(height: int, width: int) -> list[tuple[int, int, int, int, int, int]]:
  """Distinct (H, W, C_in, C_out, kernel, stride) of ResNet-18's convolutions on an H x W image."""

  out_size = lambda n, k, s: (n + 2 * (k // 2) - k) // s + 1
  convs = [(height, width, 3, 64, 7, 2)]
  h, w = out_size(out_size(height, 7, 2), 3, 2), out_size(out_size(width, 7, 2), 3, 2)  # stem conv + pool
  c = 64
  for width_out, stride in RESNET18_STAGES:
    if stride != 1 or c != width_out:
      convs += [(h, w, c, width_out, 3, stride), (h, w, c, width_out, 1, stride)]
      h, w = out_size(h, 3, stride), out_size(w, 3, stride)
    convs.append((h, w, width_out, width_out, 3, 1))
    c = width_out
  return list(dict.fromkeys(convs))


def time_conv(shape, batch: int, impl: str, steps: int) -> dict:
  """Forward and forward + backward milliseconds of one convolution, and its output."""

  h, w, c, o, k, s = shape
  x = jax.random.normal(jax.random.PRNGKey(0), (batch, h, w, c), jnp.float32)
  kernel = jax.random.normal(jax.random.PRNGKey(1), (k, k, c, o), jnp.float32) / (k * k * c) ** 0.5
  fwd = jax.jit(lambda x, kernel: conv2d(x, kernel, s, k // 2, impl))
  grad = jax.jit(jax.grad(lambda x, kernel: jnp.sum(conv2d(x, kernel, s, k // 2, impl) ** 2), argnums=(0, 1)))
  return {
    'fwd_ms': 1e3 * time_back_to_back(fwd, (x, kernel), steps),
    'fwd_bwd_ms': 1e3 * time_back_to_back(grad, (x, kernel), steps),
    'out': fwd(x, kernel),
  }


def time_backbone(batch: int, height: int, width: int, impl: str, steps: int) -> dict:
  """Milliseconds of one ResNet-18 forward and forward + backward (kernel gradients), and the features."""

  net = ResNet18(conv_impl=impl)
  params, frozen, x = init_backbone(net, batch, height, width)
  loss = lambda p, x: jnp.sum(net.apply({'params': p, **frozen}, x))
  fwd = jax.jit(lambda p, x: net.apply({'params': p, **frozen}, x))
  grad = jax.jit(jax.grad(loss))
  return {
    'fwd_ms': 1e3 * time_back_to_back(fwd, (params, x), steps),
    'fwd_bwd_ms': 1e3 * time_back_to_back(grad, (params, x), steps),
    'out': fwd(params, x),
  }


def _rel_err(out, ref) -> float:
  out, ref = np.asarray(out, np.float64), np.asarray(ref, np.float64)
  return float(np.abs(out - ref).max() / max(np.abs(ref).max(), 1e-30))


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_integer('batch', 16, 'images per call')
  flags.DEFINE_integer('height', 64, 'image height')
  flags.DEFINE_integer('width', 80, 'image width')
  flags.DEFINE_string('impls', 'xla,patches', 'comma-separated; the first is the baseline')
  flags.DEFINE_integer('steps', 5, 'timed calls per row')
  flags.DEFINE_enum('layers', 'on', ['on', 'off'], 'time each distinct convolution too')
  flags.DEFINE_string('json', None, 'also write the rows to this JSON file')


def main(argv: list[str]) -> list[dict]:
  cli.no_positional(argv)
  args = flags.FLAGS
  impls = [i for i in args.impls.split(',') if i]
  bad = [i for i in impls if i not in CONV_IMPLS]
  if bad or not impls:
    raise ValueError(f'--impls: unknown {bad or "(none)"}; choose from {CONV_IMPLS}')
  if min(args.batch, args.height, args.width, args.steps) < 1:
    raise ValueError('--batch, --height, --width and --steps must be positive')
  print(
    f'device: {jax.devices()[0].device_kind} ({jax.default_backend()}), batch {args.batch}, '
    f'{args.height}x{args.width}, baseline {impls[0]}',
    flush=True,
  )
  rows = []
  cases = [('conv', s) for s in resnet18_convs(args.height, args.width)] if args.layers == 'on' else []
  cases.append(('backbone', None))
  for kind, shape in cases:
    base = None
    for impl in impls:
      if kind == 'conv':
        r = time_conv(shape, args.batch, impl, args.steps)
        name = 'conv {}x{} {}->{} k{} s{}'.format(*shape)
      else:
        r = time_backbone(args.batch, args.height, args.width, impl, args.steps)
        name = 'resnet18'
      out = r.pop('out')
      if base is None:
        base = dict(r, out=out)
      row = {
        'case': name,
        'impl': impl,
        **{k: round(v, 3) for k, v in r.items()},
        'speedup_fwd_bwd': round(base['fwd_bwd_ms'] / r['fwd_bwd_ms'], 2),
        'rel_err_vs_baseline': _rel_err(out, base['out']),
      }
      if 'fwd_ms' in r:
        row['speedup_fwd'] = round(base['fwd_ms'] / r['fwd_ms'], 2)
      rows.append(row)
      times = ' '.join(f'{k} {row[k]:8.2f}' for k in ('fwd_ms', 'fwd_bwd_ms') if k in row)
      ratio = ' '.join(f'{k} {row[k]:6.2f}x' for k in ('speedup_fwd', 'speedup_fwd_bwd') if k in row)
      print(f'{name:32s} {impl:8s} {times}  {ratio}  rel err {row["rel_err_vs_baseline"]:.1e}', flush=True)
  if args.json:
    settings = {k: getattr(args, k) for k in ('batch', 'height', 'width', 'impls', 'steps', 'layers', 'json')}
    write_json_atomic(args.json, {'args': settings, 'rows': rows})
  return rows


if __name__ == '__main__':
  cli.run(main, define_flags)
