"""The paper's simulated experiments, in priority order, for `python -m experiments.queue`:

  python -m experiments.queue --plan=experiments/plans/paper.py --workdir=runs/queue/paper --time_limit_s=3300
  python -m experiments.queue --plan=experiments/plans/paper.py --plan_set=dry_run=True \\
      --workdir=/tmp/paper_dry --time_limit_s=900      # the same steps at the tiny config, on a CPU

0. The GPU-efficiency rows (`python -m experiments.bench gpu`, one call of `gpu_rows_budget_s`): the
   multi-model implementations against separate programs, the 1,000-env evaluation, the renderer and
   the query latency, so that the training below can use the fastest way to train its seeds.
1. transfer_cube and insertion: 50 scripted demos, a sim-pretrained backbone (experiments.pretrain_backbone),
   the paper config trained once per seed of `seeds` (`seed_programs='separate'`, the faster on a GPU;
   'multi' trains them as the models of one multi-model program), evaluated at `checkpoints` (10,000 and 20,000 steps: the
   run continues in the same workdir after the first evaluation) with `eval_envs` rollouts per model in
   both modes (temporal ensemble, open loop) on the same start states: each seed and mean +- sd.
2. Ablations on `ablation_tasks` (experiments.ablate's multi-model studies, `len(seeds)` training seeds
   per variant, the same backbone): chunk_size, cvae on scripted and on human-style demos, temporal_agg
   and num_demos (`demo_counts`; it collects its own demos, enough for the largest count).
3. The performance rows: `python -m experiments.bench all`, one step per row.

Machine-sized units (experiments.lib.queue_units; `queue --status` lists them, `queue --unit=NAME` runs one):
nothing but small result files outlives a GPU machine, so every chain that hands on demos, a backbone
or a checkpoint is one unit, estimated from the measured speeds in MEASURED and checked to fit
`queue --max_unit_s` (20 min). Each seed is its own unit, `TASK_seedS` (collect -> pretrain -> train to the first
checkpoint -> both evaluations: transfer_cube 13.4 min, insertion 15.8 min); the demos and backbone
are made again in every unit (the same seed-0 starts; about 5.3-5.7 min of each unit, which carrying
them would save: the 50 state-only demos are about 7.5 MB a task, a backbone 45 MB in fp32, 22 MB in
bf16, more than one returned file or the room a call's copied tree leaves beside the wheels). A later
checkpoint (20,000 steps) is a unit of its own, `TASK_seedS_K`: a fresh workdir
(TASK/train_seedS_K) trained straight to K, then both evaluations (16.0 and 18.4 min), since the
first unit's checkpoints do not outlive its machine. The GPU rows are unit `gpu_rows`, each bench row
at the end one unit; the ablation studies are multi-call pipelines, not yet cut into units.

dry_run=True keeps the structure and shrinks every size (tiny config, 4 demos, 20 / 40 steps, 2
rollouts of 20 steps, CPU bench sizes) so that the whole plan runs on a CPU.
"""

from __future__ import annotations

import dataclasses
import math
import os

from experiments.plans import steps

OPTIONS = dict(
  tasks=('transfer_cube', 'insertion'),
  seeds=(0, 1, 2),
  checkpoints=(10_000, 20_000),
  eval_envs=500,
  num_episodes=50,
  collect_envs=64,
  pretrain_steps=4000,
  config='paper',
  ablation_tasks=('transfer_cube',),
  studies=('chunk_size', 'cvae', 'cvae_human', 'temporal_agg', 'num_demos'),
  demo_counts=(10, 25, 50, 100, 200, 500, 1000),
  bench_rows=('render', 'infer', 'train', 'collect', 'data'),
  seed_programs='separate',
  multi_impl='auto',
  gpu_rows_budget_s=510,
  dry_run=False,
)

# Measured speeds the unit estimates come from (one H100, the paper config; BUILD_NOTES "Headline" and
# "Training speed"): the collect stage's 50 demos in 164 s; the headline chains' backbone pretraining
# (4,000 steps) and 10,000 training steps and both 500-rollout evaluations, per task; the training
# loop's steady 64 steps/s. A training run costs its fixed part (compile, start, the headline run's
# time beyond 10,000 steps at the steady rate) plus its steps at the steady rate.
MEASURED = dict(
  collect_s_per_64_demos=164.0,
  pretrain_s_per_4000_steps=dict(transfer_cube=154.0, insertion=176.5),
  train_s_at_10000_steps=dict(transfer_cube=263.0, insertion=318.2),
  train_steps_per_s=64.0,
  both_evals_s_at_500_rollouts=dict(transfer_cube=223.0, insertion=286.9),
)

DRY_RUN = dict(
  checkpoints=(20, 40),
  eval_envs=2,
  num_episodes=4,
  collect_envs=4,
  pretrain_steps=2,
  config='tiny',
  demo_counts=(3, 4),
  seeds=(0, 1),
)
DRY_TRAIN = ('--config.eval_every=10', '--config.checkpoint_every=10', '--config.num_val_batches=1')
DRY_EVAL = ('--episode_len=20', '--group_size=2', '--num_videos=0')
DRY_PIPELINE = (
  '--pipeline.eval_envs=2',
  '--pipeline.eval_group_size=2',
  '--pipeline.eval_episode_len=20',
  '--pipeline.num_videos=0',
  '--config.num_steps=20',
  '--config.eval_every=10',
  '--config.checkpoint_every=10',
  '--config.num_val_batches=1',
)


def seed_runs(
  seeds, task_dir: str, how: str = 'separate', multi_impl: str = 'auto'
) -> list[tuple[str, str, tuple[str, ...]]]:
  """(label, training workdir, config overrides) per training program. 'separate': one program per seed
  in TASK_DIR/train_seed<S> (on one H200 one model's paper step takes 24.7 ms, 3 vmapped models 280.7 ms:
  separate programs train 3 seeds 3.3x faster); 'multi': all seeds as the models of one multi-model run in
  TASK_DIR/train (experiments.eval then evaluates every model of the workdir on the same starts), computed
  by MULTI_IMPL (config.multi_impl: 'vmap', 'conv_loop', 'unroll' or 'auto')."""
  if how == 'separate':
    return [(f'seed{s}', os.path.join(task_dir, f'train_seed{s}'), (f'--config.seed={s}',)) for s in seeds]
  if how != 'multi':
    raise ValueError(f"seed_programs must be 'separate' or 'multi', got {how!r}.")
  overrides = (
    f'--config.num_models={len(seeds)}',
    f'--config.model_overrides=seed={",".join(map(str, seeds))}',
    f'--config.multi_impl={multi_impl}',
  )
  return [('seeds', os.path.join(task_dir, 'train'), overrides)]


def estimates(task: str, o) -> dict:
  """Seconds per step kind for TASK from MEASURED (None for a dry run or a task not measured)."""
  m = MEASURED
  if o['dry_run'] or task not in m['train_s_at_10000_steps']:
    return dict(collect=None, pretrain=None, train=lambda k: None, evaluate=None)
  fixed = m['train_s_at_10000_steps'][task] - 10_000 / m['train_steps_per_s']
  return dict(
    collect=m['collect_s_per_64_demos'] * math.ceil(o['num_episodes'] / 64),
    pretrain=m['pretrain_s_per_4000_steps'][task] * o['pretrain_steps'] / 4000,
    train=lambda k: fixed + k / m['train_steps_per_s'],
    evaluate=m['both_evals_s_at_500_rollouts'][task] / 2 * o['eval_envs'] / 500,
  )


def _in(step, units, estimate_s):
  return dataclasses.replace(step, units=tuple(units), estimate_s=estimate_s)


def main_runs(root, task, o) -> tuple[list, list]:
  """Priority 1 for one task: demos, backbone, per seed: train to each checkpoint, evaluate it in both
  modes. Separate seed programs: unit TASK_seedS trains to the first checkpoint, unit TASK_seedS_K a
  fresh workdir straight to each later K; one multi-model program: one unit continuing its workdir.
  Returns (the steps up to the first checkpoint, the steps of the later checkpoints' own units)."""
  task_dir = os.path.join(root, task)
  data = os.path.join(task_dir, 'data')
  backbone = os.path.join(task_dir, 'backbone', 'backbone.npz')
  dry = o['dry_run']
  est = estimates(task, o)
  runs = seed_runs(o['seeds'], task_dir, o['seed_programs'], o['multi_impl'])
  separate = o['seed_programs'] == 'separate'
  ks = o['checkpoints']
  if separate:  # the first checkpoint of every seed first, then each later one
    all_units = [
      f'{task}_{label}' + ('' if i == 0 else f'_{k}') for i, k in enumerate(ks) for label, _, _ in runs
    ]
  else:
    all_units = [f'{task}_{label}' for label, _, _ in runs]
  plan = [
    _in(steps.collect(f'collect_{task}', task, data, o['num_episodes'], o['collect_envs']), all_units,
        est['collect']),
    _in(steps.pretrain(f'pretrain_{task}', data, backbone, o['config'], o['pretrain_steps'], [f'collect_{task}'],
                       ('--pretrain.batch_size=2', '--pretrain.eval_every=1') if dry else ()), all_units,
        est['pretrain']),
  ]  # fmt: skip
  later = []
  deps = {label: [f'pretrain_{task}'] for label, _, _ in runs}
  for i, k in enumerate(ks):
    out_steps = later if separate and i > 0 else plan
    for label, workdir, overrides in runs:
      unit, wd = f'{task}_{label}', workdir
      if separate and i > 0:  # its own unit: a fresh workdir trained straight to K
        unit, wd, deps[label] = f'{unit}_{k}', f'{workdir}_{k}', [f'pretrain_{task}']
      name = f'train_{task}_{label}_{k}'
      over = (*overrides, f'--config.backbone_weights={backbone}', *(DRY_TRAIN if dry else ()))
      train_s = est['train'](k) if separate else None
      out_steps.append(_in(steps.train(name, data, wd, o['config'], k, deps[label], over), [unit], train_s))
      deps[label] = []
      for mode in steps.EVAL_MODES:
        out = os.path.join(wd, 'eval', f'step{k}_{mode}')
        ev = f'eval_{task}_{label}_{k}_{mode}'
        step = steps.evaluate(ev, wd, out, mode, o['eval_envs'], [name], k, DRY_EVAL if dry else ())
        out_steps.append(_in(step, [unit], est['evaluate']))
        deps[label].append(ev)  # a training that continues this workdir starts only after both evaluations
  return plan, later


def ablations(root, task, o) -> list:
  """Priority 2 for one task: experiments.ablate studies and the num_demos pipelines."""
  task_dir = os.path.join(root, task)
  data = os.path.join(task_dir, 'data')
  backbone = os.path.join(task_dir, 'backbone', 'backbone.npz')
  common = (
    f'--pipeline.task={task}',
    f'--config.backbone_weights={backbone}',
    f'--pipeline.eval_envs={o["eval_envs"]}',
  )
  common += DRY_PIPELINE if o['dry_run'] else ()
  deps = [f'collect_{task}', f'pretrain_{task}']
  plan = []
  for study in o['studies']:
    if study == 'num_demos':  # collects its own demos, as many as its largest count needs
      args = ('--study=num_demos', f'--values={",".join(map(str, o["demo_counts"]))}', *common)
    elif study == 'cvae_human':  # the paper's human-data row: human-style demos, collected by the study
      args = ('--study=cvae', '--pipeline.demo_style=human', *common)
    else:
      args = (f'--study={study}', f'--pipeline.dataset={data}', *common)
    args += (f'--pipeline.seeds={len(o["seeds"])}',)
    if o['dry_run'] and study == 'chunk_size':
      args += ('--values=1,10',)
    plan.append(
      steps.pipeline(
        f'ablate_{task}_{study}',
        'ablate',
        os.path.join(root, 'ablate', f'{task}_{study}'),
        o['config'],
        args,
        deps,
      )
    )
  return plan


def get_plan(root: str, **o) -> list:
  if o['dry_run']:
    o = {**o, **DRY_RUN}
  extra = ('--backend=cpu',) if o['dry_run'] else ()
  # 0. the GPU-efficiency rows first (experiments.bench gpu, one call), so that what follows can use
  # the fastest multi-model implementation they find (seed_programs / multi_impl)
  plan = [
    _in(steps.bench_gpu('bench_gpu', os.path.join(root, 'bench', 'gpu'), o['gpu_rows_budget_s'], extra),
        ['gpu_rows'], None if o['dry_run'] else o['gpu_rows_budget_s'] + 30),
  ]  # fmt: skip
  # then, in the campaign's order: every task's seeds at the first checkpoint; the num_demos study;
  # the later checkpoints (units of their own); the other ablations
  later = []
  for task in o['tasks']:
    first, rest = main_runs(root, task, o)
    plan += first
    later += rest
  first_studies = [s for s in o['studies'] if s == 'num_demos']
  for task in o['ablation_tasks']:
    plan += ablations(root, task, {**o, 'studies': first_studies})
  plan += later
  for task in o['ablation_tasks']:
    plan += ablations(root, task, {**o, 'studies': [s for s in o['studies'] if s not in first_studies]})
  for row in o['bench_rows']:
    plan.append(
      _in(steps.bench(f'bench_{row}', os.path.join(root, 'bench', row), [row], extra), [f'bench_{row}'], None)
    )
  return plan
