"""The same demos on MuJoCo's C engine (mujoco.mj_step): the reference for cross-checks and benchmarks.

Mirrors env.AlohaEnv step for step in numpy, so MJX results can be compared with the C physics on the
same model, actions and contact semantics.
"""

from __future__ import annotations

import functools

import jax
import mujoco
import numpy as np

from envs_mjx import constants as c
from envs_mjx import demo_style as style_lib
from envs_mjx import env as env_lib
from envs_mjx import scene
from envs_mjx import scripted
from envs_mjx import tasks

_QPOS14 = np.array(c.STATE_QPOS_INDEX)


def observe_qpos(d: mujoco.MjData) -> np.ndarray:
  q = d.qpos[_QPOS14].copy()
  q[6] = c.normalize_gripper(d.qpos[6])
  q[13] = c.normalize_gripper(d.qpos[14])
  return q


def observe_qvel(d: mujoco.MjData) -> np.ndarray:
  """env.observe's qvel: per arm 6 joint velocities + the gripper's in normalised units per second."""
  v = d.qvel[_QPOS14].copy()
  scale = c.GRIPPER_POS_OPEN - c.GRIPPER_POS_CLOSE
  v[6], v[13] = d.qvel[6] / scale, d.qvel[14] / scale
  return v


def reset(m: mujoco.MjModel, d: mujoco.MjData, object_poses: np.ndarray, control: str) -> None:
  mujoco.mj_resetData(m, d)
  d.qpos[:] = scene.start_qpos(m, object_poses)
  if control == "joint":
    d.ctrl[:] = np.concatenate([c.START_ARM_POSE] * 2)
  else:
    left0, right0 = scripted.init_tool_positions()
    d.mocap_pos[:] = np.stack([left0, right0])
    d.mocap_quat[:] = np.array([1.0, 0, 0, 0])
    d.ctrl[:] = np.concatenate([c.START_ARM_POSE[6:8]] * 2)
  mujoco.mj_forward(m, d)


def _stage_and_strict(task, m, d, object_ids):
  t = tasks.touching_native(task, m, d)
  t = {k: np.bool_(v) for k, v in t.items()}
  return int(tasks.reward_stage(task, t)), bool(tasks.strict_step(task, t, d.xpos[object_ids]))


def rollout(
  task: str, control: str, object_poses: np.ndarray, actions: np.ndarray, model: mujoco.MjModel | None = None
) -> dict[str, np.ndarray]:
  """Runs `actions` (T, 14 joint or 16 EE) from the start state; returns per-step records."""
  m = model if model is not None else scene.make_model(task, control)
  d = mujoco.MjData(m)
  reset(m, d, object_poses, control)
  object_ids = np.array([m.body(b).id for b in tasks.OBJECT_BODIES[task]])
  tcp = np.array([m.site(f"{a}_tcp").id for a in c.ARMS])
  n_substeps = int(env_lib.default_config().n_substeps)
  rec = {k: [] for k in ("qpos", "qvel", "physics_qpos", "reward", "strict", "tool")}
  for a in actions:
    rec["qpos"].append(observe_qpos(d))
    rec["qvel"].append(observe_qvel(d))
    rec["physics_qpos"].append(d.qpos.copy())
    rec["tool"].append(d.site_xpos[tcp].copy())
    if control == "joint":
      ctrl = []
      for arm in range(2):
        s = c.unnormalize_gripper(a[7 * arm + 6])
        ctrl += list(a[7 * arm : 7 * arm + 6]) + [s, -s]
      d.ctrl[:] = ctrl
    else:
      d.mocap_pos[:] = np.stack([a[0:3], a[8:11]])
      d.mocap_quat[:] = np.stack([a[3:7], a[11:15]])
      g = c.unnormalize_gripper(np.array([a[7], a[15]]))
      d.ctrl[:] = [g[0], -g[0], g[1], -g[1]]
    for _ in range(n_substeps):
      mujoco.mj_step(m, d)
    r, s = _stage_and_strict(task, m, d, object_ids)
    rec["reward"].append(r)
    rec["strict"].append(s)
  return {k: np.asarray(v) for k, v in rec.items()}


@functools.lru_cache(maxsize=None)
def _scripted_plan_fn(
  task: str, noise_scale: float, episode_len: int, demo_style: str, ranges: style_lib.HumanRanges
):
  """Jitted (key) -> (object poses (n_obj, 7), EE actions (T, 16)): the same draws as collect._episode."""

  def plan(key):
    pose_key, noise_key = jax.random.split(key)
    object_poses = tasks.sample_object_poses(task, pose_key)
    left, right = scripted.waypoints(task, object_poses)
    if noise_scale > 0:
      kl, kr = jax.random.split(noise_key)
      left, right = scripted.add_noise(left, kl, noise_scale), scripted.add_noise(right, kr, noise_scale)
    p = style_lib.make_plan(task, demo_style, (left, right), style_lib.style_key(key), ranges)
    return object_poses, style_lib.actions(task, demo_style, p, episode_len)

  return jax.jit(plan)


def scripted_demo(
  task: str,
  key: jax.Array,
  *,
  noise_scale: float = 0.0,
  episode_len: int | None = None,
  models: tuple[mujoco.MjModel, mujoco.MjModel] | None = None,
  demo_style: str = "scripted",
  human_ranges: style_lib.HumanRanges = style_lib.HUMAN,
) -> dict[str, np.ndarray]:
  """One scripted demo on the C engine, following collect._episode's recipe step for step.

  The scripted EE policy is rolled out in the EE scene, its observed joint trajectory (grippers replaced
  by the opening in force, one step behind as in the original's recording) is replayed in the joint
  scene, and the replay is verified with the strict check. `key` is an episode key of
  `collect.episode_keys`, so demo i here starts where MJX's demo i starts. `models` = (EE, joint)
  MjModels, built once by the caller for many demos. `demo_style` (envs_mjx.demo_style) plays the script
  as it is ('scripted') or in the episode's random human style ('human', with `human_ranges`). Returns the replay's records and the verdicts.
  """
  m_ee, m_j = (
    models if models is not None else (scene.make_model(task, "ee"), scene.make_model(task, "joint"))
  )
  if episode_len is None:
    episode_len = int(env_lib.default_config().episode_len)
  object_poses, ee_actions = (
    np.asarray(x, np.float64)
    for x in _scripted_plan_fn(
      task, noise_scale, episode_len, style_lib.check_style(demo_style), human_ranges
    )(key)
  )
  ee = rollout(task, "ee", object_poses, ee_actions, model=m_ee)
  grip_in_force = np.concatenate([np.zeros((1, 2)), ee_actions[:-1, [7, 15]]])  # (T, 2)
  actions = ee["qpos"].copy()  # (T, 14): the EE scene's joints observed at step t
  actions[:, 6], actions[:, 13] = grip_in_force[:, 0], grip_in_force[:, 1]
  rep = rollout(task, "joint", object_poses, actions, model=m_j)
  return dict(
    action=actions,
    qpos=rep["qpos"],
    qvel=rep["qvel"],
    physics_qpos=rep["physics_qpos"],
    reward=rep["reward"],
    strict_flags=rep["strict"],
    init_object_poses=object_poses,
    max_reward=int(rep["reward"].max()),
    success=bool(rep["reward"].max() == 4),
    strict_success=bool(tasks.strict_success(task, rep["strict"])),
    ee_success=bool(ee["reward"].max() == 4),
    ee_action=ee_actions,
    ee_tool=ee["tool"],
    replay_tool=rep["tool"],
  )
