"""JAX's persistent compilation cache, on by default for the command lines.

The MJX programs are slow to compile: on the 2-core CPU box, 30 s of a 39 s evaluation of a tiny
checkpoint is compiling the rollout scan (`python -m experiments.bench cache`), and a wall-clock-limited job that reruns
`experiments.reproduce` compiles the same train step again on every call. JAX can keep compiled
programs on disk, keyed by the program, the JAX/XLA version and the device, so a rerun of the same
command (another seed, another checkpoint of the same architecture, a resumed run) loads them instead.

Where the cache goes, first match wins: `--compilation_cache=DIR`; the environment variable
`ACT_JAX_COMPILATION_CACHE`; JAX's own `JAX_COMPILATION_CACHE_DIR`; `~/.cache/act_jax/xla`.
`none` turns it off. Programs that compile in under a second are not stored (JAX's default).
The benchmarks leave it off, so that their compile times are always cold.
"""

from __future__ import annotations

import os

import jax
from absl import flags

ENV_VAR = 'ACT_JAX_COMPILATION_CACHE'
DEFAULT_DIR = os.path.join('~', '.cache', 'act_jax', 'xla')
OFF = ('none', 'off', '')

HELP = (
  "directory of JAX's persistent compilation cache, so that rerunning a command loads its "
  f"compiled programs instead of compiling them again; 'none' turns it off (default: ${ENV_VAR}, "
  f"else $JAX_COMPILATION_CACHE_DIR, else {DEFAULT_DIR})"
)


def default_dir() -> str:
  """The cache directory a command uses when no flag is given (see the module docstring)."""
  for var in (ENV_VAR, 'JAX_COMPILATION_CACHE_DIR'):
    if var in os.environ:
      return os.environ[var]
  return DEFAULT_DIR


def define_flag() -> None:
  """Defines `--compilation_cache` (every command that compiles calls it in its define_flags)."""
  flags.DEFINE_string('compilation_cache', default_dir(), HELP)


def enable(path: str | None) -> str | None:
  """Points JAX's persistent compilation cache at `path` (created if missing), or turns it off for
  `none`. Returns the absolute directory in use, or None when off.

  Call it before the process compiles anything: JAX decides once, at its first compilation, whether
  the cache is used.
  """
  if path is None:
    path = default_dir()
  if path.strip().lower() in OFF:
    jax.config.update('jax_enable_compilation_cache', False)
    return None
  path = os.path.abspath(os.path.expanduser(path))
  if not os.path.exists(path):
    try:
      os.makedirs(path, exist_ok=True)
    except OSError as e:
      raise ValueError(
        f'--compilation_cache: cannot create {path!r} ({e.strerror}); pass a writable '
        'directory or --compilation_cache=none.'
      ) from e
  if not os.path.isdir(path) or not os.access(path, os.W_OK | os.X_OK):
    raise ValueError(
      f'--compilation_cache: {path!r} is not a writable directory; pass a writable '
      'directory or --compilation_cache=none.'
    )
  jax.config.update('jax_enable_compilation_cache', True)
  jax.config.update('jax_compilation_cache_dir', path)
  return path
