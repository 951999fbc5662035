"""Paired comparison of two evaluations over the same start states (e.g. temporal ensembling vs open loop).

  python -m experiments.analysis.compare_evals A/results.json B/results.json [--out=DIR]

Two evaluations of the same task with the same seed and env ids reset env i to the same initial object
poses, so their outcomes can be compared env by env instead of as two independent rates. This writes
`compare.json` and `compare.png` (default: beside A). They hold:
- the 2x2 table of successes (both, A only, B only, neither), for the paper's metric and the strict one;
- McNemar's exact test on the discordant envs: under "A and B succeed equally often", the A-only
  count is Binomial(A-only + B-only, 1/2), and the two-sided p-value comes from it;
- the cross-table of the highest reward stage each env reached in A and in B (the PNG draws it).
The paired test is far more sensitive than comparing two Wilson intervals. Envs that succeed or fail in
both modes say nothing about which mode is better, and they are what makes two intervals wide.
"""

from __future__ import annotations

from typing import Sequence

from absl import flags

from act_jax.compare import compare, format_table
from experiments.lib import cli


def define_flags() -> None:
  """The command line's flags (defined only when run as a program): A and B are positional."""
  flags.DEFINE_string('out', None, 'output folder (default: beside A)')


def main(argv: Sequence[str]) -> dict:
  if len(argv) != 3:
    raise ValueError('pass two results.json files: python -m experiments.analysis.compare_evals A B.')
  out = compare(argv[1], argv[2], flags.FLAGS.out)
  print(format_table(out))
  return out


if __name__ == '__main__':
  cli.run(main, define_flags)
