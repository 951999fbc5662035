"""Builders of queue steps (experiments.lib.queue_lib.Step) for the act-jax commands, shared by the plans.

Each builder returns one step running `python -m experiments.<command>` with the flags that make it
resumable or redoable by the queue: training takes the call's time limit and counts as done only once
its summary says so; an evaluation writes into its own folder and is redone whole when stopped.
"""

from __future__ import annotations

import os
from typing import Sequence

from experiments.lib.queue_lib import Step

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'configs')
EVAL_MODES = ('temporal_agg', 'open_loop')


def config_file(name: str) -> str:
  """experiments/configs/NAME.py (a preset name) or NAME itself (a path)."""
  return os.path.join(CONFIG_DIR, f'{name}.py') if os.sep not in name and not name.endswith('.py') else name


def collect(name: str, task: str, out: str, episodes: int, envs: int, deps: Sequence[str] = ()) -> Step:
  """Scripted demos into OUT; resumable (finished batches are kept under OUT/_progress)."""
  args = (f'--task={task}', f'--num_episodes={episodes}', f'--num_envs={envs}', f'--out={out}')
  return Step(name, 'experiments.collect', args, deps=tuple(deps), workdir=out, resumable=True, min_s=60)


def pretrain(name: str, dataset: str, out_file: str, config: str, steps: int, deps: Sequence[str],
             extra: Sequence[str] = ()) -> Step:  # fmt: skip
  """Sim-supervised backbone pretraining into OUT_FILE (kept when it exists); redone whole when stopped."""
  args = (f'--dataset={dataset}', f'--out={out_file}', f'--config={config_file(config)}',
          f'--pretrain.steps={steps}', *extra)  # fmt: skip
  stem = os.path.splitext(os.path.basename(out_file))[0]
  return Step(
    name,
    'experiments.pretrain_backbone',
    args,
    deps=tuple(deps),
    workdir=os.path.dirname(out_file),
    results=(f'{stem}*.json', f'{stem}*.png'),
    min_s=60,
  )


def train(name: str, dataset: str, workdir: str, config: str, num_steps: int, deps: Sequence[str],
          overrides: Sequence[str] = (), max_steps: int | None = None) -> Step:  # fmt: skip
  """ACT training to NUM_STEPS in WORKDIR (a later step may continue the same workdir to more steps);
  gets the call's time limit, resumes from the latest checkpoint, done once summary.json says complete
  at NUM_STEPS (experiments.train exits 0 when it paused)."""
  args = [f'--dataset={dataset}', f'--workdir={workdir}', f'--config={config_file(config)}']
  args += [f'--config.num_steps={num_steps}', '--noprogress', *overrides]
  if max_steps:
    args.append(f'--max_steps={max_steps}')
  return Step(
    name,
    'experiments.train',
    tuple(args),
    deps=tuple(deps),
    workdir=workdir,
    time_limit_flag='--time_limit_s',
    resumable=True,
    min_s=60,
    done_when={os.path.join(workdir, 'summary.json'): {'complete': True, 'final_step': num_steps}},
  )


def evaluate(name: str, train_dir: str, out: str, mode: str, num_envs: int, deps: Sequence[str],
             step: int | None = None, extra: Sequence[str] = ()) -> Step:  # fmt: skip
  """NUM_ENVS vmapped rollouts of the checkpoint at STEP (the latest kind; None: the best-validation one)
  in MODE (temporal_agg or open_loop) into OUT; redone whole when stopped at the limit."""
  if mode not in EVAL_MODES:
    raise ValueError(f'unknown evaluation mode {mode!r}; choose from {EVAL_MODES}.')
  which = ('--which=best',) if step is None else ('--which=latest', f'--step={step}')
  args = (f'--workdir={train_dir}', *which, f'--num_envs={num_envs}', f'--out={out}',
          '--temporal_agg' if mode == 'temporal_agg' else '--notemporal_agg', *extra)  # fmt: skip
  return Step(name, 'experiments.eval', args, deps=tuple(deps), workdir=out, min_s=30)


def pipeline(
  name: str, command: str, workdir: str, config: str, args: Sequence[str], deps: Sequence[str]
) -> Step:
  """experiments.reproduce or experiments.ablate (COMMAND) in WORKDIR: paused at the time limit with
  exit 3, rerun to continue."""
  full = (
    f'--pipeline.workdir={workdir}',
    f'--config={config_file(config)}',
    '--pipeline.progress=False',
    *args,
  )
  return Step(
    name,
    f'experiments.{command}',
    full,
    deps=tuple(deps),
    workdir=workdir,
    time_limit_flag='--pipeline.time_limit_s',
    resumable=True,
    min_s=120,
  )


def bench(
  name: str, out: str, rows: Sequence[str], extra: Sequence[str] = (), deps: Sequence[str] = ()
) -> Step:
  """`python -m experiments.bench all --rows=ROWS --out=OUT`; redone whole when stopped."""
  args = (f'--out={out}', f'--rows={",".join(rows)}', *extra)
  return Step(name, 'experiments.bench', ('all', *args), deps=tuple(deps), workdir=out, min_s=60)


def bench_gpu(
  name: str, out: str, budget_s: float, extra: Sequence[str] = (), deps: Sequence[str] = ()
) -> Step:
  """`python -m experiments.bench gpu --out=OUT --budget_s=BUDGET_S` (the GPU-efficiency rows within one
  time-limited call); redone whole when stopped."""
  args = ('gpu', f'--out={out}', f'--budget_s={budget_s:g}', *extra)
  return Step(name, 'experiments.bench', args, deps=tuple(deps), workdir=out, min_s=budget_s + 30)
