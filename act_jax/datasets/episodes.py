"""The episode interface every recorded-data reader returns, and lazy per-camera frame sources.

A reader returns a `RecordedDataset` whose `episodes` are the dicts that `act_jax.data` samples from
('qpos' (T, 14), 'action' (T, 14), optional 'qvel' / 'effort', 'images' {camera: frames}, 'metadata'),
except that each camera's frames are a `Frames` object instead of a (T, H, W, 3) array: it knows its
shape and reads one frame on demand, so a dataset larger than memory can be sampled from disk.
`np.asarray(frames)` still gives the whole (T, H, W, 3) uint8 array (used by tests and small data).

Frame sources hold file paths, never open handles, so they pickle into the input pipeline's worker
processes; each process opens its files on first use and keeps them open.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np


class Frames:
  """(T, H, W, 3) uint8 frames of one camera of one episode, read one at a time."""

  shape: tuple[int, int, int, int]
  dtype = np.dtype(np.uint8)
  path: str  # the file the frames come from (named in errors)

  def __len__(self) -> int:
    return self.shape[0]

  def frame(self, t: int) -> np.ndarray:  # (H, W, 3) uint8
    raise NotImplementedError

  def __getitem__(self, t: int) -> np.ndarray:
    return self.frame(int(t))

  def read_all(self) -> np.ndarray:  # (T, H, W, 3) uint8
    return (
      np.stack([self.frame(t) for t in range(len(self))]) if len(self) else np.zeros(self.shape, np.uint8)
    )

  def __array__(self, dtype=None, copy=None):
    a = self.read_all()
    return a if dtype is None else a.astype(dtype)


class ArrayFrames(Frames):
  """Frames already in memory (a (T, H, W, 3) uint8 array)."""

  def __init__(self, array: np.ndarray, path: str = '<memory>'):
    self.array = np.asarray(array)
    self.shape = tuple(self.array.shape)
    self.path = path

  def frame(self, t: int) -> np.ndarray:
    return self.array[t]

  def read_all(self) -> np.ndarray:
    return self.array


@dataclasses.dataclass
class RecordedDataset:
  """Episodes read from recorded files; the fields of `envs_mjx.dataset.Dataset` plus the format's own.

  `sim`: the hdf5 root attribute (True: simulated; False: real robot, whose actions the original reads
  one step early), None for formats without it. `fps`: the recording rate where the format states it.
  """

  path: str
  format: str  # 'hdf5' | 'lerobot'
  version: str  # 'act' / 'act++ compressed' for hdf5; the codebase version for LeRobot
  task: str
  cameras: tuple[str, ...]
  image_size: tuple[int, int] | None
  episodes: list[dict]
  sim: bool | None = None
  fps: float | None = None

  def __len__(self) -> int:
    return len(self.episodes)


def check_episodes(episodes: Sequence[dict], state_dim: int, where: Sequence[str]) -> tuple[str, ...]:
  """Checks lengths, widths and cameras of freshly read episodes; returns the common cameras.

  `where[i]` names the file of episode i in the error messages.
  """
  cams0: tuple[str, ...] | None = None
  size0: tuple[int, int] | None = None
  for i, ep in enumerate(episodes):
    for key in ('qpos', 'action'):
      a = ep[key]
      if a.ndim != 2 or a.shape[1] != state_dim:
        raise ValueError(
          f'{where[i]}: {key} has shape {a.shape}, expected (T, {state_dim}) (the 14-dim ALOHA joint vector).'
        )
    t = len(ep['qpos'])
    if len(ep['action']) != t or t == 0:
      raise ValueError(
        f'{where[i]}: qpos has {t} steps but action has {len(ep["action"])}; every episode needs '
        'equally long, non-empty qpos and action arrays.'
      )
    cams = tuple(sorted(ep['images']))
    if cams0 is None:
      cams0 = cams
    elif cams != cams0:
      raise ValueError(
        f'{where[i]}: cameras {list(cams)} differ from the first episode\'s {list(cams0)} ({where[0]}); '
        'every episode of a dataset must record the same cameras.'
      )
    for cam, fr in ep['images'].items():
      if len(fr.shape) != 4 or fr.shape[-1] != 3:
        raise ValueError(f'{where[i]}: camera {cam!r} frames have shape {fr.shape}, expected (T, H, W, 3).')
      if fr.shape[0] != t:
        raise ValueError(
          f'{where[i]}: camera {cam!r} has {fr.shape[0]} frames but qpos has {t} steps; '
          'every camera needs one frame per step.'
        )
      size = tuple(fr.shape[1:3])
      if size0 is None:
        size0 = size
      elif size != size0:
        raise ValueError(
          f'{where[i]}: camera {cam!r} frames are {size[0]}x{size[1]} but earlier ones are '
          f'{size0[0]}x{size0[1]}; all cameras of a dataset must share one image size.'
        )
  return cams0 or ()


# The per-step arrays that must hold finite numbers: a NaN or an infinity in a state or an action turns the
# normalisation statistics, and with them every loss of training, into NaN.
FINITE_FIELDS = ('qpos', 'qvel', 'action', 'physics_qpos')


def first_non_finite(ep: Mapping[str, Any]) -> tuple[str, int, int, str] | None:
  """(field, step, dimension, 'NaN' | 'inf' | '-inf') of the earliest non-finite value among the
  FINITE_FIELDS an episode has (the earliest step; at one step, in FINITE_FIELDS order), or None.
  Vectorised: one np.isfinite over each array."""
  found = None
  for key in FINITE_FIELDS:
    if key not in ep:
      continue
    a = np.asarray(ep[key])
    if a.dtype.kind not in 'fc' or a.ndim == 0:
      continue
    flat = a.reshape(len(a), -1)
    bad = ~np.isfinite(flat)
    rows = bad.any(axis=1)
    if not rows.any():
      continue
    t = int(np.argmax(rows))
    if found is None or t < found[1]:
      d = int(np.argmax(bad[t]))
      v = flat[t, d]
      found = (key, t, d, 'NaN' if np.isnan(v) else ('inf' if v > 0 else '-inf'))
  return found


def check_finite(episodes: Sequence[Mapping[str, Any]], labels: Sequence[str], what_to_do: str) -> None:
  """Raises a ValueError naming the first episode (labels[i], e.g. 'episode 3 (file episode_3.hdf5)'),
  field and step where a state or an action is NaN or infinite; `what_to_do` ends the message."""
  for i, ep in enumerate(episodes):
    bad = first_non_finite(ep)
    if bad is not None:
      key, t, d, kind = bad
      raise ValueError(
        f'{labels[i]}: {key} has {kind} at step {t} (of {len(ep[key])}, dimension {d}); a dataset must '
        f'hold finite states and actions (one NaN makes every training loss NaN): {what_to_do}.'
      )


def image_size_of(episodes: Sequence[dict]) -> tuple[int, int] | None:
  for ep in episodes:
    for fr in ep['images'].values():
      return tuple(fr.shape[1:3])
  return None


def as_float(a: Any) -> np.ndarray:
  return np.asarray(a, np.float32)
