"""The console scripts pyproject.toml declares (act-jax-collect, -train, -eval, -export) are installed,
point at the command modules' own entry points and behave as `python -m experiments.<command>`."""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import shutil
import subprocess
import sys
import tomllib


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMANDS = ('collect', 'train', 'eval', 'export')


def _declared() -> dict[str, str]:
  with open(os.path.join(ROOT, 'pyproject.toml'), 'rb') as f:
    return tomllib.load(f)['project']['scripts']


def test_every_main_command_has_a_console_script():
  declared = _declared()
  assert declared == {f'act-jax-{c}': f'experiments.{c}:console_main' for c in COMMANDS}
  installed = {e.name: e.value for e in importlib.metadata.entry_points(group='console_scripts')}
  for name, target in declared.items():
    assert installed.get(name) == target, f'{name} is not installed as declared: pip install -e . again'
    module, func = target.split(':')
    assert callable(getattr(importlib.import_module(module), func))


def test_a_console_script_gives_the_commands_error_line(tmp_path):
  script, message = 'act-jax-collect', '--num_envs and --num_episodes must be positive'
  exe = shutil.which(script) or os.path.join(os.path.dirname(sys.executable), script)
  assert os.path.exists(exe), f'{script} is not on PATH: pip install -e . installs it'
  args = ['--num_episodes=-3', f'--out={tmp_path / "out"}']
  r = subprocess.run([exe, *args], capture_output=True, text=True, timeout=300, cwd=str(tmp_path))
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 2 and lines and lines[-1].startswith('error:') and message in lines[-1], r.stderr[
    -2000:
  ]
  assert not os.path.exists(tmp_path / 'out')
