"""Closed-loop evaluation of a trained ACT checkpoint in the MJX scenes, with its outputs on disk.

`run(settings(workdir, ...))` loads the checkpoint (act_jax.policy.load_policy), evaluates it on
``num_envs`` envs with independent reset keys (act_jax.evaluate: vmapped, in groups, one jitted scan
per group), and writes ``results.json`` (paper metric = stage 4 at any step, strict end-of-episode
metric, both with Wilson 95 % intervals; the original's "Reward >= r" table; mean return; timing), mp4
videos of a few successful and failed rollouts and a PNG of the joint targets of one rollout. A
comma-separated ``ensemble_m`` or ``query_period`` runs one evaluation per value on the same start
states and writes the sweep's table (experiments.lib.eval_sweep). Used by `python -m experiments.eval`
and the reproduce pipeline.
"""

from __future__ import annotations

import os
import sys
import time
import types
from typing import Sequence

import imageio.v2 as imageio
import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from act_jax import ensemble, evaluate, folder_lock, stats, validate
from act_jax import policy as policy_lib
from envs_mjx import constants, registry, tasks
from envs_mjx import env as env_lib
from envs_mjx import render as render_lib
from envs_mjx.constants import parse_image_size
from experiments.lib import eval_sweep
from act_jax.atomic_io import atomic_path, save_figure_atomic, write_json_atomic

# The flags' defaults, for callers that run an evaluation as a library (settings(**overrides)).
DEFAULTS = dict(
  which='best',
  step=None,
  task=None,
  num_envs=50,
  seed=0,
  temporal_agg=False,
  ensemble_m=None,
  query_period=None,
  episode_len=None,
  group_size=50,
  cameras=None,
  bf16=False,
  out=None,
  num_videos=2,
  video_camera=None,
  video_size=None,
  quiet=False,
)


def settings(workdir: str, **overrides) -> types.SimpleNamespace:
  """The evaluation settings `run` reads, as the command line's flags would give them."""
  unknown = set(overrides) - set(DEFAULTS)
  if unknown:
    raise TypeError(f'unknown evaluation settings {sorted(unknown)}')
  return types.SimpleNamespace(workdir=workdir, **{**DEFAULTS, **overrides})


def reusable(
  old: dict | None,
  *,
  step: int | None,
  num_envs: int,
  seed: int,
  mode: str,
  episode_len: int | None,
  ensemble_m: float | None = None,
  which: str = 'best',
) -> bool:
  """Whether a results.json (`old`, None when there is none) answers an evaluation request, so that a
  rerun may reuse it: the same checkpoint (`which` at `step`), envs, seed and mode, the same episode
  length (None: the env's default, which the results record as a number) and, for temporal_agg, the same
  ensemble m (None: the default). The one rule of every caller that reuses evaluations (the pipeline,
  the studies)."""
  if not old or step is None:
    return False
  want_len = int(env_lib.default_config().episode_len if episode_len is None else episode_len)
  ckpt = old.get('checkpoint') or {}
  same = (
    ckpt.get('step') == step
    and ckpt.get('which', which) == which
    and old.get('num_envs') == num_envs
    and old.get('seed') == seed
    and old.get('mode') == mode
    and old.get('episode_len') == want_len
  )
  if same and mode == 'temporal_agg':
    want_m = ensemble.DEFAULT_M if ensemble_m is None else float(ensemble_m)
    same = old.get('ensemble_m') is not None and float(old['ensemble_m']) == want_m
  if same and mode == 'open_loop':  # reused requests query every chunk (the default period)
    same = old.get('query_period') in (None, old.get('chunk_size'))
  return bool(same)


def compile_note(group: int, episode_len: int, cameras: Sequence[str]) -> str:
  """The line printed before an evaluation compiles (the first minutes of a run on a CPU show nothing
  else): what compiles and about how long it takes."""
  what = f'the policy, the MJX physics{" and the renderer" if cameras else ""}'
  return (
    f'compiling the rollout first ({what} of {group} envs x {episode_len} steps in one program: minutes on '
    'a CPU, about a minute on a GPU; a rerun loads it from the compilation cache) ...'
  )


def _parse_size(s: str) -> tuple[int, int]:
  h, w = parse_image_size(s)
  if h < 8 or w < 8 or h % 2 or w % 2:
    raise ValueError(f'--video_size needs even sides >= 8 (mp4/yuv420p), got {s!r}.')
  return h, w


def resolve_task(policy_task: str | None, flag_task: str | None, workdir: str) -> str:
  """The task to evaluate: the checkpoint's, checked against --task when both are known."""

  if flag_task is not None:
    constants.check_task(flag_task)
  if policy_task is not None and flag_task is not None and policy_task != flag_task:
    raise ValueError(
      f'--task={flag_task} but the checkpoint in {workdir!r} was trained on a '
      f'{policy_task} dataset; evaluate it on {policy_task} (or drop --task).'
    )
  task = policy_task or flag_task
  if task is None:
    raise ValueError(
      f'the checkpoint in {workdir!r} does not record its dataset task; pass '
      f'--task (one of {", ".join(constants.TASKS)}).'
    )
  return constants.check_task(task)


def resolve_cameras(policy_cameras: Sequence[str], flag: str | None) -> tuple[str, ...]:
  """The policy's cameras; a --cameras override must name exactly those (same order)."""

  policy_cameras = tuple(policy_cameras)
  if flag is None:
    return policy_cameras
  cams = constants.check_cameras(flag)
  if cams != policy_cameras:
    extra = [c for c in cams if c not in policy_cameras]
    what = (
      f'camera(s) {", ".join(extra)} the policy was not trained on'
      if extra
      else f'cameras {cams} in another number/order'
    )
    raise ValueError(
      f'--cameras asks for {what}; the policy takes {policy_cameras} (its training '
      'cameras). Drop --cameras or train a policy with those cameras.'
    )
  return cams


def render_frames(
  mx, physics_qpos: np.ndarray, camera: str, height: int, width: int, block: int = 50
) -> np.ndarray:
  """Frames (T, H, W, 3) uint8 of one rollout from its physics qpos (T, nq), ``block`` at a time."""

  t_len = physics_qpos.shape[0]
  block = max(1, min(block, t_len))
  fn = _frame_fn(mx, camera, height, width)
  pad = (-t_len) % block
  q = np.concatenate([physics_qpos, np.repeat(physics_qpos[-1:], pad, 0)]) if pad else physics_qpos
  out = [np.asarray(fn(jax.numpy.asarray(q[i : i + block]))) for i in range(0, len(q), block)]
  return np.concatenate(out)[:t_len]


_FRAME_FNS: dict = {}


def _frame_fn(mx, camera, height, width):
  key = (id(mx), camera, height, width)
  if key not in _FRAME_FNS:
    _FRAME_FNS[key] = jax.jit(jax.vmap(lambda q: render_lib.render_qpos(mx, q, camera, height, width)))
  return _FRAME_FNS[key]


def write_video(path: str, frames: np.ndarray, fps: float) -> str:
  """Writes (T, H, W, 3) uint8 frames as an H.264 mp4; returns the path written.

  Without a working ffmpeg (imageio-ffmpeg missing, e.g. on a bare GPU image) it writes an animated
  GIF beside it instead (same name, .gif) and says so, rather than losing the evaluation's results.
  """

  try:
    with (
      atomic_path(path) as tmp,
      imageio.get_writer(  # a killed writer leaves no partial mp4 at PATH
        tmp, fps=fps, codec='libx264', macro_block_size=1, ffmpeg_log_level='error'
      ) as w,
    ):
      for f in frames:
        w.append_data(f)
    return path
  except Exception as e:  # pylint: disable=broad-except
    if os.path.exists(path):
      os.remove(path)
    gif = os.path.splitext(path)[0] + '.gif'
    print(
      f'warning: could not write {os.path.basename(path)} ({type(e).__name__}: {e}); '
      f'writing {os.path.basename(gif)} instead (pip install imageio-ffmpeg for mp4)',
      file=sys.stderr,
    )
    with atomic_path(gif) as tmp:
      imageio.mimsave(tmp, list(frames), duration=1000.0 / fps, loop=0)
    return gif


def plot_joints(
  path: str,
  qpos: np.ndarray,
  targets: np.ndarray,
  rewards: np.ndarray,
  title: str,
  spread: np.ndarray | None = None,
) -> None:
  """14 panels: commanded joint target and observed qpos over time (like the original's plots).

  spread (T, 14), with temporal ensembling: target +- the weighted std of the averaged predictions.
  """

  matplotlib.use('Agg')

  t = np.arange(targets.shape[0])
  fig, axes = plt.subplots(7, 2, figsize=(12, 14), sharex=True)
  for j, name in enumerate(constants.JOINT_NAMES):
    ax = axes[j % 7, j // 7]
    ax.plot(t, targets[:, j], label='target (action)', lw=1.2)
    if spread is not None:
      ax.fill_between(
        t,
        targets[:, j] - spread[:, j],
        targets[:, j] + spread[:, j],
        alpha=0.25,
        lw=0,
        label='+- ensemble spread',
      )
    ax.plot(t, qpos[:, j], label='observed qpos', lw=1.0, ls='--')
    ax.set_title(name, fontsize=9)
    ax.tick_params(labelsize=7)
  ax2 = axes[0, 1].twinx()
  ax2.step(t, rewards, where='post', color='grey', alpha=0.4, lw=0.8)
  ax2.set_ylim(-0.2, 4.5)
  ax2.set_ylabel('stage', fontsize=7)
  axes[0, 0].legend(fontsize=7)
  for ax in axes[-1]:
    ax.set_xlabel('control step')
  fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  save_figure_atomic(fig, path, dpi=90)
  plt.close(fig)


def spread_summary(res) -> dict | None:
  """Mean temporal-ensemble spread per joint (weighted std of the averaged predictions, in joint units)
  over all steps, for the successful and the failed rollouts; None in open loop."""
  if res.ensemble_spread is None:
    return None

  sp = np.asarray(res.ensemble_spread, np.float64)  # (N, T, 14)

  def mean(mask):
    return [round(float(v), 6) for v in sp[mask].mean(axis=(0, 1))] if mask.any() else None

  return {
    'joint_names': list(constants.JOINT_NAMES),
    'all': mean(np.ones(len(sp), bool)),
    'success': mean(res.success),
    'failure': mean(~res.success),
    'what': 'mean over steps of the weighted std of the predictions averaged at each step',
  }


def summarize(res, task: str) -> dict:
  """The metrics block of results.json."""

  n = res.num_envs
  out = {
    'success': dict(
      stats.rate_summary(int(res.success.sum()), n),
      metric='paper: reward stage 4 reached at any step of the episode',
    ),
    'reward_at_least': {
      str(r): {'count': int((res.max_reward >= r).sum()), 'share': share}
      for r, share in res.stage_shares().items()
    },
    'mean_return': float(res.episode_return.mean()),
    'mean_max_reward': float(res.max_reward.mean()),
  }
  if res.strict_success is not None:
    out['strict_success'] = dict(
      stats.rate_summary(int(res.strict_success.sum()), n),
      metric=f'strict: envs_mjx.tasks.strict_step holds over the last {tasks.STRICT_WINDOW[task]} '
      'step(s) of the episode',
    )
  return out


def format_summary(summary: dict, n: int) -> str:
  s = summary['success']
  lines = [
    f"Success rate (stage 4 at any step): {s['rate'] * 100:.1f}%  "
    f"[{s['ci95'][0] * 100:.1f}, {s['ci95'][1] * 100:.1f}] ({s['successes']}/{n})"
  ]
  if 'strict_success' in summary:
    st = summary['strict_success']
    lines.append(
      f"Strict success (end of episode):    {st['rate'] * 100:.1f}%  "
      f"[{st['ci95'][0] * 100:.1f}, {st['ci95'][1] * 100:.1f}] ({st['successes']}/{n})"
    )
  lines.append(f"Average return: {summary['mean_return']:.2f}")
  for r, v in summary['reward_at_least'].items():
    lines.append(f"Reward >= {r}: {v['count']}/{n} = {v['share'] * 100:.1f}%")
  return '\n'.join(lines)


def check_settings(args: types.SimpleNamespace) -> tuple[list[dict], tuple[int, int] | None]:
  """The settings' bad values as ValueErrors before anything loads; returns (the sweep's settings,
  the video size or None)."""
  if args.num_envs < 1:
    raise ValueError(f'--num_envs must be >= 1, got {args.num_envs}.')
  if args.group_size < 1:
    raise ValueError(f'--group_size must be >= 1, got {args.group_size}.')
  if args.num_videos < 0:
    raise ValueError(f'--num_videos must be >= 0, got {args.num_videos}.')
  if args.episode_len is not None:
    validate.at_least('--episode_len', args.episode_len, 1)
  validate.output_dir(args.out or os.path.join(args.workdir, 'eval'), '--out' if args.out else '--workdir')
  sweep = eval_sweep.settings(args.temporal_agg, args.ensemble_m, args.query_period)
  video_size = _parse_size(args.video_size) if args.video_size else None
  if args.video_camera is not None:
    constants.check_cameras((args.video_camera,))
  return sweep, video_size


def run(args: types.SimpleNamespace) -> dict:
  """Evaluates the checkpoint as the flags say; returns results.json's dict (plus 'out_dir'), or for a
  sweep {'sweep': the table, 'runs': each setting's results, 'out_dir': OUT}."""

  t_start = time.perf_counter()
  sweep, video_size = check_settings(args)
  pol = policy_lib.load_policy(args.workdir, which=args.which, step=args.step, bf16=args.bf16)
  eval_sweep.check_periods(sweep, pol.chunk_size)
  task = resolve_task(pol.task, args.task, args.workdir)
  cameras = resolve_cameras(pol.cameras, args.cameras)
  env = registry.make(task, 'joint')
  episode_len = int(env.config.episode_len if args.episode_len is None else args.episode_len)
  load_s = time.perf_counter() - t_start

  mode = 'temporal_agg' if args.temporal_agg else 'open_loop'
  ctx = dict(
    pol=pol,
    task=task,
    cameras=cameras,
    env=env,
    episode_len=episode_len,
    load_s=load_s,
    video_size=video_size,
    device=jax.devices()[0].device_kind,
    num_devices=jax.device_count(),
  )
  name = f'{pol.which}{pol.step}_{mode}'
  if len(sweep) == 1:
    out_dir = args.out or os.path.join(args.workdir, 'eval', f'{name}_n{args.num_envs}_seed{args.seed}')
    return _run_one(args, ctx, sweep[0], out_dir)
  out_dir = args.out or os.path.join(args.workdir, 'eval', f'{name}_sweep_n{args.num_envs}_seed{args.seed}')
  if not args.quiet:
    print(
      f'act-jax eval sweep: {len(sweep)} settings ('
      f'{"; ".join(eval_sweep.describe(s, pol.chunk_size) for s in sweep)}) into {out_dir}',
      flush=True,
    )
  runs = [_run_one(args, ctx, s, os.path.join(out_dir, s['label'])) for s in sweep]
  table = eval_sweep.summarize(out_dir, sweep, runs)
  if not args.quiet:
    print(eval_sweep.format_table(table))
    print(f'Wrote {out_dir}/sweep.json, sweep.md, sweep.png')
  return {'sweep': table, 'runs': runs, 'out_dir': out_dir}


def _run_one(args: types.SimpleNamespace, ctx: dict, setting: dict, out_dir: str) -> dict:
  """_run_one_locked as OUT_DIR's only writer (a second evaluation into it is refused)."""
  with folder_lock.hold(out_dir, 'evaluation folder'):
    return _run_one_locked(args, ctx, setting, out_dir)


def _run_one_locked(args: types.SimpleNamespace, ctx: dict, setting: dict, out_dir: str) -> dict:
  """One evaluation of the loaded policy with one execution setting; writes OUT_DIR/results.json."""

  t_start = time.perf_counter()
  pol, task, cameras, env = ctx['pol'], ctx['task'], ctx['cameras'], ctx['env']
  episode_len, temporal_agg = ctx['episode_len'], setting['temporal_agg']
  os.makedirs(out_dir, exist_ok=True)
  if not args.quiet:
    print(
      f'act-jax eval: {task}, checkpoint {pol.which} step {pol.step}, '
      f'{eval_sweep.describe(setting, pol.chunk_size)}, {args.num_envs} envs '
      f'(groups of {evaluate.group_size_for(min(args.group_size, args.num_envs), args.num_envs)}), cameras {cameras} at '
      f'{pol.image_size[0]}x{pol.image_size[1]}, device {ctx["device"]}',
      flush=True,
    )
    print(
      compile_note(
        evaluate.group_size_for(min(args.group_size, args.num_envs), args.num_envs), episode_len, cameras
      ),
      flush=True,
    )

  res = evaluate.evaluate(
    env,
    pol.act,
    pol.params,
    chunk_size=pol.chunk_size,
    num_envs=args.num_envs,
    seed=args.seed,
    episode_len=episode_len,
    group_size=min(args.group_size, args.num_envs),
    cameras=cameras,
    image_size=pol.image_size,
    temporal_agg=temporal_agg,
    m=setting['m'],
    query_period=setting['query_period'],
    verbose=not args.quiet,
  )
  return write_results(args, ctx, setting, out_dir, res, t_start)


def write_results(
  args: types.SimpleNamespace,
  ctx: dict,
  setting: dict,
  out_dir: str,
  res: evaluate.EvalResult,
  t_start: float,
) -> dict:
  """OUT_DIR/results.json, videos and the joint plot of one policy's evaluation RES; returns the dict."""
  pol, task, cameras, env = ctx['pol'], ctx['task'], ctx['cameras'], ctx['env']
  episode_len, temporal_agg = ctx['episode_len'], setting['temporal_agg']
  mode = 'temporal_agg' if temporal_agg else 'open_loop'
  os.makedirs(out_dir, exist_ok=True)
  summary = summarize(res, task)

  # Media: a few successes and failures, and the joint targets of one rollout.
  t_media = time.perf_counter()
  vcam = args.video_camera or (cameras[0] if cameras else constants.CAMERA_NAMES[0])  # state-only: top
  vh, vw = ctx['video_size'] or pol.image_size
  ok = np.flatnonzero(res.success)[: args.num_videos]
  bad = np.flatnonzero(~res.success)[: args.num_videos]
  videos = []
  for label, idx in (('success', ok), ('failure', bad)):
    for i in idx:
      frames = render_frames(env.mjx_model, res.physics_qpos[i], vcam, vh, vw)
      path = os.path.join(out_dir, f'{label}_env{int(res.env_ids[i])}.mp4')
      path = write_video(path, frames, fps=1.0 / constants.DT)
      videos.append(
        {
          'path': path,
          'env_id': int(res.env_ids[i]),
          'max_reward': int(res.max_reward[i]),
          'success': bool(res.success[i]),
          'strict_success': None if res.strict_success is None else bool(res.strict_success[i]),
        }
      )
  plot_env = int(ok[0]) if len(ok) else 0
  plot_path = os.path.join(out_dir, f'joints_env{int(res.env_ids[plot_env])}.png')
  plot_joints(
    plot_path,
    res.qpos[plot_env],
    res.targets[plot_env],
    res.rewards[plot_env],
    f'{task} env {int(res.env_ids[plot_env])} ({mode}), max stage {int(res.max_reward[plot_env])}',
    spread=None if res.ensemble_spread is None else res.ensemble_spread[plot_env],
  )
  media_s = time.perf_counter() - t_media

  results = {
    'task': task,
    'workdir': os.path.abspath(pol.workdir or args.workdir),
    'checkpoint': {'which': pol.which, 'step': pol.step, 'dataset_task': pol.task},
    'num_envs': res.num_envs,
    'seed': args.seed,
    'episode_len': episode_len,
    'mode': mode,
    'ensemble_m': setting['m'] if temporal_agg else None,
    'query_period': None if temporal_agg else (setting['query_period'] or pol.chunk_size),
    'chunk_size': pol.chunk_size,
    'cameras': list(cameras),
    'image_size': list(pol.image_size),
    'bf16': bool(args.bf16),
    **summary,
    # load_s: loading the checkpoint and building the env, once per command (shared by a sweep's runs)
    'timing': {
      'load_s': ctx['load_s'],
      'compile_s': res.compile_s,
      'rollout_s': res.run_s,
      'env_steps_per_s': res.env_steps_per_s,
      'media_s': media_s,
      'total_s': ctx['load_s'] + time.perf_counter() - t_start,
      'group_size': res.group_size,
      'device': ctx['device'],
      'num_devices': ctx['num_devices'],
    },
    'videos': videos,
    'joint_plot': plot_path,
    'ensemble_spread': spread_summary(res),
    'per_env': {
      'env_id': res.env_ids.tolist(),
      'max_reward': res.max_reward.tolist(),
      'return': res.episode_return.tolist(),
      'strict_success': None if res.strict_success is None else res.strict_success.tolist(),
    },
  }
  write_json_atomic(os.path.join(out_dir, 'results.json'), results)
  if not args.quiet:
    print(format_summary(summary, res.num_envs))
    print(
      f"Timing: compile {res.compile_s:.1f} s, rollouts {res.run_s:.1f} s "
      f"({res.env_steps_per_s:.0f} env-steps/s), media {media_s:.1f} s"
    )
    print(f'Wrote {out_dir}/results.json, {len(videos)} videos, {os.path.basename(plot_path)}')
  results['out_dir'] = out_dir
  return results
