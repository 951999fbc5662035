"""Where does the policy's gripper close on the object, against where the demos' grippers close?

  python -m experiments.analysis.grasp_probe --workdir=TRAIN_WORKDIR --dataset=DEMOS [--num_envs=160]
      [--seed=1000] [--temporal_agg] [--times=90,125,150,170] [--out=DIR]

Rolls the checkpoint out on `num_envs` evaluation starts (the same starts as `experiments.eval` with
the same seed), and for the policy's rollouts and the demos alike computes, with MuJoCo's own forward
kinematics on the recorded physics state, the grasping arm's tool point (site ``<arm>_tcp``) minus the
object's position at the probe times, and the arm's gripper opening after it should have closed. The
rollouts are grouped by outcome (success, failure), so a failure mode reads off directly: a reach that
stops short (an offset the demos do not have), a gripper that closes on nothing (an opening well
below the demos'), or a grasp that is only late. Writes DIR/grasp_probe.json and DIR/grasp_probe.png.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Sequence

import matplotlib
import matplotlib.pyplot as plt
import mujoco
import numpy as np
from absl import flags

from act_jax import data as data_lib
from act_jax import evaluate
from act_jax import policy as policy_lib
from envs_mjx import dataset as dataset_lib
from envs_mjx import registry, scene
from act_jax import atomic_io
from experiments.lib import cli, compile_cache


@dataclasses.dataclass(frozen=True)
class Probe:
  """One arm's grasp of one object: the scripted times at which to look, and when it is closed."""

  arm: str  # 'left' or 'right'
  obj: int  # object index in the physics qpos (0: cube / peg, 1: socket)
  times: tuple[int, ...]  # control steps: above the object, descending, at it, closing
  closed_t: int  # a step after the scripted gripper has closed on the object


# From the scripted waypoints (ACT_FACTS): transfer_cube's right arm is above the cube at t90, at it
# from t130, closed by t170; insertion's arms are above peg / socket at t120, down at t170, closed t220.
PROBES = {
  'transfer_cube': (Probe('right', 0, (90, 125, 150, 170), 190),),
  'insertion': (Probe('right', 0, (120, 150, 170, 220), 230), Probe('left', 1, (120, 150, 170, 220), 230)),
}
GRIPPER_QPOS = {'left': 6, 'right': 13}  # the arm's gripper in the 14-dim qpos observation


def tool_minus_object(task: str, physics_qpos: np.ndarray, probe: Probe) -> np.ndarray:
  """(N, T, nq) physics qpos -> (N, T, 3) world-frame tool point minus object position, in metres."""

  model = scene.make_model(task, 'joint')
  pq = np.asarray(physics_qpos, np.float64)
  if pq.ndim != 3 or pq.shape[-1] != model.nq:
    raise ValueError(f'physics_qpos must be (N, T, {model.nq}) for {task}, got shape {pq.shape}.')
  d = mujoco.MjData(model)
  site = model.site(f'{probe.arm}_tcp').id
  tool = np.empty(pq.shape[:2] + (3,))
  for i in range(pq.shape[0]):
    for t in range(pq.shape[1]):
      d.qpos[:] = pq[i, t]
      mujoco.mj_kinematics(model, d)
      tool[i, t] = d.site_xpos[site]
  obj = data_lib.object_state(pq).reshape(pq.shape[:2] + (-1, 3))[:, :, probe.obj]  # (N, T, 3)
  return tool - obj


def _stats(offsets: np.ndarray, opening: np.ndarray, probe: Probe) -> dict:
  """Mean and sd of the offsets at the probe times and of the gripper opening, over one group."""
  out = {'count': int(offsets.shape[0])}
  if not offsets.shape[0]:
    return out
  out['offset_m'] = {
    str(t): {
      'mean': offsets[:, t].mean(0).round(5).tolist(),
      'sd': offsets[:, t].std(0).round(5).tolist(),
      'mean_xy_dist': float(np.linalg.norm(offsets[:, t, :2], axis=-1).mean().round(5)),
    }
    for t in probe.times
  }
  out['gripper_opening_closed_t'] = {
    'mean': float(opening.mean().round(4)),
    'sd': float(opening.std().round(4)),
  }
  return out


def analyse(
  task: str,
  rollout_pq: np.ndarray,
  rollout_qpos: np.ndarray,
  success: np.ndarray,
  demo_pq: np.ndarray,
  demo_qpos: np.ndarray,
) -> dict:
  """Per probe: offsets and gripper openings of the demos, the successful and the failed rollouts."""
  success = np.asarray(success, bool)
  result = {'task': task, 'probes': []}
  for probe in PROBES[task]:
    g = GRIPPER_QPOS[probe.arm]
    roll, demo = tool_minus_object(task, rollout_pq, probe), tool_minus_object(task, demo_pq, probe)
    r_open, d_open = (
      np.asarray(rollout_qpos)[:, probe.closed_t, g],
      np.asarray(demo_qpos)[:, probe.closed_t, g],
    )
    result['probes'].append(
      {
        **dataclasses.asdict(probe),
        'demos': _stats(demo, d_open, probe),
        'success': _stats(roll[success], r_open[success], probe),
        'failure': _stats(roll[~success], r_open[~success], probe),
        '_arrays': {
          'demos': (demo, d_open),
          'success': (roll[success], r_open[success]),
          'failure': (roll[~success], r_open[~success]),
        },
      }
    )
  return result


def format_table(result: dict) -> str:
  lines = []
  for p in result['probes']:
    lines.append(
      f"{p['arm']} arm, object {p['obj']}: tool point - object (x, y, z) in cm, and the gripper "
      f"opening at t={p['closed_t']} (normalised, 0 = shut)"
    )
    for group in ('demos', 'success', 'failure'):
      s = p[group]
      if not s['count']:
        lines.append(f'  {group:8s} n=  0')
        continue
      cells = '  '.join(
        f"t{t}: ({', '.join(f'{100 * v:+.1f}' for v in s['offset_m'][str(t)]['mean'])})" for t in p['times']
      )
      o = s['gripper_opening_closed_t']
      lines.append(f"  {group:8s} n={s['count']:3d}  {cells}  opening {o['mean']:.2f} +- {o['sd']:.2f}")
  return '\n'.join(lines)


def plot(result: dict, path: str) -> None:
  """Per probe: x-z offsets at the probe time when the tool should be at the object, and openings."""

  matplotlib.use('Agg')

  probes = result['probes']
  fig, axes = plt.subplots(len(probes), 2, figsize=(10, 4 * len(probes)), squeeze=False)
  colours = {'demos': 'tab:blue', 'success': 'tab:green', 'failure': 'tab:red'}
  for row, p in zip(axes, probes):
    t = p['times'][2]
    for group, (off, opening) in p['_arrays'].items():
      if len(off):
        row[0].scatter(
          100 * off[:, t, 0], 100 * off[:, t, 2], s=10, c=colours[group], label=f'{group} ({len(off)})'
        )
        row[1].hist(opening, bins=np.linspace(-0.1, 1.0, 45), alpha=0.5, color=colours[group], label=group)
    row[0].set(
      xlabel='tool - object, x (cm)', ylabel='tool - object, z (cm)', title=f"{p['arm']} arm at t={t}"
    )
    row[1].set(
      xlabel=f"gripper opening at t={p['closed_t']} (0 = shut)",
      ylabel='rollouts',
      title='does the gripper close on the object?',
    )
    row[0].legend(fontsize=8)
    row[1].legend(fontsize=8)
  fig.suptitle(f"{result['task']}: where the gripper closes, policy vs demos")
  fig.tight_layout()
  atomic_io.save_figure_atomic(fig, path, dpi=110)
  plt.close(fig)


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('workdir', None, 'training workdir (holds checkpoints/, config.json)', required=True)
  flags.DEFINE_string('dataset', None, 'the demos the policy was trained on', required=True)
  flags.DEFINE_enum('which', 'best', ['best', 'latest'], 'checkpoint kind')
  flags.DEFINE_integer('step', None, 'a specific saved step (default: newest)')
  flags.DEFINE_integer('num_envs', 160, 'evaluation rollouts to probe')
  flags.DEFINE_integer('seed', 1000, 'evaluation reset seed (as experiments.eval)')
  flags.DEFINE_bool('temporal_agg', False, 'temporal ensemble (default: open loop)')
  flags.DEFINE_integer('group_size', 50, 'envs per jitted scan')
  flags.DEFINE_integer(
    'episode_len', None, 'control steps per rollout (default: the env, 400; must pass the probe times)'
  )
  flags.DEFINE_string('out', None, 'output folder (default: WORKDIR/grasp_probe)')
  compile_cache.define_flag()


def main(argv: Sequence[str]) -> dict:
  cli.no_positional(argv)
  args = flags.FLAGS
  compile_cache.enable(args.compilation_cache)
  if args.num_envs < 1:
    raise ValueError(f'--num_envs must be >= 1, got {args.num_envs}.')
  cli.require_dataset(args.dataset)

  dataset = dataset_lib.read_dataset(args.dataset)
  t0 = time.perf_counter()
  pol = policy_lib.load_policy(args.workdir, which=args.which, step=args.step)
  task = pol.task or dataset.task
  if task != dataset.task:
    raise ValueError(f'the checkpoint was trained on {task} but --dataset holds {dataset.task} demos.')
  env = registry.make(task, 'joint')
  episode_len = int(args.episode_len or env.config.episode_len)
  last = max(max(p.times + (p.closed_t,)) for p in PROBES[task])
  if episode_len <= last:
    raise ValueError(f'--episode_len={episode_len} ends before the last probe step ({last}); pass more.')
  res = evaluate.evaluate(
    env,
    pol.act,
    pol.params,
    chunk_size=pol.chunk_size,
    num_envs=args.num_envs,
    seed=args.seed,
    episode_len=episode_len,
    group_size=args.group_size,
    cameras=pol.cameras,
    image_size=pol.image_size,
    temporal_agg=args.temporal_agg,
    verbose=True,
  )
  eps = dataset.episodes
  result = analyse(
    task,
    res.physics_qpos,
    res.qpos,
    res.success,
    np.stack([e['physics_qpos'] for e in eps]),
    np.stack([e['qpos'] for e in eps]),
  )
  result.update(
    workdir=args.workdir,
    dataset=dataset.path,
    num_envs=args.num_envs,
    seed=args.seed,
    mode='temporal_agg' if args.temporal_agg else 'open_loop',
    checkpoint_step=pol.step,
    success_rate=float(res.success.mean()),
  )
  out = args.out or os.path.join(args.workdir, 'grasp_probe')
  os.makedirs(out, exist_ok=True)
  plot(result, os.path.join(out, 'grasp_probe.png'))
  for p in result['probes']:
    p.pop('_arrays')
  atomic_io.write_json_atomic(os.path.join(out, 'grasp_probe.json'), result)
  print(format_table(result))
  print(f'Wrote {out}/grasp_probe.json and grasp_probe.png ({time.perf_counter() - t0:.0f} s)')
  return result


if __name__ == '__main__':
  cli.run(main, define_flags)
