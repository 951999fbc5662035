"""The paper's simulated experiment for one task: scripted demos -> ACT training -> vmapped evaluation.

  python -m experiments.reproduce [--pipeline.task=transfer_cube] [--pipeline.workdir=runs/reproduce/<task>]
      [--config=experiments/configs/paper.py --config.num_steps=10000 ...]
      [--pipeline.stages=collect,pretrain,train,eval,report] [--pipeline.max_train_steps=N]
      [--pipeline.time_limit_s=S] [--pipeline.pretrain_steps=0] [--pipeline.eval_envs=500]
      [--pipeline.eval_modes=temporal_agg,open_loop] [--pipeline.ensemble_m=0.01]

The pipeline's settings are experiments/configs/pipeline.py (shared with experiments.ablate; every
field can be overridden as --pipeline.FIELD=VALUE), the training config is --config. Stages, each
runnable on its own (--pipeline.stages) and each skipped when its output already exists:
  collect  `num_episodes` verified scripted demos (seed `seed`) into WORKDIR/data (or use `dataset`)
  pretrain only with pretrain_steps=N > 0 (off by default, a deviation from the paper): N steps of
           sim-supervised backbone pretraining (experiments.pretrain_backbone) into
           WORKDIR/backbone.npz, which the train stage then starts from (config.backbone_weights)
  train    the config (default: the paper's) in WORKDIR/train; resumable, so a wall-clock-limited job
           passes max_train_steps / time_limit_s and reruns the same command until training is done
  eval     the best-validation checkpoint over `eval_envs` vmapped rollouts per mode in eval_modes
           (temporal_agg: query every step + temporal ensemble; open_loop: execute each chunk)
  report   WORKDIR/report.json and report.md: success rates (paper and strict metric, Wilson 95 %
           intervals) beside the original's published number, the "Reward >= r" table, success by
           distance to the nearest training demo (experiments.analysis.failure_map), stage wall times

WORKDIR/stages.json keeps every stage's status and accumulated wall time across invocations. The
command exits 0 when everything asked for is done and 3 when training paused at a limit (rerun it).
The stages themselves are experiments/lib/pipeline.py.
"""

from __future__ import annotations

import os

from absl import flags
from ml_collections import config_flags

from experiments.lib import cli, compile_cache, pipeline

CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'configs')


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  config_flags.DEFINE_config_file(
    'pipeline', os.path.join(CONFIG_DIR, 'pipeline.py'), 'pipeline settings (stages, demos, evaluation)'
  )
  config_flags.DEFINE_config_file(
    'config', os.path.join(CONFIG_DIR, 'paper.py'), 'training config file', lock_config=True
  )
  compile_cache.define_flag()


def main(argv) -> int:
  cli.no_positional(argv)
  task, workdir, kw = pipeline.settings_from_config(flags.FLAGS.pipeline, 'reproduce')
  compile_cache.enable(flags.FLAGS.compilation_cache)
  out = pipeline.reproduce(flags.FLAGS.config, task, workdir, **kw)
  return pipeline.EXIT_PAUSED if out['status'] == 'paused' else 0


if __name__ == '__main__':
  cli.run(main, define_flags)
