"""Batched-friendly ALOHA environments in the mujoco_playground style.

`reset(rng) -> State` and `step(state, action) -> State` are pure and jittable; vmap them for batches.
Joint-space envs take the 14-dim action of the original (6 joint targets + normalised gripper per arm);
end-effector envs take 16 numbers (per arm: tool xyz, tool quaternion wxyz, normalised gripper) and drive
the mocap bodies welded to the grippers.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jp
import ml_collections
from flax import struct
from mujoco import mjx
import numpy as np

from envs_mjx import constants as c
from envs_mjx import scene
from envs_mjx import scripted
from envs_mjx import tasks

_QPOS14 = np.array(c.STATE_QPOS_INDEX)


def default_config() -> ml_collections.ConfigDict:
  """Env settings; the defaults are the original's (50 Hz control, 10 physics substeps, 400 steps)."""
  cfg = ml_collections.ConfigDict()
  cfg.episode_len = c.EPISODE_LEN
  cfg.n_substeps = c.N_SUBSTEPS
  return cfg


@struct.dataclass
class State:
  data: mjx.Data
  obs: dict[str, jax.Array]  # 'qpos' (14,), 'qvel' (14,)
  reward: jax.Array  # int32 stage 0..4 at this step
  max_reward: jax.Array  # int32 highest stage so far
  step: jax.Array  # int32 control steps taken
  info: dict[str, Any]  # 'strict' bool (this step's strict condition), 'object_poses' (n_obj, 7)


def observe(d: mjx.Data) -> dict[str, jax.Array]:
  """The original's observation layout: per arm 6 joints + normalised gripper, left first."""
  q, v = d.qpos, d.qvel
  qpos = q[_QPOS14]
  qpos = qpos.at[6].set(c.normalize_gripper(q[6])).at[13].set(c.normalize_gripper(q[14]))
  qvel = v[_QPOS14]
  scale = c.GRIPPER_POS_OPEN - c.GRIPPER_POS_CLOSE
  qvel = qvel.at[6].set(v[6] / scale).at[13].set(v[14] / scale)
  return {"qpos": qpos, "qvel": qvel}


def joint_action_to_ctrl(action: jax.Array) -> jax.Array:
  """14-dim joint action -> 16 actuator targets (both finger slides of a gripper move symmetrically)."""
  out = []
  for arm in range(2):
    a = action[7 * arm : 7 * arm + 7]
    slide = c.unnormalize_gripper(a[6])
    out += [a[:6], jp.stack([slide, -slide])]
  return jp.concatenate(out)


class AlohaEnv:
  """One ALOHA task in joint or end-effector control; stateless apart from the compiled model."""

  def __init__(self, task: str, control: str = "joint", config: ml_collections.ConfigDict | None = None):
    self.task = c.check_task(task)
    self.control = control
    self.config = config or default_config()
    self.mj_model = scene.make_model(task, control)
    self.mjx_model = mjx.put_model(self.mj_model)
    self.contacts = tasks.make_contact_index(task, self.mj_model, self.mjx_model)
    self.object_body_ids = np.array([self.mj_model.body(b).id for b in tasks.OBJECT_BODIES[task]])
    self.tcp_site_ids = np.array([self.mj_model.site(f"{a}_tcp").id for a in c.ARMS])
    self.action_size = 14 if control == "joint" else 16

  # -- physics helpers ---------------------------------------------------------------------------------
  def _physics_step(self, d: mjx.Data) -> mjx.Data:
    return jax.lax.fori_loop(0, self.config.n_substeps, lambda _, x: mjx.step(self.mjx_model, x), d)

  def _evaluate(self, d: mjx.Data):
    touch = self.contacts.touching(d)
    reward = tasks.reward_stage(self.task, touch)
    strict = tasks.strict_step(self.task, touch, d.xpos[self.object_body_ids])
    return reward, strict

  def initial_data(self, object_poses: jax.Array) -> mjx.Data:
    """Physics state at the start pose with the objects at `object_poses` (n_obj, 7)."""
    d = mjx.make_data(self.mjx_model)
    qpos = jp.concatenate(
      [jp.asarray(c.START_ARM_POSE), jp.asarray(c.START_ARM_POSE), object_poses.reshape(-1)]
    )
    d = d.replace(qpos=qpos)
    if self.control == "joint":
      d = d.replace(ctrl=jp.concatenate([jp.asarray(c.START_ARM_POSE)] * 2))
    else:
      left0, right0 = scripted.init_tool_positions()
      d = d.replace(
        mocap_pos=jp.asarray(np.stack([left0, right0]), jp.float32),
        mocap_quat=jp.tile(jp.array([1.0, 0, 0, 0]), (2, 1)),
        ctrl=jp.concatenate([jp.asarray(c.START_ARM_POSE[6:8])] * 2),
      )
    return mjx.forward(self.mjx_model, d)

  # -- the env API -------------------------------------------------------------------------------------
  def reset_to(self, object_poses: jax.Array) -> State:
    """Reset with given initial object poses (n_obj, 7)."""
    d = self.initial_data(object_poses)
    reward, strict = self._evaluate(d)
    return State(
      data=d,
      obs=observe(d),
      reward=reward,
      max_reward=reward,
      step=jp.zeros((), jp.int32),
      info={"strict": strict, "object_poses": object_poses},
    )

  def reset(self, rng: jax.Array) -> State:
    """Reset with object poses drawn from the original's start distribution."""
    return self.reset_to(tasks.sample_object_poses(self.task, rng))

  def step(self, state: State, action: jax.Array) -> State:
    """Applies one control step (10 physics substeps) of `action`."""
    d = state.data
    if self.control == "joint":
      d = d.replace(ctrl=joint_action_to_ctrl(action))
    else:
      mocap_pos = jp.stack([action[0:3], action[8:11]])
      mocap_quat = jp.stack([action[3:7], action[11:15]])
      g = c.unnormalize_gripper(jp.stack([action[7], action[15]]))
      ctrl = jp.stack([g[0], -g[0], g[1], -g[1]])
      d = d.replace(mocap_pos=mocap_pos, mocap_quat=mocap_quat, ctrl=ctrl)
    d = self._physics_step(d)
    reward, strict = self._evaluate(d)
    return state.replace(
      data=d,
      obs=observe(d),
      reward=reward,
      max_reward=jp.maximum(state.max_reward, reward),
      step=state.step + 1,
      info={**state.info, "strict": strict},
    )

  def tool_positions(self, d: mjx.Data) -> jax.Array:
    """World positions (2, 3) of the left and right tool centre points."""
    return d.site_xpos[self.tcp_site_ids]
