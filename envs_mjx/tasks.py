"""Task definitions: start distributions, contact-based reward stages (0..4) and the strict check.

Contacts come from MJX's contact array. Every geom pair that may collide is listed explicitly in the
scene, so which slots of `data.contact` belong to which pair is fixed per model; `ContactIndex` precomputes
that once in numpy, and `touching` is a cheap masked reduction inside jitted code.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import jax
import jax.numpy as jp
import mujoco
from mujoco import mjx
import numpy as np

from envs_mjx import constants as c

# Named contact groups per task: name -> (geoms on one side, geoms on the other side).
_PADS = {a: (f"vx300s_{a}/left_pad", f"vx300s_{a}/right_pad") for a in c.ARMS}
_SOCKET = ("socket-1", "socket-2", "socket-3", "socket-4")
_GROUPS = {
  "transfer_cube": {
    "left_cube": (_PADS["left"], ("red_box",)),
    "right_cube": (_PADS["right"], ("red_box",)),
    "cube_table": (("table",), ("red_box",)),
  },
  "insertion": {
    "left_socket": (_PADS["left"], _SOCKET),
    "right_peg": (_PADS["right"], ("red_peg",)),
    "peg_table": (("table",), ("red_peg",)),
    "socket_table": (("table",), _SOCKET),
    "peg_socket": (("red_peg",), _SOCKET),
    "peg_pin": (("red_peg",), ("pin",)),
  },
}
OBJECT_BODIES = {"transfer_cube": ("box",), "insertion": ("peg", "socket")}
STRICT_WINDOW = {"transfer_cube": 20, "insertion": 1}  # last steps over which the strict check must hold
LIFT_HEIGHT = 0.03  # cube centre above this (m) counts as off the table for the strict check


@dataclasses.dataclass(frozen=True)
class ContactIndex:
  """Boolean masks over contact slots, one row per named contact group of a task."""

  names: tuple[str, ...]
  masks: np.ndarray  # (n_groups, n_contact_slots) bool

  def touching(self, d: mjx.Data) -> dict[str, jax.Array]:
    """Which groups are in contact (penetration < 0) in `d`; works batched over leading dims."""
    dist = d._impl.contact.dist  # (..., n_slots)
    hit = (dist < 0)[..., None, :] & self.masks  # (..., n_groups, n_slots)
    any_hit = jp.any(hit, axis=-1)
    return {n: any_hit[..., i] for i, n in enumerate(self.names)}


@jax.jit
def _contact_slot_geoms(mx: mjx.Model) -> tuple[jax.Array, jax.Array]:
  """(geom1, geom2) of every MJX contact slot, from one forward pass at the model's default state.

  Jitted rather than run op by op: XLA drops everything but the two slot arrays, so this takes about
  a second where the eager forward pass took about a minute on CPU.
  """
  d = mjx.forward(mx, mjx.make_data(mx))
  return d._impl.contact.geom1, d._impl.contact.geom2  # pylint: disable=protected-access


# (geom1, geom2) of the MJX contact slots per model, keyed by the model's bytes: tracing the forward
# pass takes seconds, and every env of the same scene (evaluation, collection, tests) has the same slots.
_SLOT_GEOMS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def _model_digest(m: mujoco.MjModel) -> bytes:
  buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
  mujoco.mj_saveModel(m, None, buf)
  return hashlib.sha256(buf.tobytes()).digest()


def make_contact_index(task: str, mj_model: mujoco.MjModel, mx: mjx.Model) -> ContactIndex:
  """Maps the task's contact groups to MJX contact slots (the slot order is fixed per model)."""
  key = _model_digest(mj_model)
  if key not in _SLOT_GEOMS:
    try:
      slots = tuple(np.asarray(g) for g in _contact_slot_geoms(mx))
    except jax.errors.TracerArrayConversionError:  # env first built inside a trace: op by op, slower
      with jax.ensure_compile_time_eval():
        slots = tuple(np.asarray(g) for g in _contact_slot_geoms(mx))
    _SLOT_GEOMS[key] = slots
  g1, g2 = _SLOT_GEOMS[key]
  names, masks = [], []
  for name, (side_a, side_b) in _GROUPS[task].items():
    ids_a = [mj_model.geom(g).id for g in side_a]
    ids_b = [mj_model.geom(g).id for g in side_b]
    m = (np.isin(g1, ids_a) & np.isin(g2, ids_b)) | (np.isin(g1, ids_b) & np.isin(g2, ids_a))
    if not m.any():
      raise RuntimeError(f"contact group {name} of {task} has no contact slot: scene and task disagree")
    names.append(name)
    masks.append(m)
  return ContactIndex(tuple(names), np.stack(masks))


@functools.lru_cache(maxsize=32)
def _group_pair_table(task: str, m: mujoco.MjModel) -> tuple[tuple[str, ...], np.ndarray]:
  """The task's contact group names and a (n_groups, ngeom, ngeom) table: [k, a, b] is True when
  geoms a and b touching counts for group k (either order)."""
  names = tuple(_GROUPS[task])
  table = np.zeros((len(names), m.ngeom, m.ngeom), bool)
  for k, (side_a, side_b) in enumerate(_GROUPS[task].values()):
    ids_a = [m.geom(g).id for g in side_a]
    ids_b = [m.geom(g).id for g in side_b]
    table[k][np.ix_(ids_a, ids_b)] = True
    table[k][np.ix_(ids_b, ids_a)] = True
  return names, table


def touching_native(task: str, m: mujoco.MjModel, d: mujoco.MjData) -> dict[str, bool]:
  """The same contact groups from MuJoCo's C engine contact list (for cross-checks)."""
  names, table = _group_pair_table(task, m)
  contact = d.contact  # the d.ncon active contacts
  hit = contact.dist < 0  # penetrating contacts, as the MJX groups count them
  flags = table[:, contact.geom1[hit], contact.geom2[hit]].any(axis=1)  # (n_groups,)
  return dict(zip(names, flags.tolist()))


def _xp(*values):
  """numpy for numpy inputs (the C-engine mirror stays off the accelerator), jax.numpy otherwise."""
  return np if all(isinstance(v, (np.ndarray, np.generic, bool)) for v in values) else jp


MAX_STAGE = 4  # both tasks' last reward stage; reaching it at any step is the paper's success


def reward_stage(task: str, t: dict) -> jax.Array:
  """The original's reward stage 0..4 from the contact groups (works on numpy or jax booleans)."""
  jp = _xp(*t.values())  # pylint: disable=redefined-outer-name
  if task == "transfer_cube":
    r = jp.where(t["right_cube"], 1, 0)
    r = jp.where(t["right_cube"] & ~t["cube_table"], 2, r)
    r = jp.where(t["left_cube"], 3, r)
    r = jp.where(t["left_cube"] & ~t["cube_table"], 4, r)
    return r.astype(jp.int32)
  both = t["left_socket"] & t["right_peg"]
  off = ~t["peg_table"] & ~t["socket_table"]
  r = jp.where(both, 1, 0)
  r = jp.where(both & off, 2, r)
  r = jp.where(t["peg_socket"] & off, 3, r)
  r = jp.where(t["peg_pin"], 4, r)
  return r.astype(jp.int32)


def strict_step(task: str, t: dict, object_pos: jax.Array) -> jax.Array:
  """Per-step condition of the strict check; `object_pos` (n_obj, 3) world positions of the objects.

  transfer_cube: cube held by the left gripper, not by the right one, not on the table and lifted.
  insertion: the peg touches the pin.
  """
  if task == "transfer_cube":
    lifted = object_pos[..., 0, 2] > LIFT_HEIGHT
    return t["left_cube"] & ~t["right_cube"] & ~t["cube_table"] & lifted
  return t["peg_pin"]


def strict_success(task: str, strict_flags: jax.Array) -> jax.Array:
  """Strict success of an episode from its per-step flags (..., T): the last window must all hold."""
  w = STRICT_WINDOW[task]
  return _xp(strict_flags).all(strict_flags[..., -w:], axis=-1)


def sample_object_poses(task: str, rng: jax.Array) -> jax.Array:
  """Initial object poses (n_obj, 7: xyz + wxyz quaternion) from the original's start distributions."""
  ranges = c.OBJECT_START_RANGES[c.check_task(task)]
  keys = jax.random.split(rng, len(ranges))
  poses = []
  for k, (lo, hi) in zip(keys, ranges):
    xyz = jax.random.uniform(k, (3,), minval=jp.asarray(lo), maxval=jp.asarray(hi))
    poses.append(jp.concatenate([xyz, jp.array([1.0, 0.0, 0.0, 0.0])]))
  return jp.stack(poses)
