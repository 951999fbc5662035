"""Demo styles: how the scripted waypoint schedule is played out in one episode ('scripted' or 'human').

'scripted' plays the scripted policy's waypoint tables as they are (scripted.ee_action at step t): the
demos of the original, deterministic given the object poses. 'human' draws a per-episode style from the
episode's key and plays the same tables with it, so that demos of the same start differ in timing and
path the way human demonstrations do (stochastic and multimodal), while every contact-critical moment
(grasp, hand-over, insertion) keeps the scripted geometry that the strict check verifies.

The style is a pure, jittable function of the key: `make_plan(task, style, tables, key)` draws it and
`action(style, plan, t)` gives the (16,) end-effector action of step t. The MJX collection
(envs_mjx.collect) and the C-engine path (envs_mjx.native) call the same two functions, so a key gives the
same demo in both up to float rounding. Times below are script steps (the waypoint tables' time axis,
0..400 at 50 Hz); "free windows" are the per-arm intervals of script time where the gripper is away from
any contact that the strict check depends on.

Random elements of style 'human' (HumanRanges holds the ranges; the per-task windows are in _TASKS):

| element | what is drawn per episode | range | why the strict check still holds |
|---|---|---|---|
| tempo | one duration factor for the whole schedule | x[0.9, 1.1] | both arms share one time warp, so every hand-over / insertion stays synchronised; see budget |
| phase timing | a duration factor per segment between consecutive waypoint times (of both arms) | x[0.8, 1.25] | the same poses are reached in the same order, only sooner or later; see budget |
| pauses | at each waypoint time (the start included), with prob. 0.3, a hold of both arms | 3-20 steps | the pose is held still (script time stops); see budget |
| budget | the last contact-critical waypoint (transfer_cube: release at 310; insertion: end of the push at 340) is reached by step 370 / 385: pauses are shortened first, then the movement is compressed uniformly | movement at most 1.7x the script's speed (0.9 x 0.8 x the compression, which is >= 0.82) | transfer_cube's strict window is the last 20 steps (from 380), insertion's the last step: the task is complete and held before it |
| path wobble | per arm and axis a sum of 3 sinusoids of script time, times a smooth window that is 1 in free windows and 0 elsewhere | amplitude <= 2 cm (x, y), 1 cm (z); 1-4 cycles per 400 steps | zero (with zero slope) at every grasp, hand-over and insertion, so those poses are the script's; free-space transits only |
| approach side | per arm a sideways (y) detour on the approach from the start pose, sign +-1 at random | 2-6 cm at mid-approach, 0 at both ends | the approach ends at the scripted pose above the object (transfer_cube left arm: beside the meeting point) |
| grasp height | per grasping arm a z offset of every waypoint after the start (grasp and everything after it) | transfer_cube right on the cube -15..0 mm; insertion right on the peg -8..0 mm, left on the socket -8..+8 mm | the pads stay on the object's side faces (the scripted grasp is 15 mm above the cube centre, at the peg top, at the socket centre); the object sits at the same offset in the hand, so shifting the whole post-grasp path by it puts the object where the script puts it at the hand-over / insertion |

Everything else (orientations, gripper commands, the waypoint positions) is the script's. The key is
fold_in(episode key, STYLE_STREAM): the object poses and the waypoint noise of episode i are the same in
both styles, so style 'human' demo i starts where style 'scripted' demo i starts.

Measured on the C engine (envs_mjx.native.scripted_demo, seed 0, episodes 0-199, 2-core CPU box): strict
success of style 'human' 196/200 (98.0 %) on transfer_cube and 194/200 (97.0 %) on insertion, against
198/200 and 197/200 for style 'scripted'. Of the failures, all 4 on transfer_cube and 3 of the 6 on
insertion pass in the EE rollout and miss in the joint replay, like most scripted failures.
`python -m experiments.analysis.demo_diversity --task=TASK --out=DIR --num_episodes=200 --num_paths=0`
reruns both styles on those episodes and reports the rates with the spread of timing and paths
(docs/results/demo_style/ holds the 50-episode tables and the 20-path plots).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jp
import numpy as np

from envs_mjx import constants as c
from envs_mjx import scripted

STYLES = ("scripted", "human")
STYLE_STREAM = 1  # fold_in constant of the style key (the pose and noise keys come from split)


def check_style(style: str) -> str:
  """`style` if it is one of STYLES, else ValueError."""
  if style not in STYLES:
    raise ValueError(f"demo_style must be one of {', '.join(STYLES)}; got {style!r}")
  return style


def style_key(episode_key: jax.Array) -> jax.Array:
  """The style's key of an episode: independent of the pose and noise keys split from it."""
  return jax.random.fold_in(episode_key, STYLE_STREAM)


@dataclasses.dataclass(frozen=True)
class HumanRanges:
  """Ranges of style 'human' (module docstring: what each does and why it keeps the strict check)."""

  tempo: tuple[float, float] = (0.9, 1.1)
  segment: tuple[float, float] = (0.8, 1.25)
  pause_prob: float = 0.3
  pause_steps: tuple[float, float] = (3.0, 20.0)
  wobble_amp: tuple[float, float, float] = (0.02, 0.02, 0.01)  # bound of the sum of the sinusoids (m)
  wobble_cycles: tuple[float, float] = (1.0, 4.0)  # per 400 script steps
  side_offset: tuple[float, float] = (0.02, 0.06)  # m, sideways detour at mid-approach
  grasp_scale: float = 1.0  # scales every task's grasp-height range (1: the table's ranges)


HUMAN = HumanRanges()
N_SINES = 3


@dataclasses.dataclass(frozen=True)
class _ArmStyle:
  windows: tuple[tuple[float, float, float], ...]  # free windows (start, end, ramp) in script steps
  approach: tuple[float, float]  # script interval of the approach from the start pose
  grasp_dz: tuple[float, float]  # grasp height offset range (m)


@dataclasses.dataclass(frozen=True)
class _TaskStyle:
  critical: float  # script time of the last contact-critical waypoint
  budget: float  # step by which it must be reached
  left: _ArmStyle
  right: _ArmStyle


_TASKS = {
  "transfer_cube": _TaskStyle(
    critical=310.0,
    budget=370.0,
    # Left: approach to beside the meeting point (0-100) and the first part of the slide in (it
    # reaches the cube at ~230); after the release it carries the cube away (310-400).
    left=_ArmStyle(windows=((0, 150, 25), (320, 400, 20)), approach=(0, 100), grasp_dz=(0.0, 0.0)),
    # Right: approach to above the cube (0-90), the carry to beside the meeting point (170-200), the
    # retreat after the release (330-400).
    right=_ArmStyle(
      windows=((0, 90, 25), (170, 200, 10), (330, 400, 20)), approach=(0, 90), grasp_dz=(-0.015, 0.0)
    ),
  ),
  "insertion": _TaskStyle(
    critical=340.0,
    budget=385.0,
    left=_ArmStyle(windows=((0, 120, 25), (220, 285, 15)), approach=(0, 120), grasp_dz=(-0.008, 0.008)),
    right=_ArmStyle(windows=((0, 120, 25), (220, 285, 15)), approach=(0, 120), grasp_dz=(-0.008, 0.0)),
  ),
}


class HumanPlan(NamedTuple):
  """One episode's style 'human' plan (a pytree; batched over episodes under vmap)."""

  left: jax.Array  # (n_l, 9) waypoint table, grasp height applied
  right: jax.Array  # (n_r, 9)
  warp_t: jax.Array  # (2K,) human step of each warp point (non-decreasing)
  warp_s: jax.Array  # (2K,) script time of each warp point: step t plays script time interp(t)
  wobble_amp: jax.Array  # (2, 3, N_SINES) per arm, axis, sinusoid (m)
  wobble_freq: jax.Array  # (2, 3, N_SINES) radians per script step
  wobble_phase: jax.Array  # (2, 3, N_SINES)
  side: jax.Array  # (2,) signed sideways detour (m) at mid-approach
  grasp_dz: jax.Array  # (2,) grasp height offsets (m)
  pauses: jax.Array  # (K,) pause length (steps) at each knot


@functools.lru_cache(maxsize=None)
def _script_times(task: str) -> np.ndarray:
  """Sorted union of both arms' waypoint times of `task` (K,); they do not depend on the poses."""
  n_obj = len(c.OBJECT_START_RANGES[task])
  with jax.ensure_compile_time_eval():  # concrete even when first asked inside a trace
    tables = scripted.waypoints(task, jp.tile(jp.array([0.1, 0.5, 0.05, 1, 0, 0, 0.0]), (n_obj, 1)))
    return np.unique(np.concatenate([np.asarray(t[:, 0]) for t in tables])).astype(np.float32)


def _uniform(key, shape, lo_hi):
  return jax.random.uniform(key, shape, minval=lo_hi[0], maxval=lo_hi[1])


def _time_warp(task: str, key: jax.Array, r: HumanRanges) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(warp_t, warp_s, pauses): piecewise-linear map from episode step to script time."""
  spec = _TASKS[task]
  s = jp.asarray(_script_times(task))  # (K,)
  k = s.shape[0]
  k_tempo, k_seg, k_pause, k_len = jax.random.split(key, 4)
  dur = (s[1:] - s[:-1]) * _uniform(k_tempo, (), r.tempo) * _uniform(k_seg, (k - 1,), r.segment)  # (K-1,)
  pauses = jp.where(
    jax.random.bernoulli(k_pause, r.pause_prob, (k,)), _uniform(k_len, (k,), r.pause_steps), 0.0
  )
  pauses = pauses.at[-1].set(0.0)
  # Budget: the critical knot (index ic) arrives at sum(dur[:ic]) + sum(pauses[:ic]) <= budget.
  ic = int(np.searchsorted(_script_times(task), spec.critical))
  move, pause = jp.sum(dur[:ic]), jp.sum(pauses[:ic])
  pause_scale = jp.clip((spec.budget - move) / jp.maximum(pause, 1e-6), 0.0, 1.0)
  pauses = pauses * pause_scale
  move_scale = jp.minimum(1.0, spec.budget / move)
  dur = dur * move_scale
  # Warp points: arrive at knot j at a_j, hold it for pauses[j], then move on.
  arrive = jp.concatenate([jp.zeros(1), jp.cumsum(dur + pauses[:-1])])  # (K,)
  warp_t = jp.stack([arrive, arrive + pauses], axis=1).reshape(-1)  # (2K,)
  warp_s = jp.repeat(s, 2)
  return warp_t, warp_s, pauses


def make_plan(
  task: str,
  style: str,
  tables: tuple[jax.Array, jax.Array],
  key: jax.Array,
  ranges: HumanRanges = HUMAN,
):
  """The episode's plan: `tables` themselves for 'scripted', a HumanPlan drawn from `key` for 'human'.

  `tables` are scripted.waypoints (noise, if any, already added); `key` is style_key(episode key).
  """
  c.check_task(task)
  if check_style(style) == "scripted":
    return tables
  spec = _TASKS[task]
  k_warp, k_amp, k_freq, k_phase, k_side, k_mag, k_dz = jax.random.split(key, 7)
  warp_t, warp_s, pauses = _time_warp(task, k_warp, ranges)
  shape = (2, 3, N_SINES)
  amp = jax.random.uniform(k_amp, shape) * jp.asarray(ranges.wobble_amp)[None, :, None] / N_SINES
  freq = _uniform(k_freq, shape, ranges.wobble_cycles) * (2 * np.pi / c.EPISODE_LEN)
  phase = jax.random.uniform(k_phase, shape, maxval=2 * np.pi)
  sign = jp.where(jax.random.bernoulli(k_side, 0.5, (2,)), 1.0, -1.0)
  side = sign * _uniform(k_mag, (2,), ranges.side_offset)
  lo = jp.array([spec.left.grasp_dz[0], spec.right.grasp_dz[0]]) * ranges.grasp_scale
  hi = jp.array([spec.left.grasp_dz[1], spec.right.grasp_dz[1]]) * ranges.grasp_scale
  dz = lo + (hi - lo) * jax.random.uniform(k_dz, (2,))
  left, right = (t.at[1:, 3].add(dz[i]) for i, t in enumerate(tables))  # every waypoint after the start
  return HumanPlan(left, right, warp_t, warp_s, amp, freq, phase, side, dz, pauses)


def _smoothstep(x: jax.Array) -> jax.Array:
  x = jp.clip(x, 0.0, 1.0)
  return x * x * (3 - 2 * x)


def _window(arm: _ArmStyle, s: jax.Array) -> jax.Array:
  """1 inside the arm's free windows, 0 outside, smooth (zero slope) ramps of the window's width."""
  w = jp.zeros_like(s)
  for a, b, ramp in arm.windows:
    w = jp.maximum(w, _smoothstep((s - a) / ramp) * _smoothstep((b - s) / ramp))
  return w


def _offset(task: str, plan: HumanPlan, s: jax.Array) -> jax.Array:
  """Tool position offsets (2, 3) at script time s: wobble in the free windows + approach detour."""
  spec = _TASKS[task]
  out = []
  for i, arm in enumerate((spec.left, spec.right)):
    wob = jp.sum(plan.wobble_amp[i] * jp.sin(plan.wobble_freq[i] * s + plan.wobble_phase[i]), axis=-1)  # (3,)
    a, b = arm.approach
    detour = jp.sin(np.pi * jp.clip((s - a) / (b - a), 0.0, 1.0)) ** 2 * plan.side[i]
    out.append(_window(arm, s) * wob + jp.array([0.0, 1.0, 0.0]) * detour)
  return jp.stack(out)


def script_time(plan: HumanPlan, t: jax.Array) -> jax.Array:
  """The script time that episode step t plays (constant during a pause, clamped at the end)."""
  return jp.interp(t, plan.warp_t, plan.warp_s)


def action(task: str, style: str, plan, t: jax.Array) -> jax.Array:
  """The end-effector action (16,) of step t under `plan` (make_plan's) in `style`."""
  if style == "scripted":
    return scripted.ee_action(plan, t)
  s = script_time(plan, t)
  a = scripted.ee_action((plan.left, plan.right), s)
  off = _offset(task, plan, s)
  return a.at[0:3].add(off[0]).at[8:11].add(off[1])


def actions(task: str, style: str, plan, episode_len: int = c.EPISODE_LEN) -> jax.Array:
  """The episode's actions (T, 16) under `plan`."""
  ts = jp.arange(episode_len, dtype=jp.float32)
  return jax.vmap(lambda t: action(task, style, plan, t))(ts)
