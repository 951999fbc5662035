"""LeRobotDataset roots: read codebase v2.0 / v2.1 / v3.0, write v3.0.

Layout followed (huggingface/lerobot src/lerobot/datasets/: lerobot_dataset.py, utils.py,
video_utils.py; codebase v2.1 and v3.0):
- `meta/info.json`: `codebase_version`, `fps`, `features` (name -> dtype, shape, names; video features
  have dtype 'video' and an `info` block), `total_episodes`, `total_frames`, `chunks_size`, `splits`,
  and the path templates `data_path` / `video_path`.
- v2.x: one parquet per episode (`data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`),
  one mp4 per episode and camera (`videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`),
  `meta/episodes.jsonl` and `meta/tasks.jsonl`; an episode's frames start at timestamp 0 of its video.
- v3.0: many episodes per file (`data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`,
  `videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`); episode metadata as parquet
  under `meta/episodes/` (`episode_index`, `length`, `tasks`, `data/chunk_index`, `data/file_index`,
  `dataset_from_index`, `dataset_to_index`, and per video key `videos/<key>/chunk_index`, `file_index`,
  `from_timestamp`, `to_timestamp`), `meta/tasks.parquet` (index `task`, column `task_index`),
  `meta/stats.json`.
- frame columns: `observation.state` (qpos), `action`, `timestamp` (s, from the episode's start),
  `frame_index`, `episode_index`, `index`, `task_index`; optional `observation.velocity` (qvel) and
  `observation.effort`. Camera `observation.images.<name>`: dtype 'video' is decoded from the mp4 at
  from_timestamp + timestamp (the frame nearest to it, which must lie within `TOLERANCE_S`, lerobot's
  default tolerance_s), dtype 'image' is an encoded image stored in the parquet.
Our writer puts one episode per data file and per video file (v3.0 lets every episode name its own
files; lerobot's writer packs files up to a size), which makes export resumable episode by episode.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fractions
import glob
import io
import json
import os
import threading
from typing import Iterator, Mapping, Sequence

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from act_jax.datasets import episodes as episodes_lib

VERSIONS = ('v2.0', 'v2.1', 'v3.0')
STATE_DIM = 14
TOLERANCE_S = 1e-4  # lerobot's default tolerance between a query timestamp and the decoded frame's
CAMERA_PREFIX = 'observation.images.'
CHUNKS_SIZE = 1000
V3_DATA_PATH = 'data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet'
V3_VIDEO_PATH = 'videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4'
EXPORT_PROGRESS = '_export_progress.json'


def is_lerobot_root(path: str) -> bool:
  return os.path.isfile(os.path.join(path, 'meta', 'info.json'))


# --------------------------------------------------------------------------- video decoding

# (pid, thread, path) -> a decoder of this process and thread (a decoder is not shared between threads)
_VIDEOS: dict[tuple[int, int, str], '_VideoState'] = {}


@dataclasses.dataclass
class _VideoState:
  container: av.container.InputContainer
  stream: av.video.stream.VideoStream
  frames: Iterator = None  # the running decode iterator
  last: tuple[float, np.ndarray] | None = None  # (time, rgb) of the frame decoded last


def _video(path: str) -> _VideoState:
  key = (os.getpid(), threading.get_ident(), path)
  st = _VIDEOS.get(key)
  if st is None:
    c = av.open(path)
    st = _VIDEOS[key] = _VideoState(container=c, stream=c.streams.video[0])
  return st


def _decode_at(path: str, ts: float, tolerance: float) -> np.ndarray:
  """The frame of video `path` nearest to time `ts` (s), which must lie within `tolerance`."""
  st = _video(path)
  if st.last is None or not (st.last[0] - tolerance <= ts <= st.last[0] + 1.0):
    st.container.seek(max(0, int(ts / st.stream.time_base)), stream=st.stream, backward=True, any_frame=False)
    st.frames, st.last = st.container.decode(st.stream), None
  prev = st.last
  if prev is not None and abs(prev[0] - ts) <= tolerance:
    return prev[1]
  for frame in st.frames:
    cur = (float(frame.pts * st.stream.time_base), None)
    if cur[0] < ts - tolerance:
      prev = (cur[0], None)
      continue
    cur = (cur[0], frame.to_ndarray(format='rgb24'))
    st.last = cur
    if abs(cur[0] - ts) <= tolerance:
      return cur[1]
    break
  nearest = st.last[0] if st.last is not None else (prev[0] if prev else float('nan'))
  raise ValueError(
    f'{path}: no frame within {tolerance} s of timestamp {ts:.6f} s (nearest decoded {nearest:.6f} s); '
    'the video and its parquet timestamps disagree.'
  )


def video_frame_times(path: str) -> tuple[int, float, float]:
  """(number of frames, first frame time, frame rate) of a video, from its container header."""
  with av.open(path) as c:
    s = c.streams.video[0]
    rate = float(s.average_rate or s.guessed_rate or 0)
    n = s.frames
    start = float((s.start_time or 0) * s.time_base)
    if n <= 0:  # no frame count in the header: count the packets
      n = sum(1 for p in c.demux(s) if p.size)
  return n, start, rate


class VideoFrames(episodes_lib.Frames):
  """One camera's frames of one episode, decoded from its mp4 at the frame timestamps."""

  def __init__(
    self, path: str, timestamps: np.ndarray, size: tuple[int, int], tolerance: float = TOLERANCE_S
  ):
    self.path, self.timestamps, self.tolerance = path, np.asarray(timestamps, np.float64), tolerance
    self.shape = (len(self.timestamps), int(size[0]), int(size[1]), 3)

  def frame(self, t: int) -> np.ndarray:
    return _decode_at(self.path, float(self.timestamps[t]), self.tolerance)


class EncodedImageFrames(episodes_lib.Frames):
  """Frames stored in the parquet as encoded images (dtype 'image')."""

  def __init__(self, path: str, blobs: Sequence[bytes], size: tuple[int, int]):
    self.path, self.blobs = path, list(blobs)
    self.shape = (len(self.blobs), int(size[0]), int(size[1]), 3)

  def frame(self, t: int) -> np.ndarray:
    with Image.open(io.BytesIO(self.blobs[t])) as im:
      return np.asarray(im.convert('RGB'))


# --------------------------------------------------------------------------- reading


def _camera(key: str) -> str:
  return key[len(CAMERA_PREFIX) :] if key.startswith(CAMERA_PREFIX) else key


def _column(table: pa.Table, name: str, where: str) -> np.ndarray:
  if name not in table.column_names:
    raise ValueError(f'{where}: no {name!r} column; a LeRobot frame table has {STATE_COLUMNS}.')
  col = table.column(name).combine_chunks()
  if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
    vals = col.flatten().to_numpy(zero_copy_only=False)
    return vals.reshape(len(col), -1) if len(col) else vals.reshape(0, 0)
  return col.to_numpy(zero_copy_only=False)


STATE_COLUMNS = ['observation.state', 'action', 'timestamp', 'frame_index', 'episode_index']


def _read_jsonl(path: str) -> list[dict]:
  if not os.path.exists(path):
    raise ValueError(f'{path}: missing; a LeRobot v2.x root holds meta/episodes.jsonl and meta/tasks.jsonl.')
  try:
    with open(path, encoding='utf-8') as f:
      return [json.loads(line) for line in f if line.strip()]
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(f'{path}: not valid JSON lines ({e}); restore it from a copy of the dataset.') from e


def _episode_rows(root: str, version: str) -> list[dict]:
  """Per-episode metadata rows, sorted by episode_index."""
  if version.startswith('v2'):
    rows = _read_jsonl(os.path.join(root, 'meta', 'episodes.jsonl'))
  else:
    files = sorted(glob.glob(os.path.join(root, 'meta', 'episodes', '*', '*.parquet')))
    if not files:
      raise ValueError(
        f'{root}/meta/episodes: no episode metadata parquet; a v3.0 root holds meta/episodes/chunk-*/file-*.parquet.'
      )
    rows = [r for f in files for r in pq.read_table(f).to_pylist()]
  return sorted(rows, key=lambda r: int(r['episode_index']))


def _tasks(root: str, version: str) -> dict[int, str]:
  if version.startswith('v2'):
    return {int(r['task_index']): r['task'] for r in _read_jsonl(os.path.join(root, 'meta', 'tasks.jsonl'))}
  path = os.path.join(root, 'meta', 'tasks.parquet')
  if not os.path.exists(path):
    return {}
  df = pd.read_parquet(path)
  if 'task' in df.columns:
    return {int(i): t for i, t in zip(df['task_index'], df['task'])}
  return {int(i): t for t, i in zip(df.index, df['task_index'])}


def read_root(root: str) -> episodes_lib.RecordedDataset:
  """Every episode of a LeRobot dataset root (states in memory, camera frames lazy)."""
  if os.path.exists(os.path.join(root, EXPORT_PROGRESS)):
    raise ValueError(
      f'{root}: an export into this folder was interrupted ({EXPORT_PROGRESS} is there); rerun the '
      'same `python -m experiments.export` command to finish it.'
    )
  info_path = os.path.join(root, 'meta', 'info.json')
  try:
    with open(info_path, encoding='utf-8') as f:
      info = json.load(f)
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(
      f'{info_path}: not valid JSON ({e}); the dataset\'s metadata is damaged: restore meta/info.json '
      'from a copy of the dataset (or export it again).'
    ) from e
  version = info.get('codebase_version')
  if version not in VERSIONS:
    raise ValueError(
      f'{info_path}: codebase_version {version!r} is not one this reader knows ({", ".join(VERSIONS)}); '
      "convert the dataset with lerobot's converter to v3.0."
    )
  for key in ('fps', 'features', 'data_path'):
    if key not in info:
      raise ValueError(f'{info_path}: no {key!r} entry; the file is not a LeRobot info.json.')
  fps = float(info['fps'])
  feats = info['features']
  cams = {
    k: f for k, f in feats.items() if f.get('dtype') in ('video', 'image') and len(f.get('shape', ())) == 3
  }

  def hw(k):  # features store (H, W, C) with names ['height', 'width', 'channels'] (older: C, H, W)
    shape, names = list(feats[k]['shape']), list(feats[k].get('names') or [])
    if names[:1] in (['channels'], ['channel']) or shape[0] == 3 and shape[-1] != 3:
      return shape[1], shape[2]
    return shape[0], shape[1]

  rows = _episode_rows(root, version)
  tasks = _tasks(root, version)
  chunks = int(info.get('chunks_size', CHUNKS_SIZE))
  tables: dict[str, pa.Table] = {}
  eps, where = [], []
  for row in rows:
    e = int(row['episode_index'])
    if version.startswith('v2'):
      data_rel = info['data_path'].format(episode_chunk=e // chunks, episode_index=e)
    else:
      data_rel = info['data_path'].format(
        chunk_index=int(row['data/chunk_index']), file_index=int(row['data/file_index'])
      )
    data_path = os.path.join(root, data_rel)
    if data_path not in tables:
      if not os.path.exists(data_path):
        raise ValueError(f'{data_path}: missing (episode {e} of {root}).')
      cols = [c for c in pq.read_schema(data_path).names if c not in cams or feats[c]['dtype'] == 'image']
      tables[data_path] = pq.read_table(data_path, columns=cols)
    table = tables[data_path]
    ep_col = _column(table, 'episode_index', data_path)
    sel = table.filter(pa.array(ep_col == e))
    order = np.argsort(_column(sel, 'frame_index', data_path), kind='stable')
    sel = sel.take(pa.array(order))
    if sel.num_rows == 0:
      raise ValueError(f'{data_path}: holds no frames of episode {e}.')
    ts = _column(sel, 'timestamp', data_path).astype(np.float64)
    ep = {
      'qpos': _column(sel, 'observation.state', data_path),
      'action': _column(sel, 'action', data_path),
      'sim': None,
      'metadata': {'file': data_path, 'episode_index': e, 'tasks': list(row.get('tasks') or [])},
    }
    for name, col in (('qvel', 'observation.velocity'), ('effort', 'observation.effort')):
      if col in sel.column_names:
        ep[name] = _column(sel, col, data_path)
    images = {}
    for k, f in cams.items():
      if f['dtype'] == 'image':
        blobs = [b['bytes'] if isinstance(b, dict) else b for b in sel.column(k).to_pylist()]
        images[_camera(k)] = EncodedImageFrames(data_path, blobs, hw(k))
        continue
      if version.startswith('v2'):
        vrel = info['video_path'].format(episode_chunk=e // chunks, video_key=k, episode_index=e)
        from_ts = 0.0
      else:
        vrel = info['video_path'].format(
          video_key=k,
          chunk_index=int(row[f'videos/{k}/chunk_index']),
          file_index=int(row[f'videos/{k}/file_index']),
        )
        from_ts = float(row[f'videos/{k}/from_timestamp'])
      vpath = os.path.join(root, vrel)
      if not os.path.exists(vpath):
        raise ValueError(f'{vpath}: missing (camera {_camera(k)!r} of episode {e}).')
      n, start, rate = video_frame_times(vpath)
      last = start + (n - 1) / rate if n and rate else start - 1.0
      need = from_ts + ts[-1]
      if need > last + TOLERANCE_S:
        raise ValueError(
          f'{vpath}: the video ends at {last:.4f} s ({n} frames) but {data_path} needs episode {e} '
          f'up to {need:.4f} s ({len(ts)} frames); the video is shorter than its parquet.'
        )
      images[_camera(k)] = VideoFrames(vpath, from_ts + ts, hw(k))
    ep['images'] = images
    eps.append(ep)
    where.append(f'{data_path} (episode {e})')
  if not eps:
    raise ValueError(f'{root}: the LeRobot dataset holds no episodes.')
  cams_common = episodes_lib.check_episodes(eps, STATE_DIM, where)
  for ep in eps:
    for k in ('qpos', 'action', 'qvel', 'effort'):
      if k in ep:
        ep[k] = episodes_lib.as_float(ep[k])
  episodes_lib.check_finite(
    eps,
    [f'episode {e["metadata"]["episode_index"]} (file {e["metadata"]["file"]})' for e in eps],
    're-record or repair that episode, or convert the dataset without it',
  )
  names = sorted({t for e in eps for t in e['metadata']['tasks']} or set(tasks.values()))
  return episodes_lib.RecordedDataset(
    path=root,
    format='lerobot',
    version=version,
    task=names[0] if len(names) == 1 else '',
    cameras=cams_common,
    image_size=episodes_lib.image_size_of(eps),
    episodes=eps,
    sim=None,
    fps=fps,
  )


# --------------------------------------------------------------------------- writing (v3.0)


def pick_codec(preferred: Sequence[str] = ('libsvtav1', 'libx264')) -> str:
  for name in preferred:
    if name in av.codecs_available:
      return name
  raise ValueError(f'none of the video encoders {list(preferred)} is in this PyAV build.')


@contextlib.contextmanager
def _quiet_encoder(codec: str) -> Iterator[None]:
  """Around an encode: SVT-AV1 (libsvtav1) prints its banner, configuration and warnings (some 25 lines)
  to stderr for every encoder it starts, past FFmpeg's and PyAV's logging; its SVT_LOG variable set to 1
  keeps only its errors. SVT-AV1 reads it when the process's first encoder starts (every AV1 encode of
  this project runs here). A SVT_LOG the user set is left as it is."""
  if codec != 'libsvtav1' or 'SVT_LOG' in os.environ:
    yield
    return
  os.environ['SVT_LOG'] = '1'  # errors only
  try:
    yield
  finally:
    os.environ.pop('SVT_LOG', None)


def encode_video(path: str, frames: np.ndarray, fps: int, codec: str, crf: int = 30, gop: int = 2) -> None:
  """(T, H, W, 3) uint8 -> mp4 at `path` (yuv420p, frame i at i / fps), written to a temporary name first.

  Defaults as lerobot's encode_video_frames: yuv420p, GOP 2, CRF 30. The encoder's own log output
  (SVT-AV1's banner) is silenced, errors excepted.
  """
  tmp = os.path.join(os.path.dirname(path), f'.{os.path.basename(path)}.tmp.mp4')
  t, h, w, _ = frames.shape
  with _quiet_encoder(codec), av.open(tmp, 'w') as out:
    s = out.add_stream(codec, rate=fps)
    s.width, s.height, s.pix_fmt = w, h, 'yuv420p'
    s.time_base = fractions.Fraction(1, fps)
    s.options = (
      {'crf': str(crf), 'g': str(gop)}
      if codec != 'libsvtav1'
      else {'crf': str(crf), 'g': str(gop), 'preset': '8'}
    )
    for i in range(t):
      # converted here: left to the encoder, PyAV 18 loses the chroma of rgb24 frames
      vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frames[i]), format='rgb24').reformat(
        format='yuv420p'
      )
      vf.pts = i
      for p in s.encode(vf):
        out.mux(p)
    for p in s.encode():
      out.mux(p)
  os.replace(tmp, path)


def _fsl(a: np.ndarray) -> pa.Array:
  a = np.asarray(a, np.float32)
  return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])


def v3_file_of(episode: int) -> tuple[int, int]:
  """(chunk_index, file_index) of an episode's files (one episode per file)."""
  return divmod(episode, CHUNKS_SIZE)


def write_episode(
  root: str,
  episode: int,
  *,
  first_index: int,
  qpos: np.ndarray,
  qvel: np.ndarray,
  action: np.ndarray,
  images: Mapping[str, np.ndarray],
  fps: int,
  codec: str,
  crf: int = 30,
) -> None:
  """Writes one episode's parquet and videos under their final names (each through a temporary one).

  `first_index`: the global frame index of the episode's first frame (the `index` column).
  """
  chunk, file = v3_file_of(episode)
  t_len = len(action)
  for cam, frames in images.items():
    key = CAMERA_PREFIX + cam
    vpath = os.path.join(root, V3_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file))
    os.makedirs(os.path.dirname(vpath), exist_ok=True)
    encode_video(vpath, np.asarray(frames, np.uint8), fps, codec, crf)
  table = pa.table(
    {
      'observation.state': _fsl(qpos),
      'observation.velocity': _fsl(qvel),
      'action': _fsl(action),
      'timestamp': pa.array(np.arange(t_len, dtype=np.float32) / np.float32(fps)),
      'frame_index': pa.array(np.arange(t_len, dtype=np.int64)),
      'episode_index': pa.array(np.full(t_len, episode, np.int64)),
      'index': pa.array(first_index + np.arange(t_len, dtype=np.int64)),
      'task_index': pa.array(np.zeros(t_len, np.int64)),
    }
  )
  dpath = os.path.join(root, V3_DATA_PATH.format(chunk_index=chunk, file_index=file))
  os.makedirs(os.path.dirname(dpath), exist_ok=True)
  tmp = os.path.join(os.path.dirname(dpath), f'.{os.path.basename(dpath)}.tmp')
  pq.write_table(table, tmp)
  os.replace(tmp, dpath)


def episode_complete(root: str, episode: int, cameras: Sequence[str]) -> bool:
  chunk, file = v3_file_of(episode)
  paths = [V3_DATA_PATH.format(chunk_index=chunk, file_index=file)] + [
    V3_VIDEO_PATH.format(video_key=CAMERA_PREFIX + c, chunk_index=chunk, file_index=file) for c in cameras
  ]
  return all(os.path.exists(os.path.join(root, p)) for p in paths)


def _stats(x: np.ndarray) -> dict:
  x = np.asarray(x, np.float64)
  return {
    'mean': x.mean(0).tolist(),
    'std': x.std(0).tolist(),
    'min': x.min(0).tolist(),
    'max': x.max(0).tolist(),
    'count': [len(x)],
  }


def write_meta(
  root: str,
  *,
  lengths: Sequence[int],
  task: str,
  cameras: Sequence[str],
  image_size: tuple[int, int],
  fps: int,
  codec: str,
  states: Mapping[str, np.ndarray],
  image_stats: Mapping[str, dict],
) -> None:
  """meta/episodes, meta/tasks.parquet, meta/stats.json, then meta/info.json (the manifest) last.

  `states`: 'observation.state', 'observation.velocity', 'action' over all frames (N, 14), for stats.
  """
  meta = os.path.join(root, 'meta')
  os.makedirs(os.path.join(meta, 'episodes', 'chunk-000'), exist_ok=True)
  h, w = image_size
  rows, start = [], 0
  for e, n in enumerate(lengths):
    chunk, file = v3_file_of(e)
    r = {
      'episode_index': e,
      'tasks': [task],
      'length': int(n),
      'data/chunk_index': chunk,
      'data/file_index': file,
      'dataset_from_index': start,
      'dataset_to_index': start + int(n),
      'meta/episodes/chunk_index': 0,
      'meta/episodes/file_index': 0,
    }
    for c in cameras:
      k = CAMERA_PREFIX + c
      r.update(
        {
          f'videos/{k}/chunk_index': chunk,
          f'videos/{k}/file_index': file,
          f'videos/{k}/from_timestamp': 0.0,
          f'videos/{k}/to_timestamp': float(n) / fps,
        }
      )
    rows.append(r)
    start += int(n)

  def atomic_parquet(df_or_table, path):
    tmp = path + '.tmp'
    if isinstance(df_or_table, pd.DataFrame):
      df_or_table.to_parquet(tmp)
    else:
      pq.write_table(df_or_table, tmp)
    os.replace(tmp, path)

  atomic_parquet(pa.Table.from_pylist(rows), os.path.join(meta, 'episodes', 'chunk-000', 'file-000.parquet'))
  atomic_parquet(
    pd.DataFrame({'task_index': [0]}, index=pd.Index([task], name='task')),
    os.path.join(meta, 'tasks.parquet'),
  )
  stats = {k: _stats(v) for k, v in states.items()}
  stats.update({CAMERA_PREFIX + c: s for c, s in image_stats.items()})
  vec = lambda names: {'dtype': 'float32', 'shape': [STATE_DIM], 'names': names}
  joint_names = [
    f'{side}_{j}'
    for side in ('left', 'right')
    for j in ('waist', 'shoulder', 'elbow', 'forearm_roll', 'wrist_angle', 'wrist_rotate', 'gripper')
  ]
  features = {
    'observation.state': vec(joint_names),
    'observation.velocity': vec(joint_names),
    'action': vec(joint_names),
  }
  for c in cameras:
    features[CAMERA_PREFIX + c] = {
      'dtype': 'video',
      'shape': [h, w, 3],
      'names': ['height', 'width', 'channels'],
      'info': {
        'video.height': h,
        'video.width': w,
        'video.codec': {'libsvtav1': 'av1', 'libx264': 'h264'}.get(codec, codec),
        'video.pix_fmt': 'yuv420p',
        'video.is_depth_map': False,
        'video.fps': fps,
        'video.channels': 3,
        'has_audio': False,
      },
    }
  for k, dt in (
    ('timestamp', 'float32'),
    ('frame_index', 'int64'),
    ('episode_index', 'int64'),
    ('index', 'int64'),
    ('task_index', 'int64'),
  ):
    features[k] = {'dtype': dt, 'shape': [1], 'names': None}
  info = {
    'codebase_version': 'v3.0',
    'robot_type': 'aloha',
    'total_episodes': len(lengths),
    'total_frames': int(sum(lengths)),
    'total_tasks': 1,
    'chunks_size': CHUNKS_SIZE,
    'data_files_size_in_mb': 100,
    'video_files_size_in_mb': 500,
    'fps': fps,
    'splits': {'train': f'0:{len(lengths)}'},
    'data_path': V3_DATA_PATH,
    'video_path': V3_VIDEO_PATH if cameras else None,
    'features': features,
  }
  for name, obj in (('stats.json', stats), ('info.json', info)):
    tmp = os.path.join(meta, name + '.tmp')
    with open(tmp, 'w') as f:
      json.dump(obj, f, indent=2)
    os.replace(tmp, os.path.join(meta, name))
