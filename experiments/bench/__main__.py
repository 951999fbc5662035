"""`python -m experiments.bench NAME [flags]`: runs the benchmark experiments/bench/NAME.py.

`python -m experiments.bench NAME --help` lists the benchmark's flags. `python -m experiments.bench all
--out=DIR` runs the performance rows (render, infer, train, collect, data), each as its own process,
into one markdown table and JSON (experiments/bench/all.py); `python -m experiments.bench gpu --out=DIR`
the GPU-efficiency rows within a time budget (experiments/bench/gpu.py).
"""

from __future__ import annotations

import importlib
import sys

from experiments.lib import cli

NAMES = (
  "all",
  "gpu",
  "collect",
  "render",
  "train",
  "infer",
  "precision",
  "cache",
  "backbone",
  "conv",
  "data",
  "checkpoint",
)


def main(argv: list[str]) -> None:
  """argv: the process's arguments (argv[1] the benchmark's name). Every benchmark runs through cli.run
  (its `define_flags`, absl flags, the shared error convention). `--help` (no name) prints this module's
  docstring and exits 0."""
  if len(argv) == 2 and argv[1].lstrip("-") in cli.HELP_FLAGS:
    print(f"{__doc__.strip()}\n\nbenchmarks: {', '.join(NAMES)}")
    return
  if len(argv) < 2 or argv[1] not in NAMES:
    got = f" (got {argv[1]!r})" if len(argv) > 1 else ""
    print(
      f"error: name a benchmark{got}: python -m experiments.bench {{{','.join(NAMES)}}} [flags]",
      file=sys.stderr,
    )
    sys.exit(2)
  module = importlib.import_module(f"experiments.bench.{argv[1]}")
  cli.run(module.main, module.define_flags, argv=[f"python -m experiments.bench {argv[1]}", *argv[2:]])


if __name__ == "__main__":
  main(sys.argv)
