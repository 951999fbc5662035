"""experiments.analysis.grasp_probe: tool-object offsets by MuJoCo kinematics, grouped by outcome; the CLI."""

from __future__ import annotations

import json
import os

import mujoco
import numpy as np
import pytest

from envs_mjx import collect, constants, dataset, scene
from experiments.lib import cli
from experiments.analysis import grasp_probe


def test_scripted_demos_close_on_the_cube_and_a_moved_cube_shows_up(native_demos):
  batch = native_demos('transfer_cube', 14)  # the C engine's demos: the probe reads physics_qpos only
  ok = np.flatnonzero(batch['strict_success'])[:12]
  pq, qpos = np.asarray(batch['physics_qpos'])[ok], np.asarray(batch['qpos'])[ok]
  # Rollouts: the demos themselves, the last four with the cube moved 3 cm along +x at every step.
  moved = pq.copy()
  moved[-4:, :, constants.OBJECT_QPOS_ADR] += 0.03  # the cube's free-joint x
  success = np.ones(len(ok), bool)
  success[-4:] = False
  res = grasp_probe.analyse('transfer_cube', moved, qpos, success, pq, qpos)
  (probe,) = res['probes']
  demo, succ, fail = probe['demos'], probe['success'], probe['failure']
  assert (demo['count'], succ['count'], fail['count']) == (len(ok), len(ok) - 4, 4)
  at = demo['offset_m']['150']
  # The script puts the right tool point over the cube (same x, y) from t130: a few mm in xy.
  assert at['mean_xy_dist'] < 0.006 and max(at['sd']) < 0.004
  # Closed on the 4 cm cube at t190: neither open (1) nor shut (near 0).
  assert 0.2 < demo['gripper_opening_closed_t']['mean'] < 0.8
  # The unmoved rollouts reproduce the demos' numbers; the moved cube shifts the offset by -3 cm in x.
  for t in map(str, probe['times']):
    np.testing.assert_allclose(
      fail['offset_m'][t]['mean'][0],
      np.mean(np.asarray(res['probes'][0]['_arrays']['demos'][0])[-4:, int(t), 0]) - 0.03,
      atol=2e-5,
    )  # stats are rounded to 0.01 mm
  np.testing.assert_allclose(
    succ['offset_m']['150']['mean'], np.asarray(probe['_arrays']['demos'][0])[:-4, 150].mean(0), atol=1e-5
  )
  with pytest.raises(ValueError, match='physics_qpos must be'):
    grasp_probe.tool_minus_object(
      'transfer_cube', pq[:, :, :20], probe=grasp_probe.PROBES['transfer_cube'][0]
    )


def test_tool_point_is_mujocos_site_position():
  # Independent of our code: at the start pose MuJoCo places the right tool site where mj_forward does.

  model = scene.make_model('transfer_cube', 'joint')
  d = mujoco.MjData(model)
  poses = np.array([[0.1, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0]])
  d.qpos[:] = scene.start_qpos(model, poses)
  mujoco.mj_forward(model, d)
  want = d.site_xpos[model.site('right_tcp').id] - d.xpos[model.body('box').id]
  got = grasp_probe.tool_minus_object(
    'transfer_cube', np.asarray(d.qpos)[None, None], grasp_probe.PROBES['transfer_cube'][0]
  )
  np.testing.assert_allclose(got[0, 0], want, atol=1e-9)


def _demos_and_checkpoint(native_demos, write_tiny_checkpoint, tmp_path, n: int):
  """A dataset of the first n C-engine demos and a state-only tiny checkpoint (no rendering in the
  rollout): (dataset dir, workdir)."""
  batch = native_demos('transfer_cube', n)
  eps = collect.split_episodes({k: np.asarray(v)[:n] for k, v in batch.items()}, 'transfer_cube', 0, 0)
  data_dir = str(tmp_path / 'demos')
  dataset.write_dataset(data_dir, 'transfer_cube', eps)
  wd = tmp_path / 'run'
  write_tiny_checkpoint(wd, camera_names=())
  return data_dir, wd


@pytest.mark.integration
def test_cli_end_to_end(native_demos, write_tiny_checkpoint, tmp_path):
  data_dir, wd = _demos_and_checkpoint(native_demos, write_tiny_checkpoint, tmp_path, 3)
  out = str(tmp_path / 'probe')
  res = cli.call(
    grasp_probe,
    [
      '--workdir',
      str(wd),
      '--dataset',
      data_dir,
      '--num_envs',
      '2',
      '--seed',
      '3',
      '--episode_len',
      '200',
      '--out',
      out,
    ],
  )
  with open(os.path.join(out, 'grasp_probe.json')) as f:
    saved = json.load(f)
  assert saved['num_envs'] == 2 and saved['mode'] == 'open_loop' and saved['task'] == 'transfer_cube'
  (p,) = saved['probes']
  assert p['demos']['count'] == 3 and p['success']['count'] + p['failure']['count'] == 2
  # The untrained policy holds the start pose: its tool point stays far above the cube.
  assert p['failure']['offset_m']['150']['mean'][2] > 0.1
  assert os.path.getsize(os.path.join(out, 'grasp_probe.png')) > 0
  assert res['success_rate'] == 0.0


def test_cli_rejects_bad_input_before_any_rollout(native_demos, write_tiny_checkpoint, tmp_path):
  data_dir, wd = _demos_and_checkpoint(native_demos, write_tiny_checkpoint, tmp_path, 1)
  with pytest.raises(ValueError, match='ends before the last probe step'):
    cli.call(grasp_probe, ['--workdir', str(wd), '--dataset', data_dir, '--episode_len', '150'])
  with pytest.raises(ValueError, match='does not exist'):
    cli.call(grasp_probe, ['--workdir', str(wd), '--dataset', str(tmp_path / 'nope')])
  assert not os.path.exists(wd / 'grasp_probe')
