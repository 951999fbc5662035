"""One writer per output folder: an exclusive flock on FOLDER/.act_jax.lock while a command writes there.

The kernel releases a flock when its holder exits in any way (kill -9 included), so a lock file left
by a dead process never blocks anyone: only a live holder does. The file holds the holder's pid and
command line, which a refused process names. Within one process the lock is reentrant (a pipeline
that calls collect and train in-process on folders it already holds is not refused by itself).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
import time
from typing import Callable, Iterator

LOCK_NAME = '.act_jax.lock'

_held: dict[str, list[int]] = {}  # real path of the lock file -> [fd, depth]


class FolderBusyError(ValueError):
  """Another live process holds the folder's lock (a ValueError: the command lines print one line)."""


def _describe_holder(fd: int) -> str:
  try:
    os.lseek(fd, 0, os.SEEK_SET)
    info = json.loads(os.read(fd, 65536).decode() or '{}')
  except (OSError, ValueError):
    info = {}
  if not info.get('pid'):
    return 'another process'
  return f'process {info["pid"]} ({info.get("command", "?")})'


def acquire(folder: str, what: str = 'output folder') -> str:
  """Takes FOLDER's lock (creating FOLDER), or raises FolderBusyError naming the live holder.
  Returns the lock file's path; pair with release()."""
  os.makedirs(folder, exist_ok=True)
  path = os.path.realpath(os.path.join(folder, LOCK_NAME))
  if path in _held:
    _held[path][1] += 1
    return path
  fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    holder = _describe_holder(fd)
    os.close(fd)
    raise FolderBusyError(
      f'{what} {folder} is in use by {holder}; wait for it to end or use another folder '
      '(two writers in one folder would mix their files).'
    ) from None
  os.ftruncate(fd, 0)
  info = {'pid': os.getpid(), 'command': ' '.join(sys.argv), 'since': time.strftime('%Y-%m-%dT%H:%M:%S')}
  os.write(fd, json.dumps(info).encode())
  _held[path] = [fd, 1]
  return path


def release(path: str) -> None:
  """Gives back a lock taken by acquire() (the last release of a reentrant lock unlocks it)."""
  entry = _held.get(path)
  if entry is None:
    return
  entry[1] -= 1
  if entry[1] == 0:
    del _held[path]
    fcntl.flock(entry[0], fcntl.LOCK_UN)
    os.close(entry[0])


@contextlib.contextmanager
def hold(folder: str, what: str = 'output folder') -> Iterator[str]:
  """`with hold(FOLDER):` the block runs as FOLDER's only writer (see acquire)."""
  path = acquire(folder, what)
  try:
    yield path
  finally:
    release(path)


@contextlib.contextmanager
def deferred() -> Iterator[Callable[[str, str], str]]:
  """`with deferred() as take:` ... `take(FOLDER, what)` where the block first writes to FOLDER (after its
  input checks, so a refused call creates nothing); every lock taken is released when the block ends."""
  taken: list[str] = []

  def take(folder: str, what: str = 'output folder') -> str:
    taken.append(acquire(folder, what))
    return taken[-1]

  try:
    yield take
  finally:
    for path in reversed(taken):
      release(path)
