"""Paired comparison of two evaluations over the same start states (McNemar's exact test).

Two evaluations of the same task with the same seed and env ids reset env i to the same initial object
poses, so their outcomes can be compared env by env instead of as two independent rates:
- the 2x2 table of successes (both, A only, B only, neither), for the paper's metric and the strict one;
- McNemar's exact test on the discordant envs: under "A and B succeed equally often", the A-only
  count is Binomial(A-only + B-only, 1/2), and the two-sided p-value comes from it;
- the cross-table of the highest reward stage each env reached in A and in B.
The paired test is far more sensitive than comparing two Wilson intervals. Used by
`python -m experiments.analysis.compare_evals`, the evaluation sweeps and the reproduce report.
"""

from __future__ import annotations

import json
import os

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from act_jax.atomic_io import save_figure_atomic, write_json_atomic
from act_jax.stats import mcnemar_exact_p


def paired_table(a: np.ndarray, b: np.ndarray) -> dict:
  """Counts of (A success, B success) over paired envs, the two rates, and McNemar's exact p."""
  a, b = np.asarray(a, bool), np.asarray(b, bool)
  both, a_only = int(np.sum(a & b)), int(np.sum(a & ~b))
  b_only, neither = int(np.sum(~a & b)), int(np.sum(~a & ~b))
  n = len(a)
  return {
    'envs': n,
    'both': both,
    'a_only': a_only,
    'b_only': b_only,
    'neither': neither,
    'a_rate': (both + a_only) / n,
    'b_rate': (both + b_only) / n,
    'difference': (a_only - b_only) / n,
    'mcnemar_exact_p': mcnemar_exact_p(a_only, b_only),
  }


def stage_crosstab(a_stage: np.ndarray, b_stage: np.ndarray, max_stage: int = 4) -> list[list[int]]:
  """(max_stage + 1) x (max_stage + 1) counts: row = highest stage in A, column = highest stage in B."""
  tab = np.zeros((max_stage + 1, max_stage + 1), np.int64)
  np.add.at(tab, (np.asarray(a_stage, int), np.asarray(b_stage, int)), 1)
  return tab.tolist()


def _load(path: str) -> dict:
  if not os.path.exists(path):
    raise ValueError(
      f'{path} does not exist; pass the results.json files of two python -m experiments.eval runs.'
    )
  with open(path) as f:
    res = json.load(f)
  if 'per_env' not in res:
    raise ValueError(
      f'{path} has no per_env outcomes; it is not a results.json of python -m experiments.eval.'
    )
  return res


def _label(res: dict, path: str) -> str:
  mode = res.get('mode', '?')
  if mode == 'temporal_agg':
    return f"temporal_agg m={res.get('ensemble_m')}"
  if mode == 'open_loop':
    return f"open_loop every {res.get('query_period')}"
  return os.path.basename(os.path.dirname(os.path.abspath(path))) or mode


def compare(path_a: str, path_b: str, out_dir: str | None = None) -> dict:
  """Reads two results.json, checks that they evaluated the same start states, writes compare.json/png."""
  ra, rb = _load(path_a), _load(path_b)
  for key in ('task', 'seed'):
    if ra.get(key) != rb.get(key):
      raise ValueError(
        f'the two evaluations differ in {key} ({ra.get(key)!r} vs {rb.get(key)!r}): their envs '
        'start from different states, so they cannot be compared env by env.'
      )
  ids_a, ids_b = list(ra['per_env']['env_id']), list(rb['per_env']['env_id'])
  common = sorted(set(ids_a) & set(ids_b))
  if not common:
    raise ValueError(
      'the two evaluations share no env id; evaluate both with the same --seed and envs 0..N-1.'
    )
  ia = {e: i for i, e in enumerate(ids_a)}
  ib = {e: i for i, e in enumerate(ids_b)}
  pa, pb = [ia[e] for e in common], [ib[e] for e in common]
  max_stage = 4
  sa = np.asarray(ra['per_env']['max_reward'])[pa]
  sb = np.asarray(rb['per_env']['max_reward'])[pb]
  out = {
    'task': ra['task'],
    'seed': ra['seed'],
    'paired_envs': len(common),
    'a': {'results': path_a, 'label': _label(ra, path_a), 'envs': len(ids_a)},
    'b': {'results': path_b, 'label': _label(rb, path_b), 'envs': len(ids_b)},
    'paper_metric': paired_table(sa >= max_stage, sb >= max_stage),
    'stage_crosstab': stage_crosstab(sa, sb, max_stage),
  }
  if 'strict_success' in ra['per_env'] and 'strict_success' in rb['per_env']:
    out['strict'] = paired_table(
      np.asarray(ra['per_env']['strict_success'])[pa], np.asarray(rb['per_env']['strict_success'])[pb]
    )
  out_dir = out_dir or os.path.dirname(os.path.abspath(path_a))
  os.makedirs(out_dir, exist_ok=True)
  write_json_atomic(os.path.join(out_dir, 'compare.json'), out)
  _plot(os.path.join(out_dir, 'compare.png'), out)
  return out


def _plot(path: str, out: dict) -> None:
  matplotlib.use('Agg')

  tab = np.asarray(out['stage_crosstab'])
  fig, ax = plt.subplots(figsize=(5.2, 4.6))
  ax.imshow(tab, cmap='Blues')
  for (i, j), v in np.ndenumerate(tab):
    ax.text(j, i, str(v), ha='center', va='center', color='white' if v > tab.max() / 2 else 'black')
  ax.set_xlabel(f"highest stage, B: {out['b']['label']}")
  ax.set_ylabel(f"highest stage, A: {out['a']['label']}")
  pm = out['paper_metric']
  ax.set_title(
    f"{out['task']}, {pm['envs']} paired envs: A {100 * pm['a_rate']:.1f} %, "
    f"B {100 * pm['b_rate']:.1f} %\nA only {pm['a_only']}, B only {pm['b_only']}, "
    f"McNemar p = {pm['mcnemar_exact_p']:.2g}",
    fontsize=9,
  )
  fig.tight_layout()
  save_figure_atomic(fig, path, dpi=120)
  plt.close(fig)


def format_table(out: dict) -> str:
  lines = [
    f"{out['task']}, seed {out['seed']}, {out['paired_envs']} paired envs; "
    f"A = {out['a']['label']}, B = {out['b']['label']}"
  ]
  for name in ('paper_metric', 'strict'):
    if name in out:
      t = out[name]
      lines.append(
        f"{name:12s} A {100 * t['a_rate']:5.1f} %  B {100 * t['b_rate']:5.1f} %  both {t['both']}  "
        f"A only {t['a_only']}  B only {t['b_only']}  neither {t['neither']}  "
        f"McNemar exact p = {t['mcnemar_exact_p']:.3g}"
      )
  return '\n'.join(lines)
