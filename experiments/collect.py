"""Collect verified scripted demonstrations in parallel on MJX and write them as a TFDS dataset.

  python -m experiments.collect --task=transfer_cube --num_envs=512 --num_episodes=50 --out=data/transfer_cube

Demos are generated `num_envs` at a time; each finished batch is saved under OUT/_progress, so an
interrupted run (Ctrl-C, kill) resumes when the same command is run again. The dataset appears in OUT
only when complete; OUT/.act_jax_dataset.json, written last, marks a complete collection.

--overwrite replaces a complete dataset of this command: the new one is collected beside it in
OUT.act_jax-new (resumable like any collection) and swapped in when complete, so OUT holds the old,
readable dataset until then. A folder holding anything else is refused, with or without --overwrite.
The command holds OUT's lock (OUT/.act_jax.lock) while it runs: a second collect there is refused.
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

from act_jax import atomic_io, folder_lock, validate
from envs_mjx import constants as c
from envs_mjx import dataset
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
  flags.DEFINE_bool(
    "overwrite",
    False,
    "replace a complete dataset of this command in --out (swapped in when the new one is done)",
  )
  flags.DEFINE_integer("max_batches", 0, "give up after this many batches (0: enough for a 50 % pass rate)")
  compile_cache.define_absl_flag()


# A replacement (--overwrite of a complete dataset) is collected in OUT + STAGING_SUFFIX and swapped in
# when complete; the replaced dataset passes through OUT + OLD_SUFFIX on its way out.
STAGING_SUFFIX = ".act_jax-new"
OLD_SUFFIX = ".act_jax-old"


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
  c.check_task(task)
  cameras = c.check_cameras(cameras)
  if num_envs <= 0 or num_episodes <= 0:
    raise ValueError(f"--num_envs and --num_episodes must be positive (got {num_envs} and {num_episodes})")
  if noise < 0:
    raise ValueError(f"--noise must be >= 0, got {noise}")
  batch = min(num_envs, num_episodes)
  manifest = dict(
    task=task,
    batch=batch,
    seed=seed,
    noise=noise,
    cameras=list(cameras),
    image_size=list(image_size) if cameras else None,
    episode_len=c.EPISODE_LEN,
  )

  out = os.path.normpath(out)
  validate.output_dir(out, "--out")
  staging, old = out + STAGING_SUFFIX, out + OLD_SUFFIX
  with folder_lock.hold(out, "dataset folder"):
    _refuse_foreign(out, "--out")
    _finish_interrupted_swap(out, staging, old)
    if not dataset.holds_complete_dataset(out):
      return _collect_into(out, manifest, num_episodes, max_batches, overwrite, cameras, image_size, log)
    if not overwrite:
      pending = (
        f" (the interrupted replacement in {staging} resumes with --overwrite)"
        if os.path.isdir(staging)
        else ""
      )
      raise FileExistsError(
        f"{out} already holds a complete {task} dataset: pass --overwrite to replace it (the old one "
        f"stays in place, readable, until the new one is complete), or choose another --out{pending}"
      )
    with folder_lock.hold(staging, "replacement folder"):
      _refuse_foreign(staging, "the replacement folder")
      generation = int((dataset.read_manifest(out) or {}).get("generation", 0)) + 1
      log(f"collecting the replacement in {staging}; {out} stays as it is until it is complete")
      summary = _collect_into(
        staging, manifest, num_episodes, max_batches, True, cameras, image_size, log, generation, out
      )
      atomic_io.replace_dir(staging, out, old)
  summary["dataset"] = dataset.dataset_dir(out, task)
  log(f"replaced the dataset in {out}")
  return summary


def _refuse_foreign(folder: str, what: str) -> None:
  foreign = dataset.foreign_entries(folder)
  if foreign:
    shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
    raise FileExistsError(
      f"{what} {folder} holds files that are not a dataset written by experiments.collect ({shown}); "
      "collect never deletes or mixes with them, with or without --overwrite: choose another --out"
    )


def _finish_interrupted_swap(out: str, staging: str, old: str) -> None:
  """Completes a replacement that was interrupted after its new dataset was complete."""
  if os.path.isdir(old):
    shutil.rmtree(old)  # the replaced dataset, set aside for deletion
  new = dataset.read_manifest(staging) if os.path.isdir(staging) else None
  if new is None:
    return
  cur = dataset.read_manifest(out) or {}
  if int(new.get("generation", 0)) > int(cur.get("generation", 0)):
    atomic_io.replace_dir(staging, out, old)  # the new one was complete: put it in place
  else:
    shutil.rmtree(staging)  # the old one, left where the new one was before the swap


def _collect_into(
  out: str,
  manifest: dict,
  num_episodes: int,
  max_batches: int,
  overwrite: bool,
  cameras,
  image_size,
  log,
  generation: int = 1,
  replaces: str | None = None,
) -> dict:
  """Collects into OUT (which holds no complete dataset), resuming the batches of an interrupted run
  with the same settings; writes the dataset, its summary and, last, its manifest."""
  from envs_mjx import collect as collect_lib  # pylint: disable=import-outside-toplevel

  task, batch, seed, noise = manifest["task"], manifest["batch"], manifest["seed"], manifest["noise"]
  progress = os.path.join(out, dataset.PROGRESS_NAME)
  if os.path.exists(os.path.join(progress, "manifest.json")):
    with open(os.path.join(progress, "manifest.json")) as f:
      old = json.load(f)
    if old == manifest:
      log(f"resuming the interrupted collection in {progress}")
    elif overwrite:
      shutil.rmtree(progress)
    else:
      raise ValueError(
        f"{out} holds an interrupted collection with other settings {old}: rerun with those "
        "settings to resume it, or pass --overwrite to start clean"
      )
  os.makedirs(progress, exist_ok=True)
  atomic_io.write_json_atomic(os.path.join(progress, "manifest.json"), manifest)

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
        atomic_io.save_npz_atomic(path, **res)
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
    if replaces is None:
      log(
        f"\ninterrupted: {b} finished batch(es) are saved in {progress}; no dataset was written. "
        "Rerun the same command to resume."
      )
    else:
      log(
        f"\ninterrupted: {b} finished batch(es) of the replacement are saved in {progress}; the "
        f"dataset in {replaces} is unchanged. Rerun the same command (with --overwrite) to resume."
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
  # A dataset already in OUT is this run's own, written before a kill (OUT held no complete one).
  folder = dataset.write_dataset(out, task, episodes, cameras=cameras, overwrite=True)
  final_out = replaces or out
  final = dataset.dataset_dir(final_out, task)
  summary = dict(
    task=task,
    dataset=final,
    episodes=len(episodes),
    attempted=attempted,
    strict_success_rate=n_strict / attempted,
    paper_success_rate=n_paper / attempted,
    wall_s=time.time() - t_start,
  )
  atomic_io.write_json_atomic(os.path.join(out, dataset.SUMMARY_NAME), summary, indent=2)
  shutil.rmtree(progress)
  atomic_io.write_json_atomic(  # last: its presence says the collection is complete
    os.path.join(out, dataset.MANIFEST_NAME),
    dict(
      format="act_jax.dataset/1",
      generation=generation,
      settings=manifest,
      episodes=len(episodes),
      dataset=os.path.relpath(folder, out),
      written_at=time.strftime("%Y-%m-%dT%H:%M:%S"),
    ),
  )
  log(
    f"scripted success over {attempted} demos: strict {100 * n_strict / attempted:.1f} %, "
    f"paper metric (stage 4 at any step) {100 * n_paper / attempted:.1f} %"
  )
  log(f"wrote {len(episodes)} verified demos to {final}")
  log(
    f"load it with: envs_mjx.dataset.read_dataset({final_out!r}) or "
    f"tensorflow_datasets.builder_from_directory({final!r}).as_data_source()['train']"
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
