"""The paper's simulated experiment for one task: scripted demos -> ACT training -> vmapped evaluation.

  python -m experiments.reproduce --task=transfer_cube [--workdir=runs/reproduce/transfer_cube]
      [--config=experiments/configs/paper.py --config.num_steps=10000 ...]
      [--stages=collect,pretrain,train,eval,report] [--max_train_steps=N] [--time_limit_s=S]
      [--pretrain_steps=0] [--eval_envs=500] [--eval_modes=temporal_agg,open_loop] [--ensemble_m=0.01]

Stages, each runnable on its own (--stages) and each skipped when its output already exists:
  collect  `--num_episodes` verified scripted demos (seed `--seed`) into WORKDIR/data (or use --dataset)
  pretrain only with --pretrain_steps=N > 0 (off by default, a deviation from the paper): N steps of
           sim-supervised backbone pretraining (experiments.pretrain_backbone) into
           WORKDIR/backbone.npz, which the train stage then starts from (config.backbone_weights)
  train    the config (default: the paper's) in WORKDIR/train; resumable, so a wall-clock-limited job
           passes --max_train_steps / --time_limit_s and reruns the same command until training is done
  eval     the best-validation checkpoint over `--eval_envs` vmapped rollouts per mode in --eval_modes
           (temporal_agg: query every step + temporal ensemble; open_loop: execute each chunk)
  report   WORKDIR/report.json and report.md: success rates (paper and strict metric, Wilson 95 %
           intervals) beside the original's published number, the "Reward >= r" table, success by
           distance to the nearest training demo (experiments.analysis.failure_map), stage wall times

WORKDIR/stages.json keeps every stage's status and accumulated wall time across invocations. The
command exits 0 when everything asked for is done and 3 when training paused at a limit (rerun it).
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

from absl import app, flags, logging
from ml_collections import config_flags

from act_jax import compare
from experiments import compile_cache
from experiments.atomic_io import write_json_atomic, write_text_atomic

_CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'configs')
STAGES = ('collect', 'pretrain', 'train', 'eval', 'report')
EVAL_MODES = ('temporal_agg', 'open_loop')
# The original's README numbers (50 scripted demos, paper metric); see ../shared/reference/ACT_FACTS.md.
PUBLISHED_SUCCESS = {'transfer_cube': 0.90, 'insertion': 0.50}
EXIT_PAUSED = 3


def define_pretrain_flags() -> None:
  """--pretrain_steps and --pretrain.* (reproduce and ablate)."""
  flags.DEFINE_integer(
    'pretrain_steps',
    0,
    'steps of sim-supervised backbone pretraining before '
    'training (0: off, the paper\'s random init here; see experiments.pretrain_backbone)',
  )
  from act_jax import pretrain  # pylint: disable=import-outside-toplevel

  config_flags.DEFINE_config_dict(
    'pretrain',
    pretrain.default_config(),
    'pretraining settings (act_jax/pretrain.py) for --pretrain_steps; its steps field is ignored',
  )


def pretrain_settings(config, pretrain_steps: int, pretrain_config=None):
  """The checked pretraining config for `pretrain_steps` > 0 steps, None for 0 (pretraining off).

  Raises ValueError for a negative step count, for bad settings, and when `config` already names
  backbone weights (both would choose the starting backbone)."""
  if pretrain_steps < 0:
    raise ValueError(f'--pretrain_steps must be >= 0, got {pretrain_steps}.')
  if not pretrain_steps:
    return None
  if config.get('backbone_weights', ''):
    raise ValueError(
      '--pretrain_steps and --config.backbone_weights both choose the starting backbone; pass one of them.'
    )
  from act_jax import pretrain  # pylint: disable=import-outside-toplevel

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


def define_flags() -> None:
  """The command line's flags (defined only when run as a program: importing this module defines none,
  so tests and other command lines can import it)."""
  flags.DEFINE_string('task', 'transfer_cube', 'transfer_cube or insertion')
  flags.DEFINE_string('workdir', None, 'pipeline folder (default: runs/reproduce/<task>)')
  flags.DEFINE_list('stages', list(STAGES), f'stages to run, of {",".join(STAGES)}')
  flags.DEFINE_string(
    'dataset',
    None,
    'use this collected dataset instead of WORKDIR/data (e.g. to share one set of demos between ablations)',
  )
  flags.DEFINE_integer('num_episodes', 50, 'scripted demos to collect (the paper: 50)')
  flags.DEFINE_integer('collect_envs', 64, 'demos simulated at once')
  flags.DEFINE_integer('seed', 0, 'demo seed (episode i: fold_in(PRNGKey(seed), i))')
  define_pretrain_flags()
  flags.DEFINE_integer('max_train_steps', None, 'train at most this many steps per call')
  flags.DEFINE_float(
    'time_limit_s',
    None,
    'stop training after about this many seconds of this call (counted from its start), saving a checkpoint',
  )
  flags.DEFINE_integer('eval_envs', 500, 'rollouts per evaluation mode')
  flags.DEFINE_list('eval_modes', list(EVAL_MODES), f'of {",".join(EVAL_MODES)}')
  flags.DEFINE_integer('eval_seed', 1000, 'evaluation reset seed (differs from the demo seed)')
  flags.DEFINE_integer('eval_group_size', 250, 'envs per jitted evaluation scan (memory bound)')
  flags.DEFINE_float(
    'ensemble_m',
    0.01,
    'temporal-ensemble decay m of the temporal_agg evaluation: '
    'weights exp(-m i), i = 0 the oldest prediction (the original: 0.01)',
  )
  flags.DEFINE_integer('eval_episode_len', None, 'control steps per rollout (default: 400)')
  flags.DEFINE_integer('num_videos', 2, 'mp4s of this many successes and failures per mode')
  flags.DEFINE_string('video_size', '240x320', 'HxW of the rollout videos')
  flags.DEFINE_bool('progress', True, 'tqdm progress bar while training')
  config_flags.DEFINE_config_file(
    'config', os.path.join(_CONFIG_DIR, 'paper.py'), 'training config file', lock_config=True
  )
  compile_cache.define_absl_flag()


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
  import jax  # pylint: disable=import-outside-toplevel

  d = jax.devices()[0]
  return f'{jax.device_count()} x {d.device_kind} ({d.platform})'


# --------------------------------------------------------------------------- stages
def run_collect(task: str, out: str, num_episodes: int, num_envs: int, seed: int) -> dict:
  """Collects the demos unless `out` already holds the dataset; returns the collection summary."""
  from envs_mjx import dataset  # pylint: disable=import-outside-toplevel
  from experiments import collect  # pylint: disable=import-outside-toplevel

  summary_path = os.path.join(out, 'collect_summary.json')
  if os.path.exists(dataset.dataset_dir(out, task)) and os.path.exists(summary_path):
    with open(summary_path) as f:
      summary = json.load(f)
    if summary.get('episodes') != num_episodes:
      raise ValueError(
        f'{out} holds {summary.get("episodes")} demos, not --num_episodes={num_episodes}; '
        'use another --workdir or the same --num_episodes.'
      )
    print(f'[collect] {out} already holds {num_episodes} verified {task} demos', flush=True)
    return summary
  return collect.run(task, num_envs, num_episodes, out, seed=seed)


def run_pretrain(config, dataset_dir: str, out: str, pretrain_config) -> dict | None:
  """Pretrains the backbone into `out` unless it exists; returns the pretraining summary (None if kept)."""
  from experiments import pretrain_backbone  # pylint: disable=import-outside-toplevel

  return pretrain_backbone.run(
    config, pretrain_config, dataset_dir, out, log=lambda line: print(f'[pretrain] {line}', flush=True)
  )


def run_train(
  config, dataset_dir: str, train_dir: str, max_steps: int | None, time_limit_s: float | None, progress: bool
) -> dict:
  from act_jax import train as train_lib  # pylint: disable=import-outside-toplevel

  return train_lib.train_and_evaluate(
    config, dataset_dir, train_dir, progress=progress, max_steps=max_steps, time_limit_s=time_limit_s
  )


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
  from act_jax import checkpoint as ckpt_lib  # pylint: disable=import-outside-toplevel
  from experiments import eval as eval_cli  # pylint: disable=import-outside-toplevel

  ckpt = ckpt_lib.Checkpointer(train_dir)
  best_step = ckpt.best.latest_step()
  ckpt.close()
  results_path = os.path.join(out, 'results.json')
  if os.path.exists(results_path):
    with open(results_path) as f:
      old = json.load(f)
    if (
      old['checkpoint']['step'] == best_step
      and old['num_envs'] == num_envs
      and old['seed'] == seed
      and old['mode'] == mode
      and (episode_len is None or old['episode_len'] == episode_len)
      and (mode != 'temporal_agg' or old.get('ensemble_m') == ensemble_m)
    ):
      print(f'[eval] {mode}: reusing {results_path} (best step {best_step})', flush=True)
      return old, True
  args = eval_cli.settings(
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
  return eval_cli.run(args), False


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
      train_config = json.load(f)
    if not (train_config.get('model') or {}).get('camera_names', True):
      return None  # a state-only policy has no image backbone
    weights = train_config.get('backbone_weights', '') or ''
  if pre is None and weights:
    from experiments import pretrain_backbone  # pylint: disable=import-outside-toplevel

    summary = pretrain_backbone.summary_path(weights)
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


def reproduce(
  config,
  task: str,
  workdir: str,
  *,
  stages=STAGES,
  dataset: str | None = None,
  num_episodes: int = 50,
  collect_envs: int = 64,
  seed: int = 0,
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
  from envs_mjx import constants  # pylint: disable=import-outside-toplevel

  constants.check_task(task)
  unknown = [s for s in stages if s not in STAGES]
  if unknown:
    raise ValueError(f'unknown stage(s) {unknown}; choose from {", ".join(STAGES)}.')
  bad_modes = [m for m in eval_modes if m not in EVAL_MODES]
  if bad_modes:
    raise ValueError(f'unknown eval mode(s) {bad_modes}; choose from {", ".join(EVAL_MODES)}.')
  if eval_envs < 1:
    raise ValueError(f'--eval_envs must be >= 1, got {eval_envs}.')
  pretrain_config = pretrain_settings(config, pretrain_steps, pretrain_config)
  t_call = time.time()
  os.makedirs(workdir, exist_ok=True)
  log = StageLog(workdir)
  data_dir = dataset or os.path.join(workdir, 'data')
  train_dir = os.path.join(workdir, 'train')
  device = _device()

  if 'collect' in stages and dataset is None:
    t0 = time.time()
    summary = run_collect(task, data_dir, num_episodes, collect_envs, seed)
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
        '(--stages=pretrain,train or the default stages).'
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
    from experiments.analysis import failure_map  # pylint: disable=import-outside-toplevel

    maps = {m: failure_map.run(os.path.join(workdir, 'eval', m, 'results.json'), data_dir) for m in evals}
    paired = None
    if len(evals) == 2:  # the same seed and envs in both modes: compare them env by env
      paths = [os.path.join(workdir, 'eval', m, 'results.json') for m in evals]
      paired = compare.compare(*paths, out_dir=os.path.join(workdir, 'eval'))
    report = write_report(workdir, task, log, train_dir, evals, maps, paired)
    with open(os.path.join(workdir, 'report.md')) as f:
      print(f.read(), flush=True)
  return {'status': 'done', 'report': report}


def main(argv) -> None:
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments {argv[1:]}; use --flag=value.')
  logging.set_verbosity(logging.WARNING)
  f = flags.FLAGS
  workdir = f.workdir or os.path.join('runs', 'reproduce', f.task)
  run_or_exit(
    lambda: reproduce(
      f.config,
      f.task,
      workdir,
      stages=tuple(f.stages),
      dataset=f.dataset,
      num_episodes=f.num_episodes,
      collect_envs=f.collect_envs,
      seed=f.seed,
      max_train_steps=f.max_train_steps,
      time_limit_s=f.time_limit_s,
      eval_envs=f.eval_envs,
      eval_modes=tuple(f.eval_modes),
      eval_seed=f.eval_seed,
      eval_group_size=f.eval_group_size,
      eval_episode_len=f.eval_episode_len,
      num_videos=f.num_videos,
      video_size=f.video_size,
      progress=f.progress,
      ensemble_m=f.ensemble_m,
      pretrain_steps=f.pretrain_steps,
      pretrain_config=f.pretrain,
    ),
    compilation_cache=f.compilation_cache,
  )


def run_or_exit(job, compilation_cache: str | None = None) -> None:
  """Runs `job() -> {'status': 'done'|'paused', ...}` for a command line, after pointing JAX's
  compilation cache at `compilation_cache` (`experiments.compile_cache.enable`): bad input is one line
  on stderr and exit 2, a pause (training stopped at a limit) exit 3, done exit 0."""
  try:
    compile_cache.enable(compilation_cache)
    out = job()
  except (ValueError, FileExistsError, FileNotFoundError, RuntimeError) as e:
    print(f'error: {e}', file=sys.stderr)
    sys.exit(2)
  if out['status'] == 'paused':
    sys.exit(EXIT_PAUSED)


if __name__ == '__main__':
  define_flags()
  app.run(main)
