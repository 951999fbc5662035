"""experiments.analysis.perturbed_replay: demos replayed with arm-joint offsets in MJX and in the C engine."""

import numpy as np
import pytest

from envs_mjx import scene
from experiments.lib import cli
from experiments.analysis import perturbed_replay


def test_offsets_touch_only_the_arm_joints_with_the_asked_spread():
  off = perturbed_replay.arm_offsets(4000, 0.02, np.random.default_rng(0))
  assert off.shape == (4000, 14)
  np.testing.assert_array_equal(off[:, [6, 13]], 0.0)  # grippers untouched
  np.testing.assert_allclose(off[:, perturbed_replay.ARM_JOINTS].std(), 0.02, rtol=0.02)
  np.testing.assert_array_equal(perturbed_replay.arm_offsets(3, 0.0, np.random.default_rng(0)), 0.0)
  with pytest.raises(ValueError, match='>= 0'):
    perturbed_replay.arm_offsets(3, -0.01, np.random.default_rng(0))


def test_tool_shift_is_zero_without_offsets_and_grows_with_sigma():
  m = scene.make_model('transfer_cube', 'joint')
  q = np.tile(scene.start_qpos(m, np.array([[0.1, 0.5, 0.05, 1, 0, 0, 0]])), (4, 1))  # (4, nq)
  shifts = [
    perturbed_replay.tool_shift_mm('transfer_cube', q, s, np.random.default_rng(0)) for s in (0, 0.01, 0.03)
  ]
  assert shifts[0] == 0.0 and 0 < shifts[1] < shifts[2]
  assert 1 < shifts[1] < 30  # 0.01 rad on ~0.5 m arms: millimetres, not metres


def test_bad_sigmas_are_refused(tmp_path):
  with pytest.raises(ValueError, match='comma-separated numbers'):
    cli.call(perturbed_replay, [f'--dataset={tmp_path}', '--sigmas=a,b'])
  with pytest.raises(ValueError, match='>= 0 rad'):
    cli.call(perturbed_replay, [f'--dataset={tmp_path}', '--sigmas=0.01,-0.02'])


@pytest.mark.integration
def test_clean_replays_succeed_in_both_engines_and_large_offsets_fail_in_both(native_demos):
  d = native_demos('transfer_cube', 3)
  ok = np.flatnonzero(np.asarray(d['strict_success']))[:3]  # demos that pass the strict check
  poses, actions = np.asarray(d['init_object_poses'])[ok], np.asarray(d['action'])[ok]
  rows = perturbed_replay.run('transfer_cube', poses, actions, [0.0, 0.3], seed=0, log=lambda _: None)
  clean, far = rows
  # Unperturbed, both engines reproduce the demos' outcome (the demos are the C engine's own).
  assert clean['mjx_success'] == clean['c_success'] == 1.0 and clean['mjx_strict'] == 1.0
  assert clean['only_mjx'] == clean['only_c'] == 0 and clean['mjx_stages'][4] == 3
  # 0.3 rad on every arm joint (decimetres at the tool) misses the cube in both engines.
  assert far['mjx_success'] == far['c_success'] == 0.0
  assert sum(far['mjx_stages']) == sum(far['c_stages']) == 3
