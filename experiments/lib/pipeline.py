"""The paper's simulated experiment as stages: scripted demos -> ACT training -> vmapped evaluation -> report.

`reproduce(config, task, workdir, ...)` runs the requested stages in order, each skipped when its output
already exists (see experiments/reproduce.py for what each stage does and writes); WORKDIR/stages.json
keeps every stage's status and accumulated wall time across invocations. Used by
`python -m experiments.reproduce` and, once per variant on shared demos, `python -m experiments.ablate`.
Their settings are one config file, experiments/configs/pipeline.py (`reproduce_kwargs` turns it into
this module's arguments).
"""

from __future__ import annotations

import json
import os
import time
from typing import Any

import jax

from act_jax import checkpoint as ckpt_lib
from act_jax import compare, config_compat, folder_lock, pretrain, validate
from act_jax import training
from envs_mjx import collection, constants, dataset
from experiments.lib import backbone_pretraining, checkpoint_eval
from experiments.analysis import failure_analysis
from act_jax.atomic_io import write_json_atomic, write_text_atomic

STAGES = ('collect', 'pretrain', 'train', 'eval', 'report')
EVAL_MODES = ('temporal_agg', 'open_loop')
# The original's README numbers (50 scripted demos, paper metric); see ../shared/reference/ACT_FACTS.md.
PUBLISHED_SUCCESS = {'transfer_cube': 0.90, 'insertion': 0.50}
EXIT_PAUSED = 3  # the commands' exit status when training paused at a limit (rerun them)


def pretrain_settings(config, pretrain_steps: int, pretrain_config=None):
  """The checked pretraining config for `pretrain_steps` > 0 steps, None for 0 (pretraining off).

  Raises ValueError for a negative step count, for bad settings, and when `config` already names
  backbone weights (both would choose the starting backbone)."""
  if pretrain_steps < 0:
    raise ValueError(f'--pipeline.pretrain_steps must be >= 0, got {pretrain_steps}.')
  if not pretrain_steps:
    return None
  if config.backbone_weights:
    raise ValueError(
      '--pipeline.pretrain_steps and --config.backbone_weights both choose the starting backbone; pass one of them.'
    )

  pretrain_config = (pretrain_config or pretrain.default_config()).copy_and_resolve_references()
  with pretrain_config.unlocked():
    pretrain_config.steps = pretrain_steps
  pretrain.check_config(pretrain_config)
  return pretrain_config


def with_backbone(config, backbone_file: str):
  """A copy of `config` that starts training from `backbone_file`."""
  config = config.copy_and_resolve_references()
  with config.unlocked():
    config.backbone_weights = backbone_file
  return config


# --------------------------------------------------------------------------- bookkeeping
class StageLog:
  """WORKDIR/stages.json: per stage its status, accumulated wall time and number of invocations."""

  def __init__(self, workdir: str):
    self.path = os.path.join(workdir, 'stages.json')
    self.data: dict[str, Any] = {}
    self._load()

  def _load(self) -> None:
    if os.path.exists(self.path):
      with open(self.path) as f:
        self.data = json.load(f)

  def record(self, stage: str, status: str, wall_s: float, **extra) -> None:
    # Read the file again first: another invocation on the same workdir (e.g. the other evaluation
    # mode, run side by side) may have recorded its stage since this one started.
    self._load()
    entry = self.data.setdefault(stage, {'wall_s': 0.0, 'invocations': 0})
    entry['wall_s'] += wall_s
    entry['invocations'] += 1
    entry['status'] = status
    entry.update(extra)
    write_json_atomic(self.path, self.data)

  def status(self, stage: str) -> str | None:
    return self.data.get(stage, {}).get('status')


def _device() -> str:
  d = jax.devices()[0]
  return f'{jax.device_count()} x {d.device_kind} ({d.platform})'


# --------------------------------------------------------------------------- stages
def run_collect(
  task: str, out: str, num_episodes: int, num_envs: int, seed: int, demo_style: str = 'scripted'
) -> dict:
  """Collects the demos (of `demo_style`, envs_mjx.demo_style) unless `out` already holds the dataset;
  returns the collection summary."""

  summary_path = os.path.join(out, 'collect_summary.json')
  if os.path.exists(dataset.dataset_dir(out, task)) and os.path.exists(summary_path):
    with open(summary_path) as f:
      summary = json.load(f)
    if summary.get('episodes') != num_episodes:
      raise ValueError(
        f'{out} holds {summary.get("episodes")} demos, not --pipeline.num_episodes={num_episodes}; '
        'use another --pipeline.workdir or the same --pipeline.num_episodes.'
      )
    style = (dataset.read_manifest(out) or {}).get('demo_style', 'scripted')
    if style != demo_style:
      raise ValueError(
        f'{out} holds {style} demos, not --pipeline.demo_style={demo_style}; use another --pipeline.workdir.'
      )
    print(f'[collect] {out} already holds {num_episodes} verified {task} demos', flush=True)
    return summary
  return collection.run(
    task,
    num_envs,
    num_episodes,
    out,
    seed=seed,
    demo_style=demo_style,
    log=lambda m: print(f'[collect] {m}', flush=True),
  )


def run_pretrain(config, dataset_dir: str, out: str, pretrain_config) -> dict | None:
  """Pretrains the backbone into `out` unless it exists; returns the pretraining summary (None if kept)."""
  return backbone_pretraining.run(
    config, pretrain_config, dataset_dir, out, log=lambda line: print(f'[pretrain] {line}', flush=True)
  )


def run_train(
  config, dataset_dir: str, train_dir: str, max_steps: int | None, time_limit_s: float | None, progress: bool
) -> dict:
  return training.train_and_evaluate(
    config, dataset_dir, train_dir, progress=progress, max_steps=max_steps, time_limit_s=time_limit_s
  )


def read_results(path: str) -> dict | None:
  """An evaluation's results.json, or None when there is none (or it is unreadable: evaluated again)."""
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def run_eval(
  task: str,
  train_dir: str,
  out: str,
  mode: str,
  num_envs: int,
  seed: int,
  group_size: int,
  episode_len: int | None,
  num_videos: int,
  video_size: str,
  ensemble_m: float = 0.01,
) -> tuple[dict, bool]:
  """Evaluates the best checkpoint -> (results, reused): results.json is reused when it is of the same
  checkpoint and settings (for temporal_agg, the same ensemble m)."""

  ckpt = ckpt_lib.Checkpointer(train_dir)
  best_step = ckpt.best.latest_step()
  ckpt.close()
  results_path = os.path.join(out, 'results.json')
  old = read_results(results_path)
  if checkpoint_eval.reusable(
    old,
    step=best_step,
    num_envs=num_envs,
    seed=seed,
    mode=mode,
    episode_len=episode_len,
    ensemble_m=ensemble_m,
  ):
    print(f'[eval] {mode}: reusing {results_path} (best step {best_step})', flush=True)
    return old, True
  args = checkpoint_eval.settings(
    train_dir,
    task=task,
    num_envs=num_envs,
    seed=seed,
    group_size=group_size,
    out=out,
    num_videos=num_videos,
    video_size=video_size,
    which='best',
    temporal_agg=mode == 'temporal_agg',
    ensemble_m=repr(ensemble_m) if mode == 'temporal_agg' else None,
    episode_len=episode_len,
  )
  return checkpoint_eval.run(args), False


def _pct(x: float | None) -> str:
  return 'n/a' if x is None else f'{100 * x:.1f} %'


def _rate_cell(s: dict) -> str:
  lo, hi = s['ci95']
  return f"{100 * s['rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] ({s['successes']}/{s['trials']})"


def _cell_tables(maps: dict[str, dict]) -> list[str]:
  """Report lines: per mode and object, success in each 3 x 3 cell of the start range, beside the
  number of training demos that start there."""
  lines = []
  for mode, mp in maps.items():
    for obj in mp.get('by_object', []):
      cells = {(c['x_third'], c['y_third']): c for c in obj.get('by_cell', [])}
      if not cells:
        continue
      lines += [
        '',
        f"Success by start cell, {mode}, object {obj['object']} (thirds of its start range; "
        '"success % (training demos starting in the cell)"):',
        '',
        '| x third \\ y third | 1 | 2 | 3 |',
        '|---|---|---|---|',
      ]
      for i in range(3):
        lines.append(
          f'| {i + 1} | '
          + ' | '.join(f"{_pct(cells[(i, j)]['success'])} ({cells[(i, j)]['demos']})" for j in range(3))
          + ' |'
        )
  return lines


def backbone_line(pretrain_stage: dict | None, train_dir: str) -> str | None:
  """The report's line on where the trained backbone started: this pipeline's pretraining stage,
  a pretrained file named by the training config (with its OUT.json summary, as ablate shares one),
  another weights file, or random init; None for a policy without cameras."""
  pre = pretrain_stage
  weights = ''
  config_path = os.path.join(train_dir, 'config.json')
  if os.path.exists(config_path):
    with open(config_path) as f:
      train_config = config_compat.upgrade(json.load(f))
    if 'camera_names' in train_config.model and not train_config.model.camera_names:
      return None  # a state-only policy has no image backbone
    weights = train_config.backbone_weights or ''
  if pre is None and weights:
    summary = backbone_pretraining.summary_path(weights)
    if os.path.exists(summary):
      with open(summary) as f:
        s = json.load(f)
      if 'val_at_end' in s:
        pre = {'steps': s.get('steps'), 'object_err_cm': s['val_at_end'].get('object_err_cm')}
  if pre:
    err = pre.get('object_err_cm')
    where = f' shared from {weights}' if pretrain_stage is None and weights else ''
    return (
      f"Backbone: sim-supervised pretraining{where} ({pre.get('steps')} steps, held-out object error "
      f"{float('nan') if err is None else err:.2f} cm; experiments.pretrain_backbone), not the "
      "paper's ImageNet weights or random init."
    )
  if weights:
    return f'Backbone: loaded from {weights} (config.backbone_weights).'
  return "Backbone: random init (the paper fine-tunes ImageNet weights, which these machines cannot fetch)."


def write_report(
  workdir: str,
  task: str,
  stages: StageLog,
  train_dir: str,
  evals: dict[str, dict],
  maps: dict[str, dict] | None = None,
  paired: dict | None = None,
) -> dict:
  """WORKDIR/report.json (machine-readable) and report.md (the table to paste)."""
  summary_path = os.path.join(train_dir, 'summary.json')
  train_summary = {}
  if os.path.exists(summary_path):
    with open(summary_path) as f:
      train_summary = json.load(f)
  report = {
    'task': task,
    'published_success': PUBLISHED_SUCCESS[task],
    'train': {
      k: train_summary.get(k)
      for k in ('final_step', 'best_val_loss', 'complete', 'early_stopped', 'last_val')
    },
    'stages': stages.data,
    'eval': {
      m: {
        k: r[k]
        for k in (
          'num_envs',
          'seed',
          'mode',
          'checkpoint',
          'success',
          'strict_success',
          'reward_at_least',
          'mean_return',
          'timing',
          'chunk_size',
          'ensemble_m',
          'query_period',
        )
        if k in r
      }
      for m, r in evals.items()
    },
    'failure_map': maps or {},
    'paired': paired or {},
  }
  write_json_atomic(os.path.join(workdir, 'report.json'), report)
  lines = [
    f'# act-jax reproduction: {task}',
    '',
    f"Published (original README, 50 scripted demos): {100 * PUBLISHED_SUCCESS[task]:.0f} %",
    '',
    '| mode | rollouts | success (paper metric) [95 % CI] | strict success [95 % CI] | mean return |',
    '|---|---|---|---|---|',
  ]
  for m, r in evals.items():
    strict = _rate_cell(r['strict_success']) if 'strict_success' in r else 'n/a'
    lines.append(
      f"| {m} | {r['num_envs']} | {_rate_cell(r['success'])} | {strict} | {r['mean_return']:.1f} |"
    )
  if 'temporal_agg' in evals:
    lines += [
      '',
      f"temporal_agg: a query every step, the temporal ensemble with m = "
      f"{evals['temporal_agg'].get('ensemble_m')} (weights exp(-m i), i = 0 the oldest prediction; "
      'the original: 0.01).',
    ]
  if evals:
    lines += ['', '| Reward >= | ' + ' | '.join(evals) + ' |', '|---|' + '---|' * len(evals)]
    for stage in next(iter(evals.values()))['reward_at_least']:
      lines.append(
        f'| {stage} | '
        + ' | '.join(_pct(r['reward_at_least'][stage]['share']) for r in evals.values())
        + ' |'
      )
  if paired:
    pm = paired['paper_metric']
    lines += [
      '',
      f"Env by env over the same {pm['envs']} starts (eval/compare.png, compare.json): "
      f"{pm['both']} succeed in both modes, {pm['a_only']} only with {paired['a']['label']}, "
      f"{pm['b_only']} only with {paired['b']['label']}, {pm['neither']} in neither; "
      f"McNemar exact p = {pm['mcnemar_exact_p']:.3g}.",
    ]
  if maps:
    lines += [
      '',
      'Success by distance of the start position to the nearest training demo '
      '(quartiles of the evaluated envs; eval/<mode>/failure_map.png):',
      '',
      '| distance (cm) | ' + ' | '.join(maps) + ' |',
      '|---|' + '---|' * len(maps),
    ]
    first = next(iter(maps.values()))['by_nearest_demo_distance']
    for i, row in enumerate(first):
      lines.append(
        f"| {row['from_cm']:.1f}-{row['to_cm']:.1f} | "
        + ' | '.join(_pct(mp['by_nearest_demo_distance'][i]['success']) for mp in maps.values())
        + ' |'
      )
    lines += _cell_tables(maps)
  ts = report['train']
  lines += ['', f"Training: step {ts['final_step']}, best validation loss {ts['best_val_loss']}"]
  line = backbone_line(stages.data.get('pretrain'), train_dir)
  if line:
    lines += ['', line]
  bands = [(b, (ts.get('last_val') or {}).get(f'prior_l1_{b}')) for b in ('near', 'mid', 'far')]
  if any(v is not None for _, v in bands):
    lines += [
      '',
      'Last validation, L1 of the chunk predicted as at inference (z = 0) by horizon '
      '(near [0, 0.1 K), mid [0.1 K, 0.5 K), far [0.5 K, K)): '
      + ', '.join(f'{b} {v:.4f}' for b, v in bands if v is not None),
    ]
  lines += ['', '| stage | status | wall time (s) | invocations | device |', '|---|---|---|---|---|']
  for name, st in stages.data.items():
    lines.append(
      f"| {name} | {st.get('status')} | {st['wall_s']:.1f} | {st['invocations']} | {st.get('device', '')} |"
    )
  lines.append(f"| total | | {sum(st['wall_s'] for st in stages.data.values()):.1f} | | |")
  write_text_atomic(os.path.join(workdir, 'report.md'), '\n'.join(lines) + '\n')
  return report


def reproduce(config, task: str, workdir: str, **kw) -> dict:
  """Checks the config and the folder, then runs the pipeline (`_reproduce`) as WORKDIR's only writer
  (act_jax.folder_lock, from its first write): a second pipeline in the same folder is refused."""
  validate.train_config(config)
  validate.output_dir(workdir, '--workdir')
  if kw.get('eval_episode_len') is not None:
    validate.at_least('--pipeline.eval_episode_len', kw['eval_episode_len'], 1)
  with folder_lock.deferred() as take_lock:
    return _reproduce(take_lock, config, task, workdir, **kw)


def _reproduce(
  take_lock,
  config,
  task: str,
  workdir: str,
  *,
  stages=STAGES,
  dataset: str | None = None,
  num_episodes: int = 50,
  collect_envs: int = 64,
  seed: int = 0,
  demo_style: str = 'scripted',
  max_train_steps: int | None = None,
  time_limit_s: float | None = None,
  eval_envs: int = 500,
  eval_modes=EVAL_MODES,
  eval_seed: int = 1000,
  eval_group_size: int = 250,
  eval_episode_len: int | None = None,
  num_videos: int = 2,
  video_size: str = '240x320',
  progress: bool = True,
  ensemble_m: float = 0.01,
  pretrain_steps: int = 0,
  pretrain_config=None,
) -> dict:
  """Runs the requested stages in order; returns {'status': 'done'|'paused', 'report': ...}."""

  constants.check_task(task)
  unknown = [s for s in stages if s not in STAGES]
  if unknown:
    raise ValueError(f'unknown stage(s) {unknown}; choose from {", ".join(STAGES)}.')
  bad_modes = [m for m in eval_modes if m not in EVAL_MODES]
  if bad_modes:
    raise ValueError(f'unknown eval mode(s) {bad_modes}; choose from {", ".join(EVAL_MODES)}.')
  if eval_envs < 1:
    raise ValueError(f'--pipeline.eval_envs must be >= 1, got {eval_envs}.')
  pretrain_config = pretrain_settings(config, pretrain_steps, pretrain_config)
  t_call = time.time()
  take_lock(workdir, 'pipeline folder')  # creates WORKDIR: its first write, after the checks
  log = StageLog(workdir)
  data_dir = dataset or os.path.join(workdir, 'data')
  train_dir = os.path.join(workdir, 'train')
  device = _device()

  if 'collect' in stages and dataset is None:
    t0 = time.time()
    summary = run_collect(task, data_dir, num_episodes, collect_envs, seed, demo_style)
    if log.status('collect') != 'done':
      log.record(
        'collect',
        'done',
        time.time() - t0,
        device=device,
        scripted_strict_rate=summary.get('strict_success_rate'),
        scripted_paper_rate=summary.get('paper_success_rate'),
        attempted=summary.get('attempted'),
      )

  backbone_file = os.path.join(workdir, 'backbone.npz')
  if pretrain_steps and 'pretrain' in stages:
    t0 = time.time()
    result = run_pretrain(config, data_dir, backbone_file, pretrain_config)
    if result is not None:
      log.record(
        'pretrain',
        'done',
        time.time() - t0,
        device=device,
        steps=pretrain_steps,
        object_err_cm=result['val_at_end']['object_err_cm'],
      )
  if pretrain_steps:
    if 'train' in stages and not os.path.exists(backbone_file):
      raise ValueError(
        f'{backbone_file} does not exist: run the pretrain stage first '
        '(--pipeline.stages=pretrain,train or the default stages).'
      )
    config = with_backbone(config, backbone_file)

  if 'train' in stages:
    t0 = time.time()
    remaining = None if time_limit_s is None else max(1.0, time_limit_s - (time.time() - t_call))
    summary = run_train(config, data_dir, train_dir, max_train_steps, remaining, progress)
    status = 'done' if summary['complete'] else 'paused'
    if summary['steps_this_call'] or log.status('train') != 'done':
      log.record(
        'train',
        status,
        time.time() - t0,
        device=device,
        final_step=summary['final_step'],
        steps_per_s=summary['steps_this_call'] / max(summary['call_s'], 1e-9),
      )
    if status == 'paused':
      print(
        f'[train] paused at step {summary["final_step"]} of {config.num_steps}: rerun the same '
        'command to continue',
        flush=True,
      )
      return {'status': 'paused', 'report': None}

  evals: dict[str, dict] = {}
  if 'eval' in stages or 'report' in stages:
    for mode in eval_modes:
      out = os.path.join(workdir, 'eval', mode)
      if 'eval' not in stages:
        path = os.path.join(out, 'results.json')
        if os.path.exists(path):
          with open(path) as f:
            evals[mode] = json.load(f)
        continue
      t0 = time.time()
      evals[mode], reused = run_eval(
        task,
        train_dir,
        out,
        mode,
        eval_envs,
        eval_seed,
        eval_group_size,
        eval_episode_len,
        num_videos,
        video_size,
        ensemble_m,
      )
      if not reused:
        log.record(
          f'eval_{mode}',
          'done',
          time.time() - t0,
          device=device,
          env_steps_per_s=evals[mode]['timing']['env_steps_per_s'],
        )

  report = None
  if 'report' in stages:
    maps = {
      m: failure_analysis.run(os.path.join(workdir, 'eval', m, 'results.json'), data_dir) for m in evals
    }
    paired = None
    if len(evals) == 2:  # the same seed and envs in both modes: compare them env by env
      paths = [os.path.join(workdir, 'eval', m, 'results.json') for m in evals]
      paired = compare.compare(*paths, out_dir=os.path.join(workdir, 'eval'))
    report = write_report(workdir, task, log, train_dir, evals, maps, paired)
    with open(os.path.join(workdir, 'report.md')) as f:
      print(f.read(), flush=True)
  return {'status': 'done', 'report': report}


def _list(text: str, field: str) -> tuple[str, ...]:
  items = tuple(t.strip() for t in str(text).split(',') if t.strip())
  if not items:
    raise ValueError(f'--pipeline.{field} needs at least one entry, got {text!r}.')
  return items


def settings_from_config(cfg, command: str) -> tuple[str, str, dict]:
  """(task, workdir, the other `reproduce` keyword arguments) from a pipeline config
  (experiments/configs/pipeline.py); workdir defaults to runs/<command>/<task>."""
  task = constants.check_task(cfg.task)
  workdir = cfg.workdir or os.path.join('runs', command, task)
  kw = dict(
    stages=_list(cfg.stages, 'stages'),
    dataset=cfg.dataset or None,
    num_episodes=cfg.num_episodes,
    collect_envs=cfg.collect_envs,
    seed=cfg.seed,
    demo_style=cfg.demo_style,
    max_train_steps=cfg.max_train_steps,
    time_limit_s=cfg.time_limit_s,
    eval_envs=cfg.eval_envs,
    eval_modes=_list(cfg.eval_modes, 'eval_modes'),
    eval_seed=cfg.eval_seed,
    eval_group_size=cfg.eval_group_size,
    eval_episode_len=cfg.eval_episode_len,
    num_videos=cfg.num_videos,
    video_size=cfg.video_size,
    progress=cfg.progress,
    ensemble_m=cfg.ensemble_m,
    pretrain_steps=cfg.pretrain_steps,
    pretrain_config=cfg.pretrain,
  )
  return task, workdir, kw
