"""The scene against the original's published kinematics and the env API basics."""

import jax
import jax.numpy as jp
import mujoco
import numpy as np
import pytest

from envs_mjx import constants as c
from envs_mjx import registry
from envs_mjx import scene


@pytest.mark.parametrize("task", c.TASKS)
@pytest.mark.parametrize("control", c.CONTROL_MODES)
def test_models_compile_with_original_layout(task, control):
  m = scene.make_model(task, control)
  assert m.nq == 16 + 7 * (1 if task == "transfer_cube" else 2)
  assert m.nu == (16 if control == "joint" else 4)
  assert all(m.geom_type[i] != mujoco.mjtGeom.mjGEOM_MESH for i in range(m.ngeom))  # primitives only
  for cam in c.CAMERA_NAMES:
    assert m.camera(cam).id >= 0
  assert m.opt.timestep == pytest.approx(0.002)


def test_start_pose_gripper_links_match_original_mocap_start():
  """The original's initial mocap poses are its gripper links at the start pose: same kinematics here."""
  m = scene.make_model("transfer_cube", "joint")
  d = mujoco.MjData(m)
  d.qpos[:] = scene.start_qpos(m, [[0.1, 0.5, 0.05, 1, 0, 0, 0]])
  mujoco.mj_kinematics(m, d)
  np.testing.assert_allclose(d.body("vx300s_left/gripper_link").xpos, c.INIT_MOCAP_LEFT, atol=1e-6)
  np.testing.assert_allclose(d.body("vx300s_right/gripper_link").xpos, c.INIT_MOCAP_RIGHT, atol=1e-6)


def test_joint_ranges_and_gains_are_the_originals():
  m = scene.make_model("insertion", "joint")
  assert m.jnt_range[m.joint("vx300s_left/shoulder").id] == pytest.approx([-1.85005, 1.25664])
  assert m.dof_frictionloss[m.joint("vx300s_right/elbow").dofadr[0]] == pytest.approx(60)
  act = m.actuator("vx300s_left/shoulder")
  assert act.gainprm[0] == pytest.approx(1600) and act.forcerange.tolist() == pytest.approx([-300, 300])


def test_unknown_names_are_rejected_with_the_choices():
  with pytest.raises(ValueError, match="transfer_cube"):
    registry.make("pick_banana")
  with pytest.raises(ValueError, match="joint"):
    registry.make("insertion", "torque")
  with pytest.raises(ValueError, match="choose from"):
    c.check_cameras("top,fisheye")


def test_gripper_normalisation_round_trips():
  x = np.linspace(0, 1, 5)
  np.testing.assert_allclose(c.normalize_gripper(c.unnormalize_gripper(x)), x, atol=1e-12)
  assert c.unnormalize_gripper(0.0) == pytest.approx(c.GRIPPER_POS_CLOSE)


@pytest.mark.integration
def test_reset_and_step_are_jittable_and_observe_the_original_layout():
  env = registry.make("transfer_cube", "joint")
  s = jax.jit(env.reset)(jax.random.PRNGKey(3))
  assert s.obs["qpos"].shape == (14,) and s.obs["qvel"].shape == (14,)
  np.testing.assert_allclose(s.obs["qpos"][:6], c.START_ARM_POSE[:6], atol=1e-6)
  lo, hi = c.CUBE_RANGE
  cube = np.asarray(s.info["object_poses"][0, :3])
  assert np.all(cube >= lo - 1e-9) and np.all(cube <= hi + 1e-9)
  hold = jp.asarray(np.asarray(s.obs["qpos"]))
  s2 = jax.jit(env.step)(s, hold)
  assert int(s2.step) == 1 and s2.reward.dtype == jp.int32
  assert np.all(np.isfinite(np.asarray(s2.data.qpos)))
