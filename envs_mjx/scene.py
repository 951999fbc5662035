"""The bimanual ALOHA scene (two ViperX 300 arms, table, task objects), built for MJX.

The model is generated as MJCF text from primitives only (box, capsule, cylinder, plane), so that MJX
collision and the ray-cast renderer stay cheap, and `pip install` needs no asset files. Kinematics and
inertials are the original ACT arm's (assets/vx300s_{left,right}.xml): body offsets, joint axes and
ranges, friction loss, inertials, actuator gains and force limits. Link shapes are visual capsules that
follow the real link offsets; only the finger pads, the objects and the table take part in contacts, and
each contact pair is listed explicitly so MJX checks no other pair.

Two control modes share the kinematics:
  * `joint`: 16 position actuators (6 arm joints + 2 finger slides per arm) driven by the 14-dim action.
  * `ee`: a mocap body per arm, welded with an explicit relative pose to a tool frame between the finger
    pads, plus the 4 finger actuators; used by the scripted policies.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from envs_mjx import constants as c

# --- Deviations from the original, each explained in BUILD_NOTES.md -------------------------------------
# Finger pads are boxes whose inner faces sit at |slide| - PAD_INNER_OFFSET from the gripper's mid-plane:
# fully closed (0.021) leaves a 4 mm gap, fully open (0.057) 76 mm, so a 4 cm cube is held at slide 0.039.
PAD_INNER_OFFSET = 0.019
PAD_HALF = (0.02, 0.004, 0.012)  # along the finger, across (closing direction), height
PAD_X = 0.0687 + 0.025  # pad centre along the gripper x axis, from the gripper link origin
TCP_OFFSET = PAD_X  # tool centre point (the mocap target) between the pads
FINGER_KP = 4000.0  # original 200: too weak against the slide friction loss to hold an object
FINGER_FRICTIONLOSS = 0.5  # original 30: kept the fingers from closing on the object
FINGER_DAMPING = 10.0
WELD_SOLREF = "0.01 1"
WELD_SOLIMP = "0.9 0.95 0.001"  # original 0.25 0.25 0.001: a soft weld lagging centimetres behind
# EE scene only: a weak spring (N m/rad) pulling forearm_roll to 0. Near wrist_angle = 0 the forearm-roll and
# wrist-rotate axes align, and without it the weld lets both drift to +-pi (a flipped wrist past the joint
# range), which the joint-space replay, clipped to the range, cannot follow (4 of 40 transfer demos failed
# so, all with the cube near the right arm's base). Insertion never meets that pose and its pin contact is
# sensitive to the spring's bias (8 of 40 failed with it), so it keeps none.
EE_ROLL_STIFFNESS = {"transfer_cube": 2.0, "insertion": 0.0}
# -------------------------------------------------------------------------------------------------------

# (name, kp, force limit or None, frictionloss, range) per arm joint, from the original XML/actuators.
_ARM_JOINTS = (
  ("waist", 800, 150, 50, (-3.14158, 3.14158), (0, 0, 1)),
  ("shoulder", 1600, 300, 60, (-1.85005, 1.25664), (0, 1, 0)),
  ("elbow", 800, 100, 60, (-1.76278, 1.6057), (0, 1, 0)),
  ("forearm_roll", 10, 100, 30, (-3.14158, 3.14158), (1, 0, 0)),
  ("wrist_angle", 50, None, 30, (-1.8675, 2.23402), (0, 1, 0)),
  ("wrist_rotate", 20, None, 30, (-3.14158, 3.14158), (1, 0, 0)),
)

_ARM_RGBA = "0.15 0.15 0.15 1"
_LINK_RGBA = "0.25 0.25 0.27 1"
_PAD_RGBA = "0.85 0.85 0.85 1"
_VIS = 'contype="0" conaffinity="0" group="1"'
_COL = (
  'contype="0" conaffinity="0" condim="4" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"'
)


def _v(x) -> str:
  return " ".join(f"{float(v):.9g}" for v in x)


def _arm_xml(side: str, control: str = "joint", task: str = "transfer_cube") -> str:
  """MJCF of one ViperX 300 arm with the original body tree; `side` is 'left' or 'right'."""
  p = f"vx300s_{side}"
  base = 'pos="-0.469 0.5 0"' if side == "left" else 'pos="0.469 0.5 0" euler="0 0 3.1416"'
  j = {n: (rng, ax, fl) for n, _, _, fl, rng, ax in _ARM_JOINTS}

  def joint(n):
    rng, ax, fl = j[n]
    k = EE_ROLL_STIFFNESS[task] if control == "ee" and n == "forearm_roll" else 0.0
    spring = f' stiffness="{k}" springref="0"' if k else ""
    return f'<joint name="{p}/{n}" axis="{_v(ax)}" range="{_v(rng)}" frictionloss="{fl}"{spring}/>'

  pad_y = PAD_INNER_OFFSET - PAD_HALF[1]  # pad centre, measured from the finger slide origin
  return f"""
    <body name="{p}" {base}>
      <geom name="{p}/base" type="box" size="0.06 0.06 0.035" pos="0 0 0.035" rgba="{_ARM_RGBA}" {_VIS}/>
      <body name="{p}/shoulder_link" pos="0 0 0.079">
        <inertial pos="0.000259233 -3.3552e-06 0.0116129" quat="-0.476119 0.476083 0.52279 0.522826" mass="0.798614" diaginertia="0.00120156 0.00113744 0.0009388"/>
        {joint("waist")}
        <geom name="{p}/shoulder" type="cylinder" size="0.04 0.025" pos="0 0 0.02" rgba="{_LINK_RGBA}" {_VIS}/>
        <body name="{p}/upper_arm_link" pos="0 0 0.04805">
          <inertial pos="0.0206949 4e-10 0.226459" quat="0 0.0728458 0 0.997343" mass="0.792592" diaginertia="0.00911338 0.008925 0.000759317"/>
          {joint("shoulder")}
          <geom name="{p}/upper_arm" type="capsule" size="0.028" fromto="0 0 0 0.05955 0 0.3" rgba="{_ARM_RGBA}" {_VIS}/>
          <body name="{p}/upper_forearm_link" pos="0.05955 0 0.3">
            <inertial pos="0.105723 0 0" quat="-0.000621631 0.704724 0.0105292 0.709403" mass="0.322228" diaginertia="0.00144107 0.00134228 0.000152047"/>
            {joint("elbow")}
            <geom name="{p}/upper_forearm" type="capsule" size="0.025" fromto="0 0 0 0.2 0 0" rgba="{_LINK_RGBA}" {_VIS}/>
            <body name="{p}/lower_forearm_link" pos="0.2 0 0">
              <inertial pos="0.0513477 0.00680462 0" quat="-0.702604 -0.0796724 -0.702604 0.0796724" mass="0.414823" diaginertia="0.0005911 0.000546493 0.000155707"/>
              {joint("forearm_roll")}
              <geom name="{p}/lower_forearm" type="capsule" size="0.022" fromto="0 0 0 0.1 0 0" rgba="{_ARM_RGBA}" {_VIS}/>
              <body name="{p}/wrist_link" pos="0.1 0 0">
                <inertial pos="0.046743 -7.6652e-06 0.010565" quat="-0.00100191 0.544586 0.0026583 0.8387" mass="0.115395" diaginertia="5.45707e-05 4.63101e-05 4.32692e-05"/>
                {joint("wrist_angle")}
                <geom name="{p}/wrist" type="capsule" size="0.02" fromto="0 0 0 0.05 0 0" rgba="{_LINK_RGBA}" {_VIS}/>
                <body name="{p}/gripper_link" pos="0.069744 0 0">
                  <inertial pos="0.0395662 -2.56311e-07 0.00400649" quat="0.62033 0.619916 -0.339682 0.339869" mass="0.251652" diaginertia="0.000689546 0.000650316 0.000468142"/>
                  {joint("wrist_rotate")}
                  <camera name="{side}_wrist" pos="-0.1 0 0.16" euler="0 -1.03 -1.57" fovy="20"/>
                  <site name="{side}_tcp" pos="{TCP_OFFSET} 0 0" size="0.005" rgba="0 0 1 0"/>
                  <geom name="{p}/gripper" type="box" size="0.03 0.05 0.018" pos="0.035 0 0" rgba="{_ARM_RGBA}" {_VIS}/>
                  <body name="{p}/left_finger_link" pos="0.0687 0 0">
                    <inertial pos="0.017344 -0.0060692 0" quat="0.449364 0.449364 -0.54596 -0.54596" mass="0.034796" diaginertia="2.48003e-05 1.417e-05 1.20797e-05"/>
                    <joint name="{p}/left_finger" type="slide" axis="0 1 0" range="{_v(c.FINGER_RANGE)}" frictionloss="{FINGER_FRICTIONLOSS}" damping="{FINGER_DAMPING}"/>
                    <geom name="{p}/left_pad" type="box" size="{_v(PAD_HALF)}" pos="{PAD_X - 0.0687} {-pad_y} 0" rgba="{_PAD_RGBA}" {_COL}/>
                  </body>
                  <body name="{p}/right_finger_link" pos="0.0687 0 0">
                    <inertial pos="0.017344 0.0060692 0" quat="0.44937 -0.44937 0.545955 -0.545955" mass="0.034796" diaginertia="2.48002e-05 1.417e-05 1.20798e-05"/>
                    <joint name="{p}/right_finger" type="slide" axis="0 1 0" range="{_v((-c.FINGER_RANGE[1], -c.FINGER_RANGE[0]))}" frictionloss="{FINGER_FRICTIONLOSS}" damping="{FINGER_DAMPING}"/>
                    <geom name="{p}/right_pad" type="box" size="{_v(PAD_HALF)}" pos="{PAD_X - 0.0687} {pad_y} 0" rgba="{_PAD_RGBA}" {_VIS.replace('group="1"', 'group="0"') if False else _COL}/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


_OBJ = (
  'condim="4" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001" contype="0" conaffinity="0"'
)


def _objects_xml(task: str) -> tuple[str, list[str]]:
  """Task objects and the names of their collision geoms."""
  if task == "transfer_cube":
    return (
      f"""
    <body name="box" pos="0.2 0.5 0.05">
      <freejoint name="red_box_joint"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="0.002 0.002 0.002"/>
      <geom name="red_box" type="box" size="0.02 0.02 0.02" rgba="1 0 0 1" {_OBJ}/>
    </body>""",
      ["red_box"],
    )
  sock = (
    'condim="4" friction="1 0.05 0.001" solref="0.01 1" solimp="0.95 0.99 0.001" contype="0" conaffinity="0"'
  )
  return (
    f"""
    <body name="peg" pos="0.2 0.5 0.05">
      <freejoint name="red_peg_joint"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="0.002 0.002 0.002"/>
      <geom name="red_peg" type="box" size="0.06 0.01 0.01" rgba="1 0 0 1" {_OBJ}/>
    </body>
    <body name="socket" pos="-0.2 0.5 0.05">
      <freejoint name="blue_socket_joint"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="0.002 0.002 0.002"/>
      <geom name="socket-1" type="box" pos="0 0 -0.02" size="0.06 0.018 0.002" rgba="0 0 1 1" {sock}/>
      <geom name="socket-2" type="box" pos="0 0 0.02" size="0.06 0.018 0.002" rgba="0 0 1 1" {sock}/>
      <geom name="socket-3" type="box" pos="0 0.02 0" size="0.06 0.002 0.018" rgba="0 0 1 1" {sock}/>
      <geom name="socket-4" type="box" pos="0 -0.02 0" size="0.06 0.002 0.018" rgba="0 0 1 1" {sock}/>
      <geom name="pin" type="box" pos="0 0 0" size="0.04 0.01 0.01" rgba="1 0 0 1" {_OBJ}/>
    </body>""",
    ["red_peg", "socket-1", "socket-2", "socket-3", "socket-4", "pin"],
  )


def _pads(arm: str) -> list[str]:
  return [f"vx300s_{arm}/left_pad", f"vx300s_{arm}/right_pad"]


def contact_pairs(task: str) -> list[tuple[str, str]]:
  """The only geom pairs that collide: fingers with objects, objects with table and each other."""
  pads = _pads("left") + _pads("right")
  if task == "transfer_cube":
    return [(p, "red_box") for p in pads] + [("table", "red_box")]
  socket_walls = ["socket-1", "socket-2", "socket-3", "socket-4"]
  pairs = [(p, "red_peg") for p in pads]
  pairs += [(p, w) for p in pads for w in socket_walls]
  pairs += [("table", "red_peg")] + [("table", w) for w in socket_walls]
  pairs += [("red_peg", g) for g in socket_walls + ["pin"]]
  return pairs


def _actuators_xml(control: str) -> str:
  lines = []
  for arm in c.ARMS:
    p = f"vx300s_{arm}"
    if control == "joint":
      for n, kp, flim, _, rng, _ in _ARM_JOINTS:
        force = f' forcerange="{-flim} {flim}"' if flim else ""
        lines.append(f'<position name="{p}/{n}" joint="{p}/{n}" kp="{kp}" ctrlrange="{_v(rng)}"{force}/>')
    lo, hi = c.FINGER_RANGE
    lines.append(
      f'<position name="{p}/left_finger" joint="{p}/left_finger" kp="{FINGER_KP}" ctrlrange="{lo} {hi}"/>'
    )
    lines.append(
      f'<position name="{p}/right_finger" joint="{p}/right_finger" kp="{FINGER_KP}" ctrlrange="{-hi} {-lo}"/>'
    )
  return "\n    ".join(lines)


def _mocap_xml() -> str:
  out = []
  for arm, pos in (("left", c.INIT_MOCAP_LEFT), ("right", c.INIT_MOCAP_RIGHT)):
    out.append(
      f'<body name="mocap_{arm}" mocap="true" pos="{_v(pos)}">'
      f'<site name="mocap_{arm}_site" size="0.005" rgba="1 0 0 0"/></body>'
    )
  return "\n    ".join(out)


def _welds_xml() -> str:
  # relpose = pose of the gripper link in the mocap (tool) frame. The tool frame sits TCP_OFFSET ahead of
  # the gripper link along its x axis; the right arm's tool frame is turned by pi about z so that the
  # identity mocap orientation means "pointing at the table centre" for both arms, as in the original.
  left = f"{-TCP_OFFSET} 0 0 1 0 0 0"
  right = f"{TCP_OFFSET} 0 0 0 0 0 1"
  return "\n    ".join(
    f'<weld body1="mocap_{arm}" body2="vx300s_{arm}/gripper_link" relpose="{rel}" solref="{WELD_SOLREF}" solimp="{WELD_SOLIMP}"/>'
    for arm, rel in (("left", left), ("right", right))
  )


def scene_xml(task: str, control: str = "joint") -> str:
  """MJCF text of the ALOHA scene for `task` in `control` mode ('joint' or 'ee')."""
  c.check_task(task)
  if control not in c.CONTROL_MODES:
    raise ValueError(f"unknown control mode {control!r}: choose 'joint' or 'ee'")
  objects, _ = _objects_xml(task)
  pairs = "\n    ".join(f'<pair geom1="{a}" geom2="{b}"/>' for a, b in contact_pairs(task))
  ee = control == "ee"
  return f"""<mujoco model="aloha_{task}_{control}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{c.PHYSICS_TIMESTEP}" integrator="implicitfast" cone="pyramidal" impratio="10" solver="Newton" iterations="6" ls_iterations="8">
    <flag eulerdamp="disable"/>
  </option>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <global offwidth="1280" offheight="960"/>
    <map znear="0.01"/>
  </visual>
  <worldbody>
    <light name="light_a" directional="true" castshadow="false" diffuse="0.3 0.3 0.3" specular="0.3 0.3 0.3" pos="-1 -1 1" dir="1 1 -1"/>
    <light name="light_b" directional="true" castshadow="true" diffuse="0.3 0.3 0.3" specular="0.3 0.3 0.3" pos="1 -1 1" dir="-1 1 -1"/>
    <light name="light_c" directional="true" castshadow="false" diffuse="0.3 0.3 0.3" specular="0.3 0.3 0.3" pos="0 1 1" dir="0 -1 -1"/>
    <geom name="floor" type="plane" pos="0 0.6 -0.75" size="3 3 0.1" rgba="0.55 0.5 0.45 1" contype="0" conaffinity="0"/>
    <geom name="table" type="plane" pos="0 0.6 0" size="0.6 0.4 0.1" rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
    <body name="table_frame" pos="0 0.6 0"/>
    <camera name="top" pos="0 0.6 0.8" xyaxes="1 0 0 0 1 0" fovy="78"/>
    <camera name="angle" pos="0 0 0.6" fovy="78" mode="targetbody" target="table_frame"/>
    <camera name="front_close" pos="0 0.2 0.4" fovy="78" mode="targetbody" target="table_frame"/>
    <camera name="left_pillar" pos="-0.5 0.2 0.6" fovy="78" mode="targetbody" target="table_frame"/>
    <camera name="right_pillar" pos="0.5 0.2 0.6" fovy="78" mode="targetbody" target="table_frame"/>
    {_arm_xml("left", control, task)}
    {_arm_xml("right", control, task)}
    {objects}
    {_mocap_xml() if ee else ""}
  </worldbody>
  <contact>
    {pairs}
  </contact>
  {"<equality>" + _welds_xml() + "</equality>" if ee else ""}
  <actuator>
    {_actuators_xml(control)}
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=None)
def _compiled(task: str, control: str) -> mujoco.MjModel:
  return mujoco.MjModel.from_xml_string(scene_xml(task, control))


def make_model(task: str, control: str = "joint") -> mujoco.MjModel:
  """Compiled MjModel of the scene (a fresh copy: callers may edit it)."""
  c.check_task(task)
  if control not in c.CONTROL_MODES:
    raise ValueError(f"unknown control mode {control!r}: choose 'joint' or 'ee'")
  return _compiled(task, control).__copy__()


def object_qpos_adr(model: mujoco.MjModel) -> int:
  """Index in qpos where the task objects' free joints start (after the 16 arm/finger dofs)."""
  return c.OBJECT_QPOS_ADR


def start_qpos(model: mujoco.MjModel, object_poses: np.ndarray) -> np.ndarray:
  """Physics qpos with both arms at the start pose and objects at `object_poses` (n_obj, 7)."""
  q = np.zeros(model.nq)
  q[:8] = c.START_ARM_POSE
  q[8:16] = c.START_ARM_POSE
  q[16:] = np.asarray(object_poses, np.float64).reshape(-1)
  return q
