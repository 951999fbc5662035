"""Host input pipeline for recorded demonstrations: sample, read, decode and batch on the CPU (grain).

Generated demos are sampled in-graph from device-resident arrays (`act_jax.data.sample_batch`);
recorded ones hold their images on disk (a 50-episode 4-camera real dataset is 100+ GB), so here only
the normalised qpos/action live in memory and each sample reads its camera frames from the files.

Sampling is the original's (tonyzhaozh/act utils.py `EpisodicDataset.__getitem__`): one item per
episode per epoch in a shuffled order, `start_ts` uniform over the episode, qpos and images at
`start_ts`, the actions from `start_ts` (sim) or `max(0, start_ts - 1)` (real robot, `attrs['sim']`
False), zero-padded to the episode length (normalised afterwards) with an `is_pad` mask, the first
`chunk_size` kept. Sample g (= step * batch + slot) is a pure function of (seed, g): the episode is
element g % E of epoch g // E's permutation, start_ts is drawn from a generator seeded by (seed, g), so a
resumed run and any number of worker processes give the same batches.

The grain pipeline: MapDataset.range(first, last) of sample indices -> map(read one sample) ->
batch -> to_iter_dataset (read threads, prefetch buffer) -> mp_prefetch (worker processes).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Iterator, Sequence

import grain
import numpy as np

from act_jax import data as data_lib
from act_jax.datasets import episodes as episodes_lib


@dataclasses.dataclass
class HostEpisodes:
  """Episodes for host-side sampling: normalised states in memory, camera frames read on demand."""

  qpos: np.ndarray  # (E, T, 14) float32 normalised, zero beyond each episode's length
  action: np.ndarray  # (E, T, 14) float32 normalised
  lengths: np.ndarray  # (E,) int32
  action_pad: np.ndarray  # (14,) float32: the normalised zero action
  action_offsets: np.ndarray  # (E,) int32: 0 = actions from start_ts, 1 = from start_ts - 1 (real robot)
  frames: list[list[episodes_lib.Frames]]  # [episode][camera]

  @property
  def num_episodes(self) -> int:
    return len(self.lengths)


def host_episodes(
  episodes: Sequence[dict], stats: 'data_lib.NormStats', cameras: Sequence[str], action_offset: int = 0
) -> HostEpisodes:
  """Normalised, padded states of `episodes` + their frame sources for `cameras`.

  Each episode's action offset is 1 when it is a real-robot hdf5 episode (`sim` False), as the
  original reads it, else `action_offset` (config.data.action_offset).
  """
  ed = data_lib.stack_episodes(episodes, stats)
  offsets = np.array([1 if e.get('sim') is False else action_offset for e in episodes], np.int32)
  return HostEpisodes(
    qpos=np.asarray(ed.qpos),
    action=np.asarray(ed.action),
    lengths=np.asarray(ed.lengths),
    action_pad=np.asarray(ed.action_pad),
    action_offsets=offsets,
    frames=[[e['images'][c] for c in cameras] for e in episodes],
  )


def sample_index(g: int, seed: int, lengths: np.ndarray, mode: str = 'epoch') -> tuple[int, int]:
  """(episode, start_ts) of global sample g: a pure function of (seed, g)."""
  n = len(lengths)
  if mode == 'epoch':
    epoch, pos = divmod(int(g), n)
    ep = int(np.random.default_rng([seed, 0, epoch]).permutation(n)[pos])
  elif mode == 'uniform':
    ep = int(np.random.default_rng([seed, 1, int(g)]).integers(n))
  else:
    raise ValueError(f"episode_sampling must be 'epoch' or 'uniform', got {mode!r}.")
  t = int(np.random.default_rng([seed, 2, int(g)]).integers(lengths[ep]))  # np.random.choice(episode_len)
  return ep, t


def make_sample(data: HostEpisodes, ep: int, t: int, chunk_size: int) -> dict[str, np.ndarray]:
  """One training item of episode `ep` at start_ts `t` (the original's __getitem__, chunk kept)."""
  length = int(data.lengths[ep])
  start = max(0, t - int(data.action_offsets[ep]))
  k = start + np.arange(chunk_size)  # (K,)
  valid = k < length  # the original: is_pad[action_len:] = 1 with action_len = episode_len - start
  acts = data.action[ep, np.minimum(k, data.action.shape[1] - 1)]  # (K, 14)
  acts = np.where(valid[:, None], acts, data.action_pad[None]).astype(np.float32)
  out = {
    'qpos': data.qpos[ep, t],
    'actions': acts,
    'is_pad': ~valid,
    'episode': np.int32(ep),
    'timestep': np.int32(t),
  }
  if data.frames[ep]:
    out['images'] = np.stack([np.asarray(f[t], np.uint8) for f in data.frames[ep]])  # (N, H, W, 3)
  return out


class ReadSample(grain.transforms.Map):
  """Global sample index -> one item (runs in grain's worker processes; pickles with its episodes)."""

  def __init__(self, data: HostEpisodes, seed: int, chunk_size: int, mode: str = 'epoch'):
    self.data, self.seed, self.chunk_size, self.mode = data, seed, chunk_size, mode

  def map(self, g: int) -> dict[str, np.ndarray]:
    ep, t = sample_index(g, self.seed, self.data.lengths, self.mode)
    return make_sample(self.data, ep, t, self.chunk_size)


def collate(items: Sequence[dict]) -> dict[str, np.ndarray]:
  return {k: np.stack([it[k] for it in items]) for k in items[0]}


@dataclasses.dataclass(frozen=True)
class PipelineOptions:
  """worker processes (0: read in this process), read threads per process, batches buffered."""

  workers: int = 0
  threads: int = 2
  prefetch: int = 4


def default_options() -> PipelineOptions:
  """Workers: every core but the one driving the accelerator, up to 16; none below 4 cores, where
  the read threads of the training process are faster (bench data on the 2-core CPU box: 1010
  samples/s in process against 64 with one worker, hdf5, one 480x640 camera)."""
  cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else (os.cpu_count() or 1)
  return PipelineOptions(workers=0 if cores < 4 else min(16, cores - 1), threads=2, prefetch=4)


def options_from_config(data_config) -> PipelineOptions:
  """config.data.loader_workers (-1: `default_options`), loader_threads, loader_prefetch."""
  auto = default_options()
  workers = int(data_config.loader_workers)
  return PipelineOptions(
    workers=auto.workers if workers < 0 else workers,
    threads=int(data_config.loader_threads),
    prefetch=int(data_config.loader_prefetch),
  )


def batches(
  data: HostEpisodes,
  *,
  seed: int,
  batch_size: int,
  chunk_size: int,
  first_step: int,
  last_step: int,
  mode: str = 'epoch',
  options: PipelineOptions = PipelineOptions(),
) -> Iterator[dict[str, np.ndarray]]:
  """Batches for steps first_step..last_step-1 (each batch: 'qpos' (B, 14), 'actions' (B, K, 14),
  'is_pad' (B, K), 'images' (B, N, H, W, 3) uint8, 'episode', 'timestep')."""
  ds = grain.MapDataset.range(first_step * batch_size, last_step * batch_size)
  ds = ds.map(ReadSample(data, seed, chunk_size, mode)).batch(
    batch_size, drop_remainder=True, batch_fn=collate
  )
  it = ds.to_iter_dataset(
    grain.ReadOptions(num_threads=max(1, options.threads), prefetch_buffer_size=max(1, options.prefetch))
  )
  if options.workers > 0:
    it = it.mp_prefetch(
      grain.MultiprocessingOptions(
        num_workers=options.workers, per_worker_buffer_size=max(1, options.prefetch)
      )
    )
  return iter(it)


def reference_batch(
  data: HostEpisodes, *, seed: int, batch_size: int, chunk_size: int, step: int, mode: str = 'epoch'
) -> dict[str, np.ndarray]:
  """The batch of `step` read in this process without grain (validation batches, tests)."""
  g0 = step * batch_size
  return collate([ReadSample(data, seed, chunk_size, mode).map(g) for g in range(g0, g0 + batch_size)])


@dataclasses.dataclass
class RecordedData:
  """What `load_recorded_data` returns: the fields of `act_jax.data.LoadedData` with host episodes."""

  train: HostEpisodes
  val: HostEpisodes
  stats: 'data_lib.NormStats'
  train_ids: np.ndarray
  val_ids: np.ndarray
  task: str
  image_source: str  # 'images' | 'none'
  nq: int | None
  dataset: episodes_lib.RecordedDataset

  @property
  def sampled_ids(self) -> np.ndarray:
    """Dataset indices of the training episodes that are sampled: all of them (a training subset,
    `data.num_train_episodes`, is refused for recorded data)."""
    return self.train_ids


def load_recorded_data(
  dataset: episodes_lib.RecordedDataset,
  *,
  cameras: Sequence[str],
  image_size: tuple[int, int],
  chunk_size: int,
  seed: int = 0,
  train_ratio: float = 0.8,
  action_offset: int = 0,
) -> RecordedData:
  """Checks a recorded dataset against the config, splits it, normalises it (no frames are read)."""
  episodes = dataset.episodes
  missing = [c for c in cameras if c not in dataset.cameras]
  if missing:
    raise ValueError(
      f'{dataset.path}: the config asks for cameras {list(cameras)} but the episodes record '
      f'{list(dataset.cameras)}; set --config.model.camera_names to recorded cameras.'
    )
  if cameras and tuple(image_size) != tuple(dataset.image_size):
    h, w = dataset.image_size
    raise ValueError(
      f'{dataset.path}: images are {h}x{w} but the config asks for {image_size[0]}x{image_size[1]}; '
      f'pass --config.data.image_height={h} --config.data.image_width={w}.'
    )
  max_len = max(len(e['qpos']) for e in episodes)
  if chunk_size > max_len:
    raise ValueError(
      f'{dataset.path}: chunk_size {chunk_size} exceeds the longest episode ({max_len} steps); lower '
      '--config.model.chunk_size.'
    )
  train_ids, val_ids = data_lib.split_episodes(len(episodes), seed, train_ratio)
  stats = data_lib.compute_norm_stats([episodes[i] for i in train_ids])
  mk = lambda ids: host_episodes([episodes[i] for i in ids], stats, cameras, action_offset)
  return RecordedData(
    train=mk(train_ids),
    val=mk(val_ids),
    stats=stats,
    train_ids=train_ids,
    val_ids=val_ids,
    task=dataset.task,
    image_source='images' if cameras else 'none',
    nq=None,
    dataset=dataset,
  )
