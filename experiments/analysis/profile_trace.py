"""Where the device time of a profiled step goes: kernel and category totals from a JAX trace.

  python -m experiments.analysis.profile_trace DIR [--top=20] [--steps=N]

DIR is a `jax.profiler.trace(DIR)` log folder (or a `*.trace.json.gz` file in it). The trace's
device timelines (processes named `/device:...`, one per GPU) hold one event per kernel launch; this
sums their durations by kernel name and by category (convolution, matmul, XLA fusion, copy, ...),
so a bench row's MFU can be read against what the device actually ran. `bench train --profile=DIR`
writes such folders and prints this table for each row.
"""

from __future__ import annotations

from typing import Sequence

from absl import flags

from experiments.lib import cli
from experiments.lib.trace_reader import format_tables, kernel_table, load_events


def define_flags() -> None:
  """The command line's flags (defined only when run as a program): TRACE is positional."""
  flags.DEFINE_integer('top', 20, 'how many kernels to list')
  flags.DEFINE_integer('steps', 1, 'steps the trace holds (for per-step times)')


def main(argv: Sequence[str]) -> None:
  if len(argv) != 2:
    raise ValueError('pass one trace: python -m experiments.analysis.profile_trace LOGDIR_OR_TRACE_JSON_GZ.')
  if flags.FLAGS.steps < 1:
    raise ValueError(f'--steps must be >= 1, got {flags.FLAGS.steps}')
  print(format_tables(kernel_table(load_events(argv[1])), flags.FLAGS.top, flags.FLAGS.steps))


if __name__ == '__main__':
  cli.run(main, define_flags)
