"""Bad input caught before any work: output paths, sizes and training configs.

Every check raises ValueError with one message that says what was wrong and what to pass instead
(`experiments.cli` prints it as `error: ...` and exits 2), so a command fails in its first second, not
after minutes of compiling or collecting.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import ml_collections


def _nearest_existing(path: str) -> str:
  p = os.path.abspath(path)
  while not os.path.lexists(p):
    parent = os.path.dirname(p)
    if parent == p:
      break
    p = parent
  return p


def _probe_writable(folder: str) -> OSError | None:
  """None when a file can be created in FOLDER (by trying: permission bits do not tell for root or for
  read-only mounts), else the error."""
  try:
    fd, probe = tempfile.mkstemp(prefix='.act_jax-write-probe-', dir=folder)
  except OSError as e:
    return e
  os.close(fd)
  os.remove(probe)
  return None


def _folder_problem(path: str) -> str | None:
  """Why PATH cannot be used as an output folder (None when it can: it is one, or can be created, and
  files can be written in it)."""
  if os.path.exists(path) and not os.path.isdir(path):
    return f'{path} is a file, not a folder'
  base = _nearest_existing(path)
  if not os.path.isdir(base):
    return f'{base} is a file, so the folder cannot be created there'
  err = _probe_writable(base)
  if err is not None:
    where = base if base == os.path.abspath(path) else f'{base} (where it would be created)'
    return f'{where} is not writable ({err.strerror})'
  return None


def output_dir(path: str, flag: str = '--out') -> str:
  """PATH can be used as an output folder: it is one (or can be created) and is writable. Returns PATH."""
  if not path:
    raise ValueError(f'{flag} is empty; pass the folder to write to.')
  problem = _folder_problem(path)
  if problem:
    raise ValueError(f'{flag}={path}: {problem}; pass a folder you can write to.')
  return path


def output_file(path: str, flag: str = '--out', suffixes: tuple[str, ...] = ()) -> str:
  """PATH can be written as a file: not a folder, with one of SUFFIXES (when given), in a folder that
  exists or can be created and is writable. Returns PATH."""
  if not path:
    raise ValueError(f'{flag} is empty; pass the file to write.')
  if suffixes and not path.lower().endswith(suffixes):
    raise ValueError(f'{flag}={path} must end in {" or ".join(suffixes)}.')
  if os.path.isdir(path):
    raise ValueError(f'{flag}={path} is a folder; pass a file path.')
  problem = _folder_problem(os.path.dirname(os.path.abspath(path)))
  if problem:
    raise ValueError(f'{flag}={path}: {problem}; pass a path you can write to.')
  return path


def at_least(name: str, value: Any, low: int) -> int:
  """VALUE as an int >= LOW, else a ValueError naming NAME (e.g. '--episode_len')."""
  if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value or value < low:
    raise ValueError(f'{name} must be an integer >= {low}, got {value!r}.')
  return int(value)


# (config field, smallest value): integer fields of a training config that have a floor
_TRAIN_INT_FIELDS = (
  ('batch_size', 1),
  ('val_batch_size', 1),
  ('num_steps', 1),
  ('log_every', 1),
  ('eval_every', 1),
  ('checkpoint_every', 1),
  ('num_val_batches', 1),
  ('early_stop_patience', 0),
  ('backbone_bn_calibration', 0),
  ('model.chunk_size', 1),
  ('model.hidden_dim', 1),
  ('model.nheads', 1),
  ('model.latent_dim', 1),
  ('data.image_height', 1),
  ('data.image_width', 1),
)


def _get(config: ml_collections.ConfigDict, dotted: str):
  node = config
  for part in dotted.split('.'):
    if part not in node:
      return None
    node = node[part]
  return node


def train_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The sizes, periods and rates of a training config are in range (before data is loaded or anything
  compiles). Returns CONFIG."""
  for field, low in _TRAIN_INT_FIELDS:
    value = _get(config, field)
    if value is not None:
      at_least(f'config.{field}', value, low)
  for field in ('lr', 'lr_backbone', 'weight_decay', 'grad_clip_norm', 'model.kl_weight'):
    value = _get(config, field)
    if value is not None and not value >= 0:  # `not >=` also catches NaN
      raise ValueError(f'config.{field} must be >= 0, got {value!r}.')
  ratio = _get(config, 'data.train_ratio')
  if ratio is not None and not 0 < ratio < 1:
    raise ValueError(f'config.data.train_ratio must be between 0 and 1 (exclusive), got {ratio!r}.')
  return config
