"""Scripted end-effector policies of the original ACT sim tasks, as pure JAX functions.

A policy is a waypoint table per arm, rows `(t, x, y, z, qw, qx, qy, qz, gripper)` (gripper 1 open, 0
closed), built from the initial object poses; the tool pose at step t is the linear interpolation between
the waypoints around t (quaternions interpolated linearly and renormalised, as the original's mocap did).
Times and offsets are the original's (ACT_FACTS.md); positions are those of the tool centre point between
the finger pads (see scene.py).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jp
import mujoco
import numpy as np

from envs_mjx import constants as c
from envs_mjx import scene

_SQ = np.sqrt(0.5)


def _quat_y(deg: float) -> np.ndarray:
  h = np.deg2rad(deg) / 2
  return np.array([np.cos(h), 0.0, np.sin(h), 0.0])


Q_ID = np.array([1.0, 0.0, 0.0, 0.0])
Q_RX90 = np.array([_SQ, _SQ, 0.0, 0.0])
MEET_TRANSFER = np.array([0.0, 0.5, 0.25])
MEET_INSERTION = np.array([0.0, 0.5, 0.15])
INSERTION_LIFT = (
  0.0125  # right arm lift at the meeting point (original 0.00715; our pads grasp the peg lower)
)
# Final right-arm x offset from the meeting point (original 0.05): 1.5 cm further, so the peg keeps pressing on the pin after it slips in the grasp on impact.
INSERTION_PUSH = 0.035


@functools.lru_cache(maxsize=None)
def init_tool_positions() -> tuple[np.ndarray, np.ndarray]:
  """Tool-centre positions of both arms at the start pose (the mocap bodies start here)."""
  m = scene.make_model("transfer_cube", "ee")
  d = mujoco.MjData(m)
  d.qpos[:] = scene.start_qpos(m, [[0.1, 0.5, 0.05, 1, 0, 0, 0]])
  mujoco.mj_kinematics(m, d)
  return d.site("left_tcp").xpos.copy(), d.site("right_tcp").xpos.copy()


def _row(t, xyz, quat, grip):
  return jp.concatenate(
    [
      jp.array([t], jp.float32),
      jp.asarray(xyz, jp.float32),
      jp.asarray(quat, jp.float32),
      jp.array([grip], jp.float32),
    ]
  )


def waypoints(task: str, object_poses: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Waypoint tables (left (n,9), right (n,9)) of the scripted policy for initial `object_poses`."""
  left0, right0 = (jp.asarray(p, jp.float32) for p in init_tool_positions())
  if c.check_task(task) == "transfer_cube":
    cube = object_poses[0, :3]
    meet = MEET_TRANSFER
    q_pick = _quat_y(-60)
    right = [
      _row(0, right0, Q_ID, 0),
      _row(90, cube + jp.array([0, 0, 0.08]), q_pick, 1),
      _row(130, cube + jp.array([0, 0, -0.015]), q_pick, 1),
      _row(170, cube + jp.array([0, 0, -0.015]), q_pick, 0),
      _row(200, meet + np.array([0.05, 0, 0]), q_pick, 0),
      _row(220, meet, q_pick, 0),
      _row(310, meet, q_pick, 1),
      _row(360, meet + np.array([0.1, 0, 0]), q_pick, 1),
      _row(400, meet + np.array([0.1, 0, 0]), q_pick, 1),
    ]
    left = [
      _row(0, left0, Q_ID, 0),
      _row(100, meet + np.array([-0.1, 0, -0.02]), Q_RX90, 1),
      _row(260, meet + np.array([0.02, 0, -0.02]), Q_RX90, 1),
      _row(310, meet + np.array([0.02, 0, -0.02]), Q_RX90, 0),
      _row(360, meet + np.array([-0.1, 0, -0.02]), Q_ID, 0),
      _row(400, meet + np.array([-0.1, 0, -0.02]), Q_ID, 0),
    ]
  else:
    peg, sock = object_poses[0, :3], object_poses[1, :3]
    meet = MEET_INSERTION
    lift = np.array([0, 0, INSERTION_LIFT])
    qr, ql = _quat_y(-60), _quat_y(60)
    right = [
      _row(0, right0, Q_ID, 0),
      _row(120, peg + jp.array([0, 0, 0.08]), qr, 1),
      _row(170, peg + jp.array([0, 0, -0.03]), qr, 1),
      _row(220, peg + jp.array([0, 0, -0.03]), qr, 0),
      _row(285, meet + np.array([0.1, 0, 0]) + lift, qr, 0),
      _row(340, meet + np.array([INSERTION_PUSH, 0, 0]) + lift, qr, 0),
      _row(400, meet + np.array([INSERTION_PUSH, 0, 0]) + lift, qr, 0),
    ]
    left = [
      _row(0, left0, Q_ID, 0),
      _row(120, sock + jp.array([0, 0, 0.08]), ql, 1),
      _row(170, sock + jp.array([0, 0, -0.03]), ql, 1),
      _row(220, sock + jp.array([0, 0, -0.03]), ql, 0),
      _row(285, meet + np.array([-0.1, 0, 0]), ql, 0),
      _row(340, meet + np.array([-0.05, 0, 0]), ql, 0),
      _row(400, meet + np.array([-0.05, 0, 0]), ql, 0),
    ]
  return jp.stack(left), jp.stack(right)


def add_noise(table: jax.Array, rng: jax.Array, scale: float = 0.01) -> jax.Array:
  """Uniform +-scale (m) noise on every waypoint position but the first (the original's injection)."""
  noise = jax.random.uniform(rng, (table.shape[0], 3), minval=-scale, maxval=scale)
  noise = noise.at[0].set(0.0)
  return table.at[:, 1:4].add(noise)


def interpolate(table: jax.Array, t: jax.Array) -> jax.Array:
  """Pose at step t from a waypoint table: (8,) = xyz, unit quaternion wxyz, gripper."""
  times = table[:, 0]
  i = jp.clip(jp.searchsorted(times, t, side="right") - 1, 0, table.shape[0] - 2)
  t0, t1 = times[i], times[i + 1]
  frac = jp.clip((t - t0) / (t1 - t0), 0.0, 1.0)
  v = table[i, 1:] + frac * (table[i + 1, 1:] - table[i, 1:])
  quat = v[3:7] / jp.linalg.norm(v[3:7])
  return jp.concatenate([v[:3], quat, v[7:]])


def ee_action(tables: tuple[jax.Array, jax.Array], t: jax.Array) -> jax.Array:
  """The end-effector action at step t: (16,) = left (xyz, quat, gripper), right (xyz, quat, gripper)."""
  return jp.concatenate([interpolate(tables[0], t), interpolate(tables[1], t)])
