"""Lease-sized units of a queue plan (experiments.lib.queue_units): checks, the paper plan's units, and the
chain of fresh machines: a unit finished on one machine stays done, an unfinished unit on the next
machine reruns the shared steps whose files did not travel, and `--status` shows units and estimates."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from experiments.lib import queue_lib, queue_units
from experiments.lib.queue_lib import Step

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAKE = os.path.join(ROOT, 'tests', 'queue_fake_step.py')
PAPER = os.path.join(ROOT, 'experiments', 'plans', 'paper.py')

# demos shared by two seed units; each seed's training and evaluation in its unit; a bench row alone
PLAN = textwrap.dedent(
  f'''
  import os, sys
  from experiments.lib.queue_lib import Step

  FAKE = {FAKE!r}
  OPTIONS = dict(train_estimate_s=300.0)


  def fake(root, name, deps=(), units=(), estimate_s=None):
    w = os.path.join(root, 'w', name)
    return Step(name, command=(sys.executable, FAKE, '--name=' + name, '--workdir=' + w, '--units=1',
                               '--unit_s=0.01'), deps=tuple(deps), workdir=w, units=units, estimate_s=estimate_s)


  def get_plan(root, train_estimate_s):
    return [
      fake(root, 'demos', units=('seed0', 'seed1'), estimate_s=100.0),
      fake(root, 'train0', ('demos',), ('seed0',), train_estimate_s),
      fake(root, 'eval0', ('train0',), ('seed0',), 50.0),
      fake(root, 'train1', ('demos',), ('seed1',), train_estimate_s),
      fake(root, 'eval1', ('train1',), ('seed1',), 50.0),
      fake(root, 'bench', units=('bench',)),
    ]
  '''
)


@pytest.fixture
def plan(tmp_path):
  path = tmp_path / 'plan.py'
  path.write_text(PLAN)
  return str(path)


def _queue(plan: str, workdir: str, *args: str) -> subprocess.CompletedProcess:
  return subprocess.run(
    [sys.executable, '-m', 'experiments.queue', f'--plan={plan}', f'--workdir={workdir}', '--quiet', *args],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=120,
  )


def _started(workdir: str) -> list[str]:
  path = os.path.join(workdir, 'w', 'order.txt')
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [line.split()[1] for line in f.read().split('\n') if line.startswith('start ')]


def test_units_estimates_and_checks(plan, tmp_path):
  steps = queue_lib.load_plan(plan, str(tmp_path))
  us = queue_units.units(steps)
  assert [(u.name, u.steps, u.estimate_s) for u in us] == [
    ('seed0', ('demos', 'train0', 'eval0'), 450.0),
    ('seed1', ('demos', 'train1', 'eval1'), 450.0),
    ('bench', ('bench',), None),
  ]
  queue_units.check_units(steps, 1200)
  with pytest.raises(ValueError, match=r"unit 'seed0' is estimated at 7.5 min, over the 5 min"):
    queue_units.check_units(steps, 300)
  # a unit that needs a step of another unit could not run on a fresh machine
  leaky = [
    *steps[:2],
    Step('eval0', 'experiments.eval', deps=('train0', 'bench'), units=('seed0',)),
    steps[5],
  ]
  with pytest.raises(
    ValueError, match=r"unit 'seed0': step 'eval0' depends on \['bench'\], outside the unit"
  ):
    queue_units.check_units(leaky)


def test_reconcile_reruns_only_what_an_unfinished_unit_needs(plan, tmp_path):
  steps = queue_lib.load_plan(plan, str(tmp_path))
  done = {n: {'state': 'done'} for n in ('demos', 'train0', 'eval0')}
  state = {'steps': {**done, 'train1': {'state': 'pending'}}}
  # on the machine that made them the files are there: nothing changes
  assert queue_units.reconcile(steps, state, exists=lambda s: True) == []
  # a fresh machine: the shared demos run again (unit seed1 needs them), seed0's finished steps stay done
  assert queue_units.reconcile(steps, state, exists=lambda s: False) == ['demos']
  assert [state['steps'][n]['state'] for n in ('demos', 'train0', 'eval0')] == ['pending', 'done', 'done']
  # every unit finished: nothing runs again, whatever is missing
  state = {'steps': {s.name: {'state': 'done'} for s in steps}}
  assert queue_units.reconcile(steps, state, exists=lambda s: False) == []


def test_units_across_fresh_machines(plan, tmp_path):
  """Machine A runs unit seed0; machine B starts from A's copied-back state and runs seed1 (the demos
  again, not seed0's steps); machine C, from B's state, has nothing left of either unit to run."""
  a, b, c = (str(tmp_path / m) for m in 'abc')
  r = _queue(plan, a, '--unit=seed0')
  assert r.returncode == 0, r.stderr[-2000:]
  assert _started(a) == ['demos', 'train0', 'eval0']
  r = _queue(plan, b, '--unit=seed1', f'--restore_state={a}/results/queue.json')
  assert r.returncode == 0, r.stderr[-2000:]
  assert f'started {b} from the state in {a}/results/queue.json' in r.stdout
  assert _started(b) == ['demos', 'train1', 'eval1']
  with open(os.path.join(b, 'queue.json')) as f:
    state = json.load(f)
  assert all(state['steps'][n]['state'] == 'done' for n in ('demos', 'train0', 'eval0', 'train1', 'eval1'))
  r = _queue(plan, c, '--unit=seed0,seed1', f'--restore_state={b}/results/queue.json')
  assert r.returncode == 0, r.stderr[-2000:]
  assert _started(c) == []
  # --status: one row per unit with its state, estimate, whether it fits and the time its steps took
  r = _queue(plan, b, '--status')
  assert r.returncode == 0, r.stderr[-2000:]
  rows = {line.split('|')[1].strip(): [x.strip() for x in line.split('|')[2:-1]] for line in r.stdout.splitlines()
          if line.startswith('| seed') or line.startswith('| bench |')}  # fmt: skip
  assert rows['seed0'][:3] == ['done', '7.5 min', 'yes'] and rows['seed0'][3] != '-'
  assert rows['seed1'][:3] == ['done', '7.5 min', 'yes']
  assert rows['bench'][:4] == ['pending', '-', '-', '-']
  # a restored state never overwrites a queue folder's own
  assert not queue_units.restore_state(b, os.path.join(a, 'results', 'queue.json'))


def test_bad_unit_flags_are_one_line_errors(plan, tmp_path):
  r = _queue(plan, str(tmp_path / 'q'), '--unit=seed7')
  assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith(
    'error: --unit names unknown unit'
  )
  assert "'seed0'" in r.stderr
  junk = tmp_path / 'junk.json'
  junk.write_text('[1, 2]')
  r = _queue(plan, str(tmp_path / 'q2'), f'--restore_state={junk}')
  assert r.returncode == 2 and 'is not a queue state' in r.stderr
  assert not os.path.exists(tmp_path / 'q2' / 'queue.json')
  r = _queue(plan, str(tmp_path / 'q3'), '--plan_set=train_estimate_s=2000')
  assert r.returncode == 2 and "unit 'seed0' is estimated at 35.8 min" in r.stderr


def test_paper_plan_units_fit_and_hold_their_chains(tmp_path):
  steps = queue_lib.load_plan(PAPER, str(tmp_path))
  queue_units.check_units(steps)  # every unit self-contained and within 20 minutes
  us = {u.name: u for u in queue_units.units(steps)}
  assert list(us)[:7] == [
    'gpu_rows',
    *(f'{t}_seed{s}' for t in ('transfer_cube', 'insertion') for s in range(3)),
  ]
  u = us['insertion_seed2']
  assert u.steps == (
    'collect_insertion',
    'pretrain_insertion',
    'train_insertion_seed2_10000',
    'eval_insertion_seed2_10000_temporal_agg',
    'eval_insertion_seed2_10000_open_loop',
  )
  # estimates from the measured speeds (collect 164 s, pretraining 176.5 s, 10,000 steps 318.2 s, both
  # evaluations 286.9 s: insertion on one H100)
  assert u.estimate_s == pytest.approx(164 + 176.5 + 318.2 + 286.9)
  assert us['insertion_seed2_20000'].estimate_s == pytest.approx(164 + 176.5 + 318.2 + 10_000 / 64 + 286.9)
  assert all(u.estimate_s <= 1200 for n, u in us.items() if n != 'gpu_rows' and not n.startswith('bench'))
  # the dry run has no GPU estimates; a multi-model program is one unit per task
  dry = queue_lib.load_plan(PAPER, str(tmp_path), {'dry_run': True})
  assert all(u.estimate_s is None for u in queue_units.units(dry))
  multi = queue_lib.load_plan(PAPER, str(tmp_path), {'seed_programs': 'multi'})
  assert [u.name for u in queue_units.units(multi)][1:3] == ['transfer_cube_seeds', 'insertion_seeds']
