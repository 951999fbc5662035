"""Numbers shared by the ALOHA scenes, tasks, scripted policies and datasets.

Values are the original ACT sim's (see ACT_FACTS.md); where this project deviates (finger geometry,
gripper actuation) the deviation is named here and explained in BUILD_NOTES.md.
"""

from __future__ import annotations

import numpy as np

TASKS = ("transfer_cube", "insertion")
CONTROL_MODES = ("joint", "ee")

DT = 0.02  # control period (s): 50 Hz
PHYSICS_TIMESTEP = 0.002  # as in the original XML
N_SUBSTEPS = int(round(DT / PHYSICS_TIMESTEP))  # 10
EPISODE_LEN = 400  # control steps of a scripted episode

ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
# The 14-dim qpos/action layout: per arm 6 joints then the normalised gripper; left arm first.
JOINT_NAMES = tuple(f"{arm}_{j}" for arm in ARMS for j in ARM_JOINTS + ("gripper",))
STATE_DIM = 14
# Physics qpos/qvel entries behind the 14-dim state: per arm 6 joints and the +x finger slide (the -x
# slide mirrors it), left arm first.
STATE_QPOS_INDEX = (0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14)
# Physics qpos layout after the arms: both arms' 6 joints + 2 finger slides fill qpos[:16], then each
# task object's free joint (xyz + quaternion wxyz, 7 numbers), in the order of OBJECT_START_RANGES.
OBJECT_QPOS_ADR = 16
FREE_JOINT_QPOS = 7

# Start pose of one arm: 6 joints and the two finger slides (+x / -x finger).
START_ARM_POSE = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.02239, -0.02239], np.float32)

# Gripper normalisation (finger slide position <-> 0 closed .. 1 open), the original's constants.
GRIPPER_POS_CLOSE = 0.01844
GRIPPER_POS_OPEN = 0.05800
# Finger slide joint range and the position actuator's control range.
FINGER_RANGE = (0.021, 0.057)

CAMERA_NAMES = ("top", "angle", "left_wrist", "right_wrist", "front_close", "left_pillar", "right_pillar")

# Start distributions (uniform boxes) of the task objects: (low xyz, high xyz).
CUBE_RANGE = (np.array([0.0, 0.4, 0.05]), np.array([0.2, 0.6, 0.05]))
PEG_RANGE = (np.array([0.1, 0.4, 0.05]), np.array([0.2, 0.6, 0.05]))
SOCKET_RANGE = (np.array([-0.2, 0.4, 0.05]), np.array([-0.1, 0.6, 0.05]))
# Each task's objects' start ranges, in the order of their free joints in qpos.
OBJECT_START_RANGES = {"transfer_cube": (CUBE_RANGE,), "insertion": (PEG_RANGE, SOCKET_RANGE)}

# Initial mocap (tool) poses of the end-effector scene: xyz, identity orientation.
INIT_MOCAP_LEFT = np.array([-0.31718881, 0.5, 0.29525084])
INIT_MOCAP_RIGHT = np.array([0.31718881, 0.49999888, 0.29525084])


def normalize_gripper(q):
  """Finger slide position (m) -> normalised opening, 0 closed .. 1 open."""
  return (q - GRIPPER_POS_CLOSE) / (GRIPPER_POS_OPEN - GRIPPER_POS_CLOSE)


def unnormalize_gripper(x):
  """Normalised opening (0 closed .. 1 open) -> finger slide position (m)."""
  return GRIPPER_POS_CLOSE + x * (GRIPPER_POS_OPEN - GRIPPER_POS_CLOSE)


def check_task(task: str) -> str:
  """Returns `task` or raises a ValueError that lists the known tasks."""
  if task not in TASKS:
    raise ValueError(f"unknown task {task!r}: choose one of {', '.join(TASKS)}")
  return task


def check_cameras(cameras) -> tuple[str, ...]:
  """Parses a camera list (tuple or comma-separated string) and rejects unknown names."""
  if isinstance(cameras, str):
    cameras = tuple(c.strip() for c in cameras.split(",") if c.strip())
  cameras = tuple(cameras)
  bad = [c for c in cameras if c not in CAMERA_NAMES]
  if bad:
    raise ValueError(f"unknown camera(s) {', '.join(map(repr, bad))}: choose from {', '.join(CAMERA_NAMES)}")
  return cameras


def parse_image_size(text: str) -> tuple[int, int]:
  """'240x320' -> (240, 320), height x width; a clear ValueError for anything else."""
  try:
    h, w = (int(v) for v in str(text).lower().split("x"))
  except ValueError:
    raise ValueError(f"bad image size {text!r}: write HEIGHTxWIDTH, e.g. 240x320") from None
  if h <= 0 or w <= 0:
    raise ValueError(f"bad image size {text!r}: height and width must be positive")
  return h, w


# On the CPU backend with jaxlib 0.10.2 (the locked version) the 64-env insertion collection program,
# and a 250-env evaluation scan, deadlock inside XLA:CPU's runtime after compiling (no thread makes
# progress; reproduced 4 times, with and without XNNPACK or multi-threaded Eigen), while 8-env programs
# run. Large CPU batches are therefore run as consecutive 8-env calls of one compiled program
# (`collect.map_in_cpu_chunks`, `act_jax.evaluate.group_size_for`). With jaxlib 0.11.2 the 64-env
# collection program runs to the end (`python -m experiments.bench collect --cpu_chunk=64`; BUILD_NOTES,
# Platform workarounds): the cap goes once the lock moves to 0.11. Results depend on the program's batch
# size at float rounding level: XLA vectorises a batch of 2 differently from a batch of 8, and contacts
# amplify the last-bit differences, so the same seed can give different demos at different batch sizes.
# A given seed and batch size always give the same demos.
CPU_MAX_BATCH = 8
