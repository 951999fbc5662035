"""Train ACT on a collected dataset, a folder of the original's hdf5 episodes, or a LeRobot dataset.

  python -m experiments.train --dataset=DIR --workdir=DIR [--config=experiments/configs/tiny.py] \
      [--config.num_steps=200 --config.batch_size=16 ...]

Any config field can be overridden on the command line. Rerunning the same command
continues from the latest checkpoint in --workdir (same rng stream). Outputs in --workdir:
checkpoints/{latest,best}/, metrics.jsonl, tb/ (TensorBoard), loss_curves.png, config.json,
norm_stats.json, summary.json. Multi-host: launch one process per host with --multihost
(calls jax.distributed.initialize(), which reads the cluster from the environment).
"""

import os
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from experiments import compile_cache

_CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'configs')

_DATASET = flags.DEFINE_string(
  'dataset',
  None,
  'dataset directory: one written by python -m experiments.collect, a folder of the original ACT '
  "episode_<i>.hdf5 files, or a LeRobot dataset root (meta/info.json); the format is detected.",
)
_WORKDIR = flags.DEFINE_string('workdir', None, 'output directory; rerun with the same one to resume.')
_MULTIHOST = flags.DEFINE_bool('multihost', False, 'call jax.distributed.initialize() first.')
_PROGRESS = flags.DEFINE_bool('progress', True, 'show a tqdm progress bar.')
_MAX_STEPS = flags.DEFINE_integer(
  'max_steps',
  None,
  'train at most this many steps in this call, then '
  'save and exit (rerun to continue); for wall-clock-limited jobs.',
)
_TIME_LIMIT = flags.DEFINE_float(
  'time_limit_s',
  None,
  'stop this call after about this many seconds, saving the latest checkpoint (rerun to continue).',
)
config_flags.DEFINE_config_file(
  'config',
  os.path.join(_CONFIG_DIR, 'paper.py'),
  'training config file (experiments/configs/paper.py or tiny.py).',
  lock_config=True,
)
compile_cache.define_absl_flag()


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments {argv[1:]}; use --flag=value.')
  if not _DATASET.value or not _WORKDIR.value:
    raise app.UsageError('pass both --dataset=DIR and --workdir=DIR.')
  logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
  import jax  # pylint: disable=import-outside-toplevel

  try:
    compile_cache.enable(flags.FLAGS.compilation_cache)
  except ValueError as e:
    print(f'error: {e}', file=sys.stderr)
    sys.exit(2)
  if _MULTIHOST.value:
    jax.distributed.initialize()
  from act_jax import train as train_lib  # pylint: disable=import-outside-toplevel

  config = flags.FLAGS.config
  try:
    summary = train_lib.train_and_evaluate(
      config,
      _DATASET.value,
      _WORKDIR.value,
      progress=_PROGRESS.value,
      max_steps=_MAX_STEPS.value,
      time_limit_s=_TIME_LIMIT.value,
    )
  except ValueError as e:
    print(f'error: {e}', file=sys.stderr)
    sys.exit(2)
  except KeyboardInterrupt as e:  # act_jax.train.TrainingInterrupted says where a rerun resumes
    print(f'\n{e or "interrupted"}', file=sys.stderr)
    sys.exit(130)
  if jax.process_index() == 0:
    state = 'done' if summary['complete'] else 'paused (rerun the same command to continue)'
    print(
      f'{state}: step {summary["final_step"]}, best validation loss '
      f'{summary["best_val_loss"]:.5f}; outputs in {os.path.abspath(_WORKDIR.value)}'
    )


if __name__ == '__main__':
  app.run(main)
