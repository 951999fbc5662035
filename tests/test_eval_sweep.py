"""The evaluation sweep: settings parsed from the flags, and the sweep table from real results."""

import json
import os

import numpy as np
import pytest

from act_jax import compare
from experiments.lib import eval_sweep

SWEEP = os.path.join(
  os.path.dirname(__file__), '..', 'docs', 'results', 'transfer_cube_lrb4_h100_2026-12-13', 'sweep'
)


def test_settings_from_flags():
  assert eval_sweep.settings(True, None, None) == [
    {'label': 'm0.01', 'temporal_agg': True, 'm': 0.01, 'query_period': None}
  ]
  got = eval_sweep.settings(True, '0.01, 0.5,0', None)
  assert [s['m'] for s in got] == [0.01, 0.5, 0.0] and [s['label'] for s in got] == ['m0.01', 'm0.5', 'm0']
  assert eval_sweep.settings(False, None, None) == [
    {'label': 'open_loop', 'temporal_agg': False, 'm': 0.01, 'query_period': None}
  ]
  got = eval_sweep.settings(False, None, '25,50,100')
  assert [s['query_period'] for s in got] == [25, 50, 100] and not any(s['temporal_agg'] for s in got)
  assert [s['label'] for s in got] == ['period25', 'period50', 'period100']


@pytest.mark.parametrize(
  'temporal_agg,m,qp,match',
  [
    (True, None, '10', 'for open-loop execution'),
    (False, '0.1', None, 'add --temporal_agg'),
    (True, '0.1,abc', None, "numbers, got 'abc'"),
    (False, None, '10,2.5', "integers, got '2.5'"),
    (True, '0.1,,0.5', None, 'comma-separated list'),
    (True, '0.1,0.1', None, 'twice'),
    (True, 'nan', None, 'finite'),
  ],
)
def test_settings_bad_flags(temporal_agg, m, qp, match):
  with pytest.raises(ValueError, match=match):
    eval_sweep.settings(temporal_agg, m, qp)


def test_check_periods():
  eval_sweep.check_periods(eval_sweep.settings(False, None, '1,100'), 100)
  with pytest.raises(ValueError, match=r'\[0, 101\] outside \[1, chunk_size=100\]'):
    eval_sweep.check_periods(eval_sweep.settings(False, None, '0,50,101'), 100)


def _load(name):
  with open(os.path.join(SWEEP, name)) as f:
    return json.load(f)


def test_summarize_the_session7_sweep(tmp_path):
  """The table of two committed H100 evaluations (same seed-0 starts): rates copied from each results.json,
  the env-by-env counts equal compare_evals' on the same files, the files are written."""
  runs = [_load('temporal_agg_m0.1.json'), _load('temporal_agg_m0.5.json')]
  sweep = eval_sweep.settings(True, '0.1,0.5', None)
  table = eval_sweep.summarize(str(tmp_path / 'new'), sweep, runs)  # the folder is made if missing
  assert [r['label'] for r in table['rows']] == ['m0.1', 'm0.5'] and table['baseline'] == 'm0.1'
  assert table['num_envs'] == 500 and table['seed'] == 0
  assert table['rows'][1]['success']['successes'] == 324 and table['rows'][0]['success']['successes'] == 290
  ref = compare.compare(
    os.path.join(SWEEP, 'temporal_agg_m0.5.json'),
    os.path.join(SWEEP, 'temporal_agg_m0.1.json'),
    str(tmp_path / 'cmp'),
  )
  vs = table['rows'][1]['vs_first']
  assert (vs['a_only'], vs['b_only'], vs['both'], vs['neither']) == (58, 24, 266, 152)
  assert vs == ref['paper_metric'] and table['rows'][1]['vs_first_strict'] == ref['strict']
  assert table['rows'][0]['vs_first']['a_only'] == 0 == table['rows'][0]['vs_first']['b_only']
  with open(tmp_path / 'new' / 'sweep.json') as f:
    assert json.load(f)['rows'][1]['label'] == 'm0.5'
  md = (tmp_path / 'new' / 'sweep.md').read_text()
  assert 'temporal ensembling m=0.5 | 64.8 % [60.5, 68.9] | 53.0 % [48.6, 57.3]' in md
  assert '+58 / -24, p = 0.00022' in md
  assert os.path.getsize(tmp_path / 'new' / 'sweep.png') > 0


def test_summarize_refuses_different_starts(tmp_path):
  a = _load('temporal_agg_m0.1.json')
  b = dict(a, seed=1)
  with pytest.raises(ValueError, match='same envs'):
    eval_sweep.summarize(str(tmp_path), eval_sweep.settings(True, '0.1,0.5', None), [a, b])
  c = dict(a, per_env=dict(a['per_env'], env_id=list(np.arange(1, 501))))
  with pytest.raises(ValueError, match='same envs'):
    eval_sweep.summarize(str(tmp_path), eval_sweep.settings(True, '0.1,0.5', None), [a, c])
