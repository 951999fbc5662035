"""The shared command-line entry (experiments/lib/cli.py): one `error:` line and exit 2 for bad input, 130
for Ctrl-C, quiet logging, --help from the module docstring; and cli.call for in-process runs."""

import glob
import importlib
import os
import signal
import subprocess
import sys
import textwrap
import types

import pytest
from absl import flags

import experiments
from experiments.lib import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TOY = textwrap.dedent('''
    """Toy command: prints what --mode asks for (a test of experiments/lib/cli.py)."""
    import os
    from absl import flags, logging
    from ml_collections import config_flags
    from experiments.lib import cli


    def define_flags():
      flags.DEFINE_string('mode', 'ok', 'what main does')
      flags.DEFINE_integer('n', 1, 'a number')
      config_flags.DEFINE_config_file('config', os.path.join(os.path.dirname(__file__), 'toy_config.py'), 'a config')


    def main(argv):
      cli.no_positional(argv)
      logging.info('an info line')
      mode = flags.FLAGS.mode
      if mode == 'value':
        raise ValueError('--n must be positive; pass --n=1.')
      if mode == 'os':
        open('/nonexistent/folder/results.json')
      if mode == 'interrupt':
        raise KeyboardInterrupt
      if mode == 'bug':
        raise KeyError('a bug, not bad input')
      if mode == 'dict':
        return {'results': 1}
      if mode == 'paused':
        return 3
      if mode in ('wait', 'save'):  # waits for a signal; 'save': a command whose Ctrl-C saves first
        import signal, sys, time
        stop = []
        if mode == 'save':
          signal.signal(signal.SIGINT, lambda signum, frame: stop.append(signum))
        print('ready', flush=True)
        t0 = time.time()
        while not stop and time.time() - t0 < 60:
          time.sleep(0.01)
        if stop:
          print(f'saved after signal {stop[0]}', flush=True)
          raise KeyboardInterrupt('interrupted: saved; rerun to resume')
        return 4
      print(f'ran with batch_size {flags.FLAGS.config.batch_size}')


    if __name__ == '__main__':
      cli.run(main, define_flags)
''')
TOY_CONFIG = textwrap.dedent('''
    import ml_collections


    def get_config():
      c = ml_collections.ConfigDict()
      c.batch_size = 8
      c.num_steps = 10
      return c
''')


@pytest.fixture(scope='module')
def toy(tmp_path_factory):
  d = tmp_path_factory.mktemp('toy')
  (d / 'toy_cmd.py').write_text(TOY)
  (d / 'toy_config.py').write_text(TOY_CONFIG)

  def run(*args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, str(d)]))
    return subprocess.run(
      [sys.executable, str(d / 'toy_cmd.py'), *args], capture_output=True, text=True, timeout=120, env=env
    )

  return run


def _one_error_line(r, code=2):
  assert r.returncode == code, r.stderr
  lines = r.stderr.strip().splitlines()
  assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr
  return lines[0]


def test_runs_and_keeps_info_logging_off(toy):
  r = toy('--config.batch_size=4')
  assert r.returncode == 0 and r.stdout == 'ran with batch_size 4\n', r.stderr
  assert 'an info line' not in r.stderr
  assert 'an info line' in toy('--verbosity=0').stderr  # absl's own flag brings INFO back


def test_bad_input_is_one_error_line_and_exit_2(toy):
  assert _one_error_line(toy('--mode=value')) == 'error: --n must be positive; pass --n=1.'
  line = _one_error_line(toy('--mode=os'))
  assert line == 'error: cannot access /nonexistent/folder/results.json: No such file or directory'
  assert _one_error_line(toy('--n=abc')).startswith("error: flag --n=abc: invalid literal for int()")
  assert _one_error_line(toy('--nope=1')).startswith("error: Unknown command line flag 'nope'")
  assert _one_error_line(toy('stray')).startswith("error: unexpected arguments ['stray']")


def test_unknown_config_field_and_missing_config_file(toy):
  line = _one_error_line(toy('--config.batch_sise=8'))
  assert line.startswith("error: --config.batch_sise: the config has no field 'batch_sise'")
  assert 'did you mean "batch_size"?' in line
  line = _one_error_line(toy('--config=/nonexistent/config.py'))
  assert line.startswith('error: --config: config file /nonexistent/config.py does not exist')


def test_interrupt_is_exit_130_and_bugs_keep_their_traceback(toy):
  assert _one_error_line(toy('--mode=interrupt'), code=130) == 'interrupted'
  r = toy('--mode=bug')
  assert r.returncode == 1 and 'Traceback' in r.stderr and 'KeyError' in r.stderr


def test_exit_status_is_mains_int_else_0(toy):
  # a main returning its results (experiments.eval) succeeds quietly; an int is the exit status
  r = toy('--mode=dict')
  assert r.returncode == 0 and r.stderr == '', r.stderr
  assert toy('--mode=paused').returncode == 3


def test_help_shows_the_module_docstring(toy):
  r = toy('--help')
  assert 'Toy command: prints what --mode asks for' in r.stdout and '--mode' in r.stdout


def _toy_define_flags():
  flags.DEFINE_integer('toy_n', 1, 'a number')


def _toy_main(argv):
  return argv, flags.FLAGS.toy_n


_Toy = types.ModuleType('toy')  # a command module's shape (define_flags, main) for cli.call
_Toy.define_flags, _Toy.main = _toy_define_flags, _toy_main


def test_call_runs_in_process_and_removes_its_flags():
  assert cli.call(_Toy, ['--toy_n=3', 'pos']) == (['toy', 'pos'], 3)
  assert 'toy_n' not in flags.FLAGS
  assert cli.call(_Toy, []) == (['toy'], 1)  # defined again: the defaults, nothing left from the last call
  with pytest.raises(ValueError, match='toy_n'):
    cli.call(_Toy, ['--toy_n=x'])
  assert 'toy_n' not in flags.FLAGS


def test_os_error_message():
  assert cli.os_error_message(PermissionError(13, 'Permission denied', '/out/a.json')) == (
    'cannot access /out/a.json: Permission denied'
  )
  assert cli.os_error_message(FileNotFoundError('no dataset at d: run collect first')) == (
    'no dataset at d: run collect first'
  )


@pytest.mark.parametrize(
  'module,args,message',
  [
    ('experiments.analysis.compare_evals', ['/nonexistent/a.json', '/nonexistent/b.json'], 'does not exist'),
    ('experiments.eval', ['--workdir=/nonexistent/run'], 'does not exist'),
    ('experiments.collect', ['--task=pick_banana', '--out=/nonexistent/d'], 'unknown task'),
    ('experiments.bench', ['precision', '--size=x'], 'invalid literal'),
  ],
)
def test_project_commands_exit_2_on_bad_input(module, args, message):
  r = subprocess.run(
    [sys.executable, '-m', module, *args], cwd=ROOT, capture_output=True, text=True, timeout=300
  )
  assert r.returncode == 2, r.stderr
  assert r.stderr.strip().splitlines()[-1].startswith('error: ') and message in r.stderr
  assert 'Traceback' not in r.stderr


def test_bench_help_lists_the_benchmarks_own_flags():
  """A benchmark's flags live in its module, not in the dispatcher that absl's --help looks at."""
  r = subprocess.run(
    [sys.executable, '-m', 'experiments.bench', 'precision', '--help'],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0 and '--size:' in r.stdout, r.stdout + r.stderr
  assert 'Try --helpfull' in r.stdout


def test_mjx_import_is_quiet_without_hiding_other_output():
  """MuJoCo MJX prints "Failed to import warp: No module named 'warp'" when the optional Warp backend
  is absent; importing it through the experiments package drops exactly those lines."""
  code = 'import experiments, mujoco.mjx; print("after")'
  r = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True, timeout=300)
  assert r.returncode == 0 and r.stdout == 'after\n', (r.stdout, r.stderr)
  assert experiments._ABSENT_WARP.match("Failed to import warp: No module named 'warp'")
  assert not experiments._ABSENT_WARP.match('Failed to import warp: CUDA driver too old')  # a real error


def test_run_captured_behaves_as_the_command_line(toy, tmp_path_factory, monkeypatch):
  """cli.run_captured (the in-process runner of the bad-input tests) gives the exit status, stdout and
  error line that `python toy_cmd.py ...` gives."""
  d = os.path.dirname(toy('--mode=ok').args[1])
  monkeypatch.syspath_prepend(d)
  module = importlib.import_module('toy_cmd')
  cases = [
    ['--config.batch_size=4'],
    ['--mode=value'],
    ['--mode=os'],
    ['--n=abc'],
    ['stray'],
    ['--config.batch_sise=8'],
    ['--mode=interrupt'],
    ['--mode=dict'],
    ['--mode=paused'],
  ]
  for args in cases:
    want, got = toy(*args), cli.run_captured(module, args)
    assert got.returncode == want.returncode, args
    assert got.stdout == want.stdout, args
    assert got.stderr.strip().splitlines()[-1:] == want.stderr.strip().splitlines()[-1:], args
  assert 'mode' not in flags.FLAGS  # its flags are gone: the next command can define them again


def test_help_exits_0(toy):
  """absl's help flags exit with status 1; asking for help is no failure."""
  for flag in ('--help', '--helpfull', '-?'):
    r = toy(flag)
    assert r.returncode == 0 and '--mode' in r.stdout, (flag, r.returncode, r.stderr[-2000:])


def _command_modules() -> list[str]:
  """Every command of the project: the modules under experiments/ with define_flags and main."""
  out = []
  for path in sorted(glob.glob(os.path.join(ROOT, 'experiments', '**', '*.py'), recursive=True)):
    with open(path, encoding='utf-8') as f:
      src = f.read()
    if '\ndef define_flags(' in src and '\ndef main(' in src:
      out.append(os.path.relpath(path, ROOT)[: -len('.py')].replace(os.sep, '.'))
  return out


def test_help_exits_0_on_every_command(capsys):
  """`python -m experiments.X --help; echo $?` printed 1 (absl's help flags exit 1), on every command; the
  bench dispatcher exited 2 for `python -m experiments.bench --help`."""
  modules = _command_modules()
  assert {'experiments.train', 'experiments.eval', 'experiments.bench.train'} <= set(modules), modules
  for name in modules:
    r = cli.run_captured(importlib.import_module(name), ['--help'])
    assert r.returncode == 0 and '--' in r.stdout, (name, r.returncode, r.stderr[-2000:])
  from experiments.bench import __main__ as bench  # noqa: PLC0415  (the dispatcher: no flags of its own)

  capsys.readouterr()
  bench.main(['bench', '--help'])  # returns (exit 0) instead of sys.exit(2)
  assert 'python -m experiments.bench NAME' in capsys.readouterr().out


def _start_waiting(toy_dir: str, mode: str) -> subprocess.Popen:
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, toy_dir]))
  proc = subprocess.Popen(
    [sys.executable, os.path.join(toy_dir, 'toy_cmd.py'), f'--mode={mode}'],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env=env,
  )
  assert proc.stdout.readline() == 'ready\n'
  return proc


def test_sigterm_is_ctrl_c(toy):
  """SIGTERM (a scheduler's, a preemption's) takes the Ctrl-C path: exit 130 with the command's message;
  a command whose SIGINT handler saves gets that handler run (training's: stop after this step, save)."""
  toy_dir = os.path.dirname(toy('--mode=ok').args[1])
  proc = _start_waiting(toy_dir, 'wait')
  proc.send_signal(signal.SIGTERM)
  out, err = proc.communicate(timeout=60)
  assert proc.returncode == 130 and err.strip().splitlines() == ['terminated (SIGTERM)'], (
    proc.returncode,
    err,
  )
  proc = _start_waiting(toy_dir, 'save')
  proc.send_signal(signal.SIGTERM)
  out, err = proc.communicate(timeout=60)
  assert proc.returncode == 130, (proc.returncode, err)
  assert out == f'saved after signal {int(signal.SIGTERM)}\n', out
  assert err.strip().splitlines() == ['interrupted: saved; rerun to resume'], err


def test_config_file_errors_are_one_line_with_the_file_and_line(toy, tmp_path):
  bad = tmp_path / 'bad_config.py'
  bad.write_text('import ml_collections\n\n\ndef get_config(:\n  pass\n')
  line = _one_error_line(toy(f'--config={bad}'))
  assert line.startswith(f'error: --config: {bad} line 4: SyntaxError: '), line
  bad.write_text('def get_config():\n  return 1 / 0\n')
  line = _one_error_line(toy(f'--config={bad}'))
  assert line.startswith(f'error: --config: {bad} line 2: ZeroDivisionError: division by zero'), line
