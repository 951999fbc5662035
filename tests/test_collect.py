"""Batched scripted collection: success rates, determinism, batching, kinematics, C-engine cross-check.

The statistical scripted-success check (64 demos per task, >= 95 % strict) runs the same recipe on
MuJoCo's C engine (native.scripted_demo); MJX is checked against the C engine demo by demo on a small
batch. The 64-demo MJX collections and the split over devices are in the integration tier.
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jp
import mujoco
import numpy as np
import pytest

from envs_mjx import collect
from envs_mjx import constants as c
from envs_mjx import native
from envs_mjx import registry
from envs_mjx import scene
from envs_mjx import scripted
from envs_mjx import tasks
from tests.conftest import N_DEMOS, N_MJX_DEMOS

# The MJX-vs-C checks on the small batch: transfer_cube in the default tier; insertion (30 contact
# pairs, the larger MJX program) in the integration tier.
MJX_TASKS = [c.TASKS[0], pytest.param(c.TASKS[1], marks=pytest.mark.integration)]
assert c.TASKS[0] == "transfer_cube"


def _check_scripted_success(task, strict, paper, ee):
  print(
    f"\n{task}: strict {strict}/{N_DEMOS}, paper metric {paper}/{N_DEMOS}, EE rollout stage 4 {ee}/{N_DEMOS}"
  )
  assert strict >= 0.95 * N_DEMOS
  assert paper >= strict  # strict success implies stage 4 was reached


@pytest.mark.parametrize("task", c.TASKS)
def test_scripted_policy_passes_the_strict_check(task, native_demos):
  """64 demos on the C engine: the recipe (EE rollout, joint replay, strict check) succeeds >= 95 %."""
  d = native_demos(task)
  _check_scripted_success(
    task, int(d["strict_success"].sum()), int(d["success"].sum()), int(d["ee_success"].sum())
  )
  assert d["action"].shape == (N_DEMOS, c.EPISODE_LEN, 14)
  assert np.all(np.isfinite(d["physics_qpos"]))


@pytest.mark.integration
@pytest.mark.parametrize("task", c.TASKS)
def test_mjx_scripted_policy_passes_the_strict_check(task, demos):
  """The same statistical check on 64 demos of the batched MJX pipeline."""
  d = demos(task, N_DEMOS)
  _check_scripted_success(
    task, int(d["strict_success"].sum()), int(d["success"].sum()), int(d["ee_success"].sum())
  )
  assert d["action"].shape == (N_DEMOS, c.EPISODE_LEN, 14)
  assert np.all(np.isfinite(d["physics_qpos"]))


@pytest.mark.parametrize("task", MJX_TASKS)
def test_mjx_demos_start_where_the_c_engine_demos_start(task, demos, native_demos):
  """Episode key i gives the same object poses and the same scripted tool path in both pipelines (the
  EE rollouts, within 5 mm), and both reach the same verdicts on the small MJX batch."""
  d, r = demos(task), native_demos(task, N_MJX_DEMOS)
  for i in range(N_MJX_DEMOS):
    np.testing.assert_allclose(d["init_object_poses"][i], r["init_object_poses"][i], atol=1e-6)
    err = np.linalg.norm(d["ee_tool"][i] - r["ee_tool"][i], axis=-1)  # (T, 2) per arm
    print(
      f"\n{task} demo {i}: EE tool path MJX vs C: mean {1000 * err.mean():.2f} mm, max {1000 * err.max():.2f} mm"
    )
    assert err.max() < 0.005
    assert d["strict_success"][i] == r["strict_success"][i] and d["success"][i] == r["success"][i]


@pytest.mark.parametrize("task", MJX_TASKS)
def test_gripper_action_is_the_opening_in_force_like_the_original(task, demos):
  """Action t's gripper entries = the opening commanded at step t-1 (0, closed, at t = 0), as the
  original's ctrl read from EE observation t; the arm entries = the EE joint positions at t."""
  d = demos(task)
  for i in range(N_MJX_DEMOS):
    left, right = scripted.waypoints(task, jp.asarray(d["init_object_poses"][i]))
    cmd = np.stack(
      [np.asarray(scripted.ee_action((left, right), jp.float32(t)))[[7, 15]] for t in range(c.EPISODE_LEN)]
    )  # (T, 2) commanded openings, noise-free demos
    want = np.concatenate([np.zeros((1, 2), np.float32), cmd[:-1]])
    np.testing.assert_allclose(d["action"][i][:, [6, 13]], want, atol=1e-6)


def test_same_seed_gives_identical_demos(demos):
  """A second run of the same seed reproduces the first run's demos bit for bit."""
  first = demos("transfer_cube")
  n = N_MJX_DEMOS
  again = collect.collect_batch("transfer_cube", collect.episode_keys(0, 0, n))
  for k in ("action", "physics_qpos", "reward", "strict_success"):
    np.testing.assert_array_equal(again[k], first[k][:n])


def test_cpu_chunks_give_the_whole_batch_in_order():
  fn = jax.jit(jax.vmap(lambda x, y: {"sum": x + y, "sq": x * x}))
  x, y = jp.arange(11.0), jp.arange(11.0) * 10
  whole = collect.map_in_cpu_chunks(fn, x, y, chunk=11)
  for chunk in (1, 4, c.CPU_MAX_BATCH):
    got = collect.map_in_cpu_chunks(fn, x, y, chunk=chunk)
    assert all(isinstance(v, np.ndarray) and v.shape == (11,) for v in got.values())
    np.testing.assert_array_equal(got["sum"], whole["sum"])
    np.testing.assert_array_equal(got["sq"], whole["sq"])
  with pytest.raises(ValueError, match="chunk must be >= 1"):
    collect.map_in_cpu_chunks(fn, x, y, chunk=0)


@pytest.mark.integration
def test_batched_step_equals_unbatched():
  """vmap of the env step equals the step of each env alone (the default tier checks batch independence
  through test_evaluate's vmapped-vs-separate evaluation)."""
  env = registry.make("transfer_cube", "joint")
  keys = jax.random.split(jax.random.PRNGKey(1), 3)
  actions = jax.random.uniform(jax.random.PRNGKey(2), (3, 14), minval=-0.3, maxval=0.3) + jp.asarray(
    np.r_[c.START_ARM_POSE[:6], 0.5, c.START_ARM_POSE[:6], 0.5]
  )
  step_b = jax.jit(jax.vmap(env.step))
  step_1 = jax.jit(env.step)
  sb = jax.jit(jax.vmap(env.reset))(keys)  # jitted: op-by-op MJX dispatch of the resets is slow
  reset_1 = jax.jit(env.reset)
  s1 = [reset_1(k) for k in keys]
  for _ in range(3):
    sb = step_b(sb, actions)
    s1 = [step_1(s, a) for s, a in zip(s1, actions)]
  for i in range(3):
    np.testing.assert_allclose(np.asarray(sb.data.qpos[i]), np.asarray(s1[i].data.qpos), atol=1e-5)
    assert int(sb.reward[i]) == int(s1[i].reward)


@pytest.mark.parametrize("task", MJX_TASKS)
def test_ee_and_joint_scenes_share_kinematics(task, demos):
  d = demos(task)
  m_j, m_e = scene.make_model(task, "joint"), scene.make_model(task, "ee")
  dj, de = mujoco.MjData(m_j), mujoco.MjData(m_e)
  errs = []
  for t in range(0, c.EPISODE_LEN, 7):
    dj.qpos[:] = de.qpos[:] = d["physics_qpos"][0, t]
    mujoco.mj_kinematics(m_j, dj)
    mujoco.mj_kinematics(m_e, de)
    for a in c.ARMS:
      errs.append(np.linalg.norm(dj.site(f"{a}_tcp").xpos - de.site(f"{a}_tcp").xpos))
  assert max(errs) < 0.005
  # Dynamic replay: the joint-space replay follows the EE rollout's tool path (one step behind, since
  # action t is the EE rollout's joint position at t, as in the original's recording).
  err = np.linalg.norm(d["replay_tool"][:, 1:] - d["ee_tool"][:, :-1], axis=-1)
  print(
    f"\n{task}: replay tool error mean {1000 * err.mean():.1f} mm, 95th pct {1000 * np.percentile(err, 95):.1f} mm"
  )
  assert err.mean() < 0.01


@pytest.mark.parametrize("task", MJX_TASKS)
def test_mjx_matches_mujoco_c_engine(task, demos):
  """The same joint actions stepped with mujoco.mj_step: arm joints stay close, same reward stages.

  Stated tolerance, per demo over 400 control steps: the 99th percentile of |arm joint MJX - C| under
  0.01 rad; short transients allowed, but under 0.2 rad at their peak and on at most 15 steps above
  0.02 rad; the same highest stage and strict verdict; each stage first reached within 25 control steps
  (0.5 s). Stage onsets and the transients hinge on the instant an object makes or loses a contact,
  which float32 MJX and float64 C resolve differently. Measured on demos 0-3 (2026-12-13): insertion
  max 0.010 rad, p99 0.007, no step above 0.02; transfer_cube p99 0.0044 rad. The hand-over squeezes
  the cube between both grippers at t = 225-232 and kicks the right wrist_angle joint (kp 50) for 2-8
  steps, peaking at 0.03-0.14 rad; it is back under 0.01 rad within 5 steps. Lift-off onsets (stage
  2) differed by up to 23 steps.
  """
  d = demos(task)
  for i in range(N_MJX_DEMOS):
    ref = native.rollout(task, "joint", d["init_object_poses"][i], d["action"][i])
    arm = np.r_[0:6, 7:13]
    dq = np.abs(ref["qpos"][:, arm] - d["qpos"][i][:, arm])
    n_off = int((dq.max(axis=1) > 0.02).sum())
    print(
      f"\n{task} demo {i}: |arm joint MJX - C| max {dq.max():.4f} rad, p99 {np.percentile(dq, 99):.4f}, "
      f"mean {dq.mean():.5f}, steps above 0.02 rad: {n_off}"
    )
    assert np.percentile(dq, 99) < 0.01
    assert dq.max() < 0.2 and n_off <= 15
    assert ref["reward"].max() == d["reward"][i].max()
    for stage in range(1, ref["reward"].max() + 1):
      t_c = int(np.argmax(ref["reward"] >= stage))
      t_m = int(np.argmax(d["reward"][i] >= stage))
      assert abs(t_c - t_m) <= 25, (stage, t_c, t_m)
    assert bool(tasks.strict_success(task, ref["strict"])) == bool(d["strict_success"][i])


_SPLIT_SCRIPT = """
import json, sys
import numpy as np
import jax
from envs_mjx import collect
assert jax.device_count() == 2, jax.devices()
keys = collect.episode_keys(0, 0, 2)
one = collect.collect_batch('transfer_cube', keys, episode_len=60, devices=1)
two = collect.collect_batch('transfer_cube', keys, episode_len=60, devices=2)
diff = {k: float(np.max(np.abs(np.asarray(one[k], np.float64) - np.asarray(two[k], np.float64))))
        for k in ('qpos', 'action', 'physics_qpos', 'reward') if k in one}
print(json.dumps(diff))
"""


@pytest.mark.integration
def test_collection_split_over_devices_equals_one_device():
  """Collection sharded over 2 forced host devices gives the single-device demos (float tolerance)."""
  env = dict(os.environ, XLA_FLAGS='--xla_force_host_platform_device_count=2')
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  r = subprocess.run(
    [sys.executable, '-c', _SPLIT_SCRIPT], cwd=root, env=env, capture_output=True, text=True, timeout=2400
  )
  assert r.returncode == 0, r.stderr[-3000:]
  diff = json.loads(r.stdout.strip().splitlines()[-1])
  assert set(diff) >= {'qpos', 'action', 'reward'}
  assert diff['reward'] == 0.0
  assert max(diff.values()) < 1e-4, diff
