"""Recorded demonstrations: readers (and writers) of the formats ACT users hold, one module each.

- `hdf5`: the original ACT / ALOHA `episode_<i>.hdf5` folders (and act-plus-plus's JPEG-compressed ones);
- `lerobot`: LeRobotDataset roots, codebase v2.1 (v2.0) and v3.0.
`open_dataset(path)` detects the format and returns an `episodes.RecordedDataset`; our own TFDS
datasets (`envs_mjx.dataset`) are detected as 'tfds' and read elsewhere.
"""

from __future__ import annotations

import os

from act_jax.datasets import episodes
from act_jax.datasets import hdf5
from act_jax.datasets import lerobot

FORMATS = ('tfds', 'hdf5', 'lerobot')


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
  if lerobot.is_lerobot_root(path):
    return 'lerobot'
  if hdf5.is_hdf5_folder(path):
    return 'hdf5'
  return 'tfds'


def open_dataset(path: str) -> episodes.RecordedDataset:
  """Reads the recorded dataset at `path` (hdf5 folder or LeRobot root)."""
  fmt = detect_format(path)
  if fmt == 'hdf5':
    return hdf5.read_folder(path)
  if fmt == 'lerobot':
    return lerobot.read_root(path)
  raise ValueError(f'{path}: neither a folder of episode_<i>.hdf5 files nor a LeRobot root (meta/info.json).')
