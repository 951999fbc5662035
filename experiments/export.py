"""Export collected demos to the formats other ACT code reads: the original hdf5 episodes or LeRobot v3.0.

  python -m experiments.export --dataset=data/transfer_cube --format=hdf5 --cameras=top --out=DIR
  python -m experiments.export --dataset=data/transfer_cube --format=lerobot --cameras=top,left_wrist \
      --image_size=480x640 --out=DIR

Camera images are the dataset's stored ones where it stores those cameras at that size, else rendered
from the stored physics states with envs_mjx.render. hdf5: OUT/episode_<i>.hdf5 in the layout of
tonyzhaozh/act record_sim_episodes.py (the original's imitate_episodes.py trains on the folder; add
--compress_quality=50 for act-plus-plus's JPEG rows), then OUT/export.json. lerobot: a v3.0 root (parquet
frames, one mp4 per camera and episode, meta/ last). Each episode is written under a temporary name and
renamed when complete; OUT/_export_progress.json marks an unfinished export (readers refuse the folder),
and rerunning the same command resumes it.
"""

from __future__ import annotations

import json
import os
import shutil
import time

import jax
import numpy as np
from absl import flags

from act_jax import data as data_lib
from act_jax.datasets import hdf5, lerobot
from envs_mjx import constants as c
from envs_mjx import dataset as dataset_lib
from envs_mjx import registry
from experiments.lib import cli, compile_cache

FLAGS = flags.FLAGS
FORMATS = ('hdf5', 'lerobot')


def define_flags() -> None:
  """The command line's flags (defined only when run as a program, so other modules can import run)."""
  flags.DEFINE_string('dataset', None, 'collected dataset (python -m experiments.collect --out=DIR)')
  flags.DEFINE_enum('format', 'hdf5', FORMATS, 'hdf5: original ACT episodes; lerobot: LeRobotDataset v3.0')
  flags.DEFINE_string('cameras', 'top', f'comma-separated cameras to write, of {", ".join(c.CAMERA_NAMES)}')
  flags.DEFINE_string('image_size', '480x640', 'HxW of the written images')
  flags.DEFINE_string('out', None, 'output folder')
  flags.DEFINE_bool('overwrite', False, 'replace an existing export or unrelated files in --out')
  flags.DEFINE_integer('fps', int(round(1 / c.DT)), 'frame rate written to LeRobot (the scenes run at 50 Hz)')
  flags.DEFINE_string(
    'video_codec', '', "LeRobot video encoder ('' = libsvtav1 where PyAV has it, else libx264)"
  )
  flags.DEFINE_integer('crf', 30, 'LeRobot video quality (constant rate factor; lerobot writes 30)')
  flags.DEFINE_integer('compress_quality', 0, 'hdf5: JPEG quality of act-plus-plus compressed rows (0: raw)')
  compile_cache.define_flag()


def _renderer(task: str, cameras, image_size):
  """(T, nq) physics qpos -> {camera: (T, H, W, 3) uint8}, rendered in MJX in blocks of steps."""

  mx = registry.make(task, 'joint').mjx_model
  fn = jax.jit(data_lib.make_render_fn(mx, cameras, *image_size))
  block = 25

  def render(physics_qpos: np.ndarray) -> dict[str, np.ndarray]:
    t = len(physics_qpos)
    pad = (-t) % block  # one compiled shape for every block
    q = np.concatenate([physics_qpos, np.repeat(physics_qpos[-1:], pad, 0)], 0)
    out = np.concatenate([np.asarray(fn(q[i : i + block])) for i in range(0, len(q), block)], 0)[:t]
    return {cam: out[:, j] for j, cam in enumerate(cameras)}  # (T, N, H, W, 3) -> per camera

  return render


def _images(ep: dict, cameras, image_size, render) -> dict[str, np.ndarray]:
  stored = ep.get('images') or {}
  if all(cam in stored and tuple(stored[cam].shape[1:3]) == tuple(image_size) for cam in cameras):
    return {cam: np.asarray(stored[cam], np.uint8) for cam in cameras}
  return render(np.asarray(ep['physics_qpos'], np.float32))


def _image_stats(images: dict[str, np.ndarray]) -> dict[str, dict]:
  """Per camera, per channel sums over the episode (values in [0, 1], as lerobot's image stats)."""
  out = {}
  for cam, fr in images.items():
    x = fr.reshape(-1, 3).astype(np.float64) / 255.0
    out[cam] = {
      'n': len(x),
      'sum': x.sum(0).tolist(),
      'sq': (x * x).sum(0).tolist(),
      'min': x.min(0).tolist(),
      'max': x.max(0).tolist(),
    }
  return out


def _merge_image_stats(parts: list[dict], cameras) -> dict[str, dict]:
  out = {}
  for cam in cameras:
    n = sum(p[cam]['n'] for p in parts)
    s = np.sum([p[cam]['sum'] for p in parts], 0)
    sq = np.sum([p[cam]['sq'] for p in parts], 0)
    mean = s / n
    std = np.sqrt(np.maximum(sq / n - mean**2, 0))
    col = lambda v: np.asarray(v).reshape(3, 1, 1).tolist()  # lerobot's (C, 1, 1) image stats
    out[cam] = {
      'mean': col(mean),
      'std': col(std),
      'min': col(np.min([p[cam]['min'] for p in parts], 0)),
      'max': col(np.max([p[cam]['max'] for p in parts], 0)),
      'count': [n],
    }
  return out


def _manifest_path(out: str, fmt: str) -> str:
  return os.path.join(out, hdf5.EXPORT_MANIFEST) if fmt == 'hdf5' else os.path.join(out, 'meta', 'info.json')


def _episode_done(out: str, fmt: str, i: int, cameras, stats_dir: str) -> bool:
  """Episode I of an export into OUT is complete (written under its final names)."""
  if fmt == 'hdf5':
    return os.path.exists(hdf5.episode_path(out, i))
  return lerobot.episode_complete(out, i, cameras) and os.path.exists(os.path.join(stats_dir, f'{i}.json'))


def run(
  dataset: str,
  fmt: str,
  cameras: tuple[str, ...],
  out: str,
  *,
  image_size: tuple[int, int] = (480, 640),
  overwrite: bool = False,
  fps: int = 50,
  video_codec: str = '',
  crf: int = 30,
  compress_quality: int = 0,
  log=print,
) -> dict:
  """Exports every episode of `dataset` to `out`; returns a summary dict."""

  if fmt not in FORMATS:
    raise ValueError(f'--format must be one of {", ".join(FORMATS)}, got {fmt!r}')
  cameras = c.check_cameras(cameras)
  if not out:
    raise ValueError('pass --out=DIR, the folder to export into')
  if not dataset or not os.path.exists(dataset):
    raise ValueError(
      f'--dataset {dataset!r} does not exist; pass a folder written by python -m experiments.collect'
    )
  if not 0 <= compress_quality <= 100:
    raise ValueError(f'--compress_quality must lie in 0..100, got {compress_quality}')
  codec = (video_codec or lerobot.pick_codec()) if fmt == 'lerobot' else ''
  src = dataset_lib.read_dataset(dataset)
  settings = dict(
    source=os.path.abspath(src.path),
    format=fmt,
    cameras=list(cameras),
    image_size=list(image_size),
    episodes=len(src.episodes),
    fps=fps,
    video_codec=codec,
    crf=crf,
    compress_quality=compress_quality,
  )
  progress = os.path.join(out, hdf5.EXPORT_PROGRESS)
  if os.path.exists(out) and os.listdir(out):
    if overwrite:
      shutil.rmtree(out)
    elif os.path.exists(progress):
      old = dataset_lib.load_json(progress, 'delete it and rerun with --overwrite to start the export over')
      if old != settings:
        raise ValueError(
          f'{out} holds an interrupted export with other settings {old}: rerun with those settings to '
          'resume it, or pass --overwrite to start clean'
        )
    elif os.path.exists(_manifest_path(out, fmt)):
      raise FileExistsError(f'{out} already holds a complete export: pass --overwrite to replace it')
    else:
      raise FileExistsError(f'{out} exists and is not empty: choose another --out or pass --overwrite')
  os.makedirs(out, exist_ok=True)
  if not os.path.exists(progress):
    tmp = progress + '.tmp'
    with open(tmp, 'w') as f:
      json.dump(settings, f, indent=1)
    os.replace(tmp, progress)
  stats_dir = os.path.join(out, '_export_stats')
  os.makedirs(stats_dir, exist_ok=True)

  render = None
  n = len(src.episodes)
  lengths = [len(ep['action']) for ep in src.episodes]
  t0, written = time.time(), 0
  try:
    for i, ep in enumerate(src.episodes):
      if _episode_done(out, fmt, i, cameras, stats_dir):
        continue
      stored = ep.get('images') or {}
      if render is None and not all(
        cam in stored and tuple(stored[cam].shape[1:3]) == tuple(image_size) for cam in cameras
      ):
        render = _renderer(src.task, cameras, image_size)
      images = _images(ep, cameras, image_size, render)
      if fmt == 'hdf5':
        hdf5.write_episode(
          hdf5.episode_path(out, i),
          qpos=ep['qpos'],
          qvel=ep['qvel'],
          action=ep['action'],
          images=images,
          sim=True,
          task=src.task,
          compress_quality=compress_quality or None,
        )
      else:
        lerobot.write_episode(
          out,
          i,
          first_index=int(sum(lengths[:i])),
          qpos=ep['qpos'],
          qvel=ep['qvel'],
          action=ep['action'],
          images=images,
          fps=fps,
          codec=codec,
          crf=crf,
        )
        tmp = os.path.join(stats_dir, f'.{i}.json.tmp')
        with open(tmp, 'w') as f:
          json.dump(_image_stats(images), f)
        os.replace(tmp, os.path.join(stats_dir, f'{i}.json'))
      written += 1
      rate = written / max(time.time() - t0, 1e-9)
      left = n - i - 1
      log(f'episode {i + 1}/{n} written: {rate:.2f} episodes/s, ETA {left / rate:.0f} s', flush=True)

    if fmt == 'hdf5':
      manifest = dict(
        settings, task=src.task, lengths=lengths, layout='tonyzhaozh/act record_sim_episodes.py'
      )
      tmp = _manifest_path(out, fmt) + '.tmp'
      with open(tmp, 'w') as f:
        json.dump(manifest, f, indent=1)
      os.replace(tmp, _manifest_path(out, fmt))
    else:
      parts = []
      for i in range(n):
        with open(os.path.join(stats_dir, f'{i}.json')) as f:
          parts.append(json.load(f))
      cat = lambda k: np.concatenate([np.asarray(ep[k], np.float32) for ep in src.episodes])
      lerobot.write_meta(
        out,
        lengths=lengths,
        task=src.task,
        cameras=cameras,
        image_size=image_size,
        fps=fps,
        codec=codec,
        states={
          'observation.state': cat('qpos'),
          'observation.velocity': cat('qvel'),
          'action': cat('action'),
        },
        image_stats=_merge_image_stats(parts, cameras),
      )
    os.remove(progress)  # the export is complete (its manifest is written)
  except KeyboardInterrupt:
    done = sum(_episode_done(out, fmt, i, cameras, stats_dir) for i in range(n))
    raise KeyboardInterrupt(
      f'export interrupted: {done} of {n} episodes are complete in {out} and kept ({hdf5.EXPORT_PROGRESS} '
      'there marks the export unfinished, so readers refuse the folder); rerun the same command without '
      '--overwrite to resume it from the missing episodes (--overwrite would start over)'
    ) from None
  shutil.rmtree(stats_dir, ignore_errors=True)
  summary = dict(settings, out=os.path.abspath(out), written_this_call=written, wall_s=time.time() - t0)
  log(f'exported {n} episodes ({fmt}) to {out}; train on it with python -m experiments.train --dataset={out}')
  return summary


def main(argv) -> None:
  cli.no_positional(argv)
  compile_cache.enable(FLAGS.compilation_cache)
  run(
    FLAGS.dataset,
    FLAGS.format,
    c.check_cameras(FLAGS.cameras),
    FLAGS.out,
    image_size=c.parse_image_size(FLAGS.image_size),
    overwrite=FLAGS.overwrite,
    fps=FLAGS.fps,
    video_codec=FLAGS.video_codec,
    crf=FLAGS.crf,
    compress_quality=FLAGS.compress_quality,
  )


def console_main() -> None:
  """The `act-jax-export` console script (pyproject.toml): the same as `python -m experiments.export`."""
  cli.run(main, define_flags)


if __name__ == '__main__':
  console_main()
