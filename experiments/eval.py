"""Closed-loop evaluation of a trained ACT checkpoint in the MJX scenes.

  python -m experiments.eval --workdir=DIR [--num_envs=1000] [--temporal_agg] [--seed=S] [--out=DIR]

Loads the checkpoint (act_jax.policy.load_policy), evaluates it on ``num_envs`` envs with
independent reset keys (vmapped, in groups of ``group_size``, one jitted scan per group), and writes
``results.json`` (paper metric = stage 4 at any step, strict end-of-episode metric, both with Wilson
95 % intervals; the original's "Reward >= r" table; mean return; timing), mp4 videos of a few
successful and failed rollouts and a PNG of the joint targets of one rollout. Output goes to
``WORKDIR/eval/<checkpoint>_<mode>_n<N>_seed<S>/`` unless ``--out`` is given.

A comma-separated ``--ensemble_m`` (with ``--temporal_agg``) or ``--query_period`` runs one evaluation
per value on the same start states, each in OUT/<label>/, and writes the comparison table
OUT/sweep.json, sweep.md and sweep.png (``experiments.lib.eval_sweep``). The evaluation itself is
``experiments/lib/checkpoint_eval.py``.

A workdir of a multi-model training run (``--config.num_models=N``: WORKDIR/model_<i>/) is evaluated
as a whole: all N models in one vmapped program on the same start states, each model's results in
OUT/model_<i>/ and the per-model table with the mean +- sd in OUT/results.json
(``experiments/lib/multi_eval.py``).
"""

from __future__ import annotations

from typing import Sequence

from absl import flags

from act_jax import multi_model
from experiments.lib import checkpoint_eval, cli, compile_cache, multi_eval


def define_flags() -> None:
  """The command line's flags (defined only when run as a program); defaults: checkpoint_eval.DEFAULTS."""
  D = checkpoint_eval.DEFAULTS
  flags.DEFINE_string('workdir', None, 'training workdir (holds checkpoints/, config.json)', required=True)
  flags.DEFINE_enum(
    'which',
    D['which'],
    ['best', 'latest'],
    "checkpoint kind: 'best' (lowest validation loss, as the original) or 'latest'",
  )
  flags.DEFINE_integer('step', D['step'], 'a specific saved step (default: newest)')
  flags.DEFINE_string(
    'task',
    D['task'],
    "task to evaluate on; must match the checkpoint's dataset (needed when the "
    'checkpoint does not record its task)',
  )
  flags.DEFINE_integer('num_envs', D['num_envs'], 'episodes (the original evaluates 50)')
  flags.DEFINE_integer('seed', D['seed'], 'env i is reset with fold_in(PRNGKey(seed), i)')
  flags.DEFINE_bool(
    'temporal_agg',
    D['temporal_agg'],
    'temporal ensemble (query every step); default: open loop, query every chunk',
  )
  flags.DEFINE_string(
    'ensemble_m',
    D['ensemble_m'],
    'temporal-ensemble decay m: weights exp(-m i), i = 0 the oldest prediction (default '
    '0.01, the original; 0 = plain mean; < 0 favours the newest, a diagnostic). A comma-'
    'separated list runs a sweep: one evaluation per value on the same starts, and a table',
  )
  flags.DEFINE_string(
    'query_period',
    D['query_period'],
    'open-loop query period in steps (default: chunk size, as the original); a comma-'
    'separated list runs a sweep',
  )
  flags.DEFINE_integer('episode_len', D['episode_len'], 'control steps (default: the env, 400)')
  flags.DEFINE_integer('group_size', D['group_size'], 'envs per jitted scan (memory bound)')
  flags.DEFINE_string(
    'cameras', D['cameras'], 'comma-separated policy cameras; must be the ones the policy was trained on'
  )
  flags.DEFINE_bool('bf16', D['bf16'], 'run the model in bfloat16')
  flags.DEFINE_string('out', D['out'], 'output directory (default: under WORKDIR/eval/)')
  flags.DEFINE_integer('num_videos', D['num_videos'], 'mp4s of this many successes and failures')
  flags.DEFINE_string('video_camera', D['video_camera'], "camera of the videos (default: the policy's first)")
  flags.DEFINE_string(
    'video_size',
    D['video_size'],
    "HxW of the videos, e.g. 240x320 (default: the policy's training image size)",
  )
  flags.DEFINE_bool('quiet', D['quiet'], 'print nothing but errors')
  compile_cache.define_flag()


def main(argv: Sequence[str]) -> dict:
  cli.no_positional(argv)
  compile_cache.enable(flags.FLAGS.compilation_cache)
  args = checkpoint_eval.settings(
    flags.FLAGS.workdir, **{k: getattr(flags.FLAGS, k) for k in checkpoint_eval.DEFAULTS}
  )
  dirs = multi_model.model_dirs(args.workdir)
  if dirs:  # a multi-model workdir: every model in one program, on the same starts
    return multi_eval.run(args, dirs)
  return checkpoint_eval.run(args)


def console_main() -> None:
  """The `act-jax-eval` console script (pyproject.toml): the same as `python -m experiments.eval`."""
  cli.run(main, define_flags)


if __name__ == '__main__':
  console_main()
