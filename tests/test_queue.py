"""The experiment queue (experiments/lib/queue_lib.py, python -m experiments.queue) on cheap fake steps
(tests/queue_fake_step.py: units of sleep with saved progress), and the real tiny plan in the
integration tier."""

from __future__ import annotations

import importlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from absl import flags

from experiments.lib import cli, queue_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAKE = os.path.join(ROOT, 'tests', 'queue_fake_step.py')

PLAN = textwrap.dedent(
  f'''
  import os, sys
  from experiments.lib.queue_lib import Step

  FAKE = {FAKE!r}
  OPTIONS = dict(units=6, unit_s=0.25, fail=False, check_units=8, eval_s=0.5)


  def fake(root, name, deps=(), extra=(), **kw):
    w = os.path.join(root, 'w', name)
    return Step(name, command=(sys.executable, FAKE, '--name=' + name, '--workdir=' + w, *extra),
                deps=tuple(deps), workdir=w, **kw)


  def get_plan(root, units, unit_s, fail, check_units, eval_s):
    steps = [
      fake(root, 'train', extra=('--units=%d' % units, '--unit_s=%g' % unit_s),
           time_limit_flag='--time_limit_s', resumable=True),
      fake(root, 'eval', deps=('train',), extra=('--units=2', '--unit_s=%g' % (eval_s / 2), '--no_resume')),
      fake(root, 'bench', extra=('--units=1', '--unit_s=0.01')),
    ]
    if fail:
      steps += [
        fake(root, 'broken', extra=('--fail',)),
        fake(root, 'after_broken', deps=('broken',), extra=('--units=1', '--unit_s=0.01')),
      ]
    if check_units:
      w = os.path.join(root, 'w', 'train')
      steps.append(fake(root, 'check', deps=('train',), extra=('--units=1', '--unit_s=0.01'),
                        done_when={{os.path.join(w, 'progress.json'): {{'done': check_units}}}}))
    return steps
  '''
)
FAST = dict(kill_margin_s=0.5, grace_s=0.2, reserve_s=0.1, progress_every_s=0.5)


@pytest.fixture
def plan(tmp_path):
  path = tmp_path / 'plan.py'
  path.write_text(PLAN)
  return str(path)


def _queue(plan: str, workdir: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
  return subprocess.run(
    [sys.executable, '-m', 'experiments.queue', f'--plan={plan}', f'--workdir={workdir}', *args],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=timeout,
  )


def _fast_flags() -> list[str]:
  return [f'--{k}={v}' for k, v in FAST.items()]


def _order(workdir: str) -> list[str]:
  with open(os.path.join(workdir, 'w', 'order.txt')) as f:
    return f.read().split('\n')[:-1]


# Sub-second budgets: a loaded box (a Python start of about a second, a late SIGINT) misses them, so
# this runs in the integration tier, on a box whose load one controls.
@pytest.mark.integration
def test_plan_needs_several_time_limited_calls_then_exits_0(plan, tmp_path):
  """With a 1.3 s budget the 1.5 s training takes several calls (exit 3, resumed from its progress) and the
  0.5 s evaluation, which must run whole, waits for a call with time for it; then exit 0."""
  wd = str(tmp_path / 'q')
  steps = queue_lib.load_plan(plan, wd, {'check_units': 0})
  codes = []
  for _ in range(8):
    settings = queue_lib.Settings(time_limit_s=1.3, echo=False, **FAST)
    codes.append(queue_lib.run_queue(steps, wd, os.path.join(wd, 'results'), settings, log=lambda m: None))
    if codes[-1] == 0:
      break
  assert len(codes) >= 3 and codes[-1] == 0 and set(codes[:-1]) == {3}, codes
  state = json.load(open(os.path.join(wd, 'queue.json')))
  train = state['steps']['train']
  assert train['state'] == 'done' and train['calls'] >= 2
  assert [h['outcome'] for h in train['history']][0].startswith('paused (exit 3)')
  assert json.load(open(os.path.join(wd, 'w', 'train', 'result.json')))['units'] == 6
  assert state['steps']['eval']['calls'] == 1  # never started without the time to finish
  assert len(state['calls']) == len(codes) and [c['exit'] for c in state['calls']] == codes
  # dependency order: eval starts only after train ended
  order = _order(wd)
  assert order.index('start eval') > order.index('end train')
  # a further call has nothing to do and says so
  settings = queue_lib.Settings(time_limit_s=1.3, echo=False, **FAST)
  assert queue_lib.run_queue(steps, wd, os.path.join(wd, 'results'), settings, log=lambda m: None) == 0


def test_command_exit_codes_status_and_results(plan, tmp_path):
  wd = str(tmp_path / 'q')
  r = _queue(plan, wd, '--time_limit_s=1.2', '--plan_set=check_units=0', *_fast_flags())
  assert r.returncode == 3, r.stderr
  assert 'train: call 1' in r.stdout and 'budget left' in r.stdout
  r = _queue(plan, wd, '--status', '--plan_set=check_units=0')
  assert r.returncode == 0, r.stderr
  rows = {line.split('|')[1].strip(): line for line in r.stdout.splitlines() if line.startswith('| ')}
  assert '| paused | 1 |' in rows['train'] and '| pending | 0 |' in rows['eval']
  assert '| pending | 0 |' in rows['bench'] and 'no call running' in r.stdout  # no time was left for it
  assert os.path.join(wd, 'results', 'train') in rows['train']
  for _ in range(6):
    r = _queue(plan, wd, '--time_limit_s=2.5', '--plan_set=check_units=0', *_fast_flags())
    if r.returncode != 3:
      break
  assert r.returncode == 0, r.stdout + r.stderr
  # the results folder holds the small files only: no checkpoints, no arrays
  res = os.path.join(wd, 'results')
  found = sorted(os.path.relpath(os.path.join(d, f), res) for d, _, fs in os.walk(res) for f in fs)
  assert {'train/result.json', 'train/metrics.jsonl', 'train/plot.png', 'train/log_tail.txt'} <= set(found)
  assert {'queue.json', 'status.md', 'eval/result.json'} <= set(found)
  assert not [f for f in found if 'checkpoints' in f or f.endswith(('.npz', '.bin'))], found
  assert os.path.exists(os.path.join(wd, 'w', 'train', 'checkpoints', 'state.bin'))
  assert 'unit 6 of 6' in open(os.path.join(res, 'train', 'log_tail.txt')).read()
  status = open(os.path.join(res, 'status.md')).read()
  assert '| train | done |' in status and '| eval | done | 1 |' in status
  # bad input: one error line, exit 2
  r = _queue(plan, wd, '--plan_set=nope=1')
  assert r.returncode == 2 and r.stderr.startswith('error:') and 'nope' in r.stderr


def test_failed_step_blocks_its_dependents_only(plan, tmp_path):
  wd = str(tmp_path / 'q')
  steps = queue_lib.load_plan(plan, wd, {'fail': True, 'check_units': 0, 'units': 1})
  res = os.path.join(wd, 'results')
  code = queue_lib.run_queue(steps, wd, res, queue_lib.Settings(echo=False, **FAST), log=lambda m: None)
  assert code == queue_lib.EXIT_FAILED
  state = json.load(open(os.path.join(wd, 'queue.json')))['steps']
  assert state['broken']['state'] == 'failed' and 'a fake failure' in state['broken']['error']
  assert state['after_broken']['state'] == 'pending' and state['after_broken']['calls'] == 0
  assert all(state[n]['state'] == 'done' for n in ('train', 'eval', 'bench'))
  assert 'a fake failure' in open(os.path.join(res, 'broken', 'log_tail.txt')).read()
  rows = queue_lib.status_rows(steps, json.load(open(os.path.join(wd, 'queue.json'))), res)
  assert {r['step']: r['state'] for r in rows}['after_broken'] == 'blocked'
  # without --retry_failed a rerun does not run it again; with it, it fails again
  assert queue_lib.run_queue(steps, wd, res, queue_lib.Settings(echo=False), log=lambda m: None) == 1
  assert json.load(open(os.path.join(wd, 'queue.json')))['steps']['broken']['calls'] == 1
  settings = queue_lib.Settings(echo=False, retry_failed=True)
  assert queue_lib.run_queue(steps, wd, res, settings, log=lambda m: None) == 1
  assert json.load(open(os.path.join(wd, 'queue.json')))['steps']['broken']['calls'] == 2


# Sub-second budgets: a loaded box (a Python start of about a second, a late SIGINT) misses them, so
# this runs in the integration tier, on a box whose load one controls.
@pytest.mark.integration
def test_step_stopped_at_the_limit(plan, tmp_path):
  """A step still running when the budget is spent is interrupted: a resumable one is paused with its
  progress; one that must run whole is redone, only in a call with more time than it ran, and fails
  when no call of this time limit can give it that."""
  wd = str(tmp_path / 'q')
  res = os.path.join(wd, 'results')

  def fake(name, units, **kw):  # no time limit flag: it runs until the queue interrupts it
    w = f'{wd}/w/{name}'
    argv = (sys.executable, FAKE, f'--name={name}', f'--workdir={w}', f'--units={units}', '--unit_s=0.1')
    return queue_lib.Step(name, command=argv, workdir=w, **kw)

  steps = [fake('train', 40, resumable=True), fake('eval', 12)]
  settings = queue_lib.Settings(time_limit_s=1.5, echo=False, **{**FAST, 'grace_s': 0.5})
  t0 = time.time()
  assert queue_lib.run_queue(steps, wd, res, settings, log=lambda m: None) == 3
  assert time.time() - t0 < 3.0
  train = json.load(open(os.path.join(wd, 'queue.json')))['steps']['train']
  assert (
    train['state'] == 'paused' and 'stopped at the time limit (exit 130)' in train['history'][-1]['outcome']
  )
  assert 0 < json.load(open(os.path.join(wd, 'w', 'train', 'progress.json')))['done'] < 40
  steps = steps[1:]  # the evaluation alone: 1.2 s, stopped after 0.9 s
  assert queue_lib.run_queue(steps, wd, res, settings, log=lambda m: None) == 3
  ev = json.load(open(os.path.join(wd, 'queue.json')))['steps']['eval']
  assert ev['state'] == 'pending' and ev['history'][-1]['outcome'].endswith('redone')
  lines = []
  assert queue_lib.run_queue(steps, wd, res, settings, log=lines.append) == queue_lib.EXIT_FAILED
  ev = json.load(open(os.path.join(wd, 'queue.json')))['steps']['eval']
  assert ev['state'] == 'failed' and ev['calls'] == 1 and 'more than a call' in ev['error'], lines
  settings = queue_lib.Settings(time_limit_s=3.0, echo=False, retry_failed=True, **{**FAST, 'grace_s': 0.5})
  assert queue_lib.run_queue(steps, wd, res, settings, log=lambda m: None) == 0


def test_exit_0_is_done_only_when_done_when_holds(plan, tmp_path):
  """A step whose command exits 0 when it paused (experiments.train) names a summary field: until it
  holds the step stays paused."""
  wd = str(tmp_path / 'q')
  steps = queue_lib.load_plan(plan, wd, {'units': 2, 'unit_s': 0.01, 'check_units': 3})
  res = os.path.join(wd, 'results')
  assert queue_lib.run_queue(steps, wd, res, queue_lib.Settings(echo=False), log=lambda m: None) == 3
  check = json.load(open(os.path.join(wd, 'queue.json')))['steps']['check']
  assert check['state'] == 'paused' and 'done_when' in check['history'][-1]['outcome']
  steps = queue_lib.load_plan(plan, wd, {'units': 2, 'unit_s': 0.01, 'check_units': 2})
  assert queue_lib.run_queue(steps, wd, res, queue_lib.Settings(echo=False), log=lambda m: None) == 0


def test_resume_after_the_queue_is_killed(plan, tmp_path):
  """kill -9 of a queue call mid-step: its step dies with it (no orphan writing on), the lock file it
  leaves blocks nobody, and the next call resumes the step from its progress."""
  wd = str(tmp_path / 'q')
  args = [sys.executable, '-m', 'experiments.queue', f'--plan={plan}', f'--workdir={wd}', '--quiet']
  args += ['--plan_set=units=200', '--plan_set=unit_s=0.05', '--plan_set=check_units=0', *_fast_flags()]
  proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  state_path = os.path.join(wd, 'queue.json')
  progress = os.path.join(wd, 'w', 'train', 'progress.json')
  child = None
  try:
    for _ in range(200):
      time.sleep(0.1)
      if os.path.exists(progress) and os.path.exists(state_path):
        child = json.load(open(state_path))['steps']['train'].get('pid')
        if child:
          break
    assert child, 'the queue never started its first step'
    r = _queue(plan, wd, '--status', '--plan_set=check_units=0')
    assert 'a call is running now' in r.stdout and '| train | running |' in r.stdout
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
  for _ in range(50):  # the step's death signal
    if queue_lib._process_start(child) is None:  # pylint: disable=protected-access
      break
    time.sleep(0.1)
  assert queue_lib._process_start(child) is None  # pylint: disable=protected-access
  assert os.path.exists(os.path.join(wd, '.act_jax.lock'))
  r = _queue(plan, wd, '--status', '--plan_set=check_units=0')
  assert '| train | interrupted |' in r.stdout and 'no call running' in r.stdout
  before = json.load(open(progress))['done']
  r = _queue(plan, wd, '--plan_set=units=200', '--plan_set=unit_s=0.01', '--plan_set=check_units=0')
  assert r.returncode == 0, r.stdout + r.stderr
  assert 'interrupted in an earlier call' in r.stdout
  state = json.load(open(state_path))['steps']['train']
  assert state['state'] == 'done' and state['history'][0]['outcome'].startswith('interrupted')
  log = open(os.path.join(wd, 'logs', 'train.log')).read()
  assert f'unit {before + 1} of 200' in log.split('===== queue call')[-1]  # resumed, not restarted


def test_bad_plans_are_refused(tmp_path):
  s = queue_lib.Step
  with pytest.raises(ValueError, match='unknown step'):
    queue_lib.check_plan([s('a', module='m', deps=('b',))])
  with pytest.raises(ValueError, match='cycle'):
    queue_lib.check_plan([s('a', module='m', deps=('b',)), s('b', module='m', deps=('a',))])
  with pytest.raises(ValueError, match='more than once'):
    queue_lib.check_plan([s('a', module='m'), s('a', module='m')])
  with pytest.raises(ValueError, match='exactly one'):
    queue_lib.check_plan([s('a')])
  with pytest.raises(ValueError, match='queue folder'):
    queue_lib.check_plan([s('a', module='m', workdir=str(tmp_path))], str(tmp_path))
  assert queue_lib.topological_order([s('b', module='m', deps=('a',)), s('a', module='m')]) == ['a', 'b']


PAPER = os.path.join(ROOT, 'experiments', 'plans', 'paper.py')
TINY = os.path.join(ROOT, 'experiments', 'plans', 'tiny.py')


def _flag(step: queue_lib.Step, name: str) -> str | None:
  return next((a.split('=', 1)[1] for a in step.args if a.startswith(f'--{name}=')), None)


def test_paper_plan_priorities_and_dependencies(tmp_path):
  steps = queue_lib.load_plan(PAPER, str(tmp_path))
  queue_lib.check_plan(steps, str(tmp_path))
  names = [s.name for s in steps]
  by_name = {s.name: s for s in steps}
  trains = [s for s in steps if s.module == 'experiments.train']
  evals = [s for s in steps if s.module == 'experiments.eval']
  assert len(trains) == 2 * 3 * 2 and len(evals) == 2 * len(trains)  # tasks x seeds x checkpoints; 2 modes
  for t in trains:
    assert t.time_limit_flag == '--time_limit_s' and t.resumable
    k = int(_flag(t, 'config.num_steps'))
    assert k in (10_000, 20_000) and t.done_when[os.path.join(t.workdir, 'summary.json')]['final_step'] == k
    assert _flag(t, 'config').endswith('configs/paper.py') and 'backbone.npz' in _flag(
      t, 'config.backbone_weights'
    )
    seed_dir = f'train_seed{_flag(t, "config.seed")}'
    assert _flag(t, 'config.num_models') is None
    assert t.workdir.endswith(seed_dir if k == 10_000 else f'{seed_dir}_{k}')
  assert sorted({_flag(t, 'config.seed') for t in trains}) == ['0', '1', '2']
  assert {(_flag(e, 'num_envs'), _flag(e, 'which')) for e in evals} == {('500', 'latest')}
  assert sum('--temporal_agg' in e.args for e in evals) == sum('--notemporal_agg' in e.args for e in evals)
  # the 20,000-step run is a unit of its own: a fresh workdir trained straight from the backbone
  t20 = by_name['train_insertion_seed1_20000']
  assert t20.deps == ('pretrain_insertion',) and t20.units == ('insertion_seed1_20000',)
  assert t20.workdir == by_name['train_insertion_seed1_10000'].workdir + '_20000'
  # seed_programs='multi': the seeds as the models of one multi-model program
  multi = queue_lib.load_plan(PAPER, str(tmp_path), {'seed_programs': 'multi', 'multi_impl': 'conv_loop'})
  mtrains = [s for s in multi if s.module == 'experiments.train']
  assert len(mtrains) == 2 * 2 and {
    (_flag(t, 'config.num_models'), _flag(t, 'config.model_overrides'), _flag(t, 'config.multi_impl'))
    for t in mtrains
  } == {('3', 'seed=0,1,2', 'conv_loop')}
  with pytest.raises(ValueError, match='seed_programs'):
    queue_lib.load_plan(PAPER, str(tmp_path), {'seed_programs': 'vmap'})
  # priority: the GPU rows; both tasks at 10,000 steps; the num_demos study; 20,000 steps; the other
  # ablations (from the same demos and backbone); the bench rows
  order = queue_lib.topological_order(steps)
  assert order[0] == 'bench_gpu' and by_name['bench_gpu'].args[:1] == ('gpu',)
  nd_at = order.index('ablate_transfer_cube_num_demos')
  assert all(
    n.split('_')[0] in ('collect', 'pretrain', 'train', 'eval') and '20000' not in n for n in order[1:nd_at]
  )
  assert len([n for n in order[1:nd_at] if n.startswith('train')]) == 6
  first_ablate = next(i for i, n in enumerate(order) if n.startswith('ablate') and i > nd_at)
  assert all('20000' in n for n in order[nd_at + 1 : first_ablate])
  kinds = [n.split('_')[0] for n in order[first_ablate:]]
  first_bench = kinds.index('bench')
  assert set(kinds[:first_bench]) == {'ablate'} and set(kinds[first_bench:]) == {'bench'}
  ablate = [s for s in steps if s.module == 'experiments.ablate']
  assert sorted(_flag(s, 'study') for s in ablate) == sorted(
    ['chunk_size', 'cvae', 'cvae', 'temporal_agg', 'num_demos']
  )
  assert {_flag(s, 'pipeline.seeds') for s in ablate} == {'3'}
  assert [_flag(s, 'pipeline.demo_style') for s in ablate if _flag(s, 'study') == 'cvae'].count('human') == 1
  (nd,) = [s for s in ablate if _flag(s, 'study') == 'num_demos']
  assert _flag(nd, 'values') == '10,25,50,100,200,500,1000' and _flag(nd, 'pipeline.dataset') is None
  assert all(s.time_limit_flag == '--pipeline.time_limit_s' for s in ablate)
  assert [s.args[0] for s in steps if s.module == 'experiments.bench'][1:] == ['all'] * 5
  assert len(names) == len(set(names))
  # the dry run: the same structure at the tiny config, CPU sizes
  dry = queue_lib.load_plan(PAPER, str(tmp_path), {'dry_run': True})
  assert [s.name for s in dry if s.module == 'experiments.train'][:2] == [
    'train_transfer_cube_seed0_20',
    'train_transfer_cube_seed1_20',
  ]
  assert all(_flag(s, 'config').endswith('configs/tiny.py') for s in dry if s.module == 'experiments.train')
  assert all('--backend=cpu' in s.args for s in dry if s.module == 'experiments.bench')
  assert {_flag(e, 'num_envs') for e in dry if e.module == 'experiments.eval'} == {'2'}


@pytest.mark.integration
def test_tiny_plan_end_to_end(tmp_path):
  """experiments/plans/tiny.py for real: demos, 30 training steps in three calls of 10, both evaluation
  modes, the render bench row; the results folder holds their small files only."""
  wd = str(tmp_path / 'tiny')
  codes = []
  for _ in range(5):
    r = _queue(TINY, wd, '--time_limit_s=1500', '--quiet', timeout=1800)
    codes.append(r.returncode)
    if r.returncode != 3:
      break
  assert codes == [3, 3, 0], (codes, r.stdout[-3000:], r.stderr[-3000:])
  state = json.load(open(os.path.join(wd, 'queue.json')))['steps']
  assert state['train']['calls'] == 3 and all(e['state'] == 'done' for e in state.values())
  summary = json.load(open(os.path.join(wd, 'train', 'summary.json')))
  assert summary['final_step'] == 30 and summary['complete']
  res = os.path.join(wd, 'results')
  for mode in ('temporal_agg', 'open_loop'):
    r = json.load(open(os.path.join(res, f'eval_{mode}', 'results.json')))
    assert r['num_envs'] == 2 and r['mode'] == mode
  assert os.path.exists(os.path.join(res, 'train', 'summary.json'))
  assert os.path.exists(os.path.join(res, 'train', 'metrics.jsonl'))
  assert os.path.exists(os.path.join(res, 'bench_render', 'bench.md'))
  found = [os.path.join(d, f) for d, _, fs in os.walk(res) for f in fs]
  assert not [f for f in found if 'checkpoints' in f or f.endswith(('.tfrecord', '.npz', '.mp4'))]
  assert os.path.isdir(os.path.join(wd, 'train', 'checkpoints'))
  r = _queue(TINY, wd, '--status')
  assert '| train | done | 3 |' in r.stdout and '5 done' in r.stdout


@pytest.mark.parametrize('dry_run', [False, True])
def test_paper_plan_command_lines_parse(tmp_path, dry_run):
  """Every kind of step of the paper plan parses with its command's own flags (config overrides
  included), so that a misspelt flag fails here and not hours into a GPU job."""
  steps = queue_lib.load_plan(PAPER, str(tmp_path), {'dry_run': dry_run})
  kinds = {}
  for s in steps:
    kind = s.args[0] if s.module == 'experiments.bench' else s.name.split('_')[0]
    if s.module == 'experiments.ablate':  # every study: their flags differ
      kind = s.name
    kinds.setdefault((s.module, kind), s)
  assert len(kinds) == 6 + 5  # collect, pretrain, train, eval, bench gpu, bench all; five ablate studies
  fv = flags.FLAGS
  for (module, _), s in kinds.items():
    name, args = (
      (f'{module}.{s.args[0]}', list(s.args[1:])) if module == 'experiments.bench' else (module, list(s.args))
    )
    argv = [name, *args] + ([f'{s.time_limit_flag}=100'] if s.time_limit_flag else [])
    command = importlib.import_module(name)
    before, saved = set(fv), sys.argv
    sys.argv = argv  # ml_collections reads --config.FIELD overrides from sys.argv
    try:
      cli._define_and_parse(command.define_flags, argv)  # pylint: disable=protected-access
    finally:
      sys.argv = saved
      for flag in set(fv) - before:
        delattr(fv, flag)
      fv.unparse_flags()
