"""The shared ending of the argparse command lines: bad input is one clear line, never a traceback."""

from __future__ import annotations

import os
import sys
from typing import Any, Callable, Sequence


def run_main(main: Callable[[Sequence[str]], Any], argv: Sequence[str] | None = None) -> None:
  """Calls main(argv) (default: the process's arguments); a ValueError, which these command lines
  raise for bad input with a message saying what to pass instead, becomes `error: ...` on stderr
  and exit status 2."""
  try:
    main(list(sys.argv[1:] if argv is None else argv))
  except ValueError as e:
    print(f'error: {e}', file=sys.stderr)
    sys.exit(2)


def require_dataset(path: str) -> None:
  """Bad-input check shared by the diagnostics that read a collected dataset (--dataset=DIR)."""
  if not os.path.exists(path):
    raise ValueError(
      f'dataset directory {path!r} does not exist; pass --dataset=DIR written by '
      'python -m experiments.collect.'
    )
