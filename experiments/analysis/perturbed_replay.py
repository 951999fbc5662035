"""How much action error do the tasks tolerate, and is MJX more fragile than MuJoCo's C engine?
(a diagnostic of the evaluation gap to the original)

  python -m experiments.analysis.perturbed_replay --dataset=DIR [--sigmas=0,0.01,0.02,0.03,0.04]
      [--num_episodes=48] [--seed=0] [--out=FILE.json]

Each demo's recorded joint actions are replayed from its own start state with one constant offset on
the twelve arm joints (drawn per demo from N(0, sigma) rad; the grippers untouched), the same offsets
in both engines: MJX (float32, ``AlohaEnv.step``, vmapped) and the C engine (float64, ``mj_step``
through :mod:`envs_mjx.native`). Per sigma the table gives each engine's success (paper metric: reward
4 reached) and strict success, and the episodes only one engine succeeds on, with McNemar's exact p.
A clearly higher C rate would mean that MJX's contacts let grasps fail that the reference physics
keeps, i.e. part of a policy's failures would be the simulator's.
"""

from __future__ import annotations

import time
from typing import Sequence

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from absl import flags

from envs_mjx import collect, native, registry, scene, tasks
from envs_mjx import constants as c
from envs_mjx import dataset as dataset_lib
from experiments.lib import cli, compile_cache
from act_jax.compare import paired_table
from act_jax.atomic_io import write_json_atomic

ARM_JOINTS = np.r_[0:6, 7:13]  # the 14-dim joint action without the two grippers


def arm_offsets(num_episodes: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
  """(E, 14) constant action offsets: N(0, sigma) on the arm joints, 0 on the grippers."""
  if sigma < 0:
    raise ValueError(f'--sigmas must be >= 0 rad, got {sigma}.')
  off = np.zeros((num_episodes, 14))
  off[:, ARM_JOINTS] = rng.normal(0.0, sigma, (num_episodes, len(ARM_JOINTS)))
  return off


def tool_shift_mm(task: str, physics_qpos: np.ndarray, sigma: float, rng: np.random.Generator) -> float:
  """Median distance (mm) each tool centre point moves when N(0, sigma) offsets are added to the arm
  joints of the given physics states (S, nq), by forward kinematics: what an offset means at the tool."""

  m = scene.make_model(task, 'joint')
  d = mujoco.MjData(m)
  tcp = [m.site(f'{a}_tcp').id for a in c.ARMS]
  arm_qpos = np.asarray(c.STATE_QPOS_INDEX)[ARM_JOINTS]  # the arm joints' physics-qpos addresses
  shifts = []
  for q in np.asarray(physics_qpos, np.float64):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    before = d.site_xpos[tcp].copy()
    d.qpos[arm_qpos] = q[arm_qpos] + rng.normal(0.0, sigma, len(arm_qpos))
    mujoco.mj_kinematics(m, d)
    shifts += list(np.linalg.norm(d.site_xpos[tcp] - before, axis=1))
  return 1000.0 * float(np.median(shifts))


def _mjx_replay_fn(task: str):
  env = registry.make(task, 'joint')

  def replay(poses, actions):  # (n_obj, 7), (T, 14) -> highest stage, strict success
    def body(s, a):
      s2 = env.step(s, a)
      return s2, (s2.reward, s2.info['strict'])

    _, (reward, strict) = jax.lax.scan(body, env.reset_to(poses), actions)
    return jp.max(reward), tasks.strict_success(task, strict)

  return jax.jit(jax.vmap(replay))


def replay_both(task: str, poses: np.ndarray, actions: np.ndarray, mjx_fn=None) -> dict[str, np.ndarray]:
  """Highest stage and strict success of each episode in MJX and in C: poses (E, n_obj, 7), actions (E, T, 14)."""

  mjx_fn = mjx_fn or _mjx_replay_fn(task)
  stage, strict = collect.map_in_cpu_chunks(
    mjx_fn, np.asarray(poses, np.float32), np.asarray(actions, np.float32)
  )
  model = scene.make_model(task, 'joint')
  c_stage, c_strict = [], []
  for i in range(len(poses)):
    rec = native.rollout(task, 'joint', poses[i], actions[i].astype(np.float32), model=model)
    c_stage.append(int(rec['reward'].max())), c_strict.append(bool(tasks.strict_success(task, rec['strict'])))
  return {
    'mjx_stage': stage.astype(int),
    'mjx_strict': strict.astype(bool),
    'c_stage': np.array(c_stage),
    'c_strict': np.array(c_strict),
  }


def run(
  task: str, poses: np.ndarray, actions: np.ndarray, sigmas: Sequence[float], seed: int = 0, log=print
) -> list[dict]:
  """One row per sigma (see the module doc); poses (E, n_obj, 7), actions (E, T, 14)."""
  if len(poses) != len(actions) or not len(poses):
    raise ValueError(
      f'need one start pose per action sequence and at least one, got {len(poses)} and {len(actions)}.'
    )
  rng = np.random.default_rng(seed)
  mjx_fn = _mjx_replay_fn(task)
  rows = []
  for sigma in sigmas:
    t0 = time.time()
    out = replay_both(task, poses, actions + arm_offsets(len(poses), sigma, rng)[:, None, :], mjx_fn)
    paired = paired_table(out['mjx_stage'] == 4, out['c_stage'] == 4)
    row = {
      'sigma_rad': float(sigma),
      'episodes': len(poses),
      'mjx_success': paired['a_rate'],
      'c_success': paired['b_rate'],
      'mjx_strict': float(out['mjx_strict'].mean()),
      'c_strict': float(out['c_strict'].mean()),
      'only_mjx': paired['a_only'],
      'only_c': paired['b_only'],
      'mcnemar_exact_p': paired['mcnemar_exact_p'],
      'mjx_stages': np.bincount(out['mjx_stage'], minlength=5).tolist(),
      'c_stages': np.bincount(out['c_stage'], minlength=5).tolist(),
      'wall_s': time.time() - t0,
    }
    log(
      f"sigma {sigma:.3f} rad: MJX {100 * row['mjx_success']:5.1f} % (strict {100 * row['mjx_strict']:5.1f} %), "
      f"C {100 * row['c_success']:5.1f} % (strict {100 * row['c_strict']:5.1f} %), only MJX {row['only_mjx']}, "
      f"only C {row['only_c']}, p {row['mcnemar_exact_p']:.3f}  [{row['wall_s']:.0f} s]"
    )
    rows.append(row)
  return rows


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('dataset', None, 'a dataset written by experiments.collect', required=True)
  flags.DEFINE_string('sigmas', '0,0.01,0.02,0.03,0.04', 'comma-separated offset std devs, rad')
  flags.DEFINE_integer('num_episodes', 48, 'the first N demos of the dataset')
  flags.DEFINE_integer('seed', 0, 'offset seed')
  flags.DEFINE_string('out', None, 'write the table as JSON here')
  compile_cache.define_flag()


def main(argv: Sequence[str]) -> dict:
  cli.no_positional(argv)
  args = flags.FLAGS
  compile_cache.enable(args.compilation_cache)
  cli.require_dataset(args.dataset)
  try:
    sigmas = [float(s) for s in args.sigmas.split(',') if s.strip()]
  except ValueError as e:
    raise ValueError(f'--sigmas must be comma-separated numbers, got {args.sigmas!r}.') from e
  if not sigmas or min(sigmas) < 0:
    raise ValueError(f'--sigmas needs at least one value, each >= 0 rad, got {args.sigmas!r}.')
  if args.num_episodes < 1:
    raise ValueError(f'--num_episodes must be >= 1, got {args.num_episodes}.')

  ds = dataset_lib.read_dataset(args.dataset)
  episodes = list(ds.episodes)[: args.num_episodes]
  n_obj = len(c.OBJECT_START_RANGES[ds.task])
  adr = scene.object_qpos_adr(scene.make_model(ds.task, 'joint'))
  poses = np.stack([ep['physics_qpos'][0, adr : adr + 7 * n_obj].reshape(n_obj, 7) for ep in episodes])
  actions = np.stack([ep['action'] for ep in episodes])
  print(
    f'{ds.task}: {len(episodes)} demos replayed with constant arm-joint offsets, MJX against the C engine'
  )
  rows = run(ds.task, poses, actions, sigmas, args.seed)
  states = np.concatenate([ep['physics_qpos'][[100, 200, 300]] for ep in episodes])  # (3 E, nq)
  for row in rows:  # what each sigma means at the tool (a separate stream: the replays stay as they are)
    row['tool_shift_mm_median'] = tool_shift_mm(
      ds.task, states, row['sigma_rad'], np.random.default_rng(args.seed)
    )
    print(
      f"sigma {row['sigma_rad']:.3f} rad: median tool shift {row['tool_shift_mm_median']:.1f} mm "
      '(forward kinematics at t = 100, 200, 300)'
    )
  table = {'task': ds.task, 'dataset': args.dataset, 'seed': args.seed, 'rows': rows}
  if args.out:
    write_json_atomic(args.out, table)
  return table


if __name__ == '__main__':
  cli.run(main, define_flags)
