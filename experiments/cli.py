"""The shared ending of the argparse command lines: bad input is one clear line, never a traceback."""

from __future__ import annotations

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
