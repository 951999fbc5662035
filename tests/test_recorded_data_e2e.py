"""End to end on recorded data: collect with 3 cameras stored -> export hdf5 -> train from the hdf5 folder
with the sim 3-camera config -> evaluate in MJX. Tiny sizes; minutes on the 2-core CPU box."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from act_jax import datasets
from envs_mjx import collection
from envs_mjx import dataset as dataset_lib
from envs_mjx import registry, render
from experiments import export
from experiments.configs import sim_3cam

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HW = (32, 40)


def _cli(*args):
  env = dict(os.environ, PYTHONPATH=ROOT)
  r = subprocess.run([sys.executable, '-m', *args], cwd=ROOT, env=env, capture_output=True, text=True)
  assert r.returncode == 0, r.stderr[-3000:]
  return r


@pytest.mark.integration
def test_collect_export_hdf5_train_evaluate_three_cameras(tmp_path):
  cams = sim_3cam.CAMERAS
  demos, h5, wd = str(tmp_path / 'demos'), str(tmp_path / 'h5'), str(tmp_path / 'wd')
  collection.run('transfer_cube', 2, 2, demos, cameras=cams, image_size=HW, log=lambda *a, **k: None)
  export.run(demos, 'hdf5', cams, h5, image_size=HW, log=lambda *a, **k: None)
  ds = datasets.open_dataset(h5)
  assert ds.cameras == tuple(sorted(cams)) and len(ds) == 2 and ds.image_size == HW
  overrides = [
    '--config.model.hidden_dim=16',
    '--config.model.nheads=2',
    '--config.model.dim_feedforward=32',
    '--config.model.enc_layers=1',
    '--config.model.dec_layers=1',
    '--config.model.cvae_enc_layers=1',
    '--config.model.chunk_size=5',
    '--config.model.latent_dim=4',
    f'--config.data.image_height={HW[0]}',
    f'--config.data.image_width={HW[1]}',
    '--config.data.train_ratio=0.5',
    '--config.data.loader_workers=1',
    '--config.batch_size=2',
    '--config.val_batch_size=2',
    '--config.num_val_batches=1',
    '--config.num_steps=4',
    '--config.log_every=2',
    '--config.eval_every=2',
    '--config.checkpoint_every=2',
  ]
  _cli(
    'experiments.train',
    f'--dataset={h5}',
    f'--workdir={wd}',
    '--config=experiments/configs/sim_3cam.py',
    '--noprogress',
    *overrides,
  )
  summary = json.load(open(os.path.join(wd, 'summary.json')))
  assert summary['final_step'] == 4 and summary['complete']
  meta_cfg = json.load(open(os.path.join(wd, 'config.json')))
  assert tuple(meta_cfg['model']['camera_names']) == cams
  out = str(tmp_path / 'eval')
  _cli(
    'experiments.eval',
    f'--workdir={wd}',
    '--num_envs=2',
    '--group_size=2',
    '--episode_len=20',
    '--num_videos=0',
    f'--out={out}',
    '--quiet',
  )
  res = json.load(open(os.path.join(out, 'results.json')))
  assert '"trials": 2' in json.dumps(res)  # both episodes evaluated in MJX


@pytest.mark.integration
def test_export_renders_state_only_demos_as_envs_mjx_render_does(tmp_path):
  """A dataset without stored images: the exported frames are envs_mjx.render's pictures of its states."""
  mx = registry.make('transfer_cube', 'joint').mjx_model
  rng = np.random.default_rng(0)
  eps = []
  for i in range(2):
    t_len = 6
    pq = np.repeat(np.asarray(mx.qpos0, np.float32)[None], t_len, 0)
    pq[:, :6] += rng.normal(0, 0.2, (t_len, 6)).astype(np.float32)  # left arm moves
    qpos = rng.normal(size=(t_len, 14)).astype(np.float32)
    eps.append(
      {
        'qpos': qpos,
        'qvel': np.zeros_like(qpos),
        'physics_qpos': pq,
        'action': qpos,
        'reward': np.zeros(t_len, np.int32),
        'images': {},
        'metadata': {
          'task': 'transfer_cube',
          'seed': 0,
          'episode_index': i,
          'init_object_poses': np.zeros((1, 7), np.float32),
          'success': True,
          'strict_success': True,
          'max_reward': 4,
        },
      }
    )
  demos = str(tmp_path / 'demos')
  dataset_lib.write_dataset(demos, 'transfer_cube', eps)
  export.run(demos, 'hdf5', ('top',), str(tmp_path / 'h5'), image_size=(24, 32), log=lambda *a, **k: None)
  ds = datasets.open_dataset(str(tmp_path / 'h5'))
  one = jax.jit(lambda q: render.render_qpos(mx, q, 'top', 24, 32))
  for ep, src in zip(ds.episodes, eps):
    for t in (0, 5):
      assert np.array_equal(ep['images']['top'][t], np.asarray(one(src['physics_qpos'][t])))
