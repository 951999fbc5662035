"""Whole-or-nothing writes of outputs people read: text, JSON, figures, arrays, videos, whole folders.

Each output goes to a temporary file beside PATH (same folder, so the rename stays on one file system;
same extension, so writers that pick the format from it still do) and is renamed over PATH once it is
complete. A kill or an error mid-write leaves the previous file at PATH (or none), never a truncated
one; on an error the temporary file is removed.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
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


_RENAME_EXCHANGE = 2  # renameat2 flag (Linux >= 3.15): swap two paths in one step


def _renameat2_exchange(a: str, b: str) -> bool:
  """Swaps paths A and B atomically with Linux's renameat2(RENAME_EXCHANGE); False where it is not
  available (another OS, an old kernel or C library, a file system without it)."""
  try:
    libc = ctypes.CDLL(None, use_errno=True)
    fn = libc.renameat2
  except (OSError, AttributeError):
    return False
  fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
  at_fdcwd = -100
  if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) == 0:
    return True
  err = ctypes.get_errno()
  if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
    return False
  raise OSError(err, os.strerror(err), a)


def replace_dir(new: str, dst: str, old: str) -> None:
  """Puts the complete folder NEW at DST and removes what DST held, through OLD (a free path beside
  DST). DST switches from the old content to the new in one rename where the OS can swap two paths
  (Linux); elsewhere DST is missing between two renames (OLD still holds the old content then)."""
  if os.path.exists(dst) and _renameat2_exchange(new, dst):
    os.rename(new, old)  # NEW's path now holds the old content
  else:
    if os.path.exists(dst):
      os.rename(dst, old)
    os.rename(new, dst)
  shutil.rmtree(old, ignore_errors=True)
