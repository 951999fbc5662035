"""Train ACT on a collected dataset, a folder of the original's hdf5 episodes, or a LeRobot dataset.

  python -m experiments.train [--dataset=data/transfer_cube] [--workdir=runs/transfer_cube]
      [--config=experiments/configs/tiny.py] [--config.num_steps=200 --config.batch_size=16 ...]

With no flags it trains the paper's config on collect's default output (data/transfer_cube, written by
`python -m experiments.collect`) into runs/<dataset folder name>.

Any config field can be overridden on the command line. Rerunning the same command
continues from the latest checkpoint in --workdir (same rng stream). Outputs in --workdir:
checkpoints/{latest,best}/, metrics.jsonl, tb/ (TensorBoard), loss_curves.png, config.json,
norm_stats.json, summary.json. Multi-host: launch one process per host with --multihost
(calls jax.distributed.initialize(), which reads the cluster from the environment).

--config.num_models=N trains N independent models in one jitted program (act_jax.multi_model), each in
WORKDIR/model_<i>/ with the outputs above; --config.model_overrides='seed=0,1,2;kl_weight=10,1,1'
gives per-model values of the fields that keep shapes (seed, lr, lr_backbone, kl_weight, use_cvae,
augmentation, num_train_episodes; seeds default to seed + i). `python -m experiments.eval
--workdir=WORKDIR` then evaluates all N on the same starts.
"""

import os

import jax
from absl import flags
from ml_collections import config_flags

from act_jax import training
from act_jax import validate
from experiments.lib import cli, compile_cache

_CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'configs')

DEFAULT_DATASET = os.path.join('data', 'transfer_cube')  # experiments.collect's default --out
DEFAULT_RUNS = 'runs'


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string(
    'dataset',
    DEFAULT_DATASET,
    'dataset directory: one written by python -m experiments.collect, a folder of the original ACT '
    "episode_<i>.hdf5 files, or a LeRobot dataset root (meta/info.json); the format is detected.",
  )
  flags.DEFINE_string(
    'workdir', None, f'output directory (default: {DEFAULT_RUNS}/<dataset folder name>); rerun to resume.'
  )
  flags.DEFINE_bool('multihost', False, 'call jax.distributed.initialize() first.')
  flags.DEFINE_bool('progress', True, 'show a tqdm progress bar.')
  flags.DEFINE_integer(
    'max_steps',
    None,
    'train at most this many steps in this call, then '
    'save and exit (rerun to continue); for wall-clock-limited jobs.',
  )
  flags.DEFINE_float(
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
  compile_cache.define_flag()


def default_workdir(dataset: str) -> str:
  """runs/<the dataset folder's name>: data/transfer_cube trains into runs/transfer_cube."""
  return os.path.join(DEFAULT_RUNS, os.path.basename(os.path.normpath(dataset)) or 'run')


def main(argv):
  cli.no_positional(argv)
  FLAGS = flags.FLAGS
  compile_cache.enable(FLAGS.compilation_cache)  # its bad value is an error before any work
  dataset, workdir = FLAGS.dataset, FLAGS.workdir or default_workdir(FLAGS.dataset)
  validate.train_config(FLAGS.config)  # the settings and the output first, before anything is read
  validate.output_dir(workdir, '--workdir')
  if not os.path.isdir(dataset):
    if dataset == DEFAULT_DATASET:
      raise ValueError(
        f'dataset {dataset} does not exist; run python -m experiments.collect first (it writes there by '
        'default), or pass --dataset=DIR.'
      )
    raise ValueError(
      f'dataset {dataset} does not exist; pass --dataset=DIR written by python -m experiments.collect.'
    )
  print(f'training on {dataset} into {workdir} (config {FLAGS["config"].config_filename})', flush=True)
  if FLAGS.multihost:
    jax.distributed.initialize()
  summary = training.train_and_evaluate(
    FLAGS.config,
    dataset,
    workdir,
    progress=FLAGS.progress,
    max_steps=FLAGS.max_steps,
    time_limit_s=FLAGS.time_limit_s,
  )
  if jax.process_index() == 0:
    state = 'done' if summary['complete'] else 'paused (rerun the same command to continue)'
    print(
      f'{state}: step {summary["final_step"]}, best validation loss '
      f'{summary["best_val_loss"]:.5f}; outputs in {os.path.abspath(workdir)}'
    )


def console_main() -> None:
  """The `act-jax-train` console script (pyproject.toml): the same as `python -m experiments.train`."""
  cli.run(main, define_flags)


if __name__ == '__main__':
  console_main()
