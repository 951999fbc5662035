"""The paper's ablations as multi-model programs: every variant trained with several training seeds, the
variants of one study (where their arrays have the same shapes) as the models of ONE training program
(act_jax.multi_model: `config.num_models`, `config.model_overrides`), all evaluated on the same start
states with and without temporal ensembling, then one table and one plot beside the paper's finding.

Studies (`STUDIES`):
- seeds: the paper configuration, S seeds (the spread a single run hides; McNemar of seed s vs seed 0);
- temporal_agg: the same S models, the temporal-ensemble column against the open-loop one;
- cvae: CVAE on / off (per-model `use_cvae`), 2 S models of one program;
- num_demos: training on the first n demos of the training split (per-model `num_train_episodes`);
- chunk_size: changes the arrays' shapes, so one program per chunk size, each with its S seeds.

Layout under WORKDIR: data[_<style>][_<episodes>]/ (the demos, collected once), <study>/<program>/train
(a multi-model workdir), <study>/<program>/eval/<mode>/models_<a>-<b>/ (experiments.lib.multi_eval output;
on the CPU at most constants.CPU_MAX_BATCH models per evaluation program), and the table
<study>.json / .md / .png (<study>_<style> for non-scripted demos).

McNemar: each model is paired with the reference model of the same seed index (for `seeds`: seed 0) on
the same env ids; the discordant counts of all seeds are summed (pooled over seeds) for the exact test.
The per-seed p-values are in the JSON too.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from typing import Any, Sequence

import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from act_jax import checkpoint as ckpt_lib
from act_jax import folder_lock, multi_model, stats, validate
from envs_mjx import constants, tasks
from experiments.lib import checkpoint_eval, multi_eval, pipeline
from act_jax.atomic_io import save_figure_atomic, write_json_atomic, write_text_atomic

MODES = pipeline.EVAL_MODES
MIN_CALL_S = 30.0  # below this much time left, a program's training is not started (the rerun does)

# study -> what it varies. kind: 'override' (a per-model field of one program), 'program' (a field that
# changes shapes: one program per value), 'none' (the paper configuration only). reference: the variant
# value every other is compared with (McNemar); ref_mode: compare every mode against this mode instead.
STUDIES: dict[str, dict[str, Any]] = {
  'seeds': {
    'kind': 'none',
    'values': ('paper',),
    'reference': 'paper',
    'label': 'config',
    'paper': 'the paper reports single training runs; no spread over training seeds is given',
  },
  'temporal_agg': {
    'kind': 'none',
    'values': ('paper',),
    'reference': 'paper',
    'ref_mode': 'temporal_agg',
    'label': 'config',
    'paper': 'temporal ensembling +3.3 % success',
  },
  'cvae': {
    'kind': 'override',
    'field': 'use_cvae',
    'values': (True, False),
    'reference': True,
    'label': 'cvae',
    'paper': 'removing the CVAE: no change on scripted data, 35.3 % -> 2 % on human data',
  },
  'num_demos': {
    'kind': 'override',
    'field': 'num_train_episodes',
    'values': (10, 25, 50, 100, 200, 500, 1000),
    'reference': 50,
    'label': 'demos',
    'paper': 'the paper trains on 50 demos per task (no demo-count sweep is reported)',
  },
  'chunk_size': {
    'kind': 'program',
    'field': 'model.chunk_size',
    'values': (1, 10, 50, 100),
    'reference': 100,
    'label': 'chunk',
    'paper': 'success rises with chunk size up to about 100',
  },
}


# --------------------------------------------------------------------------- definitions
def parse_values(study: str, text: str | None) -> tuple:
  """The variants of `study`: --values parsed to the field's type, or the paper's values."""
  if study not in STUDIES:
    raise ValueError(f'unknown study {study!r}; choose from {", ".join(STUDIES)}.')
  info = STUDIES[study]
  if not text:
    return info['values']
  if info['kind'] == 'none':
    raise ValueError(f'--study={study} has no variants; leave --values out (it uses --pipeline.seeds).')
  out: list = []
  for item in (s.strip() for s in text.split(',')):
    if study in ('chunk_size', 'num_demos'):
      try:
        v: Any = int(item)
      except ValueError:
        raise ValueError(f'--values for {study} takes integers, got {item!r}.') from None
      if v < 1:
        what = 'chunk sizes' if study == 'chunk_size' else 'demo counts'
        raise ValueError(f'{what} must be >= 1, got {v}.')
    else:
      if item.lower() not in ('true', 'false', 'on', 'off'):
        raise ValueError(f'--values for cvae takes true/false (or on/off), got {item!r}.')
      v = item.lower() in ('true', 'on')
    out.append(v)
  if len(set(out)) != len(out):
    raise ValueError(f'--values repeats a value: {text!r}.')
  return tuple(out)


def variant_name(study: str, value) -> str:
  """A variant's name, e.g. 'chunk_10', 'cvae_off', 'demos_50', 'paper'."""
  if STUDIES[study]['kind'] == 'none':
    return str(value)
  label = STUDIES[study]['label']
  if isinstance(value, bool):
    return f"{label}_{'on' if value else 'off'}"
  return f'{label}_{value}'


def episodes_needed(study: str, values: Sequence, num_episodes: int, train_ratio: float) -> int:
  """Demos to collect: `num_episodes`, or for num_demos the fewest whose training split (act_jax.data's
  int(ratio E), validation non-empty) holds the largest value."""
  if study != 'num_demos':
    return num_episodes
  need = max(values)
  e = max(num_episodes, 2, math.ceil(need / train_ratio))
  while min(int(train_ratio * e), e - 1) < need:
    e += 1
  return e


def _override_text(v) -> str:
  return ('on' if v else 'off') if isinstance(v, bool) else str(v)


def plan(config, study: str, values: Sequence, seeds: int) -> list[dict]:
  """The training programs of a study: [{'name', 'config' (num_models, model_overrides set), 'models':
  [{'variant', 'value', 'seed_index', 'seed'}] in model order}]. Seeds are config.seed + j, the same j
  for every variant, so model (variant, j) pairs with (reference, j)."""
  if seeds < 1:
    raise ValueError(f'--pipeline.seeds must be >= 1, got {seeds}.')
  if study == 'seeds' and seeds < 2:
    raise ValueError('--study=seeds needs --pipeline.seeds >= 2 (the spread over training seeds).')
  info = STUDIES[study]
  base_seed = int(config.seed)
  groups = [[v] for v in values] if info['kind'] == 'program' else [list(values)]
  programs = []
  for group in groups:
    c = copy.deepcopy(config)
    name = study if info['kind'] != 'program' else variant_name(study, group[0])
    if info['kind'] == 'program':
      *parents, leaf = info['field'].split('.')
      node = c
      for p in parents:
        node = node[p]
      node[leaf] = group[0]
    models = [
      {'variant': variant_name(study, v), 'value': v, 'seed_index': j, 'seed': base_seed + j}
      for v in group
      for j in range(seeds)
    ]
    overrides = []
    if len(models) > 1:
      overrides.append('seed=' + ','.join(str(m['seed']) for m in models))
      if info['kind'] == 'override':
        overrides.append(f"{info['field']}=" + ','.join(_override_text(m['value']) for m in models))
    elif info['kind'] == 'override':  # one model: set the field itself
      *parents, leaf = validate.MODEL_OVERRIDE_FIELDS[info['field']].split('.')
      node = c
      for q in parents:
        node = node[q]
      node[leaf] = models[0]['value']
    with c.unlocked():
      c.num_models = len(models)
      c.model_overrides = ';'.join(overrides)
    programs.append({'name': name, 'config': c, 'models': models})
  return programs


# --------------------------------------------------------------------------- table maths
def _outcomes(res: dict, metric: str) -> dict[int, bool]:
  pe = res['per_env']
  if metric == 'success':
    ok = np.asarray(pe['max_reward']) >= tasks.MAX_STAGE
  else:
    ok = np.asarray(pe['strict_success'], bool)
  return dict(zip((int(e) for e in pe['env_id']), (bool(x) for x in ok)))


def _mean_sd(values: Sequence[float]) -> dict:
  v = np.asarray(values, np.float64)
  return {
    'mean': float(v.mean()),
    'sd': float(v.std(ddof=1)) if len(v) > 1 else 0.0,
    'min': float(v.min()),
    'max': float(v.max()),
    'n': int(len(v)),
  }


def mcnemar_counts(a: dict[int, bool], b: dict[int, bool]) -> tuple[int, int, int]:
  """(a_only, b_only, paired envs) over the env ids both evaluated."""
  common = sorted(set(a) & set(b))
  a_only = sum(1 for e in common if a[e] and not b[e])
  b_only = sum(1 for e in common if b[e] and not a[e])
  return a_only, b_only, len(common)


def study_table(study: str, models: Sequence[dict], reference=None) -> dict:
  """The study's numbers from each model's results: `models` = [{'variant', 'value', 'seed_index', 'seed',
  'results': {mode: that model's results.json}}]. Per variant and mode and metric (paper metric
  'success', 'strict'): each seed's rate with its Wilson 95 % interval, mean +- sd (ddof 1) over seeds,
  the pooled rate over all seeds' rollouts with its Wilson interval, and McNemar's exact p against the
  reference (variant `reference`, default the study's; mode ref_mode or the same mode): pooled over
  seeds (discordant counts summed over seed-paired models) and per seed."""
  info = STUDIES[study]
  ref_value = info['reference'] if reference is None else reference
  ref_name = variant_name(study, ref_value)
  by_key = {(m['variant'], m['seed_index']): m for m in models}
  names = list(dict.fromkeys(m['variant'] for m in models))
  if ref_name not in names:
    ref_name = None
  rows = []
  for name in names:
    ms = sorted((m for m in models if m['variant'] == name), key=lambda m: m['seed_index'])
    row: dict[str, Any] = {
      'variant': name,
      'value': ms[0]['value'],
      'seeds': [m['seed'] for m in ms],
      'modes': {},
    }
    for mode in MODES:
      if not all(mode in m['results'] for m in ms):
        continue
      cell: dict[str, Any] = {}
      for metric, key in (('success', 'success'), ('strict', 'strict_success')):
        if not all(m['results'][mode].get(key) for m in ms):
          continue
        per = [m['results'][mode][key] for m in ms]
        k, n = sum(p['successes'] for p in per), sum(p['trials'] for p in per)
        entry: dict[str, Any] = {
          'per_seed': [stats.rate_summary(p['successes'], p['trials']) for p in per],
          'over_seeds': _mean_sd([p['successes'] / p['trials'] for p in per]),
          'pooled': stats.rate_summary(k, n),
        }
        ref_mode = info.get('ref_mode', mode)
        if ref_name is not None and (study == 'seeds' or (name, mode) != (ref_name, ref_mode)):
          tot_a = tot_b = tot_n = 0
          per_p = []
          for m in ms:
            j = 0 if study == 'seeds' else m['seed_index']
            r = by_key.get((ref_name, j))
            if r is None or ref_mode not in r['results'] or (r is m and ref_mode == mode):
              per_p.append(None)
              continue
            a_only, b_only, npair = mcnemar_counts(
              _outcomes(m['results'][mode], metric), _outcomes(r['results'][ref_mode], metric)
            )
            tot_a, tot_b, tot_n = tot_a + a_only, tot_b + b_only, tot_n + npair
            per_p.append(stats.mcnemar_exact_p(a_only, b_only))
          if tot_n:
            entry['mcnemar'] = {
              'against': f'{ref_name} {ref_mode}',
              'pairing': 'seed 0' if study == 'seeds' else 'same seed index',
              'this_only': tot_a,
              'reference_only': tot_b,
              'paired_rollouts': tot_n,
              'p_pooled': stats.mcnemar_exact_p(tot_a, tot_b),
              'p_per_seed': per_p,
            }
        cell[metric] = entry
      row['modes'][mode] = cell
    rows.append(row)
  return {
    'study': study,
    'field': info.get('field'),
    'paper_finding': info['paper'],
    'reference': ref_name,
    'reference_mode': info.get('ref_mode', 'same mode'),
    'variants': rows,
  }


def _pct(x: float) -> str:
  return f'{100 * x:.1f}'


def format_markdown(table: dict, task: str, title_suffix: str = '') -> str:
  """The table as markdown: per variant and mode, mean +- sd over seeds, the pooled rate [95 % CI], McNemar."""
  study = table['study']
  lines = [
    f'# act-jax study on {task}: {study}{title_suffix}',
    '',
    f"The paper: {table['paper_finding']}.",
    '',
    f"McNemar exact p against {table['reference'] or 'n/a'} ({table['reference_mode']}), each model paired "
    'with the reference model of the same seed index (seeds: seed 0) on the same starts, discordant '
    'counts pooled over seeds. Rates in %; mean +- sd (ddof 1) over training seeds; pooled = all seeds\' '
    'rollouts together, Wilson 95 % interval.',
    '',
    '| variant | mode | seeds | paper metric mean +- sd | pooled [95 % CI] | McNemar p | '
    'strict mean +- sd | strict pooled [95 % CI] | strict McNemar p |',
    '|---|---|---|---|---|---|---|---|---|',
  ]
  for row in table['variants']:
    for mode, cell in row['modes'].items():
      cells = []
      for metric in ('success', 'strict'):
        e = cell.get(metric)
        if e is None:
          cells += ['n/a', 'n/a', 'n/a']
          continue
        o, p = e['over_seeds'], e['pooled']
        mc = e.get('mcnemar')
        cells += [
          f"{_pct(o['mean'])} +- {_pct(o['sd'])}",
          f"{_pct(p['rate'])} [{_pct(p['ci95'][0])}, {_pct(p['ci95'][1])}] ({p['successes']}/{p['trials']})",
          f"{mc['p_pooled']:.3g} ({mc['this_only']}/{mc['reference_only']})" if mc else 'ref',
        ]
      lines.append(f"| {row['variant']} | {mode} | {len(row['seeds'])} | " + ' | '.join(cells) + ' |')
  lines += [
    '',
    'McNemar cell: p (rollouts that succeed only in this row / only in the reference). Per seed:',
    '',
    '| variant | mode | seed | paper metric [95 % CI] | strict [95 % CI] | McNemar p (paper metric) |',
    '|---|---|---|---|---|---|',
  ]
  for row in table['variants']:
    for mode, cell in row['modes'].items():
      s, st = cell.get('success'), cell.get('strict')
      if s is None:
        continue
      for j, seed in enumerate(row['seeds']):
        r = s['per_seed'][j]
        strict = st['per_seed'][j] if st else None
        p = (s.get('mcnemar') or {}).get('p_per_seed', [None] * len(row['seeds']))[j]
        lines.append(
          f"| {row['variant']} | {mode} | {seed} | {_pct(r['rate'])} [{_pct(r['ci95'][0])}, {_pct(r['ci95'][1])}]"
          f" | {'n/a' if strict is None else _pct(strict['rate'])} | {'' if p is None else f'{p:.3g}'} |"
        )
  return '\n'.join(lines) + '\n'


def plot(path: str, table: dict, task: str) -> None:
  """Bars: mean over seeds per variant and mode (sd error bars), each seed a dot; strict hatched."""
  matplotlib.use('Agg')
  rows = table['variants']
  modes = [m for m in MODES if any(m in r['modes'] for r in rows)]
  fig, ax = plt.subplots(figsize=(1.8 + 1.4 * len(rows), 3.8))
  x = np.arange(len(rows))
  nbar = max(2 * len(modes), 1)
  width = 0.8 / nbar
  k = 0
  for mi, mode in enumerate(modes):
    for metric, hatch in (('success', None), ('strict', '//')):
      xs = x + (k - (nbar - 1) / 2) * width
      means, sds = [], []
      for xi, r in zip(xs, rows):
        e = r['modes'].get(mode, {}).get(metric)
        means.append(100 * e['over_seeds']['mean'] if e else np.nan)
        sds.append(100 * e['over_seeds']['sd'] if e else np.nan)
        if e:
          pts = [100 * p['rate'] for p in e['per_seed']]
          ax.scatter([xi] * len(pts), pts, s=8, color='k', zorder=3)
      ax.bar(
        xs,
        means,
        width,
        yerr=sds,
        capsize=2,
        hatch=hatch,
        color=f'C{mi}',
        alpha=0.9 if hatch is None else 0.5,
        label=f"{mode}, {'paper metric' if metric == 'success' else 'strict'}",
      )
      k += 1
  ax.set_xticks(x, [r['variant'] for r in rows])
  ax.set_ylim(0, 100)
  ax.set_ylabel('success (%), mean +- sd over seeds')
  ax.set_title(f"{task}: {table['study']} (paper: {table['paper_finding']})", fontsize=8)
  ax.legend(fontsize=7, loc='upper left')
  fig.tight_layout()
  save_figure_atomic(fig, path, dpi=120)
  plt.close(fig)


# --------------------------------------------------------------------------- running
def _model_dirs(train_dir: str, n: int) -> list[str]:
  return [multi_model.model_dir(train_dir, i) for i in range(n)] if n > 1 else [train_dir]


def _best_step(d: str) -> int | None:
  ck = ckpt_lib.Checkpointer(d)
  try:
    return ck.best.latest_step()
  finally:
    ck.close()


def _evaluate(task: str, dirs: Sequence[str], out: str, mode: str, kw: dict) -> list[dict]:
  """Each model's results.json of `mode` (reused when of the same checkpoint and settings): the models
  in parts of at most CPU_MAX_BATCH on the CPU, one multi_eval program per part, same starts."""
  cap = constants.CPU_MAX_BATCH if jax.default_backend() == 'cpu' else len(dirs)
  results = []
  for a in range(0, len(dirs), cap):
    part = list(dirs[a : a + cap])
    pout = os.path.join(out, f'models_{a}-{a + len(part) - 1}')
    paths = [os.path.join(pout, f'model_{i}', 'results.json') for i in range(len(part))]
    olds = [pipeline.read_results(p) for p in paths]
    if all(
      checkpoint_eval.reusable(
        o,
        step=_best_step(d),
        num_envs=kw['eval_envs'],
        seed=kw['eval_seed'],
        mode=mode,
        episode_len=kw['eval_episode_len'],
        ensemble_m=kw['ensemble_m'],
      )
      for o, d in zip(olds, part)
    ):
      print(f'[eval] {mode}: reusing {pout}', flush=True)
      results += olds
      continue
    args = checkpoint_eval.settings(
      part[0],
      task=task,
      num_envs=kw['eval_envs'],
      seed=kw['eval_seed'],
      group_size=kw['eval_group_size'],
      out=pout,
      num_videos=kw['num_videos'],
      video_size=kw['video_size'],
      which='best',
      temporal_agg=mode == 'temporal_agg',
      ensemble_m=repr(kw['ensemble_m']) if mode == 'temporal_agg' else None,
      episode_len=kw['eval_episode_len'],
    )
    multi_eval.run(args, part)
    results += [json.load(open(p)) for p in paths]  # noqa: SIM115
  return results


def run_study(config, task: str, study: str, workdir: str, **kw) -> dict:
  """Checks the settings, then runs the study (`_run_study`) as WORKDIR's only writer."""
  validate.train_config(config)
  validate.output_dir(workdir, '--workdir')
  with folder_lock.deferred() as take_lock:
    return _run_study(take_lock, config, task, study, workdir, **kw)


def _run_study(
  take_lock,
  config,
  task: str,
  study: str,
  workdir: str,
  *,
  values: Sequence | None = None,
  seeds: int = 3,
  dataset: str | None = None,
  num_episodes: int = 50,
  collect_envs: int = 64,
  seed: int = 0,
  demo_style: str = 'scripted',
  max_train_steps: int | None = None,
  time_limit_s: float | None = None,
  eval_envs: int = 500,
  eval_modes: Sequence[str] = MODES,
  eval_seed: int = 1000,
  eval_group_size: int = 250,
  eval_episode_len: int | None = None,
  num_videos: int = 0,
  video_size: str = '240x320',
  progress: bool = True,
  ensemble_m: float = 0.01,
  pretrain_steps: int = 0,
  pretrain_config=None,
  stages=None,  # noqa: ARG001  (the pipeline's stage list: a study always runs all of them)
) -> dict:
  """Collects once, trains each program (resuming), evaluates every model in each mode on the same
  starts, writes the table. Returns {'status': 'done'|'paused', 'table': ...}."""
  constants.check_task(task)
  if study not in STUDIES:
    raise ValueError(f'unknown study {study!r}; choose from {", ".join(STUDIES)}.')
  values = STUDIES[study]['values'] if values is None else tuple(values)
  if not values:
    raise ValueError(f'no variants given for study {study!r}.')
  bad = [m for m in eval_modes if m not in MODES]
  if bad:
    raise ValueError(f'unknown eval mode(s) {bad}; choose from {", ".join(MODES)}.')
  if study == 'temporal_agg' and set(eval_modes) != set(MODES):
    raise ValueError('--study=temporal_agg compares both eval modes; keep --pipeline.eval_modes at both.')
  if eval_envs < 1:
    raise ValueError(f'--pipeline.eval_envs must be >= 1, got {eval_envs}.')
  programs = plan(config, study, values, seeds)
  for p in programs:
    validate.train_config(p['config'])  # per-model overrides checked before any work
  pretrain_config = pipeline.pretrain_settings(config, pretrain_steps, pretrain_config)
  t_call = time.time()
  take_lock(workdir, 'study folder')
  name = study if demo_style == 'scripted' else f'{study}_{demo_style}'
  if dataset is None:
    n_eps = episodes_needed(study, values, num_episodes, float(config.data.train_ratio))
    dataset = os.path.join(
      workdir,
      'data'
      + ('' if demo_style == 'scripted' else f'_{demo_style}')
      + ('' if n_eps == num_episodes else f'_{n_eps}'),
    )
    pipeline.run_collect(task, dataset, n_eps, collect_envs, seed, demo_style)
  elif not os.path.isdir(dataset):
    raise FileNotFoundError(
      f'--pipeline.dataset={dataset!r} is not a folder; collect demos first or leave it out.'
    )
  if pretrain_config is not None:
    backbone_file = os.path.join(workdir, f'backbone_{os.path.basename(dataset)}.npz')
    pipeline.run_pretrain(config, dataset, backbone_file, pretrain_config)
    for p in programs:
      p['config'] = pipeline.with_backbone(p['config'], backbone_file)
  ev = dict(
    eval_envs=eval_envs,
    eval_seed=eval_seed,
    eval_group_size=eval_group_size,
    num_videos=num_videos,
    video_size=video_size,
    ensemble_m=ensemble_m,
    eval_episode_len=eval_episode_len,
  )
  status, models = 'done', []
  for p in programs:
    pdir = os.path.join(workdir, name, p['name'])
    train_dir = os.path.join(pdir, 'train')
    left = None if time_limit_s is None else time_limit_s - (time.time() - t_call)
    if left is not None and left < MIN_CALL_S:
      print(
        f"[study] {p['name']}: not started, {left:.0f} s left of --pipeline.time_limit_s (rerun)", flush=True
      )
      status = 'paused'
      continue
    n = len(p['models'])
    print(f"[study] {p['name']}: {n} models in one program, {train_dir}", flush=True)
    summary = pipeline.run_train(p['config'], dataset, train_dir, max_train_steps, left, progress)
    if not summary['complete']:
      print(f"[train] {p['name']} paused at step {summary['final_step']}: rerun the same command", flush=True)
      status = 'paused'
      continue
    dirs = _model_dirs(train_dir, n)
    res = {mode: _evaluate(task, dirs, os.path.join(pdir, 'eval', mode), mode, ev) for mode in eval_modes}
    for i, m in enumerate(p['models']):
      models.append({**m, 'results': {mode: res[mode][i] for mode in eval_modes}})
  table = study_table(study, models) if models else study_table(study, [])
  table.update(task=task, demo_style=demo_style, dataset=dataset, seeds_per_variant=seeds, status=status)
  write_json_atomic(os.path.join(workdir, f'{name}.json'), table)
  md = format_markdown(table, task, '' if demo_style == 'scripted' else f' ({demo_style} demos)')
  if status != 'done':
    md += '\nSome programs are not done (paused): rerun the same command.\n'
  write_text_atomic(os.path.join(workdir, f'{name}.md'), md)
  if models:
    plot(os.path.join(workdir, f'{name}.png'), table, task)
  print(md, flush=True)
  return {'status': status, 'table': table}
