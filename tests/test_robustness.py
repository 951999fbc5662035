"""Nothing lost, nothing mixed: safe overwrite, one writer per folder, verified checkpoints, atomic
outputs and one clear line for bad input (tiny inputs; a subprocess only where the kernel's part is
tested: a lock held by a live or killed process, a kill mid-write, a command's exit status)."""

import glob
import importlib
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest
from absl import flags

from act_jax import atomic_io
from act_jax import checkpoint as ckpt_lib
from act_jax import data as data_lib
from act_jax import folder_lock
from act_jax import metrics_io
from act_jax import train as train_lib
from act_jax import training
from envs_mjx import collect
from envs_mjx import dataset
from envs_mjx import collection as collect_cli
from experiments.lib import cli
from experiments import train as train_cmd
import test_dataset as td  # fake collection batches (tests only)
import test_train as tt  # stand-in model and config (tests only)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, PYTHONPATH=ROOT)


def _start_holder(folder: str) -> subprocess.Popen:
  """A live process that holds FOLDER's lock until killed; returns once it holds it."""
  code = textwrap.dedent(
    f"""
    import sys, time
    from act_jax import folder_lock
    folder_lock.acquire({folder!r}, 'test folder')
    print('LOCKED', flush=True)
    time.sleep(120)
    """
  )
  p = subprocess.Popen(
    [sys.executable, '-c', code, 'holder-marker'], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True
  )
  assert p.stdout.readline().strip() == 'LOCKED'
  return p


def _kill(p: subprocess.Popen) -> None:
  p.send_signal(signal.SIGKILL)
  p.wait(timeout=30)
  p.stdout.close()


# --------------------------------------------------------------------------- one writer per folder


def test_second_writer_is_refused_and_a_dead_holders_lock_does_not_block(tmp_path):
  folder = str(tmp_path / 'out')
  p = _start_holder(folder)
  try:
    with pytest.raises(folder_lock.FolderBusyError, match=rf'in use by process {p.pid} \(.*holder-marker'):
      folder_lock.acquire(folder)
    # the same refusal through a command line: one `error:` line naming the holder, exit 2
    r = subprocess.run(
      [sys.executable, '-m', 'experiments.collect', f'--out={folder}', '--num_episodes=1'],
      cwd=ROOT,
      env=ENV,
      capture_output=True,
      text=True,
      timeout=300,
    )
    _assert_one_error_line(r, f'in use by process {p.pid}')
  finally:
    _kill(p)
  # SIGKILL left the lock file (with the dead pid in it) behind: it does not block
  assert os.path.exists(os.path.join(folder, folder_lock.LOCK_NAME))
  with folder_lock.hold(folder) as path:
    with folder_lock.hold(folder):  # reentrant within one process
      pass
    assert path in folder_lock._held  # pylint: disable=protected-access
  assert not folder_lock._held  # pylint: disable=protected-access


def test_training_refuses_a_workdir_in_use(tmp_path):
  wd = str(tmp_path / 'wd')
  p = _start_holder(wd)
  try:
    kw = dict(model=tt.TinyACT(tt.tiny_config().model), loss_fn=tt.tiny_loss, progress=False)
    with pytest.raises(
      folder_lock.FolderBusyError, match=f'training workdir {wd} is in use by process {p.pid}'
    ):
      training.train_and_evaluate(tt.tiny_config(), '', wd, dataset=tt.FakeDataset(tt.make_episodes()), **kw)
  finally:
    _kill(p)
  assert sorted(os.listdir(wd)) == [folder_lock.LOCK_NAME]  # nothing of the refused run was written


# --------------------------------------------------------------------------- collect: overwrite, resume


@pytest.fixture
def fake_physics(monkeypatch):
  """The MJX collection replaced by fake batches that depend on (seed, start); records the calls."""
  calls = []

  def fake_collect(task, seed, n, noise_scale=0.0, start=0, **_):
    calls.append((seed, start))
    return td._fake_batch(n, start=start + 1000 * seed, fail_every=4)  # pylint: disable=protected-access

  monkeypatch.setattr(collect, 'collect', fake_collect)
  return calls


def _interrupt_at(prefix: str, seen: list):
  def log(msg):
    seen.append(msg)
    if msg.startswith(prefix):
      raise KeyboardInterrupt

  return log


def _episodes(path):
  return [(e['metadata']['episode_index'], e['action']) for e in dataset.read_dataset(path).episodes]


def _same(a, b):
  assert [i for i, _ in a] == [i for i, _ in b]
  for (_, x), (_, y) in zip(a, b):
    np.testing.assert_array_equal(x, y)


def test_overwrite_keeps_the_old_dataset_until_the_new_one_is_complete_and_resumes(tmp_path, fake_physics):
  out, ref = str(tmp_path / 'd'), str(tmp_path / 'ref')
  quiet = lambda *_: None
  collect_cli.run('transfer_cube', 4, 6, out, seed=0, log=quiet)
  old = _episodes(out)
  assert dataset.read_manifest(out)['generation'] == 1
  with pytest.raises(FileExistsError, match='complete transfer_cube dataset: pass --overwrite'):
    collect_cli.run('transfer_cube', 4, 6, out, seed=1, log=quiet)
  # an overwrite interrupted after its first batch: the old dataset is untouched and readable
  seen = []
  with pytest.raises(KeyboardInterrupt):
    collect_cli.run('transfer_cube', 4, 6, out, seed=1, overwrite=True, log=_interrupt_at('batch 0', seen))
  assert 'is unchanged. Rerun the same command (with --overwrite) to resume' in seen[-1]
  _same(_episodes(out), old)
  assert os.path.isdir(out + collect_cli.STAGING_SUFFIX)
  with pytest.raises(FileExistsError, match='interrupted replacement .* resumes with --overwrite'):
    collect_cli.run('transfer_cube', 4, 6, out, seed=1, log=quiet)
  # the same command again resumes it (batch 0 is not simulated again) and swaps the new one in
  del fake_physics[:]
  log = []
  collect_cli.run('transfer_cube', 4, 6, out, seed=1, overwrite=True, log=log.append)
  assert any('resuming' in m for m in log) and fake_physics == [(1, 4)]
  assert dataset.read_manifest(out)['generation'] == 2 and dataset.read_manifest(out)['settings']['seed'] == 1
  assert sorted(os.listdir(tmp_path)) == ['d']  # no replacement or old folder left beside it
  # bit-identical to the same collection made without interruption
  collect_cli.run('transfer_cube', 4, 6, ref, seed=1, log=quiet)
  _same(_episodes(out), _episodes(ref))


def test_interrupted_collection_message_is_true_and_resume_is_bit_identical(tmp_path, fake_physics):
  out, ref = str(tmp_path / 'd'), str(tmp_path / 'ref')
  seen = []
  with pytest.raises(KeyboardInterrupt):  # --overwrite on an empty folder: nothing to keep
    collect_cli.run('transfer_cube', 4, 6, out, overwrite=True, log=_interrupt_at('batch 0', seen))
  assert 'no dataset was written. Rerun the same command to resume.' in seen[-1]
  del fake_physics[:]
  collect_cli.run('transfer_cube', 4, 6, out, overwrite=True, log=lambda *_: None)  # the same command
  assert fake_physics == [(0, 4)]  # it resumed
  collect_cli.run('transfer_cube', 4, 6, ref, log=lambda *_: None)
  _same(_episodes(out), _episodes(ref))


def test_folders_with_foreign_files_are_refused_and_kept(tmp_path, fake_physics):
  out = tmp_path / 'd'
  collect_cli.run('transfer_cube', 4, 4, str(out), log=lambda *_: None)
  (out / 'notes.txt').write_text('mine')
  (out / dataset.BUILDER_NAME / 'my_task').mkdir()
  for overwrite in (False, True):
    with pytest.raises(FileExistsError, match='notes.txt') as e:
      collect_cli.run('transfer_cube', 4, 4, str(out), seed=1, overwrite=overwrite, log=print)
    assert 'aloha_demos/my_task' in str(e.value) and 'pass --overwrite' not in str(e.value)
  assert (out / 'notes.txt').read_text() == 'mine' and len(dataset.read_dataset(str(out))) == 4


def test_a_swap_cut_short_is_finished_by_the_next_run(tmp_path, fake_physics):
  """A kill between the new dataset's completion and its swap: the rerun puts the new one in place."""
  out = str(tmp_path / 'd')
  staging = out + collect_cli.STAGING_SUFFIX
  collect_cli.run('transfer_cube', 4, 4, out, seed=0, log=lambda *_: None)
  collect_cli.run('transfer_cube', 4, 4, staging, seed=1, log=lambda *_: None)  # a complete replacement
  os.remove(os.path.join(staging, folder_lock.LOCK_NAME))
  man = dataset.read_manifest(staging)
  atomic_io.write_json_atomic(os.path.join(staging, dataset.MANIFEST_NAME), dict(man, generation=2))
  new = _episodes(staging)
  with pytest.raises(FileExistsError, match='complete'):  # the finished swap leaves a complete dataset
    collect_cli.run('transfer_cube', 4, 4, out, seed=1, log=lambda *_: None)
  _same(_episodes(out), new)
  assert sorted(os.listdir(tmp_path)) == ['d']


# --------------------------------------------------------------------------- verified checkpoints


def _flip_a_byte(step_dir: str) -> str:
  """Overwrites one byte in the middle of the step's largest state file; returns its path."""
  files = [
    f for f in glob.glob(os.path.join(step_dir, 'state', '**', '*'), recursive=True) if os.path.isfile(f)
  ]
  path = max(files, key=os.path.getsize)
  with open(path, 'r+b') as f:
    f.seek(os.path.getsize(path) // 2)
    b = f.read(1)
    f.seek(-1, os.SEEK_CUR)
    f.write(bytes([b[0] ^ 0xFF]))
  return path


def test_a_corrupted_checkpoint_byte_is_detected(tmp_path, capsys):
  cfg = tt.tiny_config()
  state = tt.tiny_state(cfg)
  stats = data_lib.compute_norm_stats(tt.make_episodes(2))
  meta = dict(config=train_lib.config_to_json(cfg), norm_stats=stats.to_dict())
  ck = ckpt_lib.Checkpointer(str(tmp_path))  # async saves: manifests are written once each is final
  ck.save_latest(3, state.replace(step=np.int32(3)), meta)
  ck.save_latest(5, state.replace(step=np.int32(5)), meta)
  ck.close()
  for step in (3, 5):
    assert ckpt_lib.verify_step(ck.step_dir('latest', step)) is None
  _flip_a_byte(ck.step_dir('latest', 5))
  with pytest.raises(
    ckpt_lib.CorruptCheckpointError, match=r'step 5\) is corrupt: .* fails its sha256 check'
  ):
    ckpt_lib.load_checkpoint(str(tmp_path), 'latest', step=5)  # evaluation of a named step refuses
  assert ckpt_lib.load_checkpoint(str(tmp_path), 'latest', step=3)['step'] == 3
  ck2 = ckpt_lib.Checkpointer(str(tmp_path))
  restored, _ = ck2.restore_latest(tt.tiny_state(cfg))  # training falls back to the previous good step
  ck2.close()
  assert int(restored.step) == 3
  err = capsys.readouterr().err
  assert 'step 5) is corrupt' in err and 'resuming from step 3' in err
  assert len(os.listdir(tmp_path / 'checkpoints' / 'corrupt')) == 1
  assert sorted(os.listdir(tmp_path / 'checkpoints' / 'latest')) == ['3']


def _train_kw():
  return dict(
    model=tt.TinyACT(tt.tiny_config().model),
    loss_fn=tt.tiny_loss,
    dataset=tt.FakeDataset(tt.make_episodes()),
    progress=False,
  )


# Two tiny trainings: 15 s on 2 shared cores after test_train's (its programs come from the session's
# compilation cache), minutes alone with a cold cache.
@pytest.mark.slow
def test_ctrl_c_saves_and_a_corrupt_checkpoint_is_skipped_with_a_bit_identical_resume(
  tmp_path, monkeypatch, capsys
):
  """Ctrl-C at step 8 stops there and saves it (besides the step-6 checkpoint); a byte flipped in step 8 is
  found by the rerun, which sets it aside, resumes from step 6 and reaches the parameters the
  uninterrupted steps 0..8 had, bit for bit."""
  wd = str(tmp_path / 'wd')
  write = metrics_io.MetricsWriter.write

  def write_then_ctrl_c(self, step, metrics):  # Ctrl-C arrives while step 8 is logged
    write(self, step, metrics)
    if step == 8 and 'train/loss' in metrics:
      os.kill(os.getpid(), signal.SIGINT)

  monkeypatch.setattr(metrics_io.MetricsWriter, 'write', write_then_ctrl_c)
  before = signal.getsignal(signal.SIGINT)  # the default handler, or what a test runner installed
  with pytest.raises(
    training.TrainingInterrupted, match='interrupted at step 8: saved .* rerun the same command'
  ):
    training.train_and_evaluate(tt.tiny_config(), '', wd, **_train_kw())
  monkeypatch.undo()
  assert signal.getsignal(signal.SIGINT) is before  # the handler was put back
  assert sorted(os.listdir(os.path.join(wd, 'checkpoints', 'latest'))) == ['6', '8']
  uninterrupted = ckpt_lib.load_checkpoint(wd, 'latest', step=8)
  _flip_a_byte(os.path.join(wd, 'checkpoints', 'latest', '8'))
  capsys.readouterr()
  again = training.train_and_evaluate(tt.tiny_config(), '', wd, max_steps=2, **_train_kw())
  assert 'step 8) is corrupt' in capsys.readouterr().err
  assert again['final_step'] == 8 and again['steps_this_call'] == 2  # from step 6
  resumed = ckpt_lib.load_checkpoint(wd, 'latest', step=8)
  jax.tree.map(np.testing.assert_array_equal, resumed['params'], uninterrupted['params'])


# --------------------------------------------------------------------------- atomic outputs


def test_a_killed_video_writer_leaves_no_partial_mp4(tmp_path):
  path = str(tmp_path / 'ep.mp4')
  code = textwrap.dedent(
    f"""
    import time
    import imageio
    import numpy as np
    from act_jax.atomic_io import atomic_path
    with atomic_path({path!r}) as tmp, imageio.get_writer(tmp, fps=50, codec='libx264', macro_block_size=1) as w:
      for i in range(20):
        w.append_data(np.full((16, 16, 3), i, np.uint8))
      print('WRITING', flush=True)
      time.sleep(120)
    """
  )
  p = subprocess.Popen([sys.executable, '-c', code], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True)
  assert p.stdout.readline().strip() == 'WRITING'
  _kill(p)
  # The orphaned ffmpeg finishes its file once its input closes: that file is the temporary one.
  tmp = atomic_io.temporary_name(path).replace(f'.tmp-{os.getpid()}', f'.tmp-{p.pid}')
  for _ in range(50):
    if os.path.exists(tmp):
      break
    time.sleep(0.1)
  time.sleep(0.5)
  assert not os.path.exists(path)
  assert set(os.listdir(tmp_path)) <= {os.path.basename(tmp)}


def test_an_error_mid_write_keeps_the_previous_file(tmp_path):
  path = str(tmp_path / 'r.json')
  atomic_io.write_json_atomic(path, {'a': 1})
  with pytest.raises(RuntimeError):
    with atomic_io.atomic_path(path) as tmp:
      with open(tmp, 'w') as f:
        f.write('{"half')
      raise RuntimeError('killed')
  assert open(path).read() == '{\n "a": 1\n}' and os.listdir(tmp_path) == ['r.json']


# --------------------------------------------------------------------------- bad input: one line


def _assert_one_error_line(r, message):
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 2, r.stderr[-3000:]
  assert [l for l in lines if l.startswith('error: ')] == [lines[-1]], r.stderr[-3000:]
  assert message in lines[-1] and 'Traceback' not in r.stderr, r.stderr[-3000:]


def _run(module, *args):
  """The command run in this process with the whole exit convention (tests/test_cli.py runs the
  commands as `python -m` and checks that the in-process runner behaves the same)."""
  return cli.run_captured(importlib.import_module(module), args)


# A path that not even root can create (sysfs); the tests that need it are skipped where it is writable.
READ_ONLY = '/sys/act_jax_robustness_test'
_ro_ok = not os.access('/sys', os.W_OK) or os.path.ismount('/sys')


@pytest.fixture
def a_file(tmp_path):
  p = tmp_path / 'a_file'
  p.write_text('x')
  return str(p)


TINY = os.path.join(ROOT, 'experiments', 'configs', 'tiny.py')


@pytest.mark.parametrize(
  'module,args,message',
  [
    ('experiments.collect', ['--out={file}'], 'a_file is a file, not a folder'),
    ('experiments.collect', [f'--out={READ_ONLY}/d'], 'is not writable'),
    ('experiments.train', ['--dataset=/nonexistent', '--workdir={file}', f'--config={TINY}'], 'is a file'),
    (
      'experiments.train',
      ['--dataset=/nonexistent', f'--workdir={READ_ONLY}/w', f'--config={TINY}'],
      'not writable',
    ),
    (
      'experiments.train',
      ['--dataset=/nonexistent', '--workdir={tmp}/w', f'--config={TINY}', '--config.batch_size=0'],
      'config.batch_size must be an integer >= 1, got 0',
    ),
    (
      'experiments.train',
      ['--dataset=/nonexistent', '--workdir={tmp}/w', f'--config={TINY}', '--config.batch_size=-1'],
      'config.batch_size must be an integer >= 1, got -1',
    ),
    (
      'experiments.eval',
      ['--workdir={tmp}/w', '--episode_len=0'],
      '--episode_len must be an integer >= 1, got 0',
    ),
    ('experiments.eval', ['--workdir={tmp}/w', '--out={file}'], 'is a file, not a folder'),
    ('experiments.render', ['--dataset={tmp}', '--out={file}/x.mp4'], 'a_file is a file, not a folder'),
    ('experiments.render', ['--dataset={tmp}', f'--out={READ_ONLY}/x.mp4'], 'is not writable'),
  ],
)
def test_bad_flags_are_one_error_line(module, args, message, tmp_path, a_file):
  if any(READ_ONLY in a for a in args) and not _ro_ok:
    pytest.skip('no read-only folder here')
  args = [a.format(file=a_file, tmp=tmp_path) for a in args]
  _assert_one_error_line(_run(module, *args), message)


def test_a_truncated_dataset_given_to_render_is_one_error_line(tmp_path):
  eps = collect.split_episodes(td._fake_batch(2, t=40), 'transfer_cube', 0, 0)  # pylint: disable=protected-access
  folder = dataset.write_dataset(str(tmp_path / 'd'), 'transfer_cube', eps)
  (data,) = glob.glob(os.path.join(folder, '*array_record*'))
  os.truncate(data, os.path.getsize(data) // 2)
  r = _run('experiments.render', f'--dataset={tmp_path / "d"}', f'--out={tmp_path / "x.mp4"}')
  _assert_one_error_line(r, 'is truncated or corrupt')
  assert not os.path.exists(tmp_path / 'x.mp4')


def test_ctrl_c_in_the_train_command_is_exit_130_with_the_resume_hint(tmp_path, monkeypatch, capsys):
  def interrupted(*_, **__):
    raise training.TrainingInterrupted('training interrupted at step 4: saved ...; rerun the same command')

  monkeypatch.setattr(training, 'train_and_evaluate', interrupted)
  (tmp_path / 'ds').mkdir()
  before = set(flags.FLAGS)
  try:
    with pytest.raises(SystemExit) as e:
      cli.run(
        train_cmd.main,
        train_cmd.define_flags,
        [
          'experiments.train',
          f'--dataset={tmp_path / "ds"}',
          f'--workdir={tmp_path / "w"}',
          f'--config={TINY}',
        ],
      )
  finally:
    flags.FLAGS.unparse_flags()
    for name in set(flags.FLAGS) - before:  # the command's flags, so that other tests can define them
      delattr(flags.FLAGS, name)
  assert e.value.code == 130
  err = capsys.readouterr().err
  assert 'rerun the same command' in err and 'Traceback' not in err
