"""Sim-supervised backbone pretraining (act_jax/pretrain.py, experiments/pretrain_backbone.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from act_jax import data as data_lib
from act_jax import pretrain
from act_jax import train as train_lib
from envs_mjx import dataset as ds_lib
from envs_mjx import scene
from experiments.lib import backbone_pretraining
from experiments.configs import tiny


def _qpos(n, nq, rng):
  q = rng.normal(size=(n, nq)).astype(np.float32)
  q[:, 16:] = 0.0
  for o in range((nq - 16) // 7):
    q[:, 16 + 7 * o : 16 + 7 * o + 3] = rng.uniform(-1, 1, (n, 3))
    q[:, 16 + 7 * o + 3] = 1.0
  return q


@pytest.mark.parametrize('task', ['transfer_cube', 'insertion'])
def test_move_objects_draws_from_each_objects_start_range(task):
  lo, hi = pretrain.object_ranges(task)
  n_obj = lo.shape[0]
  q = _qpos(256, 16 + 7 * n_obj, np.random.default_rng(0))
  moved = np.asarray(pretrain.move_objects(q, jax.random.PRNGKey(1), 1.0, lo, hi))
  pos = moved[:, 16:].reshape(256, n_obj, 7)
  assert np.all(pos[..., :2] >= lo[:, :2]) and np.all(pos[..., :2] <= hi[:, :2])
  assert np.all(pos[..., :2].std(0) > 0.2 * (hi - lo)[:, :2])  # spread over the range, not a point
  keep = np.ones(moved.shape[1], bool)
  for o in range(n_obj):
    keep[16 + 7 * o : 16 + 7 * o + 2] = False
  np.testing.assert_array_equal(moved[:, keep], q[:, keep])  # arms, heights, quaternions untouched
  np.testing.assert_array_equal(np.asarray(pretrain.move_objects(q, jax.random.PRNGKey(1), 0.0, lo, hi)), q)
  half = np.asarray(pretrain.move_objects(q, jax.random.PRNGKey(2), 0.5, lo, hi))
  share = np.mean(half[:, 16] != q[:, 16])
  assert 0.35 < share < 0.65


def test_scene_targets_hand_values():
  lo, hi = pretrain.object_ranges('insertion')
  frames = np.zeros((4, 30), np.float32)
  frames[:, :16] = np.arange(4)[:, None]  # arm joints 0, 1, 2, 3: mean 1.5, std sqrt(1.25)
  scale = pretrain.target_scale('insertion', frames)
  q = np.zeros((1, 30), np.float32)
  q[0, :16] = 1.5
  q[0, 16:19] = hi[0]  # peg at the top corner of its range: x, y -> +1, z = 0.05 -> (0.05-0.05)/0.05 = 0
  q[0, 23:26] = (lo[1] + hi[1]) / 2 + np.array([0, 0, 0.05])  # socket at the centre, lifted 5 cm
  t = np.asarray(pretrain.scene_targets(jnp.asarray(q), scale))
  assert t.shape == (1, 2 * 3 + 16) == (1, scale.dim)
  np.testing.assert_allclose(t[0, :6], [1, 1, 0, 0, 0, 1], atol=1e-5)
  np.testing.assert_allclose(t[0, 6:], 0.0, atol=1e-6)
  np.testing.assert_allclose(np.asarray(scale.arm_std), np.sqrt(1.25), rtol=1e-6)


def test_spatial_soft_argmax_finds_a_peak():
  """A single hot pixel of a one-channel map at row 1, col 3 of 3x4 -> (x, y) = (1, 0) in [-1, 1]."""
  feat = np.zeros((1, 3, 4, 1), np.float32)
  feat[0, 1, 3, 0] = 1.0
  head = pretrain.SpatialSoftArgmax(num_keypoints=1)
  params = {'params': {'keypoint_maps': {'kernel': jnp.full((1, 1), 50.0), 'bias': jnp.zeros((1,))}}}
  xy = np.asarray(head.apply(params, jnp.asarray(feat)))
  np.testing.assert_allclose(xy, [[1.0, 0.0]], atol=1e-4)


@pytest.mark.integration
def test_pretraining_learns_the_cube_position_and_loads_into_act(tmp_path):
  """On rendered frames the held-out cube error ends well below the constant guess; the .npz loads."""

  m = scene.make_model('transfer_cube')
  eps = []
  for i in range(10):
    q = np.tile(
      scene.start_qpos(m, np.array([[0.1, 0.5, 0.05, 1, 0, 0, 0]]))[None].astype(np.float32), (6, 1)
    )
    qpos14 = np.zeros((6, 14), np.float32)
    eps.append(
      {
        'qpos': qpos14,
        'qvel': qpos14,
        'action': qpos14,
        'physics_qpos': q,
        'reward': np.zeros(6, np.int32),
        'images': {},
        'metadata': {
          'task': 'transfer_cube',
          'seed': i,
          'episode_index': i,
          'init_object_poses': q[0, 16:23][None],
          'success': True,
          'strict_success': True,
          'max_reward': 4,
        },
      }
    )
  ds_dir = str(tmp_path / 'ds')
  ds_lib.write_dataset(ds_dir, 'transfer_cube', eps)
  config = tiny.get_config()
  config.data.image_height, config.data.image_width = 64, 80
  cfg = pretrain.default_config()
  cfg.steps, cfg.batch_size, cfg.lr, cfg.warmup_steps = 150, 16, 1e-3, 10
  cfg.move_prob, cfg.eval_every, cfg.log_every, cfg.eval_batches = 1.0, 150, 50, 2
  out = str(tmp_path / 'bb.npz')
  lines = []
  result = backbone_pretraining.run(config, cfg, ds_dir, out, log=lines.append)
  # every frame's cube is uniform over the 20 x 20 cm start square: guessing its centre is 7.65 cm off
  # on average (an untrained head starts further off); the images must bring it well below that
  assert result['val_at_start']['object_err_cm'] > 6.0
  assert result['val_at_end']['object_err_cm'] < 4.5, lines
  assert any('ETA' in l and 'steps/s' in l for l in lines)
  saved = json.load(open(str(tmp_path / 'bb.json')))
  assert saved['history'][-1]['step'] == 150 and saved['task'] == 'transfer_cube'
  assert os.path.getsize(str(tmp_path / 'bb.png')) > 1000
  # the file is a torchvision-layout state dict that config.backbone_weights puts into ACT
  sd = np.load(out)
  assert sd['conv1.weight'].shape == (64, 3, 7, 7) and 'layer4.1.bn2.running_var' in sd
  config.backbone_weights = out
  state = train_lib.create_train_state(config, jax.random.PRNGKey(0))
  np.testing.assert_array_equal(
    np.asarray(state.params['backbone']['conv1']['kernel']), sd['conv1.weight'].transpose(2, 3, 1, 0)
  )
  np.testing.assert_array_equal(
    np.asarray(state.model_state['frozen_bn']['backbone']['bn1']['mean']), sd['bn1.running_mean']
  )
  # a second run keeps the file; bad input is a clear error with exit code 2
  before = os.path.getmtime(out)
  assert backbone_pretraining.run(config, cfg, ds_dir, out, log=lines.append) is None and 'kept' in lines[-1]
  assert os.path.getmtime(out) == before
  r = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.pretrain_backbone',
      f'--dataset={ds_dir}',
      f'--out={tmp_path / "bb.pth"}',
    ],
    capture_output=True,
    text=True,
    timeout=300,
    cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
  )
  assert r.returncode == 2 and 'must name a .npz file' in r.stderr, r.stderr[-2000:]


def test_images_only_dataset_is_refused():
  data = data_lib.EpisodeData(
    qpos=np.zeros((1, 3, 14)),
    action=np.zeros((1, 3, 14)),
    lengths=np.array([3]),
    action_pad=np.zeros(14),
    images=np.zeros((1, 3, 1, 8, 8, 3), np.uint8),
  )
  with pytest.raises(ValueError, match='physics states'):
    pretrain.make_frame_sampler(data, 'transfer_cube', 0.5)


def test_bad_settings_are_refused():
  cfg = pretrain.default_config()
  cfg.move_prob = 1.5
  with pytest.raises(ValueError, match='move_prob'):
    pretrain.pretrain_backbone(None, cfg, None, None)
  cfg.move_prob, cfg.eval_every = 0.5, 0
  with pytest.raises(ValueError, match='eval_every'):
    pretrain.check_config(cfg)
  cfg.eval_every = 250
  cfg.move_prob, cfg.steps = 0.5, 0
  with pytest.raises(ValueError, match='steps'):
    pretrain.pretrain_backbone(None, cfg, None, None)
