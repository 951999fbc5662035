"""Several ways to execute one checkpoint, compared on the same start states (`experiments.eval`'s sweep).

  python -m experiments.eval --workdir=W --temporal_agg --ensemble_m=0.01,0.1,0.5 --num_envs=500
  python -m experiments.eval --workdir=W --query_period=25,50,100 --num_envs=500

Each setting is one whole evaluation (its own results.json, videos and joint plot in OUT/<label>/);
this module parses the settings from the flags before anything runs, and writes the sweep's table:
OUT/sweep.json, sweep.md and sweep.png (paper and strict success with Wilson 95 % intervals per
setting, and each setting against the first one env by env, with McNemar's exact test, since every
setting starts env i from the same state).
"""

from __future__ import annotations

import os
from typing import Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from act_jax import compare
from act_jax.ensemble import DEFAULT_M
from envs_mjx import tasks
from act_jax.atomic_io import save_figure_atomic, write_json_atomic, write_text_atomic


def _parse_list(text: str, kind: type, flag: str) -> tuple:
  items = [s.strip() for s in str(text).split(',')]
  if any(not s for s in items):
    raise ValueError(f'{flag} takes one value or a comma-separated list, got {text!r}.')
  out = []
  for s in items:
    try:
      out.append(kind(s))
    except ValueError:
      raise ValueError(
        f'{flag} takes {"integers" if kind is int else "numbers"}, got {s!r} in {text!r}.'
      ) from None
  if len(set(out)) != len(out):
    raise ValueError(f'{flag} lists a value twice: {text!r}.')
  return tuple(out)


def settings(temporal_agg: bool, ensemble_m: str | None, query_period: str | None) -> list[dict]:
  """The evaluations the flags ask for: [{'label', 'temporal_agg', 'm', 'query_period'}], in flag order.

  ensemble_m / query_period: the raw flag text (one value or a comma-separated list) or None.
  """

  if temporal_agg:
    if query_period is not None:
      raise ValueError('--query_period is for open-loop execution; drop it or --temporal_agg.')
    ms = _parse_list(ensemble_m, float, '--ensemble_m') if ensemble_m is not None else (DEFAULT_M,)
    if any(not np.isfinite(m) for m in ms):
      raise ValueError(f'--ensemble_m must be finite, got {ensemble_m!r}.')
    return [{'label': f'm{m:g}', 'temporal_agg': True, 'm': m, 'query_period': None} for m in ms]
  if ensemble_m is not None:
    raise ValueError('--ensemble_m is the temporal ensemble\'s decay; add --temporal_agg or drop it.')
  if query_period is None:
    return [{'label': 'open_loop', 'temporal_agg': False, 'm': DEFAULT_M, 'query_period': None}]
  qps = _parse_list(query_period, int, '--query_period')
  return [{'label': f'period{p}', 'temporal_agg': False, 'm': DEFAULT_M, 'query_period': p} for p in qps]


def check_periods(sweep: Sequence[dict], chunk_size: int) -> None:
  """Every open-loop period in [1, chunk_size]: checked before the first evaluation runs."""
  bad = [
    s['query_period']
    for s in sweep
    if s['query_period'] is not None and not 1 <= s['query_period'] <= chunk_size
  ]
  if bad:
    raise ValueError(
      f'--query_period {bad} outside [1, chunk_size={chunk_size}]: a chunk cannot be '
      'executed beyond its last prediction.'
    )


def describe(setting: dict, chunk_size: int) -> str:
  if setting['temporal_agg']:
    return f"temporal ensembling m={setting['m']:g}"
  return f"open loop, query every {setting['query_period'] or chunk_size}"


def summarize(out_dir: str, sweep: Sequence[dict], results: Sequence[dict]) -> dict:
  """Writes OUT/sweep.json, sweep.md and sweep.png from each setting's results dict; returns the table."""

  if len(sweep) != len(results) or not results:
    raise ValueError('summarize needs one results dict per setting.')
  first = results[0]
  base_ok = np.asarray(first['per_env']['max_reward']) >= tasks.MAX_STAGE
  base_strict = first['per_env'].get('strict_success')
  rows = []
  for s, r in zip(sweep, results):
    if r['per_env']['env_id'] != first['per_env']['env_id'] or r['seed'] != first['seed']:
      raise ValueError('the settings of a sweep must evaluate the same envs (same seed and count).')
    ok = np.asarray(r['per_env']['max_reward']) >= tasks.MAX_STAGE
    row = {
      'label': s['label'],
      'execution': describe(s, r['chunk_size']),
      'mode': r['mode'],
      'ensemble_m': r['ensemble_m'],
      'query_period': r['query_period'],
      'results': os.path.join(s['label'], 'results.json'),
      'success': r['success'],
      'strict_success': r.get('strict_success'),
      'reward_at_least': r['reward_at_least'],
      'mean_return': r['mean_return'],
      'rollout_s': r['timing']['rollout_s'],
      'compile_s': r['timing']['compile_s'],
      'vs_first': compare.paired_table(ok, base_ok),
    }
    strict = r['per_env'].get('strict_success')
    if strict is not None and base_strict is not None:
      row['vs_first_strict'] = compare.paired_table(strict, base_strict)
    rows.append(row)
  table = {
    'task': first['task'],
    'seed': first['seed'],
    'num_envs': first['num_envs'],
    'checkpoint': first['checkpoint'],
    'episode_len': first['episode_len'],
    'baseline': rows[0]['label'],
    'rows': rows,
  }
  os.makedirs(out_dir, exist_ok=True)
  write_json_atomic(os.path.join(out_dir, 'sweep.json'), table)
  write_text_atomic(os.path.join(out_dir, 'sweep.md'), format_table(table) + '\n')
  _plot(os.path.join(out_dir, 'sweep.png'), table)
  return table


def _cell(s: dict | None) -> str:
  if s is None:
    return 'n/a'
  lo, hi = s['ci95']
  return f"{100 * s['rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def format_table(table: dict) -> str:
  lines = [
    f"# Sweep: {table['task']}, checkpoint {table['checkpoint']['which']} step "
    f"{table['checkpoint']['step']}, {table['num_envs']} envs, seed {table['seed']}",
    '',
    'Every setting starts env i from the same state; "vs first" counts the envs that succeed '
    f"only in this setting / only in {table['baseline']}, with McNemar's exact p.",
    '',
    '| execution | paper metric [95 % CI] | strict [95 % CI] | reward >= 2 | vs first (paper) | '
    'vs first (strict) | rollouts s |',
    '|---|---|---|---|---|---|---|',
  ]
  for i, r in enumerate(table['rows']):

    def vs(t):
      return '' if i == 0 or t is None else f"+{t['a_only']} / -{t['b_only']}, p = {t['mcnemar_exact_p']:.2g}"

    lines.append(
      f"| {r['execution']} | {_cell(r['success'])} | {_cell(r['strict_success'])} | "
      f"{100 * r['reward_at_least']['2']['share']:.1f} % | {vs(r['vs_first'])} | "
      f"{vs(r.get('vs_first_strict'))} | {r['rollout_s']:.1f} |"
    )
  return '\n'.join(lines)


def _plot(path: str, table: dict) -> None:
  matplotlib.use('Agg')

  rows = table['rows']
  x = np.arange(len(rows))
  fig, ax = plt.subplots(figsize=(max(4.5, 1.3 * len(rows) + 2), 3.8))
  for off, key, name in ((-0.1, 'success', 'paper metric'), (0.1, 'strict_success', 'strict')):
    pts = [(i, r[key]) for i, r in enumerate(rows) if r.get(key)]
    if not pts:
      continue
    xs = np.array([i for i, _ in pts]) + off
    rate = np.array([100 * s['rate'] for _, s in pts])
    lo = rate - np.array([100 * s['ci95'][0] for _, s in pts])
    hi = np.array([100 * s['ci95'][1] for _, s in pts]) - rate
    ax.errorbar(xs, rate, yerr=[lo, hi], fmt='o', capsize=4, label=name)
  ax.set_xticks(
    x,
    [r['execution'].replace('temporal ensembling ', 'TE ').replace('open loop, ', 'OL ') for r in rows],
    fontsize=8,
    rotation=15,
  )
  ax.set_ylabel('success (%), 95 % CI')
  ax.set_ylim(0, 100)
  ax.grid(axis='y', alpha=0.3)
  ax.legend(fontsize=8)
  ax.set_title(f"{table['task']}, {table['num_envs']} envs, seed {table['seed']}", fontsize=9)
  fig.tight_layout()
  save_figure_atomic(fig, path, dpi=110)
  plt.close(fig)
