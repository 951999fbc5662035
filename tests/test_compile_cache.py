"""The command lines' persistent compilation cache (experiments/lib/compile_cache.py)."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from envs_mjx import collect
from experiments.lib import cli as cli_lib
from experiments.lib import compile_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# One process = one command line: enable the cache the way the CLIs do, then compile a program.
# JAX stores only programs compiling for >= 1 s; the snippet lowers that bar to store this small one.
_SNIPPET = r'''
import sys
import jax, jax.numpy as jnp
from experiments.lib import compile_cache
used = compile_cache.enable(None)
jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)
f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + 3.0)
print(used, float(f(jnp.arange(12.0).reshape(3, 4)).sum()))
'''


def _run_snippet(cache_env: str) -> tuple[str, str]:
  env = dict(os.environ, ACT_JAX_COMPILATION_CACHE=cache_env, JAX_PLATFORMS='cpu')
  r = subprocess.run(
    [sys.executable, '-c', _SNIPPET], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
  )
  assert r.returncode == 0, r.stderr[-3000:]
  used, value = r.stdout.split()
  return used, value


def test_default_dir_precedence(monkeypatch):
  monkeypatch.delenv(compile_cache.ENV_VAR, raising=False)
  monkeypatch.delenv('JAX_COMPILATION_CACHE_DIR', raising=False)
  assert compile_cache.default_dir() == compile_cache.DEFAULT_DIR
  monkeypatch.setenv('JAX_COMPILATION_CACHE_DIR', '/tmp/jaxs_own')
  assert compile_cache.default_dir() == '/tmp/jaxs_own'
  monkeypatch.setenv(compile_cache.ENV_VAR, '/tmp/ours')
  assert compile_cache.default_dir() == '/tmp/ours'


def test_second_process_loads_what_the_first_compiled(tmp_path):
  cache = tmp_path / 'xla'
  used, first = _run_snippet(str(cache))
  assert used == str(cache)
  entries = sorted(os.listdir(cache))
  assert entries, 'the first run stored no compiled program'
  used, second = _run_snippet(str(cache))
  assert second == first
  assert sorted(os.listdir(cache)) == entries, 'the second run compiled again instead of loading'


def test_none_turns_it_off(tmp_path, monkeypatch):
  monkeypatch.setenv('JAX_COMPILATION_CACHE_DIR', str(tmp_path / 'jax'))  # off wins over JAX's own
  used, _ = _run_snippet('none')
  assert used == 'None'
  assert not (tmp_path / 'jax').exists() or not os.listdir(tmp_path / 'jax')


def test_unwritable_dir_is_a_clear_error(tmp_path):
  blocker = tmp_path / 'a_file'
  blocker.write_text('x')
  with pytest.raises(ValueError, match='compilation_cache.*none'):
    compile_cache.enable(str(blocker / 'cache'))
  with pytest.raises(ValueError, match='not a writable directory'):
    compile_cache.enable(str(blocker))


@pytest.mark.parametrize(
  'cli, args, code',
  [
    ('experiments.eval', ['--workdir', 'unused'], 2),
    ('experiments.train', ['--dataset=unused', '--workdir=unused'], 2),
    ('experiments.collect', ['--num_episodes=1', '--out=unused'], 2),
    ('experiments.reproduce', ['--pipeline.workdir=unused'], 2),
    ('experiments.ablate', ['--pipeline.workdir=unused'], 2),
    ('experiments.render', ['--dataset=unused', '--out=unused.mp4'], 2),
  ],
)
def test_command_lines_take_the_flag(tmp_path, monkeypatch, cli, args, code):
  """Every command line reads --compilation_cache before its work starts: a bad one is an error exit
  with a hint (run in this process: a bad folder is refused before JAX's settings change)."""
  blocker = tmp_path / 'a_file'
  blocker.write_text('x')
  monkeypatch.chdir(tmp_path)
  before = jax.config.jax_compilation_cache_dir
  r = cli_lib.run_captured(importlib.import_module(cli), [*args, f'--compilation_cache={blocker}'])
  assert jax.config.jax_compilation_cache_dir == before
  assert r.returncode == code, (r.returncode, r.stderr[-2000:])
  assert 'not a writable directory' in r.stderr and '--compilation_cache=none' in r.stderr
  assert not os.path.exists(tmp_path / 'unused'), 'the command started working before checking the flag'


def test_the_suite_shares_one_session_cache():
  """The test process and the command lines it starts use one cache folder, also after this conftest
  is executed a second time as tests.conftest (tests/test_collect.py imports it)."""
  import tests.conftest as second  # noqa: PLC0415  (executes conftest a second time: what is tested)

  if second.SESSION_CACHE is None:  # ACT_JAX_TEST_COMPILATION_CACHE=none
    assert os.environ[compile_cache.ENV_VAR] == 'none' and not jax.config.jax_enable_compilation_cache
    return
  folder = os.environ[compile_cache.ENV_VAR]
  assert os.path.isdir(folder) and second.SESSION_CACHE == folder
  assert jax.config.jax_enable_compilation_cache
  assert os.path.abspath(jax.config.jax_compilation_cache_dir) == os.path.abspath(folder)
  # Under pytest-xdist the workers inherit the folder that the controlling process made.
  if os.environ.get('PYTEST_XDIST_WORKER'):
    assert not second.MADE_SESSION_DIR and folder.startswith(second.SESSION_DIR + os.sep)


def test_session_demos_are_collected_once_and_loaded_bit_identical(tmp_path, monkeypatch):
  """conftest's `demos` store: the first call collects and saves, later calls (other workers) load
  the same arrays from the file without collecting again."""
  import tests.conftest as conf  # noqa: PLC0415  (conftest executed as a module of its own, see above)

  calls, made = [], []

  def fake_collect(task, seed, n):
    calls.append((task, seed, n))
    rng = np.random.default_rng(len(calls))
    made.append(
      {'action': rng.normal(size=(n, 3, 14)).astype(np.float32), 'strict_success': rng.random(n) > 0.5}
    )
    return made[-1]

  monkeypatch.setattr(collect, 'collect', fake_collect)
  monkeypatch.setattr(conf, 'DEMOS_DIR', str(tmp_path / 'demos'))
  first = conf._session_demos('transfer_cube')  # pylint: disable=protected-access
  again = conf._session_demos('transfer_cube')  # pylint: disable=protected-access
  assert calls == [('transfer_cube', 0, conf.N_MJX_DEMOS)]
  assert set(again) == {'action', 'strict_success'}
  for k, want in made[0].items():
    for got in (first, again):
      assert got[k].dtype == want.dtype
      np.testing.assert_array_equal(got[k], want)
  assert not [p for p in os.listdir(tmp_path / 'demos') if 'partial' in p]
  conf._session_demos('insertion')  # pylint: disable=protected-access
  assert calls[-1] == ('insertion', 0, conf.N_MJX_DEMOS)
  conf._session_demos('insertion', 5)  # pylint: disable=protected-access
  assert calls[-1] == ('insertion', 0, 5)
