"""Training that stops for an outside reason keeps its work and says so in one line: SIGTERM is Ctrl-C,
a failed checkpoint save (a full disk) stops at once with the last good checkpoint as the resume point,
a NaN loss is an error naming the step; the evaluation says what it compiles; the OpenGL tests' gate.
Tiny stand-in model (tests/test_train.py) and simulated failures; the subprocess runs are integration."""

import errno
import glob
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
import types

import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from orbax.checkpoint._src.checkpointers import async_checkpointer

from act_jax import checkpoint as ckpt_lib
from act_jax import data as data_lib
from act_jax import metrics_io
from act_jax import train as train_lib
from act_jax import training
from envs_mjx import dataset as ds_lib
from experiments.lib import checkpoint_eval, cli
from experiments import train as train_cmd
import conftest  # the OpenGL gate (tests only)
import test_train as tt  # stand-in model and config (tests only)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, 'experiments', 'configs', 'tiny.py')


def _kw(**extra):
  return dict(
    model=tt.TinyACT(tt.tiny_config().model),
    loss_fn=tt.tiny_loss,
    dataset=tt.FakeDataset(tt.make_episodes()),
    progress=False,
    **extra,
  )


def _rows(wd: str) -> list[dict]:
  return metrics_io.read_jsonl(os.path.join(wd, 'metrics.jsonl'))


def _steps(wd: str, which: str = 'latest') -> list[str]:
  """What checkpoints/WHICH holds (steps in numeric order, anything else after them)."""
  names = os.listdir(os.path.join(wd, 'checkpoints', which))
  return sorted(names, key=lambda n: (0, int(n), '') if n.isdigit() else (1, 0, n))


def _dataset(tmp_path) -> str:
  d = str(tmp_path / 'ds')
  ds_lib.write_dataset(d, 'transfer_cube', tt._dataset_episodes(5, 24, 7, cams=('top',)), cameras=('top',))
  return d


def _cli_args(ds: str, wd: str, num_steps: int) -> list[str]:
  """experiments.train's flags for the stand-in model: checkpoints and validations every 6 steps."""
  return [
    f'--dataset={ds}',
    f'--workdir={wd}',
    f'--config={TINY}',
    '--noprogress',
    '--config.data.image_height=16',
    '--config.data.image_width=20',
    '--config.model.chunk_size=5',
    '--config.model.hidden_dim=16',
    '--config.log_every=2',
    '--config.eval_every=6',
    '--config.checkpoint_every=6',
    '--config.num_val_batches=1',
    f'--config.num_steps={num_steps}',
  ]


@pytest.fixture
def stand_in(monkeypatch):
  """experiments.train with the stand-in model and loss."""
  monkeypatch.setattr(train_lib, 'default_model', lambda c: tt.TinyACT(c.model))
  monkeypatch.setattr(train_lib, 'default_loss', lambda: tt.tiny_loss)


def _assert_consistent(rows: list[dict], last_step: int, val_steps: list[int]) -> None:
  """One training row per logged step and one validation row per validated step, in order, none past
  `last_step`: the file of an uninterrupted run."""
  train_steps = [r['step'] for r in rows if 'train/loss' in r]
  assert train_steps == sorted(set(train_steps)) and train_steps[-1] == last_step, train_steps
  assert [r['step'] for r in rows if 'val/loss' in r] == val_steps


# --------------------------------------------------------------------------- SIGTERM


def test_sigterm_mid_training_saves_where_it_stopped_and_a_rerun_resumes(tmp_path, stand_in, monkeypatch):
  """experiments.train sent SIGTERM at step 8: it finishes the step, saves it, says how to resume and
  exits with Ctrl-C's status 130; the same command then resumes from step 8."""
  ds, wd = _dataset(tmp_path), str(tmp_path / 'wd')
  write = metrics_io.MetricsWriter.write

  def write_then_sigterm(self, step, metrics):  # SIGTERM arrives while step 8 is logged
    write(self, step, metrics)
    if step == 8 and 'train/loss' in metrics:
      os.kill(os.getpid(), signal.SIGTERM)

  def unhandled(signum, frame):  # what would have killed the process (and this test session)
    raise AssertionError('SIGTERM reached the default handler: the command did not treat it as Ctrl-C')

  monkeypatch.setattr(metrics_io.MetricsWriter, 'write', write_then_sigterm)
  before = signal.signal(signal.SIGTERM, unhandled)
  try:
    r = cli.run_captured(train_cmd, _cli_args(ds, wd, 12))
  finally:
    signal.signal(signal.SIGTERM, before)
  assert r.returncode == cli.EXIT_INTERRUPTED, r.stderr[-3000:]
  assert 'terminated (SIGTERM): stopping after this step' in r.stderr
  assert r.stderr.strip().splitlines()[-1].startswith('training interrupted at step 8: saved'), r.stderr
  assert _steps(wd) == ['6', '8']
  assert max(row['step'] for row in _rows(wd)) == 8
  monkeypatch.setattr(metrics_io.MetricsWriter, 'write', write)
  again = cli.run_captured(train_cmd, _cli_args(ds, wd, 12))
  assert again.returncode == 0, again.stderr[-3000:]
  assert 'start step 8' in again.stdout and 'done: step 12' in again.stdout
  _assert_consistent(_rows(wd), 12, [6, 12])


SIGTERM_SCRIPT = textwrap.dedent(
  '''
  import sys
  sys.path[:0] = [{root!r}, {tests!r}]
  import test_train as tt
  from act_jax import train as train_lib
  from experiments import train
  from experiments.lib import cli
  train_lib.default_model = lambda c: tt.TinyACT(c.model)
  train_lib.default_loss = lambda: tt.tiny_loss
  cli.run(train.main, train.define_flags, argv=['train', *sys.argv[1:]])
  '''
)


@pytest.mark.integration
def test_sigterm_to_a_training_process_saves_and_a_rerun_resumes(tmp_path):
  """The real thing: `python -m experiments.train` (stand-in model) sent SIGTERM mid-run, as a
  scheduler or a preemptible machine does, exits 130 with a checkpoint at the step it reached and the
  metrics up to it; rerunning continues from that step."""
  ds, wd = _dataset(tmp_path), str(tmp_path / 'wd')
  script = SIGTERM_SCRIPT.format(root=ROOT, tests=os.path.join(ROOT, 'tests'))
  argv = [sys.executable, '-c', script, *_cli_args(ds, wd, 100000)]
  proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  try:
    for line in proc.stdout:  # the first step is compiled and running once its line is printed
      if line.startswith('compiling the train step'):
        break
    t0 = time.time()
    while time.time() - t0 < 120 and not any(r.get('step', 0) >= 20 for r in _safe_rows(wd)):
      time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == cli.EXIT_INTERRUPTED, err[-3000:]
  last = err.strip().splitlines()[-1]
  assert last.startswith('training interrupted at step '), err[-3000:]
  step = int(last.split('step ')[1].split(':')[0])
  assert str(step) in _steps(wd) and step >= 20
  assert max(r['step'] for r in _rows(wd)) <= step
  r = subprocess.run([*argv, '--max_steps=2'], cwd=ROOT, capture_output=True, text=True, timeout=300)
  assert f'start step {step}' in r.stdout, r.stdout + r.stderr[-3000:]


def _safe_rows(wd: str) -> list[dict]:
  try:
    return _rows(wd)
  except OSError:
    return []


# --------------------------------------------------------------------------- failed saves


def _fail_second_latest_save(monkeypatch) -> None:
  """The second save into checkpoints/latest raises ENOSPC at once (the synchronous part of a save)."""
  save = ocp.CheckpointManager.save
  count = {'n': 0}

  def failing(self, step, *a, **k):
    if os.path.basename(str(self.directory)) == 'latest':
      count['n'] += 1
      if count['n'] == 2:
        raise OSError(errno.ENOSPC, 'No space left on device')
    return save(self, step, *a, **k)

  monkeypatch.setattr(ocp.CheckpointManager, 'save', failing)


def _fail_second_latest_commit(monkeypatch) -> None:
  """The second save into checkpoints/latest fails in orbax's background writer, as tensorstore reports
  a full disk (a ValueError with the OS error code), after its files were written to the tmp folder."""
  commit = async_checkpointer._background_wait_for_commit_futures
  count = {'n': 0}

  def failing(directory, commit_futures, *a, **k):
    if f'{os.sep}latest{os.sep}' in str(directory):
      count['n'] += 1
      if count['n'] == 2:
        for f in commit_futures:
          f.result()
        raise ValueError(
          f'RESOURCE_EXHAUSTED: Error writing local file "{directory}/state/d/x": Failed to write 9354 '
          "bytes to file 18: No space left on device [os_error_code='28']"
        )
    return commit(directory, commit_futures, *a, **k)

  monkeypatch.setattr(async_checkpointer, '_background_wait_for_commit_futures', failing)


@pytest.mark.parametrize('where', ['save', 'background'])
def test_a_failed_save_stops_training_with_one_line_and_keeps_the_last_good_checkpoint(
  where, tmp_path, stand_in, monkeypatch, capfd
):
  """A full disk at the step-12 save (raised by the save itself, or by orbax's background writer): the
  command stops before it writes a metrics row past step 12, with one `error:` line naming the folder
  and the space a checkpoint needs and no traceback; step 6 is kept whole as the resume point, nothing
  of step 12 is left, metrics.jsonl keeps the rows up to step 6 only, and the rerun resumes from step 6 with metrics rows that match an uninterrupted
  run."""
  ds, wd = _dataset(tmp_path), str(tmp_path / 'wd')
  (_fail_second_latest_save if where == 'save' else _fail_second_latest_commit)(monkeypatch)
  written, write = [], metrics_io.MetricsWriter.write

  def recording(self, step, metrics):  # every row the run wrote, as it wrote it
    write(self, step, metrics)
    written.append({'step': int(step), **{k: float(v) for k, v in metrics.items()}})

  monkeypatch.setattr(metrics_io.MetricsWriter, 'write', recording)
  capfd.readouterr()
  r = cli.run_captured(train_cmd, _cli_args(ds, wd, 24))
  printed = capfd.readouterr()
  assert r.returncode == cli.EXIT_BAD_INPUT, r.stderr[-3000:]
  lines = r.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith('error: cannot save the step-12 checkpoint in '), r.stderr
  folder = os.path.join(wd, 'checkpoints', 'latest')
  assert f'{folder}: no space left on device' in lines[0]
  assert 'a checkpoint needs about ' in lines[0] and 'resumes from step 6' in lines[0], lines[0]
  for text in (printed.err, printed.out):  # nothing else reached the terminal, not even orbax's log
    assert 'Traceback' not in text and 'ERROR:' not in text and 'RESOURCE_EXHAUSTED' not in text, text[-3000:]
  assert _steps(wd) == ['6']  # no step 12, no orbax tmp folder, no later save
  assert not glob.glob(os.path.join(wd, 'checkpoints', '*', '*tmp*'))
  ckpt_lib.load_checkpoint(wd, 'latest', step=6)  # intact (verified against its manifest)
  assert max(row['step'] for row in written) == 12  # it stopped at the failed save: no row past it
  assert _rows(wd) == [r for r in written if r['step'] <= 6]  # rows past the resume point dropped
  assert [r['step'] for r in _rows(wd)] == [2, 4, 6, 6]  # the rest intact
  monkeypatch.undo()
  monkeypatch.setattr(train_lib, 'default_model', lambda c: tt.TinyACT(c.model))
  monkeypatch.setattr(train_lib, 'default_loss', lambda: tt.tiny_loss)
  again = cli.run_captured(train_cmd, _cli_args(ds, wd, 24))
  assert again.returncode == 0, again.stderr[-3000:]
  assert 'start step 6' in again.stdout and 'done: step 24' in again.stdout
  assert _steps(wd) == ['18', '24']
  _assert_consistent(_rows(wd), 24, [6, 12, 18, 24])


def test_check_saves_raises_a_failed_background_save_once_it_has_ended(tmp_path, monkeypatch):
  """Checkpointer.check_saves, called by training after every step: a finished save gets its manifest;
  a save that failed in the background is raised as soon as it has ended (no later save or wait needed),
  with what it left removed."""
  _fail_second_latest_commit(monkeypatch)
  state = tt.tiny_state(tt.tiny_config())
  ck = ckpt_lib.Checkpointer(str(tmp_path))
  try:
    ck.save_latest(1, state, {'step': 1})
    while ck.latest.is_saving_in_progress():
      time.sleep(0.01)
    ck.check_saves()
    assert os.path.exists(os.path.join(ck.step_dir('latest', 1), ckpt_lib.MANIFEST_NAME))
    ck.save_latest(2, state, {'step': 2})
    while ck.latest.is_saving_in_progress():
      time.sleep(0.01)
    with pytest.raises(ckpt_lib.CheckpointSaveError, match='step-2 checkpoint .* resumes from step 1'):
      ck.check_saves()
    assert _steps(str(tmp_path)) == ['1']
  finally:
    ck.abort()


# --------------------------------------------------------------------------- NaN losses


def test_a_nan_validation_loss_is_an_error_naming_the_step(tmp_path, monkeypatch):
  """A NaN validation loss ends training with an error (a ValueError: one `error:` line from the
  command), before that step writes a validation row or a checkpoint; no run 'finishes' with NaN."""
  evaluate = train_lib.evaluate

  def nan_at_step_12(eval_step, state, *a):
    out = evaluate(eval_step, state, *a)
    return {k: math.nan for k in out} if int(state.step) == 12 else out

  monkeypatch.setattr(train_lib, 'evaluate', nan_at_step_12)
  wd = str(tmp_path / 'wd')
  with pytest.raises(ValueError, match='validation loss became nan at step 12') as e:
    training.train_and_evaluate(tt.tiny_config(num_steps=18), '', wd, **_kw())
  assert isinstance(e.value, train_lib.NonFiniteLossError)
  assert 'check the validation episodes' in str(e.value)
  assert _steps(wd) == ['6'] and _steps(wd, 'best') == ['6']
  assert [r['step'] for r in _rows(wd) if 'val/loss' in r] == [6]
  assert not os.path.exists(os.path.join(wd, 'summary.json'))


def test_a_nan_training_loss_is_one_line_that_says_what_to_check(tmp_path, monkeypatch):
  """The training-loss guard raises a ValueError (one line, no traceback from the command): on finite
  data it says the optimisation diverged (lower the learning rate)."""
  jit_train_step = train_lib.jit_train_step

  def nan_loss(*a, **k):
    step = jit_train_step(*a, **k)

    def run(state, data, rng):
      state, m = step(state, data, rng)
      return state, {**m, 'loss': m['loss'] * jnp.nan}

    return run

  monkeypatch.setattr(train_lib, 'jit_train_step', nan_loss)
  with pytest.raises(ValueError, match='training loss became nan at step 4 on finite data') as e:
    training.train_and_evaluate(tt.tiny_config(), '', str(tmp_path / 'wd'), **_kw())
  assert '--config.lr' in str(e.value)


def _loaded(val_qpos_nan_episode=None, stats_nan=False):
  """The fields of a LoadedData the loss messages read: 4 train / 2 val episodes (dataset ids 0-3, 4-5)."""
  eps = lambda n: types.SimpleNamespace(  # noqa: E731
    qpos=np.zeros((n, 5, 14), np.float32), action=np.zeros((n, 5, 14), np.float32), physics_qpos=None
  )
  loaded = types.SimpleNamespace(
    train=eps(4),
    val=eps(2),
    train_ids=np.arange(4),
    val_ids=np.array([4, 5]),
    stats=data_lib.NormStats(
      qpos_mean=np.zeros(14, np.float32),
      qpos_std=np.ones(14, np.float32),
      action_mean=np.full(14, np.nan if stats_nan else 0.0, np.float32),
      action_std=np.ones(14, np.float32),
    ),
  )
  if val_qpos_nan_episode is not None:
    loaded.val.qpos[val_qpos_nan_episode, 2, 3] = np.nan
  return loaded


def test_loss_messages_point_at_the_data_before_the_learning_rate():
  msg = train_lib.val_loss_message(math.nan, 6, _loaded(val_qpos_nan_episode=1), False)
  assert msg.startswith('validation loss became nan at step 6: the validation data holds NaN')
  assert 'qpos of episode(s) [5]' in msg and 'lr' not in msg
  msg = train_lib.train_loss_message(math.nan, 4, _loaded(stats_nan=True), False)
  assert 'normalisation statistics' in msg and 'lr' not in msg
  msg = train_lib.train_loss_message(math.inf, 4, _loaded(), True)  # streamed: cannot be checked here
  assert 'check the dataset for NaN or infinite values first' in msg
  assert 'diverged' in train_lib.train_loss_message(math.nan, 4, _loaded(), False)


# --------------------------------------------------------------------------- messages


class _Bar:
  """tqdm stand-in recording the postfix shown at each step."""

  shown: list = []

  def __init__(self, *a, initial=0, **k):
    self.n = initial

  def set_postfix(self, refresh=False, **kw):
    _Bar.shown.append((self.n + 1, dict(kw)))

  def update(self, k):
    self.n += k

  def close(self):
    pass


def test_the_progress_bar_shows_the_current_validation(tmp_path, monkeypatch):
  """Step 12 logs and validates: the bar's val= is step 12's validation loss, not step 6's."""
  _Bar.shown = []
  monkeypatch.setattr(train_lib.tqdm, 'tqdm', _Bar)
  wd = str(tmp_path / 'wd')
  training.train_and_evaluate(tt.tiny_config(), '', wd, **dict(_kw(), progress=True))
  val = {r['step']: r['val/loss'] for r in _rows(wd) if 'val/loss' in r}
  shown = dict(_Bar.shown)
  assert shown[12]['val'] == f'{val[12]:.4f}' != f'{val[6]:.4f}', _Bar.shown  # step 12's, not step 6's
  assert shown[6]['val'] == f'{val[6]:.4f}', _Bar.shown  # a validation-only step shows it too
  assert shown[4]['val'] == '-'


def test_evaluation_says_what_it_compiles_before_it_starts(tmp_path, monkeypatch, capsys):
  pol = types.SimpleNamespace(
    task='transfer_cube',
    cameras=('top',),
    chunk_size=10,
    which='best',
    step=3,
    image_size=(32, 64),
    act=None,
    params=None,
  )
  env = types.SimpleNamespace(config=types.SimpleNamespace(episode_len=400))
  monkeypatch.setattr(checkpoint_eval.policy_lib, 'load_policy', lambda *a, **k: pol)
  monkeypatch.setattr(checkpoint_eval.registry, 'make', lambda *a, **k: env)

  class Compiling(Exception):
    pass

  def evaluate(*a, **k):
    raise Compiling(capsys.readouterr().out)

  monkeypatch.setattr(checkpoint_eval.evaluate, 'evaluate', evaluate)
  args = checkpoint_eval.settings(str(tmp_path), num_envs=20, group_size=8, num_videos=0)
  with pytest.raises(Compiling) as e:
    checkpoint_eval.run(args)
  printed = str(e.value)
  assert 'compiling the rollout first' in printed and '8 envs x 400 steps' in printed, printed
  assert 'minutes on a CPU' in printed


def _fork_warnings(caught) -> list[str]:
  return [str(w.message) for w in caught if 'os.fork()' in str(w.message)]


def test_render_and_eval_videos_start_ffmpeg_without_a_fork(tmp_path, monkeypatch):
  """imageio-ffmpeg's default preexec_fn makes subprocess fork the (multithreaded) JAX process, and JAX
  warns "os.fork() was called ... will likely lead to a deadlock" at each video: experiments.render (the
  ray caster replaced by a flat picture) and the evaluation's video writer, in a process set up by
  experiments.lib.cli, write their mp4 with no such fork."""
  import warnings  # noqa: PLC0415  (this test only)

  import imageio.v3 as iio  # noqa: PLC0415  (this test only)
  import jax  # noqa: PLC0415  (this test only)
  from envs_mjx import collect  # noqa: PLC0415  (this test only)
  from envs_mjx import render as render_lib  # noqa: PLC0415  (this test only)
  from experiments import render as render_cmd  # noqa: PLC0415  (this test only)
  import test_dataset as td  # noqa: PLC0415  (fake collection batches, tests only)

  jax.devices()  # the backend (and its fork warning) is up, as in any command that computed something
  monkeypatch.delenv('IMAGEIO_FFMPEG_NO_PREVENT_SIGINT', raising=False)
  eps = collect.split_episodes(td._fake_batch(2, t=3), 'transfer_cube', 0, 0)  # pylint: disable=protected-access
  ds_lib.write_dataset(str(tmp_path / 'd'), 'transfer_cube', eps)
  monkeypatch.setattr(
    render_lib, 'render_qpos', lambda mx, q, cam, h, w, shadows=True: jnp.zeros((h, w, 3), jnp.uint8) + 7
  )
  out = str(tmp_path / 'ep.mp4')
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter('always')
    r = cli.run_captured(render_cmd, [f'--dataset={tmp_path / "d"}', f'--out={out}', '--image_size=16x16'])
    assert r.returncode == 0, r.stderr[-3000:]
    video = checkpoint_eval.write_video(str(tmp_path / 'eval.mp4'), np.zeros((3, 16, 16, 3), np.uint8), 10.0)
  assert _fork_warnings(caught) == [] and 'os.fork()' not in r.stderr, _fork_warnings(caught) or r.stderr
  assert iio.imread(out).shape[0] == 3 and video.endswith('.mp4') and iio.imread(video).shape[0] == 3


# --------------------------------------------------------------------------- the OpenGL tests' gate


def test_opengl_tests_skip_naming_the_package_or_fail_when_required(monkeypatch):
  import ctypes.util  # noqa: PLC0415  (this test only)

  monkeypatch.setattr(ctypes.util, 'find_library', lambda name: None)
  reason = conftest.osmesa_missing()
  assert reason and 'libosmesa6' in reason and '\n' not in reason
  with pytest.raises(pytest.skip.Exception, match='libosmesa6'):
    conftest.opengl_gate(reason, environ={})
  with pytest.raises(pytest.fail.Exception, match='ACT_JAX_REQUIRE_GL'):
    conftest.opengl_gate(reason, environ={'ACT_JAX_REQUIRE_GL': '1'})
  conftest.opengl_gate(None, environ={'ACT_JAX_REQUIRE_GL': '1'})  # available: runs
  monkeypatch.setattr(ctypes.util, 'find_library', lambda name: f'lib{name}.so.8')
  assert conftest.osmesa_missing() is None or 'PyOpenGL' in conftest.osmesa_missing()
