"""Which arithmetic do float32 matmuls and convolutions get on this device? TFLOP/s per precision.

  python -m experiments.bench precision [--size=8192] [--repeats=20]

Times an N^3 float32 matmul and a ResNet-sized 3x3 convolution (8x120x160x64 -> 64) under JAX's
default precision, 'tensorfloat32' (the paper config's `model.matmul_precision`) and 'float32' (full
precision), and prints each against the full-precision rate measured in the same run. On GPUs with
tensor cores a default close to the tensorfloat32 row means XLA already uses TF32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from absl import flags

from experiments.lib import cli
from experiments.bench.common import time_back_to_back


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_integer('size', 8192, 'N of the N x N x N matmul')
  flags.DEFINE_integer('repeats', 20, 'timed calls of the matmul (the convolution: 5 x as many)')


def main(argv: list[str]) -> dict:
  cli.no_positional(argv)
  a = flags.FLAGS
  n = a.size
  k = jax.random.PRNGKey(0)
  mat = jax.random.normal(k, (n, n), jnp.float32)
  x = jax.random.normal(k, (8, 120, 160, 64), jnp.float32)
  w = jax.random.normal(k, (3, 3, 64, 64), jnp.float32)
  conv_flops = 2.0 * 8 * 120 * 160 * 64 * 64 * 9
  rates = {}
  for name in ('float32', 'default', 'tensorfloat32'):
    with jax.default_matmul_precision(None if name == 'default' else name):
      mm = jax.jit(lambda m: m @ m)
      cv = jax.jit(
        lambda x, w: jax.lax.conv_general_dilated(
          x, w, (1, 1), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC')
        )
      )
      rates[name] = (
        2.0 * n**3 / time_back_to_back(mm, (mat,), a.repeats),
        conv_flops / time_back_to_back(cv, (x, w), 5 * a.repeats),
      )
  base = rates['float32']
  print(f'bench_precision: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}')
  print(f'{"precision":14} {"matmul TFLOP/s":>15} {"x float32":>9} {"conv TFLOP/s":>13} {"x float32":>9}')
  for name, (m, c) in rates.items():
    print(f'{name:14} {m / 1e12:15.1f} {m / base[0]:9.2f} {c / 1e12:13.1f} {c / base[1]:9.2f}')
  return rates


if __name__ == '__main__':
  cli.run(main, define_flags)
