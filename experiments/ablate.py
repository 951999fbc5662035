"""The paper's ablations on one task, each study one command ending in one table and one plot.

  python -m experiments.ablate --study=seeds         # the paper configuration, --pipeline.seeds models
  python -m experiments.ablate --study=temporal_agg  # the same, temporal ensembling vs open loop
  python -m experiments.ablate --study=cvae [--pipeline.demo_style=human]   # CVAE on, off (z = 0)
  python -m experiments.ablate --study=num_demos [--values=10,25,50,100,200,500,1000]
  python -m experiments.ablate --study=chunk_size [--values=1,10,50,100]
      [--pipeline.seeds=3]   # training seeds per variant

By default (experiments/lib/multi_study.py) every variant is trained with --pipeline.seeds training seeds,
the variants of a study as the models of ONE multi-model program where their shapes agree (one program
per chunk size), all evaluated on the same starts with and without temporal ensembling; the table
WORKDIR/<study>.json/.md/.png gives per variant and mode the paper metric and strict success with Wilson
95 % intervals per seed, mean +- sd over seeds, and McNemar's exact p against the paper's configuration
(seed-paired, pooled over seeds), beside the paper's finding. --per_variant_pipelines runs the older
layout below instead (chunk_size and cvae only, one seed).

With --per_variant_pipelines every variant is a whole `experiments.reproduce` pipeline on one shared
set of demos:

  python -m experiments.ablate --per_variant_pipelines --study=chunk_size [--values=1,10,50,100]
  python -m experiments.ablate --per_variant_pipelines --study=cvae
      [--pipeline.task=transfer_cube] [--pipeline.workdir=runs/ablate/<task>] [--pipeline.dataset=DIR]
      [--pipeline.eval_envs=500] [--pipeline.time_limit_s=540]
      [--pipeline.pretrain_steps=4000 [--pipeline.pretrain.move_prob=...]]   # one backbone for all variants
      [--config=experiments/configs/paper.py --config.num_steps=... ...]

The pipeline settings are experiments/configs/pipeline.py, shared with experiments.reproduce.

Every variant is evaluated with temporal ensembling and open loop on the same start states, so the
paper's third ablation (temporal ensembling on / off) is a column of every study. Variant V of study S
lives in WORKDIR/S/V (its own stages.json, training workdir, evaluations and report); the demos are
collected once into WORKDIR/data unless --pipeline.dataset is given. Rerunning the same command skips what is
done and resumes training where it stopped. With --pipeline.time_limit_s each variant's training gets what is
left of the call's budget; the command exits 3 when a variant paused (rerun it) and 0 when every
variant has its report. WORKDIR/S.json, S.md and S.png hold the study's table: success (paper metric
and strict, Wilson 95 % intervals) per variant and mode, beside the paper's finding.
"""

from __future__ import annotations

import copy
import os
import time
from typing import Any, Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from absl import flags
from ml_collections import config_flags

from act_jax import folder_lock, validate
from experiments.lib import cli, compile_cache, multi_study, pipeline
from act_jax.atomic_io import save_figure_atomic, write_json_atomic, write_text_atomic

_CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'configs')
# study -> (config field, the paper's values, parser of one --values entry, what the paper found;
# the findings are from ../shared/reference/ACT_FACTS.md).
STUDIES: dict[str, dict[str, Any]] = {
  'chunk_size': {
    'field': 'model.chunk_size',
    'values': (1, 10, 50, 100),
    'label': 'chunk',
    'paper': 'success rises with chunk size up to about 100',
  },
  'cvae': {
    'field': 'model.use_cvae',
    'values': (True, False),
    'label': 'cvae',
    'paper': 'removing the CVAE: no change on scripted data (35.3 % -> 2 % on human data)',
  },
}
MIN_CALL_S = 30.0  # below this much time left, a variant is not started (the rerun picks it up)


def parse_values(study: str, text: str | None) -> tuple:
  """The variants of `study`: --values parsed to the field's type, or the paper's values."""
  if study not in STUDIES:
    raise ValueError(f'unknown study {study!r}; choose from {", ".join(STUDIES)}.')
  if not text:
    return STUDIES[study]['values']
  out = []
  for item in (s.strip() for s in text.split(',')):
    if study == 'chunk_size':
      try:
        v = int(item)
      except ValueError:
        raise ValueError(f'--values for chunk_size takes integers, got {item!r}.') from None
      if v < 1:
        raise ValueError(f'chunk sizes must be >= 1, got {v}.')
    else:
      if item.lower() not in ('true', 'false', 'on', 'off'):
        raise ValueError(f'--values for cvae takes true/false (or on/off), got {item!r}.')
      v = item.lower() in ('true', 'on')
    out.append(v)
  if len(set(out)) != len(out):
    raise ValueError(f'--values repeats a value: {text!r}.')
  return tuple(out)


def variant_name(study: str, value) -> str:
  """Folder name of one variant, e.g. 'chunk_10', 'cvae_off'."""
  label = STUDIES[study]['label']
  if isinstance(value, bool):
    return f"{label}_{'on' if value else 'off'}"
  return f'{label}_{value}'


def variant_config(config, study: str, value):
  """A copy of `config` with the study's field set to `value`."""
  c = copy.deepcopy(config)
  *parents, leaf = STUDIES[study]['field'].split('.')
  node = c
  for p in parents:
    node = node[p]
  node[leaf] = value
  return c


def _summary_row(name: str, value, report: dict | None, status: str) -> dict:
  row: dict[str, Any] = {'variant': name, 'value': value, 'status': status}
  if report is None:
    return row
  row['train'] = report['train']
  row['eval'] = {
    m: {'success': r['success'], 'strict_success': r.get('strict_success'), 'num_envs': r['num_envs']}
    for m, r in report['eval'].items()
  }
  pm = (report.get('paired') or {}).get('paper_metric')
  if pm:
    row['paired_mcnemar_p'] = pm['mcnemar_exact_p']
  return row


def write_summary(workdir: str, task: str, study: str, rows: list[dict]) -> dict:
  """WORKDIR/<study>.json, .md and .png from the variants' rows (those without a report are pending)."""
  info = STUDIES[study]
  summary = {
    'task': task,
    'study': study,
    'field': info['field'],
    'paper_finding': info['paper'],
    'variants': rows,
  }
  write_json_atomic(os.path.join(workdir, f'{study}.json'), summary)
  modes = [m for m in pipeline.EVAL_MODES if any(m in r.get('eval', {}) for r in rows)]
  lines = [
    f'# act-jax ablation on {task}: {study} (`config.{info["field"]}`)',
    '',
    f"The paper: {info['paper']}.",
    '',
    '| variant | '
    + ' | '.join(f'{m}, paper metric [95 % CI] | {m}, strict' for m in modes)
    + ' | best val loss | val L1 at z = 0 | step |',
    '|---|' + '---|---|' * len(modes) + '---|---|---|',
  ]
  for r in rows:
    if 'eval' not in r:
      lines.append(f"| {r['variant']} | " + ' | '.join(['not done'] * (2 * len(modes))) + ' | | | |')
      continue
    cells = []
    for m in modes:
      e = r['eval'].get(m)
      cells += (
        ['n/a', 'n/a']
        if e is None
        else [
          pipeline._rate_cell(e['success']),  # pylint: disable=protected-access
          'n/a' if e['strict_success'] is None else pipeline._rate_cell(e['strict_success']),
        ]
      )  # pylint: disable=protected-access
    t = r['train']
    loss = t.get('best_val_loss')
    loss = f'{loss:.4g}' if isinstance(loss, (int, float)) else 'n/a'
    prior = (t.get('last_val') or {}).get('prior_l1')
    prior = f'{prior:.4g}' if isinstance(prior, (int, float)) else 'n/a'
    lines.append(
      f"| {r['variant']} | " + ' | '.join(cells) + f" | {loss} | {prior} | {t.get('final_step')} |"
    )
  lines += [
    '',
    'best val loss is the training objective on the validation episodes (L1 + kl_weight x KL, '
    'the CVAE encoder run on the true chunk), so it is not comparable between CVAE on and off. '
    '"val L1 at z = 0" is the last validation\'s L1 of the chunk predicted as at inference '
    '(prior latent, padded steps left out): comparable between variants of one chunk size.',
  ]
  write_text_atomic(os.path.join(workdir, f'{study}.md'), '\n'.join(lines) + '\n')
  if any('eval' in r for r in rows):
    _plot(os.path.join(workdir, f'{study}.png'), task, study, rows, modes)
  return summary


def _plot(path: str, task: str, study: str, rows: list[dict], modes: list[str]) -> None:
  matplotlib.use('Agg')

  fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(rows), 3.8))
  x = np.arange(len(rows))
  width = 0.8 / max(2 * len(modes), 1)
  k = 0
  for m in modes:
    for metric, hatch in (('success', None), ('strict_success', '//')):
      rates, err = [], [[], []]
      for r in rows:
        e = r.get('eval', {}).get(m, {}).get(metric)
        rate = 100 * e['rate'] if e else np.nan
        lo, hi = (100 * e['ci95'][0], 100 * e['ci95'][1]) if e else (np.nan, np.nan)
        rates.append(rate)
        err[0].append(rate - lo)
        err[1].append(hi - rate)
      ax.bar(
        x + (k - (2 * len(modes) - 1) / 2) * width,
        rates,
        width,
        yerr=err,
        capsize=2,
        hatch=hatch,
        color=f'C{modes.index(m)}',
        alpha=0.9 if hatch is None else 0.5,
        label=f"{m}, {'paper metric' if metric == 'success' else 'strict'}",
      )
      k += 1
  ax.set_xticks(x, [r['variant'] for r in rows])
  ax.set_ylim(0, 100)
  ax.set_ylabel('success (%), 95 % CI')
  ax.set_title(f'{task}: {study} ablation')
  ax.legend(fontsize=7, loc='upper left')
  fig.tight_layout()
  save_figure_atomic(fig, path, dpi=120)
  plt.close(fig)


def ablate(config, task: str, study: str, workdir: str, **kw) -> dict:
  """Checks the config and the folder, then runs the study (`_ablate`) as WORKDIR's only writer
  (act_jax.folder_lock, from its first write): a second study in the same folder is refused."""
  validate.train_config(config)
  validate.output_dir(workdir, '--workdir')
  with folder_lock.deferred() as take_lock:
    return _ablate(take_lock, config, task, study, workdir, **kw)


def _ablate(
  take_lock,
  config,
  task: str,
  study: str,
  workdir: str,
  *,
  values: Sequence | None = None,
  dataset: str | None = None,
  time_limit_s: float | None = None,
  pretrain_steps: int = 0,
  pretrain_config=None,
  **pipeline_kw,
) -> dict:
  """Runs (or resumes) every variant of `study`, then writes the summary.

  Returns {'status': 'done'|'paused', 'summary': ...}; 'paused' when a variant's training stopped at
  the time limit or there was no time left to start one. `pipeline_kw` goes to `pipeline.reproduce`
  (num_episodes, eval_envs, eval_group_size, ...), the same for every variant. With
  `pretrain_steps` > 0 the backbone is pretrained once into WORKDIR/backbone.npz (the studied fields
  are not the backbone's) and every variant starts from it, so they differ in the studied field only.
  """
  if study not in STUDIES:
    raise ValueError(f'unknown study {study!r}; choose from {", ".join(STUDIES)}.')
  values = STUDIES[study]['values'] if values is None else tuple(values)
  if not values:
    raise ValueError(f'no variants given for study {study!r}.')
  pretrain_config = pipeline.pretrain_settings(config, pretrain_steps, pretrain_config)
  t_call = time.time()
  take_lock(workdir, 'study folder')  # creates WORKDIR: its first write, after the checks
  if dataset is None:  # one set of demos for every variant
    dataset = os.path.join(workdir, 'data')
    pipeline.run_collect(
      task,
      dataset,
      pipeline_kw.get('num_episodes', 50),
      pipeline_kw.get('collect_envs', 64),
      pipeline_kw.get('seed', 0),
      pipeline_kw.get('demo_style', 'scripted'),
    )
  elif not os.path.isdir(dataset):
    raise FileNotFoundError(
      f'--pipeline.dataset={dataset!r} is not a folder; collect demos first '
      '(python -m experiments.collect) or leave --pipeline.dataset out.'
    )
  if pretrain_config is not None:  # one pretrained backbone for every variant
    backbone_file = os.path.join(workdir, 'backbone.npz')
    pipeline.run_pretrain(config, dataset, backbone_file, pretrain_config)
    config = pipeline.with_backbone(config, backbone_file)
  rows, status = [], 'done'
  for v in values:
    name = variant_name(study, v)
    vdir = os.path.join(workdir, study, name)
    left = None if time_limit_s is None else time_limit_s - (time.time() - t_call)
    report_path = os.path.join(vdir, 'report.json')
    if left is not None and left < MIN_CALL_S and not os.path.exists(report_path):
      print(f'[ablate] {name}: not started, {left:.0f} s left of --pipeline.time_limit_s (rerun)', flush=True)
      rows.append(_summary_row(name, v, None, 'pending'))
      status = 'paused'
      continue
    print(f'[ablate] {study} = {v!r}: {vdir}', flush=True)
    out = pipeline.reproduce(
      variant_config(config, study, v), task, vdir, dataset=dataset, time_limit_s=left, **pipeline_kw
    )
    if out['status'] == 'paused':
      status = 'paused'
    rows.append(_summary_row(name, v, out['report'], out['status']))
  summary = write_summary(workdir, task, study, rows)
  with open(os.path.join(workdir, f'{study}.md')) as f:
    print(f.read(), flush=True)
  return {'status': status, 'summary': summary}


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_enum('study', 'chunk_size', list(multi_study.STUDIES), 'which ablation')
  flags.DEFINE_bool(
    'per_variant_pipelines',
    False,
    'each variant a whole reproduce pipeline, one seed (chunk_size and cvae only) instead of multi-model programs',
  )
  flags.DEFINE_string('values', None, "comma-separated variants (default: the paper's)")
  config_flags.DEFINE_config_file(
    'pipeline',
    os.path.join(_CONFIG_DIR, 'pipeline.py'),
    'pipeline settings of every variant (demos, training limits, evaluation; workdir default '
    'runs/ablate/<task>)',
  )
  config_flags.DEFINE_config_file(
    'config',
    os.path.join(_CONFIG_DIR, 'paper.py'),
    'training config file (the study field is set per variant)',
    lock_config=True,
  )
  compile_cache.define_flag()


def main(argv) -> int:
  cli.no_positional(argv)
  f = flags.FLAGS
  task, workdir, kw = pipeline.settings_from_config(f.pipeline, 'ablate')
  if f.per_variant_pipelines:
    values = parse_values(f.study, f.values)
    compile_cache.enable(f.compilation_cache)
    out = ablate(f.config, task, f.study, workdir, values=values, **kw)
  else:
    values = multi_study.parse_values(f.study, f.values)
    compile_cache.enable(f.compilation_cache)
    out = multi_study.run_study(f.config, task, f.study, workdir, values=values, seeds=f.pipeline.seeds, **kw)
  return pipeline.EXIT_PAUSED if out['status'] == 'paused' else 0


if __name__ == '__main__':
  cli.run(main, define_flags)
