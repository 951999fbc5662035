"""Collect verified scripted demonstrations in parallel on MJX and write them as a TFDS dataset.

  python -m experiments.collect [--task=transfer_cube] [--num_episodes=50] [--num_envs=64]
      [--out=data/<task>] [--cameras=top --image_size=480x640] [--seed=0] [--overwrite]
      [--demo_style=scripted|human]

Simulates batches of scripted demos (EE-space script, then the joint-space replay that is kept when it
passes the strict success check) until `--num_episodes` verified demos exist, then writes the first
`--num_episodes` of them in episode order. A batch has as many envs as the missing demos need (with a
margin for failures), at most `--num_envs` (and 8 on a CPU). Each finished batch is saved under
OUT/_progress, so an interrupted run (Ctrl-C, kill) resumes when the same command runs again. The
dataset appears in OUT only when complete; OUT/.act_jax_dataset.json, written last, marks it.

--demo_style=human plays the script in a random human-like style per episode (phase timing, pauses,
smooth path wobble, approach side, grasp height; envs_mjx/demo_style.py), still verified by the strict
check; the manifest's settings and the summary record the style.

--overwrite replaces a complete dataset of this command: the new one is collected beside it in
OUT.act_jax-new (resumable like any collection) and swapped in when complete, so OUT holds the old,
readable dataset until then. A folder holding anything else is refused, with or without --overwrite.
The command holds OUT's lock (OUT/.act_jax.lock) while it runs: a second collect there is refused
(envs_mjx/collection.py).
"""

from __future__ import annotations

import os

from absl import flags

from envs_mjx import collection
from envs_mjx import constants as c
from experiments.lib import cli, compile_cache


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string("task", "transfer_cube", f"one of {', '.join(c.TASKS)}")
  flags.DEFINE_integer(
    "num_envs", 64, "most demos simulated at once (batch size of the jitted program; at most 8 on a CPU)"
  )
  flags.DEFINE_integer("num_episodes", 50, "verified demos to keep (the paper uses 50)")
  flags.DEFINE_string("out", None, "output folder (default: data/<task>)")
  flags.DEFINE_integer("seed", 0, "run seed: episode i uses fold_in(PRNGKey(seed), i)")
  flags.DEFINE_float(
    "noise", 0.0, "uniform noise (m) on scripted waypoint positions; the original offers 0.01"
  )
  flags.DEFINE_string(
    "cameras", "", "comma-separated cameras to render and store (default: none, state only)"
  )
  flags.DEFINE_string("image_size", "480x640", "HxW of stored images when --cameras is given")
  flags.DEFINE_bool(
    "overwrite",
    False,
    "replace a complete dataset of this command in --out (swapped in when the new one is done)",
  )
  flags.DEFINE_integer(
    "max_batches", 0, "give up after this many batches' worth of demos (0: twice --num_episodes)"
  )
  flags.DEFINE_string(
    "demo_style",
    "scripted",
    "scripted: the script as it is; human: a random style per episode (envs_mjx/demo_style.py)",
  )
  compile_cache.define_flag()


def main(argv: list[str]) -> None:
  cli.no_positional(argv)
  FLAGS = flags.FLAGS
  cameras = c.check_cameras(FLAGS.cameras) if FLAGS.cameras else ()
  image_size = c.parse_image_size(FLAGS.image_size)
  compile_cache.enable(FLAGS.compilation_cache)
  try:
    collection.run(
      FLAGS.task,
      FLAGS.num_envs,
      FLAGS.num_episodes,
      FLAGS.out or os.path.join("data", FLAGS.task),
      seed=FLAGS.seed,
      noise=FLAGS.noise,
      cameras=cameras,
      image_size=image_size,
      overwrite=FLAGS.overwrite,
      max_batches=FLAGS.max_batches,
      demo_style=FLAGS.demo_style,
      log=lambda m: print(m, flush=True),
    )
  except RuntimeError as e:  # the scripted policy failing: one line, as bad input
    raise ValueError(str(e)) from e


def console_main() -> None:
  """The `act-jax-collect` console script (pyproject.toml): the same as `python -m experiments.collect`."""
  cli.run(main, define_flags)


if __name__ == "__main__":
  console_main()
