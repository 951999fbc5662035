"""The training entry point: `train_and_evaluate` runs one model (act_jax.train.train_loop) or N models
in one program (act_jax.multi_model.train_loop, `config.num_models` > 1) under the workdir's lock, and
turns Ctrl-C into a saved checkpoint and a message that says how to resume.

It sits above both loops, so neither imports the other's caller: multi_model builds on act_jax.train
(its step, states and checkpoints), and this module picks between them.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any, Callable

import ml_collections

from act_jax import config_compat, folder_lock, multi_model, validate
from act_jax import train as train_lib


class TrainingInterrupted(KeyboardInterrupt):
  """Ctrl-C ended a training call; the message says which checkpoint a rerun resumes from."""


def _last_saved_step(workdir: str) -> int | None:
  folder = os.path.join(workdir, 'checkpoints', 'latest')
  steps = [int(n) for n in os.listdir(folder) if n.isdigit()] if os.path.isdir(folder) else []
  return max(steps) if steps else None


def _first_interrupt_stops_the_loop():
  """SIGINT handler for a training call: the first Ctrl-C asks the loop to stop after its step (it then
  saves a checkpoint), a second one interrupts at once. experiments.lib.cli runs this handler for SIGTERM
  too (signum then says which signal came). Returns the previous handler (None where handlers cannot be
  set: not the main thread)."""
  if threading.current_thread() is not threading.main_thread():
    return None

  def on_sigint(signum, frame):  # pylint: disable=unused-argument
    if train_lib.STOP_REQUESTED.is_set():
      raise KeyboardInterrupt
    train_lib.STOP_REQUESTED.set()
    what = 'terminated (SIGTERM)' if signum == signal.SIGTERM else 'interrupt'
    again = 'another SIGTERM or Ctrl-C' if signum == signal.SIGTERM else 'Ctrl-C again'
    print(
      f'\n{what}: stopping after this step and saving a checkpoint ({again} to stop at once)',
      file=sys.stderr,
      flush=True,
    )

  return signal.signal(signal.SIGINT, on_sigint)


def train_and_evaluate(
  config: ml_collections.ConfigDict,
  dataset_dir: str,
  workdir: str,
  *,
  model=None,
  loss_fn: Callable | None = None,
  dataset: Any = None,
  render_fn: Callable | None = None,
  progress: bool = True,
  max_steps: int | None = None,
  time_limit_s: float | None = None,
) -> dict:
  """Trains (or resumes) in `workdir`; returns the final metrics summary.

  `max_steps` / `time_limit_s` end this call early (for wall-clock-limited jobs): the latest checkpoint
  is saved where it stops, so rerunning continues. `config.early_stop_patience` > 0 ends training
  for good once that many validations in a row did not improve the best validation loss (the best
  checkpoint is kept). The summary's `complete` says whether training is finished.

  The config and `workdir` are checked before anything loads (ValueError); the call holds `workdir`'s
  lock (act_jax.folder_lock) from its first write, so a second training in the same workdir is refused.
  Ctrl-C stops after the current step, saves the latest checkpoint and raises TrainingInterrupted, whose
  message says how to resume (a second Ctrl-C stops at once; the message then names the last checkpoint).
  """
  config = config_compat.upgrade(config)  # a config file or saved config from before a key existed
  validate.train_config(config)
  validate.output_dir(workdir, '--workdir')
  loop, ckpt_dir = train_lib.train_loop, workdir
  if int(config.num_models) > 1:  # N models in one program, WORKDIR/model_<i>/ each
    loop, ckpt_dir = multi_model.train_loop, multi_model.model_dir(workdir, 0)
  elif os.path.isfile(os.path.join(workdir, 'config.json')):  # not one model in a multi-model workdir
    multi_model.check_run_config(workdir, train_lib.config_to_json(config))
  previous = _first_interrupt_stops_the_loop()
  try:
    with folder_lock.deferred() as take_lock:
      summary = loop(
        config,
        dataset_dir,
        workdir,
        model=model,
        loss_fn=loss_fn,
        dataset=dataset,
        render_fn=render_fn,
        progress=progress,
        max_steps=max_steps,
        time_limit_s=time_limit_s,
        take_lock=take_lock,
      )
  except KeyboardInterrupt:
    step = _last_saved_step(ckpt_dir)
    where = (
      f'the last checkpoint is step {step} in {os.path.join(ckpt_dir, "checkpoints", "latest")}'
      if step is not None
      else 'no checkpoint was saved yet'
    )
    raise TrainingInterrupted(
      f'training interrupted: {where}; rerun the same command (same --workdir) to resume.'
    ) from None
  finally:
    if previous is not None:
      signal.signal(signal.SIGINT, previous)
    interrupted = train_lib.STOP_REQUESTED.is_set()
    train_lib.STOP_REQUESTED.clear()
  if interrupted and not summary['complete']:
    raise TrainingInterrupted(
      f'training interrupted at step {summary["final_step"]}: saved the latest checkpoint in '
      f'{os.path.join(ckpt_dir, "checkpoints", "latest")}; rerun the same command (same --workdir) to resume.'
    )
  return summary
