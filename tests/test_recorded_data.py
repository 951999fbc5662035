"""Recorded demonstrations: hdf5 / LeRobot readers and writers, the host input pipeline, bad input."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from act_jax import data as data_lib
from act_jax import datasets
from act_jax import input_pipeline as ip
from act_jax import training
from act_jax.datasets import hdf5, lerobot
from envs_mjx import dataset as dataset_lib
from experiments.lib import cli
from experiments import export
from experiments.bench import data as bench_data
import test_train as tt  # stand-in model and config (tests only)

HW = (16, 24)  # even sides (yuv420p video)
CAMS = ('top', 'left_wrist')
# LeRobot images come back through a lossy codec (yuv420p, CRF 30, GOP 2: lerobot's defaults). On these
# smooth 16x24 test pictures the measured mean absolute error per pixel channel is 3.6 (of 255, max 30)
# with libsvtav1 (AV1, lerobot's encoder) and 6.7 (max 41) with libx264; the stated tolerances:
VIDEO_TOL = {'libsvtav1': (5.0, 48), 'libx264': (8.0, 64)}  # codec -> (mean, max) absolute error
VIDEO_MEAN_TOL, VIDEO_MAX_TOL = VIDEO_TOL[lerobot.pick_codec()]


def picture(t_len, seed, hw=HW):
  """(T, H, W, 3) uint8 smooth moving pattern (video codecs keep such pictures nearly intact)."""
  t = np.arange(t_len)[:, None, None, None]
  y = np.arange(hw[0])[None, :, None, None]
  x = np.arange(hw[1])[None, None, :, None]
  ch = np.arange(3)[None, None, None, :]
  v = 128 + 90 * np.sin(0.12 * y + 0.08 * x + 0.15 * t + 1.3 * ch + seed)
  return np.clip(v, 0, 255).astype(np.uint8)


def demo_episodes(lengths=(12, 15, 10, 13), cams=CAMS, hw=HW):
  """Episodes shaped as envs_mjx.collect writes them (cameras stored), of different lengths."""
  rng = np.random.default_rng(0)
  eps = []
  for i, t_len in enumerate(lengths):
    qpos = rng.normal(size=(t_len, 14)).astype(np.float32)
    eps.append(
      {
        'qpos': qpos,
        'qvel': rng.normal(size=(t_len, 14)).astype(np.float32),
        'physics_qpos': rng.normal(size=(t_len, 23)).astype(np.float32),
        'action': rng.normal(size=(t_len, 14)).astype(np.float32),
        'reward': np.zeros(t_len, np.int32),
        'images': {c: picture(t_len, 10 * i + j, hw) for j, c in enumerate(cams)},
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
  return eps


@pytest.fixture(scope='module')
def collected(tmp_path_factory):
  """A collected (TFDS) dataset with two stored cameras, and its episodes as read back."""
  out = str(tmp_path_factory.mktemp('demos'))
  dataset_lib.write_dataset(out, 'transfer_cube', demo_episodes(), cameras=CAMS)
  return out, dataset_lib.read_dataset(out).episodes


def _export(demos_dir, fmt, out, **kw):
  return export.run(demos_dir, fmt, CAMS, str(out), image_size=HW, log=lambda *a, **k: None, **kw)


def test_demos_to_hdf5_read_back_bit_for_bit(collected, tmp_path):
  src_dir, src = collected
  _export(src_dir, 'hdf5', tmp_path / 'h5')
  assert datasets.detect_format(str(tmp_path / 'h5')) == 'hdf5'
  ds = datasets.open_dataset(str(tmp_path / 'h5'))
  assert (ds.format, ds.version, ds.sim, ds.task) == ('hdf5', 'act', True, 'transfer_cube')
  assert ds.cameras == tuple(sorted(CAMS)) and ds.image_size == HW and len(ds) == len(src)
  for a, b in zip(src, ds.episodes):
    for k in ('qpos', 'qvel', 'action'):
      assert b[k].dtype == np.float32 and np.array_equal(a[k], b[k]), k
    for c in CAMS:
      assert np.array_equal(a['images'][c], np.asarray(b['images'][c])), c
      assert np.array_equal(a['images'][c][3], b['images'][c][3])  # one frame, read on its own
  # the file is the original's layout (what tonyzhaozh/act utils.py reads)
  with h5py.File(str(tmp_path / 'h5' / 'episode_1.hdf5'), 'r') as root:
    assert root.attrs['sim'] and root['/observations/qpos'].dtype == np.float32
    assert root['/observations/images/top'].shape == (15, *HW, 3) and root[
      '/observations/images/top'
    ].chunks == (1, *HW, 3)
    assert root['/action'].shape == (15, 14)
  assert json.load(open(tmp_path / 'h5' / 'export.json'))['lengths'] == [12, 15, 10, 13]
  assert not os.path.exists(tmp_path / 'h5' / hdf5.EXPORT_PROGRESS)


def test_export_resumes_and_refuses_a_complete_folder(collected, tmp_path):
  src_dir, src = collected
  out = tmp_path / 'h5'
  _export(src_dir, 'hdf5', out)
  # an interrupted export: progress file back, one episode missing, a temporary file left over
  settings = dict(json.load(open(out / 'export.json')))
  for k in ('task', 'lengths', 'layout'):
    settings.pop(k)
  json.dump(settings, open(out / hdf5.EXPORT_PROGRESS, 'w'))
  os.remove(out / 'episode_2.hdf5')
  open(out / '.episode_2.hdf5.tmp', 'w').write('half')
  with pytest.raises(ValueError, match='interrupted'):
    datasets.open_dataset(str(out))
  summary = _export(src_dir, 'hdf5', out)
  assert summary['written_this_call'] == 1
  ds = datasets.open_dataset(str(out))
  assert np.array_equal(np.asarray(ds.episodes[2]['images']['top']), src[2]['images']['top'])
  with pytest.raises(FileExistsError, match='complete export'):
    _export(src_dir, 'hdf5', out)


def test_demos_to_lerobot_v3_read_back_within_codec_tolerance(collected, tmp_path):
  src_dir, src = collected
  root = tmp_path / 'lr'
  _export(src_dir, 'lerobot', root)
  assert datasets.detect_format(str(root)) == 'lerobot'
  info = json.load(open(root / 'meta' / 'info.json'))
  assert info['codebase_version'] == 'v3.0' and info['total_frames'] == 50 and info['fps'] == 50
  assert info['features']['observation.images.top']['shape'] == [*HW, 3]
  ds = datasets.open_dataset(str(root))
  assert (ds.format, ds.version, ds.task, ds.fps) == ('lerobot', 'v3.0', 'transfer_cube', 50.0)
  errs = []
  for a, b in zip(src, ds.episodes):
    for k in ('qpos', 'qvel', 'action'):
      assert np.array_equal(a[k], b[k]), k
    for c in CAMS:
      got = np.asarray(b['images'][c]).astype(int)
      d = np.abs(got - a['images'][c])
      errs.append(d.mean())
      assert d.max() <= VIDEO_MAX_TOL
      assert np.array_equal(b['images'][c][7], got[7])  # random access decodes the same frame
  assert max(errs) <= VIDEO_MEAN_TOL, errs


def test_lerobot_v21_layout_is_read(tmp_path):
  """A v2.1 root (one parquet and one mp4 per episode, jsonl metadata), built here by hand."""
  root = tmp_path / 'v21'
  eps = demo_episodes(lengths=(9, 11), cams=('top',))
  codec = lerobot.pick_codec()
  for e, ep in enumerate(eps):
    t = len(ep['action'])
    os.makedirs(root / 'data' / 'chunk-000', exist_ok=True)
    os.makedirs(root / 'videos' / 'chunk-000' / 'observation.images.top', exist_ok=True)
    lerobot.encode_video(
      str(root / 'videos/chunk-000/observation.images.top' / f'episode_{e:06d}.mp4'),
      ep['images']['top'],
      50,
      codec,
    )
    table = pa.table(
      {
        'observation.state': [list(r) for r in ep['qpos']],
        'action': [list(r) for r in ep['action']],
        'timestamp': np.arange(t, dtype=np.float32) / 50,
        'frame_index': np.arange(t),
        'episode_index': np.full(t, e),
        'index': np.arange(t) + 9 * e,
        'task_index': np.zeros(t, np.int64),
      }
    )
    pq.write_table(table, str(root / 'data' / 'chunk-000' / f'episode_{e:06d}.parquet'))
  os.makedirs(root / 'meta')
  info = {
    'codebase_version': 'v2.1',
    'fps': 50,
    'chunks_size': 1000,
    'total_episodes': 2,
    'data_path': 'data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet',
    'video_path': 'videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4',
    'features': {
      'observation.state': {'dtype': 'float32', 'shape': [14]},
      'action': {'dtype': 'float32', 'shape': [14]},
      'observation.images.top': {
        'dtype': 'video',
        'shape': [*HW, 3],
        'names': ['height', 'width', 'channels'],
      },
    },
  }
  json.dump(info, open(root / 'meta' / 'info.json', 'w'))
  with open(root / 'meta' / 'episodes.jsonl', 'w') as f:
    for e, ep in enumerate(eps):
      f.write(json.dumps({'episode_index': e, 'tasks': ['fold'], 'length': len(ep['action'])}) + '\n')
  open(root / 'meta' / 'tasks.jsonl', 'w').write(json.dumps({'task_index': 0, 'task': 'fold'}) + '\n')
  ds = datasets.open_dataset(str(root))
  assert (ds.version, ds.task, ds.cameras, [len(e['qpos']) for e in ds.episodes]) == (
    'v2.1',
    'fold',
    ('top',),
    [9, 11],
  )
  for a, b in zip(eps, ds.episodes):
    assert np.array_equal(a['qpos'], b['qpos'])
    assert np.abs(np.asarray(b['images']['top']).astype(int) - a['images']['top']).mean() <= VIDEO_MEAN_TOL


def test_compressed_hdf5_is_decoded_as_act_plus_plus_does(tmp_path):
  """JPEG rows zero-padded to the longest, /compress_len, attrs['compress']; decoded to the recorded
  channel order (cv2.imencode reads the array as BGR and cv2.imdecode gives it back as it was)."""
  frames = picture(6, 3)
  rows = []
  for f in frames:  # what cv2.imencode('.jpg', f, quality 50) stores: the JPEG of f read as BGR
    buf = io.BytesIO()
    Image.fromarray(f[..., ::-1]).save(buf, format='JPEG', quality=50)
    rows.append(np.frombuffer(buf.getvalue(), np.uint8))
  pad = max(len(r) for r in rows)
  path = str(tmp_path / 'episode_0.hdf5')
  with h5py.File(path, 'w') as root:
    root.attrs['sim'] = False
    root.attrs['compress'] = True
    img = root.create_dataset('/observations/images/cam_high', (6, pad), dtype='uint8')
    for t, r in enumerate(rows):
      img[t, : len(r)] = r
    root.create_dataset('compress_len', data=np.array([[len(r) for r in rows]], np.float32))
    for k in ('/observations/qpos', '/observations/qvel', '/action'):
      root.create_dataset(k, data=np.zeros((6, 14), np.float32))
  ep = hdf5.read_episode(path)
  got = np.asarray(ep['images']['cam_high'])
  assert got.shape == (6, *HW, 3) and ep['sim'] is False
  for t in range(6):
    with Image.open(io.BytesIO(rows[t].tobytes())) as im:  # the JPEG's own decode, flipped back to BGR
      assert np.array_equal(got[t], np.asarray(im.convert('RGB'))[..., ::-1])
  assert np.abs(got.astype(int) - frames).mean() < 4  # and it is the recorded picture, channels in order
  assert np.abs(got.astype(int) - frames[..., ::-1]).mean() > 20


def _original_getitem(qpos, action, is_sim, start_ts, stats):
  """tonyzhaozh/act utils.py EpisodicDataset.__getitem__ for one episode and a given start_ts (numpy)."""
  episode_len = action.shape[0]
  q = qpos[start_ts]
  if is_sim:
    act = action[start_ts:]
    action_len = episode_len - start_ts
  else:
    act = action[max(0, start_ts - 1) :]
    action_len = episode_len - max(0, start_ts - 1)
  padded = np.zeros(action.shape, np.float32)
  padded[:action_len] = act
  is_pad = np.zeros(episode_len)
  is_pad[action_len:] = 1
  padded = (padded - stats.action_mean) / stats.action_std
  q = (q - stats.qpos_mean) / stats.qpos_std
  return q, padded, is_pad.astype(bool)


@pytest.mark.parametrize('sim', [True, False])
def test_sampling_equals_the_original_formula(sim):
  t_len, k = 9, 4
  qpos = np.arange(t_len * 14, dtype=np.float32).reshape(t_len, 14) / 10
  action = -np.arange(t_len * 14, dtype=np.float32).reshape(t_len, 14) / 7
  ep = {'qpos': qpos, 'action': action, 'sim': sim, 'images': {}}
  stats = data_lib.compute_norm_stats([ep])
  data = ip.host_episodes([ep], stats, ())
  for t in range(t_len):
    item = ip.make_sample(data, 0, t, k)
    q, a, pad = _original_getitem(qpos, action, sim, t, stats)
    np.testing.assert_allclose(item['qpos'], q, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(item['actions'], a[:k], rtol=1e-6, atol=1e-6)
    assert np.array_equal(item['is_pad'], pad[:k])
  # start_ts uniform over the episode and every episode once per epoch
  lengths = np.array([5, 7, 3])
  draws = [ip.sample_index(g, 1, lengths) for g in range(3 * 600)]
  for epoch in range(600):
    assert sorted(e for e, _ in draws[3 * epoch : 3 * epoch + 3]) == [0, 1, 2]
  ts = np.array([t for e, t in draws if e == 1])
  assert ts.min() == 0 and ts.max() == 6 and np.abs(np.bincount(ts) / len(ts) - 1 / 7).max() < 0.05


def _in_memory_reference(episodes, stats, cams, seed, b, k, step):
  """Batch `step` from fully loaded arrays (act_jax.data.stack_episodes) and the same sample indices."""
  arr = data_lib.stack_episodes(episodes, stats, image_source='images', cameras=cams)
  qpos, act, lengths, pad = map(np.asarray, (arr.qpos, arr.action, arr.lengths, arr.action_pad))
  out = {'qpos': [], 'actions': [], 'is_pad': [], 'images': []}
  for g in range(step * b, step * b + b):
    e, t = ip.sample_index(g, seed, lengths)
    idx = t + np.arange(k)
    valid = idx < lengths[e]
    out['qpos'].append(qpos[e, t])
    out['actions'].append(np.where(valid[:, None], act[e, np.minimum(idx, act.shape[1] - 1)], pad))
    out['is_pad'].append(~valid)
    out['images'].append(np.asarray(arr.images[e, t]))
  return {key: np.stack(v) for key, v in out.items()}


@pytest.mark.parametrize('workers', [0, 1])
def test_input_pipeline_batches_equal_the_in_memory_reference(collected, tmp_path, workers):
  src_dir, src = collected
  _export(src_dir, 'hdf5', tmp_path / 'h5')
  ds = datasets.open_dataset(str(tmp_path / 'h5'))
  loaded = ip.load_recorded_data(ds, cameras=CAMS, image_size=HW, chunk_size=6, seed=0, train_ratio=0.75)
  stats = loaded.stats
  train_eps = [src[i] for i in loaded.train_ids]
  opts = ip.PipelineOptions(workers=workers, threads=2, prefetch=2)
  it = ip.batches(loaded.train, seed=5, batch_size=4, chunk_size=6, first_step=2, last_step=5, options=opts)
  got = list(it)
  assert len(got) == 3
  for i, batch in enumerate(got):
    ref = _in_memory_reference(train_eps, stats, CAMS, 5, 4, 6, 2 + i)
    assert batch['images'].dtype == np.uint8 and batch['images'].shape == (4, 2, *HW, 3)
    for key in ref:
      assert np.array_equal(batch[key], ref[key]), key


def test_train_from_an_hdf5_folder(collected, tmp_path):
  src_dir, _ = collected
  _export(src_dir, 'hdf5', tmp_path / 'h5')
  cfg = tt.tiny_config(num_steps=4)
  with cfg.unlocked():
    cfg.model.camera_names = CAMS
    cfg.data.image_height, cfg.data.image_width = HW
    cfg.data.loader_workers = 0
    cfg.log_every = cfg.eval_every = cfg.checkpoint_every = 2
    cfg.num_val_batches = 1
  kw = dict(model=tt.TinyACT(cfg.model), loss_fn=tt.tiny_loss, progress=False)
  wd = str(tmp_path / 'wd')
  s = training.train_and_evaluate(cfg, str(tmp_path / 'h5'), wd, **kw)
  assert s['final_step'] == 4 and np.isfinite(s['best_val_loss'])
  rows = [json.loads(line) for line in open(os.path.join(wd, 'metrics.jsonl'))]
  assert any('train/data_wait_frac' in r for r in rows)
  # the config's cameras must be recorded ones
  bad = tt.tiny_config(num_steps=4)
  with bad.unlocked():
    bad.model.camera_names = ('cam_high',)
    bad.data.image_height, bad.data.image_width = HW
  with pytest.raises(ValueError, match='cam_high'):
    training.train_and_evaluate(
      bad, str(tmp_path / 'h5'), str(tmp_path / 'wd2'), **dict(kw, model=tt.TinyACT(bad.model))
    )


# --------------------------------------------------------------------------- bad input


def _h5(path, t_q=5, t_a=5, cams=('top',), drop=()):
  with h5py.File(path, 'w') as root:
    root.attrs['sim'] = True
    for k, t in (('/observations/qpos', t_q), ('/observations/qvel', t_q), ('/action', t_a)):
      if k not in drop:
        root.create_dataset(k, data=np.zeros((t, 14), np.float32))
    for c in cams:
      root.create_dataset(f'/observations/images/{c}', data=np.zeros((t_q, *HW, 3), np.uint8))


def test_bad_hdf5_inputs_name_the_file_and_the_fault(tmp_path):
  d = tmp_path / 'notH5'
  d.mkdir()
  (d / 'episode_0.hdf5').write_text('not an hdf5 file')
  with pytest.raises(ValueError, match=r'episode_0\.hdf5: not a readable HDF5 file'):
    datasets.open_dataset(str(d))
  d = tmp_path / 'missing'
  d.mkdir()
  _h5(str(d / 'episode_0.hdf5'), drop=('/action',))
  with pytest.raises(ValueError, match=r"episode_0\.hdf5: no '/action' dataset"):
    datasets.open_dataset(str(d))
  d = tmp_path / 'cams'
  d.mkdir()
  _h5(str(d / 'episode_0.hdf5'), cams=('top',))
  _h5(str(d / 'episode_1.hdf5'), cams=('top', 'angle'))
  with pytest.raises(ValueError, match=r"episode_1\.hdf5: cameras \['angle', 'top'\] differ"):
    datasets.open_dataset(str(d))
  d = tmp_path / 'len'
  d.mkdir()
  _h5(str(d / 'episode_0.hdf5'), t_q=5, t_a=4)
  with pytest.raises(ValueError, match=r'episode_0\.hdf5: qpos has 5 steps but action has 4'):
    datasets.open_dataset(str(d))


def test_bad_lerobot_inputs_name_the_file_and_the_fault(collected, tmp_path):
  src_dir, _ = collected
  root = tmp_path / 'lr'
  _export(src_dir, 'lerobot', root)
  info_path = root / 'meta' / 'info.json'
  info = json.load(open(info_path))
  json.dump(dict(info, codebase_version='v1.6'), open(info_path, 'w'))
  with pytest.raises(ValueError, match=r"info\.json: codebase_version 'v1\.6' is not one"):
    datasets.open_dataset(str(root))
  json.dump(info, open(info_path, 'w'))
  # a video shorter than its parquet: episode 1's top camera cut to 6 of its 15 frames
  vpath = root / 'videos' / 'observation.images.top' / 'chunk-000' / 'file-001.mp4'
  lerobot.encode_video(str(vpath), picture(6, 0), 50, lerobot.pick_codec())
  with pytest.raises(
    ValueError, match=r'file-001\.mp4: the video ends at 0\.1000 s \(6 frames\).*shorter than its parquet'
  ):
    datasets.open_dataset(str(root))


def test_train_cli_reports_bad_input_as_one_error_line(tmp_path):
  d = tmp_path / 'bad'
  d.mkdir()
  (d / 'episode_0.hdf5').write_text('x')
  r = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.train',
      f'--dataset={d}',
      f'--workdir={tmp_path / "wd"}',
      '--config=experiments/configs/tiny.py',
    ],
    capture_output=True,
    text=True,
    cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
  )
  assert r.returncode == 2
  lines = r.stderr.strip().splitlines()
  assert lines[-1].startswith('error: ') and 'episode_0.hdf5: not a readable HDF5 file' in lines[-1]


def test_lerobot_pipeline_with_threads_decodes_the_same_frames(collected, tmp_path):
  """Several read threads decode videos at once (each thread its own decoder): same batches as reading
  one sample at a time without grain."""
  src_dir, _ = collected
  _export(src_dir, 'lerobot', tmp_path / 'lr')
  ds = datasets.open_dataset(str(tmp_path / 'lr'))
  loaded = ip.load_recorded_data(ds, cameras=CAMS, image_size=HW, chunk_size=6, seed=0, train_ratio=0.75)
  opts = ip.PipelineOptions(workers=0, threads=4, prefetch=4)
  got = list(
    ip.batches(loaded.train, seed=2, batch_size=4, chunk_size=6, first_step=0, last_step=4, options=opts)
  )
  for step, batch in enumerate(got):
    ref = ip.reference_batch(loaded.train, seed=2, batch_size=4, chunk_size=6, step=step)
    for key in ref:
      assert np.array_equal(batch[key], ref[key]), key


def test_bench_data_writes_a_row_per_format_cameras_and_workers(tmp_path):
  out = str(tmp_path / 'rows.json')
  cli.call(
    bench_data,
    ['--make=hdf5,lerobot', '--episodes=2', '--length=12', '--image_size=16x24', '--cameras=1,2']
    + ['--workers=0', '--batches=2', '--batch_size=2', '--train_steps=0', f'--out={out}'],
  )
  rows = json.load(open(out))
  assert [(r['format'], r['cameras'], r['workers']) for r in rows] == [
    ('hdf5 act', 1, 0),
    ('hdf5 act', 2, 0),
    ('lerobot v3.0', 1, 0),
    ('lerobot v3.0', 2, 0),
  ]
  assert all(r['samples_per_s'] > 0 for r in rows)
