"""Resumable collection of verified scripted demos into a dataset folder (`python -m experiments.collect`).

Demos are simulated in batches of episode indices start..start+n-1 (episode i uses
fold_in(PRNGKey(seed), i)); each finished batch is saved under OUT/_progress with the seconds it took,
so an interrupted run (Ctrl-C, kill) resumes when the same command runs again, with the same batch
size (a seed's demos depend on the batch size at float rounding level, see envs_mjx/constants.py),
and the final summary's wall time covers every run of the collection. The dataset (the first
`num_episodes` verified demos in episode order) appears in OUT only when complete.

Batch size: enough envs for the demos still missing at PASS_RATE_PRIOR, the assumed strict pass
rate (a 25 % margin for failed demos), at most `num_envs`, rounded up to whole CPU chunks; on the CPU
backend at most CPU_MAX_BATCH (envs_mjx/constants.py: larger CPU programs deadlock, so a large CPU
batch would run as consecutive 8-env calls anyway, and small batches let the run stop as soon as
enough demos passed).
"""

from __future__ import annotations

import glob
import math
import os
import re
import shutil
import time
from typing import Callable

import jax
import numpy as np

from act_jax import atomic_io, folder_lock, validate
from envs_mjx import collect as collect_lib
from envs_mjx import constants as c
from envs_mjx import demo_style as style_lib
from envs_mjx import dataset, registry, render

PASS_RATE_PRIOR = 0.8  # scripted demos pass the strict check ~90 % of the time; plan for 80 %
_BATCH_FILE = re.compile(r'^episodes_(\d{7})_(\d{6})\.npz$')


def batch_size_for(missing: int, num_envs: int, backend: str) -> int:
  """Envs per batch for `missing` verified demos: missing / PASS_RATE_PRIOR, at most `num_envs`,
  rounded up to a multiple of CPU_MAX_BATCH (an 8-env chunk costs the same as fewer envs on CPU);
  at most CPU_MAX_BATCH on the CPU backend."""
  want = math.ceil(missing / PASS_RATE_PRIOR)
  want = c.CPU_MAX_BATCH * math.ceil(want / c.CPU_MAX_BATCH)
  cap = min(num_envs, c.CPU_MAX_BATCH) if backend == 'cpu' else num_envs
  return max(1, min(want, cap))


def _render_batch(task: str, physics_qpos: np.ndarray, cameras, image_size) -> dict[str, np.ndarray]:
  """Renders (N, T) stored physics states for every camera with the in-graph renderer."""
  mx = registry.make(task, 'joint').mjx_model
  h, w = image_size
  out = {}
  for cam in cameras:
    fn = jax.jit(jax.vmap(lambda q, cam=cam: render.render_qpos(mx, q, cam, h, w)))
    frames = [np.asarray(fn(physics_qpos[i])) for i in range(physics_qpos.shape[0])]
    out[cam] = np.stack(frames)
  return out


def _saved_batches(progress: str) -> list[tuple[int, int, str]]:
  """(start, n, path) of the contiguous saved batches from episode 0, in order."""
  found = []
  for path in glob.glob(os.path.join(progress, 'episodes_*.npz')):
    m = _BATCH_FILE.match(os.path.basename(path))
    if m:
      found.append((int(m.group(1)), int(m.group(2)), path))
  found.sort()
  out, nxt = [], 0
  for start, n, path in found:
    if start != nxt:
      break  # a gap: nothing after it is used
    out.append((start, n, path))
    nxt = start + n
  return out


def _fmt_s(s: float) -> str:
  return f'{s:.0f} s' if s < 120 else f'{s / 60:.1f} min'


# A replacement (--overwrite of a complete dataset) is collected in OUT + STAGING_SUFFIX and swapped in
# when complete; the replaced dataset passes through OUT + OLD_SUFFIX on its way out.
STAGING_SUFFIX = '.act_jax-new'
OLD_SUFFIX = '.act_jax-old'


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
  log: Callable[[str], None] = print,
  demo_style: str = 'scripted',
) -> dict:
  """Collects `num_episodes` verified demos into `out`; returns a summary dict (also written as
  OUT/collect_summary.json). `max_batches`: give up after simulating this many batches' worth of
  demos (0: twice `num_episodes`, a 50 % pass rate). `demo_style` (envs_mjx.demo_style): 'scripted'
  demos as the script plays them, or 'human' ones with a random style per episode; the dataset's
  manifest and summary record it.

  OUT is locked while the command runs (act_jax.folder_lock). A folder holding anything this function
  did not write is refused. `overwrite` replaces a complete dataset: the new one is collected in
  OUT + STAGING_SUFFIX and swapped in when complete, so OUT stays the old, readable dataset until then.
  OUT/.act_jax_dataset.json, written last, marks a complete collection."""
  c.check_task(task)
  cameras = c.check_cameras(cameras)
  if num_envs <= 0 or num_episodes <= 0:
    raise ValueError(f'--num_envs and --num_episodes must be positive (got {num_envs} and {num_episodes})')
  if noise < 0:
    raise ValueError(f'--noise must be >= 0, got {noise}')
  if demo_style not in style_lib.STYLES:
    raise ValueError(f'--demo_style must be one of {", ".join(style_lib.STYLES)}, got {demo_style!r}')
  manifest = dict(
    task=task,
    seed=seed,
    noise=noise,
    demo_style=demo_style,
    cameras=list(cameras),
    image_size=list(image_size) if cameras else None,
    episode_len=c.EPISODE_LEN,
  )
  out = os.path.normpath(out)
  validate.output_dir(out, '--out')
  staging, old = out + STAGING_SUFFIX, out + OLD_SUFFIX
  kw = dict(num_envs=num_envs, num_episodes=num_episodes, max_batches=max_batches, log=log)
  # Checked before the lock is taken too: the lock file would be added to a folder that is refused.
  _refuse_foreign(out, '--out')
  with folder_lock.hold(out, 'dataset folder'):
    _refuse_foreign(out, '--out')  # again as OUT's only writer
    dataset.remove_tfds_leftovers(out)  # of a write cut short (kill, Ctrl-C, a full disk)
    _finish_interrupted_swap(out, staging, old)
    if not dataset.holds_complete_dataset(out):
      return _collect_into(out, manifest, overwrite=overwrite, cameras=cameras, image_size=image_size, **kw)
    if not overwrite:
      pending = (
        f' (the interrupted replacement in {staging} resumes with --overwrite)'
        if os.path.isdir(staging)
        else ''
      )
      raise FileExistsError(
        f'{out} already holds a complete {task} dataset: pass --overwrite to replace it (the old one '
        f'stays in place, readable, until the new one is complete), or choose another --out{pending}'
      )
    _refuse_foreign(staging, 'the replacement folder')
    with folder_lock.hold(staging, 'replacement folder'):
      _refuse_foreign(staging, 'the replacement folder')
      dataset.remove_tfds_leftovers(staging)
      generation = int((dataset.read_manifest(out) or {}).get('generation', 0)) + 1
      log(f'collecting the replacement in {staging}; {out} stays as it is until it is complete')
      summary = _collect_into(
        staging,
        manifest,
        overwrite=True,
        cameras=cameras,
        image_size=image_size,
        generation=generation,
        replaces=out,
        **kw,
      )
      atomic_io.replace_dir(staging, out, old)
  summary['dataset'] = dataset.dataset_dir(out, task)
  log(f'replaced the dataset in {out}')
  return summary


def _refuse_foreign(folder: str, what: str) -> None:
  foreign = dataset.foreign_entries(folder)
  if foreign:
    shown = ', '.join(foreign[:5]) + (f' and {len(foreign) - 5} more' if len(foreign) > 5 else '')
    raise FileExistsError(
      f'{what} {folder} holds files that are not a dataset written by experiments.collect ({shown}); '
      'collect never deletes or mixes with them, with or without --overwrite: choose another --out'
    )


def _finish_interrupted_swap(out: str, staging: str, old: str) -> None:
  """Completes a replacement that was interrupted after its new dataset was complete."""
  if os.path.isdir(old):
    shutil.rmtree(old)  # the replaced dataset, set aside for deletion
  new = dataset.read_manifest(staging) if os.path.isdir(staging) else None
  if new is None:
    return
  cur = dataset.read_manifest(out) or {}
  if int(new.get('generation', 0)) > int(cur.get('generation', 0)):
    atomic_io.replace_dir(staging, out, old)  # the new one was complete: put it in place
  else:
    shutil.rmtree(staging)  # the old one, left where the new one was before the swap


def _collect_into(
  out: str,
  manifest: dict,
  *,
  num_envs: int,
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
  task, seed, noise, style = manifest['task'], manifest['seed'], manifest['noise'], manifest['demo_style']
  progress = os.path.join(out, dataset.PROGRESS_NAME)
  resumed = False
  if os.path.exists(os.path.join(progress, 'manifest.json')):
    try:
      old = dataset.load_json(
        os.path.join(progress, 'manifest.json'),
        f'it records the settings of the interrupted collection whose batches {progress} holds: rerun '
        'with --overwrite to start that collection over',
      )
    except ValueError:
      if not overwrite:
        raise
      old = {}  # damaged: started over below
    old.setdefault('demo_style', 'scripted')  # progress saved before styles were recorded
    if old == manifest:
      resumed = True
    elif overwrite:
      shutil.rmtree(progress)
    else:
      raise ValueError(
        f'{out} holds an interrupted collection with other settings {old}: rerun with those '
        'settings to resume it, or pass --overwrite to start clean'
      )
  os.makedirs(progress, exist_ok=True)
  atomic_io.write_json_atomic(os.path.join(progress, 'manifest.json'), manifest)

  # Batches of earlier (interrupted) runs: their demos and the seconds they took.
  attempted = n_strict = n_paper = 0
  kept = 0
  earlier_s = 0.0
  saved = _saved_batches(progress)
  for _, n, path in saved:
    with np.load(path) as f:
      attempted += n
      n_strict += int(f['strict_success'].sum())
      n_paper += int(f['success'].sum())
      earlier_s += float(f['wall_s']) if 'wall_s' in f.files else 0.0
  kept = n_strict
  if resumed:
    log(
      f'resuming the interrupted collection in {progress}: {len(saved)} batch(es), {attempted} demos '
      f'simulated, {min(kept, num_episodes)} verified, {_fmt_s(earlier_s)} so far'
    )

  backend = jax.default_backend()
  # A resumed run keeps the batch size of the saved batches: the demos of a seed depend on the
  # program's batch size at float rounding level (envs_mjx/constants.py), so an interrupted collection
  # gives the same demos as an uninterrupted one.
  batch = saved[0][1] if saved else batch_size_for(num_episodes, num_envs, backend)
  budget = (max_batches * batch) if max_batches else max(2 * batch, 2 * num_episodes)
  if kept < num_episodes:
    cap = f'--num_envs={num_envs}' + (f' and {c.CPU_MAX_BATCH} on a CPU' if backend == 'cpu' else '')
    log(
      f'collecting {num_episodes - kept} more verified {task} demos in batches of {batch} envs on {backend} '
      f'(missing demos / {PASS_RATE_PRIOR:.0%} assumed pass rate, at most {cap}; see envs_mjx/collection.py)'
    )
    log(
      'compiling the MJX collection program for the first batch (minutes on a CPU, about a minute on '
      'a GPU; a rerun loads it from the compilation cache) ...'
    )
  t_run = t_last = time.time()
  this_run = []  # seconds of each batch simulated by this run (the first includes compiling)
  start = attempted
  try:
    while kept < num_episodes:
      if attempted >= budget:
        raise RuntimeError(
          f'only {kept} of {attempted} scripted demos passed the strict check; the scripted policy '
          'is failing (see BUILD_NOTES.md)'
        )
      res = collect_lib.collect(task, seed, batch, noise_scale=noise, start=start, demo_style=style)
      res = {k: v for k, v in res.items() if k not in ('ee_tool', 'replay_tool', 'strict_flags')}
      if cameras:
        res.update(
          {f'images/{k}': v for k, v in _render_batch(task, res['physics_qpos'], cameras, image_size).items()}
        )
      now = time.time()
      res['wall_s'] = np.float64(now - t_last)
      atomic_io.save_npz_atomic(os.path.join(progress, f'episodes_{start:07d}_{batch:06d}.npz'), **res)
      this_run.append(now - t_last)
      t_last = now
      start += batch
      attempted += batch
      n_strict += int(res['strict_success'].sum())
      n_paper += int(res['success'].sum())
      kept = n_strict
      missing = max(0, num_episodes - kept)
      # This run's rate and ETA from its batches after the first, whose time includes compiling (minutes
      # on a CPU, where a batch takes seconds): after the first batch there is no rate to go by yet.
      batches_left = math.ceil(missing / max(n_strict / attempted, 0.05) / batch) if missing else 0
      if len(this_run) > 1:
        per_batch = max(sum(this_run[1:]) / (len(this_run) - 1), 1e-6)
        rate = f'{batch / per_batch:.1f} demos/s'
        eta = f', ETA {_fmt_s(batches_left * per_batch)}' if missing else ''
      else:
        rate = f'first batch {_fmt_s(this_run[0])} incl. compiling'
        eta = ', ETA after the next batch' if missing else ''
      log(
        f'batch {len(saved) + len(this_run) - 1}: {attempted} demos simulated ({rate}), strict {n_strict}/{attempted}, '
        f'paper {n_paper}/{attempted}, kept {min(kept, num_episodes)}/{num_episodes}{eta}'
      )
  except KeyboardInterrupt:
    if replaces is None:
      log(
        f'\ninterrupted: {len(this_run)} batch(es) of this run are saved in {progress}; no dataset was '
        'written. Rerun the same command to resume.'
      )
    else:
      log(
        f'\ninterrupted: {len(this_run)} batch(es) of the replacement are saved in {progress}; the '
        f'dataset in {replaces} is unchanged. Rerun the same command (with --overwrite) to resume.'
      )
    raise

  # Assemble the first num_episodes verified demos in episode order and write the dataset.
  log(f'writing the dataset ({num_episodes} demos) to {out}')
  episodes = []
  for b_start, _, path in _saved_batches(progress):
    if len(episodes) >= num_episodes:
      break
    with np.load(path) as f:
      res = {k: f[k] for k in f.files}
    keep = res['strict_success'].astype(bool)
    eps = collect_lib.split_episodes(res, task, seed, b_start, keep=keep)
    for e in eps:
      if cameras:
        i = int(e['metadata']['episode_index']) - b_start
        e['images'] = {cam: res[f'images/{cam}'][i] for cam in cameras}
    episodes.extend(eps)
  episodes = episodes[:num_episodes]
  # A dataset already in OUT is this run's own, written before a kill (OUT held no complete one).
  folder = dataset.write_dataset(out, task, episodes, cameras=cameras, overwrite=True)
  final_out = replaces or out
  final = dataset.dataset_dir(final_out, task)
  summary = dict(
    task=task,
    demo_style=style,
    dataset=final,
    episodes=len(episodes),
    attempted=attempted,
    strict_success_rate=n_strict / attempted,
    paper_success_rate=n_paper / attempted,
    wall_s=earlier_s + time.time() - t_run,  # every run of this collection, writing included
    wall_s_this_run=time.time() - t_run,
  )
  atomic_io.write_json_atomic(os.path.join(out, dataset.SUMMARY_NAME), summary, indent=2)
  shutil.rmtree(progress)
  atomic_io.write_json_atomic(  # last: its presence says the collection is complete
    os.path.join(out, dataset.MANIFEST_NAME),
    dict(
      format='act_jax.dataset/1',
      generation=generation,
      settings=manifest,
      episodes=len(episodes),
      dataset=os.path.relpath(folder, out),
      written_at=time.strftime('%Y-%m-%dT%H:%M:%S'),
    ),
  )
  log(
    f'{style}-style demo success over {attempted} demos: strict {100 * n_strict / attempted:.1f} %, '
    f'paper metric (stage 4 at any step) {100 * n_paper / attempted:.1f} %'
  )
  log(f'wrote {len(episodes)} verified demos to {final} in {_fmt_s(summary["wall_s"])}')
  log(
    f'load it with: envs_mjx.dataset.read_dataset({final_out!r}) or '
    f'tensorflow_datasets.builder_from_directory({final!r}).as_data_source()["train"]'
  )
  return summary
