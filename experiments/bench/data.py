"""Host input pipeline throughput for recorded datasets, against the train step's consumption rate.

  python -m experiments.bench data --dataset=DIR [--workers=0,2,4] [--cameras=2] [--batches=20]
      [--config=tiny|paper|aloha_real|PATH] [--train_steps=5] [--out=results.json]
  python -m experiments.bench data --make=hdf5,lerobot --episodes=4 --length=100 --cameras=4 \
      --image_size=480x640   (writes synthetic datasets of that shape to a temporary folder first)

For each dataset (format), camera count (the first N recorded cameras) and worker count it times
`--batches` batches of `act_jax.input_pipeline.batches` after the first one (worker start-up left
out) and prints samples/s. Then it builds the config's model for the same cameras and image size and
times the jitted train step on a host batch (host -> device copy included, back to back as the
training loop runs it): its consumption rate is batch / step time, and `pipeline / step` >= 1 means no
step waits on data.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import shutil
import tempfile
import time
from typing import Sequence

import jax
import numpy as np
from absl import flags

from act_jax import datasets
from act_jax import input_pipeline as ip
from act_jax import train as train_lib
from act_jax.datasets import hdf5, lerobot
from envs_mjx import constants
from experiments.lib import cli


def define_flags() -> None:
  flags.DEFINE_string('dataset', '', 'hdf5 folder or LeRobot root (comma-separated for several)')
  flags.DEFINE_string('make', '', 'write synthetic datasets of these formats (hdf5,lerobot) and time them')
  flags.DEFINE_integer('episodes', 4, '--make: episodes')
  flags.DEFINE_integer('length', 100, '--make: steps per episode')
  flags.DEFINE_string('image_size', '480x640', '--make: HxW')
  flags.DEFINE_string('cameras', '', 'camera counts to time (default: all recorded cameras)')
  flags.DEFINE_string('workers', '0,1,2', 'worker process counts to time')
  flags.DEFINE_integer('threads', 2, 'read threads per worker')
  flags.DEFINE_integer('batch_size', 8, 'batch size')
  flags.DEFINE_integer('batches', 20, 'batches timed per row (after the first)')
  flags.DEFINE_string('config', 'tiny', 'config for the train step (preset name or file)')
  flags.DEFINE_integer('train_steps', 5, 'train steps timed (0: skip the train step)')
  flags.DEFINE_string('out', '', 'also write the rows as JSON here')


_CAM_NAMES = ('cam_high', 'cam_low', 'cam_left_wrist', 'cam_right_wrist', 'top', 'angle')


def _load_config(name: str):
  if os.path.isfile(name):
    spec = importlib.util.spec_from_file_location('bench_data_config', name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()
  try:
    return importlib.import_module(f'experiments.configs.{name}').get_config()
  except ModuleNotFoundError as e:
    raise ValueError(f'--config {name!r} is neither a file nor a preset in experiments/configs/.') from e


def make_synthetic(root: str, fmts: Sequence[str], episodes: int, length: int, n_cam: int, hw) -> list[str]:
  """Writes synthetic recorded datasets (smooth moving pictures, random states); returns their paths."""

  rng = np.random.default_rng(0)
  cams = _CAM_NAMES[:n_cam]
  y, x = np.mgrid[: hw[0], : hw[1]]
  eps = []
  for e in range(episodes):
    t = np.arange(length)[:, None, None, None]
    img = {
      c: np.clip(
        128
        + 90 * np.sin(0.02 * y[None, ..., None] + 0.03 * x[None, ..., None] + 0.1 * t + np.arange(3) + j + e),
        0,
        255,
      ).astype(np.uint8)
      for j, c in enumerate(cams)
    }
    eps.append(
      dict(
        qpos=rng.normal(size=(length, 14)).astype(np.float32),
        qvel=rng.normal(size=(length, 14)).astype(np.float32),
        action=rng.normal(size=(length, 14)).astype(np.float32),
        images=img,
      )
    )
  paths = []
  for fmt in fmts:
    out = os.path.join(root, fmt)
    os.makedirs(out)
    if fmt == 'hdf5':
      for e, ep in enumerate(eps):
        hdf5.write_episode(hdf5.episode_path(out, e), sim=False, **ep)
    elif fmt == 'hdf5-jpeg':
      for e, ep in enumerate(eps):
        hdf5.write_episode(hdf5.episode_path(out, e), sim=False, compress_quality=50, **ep)
    elif fmt == 'lerobot':
      codec = lerobot.pick_codec()
      for e, ep in enumerate(eps):
        lerobot.write_episode(out, e, first_index=e * length, fps=50, codec=codec, **ep)
      lerobot.write_meta(
        out,
        lengths=[length] * episodes,
        task='synthetic',
        cameras=cams,
        image_size=hw,
        fps=50,
        codec=codec,
        states={'action': np.concatenate([ep['action'] for ep in eps])},
        image_stats={},
      )
    else:
      raise ValueError(f'--make takes hdf5, hdf5-jpeg, lerobot; got {fmt!r}.')
    paths.append(out)
  return paths


def time_pipeline(data, cams: int, workers: int, threads: int, batch: int, batches: int, chunk: int) -> float:
  """samples/s of the pipeline over `batches` batches after the first."""

  sub = ip.HostEpisodes(**{**data.__dict__, 'frames': [f[:cams] for f in data.frames]})
  it = ip.batches(
    sub,
    seed=0,
    batch_size=batch,
    chunk_size=chunk,
    first_step=0,
    last_step=batches + 1,
    options=ip.PipelineOptions(workers=workers, threads=threads, prefetch=4),
  )
  next(it)
  t = time.perf_counter()
  n = sum(1 for _ in it)
  rate = n * batch / (time.perf_counter() - t)
  it.close()  # stops the worker processes
  return rate


def time_train_step(config, batch: dict, steps: int) -> float:
  """Seconds per train step on a host batch (copied to the device each call), back to back."""

  mesh = train_lib.make_mesh()
  state = train_lib.replicate(train_lib.create_train_state(config, jax.random.PRNGKey(0)), mesh)
  step = train_lib.jit_train_step(train_lib.make_train_step(config, mesh=mesh), mesh, batch_input=True)
  rng = jax.random.PRNGKey(1)
  state, m = step(state, batch, rng)  # compile
  jax.block_until_ready(m)
  t = time.perf_counter()
  for _ in range(steps):
    state, m = step(state, batch, rng)
  jax.block_until_ready(m)
  return (time.perf_counter() - t) / steps


def main(argv: Sequence[str]) -> None:
  cli.no_positional(argv)
  f = flags.FLAGS
  tmp = None
  paths = [p for p in f.dataset.split(',') if p]
  if f.make:
    tmp = tempfile.mkdtemp(prefix='bench_data_')
    n_cam = max(int(c) for c in f.cameras.split(',')) if f.cameras else 1
    hw = constants.parse_image_size(f.image_size)
    t = time.perf_counter()
    paths += make_synthetic(tmp, f.make.split(','), f.episodes, f.length, n_cam, hw)
    print(
      f'wrote synthetic {f.make} ({f.episodes} x {f.length} steps, {n_cam} cameras {hw[0]}x{hw[1]}) in {time.perf_counter() - t:.1f} s',
      flush=True,
    )
  if not paths:
    raise ValueError('pass --dataset=DIR (an hdf5 folder or LeRobot root) or --make=hdf5,lerobot.')
  workers = [int(w) for w in f.workers.split(',') if w]
  cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()
  rows = []
  step_rates: dict[tuple, float] = {}
  try:
    print(
      f'bench data: {cores} CPU cores, accelerator {jax.devices()[0].device_kind}, batch {f.batch_size}',
      flush=True,
    )
    print(
      f'{"format":<30}{"cams":>5}{"HxW":>10}{"workers":>8}{"samples/s":>11}{"step samples/s":>16}{"pipeline/step":>15}'
    )
    for path in paths:
      ds = datasets.open_dataset(path)
      counts = [int(c) for c in f.cameras.split(',')] if f.cameras else [len(ds.cameras)]
      counts = [c for c in counts if c <= len(ds.cameras)]
      loaded = ip.load_recorded_data(
        ds,
        cameras=ds.cameras,
        image_size=ds.image_size,
        chunk_size=min(10, min(len(e['qpos']) for e in ds.episodes)),
        train_ratio=0.5,
      )
      for n_cam in counts:
        step_rate = step_rates.get((n_cam, ds.image_size), float('nan'))
        if f.train_steps > 0 and (n_cam, ds.image_size) not in step_rates:
          config = _load_config(f.config)
          with config.unlocked():
            config.model.camera_names = tuple(ds.cameras[:n_cam])
            config.data.image_height, config.data.image_width = ds.image_size
            config.batch_size = f.batch_size
          chunk = config.model.chunk_size
          sub = ip.HostEpisodes(
            **{**loaded.train.__dict__, 'frames': [fr[:n_cam] for fr in loaded.train.frames]}
          )
          lengths_ok = int(sub.lengths.max()) >= chunk
          if lengths_ok:
            batch = ip.reference_batch(sub, seed=0, batch_size=f.batch_size, chunk_size=chunk, step=0)
            step_s = time_train_step(config, batch, f.train_steps)
            step_rate = f.batch_size / step_s
          step_rates[(n_cam, ds.image_size)] = step_rate  # the same model and input for every format
        for w in workers:
          rate = time_pipeline(loaded.train, n_cam, w, f.threads, f.batch_size, f.batches, 10)
          label = f'{ds.format} {ds.version}'
          hw = f'{ds.image_size[0]}x{ds.image_size[1]}'
          print(
            f'{label:<30}{n_cam:>5}{hw:>10}{w:>8}{rate:>11.1f}{step_rate:>16.3f}{rate / step_rate:>15.2f}',
            flush=True,
          )
          rows.append(
            dict(
              format=label,
              cameras=n_cam,
              image_size=hw,
              workers=w,
              samples_per_s=rate,
              step_samples_per_s=step_rate,
              config=f.config,
              cores=cores,
            )
          )
  finally:
    if tmp:
      shutil.rmtree(tmp, ignore_errors=True)
  if f.out:
    tmp_out = f.out + '.tmp'
    with open(tmp_out, 'w') as fh:
      json.dump(rows, fh, indent=1)
    os.replace(tmp_out, f.out)
