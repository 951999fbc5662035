"""`python -m experiments.bench all` (experiments/bench/all.py): reading each benchmark's output into one
table, and, in the integration tier, a CPU smoke run where one row fails and the others still run."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys

import pytest
from absl import flags

from experiments.lib import cli
from experiments.bench import all as bench_all

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# experiments.bench train's table as it prints it (a CPU run of --config=tiny --parts=model), with an
# out-of-memory line as it prints one, and the explanation that ends the table.
TRAIN_OUTPUT = """bench_train: config=tiny images 64x80 cameras ('top',) chunk 20 hidden 64, frozen BN separate; 1 x cpu (cpu)
variant dtype        rays/step batch   step_ms  samples/s  x base  model_ms render_ms  render%  GFLOP/step XLA_GFLOP   MFU%  sync_ms compile_s
base    float32        default     2     672.9        3.0    1.00     672.9         -        -         2.3       2.3    n/a    424.9      22.7
base    bfloat16       default     2     603.5        3.3    1.11     603.5      12.0    10.5%         2.3       2.4  41.20    610.4      27.5
base    bfloat16       default   128  out of memory: the largest batch that fits is the row above
step_ms: time per step of back-to-back steps (as in training) ...
"""


def test_train_table_is_read_by_its_header():
  rows = bench_all.parse_train_table(TRAIN_OUTPUT)
  assert len(rows) == 3
  assert rows[0]['dtype'] == 'float32' and rows[0]['batch'] == 2 and rows[0]['samples/s'] == 3.0
  assert rows[0]['step_ms'] == 672.9 and rows[0]['MFU%'] == 'n/a' and rows[0]['x_base'] == 1.0
  assert rows[1]['render%'] == 10.5 and rows[1]['MFU%'] == 41.2 and rows[1]['compile_s'] == 27.5
  assert rows[2] == {'variant': 'base', 'dtype': 'bfloat16', 'batch': '128', 'oom': True}
  assert bench_all.parse_train_table('no table here') == []
  run = next(r for r in bench_all.runs(3) if r.name == 'train_3')
  lines = bench_all.summary_rows(run, rows, 3)
  assert ('3 models, float32, batch 2', 'samples/s', 3.0) in lines
  assert ('3 models, bfloat16, batch 2', 'MFU %', 41.2) in lines
  assert ('3 models, bfloat16, batch 128', 'out of memory', None) in lines
  assert not [x for x in lines if x[0] == '3 models, float32, batch 2' and x[1] == 'MFU %']


def test_summary_lines_and_table():
  runs = {r.name: r for r in bench_all.runs(3)}
  infer = {
    'latency': {'median_ms': 18.31},
    'eval': [
      {'num_envs': 2, 'mode': 'te', 'renderer': 'new', 'env_steps_per_s': 50.0},
      {'num_envs': 2, 'mode': 'open', 'renderer': 'new', 'env_steps_per_s': 120.0},
    ],
  }
  assert bench_all.summary_rows(runs['infer'], infer, 3) == [
    ('batch 1', 'query latency ms (median)', 18.31),
    ('2 envs, temporal ensemble', 'eval env-steps/s', 50.0),
    ('2 envs, open loop', 'eval env-steps/s', 120.0),
  ]
  collect = [{'engine': 'native (1 procs)', 'batch': 2, 'demos_per_s': 0.5, 'physics_steps_per_s': 4000.0}]
  data = [{'format': 'hdf5 act', 'cameras': 1, 'image_size': '32x40', 'workers': 0,
           'samples_per_s': 1370.6, 'step_samples_per_s': 22.9}]  # fmt: skip
  assert bench_all.summary_rows(runs['collect'], collect, 3)[0] == (
    'native (1 procs), batch 2',
    'demos/s',
    0.5,
  )
  (_, _, rate), (_, metric, ratio) = bench_all.summary_rows(runs['data'], data, 3)
  assert rate == 1370.6 and metric == 'pipeline / train step' and ratio == pytest.approx(1370.6 / 22.9)
  records = [
    {'run': 'infer', 'status': 'ok', 'data': infer, 'seconds': 9.0, 'command': 'x'},
    {'run': 'collect', 'status': 'failed', 'seconds': 1.0, 'command': 'y',
     'error': 'exit 1: Traceback (most recent call last):\n  File "x"\nValueError: bad batch\n  more'},
  ]  # fmt: skip
  md = bench_all.markdown(records, 'cpu', 3)
  assert '| infer | 2 envs, open loop | eval env-steps/s | 120.0 |' in md
  assert '| collect | failed (exit 1) | ValueError: bad batch | |' in md
  assert '| collect | failed | 1.0 | `y` |' in md


def test_bad_input():
  with pytest.raises(ValueError, match='--extra takes RUN=FLAGS'):
    bench_all.parse_extra(['nope=--x=1'], ['render'])
  assert bench_all.parse_extra(['render=--sizes=8x8 --repeats=1'], ['render']) == {
    'render': ['--sizes=8x8', '--repeats=1']
  }


@pytest.mark.integration
def test_bench_all_cpu_smoke(tmp_path):
  """Two rows at CPU sizes, the data row made to fail: render is measured, data is reported failed,
  exit 1, and bench.md / bench.json hold both."""
  out = str(tmp_path / 'bench')
  r = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.bench',
      'all',
      f'--out={out}',
      '--rows=render,data',
      '--extra=data=--workers=x',
    ],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=900,
  )
  assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
  summary = json.load(open(os.path.join(out, 'bench.json')))
  assert summary['backend'] == 'cpu' and summary['sizes'] == 'cpu'
  status = {rec['run']: rec for rec in summary['runs']}
  assert status['render']['status'] == 'ok' and status['data']['status'] == 'failed'
  row = status['render']['data'][0]
  assert (row['height'], row['width'], row['batch']) == (24, 32, 2) and row['new_img_s'] > 0
  md = open(os.path.join(out, 'bench.md')).read()
  assert '| render | 24x32, batch 2 | JAX renderer images/s |' in md and '| data | failed (exit' in md
  assert os.path.exists(os.path.join(out, 'render.log')) and os.path.exists(os.path.join(out, 'data.log'))


def test_every_run_parses_with_its_benchmarks_flags():
  """The GPU and CPU flags of every run are flags of its benchmark (a misspelt one fails here, not as a
  failed row of a GPU job)."""
  fv = flags.FLAGS
  for run in bench_all.runs(3):
    module = importlib.import_module(f'experiments.bench.{run.bench}')
    for args in (run.gpu, run.cpu):
      argv = [run.bench, *args] + ([f'{run.json_flag}=/tmp/x.json'] if run.json_flag else [])
      before, saved = set(fv), sys.argv
      try:
        sys.argv = argv
        cli._define_and_parse(module.define_flags, argv)  # pylint: disable=protected-access
      finally:
        sys.argv = saved
        for name in set(fv) - before:
          delattr(fv, name)
        fv.unparse_flags()
