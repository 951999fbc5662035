"""experiments/bench/cache.py: one command with the compilation cache off, cold and warm."""

from __future__ import annotations

import json
import os

import pytest

from experiments.lib import cli
from experiments.bench import cache as bench_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A stand-in command line: enables the cache as ours do, compiles one program (stored whatever its
# compile time) and writes a results.json with timing like experiments.eval.
_PROBE = r'''
import argparse, json, os, sys
import jax, jax.numpy as jnp
from experiments.lib import compile_cache
p = argparse.ArgumentParser(); p.add_argument('--out'); a = p.parse_args()
compile_cache.enable(None)
jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)
print(float(jax.jit(lambda x: jnp.tanh(x) @ x.T)(jnp.ones((3, 3))).sum()))
os.makedirs(a.out)
json.dump({'timing': {'compile_s': 1.5 if os.environ['ACT_JAX_COMPILATION_CACHE'] == 'none' else 0.5}},
          open(os.path.join(a.out, 'results.json'), 'w'))
'''


def test_off_cold_warm(tmp_path, monkeypatch, capsys):
  (tmp_path / 'mods').mkdir()
  (tmp_path / 'mods' / 'cache_probe.py').write_text(_PROBE)
  monkeypatch.setenv('PYTHONPATH', os.pathsep.join([str(tmp_path / 'mods'), ROOT]))
  monkeypatch.setenv('JAX_PLATFORMS', 'cpu')
  work = tmp_path / 'work'
  rows = cli.call(
    bench_cache,
    ['--cmd', 'cache_probe --out={run}/o', '--work', str(work), '--json', str(tmp_path / 'b.json')],
  )
  assert [r['mode'] for r in rows] == ['off', 'cold', 'warm']
  off, cold, warm = rows
  assert off['cache_entries'] == 0 and cold['cache_entries'] > 0
  assert warm['cache_entries'] == cold['cache_entries']  # the warm run loaded, stored nothing new
  assert [r['compile_s'] for r in rows] == [1.5, 0.5, 0.5]  # each run's own results.json ({run})
  assert off['x_wall_vs_off'] == 1.0 and warm['x_compile_vs_off'] == pytest.approx(1 / 3)
  out = capsys.readouterr().out
  assert out.count('\n| ') == 4  # header + 3 rows (the separator line starts with |-)
  assert 'cache warm:' in out  # progress while the runs go
  assert json.load(open(tmp_path / 'b.json'))['rows'][2]['mode'] == 'warm'


def test_bad_input(tmp_path):
  with pytest.raises(ValueError, match='module first'):
    cli.call(bench_cache, ['--cmd=--workdir=x'])
  (tmp_path / 'xla_cache').mkdir()
  with pytest.raises(ValueError, match='is not empty'):
    cli.call(bench_cache, ['--cmd', 'experiments.eval', '--work', str(tmp_path)])
  with pytest.raises(RuntimeError, match='exited'):
    cli.call(
      bench_cache,
      ['--cmd', 'experiments.eval --workdir=' + str(tmp_path / 'missing'), '--work', str(tmp_path / 'w')],
    )


def test_command_argv_keeps_evaluations_out_of_the_workdir():
  argv = bench_cache.command_argv('experiments.eval --workdir=W --num_envs=4', '/r')
  assert argv[1:] == ['-m', 'experiments.eval', '--workdir=W', '--num_envs=4', '--out=/r/eval']
  argv = bench_cache.command_argv('experiments.eval --workdir=W --out={run}/o', '/r')
  assert argv[-1] == '--out=/r/o'
  argv = bench_cache.command_argv('experiments.train --workdir={run}/w', '/r')
  assert argv[1:] == ['-m', 'experiments.train', '--workdir=/r/w']
