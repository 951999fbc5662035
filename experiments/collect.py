"""Collect verified scripted demonstrations in parallel on MJX and write them as a TFDS dataset.

  python -m experiments.collect --task=transfer_cube --num_envs=512 --num_episodes=50 --out=data/transfer_cube

Demos are generated `num_envs` at a time; each finished batch is saved under OUT/_progress, so an
interrupted run (Ctrl-C, kill) resumes when the same command is run again (or starts clean with
--overwrite). The dataset appears in OUT only when complete.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time

from absl import app
from absl import flags
import numpy as np

from envs_mjx import constants as c
from experiments import compile_cache

FLAGS = flags.FLAGS


def define_flags() -> None:
  """The command line's flags (defined only when run as a program, so other modules can import run)."""
  flags.DEFINE_string("task", "transfer_cube", f"one of {', '.join(c.TASKS)}")
  flags.DEFINE_integer("num_envs", 64, "demos simulated at once (batch size of the jitted program)")
  flags.DEFINE_integer("num_episodes", 50, "verified demos to keep (the paper uses 50)")
  flags.DEFINE_string("out", None, "output folder (default: data/<task>)")
  flags.DEFINE_integer("seed", 0, "run seed: episode i uses fold_in(PRNGKey(seed), i)")
  flags.DEFINE_float(
    "noise", 0.0, "uniform noise (m) on scripted waypoint positions; the original offers 0.01"
  )
  flags.DEFINE_string(
    "cameras", "", "comma-separated cameras to render and store (default: none, state only)"
  )
  flags.DEFINE_string("image_size", "480x640", "HxW of stored images when --cameras is given")
  flags.DEFINE_bool("overwrite", False, "replace an existing dataset or unrelated files in --out")
  flags.DEFINE_integer("max_batches", 0, "give up after this many batches (0: enough for a 50 % pass rate)")
  compile_cache.define_absl_flag()


def _save_atomic(path: str, **arrays) -> None:
  tmp = path + ".tmp.npz"
  np.savez(tmp, **arrays)
  os.replace(tmp, path)


def _render_batch(task: str, physics_qpos: np.ndarray, cameras, image_size) -> dict[str, np.ndarray]:
  """Renders (N, T) stored physics states for every camera with the in-graph renderer."""
  from envs_mjx import render  # pylint: disable=import-outside-toplevel
  from envs_mjx import registry  # pylint: disable=import-outside-toplevel
  import jax  # pylint: disable=import-outside-toplevel

  mx = registry.make(task, "joint").mjx_model
  h, w = image_size
  out = {}
  for cam in cameras:
    fn = jax.jit(jax.vmap(lambda q, cam=cam: render.render_qpos(mx, q, cam, h, w)))
    frames = [np.asarray(fn(physics_qpos[i])) for i in range(physics_qpos.shape[0])]
    out[cam] = np.stack(frames)
  return out


def run(
  task: str,
  num_envs: int,
  num_episodes: int,
  out: str,
  seed: int = 0,
  noise: float = 0.0,
  cameras: tuple[str, ...] = (),
  image_size: tuple[int, int] = (480, 640),
  overwrite: bool = False,
  max_batches: int = 0,
  log=print,
) -> dict:
  """Collects `num_episodes` verified demos into `out`; returns a summary dict."""
  from envs_mjx import collect as collect_lib  # pylint: disable=import-outside-toplevel
  from envs_mjx import dataset  # pylint: disable=import-outside-toplevel

  c.check_task(task)
  cameras = c.check_cameras(cameras)
  if num_envs <= 0 or num_episodes <= 0:
    raise ValueError(f"--num_envs and --num_episodes must be positive (got {num_envs} and {num_episodes})")
  if noise < 0:
    raise ValueError(f"--noise must be >= 0, got {noise}")
  batch = min(num_envs, num_episodes)
  progress = os.path.join(out, "_progress")
  manifest = dict(
    task=task,
    batch=batch,
    seed=seed,
    noise=noise,
    cameras=list(cameras),
    image_size=list(image_size) if cameras else None,
    episode_len=c.EPISODE_LEN,
  )

  final = dataset.dataset_dir(out, task)
  if os.path.exists(out) and os.listdir(out):
    if overwrite:
      shutil.rmtree(out)
    elif os.path.exists(final):
      raise FileExistsError(f"{out} already holds a complete {task} dataset: pass --overwrite to replace it")
    elif not os.path.exists(os.path.join(progress, "manifest.json")):
      raise FileExistsError(f"{out} exists and is not empty: choose another --out or pass --overwrite")
    else:
      with open(os.path.join(progress, "manifest.json")) as f:
        old = json.load(f)
      if old != manifest:
        raise ValueError(
          f"{out} holds an interrupted collection with other settings {old}: rerun with those "
          "settings to resume it, or pass --overwrite to start clean"
        )
      log(f"resuming the interrupted collection in {progress}")
  os.makedirs(progress, exist_ok=True)
  with open(os.path.join(progress, "manifest.json"), "w") as f:
    json.dump(manifest, f)

  max_batches = max_batches or max(2, math.ceil(2 * num_episodes / batch))
  kept, attempted, n_strict, n_paper = [], 0, 0, 0
  t_start = time.time()
  new_time, new_demos = 0.0, 0
  b = 0
  try:
    while sum(len(k) for k in kept) < num_episodes:
      if b >= max_batches:
        raise RuntimeError(
          f"only {sum(len(k) for k in kept)} of {attempted} scripted demos passed the strict check "
          f"after {b} batches; the scripted policy is failing (see BUILD_NOTES.md)"
        )
      path = os.path.join(progress, f"batch_{b:05d}.npz")
      if os.path.exists(path):
        res = dict(np.load(path))
      else:
        t0 = time.time()
        res = collect_lib.collect(task, seed, batch, noise_scale=noise, start=b * batch)
        res = {k: v for k, v in res.items() if k not in ("ee_tool", "replay_tool", "strict_flags")}
        if cameras:
          res.update(
            {
              f"images/{k}": v
              for k, v in _render_batch(task, res["physics_qpos"], cameras, image_size).items()
            }
          )
        _save_atomic(path, **res)
        new_time += time.time() - t0
        new_demos += batch
      attempted += batch
      n_strict += int(res["strict_success"].sum())
      n_paper += int(res["success"].sum())
      kept.append(np.nonzero(res["strict_success"])[0] + b * batch)
      have = sum(len(k) for k in kept)
      rate = new_demos / new_time if new_time else float("nan")
      need = max(0, num_episodes - have)
      eta = need / max(n_strict / attempted, 1e-6) / rate if new_time else float("nan")
      log(
        f"batch {b}: {attempted} demos simulated ({rate:.1f} demos/s), strict {n_strict}/{attempted}, "
        f"paper {n_paper}/{attempted}, kept {min(have, num_episodes)}/{num_episodes}, ETA {eta:.0f} s"
      )
      b += 1
  except KeyboardInterrupt:
    log(
      f"\ninterrupted: {b} finished batch(es) are saved in {progress}; no dataset was written. "
      f"Rerun the same command to resume, or pass --overwrite to start clean."
    )
    raise

  # Assemble the first num_episodes verified demos in episode order and write the dataset.
  episodes = []
  for bi in range(b):
    res = dict(np.load(os.path.join(progress, f"batch_{bi:05d}.npz")))
    keep = res["strict_success"].astype(bool)
    eps = collect_lib.split_episodes(res, task, seed, bi * batch, keep=keep)
    for e in eps:
      if cameras:
        i = int(e["metadata"]["episode_index"]) - bi * batch
        e["images"] = {cam: res[f"images/{cam}"][i] for cam in cameras}
    episodes.extend(eps)
  episodes = episodes[:num_episodes]
  folder = dataset.write_dataset(out, task, episodes, cameras=cameras, overwrite=overwrite)
  shutil.rmtree(progress)
  summary = dict(
    task=task,
    dataset=folder,
    episodes=len(episodes),
    attempted=attempted,
    strict_success_rate=n_strict / attempted,
    paper_success_rate=n_paper / attempted,
    wall_s=time.time() - t_start,
  )
  with open(os.path.join(out, "collect_summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  log(
    f"scripted success over {attempted} demos: strict {100 * n_strict / attempted:.1f} %, "
    f"paper metric (stage 4 at any step) {100 * n_paper / attempted:.1f} %"
  )
  log(f"wrote {len(episodes)} verified demos to {folder}")
  log(
    f"load it with: envs_mjx.dataset.read_dataset({out!r}) or "
    f"tensorflow_datasets.builder_from_directory({folder!r}).as_data_source()['train']"
  )
  return summary


def main(argv) -> None:
  del argv
  try:
    compile_cache.enable(FLAGS.compilation_cache)
    run(
      FLAGS.task,
      FLAGS.num_envs,
      FLAGS.num_episodes,
      FLAGS.out or os.path.join("data", FLAGS.task),
      seed=FLAGS.seed,
      noise=FLAGS.noise,
      cameras=c.check_cameras(FLAGS.cameras) if FLAGS.cameras else (),
      image_size=c.parse_image_size(FLAGS.image_size),
      overwrite=FLAGS.overwrite,
      max_batches=FLAGS.max_batches,
    )
  except KeyboardInterrupt:
    sys.exit(130)
  except (ValueError, FileExistsError, FileNotFoundError, RuntimeError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
  define_flags()
  app.run(main)
