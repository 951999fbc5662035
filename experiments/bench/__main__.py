"""`python -m experiments.bench NAME [flags]`: runs the benchmark experiments/bench/NAME.py."""

from __future__ import annotations

import importlib
import sys

NAMES = ("collect", "render", "train", "infer", "precision", "cache", "backbone", "conv", "data", "checkpoint")


def main(argv: list[str]) -> None:
  if len(argv) < 2 or argv[1] not in NAMES:
    print(f"usage: python -m experiments.bench {{{','.join(NAMES)}}} [flags]", file=sys.stderr)
    sys.exit(2)
  module = importlib.import_module(f"experiments.bench.{argv[1]}")
  module.main(argv[2:])


if __name__ == "__main__":
  main(sys.argv)
