"""A tiny plan for the CPU: a few demos, the tiny config trained in slices, both evaluation modes, a
bench row. It needs several queue calls by construction (each call trains one slice of `slice_steps`):

  python -m experiments.queue --plan=experiments/plans/tiny.py --workdir=/tmp/tiny_queue
  (exit 3, rerun until exit 0; --plan_set=num_steps=60 --plan_set=slice_steps=20 changes the sizes)
"""

from __future__ import annotations

import os

from experiments.plans import steps

OPTIONS = dict(
  task='transfer_cube',
  num_episodes=4,
  num_steps=30,
  slice_steps=10,
  eval_envs=2,
  eval_episode_len=20,
  bench=True,
)


def get_plan(root: str, task, num_episodes, num_steps, slice_steps, eval_envs, eval_episode_len, bench):
  data, train_dir = os.path.join(root, 'data'), os.path.join(root, 'train')
  overrides = (
    '--config.eval_every=10',
    '--config.checkpoint_every=10',
    '--config.num_val_batches=1',
    '--config.tensorboard=False',
  )
  plan = [
    steps.collect('collect', task, data, num_episodes, envs=num_episodes),
    steps.train('train', data, train_dir, 'tiny', num_steps, ['collect'], overrides, max_steps=slice_steps),
  ]
  eval_extra = (f'--episode_len={eval_episode_len}', f'--group_size={eval_envs}', '--num_videos=0')
  for mode in steps.EVAL_MODES:
    out = os.path.join(root, 'eval', mode)
    plan.append(steps.evaluate(f'eval_{mode}', train_dir, out, mode, eval_envs, ['train'], extra=eval_extra))
  if bench:
    plan.append(steps.bench('bench_render', os.path.join(root, 'bench'), ['render'], ['--backend=cpu']))
  return plan
