"""The original ACT / ALOHA hdf5 episodes: a folder of `episode_<i>.hdf5`, read and written.

Layout followed (tonyzhaozh/act record_sim_episodes.py and utils.py; tonyzhaozh/aloha
record_episodes.py; MarkFzp/act-plus-plus utils.py for the compressed variant):
- root attribute `sim` (True: simulated, False: real robot; the original's loader then reads actions
  from max(0, start_ts - 1)); act-plus-plus adds `compress` (True: JPEG-compressed images);
- `/observations/qpos`, `/observations/qvel` (T, 14), optional `/observations/effort` (T, 14),
  `/action` (T, 14); the sim writer creates them without a dtype (float32, h5py's default);
- `/observations/images/<camera>`: (T, H, W, 3) uint8, one frame per chunk; compressed: (T, L) uint8
  rows, each a JPEG byte string zero-padded to the longest one, and `/compress_len` (num_cameras, T)
  their true lengths. act-plus-plus decodes a padded row as it is with `cv2.imdecode(row, 1)`, which
  gives the channels in the order of the array that `cv2.imencode` was given; PIL decodes JPEG as
  RGB, which is that order reversed, so the channels are flipped back here to give what the
  act-plus-plus loader gives.
Any number of cameras; episodes of different lengths in one folder. Our writer adds a root attribute
`task` (the scene, read back for evaluation; the original ignores unknown attributes).
"""

from __future__ import annotations

import io
import os
import re
from typing import Mapping

import h5py
import numpy as np
from PIL import Image

from act_jax.datasets import episodes as episodes_lib

STATE_DIM = 14
_EPISODE_RE = re.compile(r'^episode_(\d+)\.hdf5$')
# Written by experiments.export while an export runs, removed when its manifest is written.
EXPORT_PROGRESS = '_export_progress.json'
EXPORT_MANIFEST = 'export.json'

_OPEN: dict[tuple[int, str], h5py.File] = {}  # (pid, path) -> file open for reading in this process


def _open(path: str) -> h5py.File:
  key = (os.getpid(), path)
  f = _OPEN.get(key)
  if f is None or not f.id.valid:
    f = _OPEN[key] = h5py.File(path, 'r')
  return f


def decode_jpeg_row(row: np.ndarray) -> np.ndarray:
  """One zero-padded JPEG row -> (H, W, 3) uint8 in the channel order `cv2.imdecode` gives."""
  with Image.open(io.BytesIO(np.asarray(row, np.uint8).tobytes())) as im:
    rgb = np.asarray(im.convert('RGB'))
  return np.ascontiguousarray(rgb[..., ::-1])


def encode_jpeg(image: np.ndarray, quality: int = 50) -> bytes:
  """(H, W, 3) uint8 -> JPEG bytes as `cv2.imencode('.jpg', image, [IMWRITE_JPEG_QUALITY, q])` treats it
  (the array read as BGR), so that `decode_jpeg_row` gives the array back (up to JPEG loss)."""
  buf = io.BytesIO()
  Image.fromarray(np.ascontiguousarray(image[..., ::-1])).save(buf, format='JPEG', quality=quality)
  return buf.getvalue()


class Hdf5Frames(episodes_lib.Frames):
  """One camera's frames in an episode file, raw (T, H, W, 3) or JPEG rows (T, L)."""

  def __init__(self, path: str, key: str, shape: tuple[int, int, int, int], compressed: bool):
    self.path, self.key, self.shape, self.compressed = path, key, tuple(shape), compressed

  def frame(self, t: int) -> np.ndarray:
    row = _open(self.path)[self.key][t]
    if not self.compressed:
      return row
    return decode_jpeg_row(row)

  def read_all(self) -> np.ndarray:
    if not self.compressed:
      return _open(self.path)[self.key][()]
    return super().read_all()


def episode_files(folder: str) -> list[str]:
  """The `episode_<i>.hdf5` files of a folder, by episode number."""
  found = []
  for name in os.listdir(folder):
    m = _EPISODE_RE.match(name)
    if m:
      found.append((int(m.group(1)), os.path.join(folder, name)))
  return [p for _, p in sorted(found)]


def is_hdf5_folder(path: str) -> bool:
  return os.path.isdir(path) and bool(episode_files(path))


def _need(root: h5py.File, path: str, key: str):
  if key not in root:
    raise ValueError(
      f'{path}: no {key!r} dataset; an ACT episode file holds /observations/qpos, /observations/qvel, '
      '/observations/images/<camera> and /action.'
    )
  return root[key]


def read_episode(path: str) -> dict:
  """One episode file -> the episode dict (states in memory, images as lazy `Hdf5Frames`)."""
  try:
    root = h5py.File(path, 'r')
  except OSError as e:
    raise ValueError(
      f'{path}: not a readable HDF5 file ({e}); an ACT dataset folder holds episode_<i>.hdf5 files.'
    )
  with root:
    if 'sim' not in root.attrs:
      raise ValueError(
        f"{path}: no root attribute 'sim'; the original's loader needs it (True for simulated "
        'episodes, False for the real robot, whose actions are read one step early).'
      )
    sim = bool(root.attrs['sim'])
    compressed = bool(root.attrs.get('compress', False))
    ep = {
      'qpos': np.asarray(_need(root, path, '/observations/qpos')[()]),
      'action': np.asarray(_need(root, path, '/action')[()]),
      'sim': sim,
      'metadata': {'file': path, 'task': str(root.attrs.get('task', ''))},
    }
    for name in ('qvel', 'effort'):
      if f'/observations/{name}' in root:
        ep[name] = np.asarray(root[f'/observations/{name}'][()])
    images = {}
    if '/observations/images' in root:
      for cam, ds in root['/observations/images'].items():
        key = f'/observations/images/{cam}'
        if compressed:
          if ds.ndim != 2:
            raise ValueError(f'{path}: compressed camera {cam!r} has shape {ds.shape}, expected (T, bytes).')
          if ds.shape[0] == 0:
            raise ValueError(f'{path}: camera {cam!r} holds no frames.')
          try:
            h, w, _ = decode_jpeg_row(ds[0]).shape
          except Exception as e:  # PIL raises several types for a broken JPEG
            raise ValueError(f'{path}: camera {cam!r} frame 0 is not a JPEG image ({e}).') from e
          images[cam] = Hdf5Frames(path, key, (ds.shape[0], h, w, 3), True)
        else:
          if ds.dtype != np.uint8:
            raise ValueError(f'{path}: camera {cam!r} images are {ds.dtype}, expected uint8.')
          images[cam] = Hdf5Frames(path, key, ds.shape, False)
    ep['images'] = images
  return ep


def read_folder(folder: str) -> episodes_lib.RecordedDataset:
  """Every `episode_<i>.hdf5` of `folder` (any number of cameras, episodes of any length)."""
  if os.path.exists(os.path.join(folder, EXPORT_PROGRESS)):
    raise ValueError(
      f'{folder}: an export into this folder was interrupted ({EXPORT_PROGRESS} is there); rerun the '
      'same `python -m experiments.export` command to finish it.'
    )
  files = episode_files(folder)
  if not files:
    raise ValueError(f'{folder}: no episode_<i>.hdf5 files.')
  eps = [read_episode(p) for p in files]
  cams = episodes_lib.check_episodes(eps, STATE_DIM, files)
  sims = {e['sim'] for e in eps}
  if len(sims) > 1:
    real = [p for p, e in zip(files, eps) if not e['sim']]
    raise ValueError(
      f"{folder}: mixes simulated and real-robot episodes (attrs['sim'] False in {real[:3]}...); "
      'keep one kind per dataset folder.'
    )
  for e in eps:
    for k in ('qpos', 'action', 'qvel', 'effort'):
      if k in e:
        e[k] = episodes_lib.as_float(e[k])
  episodes_lib.check_finite(
    eps,
    [f'episode {_EPISODE_RE.match(os.path.basename(p)).group(1)} (file {p})' for p in files],
    'fix that file, or move it out of the folder to train without the episode',
  )
  tasks = {e['metadata']['task'] for e in eps}
  compressed = any(getattr(f, 'compressed', False) for e in eps for f in e['images'].values())
  return episodes_lib.RecordedDataset(
    path=folder,
    format='hdf5',
    version='act-plus-plus compressed' if compressed else 'act',
    task=tasks.pop() if len(tasks) == 1 else '',
    cameras=cams,
    image_size=episodes_lib.image_size_of(eps),
    episodes=eps,
    sim=sims.pop(),
  )


def write_episode(
  path: str,
  *,
  qpos: np.ndarray,
  qvel: np.ndarray,
  action: np.ndarray,
  images: Mapping[str, np.ndarray],
  sim: bool = True,
  effort: np.ndarray | None = None,
  task: str = '',
  compress_quality: int | None = None,
) -> None:
  """Writes one episode in the original layout, atomically (a temporary name, then renamed to `path`).

  As tonyzhaozh/act record_sim_episodes.py: float32 state datasets (created without a dtype), images
  (T, H, W, 3) uint8 chunked one frame per chunk. `compress_quality`: JPEG rows as act-plus-plus writes
  them (zero-padded to the longest, `/compress_len`, root attribute `compress`).
  """
  t_len = len(action)
  tmp = os.path.join(os.path.dirname(path) or '.', f'.{os.path.basename(path)}.tmp')
  with h5py.File(tmp, 'w', rdcc_nbytes=1024**2 * 2) as root:
    root.attrs['sim'] = bool(sim)
    if task:
      root.attrs['task'] = task
    obs = root.create_group('observations')
    img = obs.create_group('images')
    if compress_quality is None:
      for cam, frames in images.items():
        frames = np.asarray(frames, np.uint8)
        d = img.create_dataset(cam, frames.shape, dtype='uint8', chunks=(1,) + frames.shape[1:])
        d[...] = frames
    else:
      root.attrs['compress'] = True
      rows = {
        cam: [encode_jpeg(f, compress_quality) for f in np.asarray(fr, np.uint8)]
        for cam, fr in images.items()
      }
      pad = max((len(r) for rs in rows.values() for r in rs), default=0)
      lens = np.zeros((len(rows), t_len), np.float32)
      for c, (cam, rs) in enumerate(rows.items()):
        arr = np.zeros((t_len, pad), np.uint8)
        for t, r in enumerate(rs):
          arr[t, : len(r)] = np.frombuffer(r, np.uint8)
          lens[c, t] = len(r)
        img.create_dataset(cam, arr.shape, dtype='uint8', chunks=(1, pad))[...] = arr
      root.create_dataset('compress_len', lens.shape, dtype='float32')[...] = lens
    obs.create_dataset('qpos', (t_len, STATE_DIM), dtype='float32')[...] = qpos
    obs.create_dataset('qvel', (t_len, STATE_DIM), dtype='float32')[...] = qvel
    if effort is not None:
      obs.create_dataset('effort', (t_len, STATE_DIM), dtype='float32')[...] = effort
    root.create_dataset('action', (t_len, STATE_DIM), dtype='float32')[...] = action
  os.replace(tmp, path)


def episode_path(folder: str, index: int) -> str:
  return os.path.join(folder, f'episode_{index}.hdf5')
