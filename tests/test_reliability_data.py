"""Reliability of the data commands (issue 52): interrupted dataset writes resume, non-finite values are
refused when a dataset is read (every format), a refused collect leaves the folder as it was, killed
renders leave no temporaries for good, and the messages name files and say what to do."""

from __future__ import annotations

import errno
import importlib
import os
import subprocess
import sys
import textwrap
import time
import types

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from act_jax import data as data_lib
from act_jax import datasets
from act_jax import folder_lock
from act_jax.datasets import hdf5, lerobot
from envs_mjx import collect
from envs_mjx import collection
from envs_mjx import dataset
from experiments.lib import cli
from experiments import export
import test_dataset as td  # fake collection batches (tests only)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, PYTHONPATH=ROOT)
QUIET = lambda *_, **__: None


@pytest.fixture
def fake_physics(monkeypatch):
  """The MJX collection replaced by fake batches that depend on (seed, start); records the calls."""
  calls = []

  def fake_collect(task, seed, n, noise_scale=0.0, start=0, **_):
    calls.append((seed, start))
    return td._fake_batch(n, start=start + 1000 * seed, fail_every=4)  # pylint: disable=protected-access

  monkeypatch.setattr(collect, 'collect', fake_collect)
  return calls


def _episodes(path):
  return [
    (int(e['metadata']['episode_index']), e['action'], e['qpos'], e['qvel'])
    for e in dataset.read_dataset(path).episodes
  ]


def _same(a, b):
  assert [x[0] for x in a] == [y[0] for y in b]
  for x, y in zip(a, b):
    for u, v in zip(x[1:], y[1:]):
      np.testing.assert_array_equal(u, v)


def _one_error_line(r, message):
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 2, r.stderr[-3000:]
  assert [ln for ln in lines if ln.startswith('error: ')] == [lines[-1]], r.stderr[-3000:]
  assert message in lines[-1] and 'Traceback' not in r.stderr, r.stderr[-3000:]
  return lines[-1]


def _run(module, *args):
  return cli.run_captured(importlib.import_module(module), args)


# --------------------------------------------------------------------------- 1: a write cut short resumes


def _cut_the_write_short(monkeypatch, exc):
  """The TFDS write raises `exc` at its second episode (as Ctrl-C, or a full disk, would there)."""
  orig, n = dataset._to_example, [0]  # pylint: disable=protected-access

  def cut(ep):
    n[0] += 1
    if n[0] == 2:
      raise exc
    return orig(ep)

  monkeypatch.setattr(dataset, '_to_example', cut)


@pytest.mark.parametrize('overwrite', [False, True])
@pytest.mark.parametrize(
  'exc', [KeyboardInterrupt(), OSError(errno.ENOSPC, 'No space left on device')], ids=['ctrl_c', 'disk_full']
)
def test_a_dataset_write_cut_short_resumes_with_identical_data(
  tmp_path, fake_physics, monkeypatch, exc, overwrite
):
  out, ref = str(tmp_path / 'd'), str(tmp_path / 'ref')
  collection.run('transfer_cube', 4, 6, ref, seed=1, log=QUIET)
  if overwrite:  # the write of a replacement (in OUT.act_jax-new) is cut short
    collection.run('transfer_cube', 4, 6, out, seed=0, log=QUIET)
    old = _episodes(out)
  target = out + collection.STAGING_SUFFIX if overwrite else out
  with monkeypatch.context() as m:
    _cut_the_write_short(m, exc)
    with pytest.raises(type(exc)):
      collection.run('transfer_cube', 4, 6, out, seed=1, overwrite=overwrite, log=QUIET)
  # what TFDS leaves: its downloads/ folder, beside the intact saved batches
  assert os.path.isdir(os.path.join(target, 'downloads'))
  assert os.listdir(os.path.join(target, dataset.PROGRESS_NAME))
  if overwrite:
    _same(_episodes(out), old)  # the old dataset is untouched meanwhile
  del fake_physics[:]
  log = []
  collection.run('transfer_cube', 4, 6, out, seed=1, overwrite=overwrite, log=log.append)  # the same command
  assert any('resuming' in m for m in log) and fake_physics == []  # every batch was saved: none simulated
  _same(_episodes(out), _episodes(ref))
  assert not os.path.exists(os.path.join(out, 'downloads')) and not os.path.exists(target + '/downloads')
  assert sorted(os.listdir(tmp_path)) == ['d', 'ref']


@pytest.mark.integration  # a subprocess importing JAX and TFDS (about 10 s on 2 cores)
def test_a_killed_dataset_write_resumes(tmp_path, fake_physics):
  """SIGKILL mid-write (TFDS's incomplete.* folder stays too): the rerun resumes, same data."""
  out, ref = str(tmp_path / 'd'), str(tmp_path / 'ref')
  code = textwrap.dedent(
    f"""
    import sys, time
    sys.path.insert(0, {os.path.join(ROOT, 'tests')!r})
    import test_dataset as td
    from envs_mjx import collect, collection, dataset
    collect.collect = lambda task, seed, n, noise_scale=0.0, start=0, **_: td._fake_batch(
      n, start=start + 1000 * seed, fail_every=4)
    orig, n = dataset._to_example, [0]
    def slow(ep):
      n[0] += 1
      if n[0] == 2:
        print('WRITING', flush=True)
        time.sleep(120)
      return orig(ep)
    dataset._to_example = slow
    collection.run('transfer_cube', 4, 6, {out!r}, seed=1, log=lambda *_: None)
    """
  )
  p = subprocess.Popen([sys.executable, '-c', code], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True)
  try:
    lines = iter(p.stdout.readline, '')
    assert any(line.strip() == 'WRITING' for line in lines)  # (after MuJoCo's import notes)
  finally:
    p.kill()
    p.wait(timeout=30)
    p.stdout.close()
  task_dir = os.path.join(out, dataset.BUILDER_NAME, 'transfer_cube')
  assert os.path.isdir(os.path.join(out, 'downloads'))
  assert any(n.startswith('incomplete.') for n in os.listdir(task_dir))
  collection.run('transfer_cube', 4, 6, out, seed=1, log=QUIET)
  assert fake_physics == []  # resumed from the saved batches
  collection.run('transfer_cube', 4, 6, ref, seed=1, log=QUIET)
  _same(_episodes(out), _episodes(ref))
  assert not os.path.exists(os.path.join(out, 'downloads'))
  assert os.listdir(task_dir) == [dataset.VERSION]


@pytest.mark.parametrize('content', ['notes.txt', 'extracted/data.zip', 'mine/'])
def test_a_downloads_folder_holding_anything_is_the_users(tmp_path, fake_physics, content):
  out = tmp_path / 'd'
  path = out / 'downloads' / content
  if content.endswith('/'):
    path.mkdir(parents=True)
  else:
    path.parent.mkdir(parents=True)
    path.write_text('mine')
  with pytest.raises(FileExistsError, match='downloads/.*choose another --out'):
    collection.run('transfer_cube', 4, 4, str(out), log=QUIET)
  assert path.exists() and (content.endswith('/') or path.read_text() == 'mine')


# --------------------------------------------------------------------------- 3: a refusal changes nothing


def _tree(folder):
  return sorted(os.path.relpath(os.path.join(r, n), folder) for r, ds, fs in os.walk(folder) for n in ds + fs)


def test_a_refused_collect_leaves_the_users_folder_as_it_was(tmp_path, fake_physics):
  mine = tmp_path / 'mine'
  (mine / 'sub').mkdir(parents=True)
  (mine / 'notes.txt').write_text('mine')
  before = _tree(str(mine))
  for overwrite in (False, True):
    with pytest.raises(FileExistsError, match='notes.txt'):
      collection.run('transfer_cube', 4, 4, str(mine), overwrite=overwrite, log=QUIET)
    assert _tree(str(mine)) == before  # no .act_jax.lock added
  # a replacement folder (OUT.act_jax-new) holding the user's files: neither folder gets anything
  out = tmp_path / 'd'
  collection.run('transfer_cube', 4, 4, str(out), log=QUIET)
  staging = tmp_path / ('d' + collection.STAGING_SUFFIX)
  staging.mkdir()
  (staging / 'notes.txt').write_text('mine')
  before_out = _tree(str(out))
  with pytest.raises(FileExistsError, match='replacement folder .*notes.txt'):
    collection.run('transfer_cube', 4, 4, str(out), seed=1, overwrite=True, log=QUIET)
  assert os.listdir(staging) == ['notes.txt'] and _tree(str(out)) == before_out
  assert folder_lock.LOCK_NAME not in os.listdir(staging)


# --------------------------------------------------------------------------- 2: non-finite values


def _tfds_with(tmp_path, field, step, value, index=2):
  eps = collect.split_episodes(td._fake_batch(4, t=8), 'transfer_cube', 0, 0)  # pylint: disable=protected-access
  eps[index][field] = eps[index][field].copy()
  eps[index][field][step, 5] = value
  out = str(tmp_path / 'bad')
  dataset.write_dataset(out, 'transfer_cube', eps)
  return out


@pytest.mark.parametrize(
  'field,value,kind', [('action', np.nan, 'NaN'), ('qpos', np.inf, 'inf'), ('qvel', -np.inf, '-inf')]
)
def test_a_collected_dataset_with_non_finite_values_is_refused(tmp_path, field, value, kind):
  out = _tfds_with(tmp_path, field, 6, value)
  with pytest.raises(ValueError) as e:
    dataset.read_dataset(out)
  msg = str(e.value)
  assert f'episode 2 (episode_index 2) of {dataset.dataset_dir(out, "transfer_cube")}' in msg
  assert (
    f'{field} has {kind} at step 6 (of 8, dimension 5)' in msg and 'experiments.collect --overwrite' in msg
  )


def test_the_first_bad_step_is_named_across_fields(tmp_path):
  eps = collect.split_episodes(td._fake_batch(2, t=8), 'transfer_cube', 0, 0)  # pylint: disable=protected-access
  eps[1]['action'][5, 0] = np.nan
  eps[1]['qvel'][3, 2] = np.inf
  with pytest.raises(
    ValueError, match=r'episode 1 \(episode_index 1\): qvel has inf at step 3 \(of 8, dimension 2\)'
  ):
    data_lib.validate_episodes(eps, (), None, need_images=False)
  eps[1]['qvel'][3, 2] = 0.0
  with pytest.raises(ValueError, match=r'episode 1 \(episode_index 1\): action has NaN at step 5'):
    data_lib.validate_episodes(eps, (), None, need_images=False)


def test_what_a_user_sees_for_a_dataset_with_nan(tmp_path):
  out = _tfds_with(tmp_path, 'action', 6, np.nan)
  r = _run('experiments.export', f'--dataset={out}', f'--out={tmp_path / "h5"}', '--format=hdf5')
  _one_error_line(r, 'episode 2 (episode_index 2) of ')
  assert 'action has NaN at step 6' in r.stderr and not os.path.exists(tmp_path / 'h5')
  r = _run('experiments.render', f'--dataset={out}', f'--out={tmp_path / "x.mp4"}')
  _one_error_line(r, 'action has NaN at step 6')


def _h5_folder(folder, n=5, t=20):
  os.makedirs(folder)
  rng = np.random.default_rng(0)
  for i in range(n):
    hdf5.write_episode(
      hdf5.episode_path(str(folder), i),
      qpos=rng.normal(size=(t, 14)),
      qvel=rng.normal(size=(t, 14)),
      action=rng.normal(size=(t, 14)),
      images={},
    )


@pytest.mark.parametrize(
  'key,value,kind', [('/action', np.nan, 'NaN'), ('/observations/qvel', np.inf, 'inf')]
)
def test_hdf5_episodes_with_non_finite_values_are_refused(tmp_path, key, value, kind):
  folder = tmp_path / 'h5'
  _h5_folder(folder)
  path = hdf5.episode_path(str(folder), 3)
  with h5py.File(path, 'r+') as root:
    root[key][17, 4] = value
    root[key][19, 0] = np.nan  # a later step: the first is named
  name = key.rsplit('/', 1)[-1]
  with pytest.raises(ValueError) as e:
    datasets.open_dataset(str(folder))
  assert str(e.value).startswith(
    f'episode 3 (file {path}): {name} has {kind} at step 17 (of 20, dimension 4)'
  )
  assert 'move it out of the folder' in str(e.value)


def test_train_on_hdf5_with_nan_is_one_error_line(tmp_path):
  folder = tmp_path / 'h5'
  _h5_folder(folder)
  with h5py.File(hdf5.episode_path(str(folder), 3), 'r+') as root:
    root['/action'][17, 4] = np.nan
  r = _run(
    'experiments.train',
    f'--dataset={folder}',
    f'--workdir={tmp_path / "wd"}',
    f'--config={os.path.join(ROOT, "experiments", "configs", "tiny.py")}',
  )
  _one_error_line(r, f'episode 3 (file {hdf5.episode_path(str(folder), 3)}): action has NaN at step 17')


def test_lerobot_episodes_with_non_finite_values_are_refused(tmp_path):
  src = str(tmp_path / 'demos')
  eps = collect.split_episodes(td._fake_batch(3, t=8), 'transfer_cube', 0, 0)  # pylint: disable=protected-access
  dataset.write_dataset(src, 'transfer_cube', eps)
  root = tmp_path / 'lr'
  export.run(src, 'lerobot', (), str(root), log=QUIET)  # state only: no video
  path = str(root / lerobot.V3_DATA_PATH.format(chunk_index=0, file_index=1))
  table = pq.read_table(path)
  state = np.stack(table.column('observation.state').to_pylist()).astype(np.float32)
  state[4, 7] = np.nan
  col = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 14)
  pq.write_table(
    table.set_column(table.column_names.index('observation.state'), 'observation.state', col), path
  )
  with pytest.raises(ValueError) as e:
    datasets.open_dataset(str(root))
  assert str(e.value).startswith(f'episode 1 (file {path}): qpos has NaN at step 4 (of 8, dimension 7)')


# --------------------------------------------------------------------------- 4: killed renders


def test_a_render_removes_the_temporaries_of_killed_renders_of_its_target(tmp_path, monkeypatch):
  from envs_mjx import render as render_lib  # noqa: PLC0415
  import jax.numpy as jnp  # noqa: PLC0415

  eps = collect.split_episodes(td._fake_batch(2, t=3), 'transfer_cube', 0, 0)  # pylint: disable=protected-access
  dataset.write_dataset(str(tmp_path / 'd'), 'transfer_cube', eps)
  dead = subprocess.Popen([sys.executable, '-c', 'pass'])
  dead.wait()  # gone (reaped)
  live = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])
  vids = tmp_path / 'vids'
  vids.mkdir()
  names = {
    'dead': f'ep.tmp-{dead.pid}.mp4',  # a killed render of ep.mp4: removed
    'live': f'ep.tmp-{live.pid}.mp4',  # a render of ep.mp4 still running: kept
    'other': f'other.tmp-{dead.pid}.mp4',  # another target's: kept
    'mine': 'ep.tmp-x.mp4',  # not a temporary name: kept
  }
  for n in names.values():
    (vids / n).write_bytes(b'half a video')
  # the ray caster replaced by a flat picture (its compile would take minutes here)
  monkeypatch.setattr(
    render_lib, 'render_qpos', lambda mx, q, cam, h, w, shadows=True: jnp.zeros((h, w, 3), jnp.uint8) + 7
  )
  try:
    r = _run(
      'experiments.render', f'--dataset={tmp_path / "d"}', f'--out={vids / "ep.mp4"}', '--image_size=16x16'
    )
  finally:
    live.kill()
    live.wait()
  assert r.returncode == 0, r.stderr[-3000:]
  assert sorted(os.listdir(vids)) == sorted(['ep.mp4', names['live'], names['other'], names['mine']])
  assert f'removed {vids / names["dead"]}, left by an interrupted render' in r.stdout


# --------------------------------------------------------------------------- 5: messages


@pytest.mark.parametrize('name', ['dataset_info.json', 'features.json'])
def test_random_bytes_in_the_dataset_metadata_name_the_file(tmp_path, name):
  eps = collect.split_episodes(td._fake_batch(2), 'transfer_cube', 0, 0)  # pylint: disable=protected-access
  folder = dataset.write_dataset(str(tmp_path / 'd'), 'transfer_cube', eps)
  with open(os.path.join(folder, name), 'wb') as f:
    f.write(b'{"x": \xbe\x01\x02')
  r = _run('experiments.render', f'--dataset={tmp_path / "d"}', f'--out={tmp_path / "x.mp4"}')
  line = _one_error_line(
    r, f'{os.path.join(folder, name)} is damaged (byte 0xbe at offset 6 is not UTF-8 text)'
  )
  assert 'collect the dataset again (python -m experiments.collect --overwrite)' in line
  assert 'codec' not in line


def test_random_bytes_in_a_collect_manifest_name_the_file(tmp_path, fake_physics):
  out = tmp_path / 'd'
  with pytest.raises(KeyboardInterrupt):
    collection.run('transfer_cube', 4, 6, str(out), log=lambda m: (_ for _ in ()).throw(KeyboardInterrupt))
  progress = out / dataset.PROGRESS_NAME / 'manifest.json'
  progress.write_bytes(b'\xbe\xef')
  with pytest.raises(
    ValueError, match=rf'{progress} is damaged \(byte 0xbe at offset 0.*rerun with --overwrite'
  ):
    collection.run('transfer_cube', 4, 6, str(out), log=QUIET)
  collection.run('transfer_cube', 4, 6, str(out), overwrite=True, log=QUIET)  # starts that collection over
  manifest = out / dataset.MANIFEST_NAME
  manifest.write_bytes(b'\xbe\xef')
  with pytest.raises(ValueError, match=rf'{manifest} is damaged .*delete it and rerun'):
    collection.run('transfer_cube', 4, 6, str(out), log=QUIET)


def test_random_bytes_in_a_lerobot_info_json_name_the_file(tmp_path):
  meta = tmp_path / 'lr' / 'meta'
  meta.mkdir(parents=True)
  (meta / 'info.json').write_bytes(b'\xbe\xef')
  with pytest.raises(ValueError, match=r'meta/info\.json: not valid JSON .*restore meta/info\.json'):
    datasets.open_dataset(str(tmp_path / 'lr'))


def test_an_interrupted_export_says_what_was_kept_and_the_rerun_resumes(tmp_path, monkeypatch):
  src = str(tmp_path / 'demos')
  dataset.write_dataset(
    src, 'transfer_cube', collect.split_episodes(td._fake_batch(4, t=6), 'transfer_cube', 0, 0)
  )  # pylint: disable=protected-access
  out, ref = tmp_path / 'h5', tmp_path / 'ref'
  args = [f'--dataset={src}', '--format=hdf5', '--cameras=top', '--image_size=8x8']
  images = lambda ep, cameras, size, render: {'top': np.full((len(ep['action']), 8, 8, 3), 9, np.uint8)}
  monkeypatch.setattr(export, '_images', images)  # no MJX renderer
  monkeypatch.setattr(export, '_renderer', lambda *a: None)
  orig, n = hdf5.write_episode, [0]

  def cut(path, **kw):
    n[0] += 1
    if n[0] == 3:  # Ctrl-C while episode 2 is half written
      open(os.path.join(os.path.dirname(path), '.episode_2.hdf5.tmp'), 'w').write('half')
      raise KeyboardInterrupt
    return orig(path, **kw)

  with monkeypatch.context() as m:
    m.setattr(hdf5, 'write_episode', cut)
    r = _run('experiments.export', *args, f'--out={out}')
  assert r.returncode == 130
  assert r.stderr.strip().splitlines()[-1] == (
    f'export interrupted: 2 of 4 episodes are complete in {out} and kept (_export_progress.json there marks '
    'the export unfinished, so readers refuse the folder); rerun the same command without --overwrite to '
    'resume it from the missing episodes (--overwrite would start over)'
  )
  kept = os.stat(hdf5.episode_path(str(out), 0)).st_mtime_ns
  r = _run('experiments.export', *args, f'--out={out}')  # the same command
  assert r.returncode == 0, r.stderr[-3000:]
  assert 'episode 1/4' not in r.stdout and 'episode 3/4 written' in r.stdout  # resumed at episode 2
  assert os.stat(hdf5.episode_path(str(out), 0)).st_mtime_ns == kept
  assert _run('experiments.export', *args, f'--out={ref}').returncode == 0
  a, b = datasets.open_dataset(str(out)), datasets.open_dataset(str(ref))
  for x, y in zip(a.episodes, b.episodes, strict=True):
    for k in ('qpos', 'qvel', 'action'):
      np.testing.assert_array_equal(x[k], y[k])
    np.testing.assert_array_equal(np.asarray(x['images']['top']), np.asarray(y['images']['top']))
  assert sorted(os.listdir(out)) == sorted(os.listdir(ref))  # no temporary or progress file left


def test_the_collect_eta_leaves_out_the_compiling_first_batch(tmp_path, fake_physics, monkeypatch):
  """The first batch takes 100 s (compiling), the later ones 2 s each: the ETA counts 2 s a batch."""
  clock = [1000.0]
  durations = iter([100.0, 2.0, 2.0, 2.0, 2.0, 2.0])
  fake = collect.collect

  def timed(*a, **kw):
    clock[0] += next(durations)
    return fake(*a, **kw)

  monkeypatch.setattr(collect, 'collect', timed)
  monkeypatch.setattr(
    collection, 'time', types.SimpleNamespace(time=lambda: clock[0], strftime=time.strftime)
  )
  lines = []
  collection.run('transfer_cube', 4, 12, str(tmp_path / 'd'), log=lines.append)
  batches = [m for m in lines if m.startswith('batch ')]
  # 3 of 4 demos pass: after batch 0, 9 demos are missing (3 batches); after batch 1, 6 (2 batches)
  assert batches[0].endswith('ETA after the next batch') and 'first batch 100 s incl. compiling' in batches[0]
  assert '(2.0 demos/s)' in batches[1] and batches[1].endswith('ETA 4 s')
  assert batches[2].endswith('ETA 2 s')


def test_the_av1_encoder_prints_nothing_per_episode(tmp_path):
  if 'libsvtav1' not in __import__('av').codecs_available:
    pytest.skip('this PyAV has no libsvtav1')
  code = textwrap.dedent(
    f"""
    import numpy as np
    from act_jax.datasets import lerobot
    for i in range(2):
      lerobot.encode_video({str(tmp_path)!r} + f'/{{i}}.mp4', np.zeros((4, 16, 16, 3), np.uint8), 50, 'libsvtav1')
    print('DONE', flush=True)
    """
  )
  env = {k: v for k, v in ENV.items() if k != 'SVT_LOG'}
  r = subprocess.run(
    [sys.executable, '-c', code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
  )
  assert r.returncode == 0 and r.stdout.strip() == 'DONE', r.stderr[-3000:]
  assert 'Svt[' not in r.stderr, r.stderr[-3000:]
  assert sorted(os.listdir(tmp_path)) == ['0.mp4', '1.mp4']
  assert lerobot.video_frame_times(str(tmp_path / '0.mp4'))[0] == 4
