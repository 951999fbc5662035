"""experiments.lib.multi_study: study definitions, the table's maths on synthetic results, flag errors, and
(integration tier) each study end to end on the tiny config."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy import stats as sps

from act_jax import multi_model, validate
from experiments.lib import multi_study
from experiments.configs import tiny

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_plans_put_the_variants_of_one_shape_into_one_program():
  cfg = tiny.get_config()
  cfg.seed = 5
  (p,) = multi_study.plan(cfg, 'cvae', (True, False), 2)
  assert p['config'].num_models == 4
  assert p['config'].model_overrides == 'seed=5,6,5,6;use_cvae=on,on,off,off'
  validate.train_config(p['config'])
  per = multi_model.model_configs(p['config'])
  assert [bool(c.model.use_cvae) for c in per] == [True, True, False, False]
  assert [int(c.seed) for c in per] == [5, 6, 5, 6]
  (p,) = multi_study.plan(cfg, 'num_demos', (10, 50), 3)
  per = multi_model.model_configs(p['config'])
  assert [int(c.data.num_train_episodes) for c in per] == [10, 10, 10, 50, 50, 50]
  assert [m['variant'] for m in p['models']][::3] == ['demos_10', 'demos_50']
  progs = multi_study.plan(cfg, 'chunk_size', (1, 10), 2)  # shapes differ: one program per chunk size
  assert [q['name'] for q in progs] == ['chunk_1', 'chunk_10']
  assert [int(q['config'].model.chunk_size) for q in progs] == [1, 10]
  assert all(q['config'].model_overrides == 'seed=5,6' for q in progs)
  (p,) = multi_study.plan(cfg, 'seeds', ('paper',), 3)
  assert p['config'].model_overrides == 'seed=5,6,7' and p['config'].num_models == 3
  (p,) = multi_study.plan(cfg, 'cvae', (False,), 1)  # one model: the field itself, a single run
  assert p['config'].num_models == 1 and p['config'].model_overrides == '' and not p['config'].model.use_cvae
  assert cfg.model.use_cvae and cfg.num_models == 1  # the caller's config is not modified


def test_demos_collected_once_cover_the_largest_training_split():
  for ratio in (0.8, 0.5, 0.9):
    e = multi_study.episodes_needed('num_demos', (10, 1000), 50, ratio)
    assert int(ratio * e) >= 1000 and int(ratio * (e - 1)) < 1000
  assert multi_study.episodes_needed('cvae', (True, False), 50, 0.8) == 50
  assert multi_study.episodes_needed('num_demos', (3,), 50, 0.8) == 50


def _results(outcomes: list[bool], strict: list[bool]) -> dict:
  n, k, ks = len(outcomes), sum(outcomes), sum(strict)
  rate = lambda a: {'successes': a, 'trials': n, 'rate': a / n, 'ci95': [0, 1]}  # noqa: E731
  return {
    'success': rate(k),
    'strict_success': rate(ks),
    'per_env': {
      'env_id': list(range(n)),
      'max_reward': [4 if o else 2 for o in outcomes],
      'strict_success': strict,
    },
  }


def test_table_maths_on_synthetic_results():
  rng = np.random.default_rng(0)
  n = 40
  models, outcome = [], {}
  for v, p_ok in ((True, 0.7), (False, 0.3)):
    for j in range(3):
      o = {m: rng.random(n) < (p_ok if m == 'temporal_agg' else p_ok - 0.1) for m in multi_study.MODES}
      outcome[(v, j)] = o
      models.append(
        {
          'variant': multi_study.variant_name('cvae', v),
          'value': v,
          'seed_index': j,
          'seed': j,
          'results': {m: _results(list(o[m]), list(o[m] & (rng.random(n) < 0.5))) for m in o},
        }
      )
  t = multi_study.study_table('cvae', models)
  assert t['reference'] == 'cvae_on'
  off = t['variants'][1]['modes']['temporal_agg']['success']
  rates = [outcome[(False, j)]['temporal_agg'].mean() for j in range(3)]
  assert off['over_seeds']['mean'] == pytest.approx(np.mean(rates))
  assert off['over_seeds']['sd'] == pytest.approx(np.std(rates, ddof=1))
  k = sum(outcome[(False, j)]['temporal_agg'].sum() for j in range(3))
  ci = sps.binomtest(int(k), 3 * n).proportion_ci(method='wilson')
  assert off['pooled']['ci95'] == pytest.approx([ci.low, ci.high])
  # McNemar pooled over seed-paired models, against an independent count and scipy's binomial test
  a = sum(
    int(np.sum(outcome[(False, j)]['temporal_agg'] & ~outcome[(True, j)]['temporal_agg'])) for j in range(3)
  )
  b = sum(
    int(np.sum(~outcome[(False, j)]['temporal_agg'] & outcome[(True, j)]['temporal_agg'])) for j in range(3)
  )
  mc = off['mcnemar']
  assert (mc['this_only'], mc['reference_only'], mc['paired_rollouts']) == (a, b, 3 * n)
  assert mc['p_pooled'] == pytest.approx(sps.binomtest(a, a + b, 0.5).pvalue)
  assert len(mc['p_per_seed']) == 3
  assert 'mcnemar' not in t['variants'][0]['modes']['temporal_agg']['success']  # the reference itself
  assert 'mcnemar' not in t['variants'][0]['modes']['open_loop']['success']  # each mode: its own reference
  assert t['variants'][1]['modes']['open_loop']['success']['mcnemar']['against'] == 'cvae_on open_loop'

  # temporal_agg: open loop against temporal ensembling of the same seed
  ta = [dict(m, variant='paper', value='paper') for m in models if m['value']]
  t = multi_study.study_table('temporal_agg', ta)
  ol = t['variants'][0]['modes']['open_loop']['success']['mcnemar']
  assert ol['against'] == 'paper temporal_agg'
  assert 'mcnemar' not in t['variants'][0]['modes']['temporal_agg']['success']
  # seeds: every seed against seed 0 (None for seed 0 itself)
  t = multi_study.study_table('seeds', ta)
  p = t['variants'][0]['modes']['temporal_agg']['success']['mcnemar']['p_per_seed']
  assert p[0] is None and all(0 <= x <= 1 for x in p[1:])
  md = multi_study.format_markdown(t, 'transfer_cube')
  assert '| paper | temporal_agg | 3 |' in md and 'pooled over seeds' in md


def test_bad_study_input_is_refused():
  with pytest.raises(ValueError, match='unknown study'):
    multi_study.parse_values('dropout', None)
  with pytest.raises(ValueError, match='integers'):
    multi_study.parse_values('num_demos', '10,many')
  with pytest.raises(ValueError, match='demo counts must be >= 1'):
    multi_study.parse_values('num_demos', '0')
  with pytest.raises(ValueError, match='no variants'):
    multi_study.parse_values('seeds', '1,2')
  assert multi_study.parse_values('num_demos', None) == (10, 25, 50, 100, 200, 500, 1000)
  with pytest.raises(ValueError, match='seeds >= 2'):
    multi_study.plan(tiny.get_config(), 'seeds', ('paper',), 1)
  with pytest.raises(ValueError, match='>= 1'):
    multi_study.plan(tiny.get_config(), 'cvae', (True,), 0)


def test_command_line_refuses_a_bad_study_before_any_work(tmp_path):
  wd = tmp_path / 'ab'
  p = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.ablate',
      '--study=seeds',
      '--pipeline.seeds=1',
      f'--pipeline.workdir={wd}',
    ],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert p.returncode == 2, p.stderr
  assert 'error: --study=seeds needs --pipeline.seeds >= 2' in p.stderr
  assert not wd.exists()


# --------------------------------------------------------------------------- integration: end to end
TINY = [
  '--config=experiments/configs/tiny.py',
  '--config.num_steps=4',
  '--config.eval_every=2',
  '--config.checkpoint_every=2',
  '--config.log_every=2',
  '--pipeline.seeds=2',
  '--pipeline.eval_envs=2',
  '--pipeline.eval_group_size=2',
  '--pipeline.eval_episode_len=12',
  '--pipeline.num_videos=0',
  '--pipeline.collect_envs=4',
  '--pipeline.progress=false',
]


def _run_study(tmp_path, study: str, *extra: str) -> tuple[dict, float]:
  wd = tmp_path / 'study'
  t0 = time.time()
  p = subprocess.run(
    [
      sys.executable,
      '-m',
      'experiments.ablate',
      f'--study={study}',
      f'--pipeline.workdir={wd}',
      *TINY,
      *extra,
    ],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=3600,
  )
  assert p.returncode == 0, p.stderr[-4000:]
  name = study if '--pipeline.demo_style=human' not in extra else f'{study}_human'
  table = json.load(open(wd / f'{name}.json'))
  assert (wd / f'{name}.md').exists() and os.path.getsize(wd / f'{name}.png') > 1000
  return table, time.time() - t0


def _check(table: dict, variants: list[str]) -> None:
  assert table['status'] == 'done'
  assert [r['variant'] for r in table['variants']] == variants
  for r in table['variants']:
    assert len(r['seeds']) == 2 and set(r['modes']) == set(multi_study.MODES)
    for cell in r['modes'].values():
      assert cell['success']['pooled']['trials'] == 4  # 2 seeds x 2 envs


@pytest.mark.integration
def test_seeds_study_end_to_end(tmp_path):
  table, _ = _run_study(tmp_path, 'seeds', '--pipeline.num_episodes=4')
  _check(table, ['paper'])
  assert table['variants'][0]['modes']['open_loop']['success']['mcnemar']['p_per_seed'][0] is None


@pytest.mark.integration
def test_temporal_agg_study_end_to_end(tmp_path):
  table, _ = _run_study(tmp_path, 'temporal_agg', '--pipeline.num_episodes=4')
  _check(table, ['paper'])
  assert table['variants'][0]['modes']['open_loop']['success']['mcnemar']['against'] == 'paper temporal_agg'


@pytest.mark.integration
def test_cvae_study_end_to_end_on_human_demos(tmp_path):
  table, _ = _run_study(tmp_path, 'cvae', '--pipeline.num_episodes=4', '--pipeline.demo_style=human')
  _check(table, ['cvae_on', 'cvae_off'])
  assert table['demo_style'] == 'human'


@pytest.mark.integration
def test_num_demos_study_end_to_end(tmp_path):
  table, _ = _run_study(tmp_path, 'num_demos', '--values=2,3', '--pipeline.num_episodes=4')
  _check(table, ['demos_2', 'demos_3'])


@pytest.mark.integration
def test_chunk_size_study_end_to_end(tmp_path):
  table, _ = _run_study(tmp_path, 'chunk_size', '--values=1,5', '--pipeline.num_episodes=4')
  _check(table, ['chunk_1', 'chunk_5'])
  assert table['reference'] is None  # 100 is not among the variants: no McNemar


def _eval_results(
  step=5, num_envs=4, seed=1000, mode='temporal_agg', episode_len=400, ensemble_m=0.01, chunk=10
):
  """A results.json as experiments.lib.checkpoint_eval writes it (the fields the reuse rule reads)."""
  return {
    'checkpoint': {'which': 'best', 'step': step},
    'num_envs': num_envs,
    'seed': seed,
    'mode': mode,
    'episode_len': episode_len,
    'ensemble_m': ensemble_m if mode == 'temporal_agg' else None,
    'query_period': None if mode == 'temporal_agg' else chunk,
    'chunk_size': chunk,
    'success': {'rate': 0.5},
  }


def test_a_study_rerun_with_other_evaluation_settings_evaluates_again(tmp_path, monkeypatch):
  """multi_study._evaluate reuses a part's results.json only when checkpoint_eval.reusable says it
  answers the request: another ensemble m or episode length (or mode) is evaluated again, and its new
  numbers are what the study reports."""
  dirs = [str(tmp_path / 'train' / f'model_{i}') for i in range(2)]
  out = str(tmp_path / 'eval' / 'temporal_agg')
  part = os.path.join(out, 'models_0-1')
  for i in range(2):
    os.makedirs(os.path.join(part, f'model_{i}'))
    with open(os.path.join(part, f'model_{i}', 'results.json'), 'w') as f:
      json.dump(_eval_results(), f)
  monkeypatch.setattr(multi_study, '_best_step', lambda d: 5)
  calls = []

  def fake_run(args, part_dirs):  # what multi_eval.run writes: each model's results.json
    calls.append(args)
    for i in range(len(part_dirs)):
      new = _eval_results(ensemble_m=float(args.ensemble_m), episode_len=args.episode_len or 400)
      new['success'] = {'rate': 0.9}
      with open(os.path.join(args.out, f'model_{i}', 'results.json'), 'w') as f:
        json.dump(new, f)

  monkeypatch.setattr(multi_study.multi_eval, 'run', fake_run)
  kw = dict(
    eval_envs=4,
    eval_seed=1000,
    eval_group_size=4,
    num_videos=0,
    video_size='240x320',
    ensemble_m=0.01,
    eval_episode_len=None,
  )
  res = multi_study._evaluate('transfer_cube', dirs, out, 'temporal_agg', kw)
  assert calls == [] and [r['success']['rate'] for r in res] == [0.5, 0.5]  # same settings: reused
  for change in (dict(ensemble_m=0.1), dict(eval_episode_len=200), dict(eval_envs=8)):
    calls.clear()
    res = multi_study._evaluate('transfer_cube', dirs, out, 'temporal_agg', dict(kw, **change))
    assert len(calls) == 1, change
    assert [r['success']['rate'] for r in res] == [0.9, 0.9], change
    for i in range(2):  # the earlier settings' numbers are back for the next case
      with open(os.path.join(part, f'model_{i}', 'results.json'), 'w') as f:
        json.dump(_eval_results(), f)


def test_one_reuse_rule_for_every_evaluation_caller(tmp_path, monkeypatch):
  """checkpoint_eval.reusable: the same checkpoint, envs, seed, mode, episode length (None = the env's
  400) and, with temporal_agg, ensemble m; the pipeline's run_eval applies it too (an evaluation with
  --episode_len=100 is not reused for the default length)."""
  from experiments.lib import checkpoint_eval, pipeline  # noqa: PLC0415  (heavy: this test only)

  req = dict(step=5, num_envs=4, seed=1000, mode='temporal_agg', episode_len=None, ensemble_m=0.01)
  assert checkpoint_eval.reusable(_eval_results(), **req)
  assert checkpoint_eval.reusable(_eval_results(episode_len=200), **dict(req, episode_len=200))
  for old, change in [
    (_eval_results(episode_len=100), {}),
    (_eval_results(), dict(episode_len=100)),
    (_eval_results(), dict(ensemble_m=0.1)),
    (_eval_results(), dict(step=6)),
    (_eval_results(), dict(seed=1)),
    (_eval_results(), dict(num_envs=5)),
    (_eval_results(), dict(mode='open_loop')),
    (None, {}),
  ]:
    assert not checkpoint_eval.reusable(old, **dict(req, **change)), (old, change)
  open_loop = dict(req, mode='open_loop', ensemble_m=None)
  assert checkpoint_eval.reusable(_eval_results(mode='open_loop'), **open_loop)
  assert not checkpoint_eval.reusable(dict(_eval_results(mode='open_loop'), query_period=5), **open_loop)

  out = str(tmp_path / 'eval')
  os.makedirs(out)
  with open(os.path.join(out, 'results.json'), 'w') as f:
    json.dump(_eval_results(episode_len=100), f)

  class _Ckpt:
    def __init__(self, d):
      self.best = type('B', (), {'latest_step': staticmethod(lambda: 5)})()

    def close(self):
      pass

  monkeypatch.setattr(pipeline.ckpt_lib, 'Checkpointer', _Ckpt)
  ran = []
  monkeypatch.setattr(pipeline.checkpoint_eval, 'run', lambda args: ran.append(args) or _eval_results())
  res, reused = pipeline.run_eval(
    'transfer_cube', 'train', out, 'temporal_agg', 4, 1000, 4, None, 0, '240x320', 0.01
  )
  assert not reused and len(ran) == 1
  with open(os.path.join(out, 'results.json'), 'w') as f:
    json.dump(_eval_results(), f)
  res, reused = pipeline.run_eval(
    'transfer_cube', 'train', out, 'temporal_agg', 4, 1000, 4, None, 0, '240x320', 0.01
  )
  assert reused and len(ran) == 1
