"""The shared command-line ending: bad input is `error: ...` on stderr and exit 2, other errors propagate."""

import os
import subprocess
import sys

import pytest

from experiments import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_run_main_turns_value_errors_into_exit_2(capsys):
  seen = []

  def ok(argv):
    seen.append(argv)

  cli.run_main(ok, ['--a=1'])
  assert seen == [['--a=1']]

  def bad(argv):
    raise ValueError('--a must be positive; pass --a=1')

  with pytest.raises(SystemExit) as e:
    cli.run_main(bad, [])
  assert e.value.code == 2 and capsys.readouterr().err == 'error: --a must be positive; pass --a=1\n'

  def broken(argv):
    raise KeyError('a bug, not bad input')

  with pytest.raises(KeyError):
    cli.run_main(broken, [])


@pytest.mark.parametrize(
  'module,args,message',
  [
    ('experiments.analysis.phase_ambiguity', ['--dataset=/nonexistent/demos'], 'does not exist'),
    ('experiments.analysis.perturbed_replay', ['--dataset=/nonexistent/demos'], 'does not exist'),
    ('experiments.analysis.compare_evals', ['/nonexistent/a.json', '/nonexistent/b.json'], 'does not exist'),
    ('experiments.eval', ['--workdir=/nonexistent/run'], 'does not exist'),
  ],
)
def test_command_lines_exit_2_on_bad_input(module, args, message):
  r = subprocess.run(
    [sys.executable, '-m', module, *args], cwd=ROOT, capture_output=True, text=True, timeout=300
  )
  assert r.returncode == 2, r.stderr
  assert r.stderr.strip().splitlines()[-1].startswith('error: ') and message in r.stderr
  assert 'Traceback' not in r.stderr
