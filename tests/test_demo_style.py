"""Demo styles (envs_mjx/demo_style.py): style 'human' demos pass the strict check on the C engine, differ
from episode to episode, keep the documented bounds; style 'scripted' is the script itself.

The default tier runs 8 C-engine demos per task (the integration tier 64; the 200-per-task measurement
of the strict rate is a command, see envs_mjx/demo_style.py); the MJX-vs-C agreement on a human-style
key compiles a new MJX program and is in the integration tier.
"""

import dataclasses
import json
import os

import jax
import jax.numpy as jp
import numpy as np
import pytest

from envs_mjx import collect
from envs_mjx import collection
from envs_mjx import constants as c
from envs_mjx import demo_style
from envs_mjx import native
from envs_mjx import scene
from envs_mjx import scripted
from envs_mjx import tasks
from experiments.lib import cli
from experiments import collect as collect_cmd
from experiments.analysis import demo_diversity
import test_dataset as td  # fake collection batches (tests only)

N_HUMAN = 8  # C-engine human-style demos per task in the default tier (about 1 s each)
MIN_STRICT = 7  # of N_HUMAN: at the measured ~97 % strict rate, 6 or fewer happen with p ~ 2 %
N_HUMAN_STAT, MIN_STRICT_STAT = 64, 58  # the integration tier's larger sample: >= 90 %

# The pure-function checks run for transfer_cube in the default tier, for insertion in the integration tier.
TIER_TASKS = [c.TASKS[0], pytest.param(c.TASKS[1], marks=pytest.mark.integration)]
assert c.TASKS[0] == "transfer_cube"

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def human_demos():
  """human_demos(task, n): the first n style-'human' demos of seed 0 on the C engine."""
  cache: dict = {}

  def get(task, n=N_HUMAN):
    have = cache.setdefault(task, [])
    if len(have) < n:
      models = (scene.make_model(task, "ee"), scene.make_model(task, "joint"))
      keys = collect.episode_keys(0, len(have), n - len(have))
      have += [native.scripted_demo(task, k, models=models, demo_style="human") for k in keys]
    return have[:n]

  return get


def _stage_onset(reward, stage):
  """First step at which the reward stage reaches `stage` (-1: never)."""
  hit = np.asarray(reward) >= stage
  return int(np.argmax(hit)) if hit.any() else -1


def _check_human_demos(task, demos, min_strict):
  strict = sum(d["strict_success"] for d in demos)
  grasp = np.array([_stage_onset(d["reward"], 1) for d in demos])  # first grasp contact (stage 1)
  print(
    f"\n{task}: strict {strict}/{len(demos)}; time to grasp {grasp.mean():.1f} +- {grasp.std():.1f} steps"
  )
  assert strict >= min_strict
  assert all(d["max_reward"] == 4 for d in demos if d["strict_success"])
  assert grasp.std() > 5.0 and len(set(grasp.tolist())) >= len(demos) // 2
  assert all(np.all(np.isfinite(d["physics_qpos"])) for d in demos)


@pytest.mark.parametrize("task", c.TASKS)
def test_human_style_demos_pass_the_strict_check_and_differ_in_timing(task, human_demos):
  """>= 7/8 style-'human' demos pass the strict check (C engine), and their grasp times spread out
  (style 'scripted' grasps within a few steps of the same time in every episode)."""
  _check_human_demos(task, human_demos(task), MIN_STRICT)


@pytest.mark.integration
@pytest.mark.parametrize("task", c.TASKS)
def test_human_style_strict_rate_on_64_demos(task, human_demos):
  """>= 58/64 (90 %) style-'human' demos pass the strict check on the C engine."""
  _check_human_demos(task, human_demos(task, N_HUMAN_STAT), MIN_STRICT_STAT)


@pytest.mark.parametrize("task", c.TASKS)
def test_same_key_gives_the_same_human_demo_and_other_keys_other_timing(task, human_demos):
  """A key's style is deterministic (plan and C-engine demo); keys give different time warps."""
  d0 = human_demos(task)[0]
  key = collect.episode_keys(0, 0, 1)[0]
  again = native.scripted_demo(task, key, demo_style="human")
  np.testing.assert_array_equal(again["ee_action"], d0["ee_action"])
  np.testing.assert_array_equal(again["physics_qpos"], d0["physics_qpos"])
  tables = scripted.waypoints(task, jp.asarray(d0["init_object_poses"], jp.float32))
  keys = jax.random.split(jax.random.PRNGKey(3), 8)
  warps = np.asarray(jax.jit(jax.vmap(lambda k: demo_style.make_plan(task, "human", tables, k).warp_t))(keys))
  assert len({tuple(w.round(3)) for w in warps}) == len(keys)  # every key its own timing
  assert warps[:, -1].std() > 5.0  # the schedule's end spreads by more than a few steps


def _reference_script(table: np.ndarray, t: np.ndarray) -> np.ndarray:
  """Independent numpy reading of a waypoint table at times t: (len(t), 8) = xyz, unit quat, gripper."""
  cols = np.stack([np.interp(t, table[:, 0], table[:, j]) for j in range(1, 9)], axis=1)
  cols[:, 3:7] /= np.linalg.norm(cols[:, 3:7], axis=1, keepdims=True)
  return cols


def _plan_before_styles(task, key):
  """native._scripted_plan_fn's plan as it was before demo styles (no noise), for comparison."""
  pose_key, _ = jax.random.split(key)
  object_poses = tasks.sample_object_poses(task, pose_key)
  left, right = scripted.waypoints(task, object_poses)
  ts = jp.arange(c.EPISODE_LEN, dtype=jp.float32)
  return object_poses, jax.vmap(lambda t: scripted.ee_action((left, right), t))(ts)


@pytest.mark.parametrize("task", TIER_TASKS)
def test_scripted_style_is_the_script_itself(task):
  """Style 'scripted' (the C-engine demo's default) gives bit for bit the actions of the code before
  styles, which match an independent numpy interpolation of the tables. Style 'human' with every range
  at zero gives the same actions (the identity time warp adds nothing)."""
  key = collect.episode_keys(0, 5, 1)[0]
  demo = native.scripted_demo(task, key)  # default style
  poses, before = (np.asarray(x) for x in jax.jit(lambda k: _plan_before_styles(task, k))(key))
  np.testing.assert_array_equal(demo["init_object_poses"], poses.astype(np.float64))
  np.testing.assert_array_equal(demo["ee_action"], before.astype(np.float64))
  tables = [np.asarray(t, np.float64) for t in scripted.waypoints(task, jp.asarray(poses))]
  ref = np.concatenate([_reference_script(t, np.arange(c.EPISODE_LEN)) for t in tables], 1)
  np.testing.assert_allclose(before, ref, atol=1e-5)
  off = dataclasses.replace(
    demo_style.HUMAN,
    tempo=(1.0, 1.0),
    segment=(1.0, 1.0),
    pause_prob=0.0,
    wobble_amp=(0.0, 0.0, 0.0),
    side_offset=(0.0, 0.0),
    grasp_scale=0.0,
  )

  @jax.jit
  def identity_human(k):
    tabs = scripted.waypoints(task, jp.asarray(poses))
    return demo_style.actions(task, "human", demo_style.make_plan(task, "human", tabs, k, off))

  np.testing.assert_allclose(np.asarray(identity_human(demo_style.style_key(key))), before, atol=1e-5)


# Script times (per arm) at which the gripper is at, on or carrying an object into a contact the strict
# check depends on: the style must not move the tool there (only the grasp height shifts it).
CRITICAL = {
  "transfer_cube": {"left": [(150, 320)], "right": [(90, 170), (200, 330)]},
  "insertion": {"left": [(120, 220), (285, 400)], "right": [(120, 220), (285, 400)]},
}
GRASP_DZ = {"transfer_cube": ((0.0, 0.0), (-0.015, 0.0)), "insertion": ((-0.008, 0.008), (-0.008, 0.0))}
BUDGET = {"transfer_cube": (310.0, 370.0), "insertion": (340.0, 385.0)}  # (script time, by step)


@pytest.mark.parametrize("task", TIER_TASKS)
def test_human_style_keeps_its_documented_bounds(task):
  """Over 64 keys: the critical waypoint is reached within the budget, the time warp is monotone and
  at most 1.7x the script's speed, the tool is exactly where the script (shifted by the grasp height)
  puts it at every contact-critical time, and the drawn values lie in the documented ranges."""
  poses = tasks.sample_object_poses(task, jax.random.PRNGKey(0))
  tables = scripted.waypoints(task, poses)
  keys = jax.random.split(jax.random.PRNGKey(1), 64)
  ts = jp.arange(c.EPISODE_LEN, dtype=jp.float32)

  @jax.jit
  def one(k):
    plan = demo_style.make_plan(task, "human", tables, k)
    s = jax.vmap(lambda t: demo_style.script_time(plan, t))(ts)  # (T,)
    return plan, s, demo_style.actions(task, "human", plan)

  plans, s, acts = jax.vmap(one)(keys)
  s, acts = np.asarray(s), np.asarray(acts)  # (K, T), (K, T, 16)
  crit, budget = BUDGET[task]
  assert np.all(s[:, 0] == 0) and np.all(np.diff(s, axis=1) >= 0)
  assert np.all(s[:, int(budget)] >= crit - 1e-3)
  speed = np.diff(s, axis=1).max()
  print(f"\n{task}: largest speed-up {speed:.2f}x; schedule end {s[:, -1].min():.0f}-{s[:, -1].max():.0f}")
  assert speed <= 1.7
  dz, side = np.asarray(plans.grasp_dz), np.asarray(plans.side)  # (K, 2)
  for i, (lo, hi) in enumerate(GRASP_DZ[task]):
    assert np.all(dz[:, i] >= lo - 1e-7) and np.all(dz[:, i] <= hi + 1e-7)
  assert np.all(np.abs(side) >= 0.02 - 1e-6) and np.all(np.abs(side) <= 0.06 + 1e-6)
  assert (side > 0).any() and (side < 0).any()
  for i, t in enumerate(tables):  # the grasp height shifts every waypoint but the start, in z only
    shifted = np.asarray(plans[i])  # (K, n, 9)
    want = np.broadcast_to(np.asarray(t), shifted.shape).copy()
    want[:, 1:, 3] += dz[:, i : i + 1]
    np.testing.assert_allclose(shifted, want, atol=1e-6)
  for k in range(len(keys)):
    for i, arm in enumerate(c.ARMS):
      script = _reference_script(np.asarray(plans[i][k], np.float64), s[k])  # (T, 8)
      got = acts[k][:, 8 * i : 8 * i + 8]
      dev = np.abs(got[:, :3] - script[:, :3])
      assert np.all(dev <= np.array([0.02, 0.08, 0.01]) + 1e-5)  # wobble bound (+ the y detour)
      np.testing.assert_allclose(got[:, 3:], script[:, 3:], atol=1e-5)  # orientation, gripper: the script's
      for a, b in CRITICAL[task][arm]:
        at = (s[k] >= a) & (s[k] <= b)
        assert at.any()
        np.testing.assert_allclose(got[at, :3], script[at, :3], atol=1e-5, err_msg=f"{arm} at script {a}-{b}")


def test_collection_records_the_style_in_the_dataset(tmp_path, monkeypatch):
  """collection.run passes demo_style to the collection and writes it into the manifest and summary."""
  styles = []

  def fake_collect(task, seed, n, noise_scale=0.0, start=0, demo_style="scripted", **_):
    styles.append(demo_style)
    return td._fake_batch(n, start=start)  # pylint: disable=protected-access

  monkeypatch.setattr(collect, "collect", fake_collect)
  for style in demo_style.STYLES:
    out = str(tmp_path / style)
    summary = collection.run("transfer_cube", 4, 2, out, demo_style=style, log=lambda *_: None)
    assert summary["demo_style"] == style
    with open(os.path.join(out, ".act_jax_dataset.json")) as f:
      assert json.load(f)["settings"]["demo_style"] == style
  assert styles == list(demo_style.STYLES)
  with pytest.raises(ValueError, match="demo_style"):
    collection.run("transfer_cube", 4, 2, str(tmp_path / "bad"), demo_style="robot", log=lambda *_: None)


def test_collect_command_refuses_an_unknown_style(tmp_path):
  r = cli.run_captured(collect_cmd, ["--demo_style=humanlike", f"--out={tmp_path / 'd'}"])
  assert r.returncode == 2, r.stderr[-2000:]
  assert r.stderr.strip().splitlines()[-1].startswith("error: --demo_style must be one of scripted, human")
  assert not os.path.exists(tmp_path / "d")


@pytest.mark.integration
@pytest.mark.parametrize("task", c.TASKS)
def test_mjx_human_demos_match_the_c_engine(task, human_demos):
  """The batched MJX collection with demo_style='human' plays the same style as the C engine for the
  same keys: object poses equal, EE tool paths within 5 mm (test_collect's MJX-vs-C tolerance), the same
  strict verdicts."""
  n = 2
  d = collect.collect_batch(task, collect.episode_keys(0, 0, n), demo_style="human")
  ref = human_demos(task, n)
  for i in range(n):
    np.testing.assert_allclose(d["init_object_poses"][i], ref[i]["init_object_poses"], atol=1e-6)
    err = np.linalg.norm(d["ee_tool"][i] - ref[i]["ee_tool"], axis=-1)  # (T, 2)
    print(
      f"\n{task} human demo {i}: EE tool MJX vs C mean {1000 * err.mean():.2f} mm, max {1000 * err.max():.2f} mm"
    )
    assert err.max() < 0.005
    assert bool(d["strict_success"][i]) == ref[i]["strict_success"]


def test_diversity_summary_and_table():
  """demo_diversity's summary (mean, sd, min, max; a stage never reached left out) and its table."""
  rows = [
    dict(time_to_grasp=150.0, time_to_stage4=float("nan"), strict_success=1.0),
    dict(time_to_grasp=170.0, time_to_stage4=230.0, strict_success=0.0),
  ]
  s = demo_diversity.summarize(rows)
  assert s["time_to_grasp"] == dict(mean=160.0, sd=10.0, min=150.0, max=170.0, n=2)
  assert s["time_to_stage4"]["n"] == 1 and s["time_to_stage4"]["mean"] == 230.0
  table = demo_diversity.format_table(
    dict(task="insertion", num_episodes=2, seed=0, summary={"scripted": s, "human": s})
  )
  assert "| time to grasp (stage >= 1) (steps) | 160 +- 10 [150, 170] |" in table
  with pytest.raises(ValueError, match="num_episodes"):
    demo_diversity.run("insertion", "/nonexistent/never-written", num_episodes=1)
