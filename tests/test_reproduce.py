"""The whole pipeline (experiments.reproduce) end to end on CPU with the tiny preset."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from act_jax import pretrain
from envs_mjx import dataset as ds_lib
from envs_mjx import scene
from experiments.lib import pipeline
from experiments.configs import tiny

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tiny_config():
  c = tiny.get_config()
  c.num_steps = 20
  c.log_every = 5
  c.eval_every = 10
  c.checkpoint_every = 10
  c.num_val_batches = 1
  c.tensorboard = False
  return c


@pytest.mark.integration
def test_pipeline_end_to_end_and_rerun_skips(tmp_path):
  wd = str(tmp_path / 'cube')
  kw = dict(
    num_episodes=4,
    collect_envs=8,
    eval_envs=3,
    eval_group_size=2,
    eval_episode_len=12,
    num_videos=1,
    video_size='32x40',
    progress=False,
  )
  # A call capped at 10 training steps stops after training and says so.
  out = pipeline.reproduce(_tiny_config(), 'transfer_cube', wd, max_train_steps=10, **kw)
  assert out['status'] == 'paused' and out['report'] is None
  stages = json.load(open(os.path.join(wd, 'stages.json')))
  assert stages['collect']['status'] == 'done' and stages['train']['status'] == 'paused'
  assert stages['train']['final_step'] == 10 and not os.path.exists(os.path.join(wd, 'eval'))

  out = pipeline.reproduce(_tiny_config(), 'transfer_cube', wd, **kw)
  assert out['status'] == 'done'
  report = json.load(open(os.path.join(wd, 'report.json')))
  assert report['task'] == 'transfer_cube' and report['published_success'] == 0.90
  assert report['train']['final_step'] == 20 and report['train']['complete']
  assert set(report['eval']) == {'temporal_agg', 'open_loop'}
  for mode, r in report['eval'].items():
    assert r['mode'] == mode and r['num_envs'] == 3 and r['chunk_size'] == 20
    for metric in ('success', 'strict_success'):
      s = r[metric]
      assert s['trials'] == 3 and 0 <= s['successes'] <= 3
      assert 0.0 <= s['ci95'][0] <= s['rate'] <= s['ci95'][1] <= 1.0
    assert set(r['reward_at_least']) == {'0', '1', '2', '3', '4'}
    assert r['timing']['env_steps_per_s'] > 0
    assert os.path.exists(os.path.join(wd, 'eval', mode, 'results.json'))
    assert any(f.endswith('.mp4') for f in os.listdir(os.path.join(wd, 'eval', mode)))
  st = report['stages']
  assert st['train']['status'] == 'done' and st['train']['invocations'] == 2
  assert st['collect']['invocations'] == 1 and st['collect']['wall_s'] > 0
  assert st['eval_temporal_agg']['status'] == 'done' and st['eval_open_loop']['status'] == 'done'
  md = open(os.path.join(wd, 'report.md')).read()
  assert '| temporal_agg | 3 |' in md and '| open_loop | 3 |' in md and 'Published' in md
  assert os.path.exists(os.path.join(wd, 'train', 'loss_curves.png'))
  # the inference-mode L1 by horizon band reaches the report (chunk 20: all three bands exist)
  lv = report['train']['last_val']
  assert {f'prior_l1_{b}' for b in ('near', 'mid', 'far')} <= set(lv) and lv['prior_l1_far'] > 0
  assert (
    f"by horizon (near [0, 0.1 K), mid [0.1 K, 0.5 K), far [0.5 K, K)): near {lv['prior_l1_near']:.4f}" in md
  )
  for mode in ('temporal_agg', 'open_loop'):
    fm = report['failure_map'][mode]
    assert fm['envs'] == 3 and fm['demos'] == 3 and fm['demos_are'] == 'training split'
    assert sum(row['envs'] for row in fm['by_nearest_demo_distance']) == 3
    cells = fm['by_object'][0]['by_cell']  # the 3 x 3 cells partition the envs and the training demos
    assert sum(c['envs'] for c in cells) == 3 and sum(c['demos'] for c in cells) == 3
    assert os.path.exists(os.path.join(wd, 'eval', mode, 'failure_map.png'))
    assert f'Success by start cell, {mode}, object 0' in md
  assert 'nearest training demo' in md
  # Both modes ran the same 3 starts: the env-by-env comparison agrees with each mode's own count.
  pm = report['paired']['paper_metric']
  modes = list(report['eval'])
  assert (
    report['paired']['paired_envs'] == 3 and pm['both'] + pm['a_only'] + pm['b_only'] + pm['neither'] == 3
  )
  assert pm['both'] + pm['a_only'] == report['eval'][modes[0]]['success']['successes']
  assert pm['both'] + pm['b_only'] == report['eval'][modes[1]]['success']['successes']
  assert 'Env by env over the same 3 starts' in md and os.path.exists(os.path.join(wd, 'eval', 'compare.png'))

  # Rerunning the finished pipeline trains no further and reuses the evaluations.
  before = os.path.getmtime(os.path.join(wd, 'eval', 'open_loop', 'results.json'))
  out = pipeline.reproduce(_tiny_config(), 'transfer_cube', wd, **kw)
  assert out['status'] == 'done' and out['report']['train']['final_step'] == 20
  assert os.path.getmtime(os.path.join(wd, 'eval', 'open_loop', 'results.json')) == before
  assert json.load(open(os.path.join(wd, 'stages.json')))['collect']['invocations'] == 1
  assert 'the temporal ensemble with m = 0.01' in open(os.path.join(wd, 'report.md')).read()

  # Another ensemble m re-evaluates temporal_agg only; the open-loop results stay.
  te_path = os.path.join(wd, 'eval', 'temporal_agg', 'results.json')
  out = pipeline.reproduce(
    _tiny_config(), 'transfer_cube', wd, stages=('eval', 'report'), ensemble_m=0.5, **kw
  )
  assert out['status'] == 'done' and out['report']['eval']['temporal_agg']['ensemble_m'] == 0.5
  assert json.load(open(te_path))['ensemble_m'] == 0.5
  assert os.path.getmtime(os.path.join(wd, 'eval', 'open_loop', 'results.json')) == before
  assert 'the temporal ensemble with m = 0.5' in open(os.path.join(wd, 'report.md')).read()


def test_bad_input_is_a_clear_error(tmp_path):
  with pytest.raises(ValueError, match='unknown stage'):
    pipeline.reproduce(_tiny_config(), 'transfer_cube', str(tmp_path), stages=('collect', 'fly'))
  with pytest.raises(ValueError, match='unknown eval mode'):
    pipeline.reproduce(_tiny_config(), 'transfer_cube', str(tmp_path), eval_modes=('sometimes',))
  with pytest.raises(ValueError, match='task'):
    pipeline.reproduce(_tiny_config(), 'juggling', str(tmp_path))
  with pytest.raises(ValueError, match='pretrain_steps must be'):
    pipeline.reproduce(_tiny_config(), 'transfer_cube', str(tmp_path), pretrain_steps=-1)
  both = _tiny_config()
  both.backbone_weights = str(tmp_path / 'imagenet.pth')
  with pytest.raises(ValueError, match='both choose the starting backbone'):
    pipeline.reproduce(both, 'transfer_cube', str(tmp_path), pretrain_steps=10)
  with pytest.raises(ValueError, match='run the pretrain stage first'):  # train alone, nothing pretrained
    pipeline.reproduce(_tiny_config(), 'transfer_cube', str(tmp_path), stages=('train',), pretrain_steps=10)
  r = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.reproduce',
      '--pipeline.stages=fly',
      f'--pipeline.workdir={tmp_path}/w',
    ],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 2 and 'unknown stage' in r.stderr
  # the pretraining settings are flags of the pipeline too, checked before any stage runs
  r = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.reproduce',
      '--pipeline.pretrain_steps=5',
      '--pipeline.pretrain.move_prob=1.5',
      f'--pipeline.workdir={tmp_path}/w',
    ],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 2 and 'move_prob must be in [0, 1]' in r.stderr, r.stderr[-2000:]


@pytest.mark.integration
def test_pretrain_stage_feeds_the_training_backbone(tmp_path):
  """--pretrain_steps: WORKDIR/backbone.npz is made once and the train stage starts from it."""

  m = scene.make_model('transfer_cube')
  eps = []
  for i in range(5):
    q = np.tile(
      scene.start_qpos(m, np.array([[0.05 * (i % 4), 0.45 + 0.03 * i, 0.05, 1, 0, 0, 0]]))[None], (24, 1)
    ).astype(np.float32)
    z = np.zeros((24, 14), np.float32)
    eps.append(
      {
        'qpos': z,
        'qvel': z,
        'action': z,
        'physics_qpos': q,
        'reward': np.zeros(24, np.int32),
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
  wd = str(tmp_path / 'w')
  config = _tiny_config()
  config.num_steps = 2
  pcfg = pretrain.default_config()
  pcfg.batch_size, pcfg.eval_every, pcfg.log_every, pcfg.eval_batches, pcfg.calibration_frames = 4, 2, 1, 1, 8
  run = lambda: pipeline.reproduce(
    config,
    'transfer_cube',
    wd,
    stages=('pretrain', 'train', 'report'),
    dataset=ds_dir,
    pretrain_steps=2,
    pretrain_config=pcfg,
    progress=False,
  )
  assert run()['status'] == 'done'
  npz = os.path.join(wd, 'backbone.npz')
  assert os.path.exists(npz) and os.path.exists(os.path.join(wd, 'backbone.json'))
  saved = json.load(open(os.path.join(wd, 'train', 'config.json')))
  assert saved['backbone_weights'] == npz and config.backbone_weights == ''  # the caller's config untouched
  st = json.load(open(os.path.join(wd, 'stages.json')))
  assert st['pretrain']['status'] == 'done' and st['pretrain']['steps'] == 2
  assert 'Backbone: sim-supervised pretraining (2 steps' in open(os.path.join(wd, 'report.md')).read()
  before = os.path.getmtime(npz)
  run()  # a rerun keeps the pretrained file and the finished training
  assert os.path.getmtime(npz) == before
  assert json.load(open(os.path.join(wd, 'stages.json')))['pretrain']['invocations'] == 1


def test_stage_logs_of_side_by_side_invocations_keep_each_others_stages(tmp_path):
  """Two invocations on one workdir (the two evaluation modes run at once) each open stages.json
  before the other writes; neither record may drop the other's stage."""
  first = pipeline.StageLog(str(tmp_path))
  second = pipeline.StageLog(str(tmp_path))
  first.record('eval_open_loop', 'done', 70.0)
  second.record('eval_temporal_agg', 'done', 300.0)
  second.record('eval_temporal_agg', 'done', 5.0)
  with open(tmp_path / 'stages.json') as f:
    data = json.load(f)
  assert data['eval_open_loop'] == {'wall_s': 70.0, 'invocations': 1, 'status': 'done'}
  assert data['eval_temporal_agg'] == {'wall_s': 305.0, 'invocations': 2, 'status': 'done'}
  assert pipeline.StageLog(str(tmp_path)).status('eval_open_loop') == 'done'


def test_backbone_line_names_where_the_backbone_started(tmp_path):
  """The report says which backbone training started from: the pipeline's own pretraining, a
  pretrained file shared by an ablation (read from its OUT.json), another file, or random init."""
  train_dir = tmp_path / 'train'
  train_dir.mkdir()

  def write_config(weights, cameras=('top',)):
    (train_dir / 'config.json').write_text(
      json.dumps({'backbone_weights': weights, 'model': {'camera_names': list(cameras)}})
    )

  write_config('')
  assert pipeline.backbone_line(None, str(train_dir)).startswith('Backbone: random init')
  stage = {'steps': 2, 'object_err_cm': 1.234}
  write_config(str(tmp_path / 'w' / 'backbone.npz'))
  assert pipeline.backbone_line(stage, str(train_dir)).startswith(
    'Backbone: sim-supervised pretraining (2 steps, held-out object error 1.23 cm'
  )
  shared = tmp_path / 'ab' / 'backbone.npz'
  shared.parent.mkdir()
  write_config(str(shared))
  assert pipeline.backbone_line(None, str(train_dir)) == (
    f'Backbone: loaded from {shared} (config.backbone_weights).'
  )  # no summary beside it
  (tmp_path / 'ab' / 'backbone.json').write_text(
    json.dumps({'steps': 4000, 'val_at_end': {'object_err_cm': 0.9379, 'arm_err': 0.01}})
  )
  assert pipeline.backbone_line(None, str(train_dir)).startswith(
    f'Backbone: sim-supervised pretraining shared from {shared} (4000 steps, held-out object error 0.94 cm'
  )
  write_config('', cameras=())
  assert pipeline.backbone_line(None, str(train_dir)) is None  # a state-only policy
