"""Contacts and reward stages on hand-made states, in MJX and in MuJoCo's C engine."""

import functools

import jax
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from envs_mjx import registry
from envs_mjx import scene
from envs_mjx import tasks


def _gripper_pose(m, arm, slide):
  """World pose (pos, quat) of an arm's tool centre at the start pose with both fingers at +-slide."""
  d = mujoco.MjData(m)
  d.qpos[:] = scene.start_qpos(m, np.tile([0.0, 0.9, 0.02, 1, 0, 0, 0], (m.nq - 16) // 7))
  off = 0 if arm == "left" else 8
  d.qpos[off + 6], d.qpos[off + 7] = slide, -slide
  mujoco.mj_kinematics(m, d)
  quat = np.zeros(4)
  mujoco.mju_mat2Quat(quat, d.site(f"{arm}_tcp").xmat)
  return d.qpos.copy(), d.site(f"{arm}_tcp").xpos.copy(), quat


@functools.lru_cache(maxsize=None)
def _mjx_stage_fn(task):
  env = registry.make(task, "joint")

  def stage(qpos):
    d = mjx.forward(env.mjx_model, mjx.make_data(env.mjx_model).replace(qpos=qpos))
    return tasks.reward_stage(task, env.contacts.touching(d))

  return jax.jit(stage)


def _stage(task, qpos):
  """Reward stage of a physics qpos in MJX and in the C engine (both must agree)."""
  env = registry.make(task, "joint")
  r_mjx = int(_mjx_stage_fn(task)(jax.numpy.asarray(qpos, jax.numpy.float32)))
  m = env.mj_model
  dn = mujoco.MjData(m)
  dn.qpos[:] = qpos
  mujoco.mj_forward(m, dn)
  t = {k: np.bool_(v) for k, v in tasks.touching_native(task, m, dn).items()}
  r_c = int(tasks.reward_stage(task, t))
  assert r_mjx == r_c, (r_mjx, r_c)
  return r_mjx


HOLD = scene.PAD_INNER_OFFSET + 0.02 - 0.001  # slide that presses the pads 1 mm into a 4 cm cube


def test_transfer_cube_stages():
  m = scene.make_model("transfer_cube", "joint")
  q, _, _ = _gripper_pose(m, "right", HOLD)
  q[16:19] = [0.1, 0.5, 0.0199]  # resting on the table, away from both grippers
  assert _stage("transfer_cube", q) == 0
  # Cube in the air between the right pads: touched by the right gripper, off the table.
  q, pos, quat = _gripper_pose(m, "right", HOLD)
  q[16:19], q[19:23] = pos, quat
  assert _stage("transfer_cube", q) == 2
  q, pos, quat = _gripper_pose(m, "left", HOLD)
  q[16:19], q[19:23] = pos, quat
  assert _stage("transfer_cube", q) == 4  # held by the left gripper in the air
  q[16:19] = [pos[0], pos[1], 0.0199]
  q[19:23] = [1, 0, 0, 0]
  assert _stage("transfer_cube", q) == 0  # the same cube dropped to the table


def test_transfer_cube_stage_three_and_one_from_contact_flags():
  f, t_ = np.bool_(False), np.bool_(True)
  base = dict(left_cube=f, right_cube=f, cube_table=f)
  assert tasks.reward_stage("transfer_cube", {**base, "right_cube": t_, "cube_table": t_}) == 1
  assert tasks.reward_stage("transfer_cube", {**base, "left_cube": t_, "cube_table": t_}) == 3
  assert tasks.reward_stage("transfer_cube", {**base, "left_cube": t_, "right_cube": t_}) == 4


def test_insertion_stages():
  m = scene.make_model("insertion", "joint")
  q, _, _ = _gripper_pose(m, "right", 0.03)
  q[16:19] = [0.15, 0.5, 0.0099]
  q[23:26] = [-0.15, 0.5, 0.0219]
  assert _stage("insertion", q) == 0
  # Peg pushed into the socket until it touches the pin, both in the air: stage 4.
  q[23:26] = [-0.1, 0.5, 0.2]
  q[16:19] = [-0.1 + 0.1 - 0.001, 0.5, 0.2]
  assert _stage("insertion", q) == 4
  # Peg inside the socket but short of the pin while the socket rests on the table: not 3 or 4.
  q[23:26] = [-0.1, 0.5, 0.0219]
  q[16:19] = [-0.1 + 0.105, 0.5, 0.0219]
  assert _stage("insertion", q) == 0


def test_insertion_stage_flags():
  f, t_ = np.bool_(False), np.bool_(True)
  base = dict(left_socket=f, right_peg=f, peg_table=f, socket_table=f, peg_socket=f, peg_pin=f)
  assert tasks.reward_stage("insertion", {**base, "left_socket": t_, "right_peg": t_, "peg_table": t_}) == 1
  assert tasks.reward_stage("insertion", {**base, "left_socket": t_, "right_peg": t_}) == 2
  assert tasks.reward_stage("insertion", {**base, "left_socket": t_, "right_peg": t_, "peg_socket": t_}) == 3
  assert tasks.reward_stage("insertion", {**base, "peg_pin": t_}) == 4


def test_strict_success_needs_the_whole_final_window():
  flags = np.ones(400, bool)
  assert tasks.strict_success("transfer_cube", flags)
  flags[-5] = False  # a drop near the end fails the strict check, though stage 4 was reached
  assert not tasks.strict_success("transfer_cube", flags)
  assert tasks.strict_success("insertion", flags)  # insertion looks at the last step only
  flags[-1] = False
  assert not tasks.strict_success("insertion", flags)


def test_start_distributions_match_the_original():
  keys = jax.random.split(jax.random.PRNGKey(0), 256)
  poses = np.asarray(jax.vmap(lambda k: tasks.sample_object_poses("insertion", k))(keys))
  peg, sock = poses[:, 0, :3], poses[:, 1, :3]
  assert peg[:, 0].min() >= 0.1 and peg[:, 0].max() <= 0.2 and sock[:, 0].max() <= -0.1
  assert np.all(poses[:, :, 2] == pytest.approx(0.05)) and poses[:, :, 1].min() >= 0.4
  assert peg[:, 0].std() > 0.02  # really spread, not a constant


@pytest.mark.integration
def test_contact_index_is_the_same_when_built_inside_a_trace():
  """The slot index comes from a jitted forward pass; an env first built inside a trace still gets it."""
  m = scene.make_model("transfer_cube", "joint")
  mx = mjx.put_model(m)
  outside = tasks.make_contact_index("transfer_cube", m, mx)
  seen = {}
  tasks._SLOT_GEOMS.clear()  # pylint: disable=protected-access  (the traced call computes the slots again)

  def traced(x):
    seen["inside"] = tasks.make_contact_index("transfer_cube", m, mx)
    return x

  jax.jit(traced)(0.0)
  assert seen["inside"].names == outside.names == ("left_cube", "right_cube", "cube_table")
  np.testing.assert_array_equal(seen["inside"].masks, outside.masks)
  assert outside.masks.any(axis=1).all()  # every contact group has a slot
