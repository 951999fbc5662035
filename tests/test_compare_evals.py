"""Paired comparison of two evaluations: McNemar's exact test and the env-by-env tables."""

import json
import math
import os
from fractions import Fraction

import numpy as np
import pytest

from act_jax import compare, stats
from experiments.lib import cli
from experiments.analysis import compare_evals

RESULTS = os.path.join(
  os.path.dirname(__file__), '..', 'docs', 'results', 'transfer_cube_cal_lrb4_h100_2026-12-13'
)


def _exact_p(b, c):
  """Reference: the two-sided exact McNemar p from integer binomial coefficients, as an exact fraction."""
  n, k = b + c, min(b, c)
  return min(Fraction(1), 2 * Fraction(sum(math.comb(n, i) for i in range(k + 1)), 2**n))


@pytest.mark.parametrize('b,c', [(1, 5), (0, 7), (4, 4), (12, 3), (350, 17), (600, 560), (2, 0)])
def test_mcnemar_exact_p_equals_the_binomial_tail(b, c):
  assert stats.mcnemar_exact_p(b, c) == pytest.approx(float(_exact_p(b, c)), rel=1e-9, abs=1e-300)
  assert stats.mcnemar_exact_p(b, c) == stats.mcnemar_exact_p(c, b)


def test_mcnemar_textbook_value_and_edge_cases():
  assert stats.mcnemar_exact_p(1, 5) == pytest.approx(0.21875)  # 2 * (1 + 6) / 64
  assert stats.mcnemar_exact_p(0, 0) == 1.0
  with pytest.raises(ValueError, match='>= 0'):
    stats.mcnemar_exact_p(-1, 3)


def test_paired_table_counts():
  a = np.array([1, 1, 0, 0, 1, 0], bool)
  b = np.array([1, 0, 1, 0, 0, 0], bool)
  t = compare.paired_table(a, b)
  assert (t['both'], t['a_only'], t['b_only'], t['neither']) == (1, 2, 1, 2)
  assert t['a_rate'] == pytest.approx(0.5) and t['b_rate'] == pytest.approx(2 / 6)


def _write(path, seed, env_ids, max_reward, strict, mode='open_loop'):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, 'w') as f:
    json.dump(
      {
        'task': 'transfer_cube',
        'seed': seed,
        'mode': mode,
        'query_period': 100,
        'ensemble_m': 0.01,
        'per_env': {'env_id': env_ids, 'max_reward': max_reward, 'strict_success': strict},
      },
      f,
    )
  return path


def test_compare_pairs_envs_by_id_and_refuses_different_starts(tmp_path):
  a = _write(str(tmp_path / 'a' / 'results.json'), 3, [0, 1, 2, 3], [4, 4, 1, 0], [True, False, False, False])
  # B lists its envs in another order and has one env A lacks: only ids 0..3 pair, matched by id.
  b = _write(
    str(tmp_path / 'b' / 'results.json'),
    3,
    [3, 2, 1, 0, 9],
    [4, 2, 4, 1, 4],
    [True, False, True, False, True],
    mode='temporal_agg',
  )
  out = compare.compare(a, b, str(tmp_path / 'cmp'))
  pm = out['paper_metric']
  assert out['paired_envs'] == 4
  assert (pm['both'], pm['a_only'], pm['b_only'], pm['neither']) == (
    1,
    1,
    1,
    1,
  )  # env 1 both, 0 A, 3 B, 2 none
  tab = np.asarray(out['stage_crosstab'])
  assert tab[4, 1] == 1 and tab[4, 4] == 1 and tab[1, 2] == 1 and tab[0, 4] == 1 and tab.sum() == 4
  assert (out['strict']['a_only'], out['strict']['b_only']) == (1, 2)
  assert os.path.exists(tmp_path / 'cmp' / 'compare.png')
  with open(tmp_path / 'cmp' / 'compare.json') as f:
    assert json.load(f)['paper_metric'] == pm
  other_seed = _write(str(tmp_path / 'c' / 'results.json'), 4, [0, 1], [4, 4], [True, True])
  with pytest.raises(ValueError, match='seed'):
    compare.compare(a, other_seed)
  with pytest.raises(ValueError, match='does not exist'):
    compare.compare(str(tmp_path / 'missing.json'), a)


def test_cli_on_the_session_3_h100_evaluations(tmp_path, capsys):
  """The committed 1000-rollout GPU results: open loop vs temporal ensembling over the same 1000 starts."""
  out = cli.call(
    compare_evals,
    [
      os.path.join(RESULTS, 'eval_open_loop', 'results.json'),
      os.path.join(RESULTS, 'eval_temporal_agg', 'results.json'),
      f'--out={tmp_path}',
    ],
  )
  pm = out['paper_metric']
  assert out['paired_envs'] == 1000
  assert (pm['both'], pm['a_only'], pm['b_only'], pm['neither']) == (325, 350, 17, 308)
  assert pm['a_rate'] == pytest.approx(0.675) and pm['b_rate'] == pytest.approx(0.342)
  assert pm['mcnemar_exact_p'] < 1e-60
  tab = np.asarray(out['stage_crosstab'])
  assert tab.sum() == 1000 and tab[4, 2] == 203 and tab[4, 1] == 140  # the counts in BUILD_NOTES
  assert 'McNemar exact p' in capsys.readouterr().out
