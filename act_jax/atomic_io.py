"""Whole-or-nothing writes of outputs people read: text, JSON, figures, arrays, videos.

Each output goes to a temporary file beside PATH (same folder, so the rename stays on one file system;
same extension, so writers that pick the format from it still do) and is renamed over PATH once it is
complete. A kill or an error mid-write leaves the previous file at PATH (or none), never a truncated
one; on an error the temporary file is removed.
"""

from __future__ import annotations

import contextlib
import json
import os
from typing import Any, Iterator

import numpy as np


def temporary_name(path: str) -> str:
  """The name PATH is written under until it is complete: `<root>.tmp-<pid><ext>` beside it."""
  root, ext = os.path.splitext(path)
  return f'{root}.tmp-{os.getpid()}{ext}'


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
  """Yields a temporary path to write PATH's content to; renames it over PATH when the block ends
  without an error, removes it otherwise."""
  tmp = temporary_name(path)
  try:
    yield tmp
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(OSError):
      os.remove(tmp)
    raise


def write_text_atomic(path: str, text: str) -> None:
  with atomic_path(path) as tmp:
    with open(tmp, 'w') as f:
      f.write(text)
      f.flush()
      os.fsync(f.fileno())


def write_json_atomic(path: str, obj: Any, indent: int = 1) -> None:
  write_text_atomic(path, json.dumps(obj, indent=indent))


def save_figure_atomic(fig, path: str, dpi: int) -> None:
  """matplotlib `fig` -> PATH through a temporary file of the same extension (the format follows it)."""
  with atomic_path(path) as tmp:
    fig.savefig(tmp, dpi=dpi)


def save_npz_atomic(path: str, **arrays: np.ndarray) -> None:
  """np.savez to PATH (which must end in .npz, or numpy appends it) through a temporary file."""
  with atomic_path(path) as tmp:
    np.savez(tmp, **arrays)
