"""Run a plan of experiments (collect, pretrain, train, eval, ablate, bench) in time-limited calls.

  python -m experiments.queue --plan=experiments/plans/paper.py [--workdir=runs/queue/paper]
      [--time_limit_s=3300] [--results=WORKDIR/results] [--plan_set=KEY=VALUE ...]
  python -m experiments.queue --plan=... --status        # done / running / paused / pending, with times
  python -m experiments.queue --plan=... --list          # the steps' command lines, nothing run
  python -m experiments.queue --plan=... --unit=NAME [--restore_state=RESULTS/queue.json]
      # one machine-sized unit on a fresh machine, from the state an earlier machine's results hold
  python -m experiments.queue --plan=experiments/plans/paper.py --plan_set=dry_run=True \\
      --workdir=/tmp/paper_dry --time_limit_s=600         # the paper's plan at the tiny config, on a CPU

A plan file is a Python module whose get_plan(root, **options) returns the steps
(experiments.lib.queue_lib.Step: a command module and its flags, dependencies, workdir, result globs);
--plan_set overrides the options it declares in OPTIONS (values are Python literals). Each call runs
the next pending steps as subprocesses, in dependency order, until the plan is done or --time_limit_s
comes near: a step that takes a time limit (training, reproduce, ablate) gets what is left less
--kill_margin_s, and any step still running when the budget is spent is interrupted (SIGINT, then
SIGKILL after --grace_s): training saves a checkpoint and resumes in the next call; an evaluation is
redone whole. Exit status: 0 the plan is done, 3 work remains (call again), 1 a step failed and
nothing else can run (--status shows its log tail; --retry_failed runs it again), 2 bad input.

WORKDIR/queue.json keeps every step's state (written atomically, one queue call per WORKDIR at a time);
WORKDIR/logs/<step>.log its output. RESULTS/<step>/ receives the step's small files (JSON, markdown,
PNG, CSV, metrics; no checkpoints) after every step, with RESULTS/queue.json and status.md: copy that
one folder back after each call.

A plan may group its steps into machine-sized units (experiments.lib.queue_units: the steps that must share
one machine, each with a time estimate); --status then lists the units, their estimates and what is
done, and a call on a fresh machine given --restore_state runs again whatever an unfinished unit needs.
"""

from __future__ import annotations

import os
import signal

from absl import flags

from experiments.lib import cli, queue_lib, queue_units


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('plan', None, 'plan file (experiments/plans/*.py)', required=True)
  flags.DEFINE_string('workdir', None, 'queue folder: state, logs, steps (default: runs/queue/<plan name>)')
  flags.DEFINE_string('results', None, 'folder of the small result files (default: WORKDIR/results)')
  flags.DEFINE_multi_string('plan_set', [], 'KEY=VALUE: a plan option (repeatable; see the plan OPTIONS)')
  flags.DEFINE_float('time_limit_s', None, 'stop this call cleanly before this many seconds (default: none)')
  flags.DEFINE_float('kill_margin_s', 90.0, "a step's own time limit is what is left less this")
  flags.DEFINE_float('grace_s', 20.0, 'seconds between the SIGINT and the SIGKILL of a step at the limit')
  flags.DEFINE_float('reserve_s', 10.0, "seconds kept for the queue's own bookkeeping at the end of a call")
  flags.DEFINE_float('progress_every_s', 60.0, 'a progress line this often while a step runs')
  flags.DEFINE_bool('status', False, 'print the state of every step and exit')
  flags.DEFINE_bool('list', False, 'print every step with its command line and exit')
  flags.DEFINE_bool('retry_failed', False, 'run failed steps again')
  flags.DEFINE_list('only', [], 'run only these steps (their dependencies must be done)')
  flags.DEFINE_list(
    'unit', [], "run only these machine-sized units' steps (see --status; experiments.lib.queue_units)"
  )
  flags.DEFINE_string(
    'restore_state',
    None,
    'a fresh queue folder starts from this state (RESULTS/queue.json copied back from an earlier machine): '
    "finished units stay done, an unfinished unit's steps run again here",
  )
  flags.DEFINE_float('max_unit_s', queue_units.DEFAULT_LIMIT_S, "the longest a unit's estimate may be")
  flags.DEFINE_list('reset', [], 'mark these steps pending (their files stay; the commands resume or skip)')
  flags.DEFINE_bool('quiet', False, "do not echo the steps' output (it is still in WORKDIR/logs)")


def _on_sigterm(signum, frame):  # pylint: disable=unused-argument
  """A preempted job gets SIGTERM: stop the running step as at the limit (cli: exit 130)."""
  raise KeyboardInterrupt('terminated (SIGTERM): the running step was stopped; rerun to continue')


def main(argv) -> int:
  cli.no_positional(argv)
  f = flags.FLAGS
  name = os.path.splitext(os.path.basename(f.plan))[0]
  workdir = f.workdir or os.path.join('runs', 'queue', name)
  results = f.results or os.path.join(workdir, 'results')
  steps = queue_lib.load_plan(f.plan, workdir, queue_lib.parse_options(f.plan_set))
  queue_lib.check_plan(steps, workdir)
  queue_units.check_units(steps, f.max_unit_s)
  only = list(f.only)
  if f.unit:
    known = {u.name: u for u in queue_units.units(steps)}
    unknown = sorted(set(f.unit) - set(known))
    if unknown:
      raise ValueError(f'--unit names unknown unit(s) {unknown}; the plan has {sorted(known)}.')
    only += [n for u in f.unit for n in known[u].steps]
  if f.time_limit_s is not None and f.time_limit_s <= 0:
    raise ValueError(f'--time_limit_s must be > 0, got {f.time_limit_s}.')
  if f.list:
    print(queue_lib.plan_listing(steps))
    return 0
  if f.status:
    print(queue_lib.status_text(steps, workdir, results))
    return 0
  if f.restore_state and queue_units.restore_state(workdir, f.restore_state):
    print(f'[queue] started {workdir} from the state in {f.restore_state}', flush=True)
  if f.reset:
    queue_lib.reset_steps(steps, workdir, f.reset)
  signal.signal(signal.SIGTERM, _on_sigterm)
  settings = queue_lib.Settings(
    time_limit_s=f.time_limit_s,
    kill_margin_s=f.kill_margin_s,
    grace_s=f.grace_s,
    reserve_s=f.reserve_s,
    progress_every_s=f.progress_every_s,
    echo=not f.quiet,
    retry_failed=f.retry_failed,
    only=tuple(only),
  )
  return queue_lib.run_queue(steps, workdir, results, settings)


if __name__ == '__main__':
  cli.run(main, define_flags)
