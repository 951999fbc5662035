"""Recorded demonstrations: readers (and writers) of the formats ACT users hold, one module each.

- `hdf5`: the original ACT / ALOHA `episode_<i>.hdf5` folders (and act-plus-plus's JPEG-compressed ones);
- `lerobot`: LeRobotDataset roots, codebase v2.1 (v2.0) and v3.0.
`open_dataset(path)` detects the format and returns an `episodes.RecordedDataset`; our own TFDS
datasets (`envs_mjx.dataset`) are detected as 'tfds' and read elsewhere.

The readers (h5py, PyAV, pyarrow, pandas: about 1.3 s to import) load on first use, so that
`act_jax.datasets.episodes` (numpy only; its finite-value check serves the TFDS reader too) is cheap.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
  from act_jax.datasets import episodes

FORMATS = ('tfds', 'hdf5', 'lerobot')
_SUBMODULES = ('episodes', 'hdf5', 'lerobot')


def __getattr__(name: str):
  if name in _SUBMODULES:
    return importlib.import_module(f'{__name__}.{name}')
  raise AttributeError(f'module {__name__!r} has no attribute {name!r}')


def detect_format(path: str) -> str:
  """'lerobot' (meta/info.json), 'hdf5' (episode_<i>.hdf5 files) or 'tfds' (anything else)."""
  if not path or not os.path.exists(path):
    raise ValueError(
      f'dataset {path!r} does not exist; pass --dataset=DIR: a folder of episode_<i>.hdf5 files, a '
      'LeRobot dataset root (meta/info.json) or a dataset written by python -m experiments.collect.'
    )
  if os.path.isfile(path):
    raise ValueError(
      f'{path}: --dataset takes a folder (of episode_<i>.hdf5 files, a LeRobot root or a collected '
      'dataset), not a file.'
    )
  from act_jax.datasets import hdf5, lerobot  # noqa: PLC0415  (heavy: the readers load on first use)

  if lerobot.is_lerobot_root(path):
    return 'lerobot'
  if hdf5.is_hdf5_folder(path):
    return 'hdf5'
  return 'tfds'


def open_dataset(path: str) -> episodes.RecordedDataset:
  """Reads the recorded dataset at `path` (hdf5 folder or LeRobot root)."""
  fmt = detect_format(path)
  from act_jax.datasets import hdf5, lerobot  # noqa: PLC0415  (heavy: the readers load on first use)

  if fmt == 'hdf5':
    return hdf5.read_folder(path)
  if fmt == 'lerobot':
    return lerobot.read_root(path)
  raise ValueError(f'{path}: neither a folder of episode_<i>.hdf5 files nor a LeRobot root (meta/info.json).')
