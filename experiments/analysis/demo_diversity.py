"""How different are style-'human' demos from style-'scripted' ones? (envs_mjx/demo_style.py)

  python -m experiments.analysis.demo_diversity --task=transfer_cube --out=DIR [--num_episodes=50]
      [--num_paths=20] [--seed=0]

Runs the first `num_episodes` demos of the seed in both styles on MuJoCo's C engine
(envs_mjx.native.scripted_demo: EE rollout, joint replay, strict check; under a second per demo), so
episode i of both styles starts from the same object poses. Per episode it measures, on the recorded
(joint replay) demo: the time to grasp (first step at reward stage >= 1: the right gripper on the cube,
or both grippers on peg and socket), the time to stage 4 (cube held by the left gripper / peg on the
pin), each tool's path length, the strict verdict, and for style 'human' the mean distance of the tools
from the same start's scripted path and the drawn style (pauses, approach sides, grasp heights).
Writes DIR/demo_diversity_<task>.json (per episode and summarised: mean, sd, min, max per style),
DIR/demo_diversity_<task>.md (the summary table) and DIR/demo_diversity_<task>.png (the first
`num_paths` tool paths of each style overlaid: top view, side view, tool height over time).
"""

from __future__ import annotations

import functools
import os
import time
from typing import Sequence

import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from absl import flags

from act_jax import folder_lock
from envs_mjx import collect, native, scene, scripted, tasks
from envs_mjx import constants as c
from envs_mjx import demo_style
from act_jax import atomic_io
from experiments.lib import cli

METRICS = (  # (key, label, unit)
  ('time_to_grasp', 'time to grasp (stage >= 1)', 'steps'),
  ('time_to_stage4', 'time to stage 4', 'steps'),
  ('path_length_left', 'left tool path length', 'm'),
  ('path_length_right', 'right tool path length', 'm'),
  ('dist_to_scripted', 'mean tool distance to the same start\'s scripted path', 'mm'),
  ('pause_steps', 'pause steps (total per episode)', 'steps'),
  ('grasp_dz_left', 'left grasp height offset', 'mm'),
  ('grasp_dz_right', 'right grasp height offset', 'mm'),
  ('strict_success', 'strict success', 'share'),
)


def _onset(reward: np.ndarray, stage: int) -> float:
  hit = np.asarray(reward) >= stage
  return float(np.argmax(hit)) if hit.any() else float('nan')


@functools.lru_cache(maxsize=None)
def _plan_fn(task: str):
  """Jitted episode key -> the style-'human' plan (the one native.scripted_demo plays for that key)."""

  def plan(key):
    poses = tasks.sample_object_poses(task, jax.random.split(key)[0])
    return demo_style.make_plan(task, 'human', scripted.waypoints(task, poses), demo_style.style_key(key))

  return jax.jit(plan)


def episode_metrics(task: str, demo: dict, style: str, key: jax.Array, scripted_tool: np.ndarray) -> dict:
  """The per-episode figures of one demo (`scripted_tool`: the same start's scripted replay tool path)."""
  tool = demo['replay_tool']  # (T, 2, 3) left, right
  steps = np.linalg.norm(np.diff(tool, axis=0), axis=-1)  # (T-1, 2)
  out = dict(
    time_to_grasp=_onset(demo['reward'], 1),
    time_to_stage4=_onset(demo['reward'], 4),
    path_length_left=float(steps[:, 0].sum()),
    path_length_right=float(steps[:, 1].sum()),
    strict_success=float(demo['strict_success']),
  )
  if style == 'human':
    p = _plan_fn(task)(key)
    out.update(
      dist_to_scripted=float(1000 * np.linalg.norm(tool - scripted_tool, axis=-1).mean()),
      pause_steps=float(np.asarray(p.pauses).sum()),
      grasp_dz_left=float(1000 * p.grasp_dz[0]),
      grasp_dz_right=float(1000 * p.grasp_dz[1]),
      approach_side_left=float(np.sign(p.side[0])),
      approach_side_right=float(np.sign(p.side[1])),
    )
  else:
    out.update(dist_to_scripted=0.0, pause_steps=0.0, grasp_dz_left=0.0, grasp_dz_right=0.0)
  return out


def summarize(rows: Sequence[dict]) -> dict:
  """mean, sd, min, max of every metric over the episodes (NaN, a stage never reached, left out)."""
  out = {}
  for k in rows[0]:
    v = np.array([r[k] for r in rows], np.float64)
    v = v[np.isfinite(v)]
    out[k] = (
      dict(mean=float(v.mean()), sd=float(v.std()), min=float(v.min()), max=float(v.max()), n=int(v.size))
      if v.size
      else dict(mean=None, sd=None, min=None, max=None, n=0)
    )
  return out


def format_table(result: dict) -> str:
  """The summary as a markdown table: one row per metric, one column per style."""
  styles = list(result['summary'])
  lines = [
    f"Demo diversity, {result['task']}: {result['num_episodes']} episodes per style (seed {result['seed']}, "
    'C engine); mean +- sd [min, max] across episodes.',
    '',
    '| metric | ' + ' | '.join(styles) + ' |',
    '|---|' + '---|' * len(styles),
  ]
  for key, label, unit in METRICS:
    cells = []
    for s in styles:
      m = result['summary'][s].get(key)
      if m is None or m['n'] == 0:
        cells.append('-')
      else:
        cells.append(f"{m['mean']:.3g} +- {m['sd']:.2g} [{m['min']:.3g}, {m['max']:.3g}]")
    lines.append(f'| {label} ({unit}) | ' + ' | '.join(cells) + ' |')
  sides = result['summary']['human']
  if 'approach_side_left' in sides:
    lines.append('')
    lines.append(
      'approach side (+1 / -1, share of +1): left '
      f"{(1 + sides['approach_side_left']['mean']) / 2:.2f}, right {(1 + sides['approach_side_right']['mean']) / 2:.2f}"
    )
  return '\n'.join(lines) + '\n'


def plot(task: str, paths: dict[str, list[np.ndarray]], path: str) -> None:
  """Per style (row): the tool paths (T, 2, 3) overlaid, top view, side view, tool height over time."""
  matplotlib.use('Agg')
  fig, axes = plt.subplots(len(paths), 3, figsize=(15, 4.2 * len(paths)), squeeze=False)
  colours = {'left': 'tab:blue', 'right': 'tab:red'}
  for row, (style, tools) in zip(axes, paths.items()):
    for tool in tools:
      for i, arm in enumerate(c.ARMS):
        kw = dict(color=colours[arm], alpha=0.35, lw=0.8)
        row[0].plot(tool[:, i, 0], tool[:, i, 1], **kw)
        row[1].plot(tool[:, i, 0], tool[:, i, 2], **kw)
        row[2].plot(np.arange(len(tool)), tool[:, i, 2], **kw)
    n = len(tools)
    row[0].set(xlabel='x (m)', ylabel='y (m)', title=f'{style}: {n} tool paths, top view')
    row[1].set(xlabel='x (m)', ylabel='z (m)', title=f'{style}: side view')
    row[2].set(xlabel='step (50 Hz)', ylabel='tool z (m)', title=f'{style}: tool height over time')
    for arm, col in colours.items():
      row[2].plot([], [], color=col, label=f'{arm} arm')
    row[2].legend(fontsize=8)
  for col in range(3):  # the same axes for both styles
    lims = [(a.get_xlim(), a.get_ylim()) for a in axes[:, col]]
    for a in axes[:, col]:
      a.set_xlim(min(x[0] for x, _ in lims), max(x[1] for x, _ in lims))
      a.set_ylim(min(y[0] for _, y in lims), max(y[1] for _, y in lims))
  fig.suptitle(f'{task}: recorded tool paths, demo style scripted vs human (same starts)')
  fig.tight_layout()
  atomic_io.save_figure_atomic(fig, path, dpi=90)
  plt.close(fig)


def run(task: str, out: str, num_episodes: int = 50, num_paths: int = 20, seed: int = 0, log=print) -> dict:
  """Both styles' first `num_episodes` demos of `seed` on the C engine; writes and returns the result."""
  c.check_task(task)
  if num_episodes < 2:
    raise ValueError(f'--num_episodes must be >= 2 (a spread needs two episodes), got {num_episodes}')
  if num_paths < 0:
    raise ValueError(f'--num_paths must be >= 0, got {num_paths}')
  with folder_lock.hold(out, 'analysis folder'):
    models = (scene.make_model(task, 'ee'), scene.make_model(task, 'joint'))
    keys = collect.episode_keys(seed, 0, num_episodes)
    rows = {s: [] for s in demo_style.STYLES}
    paths = {s: [] for s in demo_style.STYLES}
    t0 = time.perf_counter()
    for i, k in enumerate(keys):
      tool_s = None
      for s in demo_style.STYLES:  # 'scripted' first: the human demo is compared with it
        d = native.scripted_demo(task, k, models=models, demo_style=s)
        tool_s = d['replay_tool'] if s == 'scripted' else tool_s
        rows[s].append(episode_metrics(task, d, s, k, tool_s))
        if i < num_paths:
          paths[s].append(d['replay_tool'])
      if (i + 1) % 5 == 0 or i + 1 == num_episodes:
        el = time.perf_counter() - t0
        log(
          f'{i + 1}/{num_episodes} episodes x {len(demo_style.STYLES)} styles ({(i + 1) / el:.2f} episodes/s, '
          f'ETA {el / (i + 1) * (num_episodes - i - 1):.0f} s)'
        )
    result = dict(
      task=task,
      seed=seed,
      num_episodes=num_episodes,
      engine='mujoco C (envs_mjx.native.scripted_demo)',
      human_ranges=dict(vars(demo_style.HUMAN)),
      summary={s: summarize(r) for s, r in rows.items()},
      episodes=rows,
    )
    base = os.path.join(out, f'demo_diversity_{task}')
    atomic_io.write_json_atomic(base + '.json', result)
    atomic_io.write_text_atomic(base + '.md', format_table(result))
    if num_paths:
      plot(task, paths, base + '.png')
  return result


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('task', 'transfer_cube', f"one of {', '.join(c.TASKS)}")
  flags.DEFINE_string('out', None, 'output folder', required=True)
  flags.DEFINE_integer('num_episodes', 50, 'episodes per style (the statistics)')
  flags.DEFINE_integer('num_paths', 20, 'tool paths per style overlaid in the PNG (0: no PNG)')
  flags.DEFINE_integer(
    'seed', 0, 'run seed: episode i uses fold_in(PRNGKey(seed), i), as experiments.collect'
  )


def main(argv: Sequence[str]) -> None:
  cli.no_positional(argv)
  a = flags.FLAGS
  result = run(a.task, a.out, a.num_episodes, a.num_paths, a.seed, log=lambda m: print(m, flush=True))
  print(format_table(result), end='')
  print(f'Wrote {a.out}/demo_diversity_{a.task}.json, .md' + (', .png' if a.num_paths else ''))


if __name__ == '__main__':
  cli.run(main, define_flags)
