"""Bad input caught before any work: output paths, sizes and training configs.

Every check raises ValueError with one message that says what was wrong and what to pass instead
(`experiments.lib.cli` prints it as `error: ...` and exits 2), so a command fails in its first second, not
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
  ('num_models', 1),
  ('data.num_train_episodes', 0),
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
  model_overrides(config)
  return config


# --------------------------------------------------------------------------- multi-model runs

# config.model_overrides keys (short names) -> the config field each sets per model. Every one keeps
# the arrays' shapes, so the N models of a run share one compiled program (act_jax.multi_model).
MODEL_OVERRIDE_FIELDS = {
  'seed': 'seed',
  'lr': 'lr',
  'lr_backbone': 'lr_backbone',
  'kl_weight': 'model.kl_weight',
  'use_cvae': 'model.use_cvae',
  'augmentation': 'data.augmentation',
  'num_train_episodes': 'data.num_train_episodes',
}
_OVERRIDE_ALIASES = {'cvae': 'use_cvae', **{v: k for k, v in MODEL_OVERRIDE_FIELDS.items()}}
# fields that set array shapes (or the program's structure): a per-model value needs its own program
_SHAPE_FIELDS = ('model.', 'data.image_height', 'data.image_width', 'data.object_state', 'batch_size')
_SHAPE_FIELDS_EXACT = ('val_batch_size', 'num_val_batches', 'data.episode_sampling')
_AUGMENTATIONS = ('none', 'crop_resize', 'brightness')  # act_jax.data.AUGMENTATIONS


def _override_value(key: str, text: str) -> Any:
  """One per-model value of override KEY, parsed to the field's type."""
  t = text.strip()
  try:
    if key in ('seed', 'num_train_episodes'):
      v = int(t)
      if v < 0:
        raise ValueError
      return v
    if key in ('lr', 'lr_backbone', 'kl_weight'):
      v = float(t)
      if not v >= 0:
        raise ValueError
      return v
  except ValueError:
    kind = 'integers >= 0' if key in ('seed', 'num_train_episodes') else 'numbers >= 0'
    raise ValueError(f'config.model_overrides: {key} takes {kind}, got {t!r}.') from None
  if key == 'use_cvae':
    if t.lower() not in ('true', 'false', 'on', 'off', '1', '0'):
      raise ValueError(f'config.model_overrides: use_cvae takes true/false (or on/off), got {t!r}.')
    return t.lower() in ('true', 'on', '1')
  if t not in _AUGMENTATIONS:
    raise ValueError(f'config.model_overrides: augmentation takes {", ".join(_AUGMENTATIONS)}, got {t!r}.')
  return t


def model_overrides(config: ml_collections.ConfigDict) -> list[dict[str, Any]]:
  """The per-model config values of a multi-model run: one {dotted field: value} per model.

  ``config.num_models`` = N and ``config.model_overrides`` = 'KEY=V0,V1,...;KEY=...' with N values per
  KEY, KEY one of MODEL_OVERRIDE_FIELDS (short or dotted names; 'cvae' = use_cvae). Seeds not given
  are config.seed + i. A field that changes array shapes (chunk size, cameras, image size, any other
  model field, batch size) is refused with a ValueError saying to run separate programs. N = 1 (the
  default) gives [{}]: today's single run.
  """
  n = _get(config, 'num_models')
  n = 1 if n is None else at_least('config.num_models', n, 1)
  text = str(_get(config, 'model_overrides') or '').strip()
  if n == 1:
    if text:
      raise ValueError(
        f'config.model_overrides={text!r} needs config.num_models > 1; for one model set the fields '
        'themselves (e.g. --config.seed=3).'
      )
    return [{}]
  if (_get(config, 'early_stop_patience') or 0) > 0:
    raise ValueError(
      f'config.early_stop_patience > 0 with config.num_models={n}: the models of one program train the '
      'same steps, so early stopping is for single-model runs; set it to 0 (each model keeps its best '
      'checkpoint) or run the models as separate programs.'
    )
  out: list[dict[str, Any]] = [{} for _ in range(n)]
  seen = set()
  for item in (p.strip() for p in text.split(';')):
    if not item:
      continue
    name, sep, values = item.partition('=')
    name = name.strip()
    if not sep or not name:
      raise ValueError(f'config.model_overrides: {item!r} is not KEY=V0,V1,... (entries separated by ;).')
    key = _OVERRIDE_ALIASES.get(name, name)
    if key not in MODEL_OVERRIDE_FIELDS:
      allowed = ', '.join(MODEL_OVERRIDE_FIELDS)
      if name.startswith(_SHAPE_FIELDS) or name in _SHAPE_FIELDS_EXACT:
        raise ValueError(
          f'config.model_overrides: {name} changes the shapes of the arrays (or the program), so models '
          f'that differ in it cannot share one program; run separate programs (one experiments.train '
          f'per value, num_models each). Per-model fields: {allowed}.'
        )
      raise ValueError(
        f'config.model_overrides: {name!r} is not a per-model field (the models of a run share it); '
        f'per-model fields: {allowed}.'
      )
    if key in seen:
      raise ValueError(f'config.model_overrides gives {key} twice.')
    seen.add(key)
    vals = [_override_value(key, v) for v in values.split(',')]
    if len(vals) != n:
      raise ValueError(
        f'config.model_overrides: {key} has {len(vals)} value(s) for config.num_models={n}; give one per model.'
      )
    for d, v in zip(out, vals):
      d[MODEL_OVERRIDE_FIELDS[key]] = v
  seed = int(_get(config, 'seed') or 0)
  for i, d in enumerate(out):
    d.setdefault('seed', seed + i)
  return out
