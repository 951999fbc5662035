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

dry_run=True keeps the structure and shrinks every size (tiny config, 4 demos, 20 / 40 steps, 2
rollouts of 20 steps, CPU bench sizes) so that the whole plan runs on a CPU.
"""

from __future__ import annotations

import os

from experiments.plans import steps

OPTIONS = dict(
  tasks=('transfer_cube', 'insertion'),
  seeds=(0, 1, 2),
  checkpoints=(10_000, 20_000),
  eval_envs=500,
  num_episodes=50,
  collect_envs=64,
  pretrain_steps=3000,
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


def main_runs(root, task, o) -> list:
  """Priority 1 for one task: demos, backbone, per seed: train to each checkpoint, evaluate it in both modes."""
  task_dir = os.path.join(root, task)
  data = os.path.join(task_dir, 'data')
  backbone = os.path.join(task_dir, 'backbone', 'backbone.npz')
  dry = o['dry_run']
  plan = [
    steps.collect(f'collect_{task}', task, data, o['num_episodes'], o['collect_envs']),
    steps.pretrain(f'pretrain_{task}', data, backbone, o['config'], o['pretrain_steps'], [f'collect_{task}'],
                   ('--pretrain.batch_size=2', '--pretrain.eval_every=1') if dry else ()),
  ]  # fmt: skip
  for label, workdir, overrides in seed_runs(o['seeds'], task_dir, o['seed_programs'], o['multi_impl']):
    deps = [f'pretrain_{task}']
    for k in o['checkpoints']:
      name = f'train_{task}_{label}_{k}'
      over = (*overrides, f'--config.backbone_weights={backbone}', *(DRY_TRAIN if dry else ()))
      plan.append(steps.train(name, data, workdir, o['config'], k, deps, over))
      deps = []
      for mode in steps.EVAL_MODES:
        out = os.path.join(workdir, 'eval', f'step{k}_{mode}')
        ev = f'eval_{task}_{label}_{k}_{mode}'
        plan.append(
          steps.evaluate(ev, workdir, out, mode, o['eval_envs'], [name], k, DRY_EVAL if dry else ())
        )
        deps.append(ev)  # the next training continues this workdir only after both evaluations
  return plan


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
  plan = [steps.bench_gpu('bench_gpu', os.path.join(root, 'bench', 'gpu'), o['gpu_rows_budget_s'], extra)]
  for task in o['tasks']:
    plan += main_runs(root, task, o)
  for task in o['ablation_tasks']:
    plan += ablations(root, task, o)
  for row in o['bench_rows']:
    plan.append(steps.bench(f'bench_{row}', os.path.join(root, 'bench', row), [row], extra))
  return plan
