"""`python -m experiments.bench NAME [flags]`: runs the benchmark experiments/bench/NAME.py as a program.

`python -m experiments.bench NAME --help` lists the benchmark's flags.
"""

from __future__ import annotations

import runpy
import sys

NAMES = ("collect", "render", "train", "infer", "precision", "cache", "backbone", "conv")


def main(argv: list[str]) -> None:
  """argv: the process's arguments (argv[1] the benchmark's name); runs that module as __main__."""
  if len(argv) < 2 or argv[1] not in NAMES:
    got = f" (got {argv[1]!r})" if len(argv) > 1 else ""
    print(
      f"error: name a benchmark{got}: python -m experiments.bench {{{','.join(NAMES)}}} [flags]",
      file=sys.stderr,
    )
    sys.exit(2)
  sys.argv = [f"python -m experiments.bench {argv[1]}", *argv[2:]]
  runpy.run_module(f"experiments.bench.{argv[1]}", run_name="__main__")


if __name__ == "__main__":
  main(sys.argv)
