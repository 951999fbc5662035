"""Machine-sized units of a queue plan: groups of steps that must run on one machine, each with a time estimate.

A machine lent for a limited time (a rented GPU, a preemptible job) keeps nothing when it goes back but
the small result files copied off it. A chain of steps that hands a checkpoint or a dataset on (collect
-> pretrain -> train -> evaluate) is therefore one *unit*: it must finish on the machine it started on,
and a machine lost mid-unit loses only that unit. A plan names each step's units (`Step.units`, a step
such as a task's demo collection may serve several) and its estimated seconds (`Step.estimate_s`, from
measured speeds; the plan file says which).

  units(steps)                       the units in plan order, with their steps and estimates
  check_units(steps, limit_s)        every unit self-contained (its steps' dependencies in the unit) and
                                     estimated within LIMIT_S
  reconcile(steps, state, exists)    at the start of a call: a done step whose files are gone (a fresh
                                     machine) runs again unless every unit it serves is complete
  restore_state(plandir, path)       a fresh machine's queue folder starts from the state copied back
                                     with the results (RESULTS/queue.json) of earlier machines
  units_table(steps, state)          what `queue --status` prints under the steps

This module needs neither JAX nor the accelerator.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

from act_jax.atomic_io import write_json_atomic

if TYPE_CHECKING:  # queue_lib imports this module; the Step type is only named here
  from experiments.lib import queue_lib

STATE_FILE = 'queue.json'  # the queue's state in its folder (queue_lib reads the name from here)
DEFAULT_LIMIT_S = 1200.0  # a unit must fit in 20 minutes of one machine


@dataclasses.dataclass(frozen=True)
class Unit:
  name: str
  steps: tuple[str, ...]
  estimate_s: float | None  # None when a step of it has no estimate


def units(steps: Sequence[queue_lib.Step]) -> list[Unit]:
  """The plan's units in the order of the first step that serves the unit alone (a step shared by
  several, such as a task's demo collection, does not order them); a unit's steps in plan order."""
  first: dict[str, int] = {}
  own: dict[str, int] = {}
  members: dict[str, list[queue_lib.Step]] = {}
  for i, s in enumerate(steps):
    for u in s.units:
      first.setdefault(u, i)
      if len(s.units) == 1:
        own.setdefault(u, i)
      members.setdefault(u, []).append(s)
  out = []
  for u in sorted(members, key=lambda u: (own.get(u, first[u]), first[u])):
    ss = members[u]
    est = None if any(s.estimate_s is None for s in ss) else float(sum(s.estimate_s for s in ss))
    out.append(Unit(u, tuple(s.name for s in ss), est))
  return out


def check_units(steps: Sequence[queue_lib.Step], limit_s: float = DEFAULT_LIMIT_S) -> None:
  """Raises ValueError when a unit depends on a step outside it (nothing survives the machine, so it
  could not run on a fresh one) or is estimated above LIMIT_S."""
  by_name = {s.name: s for s in steps}
  for u in units(steps):
    inside = set(u.steps)
    for name in u.steps:
      outside = [d for d in by_name[name].deps if d not in inside]
      if outside:
        raise ValueError(
          f'unit {u.name!r}: step {name!r} depends on {outside}, outside the unit; a unit must hold every '
          'step its checkpoints and data come from (give those steps the unit too).'
        )
    if u.estimate_s is not None and u.estimate_s > limit_s:
      raise ValueError(
        f'unit {u.name!r} is estimated at {u.estimate_s / 60:.1f} min, over the {limit_s / 60:.0f} min a unit may '
        'take: split it (a seed per unit, or fewer steps).'
      )


def complete(u: Unit, state: Mapping) -> bool:
  entries = state.get('steps', {})
  return all(entries.get(n, {}).get('state') == 'done' for n in u.steps)


def step_files_exist(step: queue_lib.Step) -> bool:
  """Whether a done step's output is on this machine (its workdir exists and is not empty)."""
  return step.workdir is None or (os.path.isdir(step.workdir) and bool(os.listdir(step.workdir)))


def reconcile(
  steps: Sequence[queue_lib.Step], state: dict, exists: Callable[..., bool] = step_files_exist
) -> list[str]:
  """Marks pending again every done step whose files are gone unless every unit it serves is complete
  (its results are kept; nothing needs it again). Returns the names marked."""
  done_units = {u.name for u in units(steps) if complete(u, state)}
  marked = []
  for s in steps:
    entry = state.get('steps', {}).get(s.name)
    if not entry or entry.get('state') != 'done' or not s.units or set(s.units) <= done_units:
      continue
    if not exists(s):
      entry['state'] = 'pending'
      entry.setdefault('history', []).append(
        {'outcome': 'pending again: its files are not on this machine and a unit it serves is unfinished'}
      )
      marked.append(s.name)
  return marked


def restore_state(plandir: str, path: str) -> bool:
  """Starts PLANDIR's queue state from PATH (a RESULTS/queue.json copied back from an earlier machine)
  when PLANDIR has none yet. Returns whether it did; refuses a file that is not a queue state."""
  target = os.path.join(plandir, STATE_FILE)
  if os.path.exists(target):
    return False
  try:
    with open(path) as f:
      state = json.load(f)
  except (OSError, ValueError) as e:
    raise ValueError(f'--restore_state={path}: cannot read a queue state there ({e}).') from e
  if not isinstance(state, dict) or not isinstance(state.get('steps'), dict):
    raise ValueError(f'--restore_state={path} is not a queue state (RESULTS/queue.json of a queue call).')
  for entry in state['steps'].values():  # a call that was running on the old machine is over
    if entry.get('state') == 'running':
      entry['state'] = 'pending'
  os.makedirs(plandir, exist_ok=True)
  write_json_atomic(target, state)
  return True


def units_table(steps: Sequence[queue_lib.Step], state: Mapping, limit_s: float = DEFAULT_LIMIT_S) -> str:
  """One line per unit: its state (done, started, pending), the estimate against LIMIT_S, the seconds
  its steps have run (on every machine, as the state records them), its steps."""
  entries = state.get('steps', {})
  lines = [
    '| unit | state | estimate | fits | took | steps |',
    '|---|---|---|---|---|---|',
  ]
  for u in units(steps):
    states = [entries.get(n, {}).get('state', 'pending') for n in u.steps]
    if all(s == 'done' for s in states):
      st = 'done'
    elif any(s != 'pending' for s in states):
      st = f'started ({sum(s == "done" for s in states)} of {len(states)} done)'
    else:
      st = 'pending'
    est = '-' if u.estimate_s is None else f'{u.estimate_s / 60:.1f} min'
    fits = '-' if u.estimate_s is None else ('yes' if u.estimate_s <= limit_s else 'no')
    took = sum(entries.get(n, {}).get('seconds', 0.0) for n in u.steps)
    took_s = f'{took / 60:.1f} min' if took else '-'
    lines.append(f'| {u.name} | {st} | {est} | {fits} | {took_s} | {", ".join(u.steps)} |')
  return '\n'.join(lines)
