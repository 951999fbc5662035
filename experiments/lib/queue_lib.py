"""A resumable experiment queue: a plan of command-line steps with dependencies, run in time-limited calls.

A plan is a list of `Step`s (experiments/plans/*.py build them). `run_queue` runs the next pending
steps, each as its own subprocess (`python -m MODULE ARGS` or an explicit argv), until the plan is done
or the call's time limit comes near, and keeps every step's state in PLANDIR/queue.json (written
atomically while the call holds PLANDIR's folder lock, so one queue writes there at a time):

- a step that exits 0 is done (when it names `done_when`, only once those JSON fields hold; until then
  it stays paused and is run again in the next call);
- exit 3 (the commands' "paused at a limit, rerun me") leaves it paused: the next call resumes it;
- a step stopped by the queue at the time limit is paused when `resumable` (it keeps its progress:
  training saves a checkpoint on the interrupt, collection keeps its finished batches) and pending
  otherwise (an evaluation is redone whole in a later call that has at least the time it ran for);
- any other exit marks it failed, with its log's tail; steps that depend on it are blocked.

Each call hands a step with `time_limit_flag` what is left of the budget, less `kill_margin_s`
(start-up, the last checkpoint's save), and interrupts it (SIGINT, then SIGKILL after `grace_s`)
when the budget is spent regardless. After every step the small files of its workdir (JSON,
markdown, PNG, CSV, metrics; never checkpoints or datasets' arrays) are copied into
RESULTS/<step>/, with RESULTS/queue.json and status.md beside them, so that one small folder can be
copied back after every time-limited call.

This module needs neither JAX nor the accelerator: the queue process never touches the device, so
the steps it starts have it to themselves.
"""

from __future__ import annotations

import ast
import ctypes
import dataclasses
import fnmatch
import importlib.util
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Iterable, Mapping, Sequence, TextIO

from act_jax import folder_lock
from act_jax.atomic_io import atomic_path, write_json_atomic, write_text_atomic
from experiments.lib import queue_units

EXIT_DONE = 0
EXIT_PAUSED = 3  # work remains: call again (the same convention as experiments.reproduce / ablate)
EXIT_FAILED = 1  # nothing more can run: a step failed (see --status) and the rest depends on it
STATE_FILE = queue_units.STATE_FILE  # WORKDIR/queue.json, the state of every step
# Files copied from a step's workdir into RESULTS/<step>/ (matched against the file name).
DEFAULT_RESULTS = ('*.json', '*.jsonl', '*.md', '*.png', '*.csv', '*.txt')
# Folders never copied from (checkpoints, TensorBoard event files, a collection's unfinished batches).
EXCLUDED_DIRS = ('checkpoints', 'tb', '_progress', '__pycache__', '.git')
MAX_RESULT_BYTES = 4 * 2**20  # a larger matching file is left out (and the copy says so)
LOG_TAIL_LINES = 30
STATES = ('pending', 'running', 'paused', 'done', 'failed')


@dataclasses.dataclass(frozen=True)
class Step:
  """One command of a plan.

  name: unique, a folder name (RESULTS/<name>/); module: run as `python -m MODULE *args`, or
  command: the whole argv (e.g. [sys.executable, '-c', CODE]), exactly one of them; deps: steps that
  must be done first; workdir: the folder the step writes (its small files are copied to the results);
  results: file-name globs copied from workdir (DEFAULT_RESULTS); time_limit_flag: the step's flag
  that takes a time limit in seconds (e.g. '--time_limit_s'), given what is left of the budget;
  resumable: a step stopped at the time limit keeps its progress (paused, continued next call) rather
  than starting over; min_s: do not start the step with less than this many seconds left; done_when:
  {json path: {key: value}}: exit 0 means done only when every such field holds (for commands that
  exit 0 when they paused, e.g. experiments.train); env: extra environment variables; units: the
  lease-sized units the step serves and estimate_s its estimated seconds (experiments.lib.queue_units).
  """

  name: str
  module: str | None = None
  args: tuple[str, ...] = ()
  command: tuple[str, ...] | None = None
  deps: tuple[str, ...] = ()
  workdir: str | None = None
  results: tuple[str, ...] = DEFAULT_RESULTS
  time_limit_flag: str | None = None
  resumable: bool = False
  min_s: float = 0.0
  done_when: Mapping[str, Mapping[str, Any]] | None = None
  env: Mapping[str, str] | None = None
  units: tuple[str, ...] = ()
  estimate_s: float | None = None

  def argv(self, time_limit_s: float | None = None) -> list[str]:
    """The command line; with `time_limit_s` (and a time_limit_flag) the limit is appended."""
    base = list(self.command) if self.command else [sys.executable, '-m', str(self.module), *self.args]
    if time_limit_s is not None and self.time_limit_flag:
      base.append(f'{self.time_limit_flag}={math.floor(time_limit_s * 10) / 10:g}')
    return base

  def done(self) -> bool:
    """Whether the step's `done_when` fields hold (True without done_when)."""
    for path, fields in (self.done_when or {}).items():
      try:
        with open(path) as f:
          data = json.load(f)
      except (OSError, ValueError):
        return False
      if any(data.get(k) != v for k, v in fields.items()):
        return False
    return True


def check_plan(steps: Sequence[Step], plandir: str | None = None) -> None:
  """Raises ValueError for a plan the queue cannot run: duplicate or bad names, a step without exactly
  one of module/command, unknown or cyclic dependencies, a workdir that is the plan folder."""
  names = [s.name for s in steps]
  if not steps:
    raise ValueError('the plan has no steps.')
  dup = sorted({n for n in names if names.count(n) > 1})
  if dup:
    raise ValueError(f'the plan names steps more than once: {dup}.')
  for s in steps:
    if not s.name or os.sep in s.name or s.name.startswith('.') or s.name in ('logs', STATE_FILE):
      raise ValueError(f'bad step name {s.name!r}: a plain folder name is needed.')
    if (s.module is None) == (s.command is None):
      raise ValueError(f'step {s.name!r}: give exactly one of module and command.')
    unknown = [d for d in s.deps if d not in names]
    if unknown:
      raise ValueError(f'step {s.name!r} depends on unknown step(s) {unknown}.')
    if plandir and s.workdir and os.path.realpath(s.workdir) == os.path.realpath(plandir):
      raise ValueError(f'step {s.name!r}: its workdir is the queue folder {plandir}; give it a subfolder.')
  order = topological_order(steps)
  if len(order) != len(steps):
    raise ValueError(f'the plan has a dependency cycle among {sorted(set(names) - set(order))}.')


def topological_order(steps: Sequence[Step]) -> list[str]:
  """Step names, every step after its dependencies, otherwise in plan order (a cycle's steps missing)."""
  done: list[str] = []
  left = list(steps)
  while left:
    ready = [s for s in left if all(d in done for d in s.deps)]
    if not ready:
      break
    done.append(ready[0].name)
    left.remove(ready[0])
  return done


def load_plan(path: str, root: str, options: Mapping[str, Any] | None = None) -> list[Step]:
  """The steps of plan file PATH: a Python module with `get_plan(root, **options) -> list[Step]`
  (ROOT: the folder the steps' workdirs go under) and an optional OPTIONS dict of its defaults, which
  names the options it takes."""
  if not os.path.isfile(path):
    raise ValueError(f'plan file {path} does not exist.')
  spec = importlib.util.spec_from_file_location(f'_act_jax_plan_{abs(hash(path))}', path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, 'get_plan'):
    raise ValueError(f'plan file {path} defines no get_plan(**options).')
  options = dict(options or {})
  known = getattr(module, 'OPTIONS', None)
  if known is not None:
    unknown = sorted(set(options) - set(known))
    if unknown:
      raise ValueError(f'plan {path} takes no option(s) {unknown}; it takes {sorted(known)}.')
    options = {**known, **options}
  return list(module.get_plan(os.path.abspath(root), **options))


def parse_options(items: Iterable[str]) -> dict[str, Any]:
  """KEY=VALUE strings -> {KEY: VALUE}; VALUE a Python literal where it parses as one, else a string."""
  out: dict[str, Any] = {}
  for item in items:
    if '=' not in item:
      raise ValueError(f'--plan_set takes KEY=VALUE, got {item!r}.')
    key, text = item.split('=', 1)
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = {'true': True, 'false': False}.get(text.lower(), text)
    out[key.strip()] = value
  return out


# --------------------------------------------------------------------------- state
def _blank_entry() -> dict:
  return {'state': 'pending', 'calls': 0, 'seconds': 0.0, 'history': []}


def load_state(plandir: str) -> dict:
  path = os.path.join(plandir, STATE_FILE)
  if not os.path.exists(path):
    return {'steps': {}, 'calls': []}
  with open(path) as f:
    return json.load(f)


def _save_state(plandir: str, state: dict) -> None:
  write_json_atomic(os.path.join(plandir, STATE_FILE), state)


def _process_start(pid: int) -> str | None:
  """The kernel's start time of process PID (field 22 of /proc/PID/stat), None if it is not running."""
  try:
    with open(f'/proc/{pid}/stat') as f:
      return f.read().rsplit(')', 1)[1].split()[19]
  except (OSError, IndexError):
    return None


def _stop_orphan(entry: dict, log: Callable[[str], None]) -> None:
  """Ends the process group of a step whose queue died (kill -9, a lost machine) while it ran, if that
  process still lives: it would otherwise write into the folders the rerun is about to use."""
  pid, start = entry.get('pid'), entry.get('pid_start')
  if pid and start and _process_start(pid) == start:
    log(f'stopping process group {pid} left running by an earlier call')
    try:
      os.killpg(pid, signal.SIGKILL)
    except OSError:
      pass
    for _ in range(50):
      if _process_start(pid) != start:
        break
      time.sleep(0.1)


def _forget_process(entry: dict) -> None:
  for key in ('pid', 'pid_start', 'since'):
    entry.pop(key, None)


def _recover(state: dict, steps: Sequence[Step], log: Callable[[str], None]) -> None:
  """Brings state in line with the plan: new steps pending; a step left 'running' by a call that died
  (this call holds the lock, so that one is gone) becomes paused or pending, as a stop at the limit."""
  by_name = {s.name: s for s in steps}
  for s in steps:
    state['steps'].setdefault(s.name, _blank_entry())
  for name, entry in state['steps'].items():
    if entry['state'] != 'running':
      continue
    _stop_orphan(entry, log)
    step = by_name.get(name)
    entry['state'] = 'paused' if step is not None and step.resumable else 'pending'
    entry['history'].append({'outcome': 'interrupted (the queue call ended while it ran)'})
    _forget_process(entry)
    log(f'{name}: interrupted in an earlier call; now {entry["state"]}')


# --------------------------------------------------------------------------- results
def copy_results(
  step: Step, dest: str, max_bytes: int = MAX_RESULT_BYTES, skip: Sequence[str] = ()
) -> list[str]:
  """Copies the files of step.workdir that match step.results into DEST (same relative paths), skipping
  EXCLUDED_DIRS, the folders in SKIP (the results folder itself), lock and temporary files and files
  over `max_bytes`; only files that changed are copied (each atomically). Returns the relative paths
  now in DEST from this workdir."""
  if not step.workdir or not os.path.isdir(step.workdir):
    return []
  skip_real = {os.path.realpath(p) for p in (dest, *skip)}
  copied = []
  for folder, dirs, files in os.walk(step.workdir):
    dirs[:] = sorted(
      d
      for d in dirs
      if d not in EXCLUDED_DIRS
      and not d.startswith('.')
      and os.path.realpath(os.path.join(folder, d)) not in skip_real
    )
    for name in sorted(files):
      if name.startswith('.') or '.tmp-' in name or not any(fnmatch.fnmatch(name, g) for g in step.results):
        continue
      src = os.path.join(folder, name)
      rel = os.path.relpath(src, step.workdir)
      try:
        st = os.stat(src)
      except OSError:
        continue
      if st.st_size > max_bytes:
        continue
      dst = os.path.join(dest, rel)
      copied.append(rel)
      try:
        dt = os.stat(dst)
        if dt.st_size == st.st_size and dt.st_mtime >= st.st_mtime:
          continue
      except OSError:
        pass
      os.makedirs(os.path.dirname(dst), exist_ok=True)
      with atomic_path(dst) as tmp:
        shutil.copy2(src, tmp)
  return copied


def _log_tail(path: str, lines: int = LOG_TAIL_LINES) -> str:
  try:
    with open(path, 'rb') as f:
      f.seek(0, os.SEEK_END)
      f.seek(max(0, f.tell() - 65536))
      text = f.read().decode(errors='replace')
  except OSError:
    return ''
  rows = [r.rsplit('\r', 1)[-1] for r in text.splitlines()]  # a progress bar's last state per line
  return '\n'.join(rows[-lines:])


# --------------------------------------------------------------------------- status
def _fmt_s(s: float | None) -> str:
  if s is None:
    return ''
  s = float(s)
  if s < 120:
    return f'{s:.1f} s'
  if s < 7200:
    return f'{s / 60:.1f} min'
  return f'{s / 3600:.2f} h'


def status_rows(steps: Sequence[Step], state: dict, results_dir: str | None) -> list[dict]:
  """Per step: name, state (blocked for a pending step behind a failed one), calls, seconds, the last
  call's seconds and outcome, dependencies, results folder."""
  entries = state.get('steps', {})
  failed = {n for n, e in entries.items() if e.get('state') == 'failed'}
  blocked: set[str] = set()
  for name in topological_order(steps):
    step = next(s for s in steps if s.name == name)
    if any(d in failed or d in blocked for d in step.deps):
      blocked.add(name)
  rows = []
  for s in steps:
    e = entries.get(s.name, _blank_entry())
    last = next((h for h in reversed(e.get('history', [])) if 'seconds' in h), {})
    st = e['state']
    if st == 'running' and e.get('since'):
      last = {'seconds': time.time() - e['since']}
    if st in ('pending', 'paused') and s.name in blocked:
      st = 'blocked'
    rows.append(
      dict(
        step=s.name,
        state=st,
        calls=e.get('calls', 0),
        seconds=e.get('seconds', 0.0),
        last_s=last.get('seconds'),
        last='running' if st == 'running' else (e.get('history') or [{}])[-1].get('outcome', ''),
        deps=list(s.deps),
        results=os.path.join(results_dir, s.name) if results_dir else '',
      )
    )
  return rows


def status_table(rows: Sequence[dict]) -> str:
  """A markdown table of status_rows, with the totals."""
  lines = [
    '| step | state | calls | seconds | last call | last outcome | results |',
    '|---|---|---|---|---|---|---|',
  ]
  for r in rows:
    lines.append(
      f"| {r['step']} | {r['state']} | {r['calls']} | {_fmt_s(r['seconds'])} | {_fmt_s(r['last_s'])} | "
      f"{r['last'].replace('|', '/')} | {r['results']} |"
    )
  counts = {k: sum(r['state'] == k for r in rows) for k in (*STATES, 'blocked')}
  lines.append(
    f"| total | {', '.join(f'{v} {k}' for k, v in counts.items() if v)} | "
    f"{sum(r['calls'] for r in rows)} | {_fmt_s(sum(r['seconds'] for r in rows))} | | | |"
  )
  return '\n'.join(lines)


def queue_is_live(plandir: str) -> bool:
  """Whether a queue call holds PLANDIR's lock now (its 'running' step really runs)."""
  try:
    with folder_lock.hold(plandir, 'queue folder'):
      return False
  except folder_lock.FolderBusyError:
    return True


def status_text(steps: Sequence[Step], plandir: str, results_dir: str) -> str:
  """What --status prints: the table, and whether a queue call is running there now."""
  state = load_state(plandir)
  rows = status_rows(steps, state, results_dir)
  live = os.path.isdir(plandir) and queue_is_live(plandir)
  if not live:
    for r in rows:
      if r['state'] == 'running':
        r['state'] = 'interrupted'
        r['last'] = 'its queue call ended; the next call resumes it'
  head = f'queue {plandir}: ' + ('a call is running now' if live else 'no call running')
  calls = state.get('calls', [])
  if calls:
    c = calls[-1]
    head += f"; {len(calls)} calls, the last {c.get('started', '?')} ({_fmt_s(c.get('seconds'))}, exit {c.get('exit')})"
  text = head + '\n\n' + status_table(rows)
  if queue_units.units(steps):
    text += '\n\n' + queue_units.units_table(steps, state)
  return text


def write_status_files(steps: Sequence[Step], state: dict, results_dir: str) -> None:
  """RESULTS/queue.json (the state) and RESULTS/status.md (the table)."""
  os.makedirs(results_dir, exist_ok=True)
  write_json_atomic(os.path.join(results_dir, STATE_FILE), state)
  write_text_atomic(
    os.path.join(results_dir, 'status.md'), status_table(status_rows(steps, state, results_dir)) + '\n'
  )


# --------------------------------------------------------------------------- running one step
def _set_child_death_signal() -> None:
  """In the child before exec: its own process group (the queue stops it and its workers at once) and,
  on Linux, SIGKILL when the queue process dies."""
  os.setsid()
  try:  # ctypes is imported at module top: nothing is imported in the forked child
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG (Linux; elsewhere AttributeError)
  except (OSError, AttributeError):
    pass


def _pump(src, log_file, echo: TextIO | None) -> None:
  """Copies the child's output to its log file (and the console) as it comes."""
  while True:
    chunk = os.read(src.fileno(), 65536)
    if not chunk:
      return
    log_file.write(chunk)
    log_file.flush()
    if echo is not None:
      echo.write(chunk.decode(errors='replace'))
      echo.flush()


def _signal_group(pid: int, sig: int) -> None:
  try:
    os.killpg(pid, sig)
  except OSError:
    pass


def run_process(
  argv: list[str],
  log_path: str,
  hard_s: float | None,
  grace_s: float,
  env: Mapping[str, str] | None,
  echo: TextIO | None,
  on_start: Callable[[int], None],
  progress: Callable[[float], None],
  progress_every_s: float,
) -> tuple[int | None, bool, float]:
  """Runs argv with its output appended to LOG_PATH -> (exit status, stopped at the limit, seconds).
  After `hard_s` seconds it is sent SIGINT (training saves a checkpoint), after `grace_s` more SIGKILL;
  a KeyboardInterrupt of the queue stops it the same way and propagates."""
  child_env = {**os.environ, 'PYTHONUNBUFFERED': '1', **(env or {})}
  t0 = time.time()
  with open(log_path, 'ab') as log_file:
    proc = subprocess.Popen(
      argv,
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      stdin=subprocess.DEVNULL,
      env=child_env,
      preexec_fn=_set_child_death_signal,  # pylint: disable=subprocess-popen-preexec-fn
    )
    on_start(proc.pid)
    pump = threading.Thread(target=_pump, args=(proc.stdout, log_file, echo), daemon=True)
    pump.start()
    stopped = False
    interrupted_at = None
    next_note = t0 + progress_every_s
    try:
      while proc.poll() is None:
        now = time.time()
        if hard_s is not None and interrupted_at is None and now - t0 >= hard_s:
          stopped, interrupted_at = True, now
          _signal_group(proc.pid, signal.SIGINT)
        if interrupted_at is not None and now - interrupted_at >= grace_s:
          _signal_group(proc.pid, signal.SIGKILL)
        if now >= next_note:
          progress(now - t0)
          next_note = now + progress_every_s
        time.sleep(0.05)
    except BaseException:
      _signal_group(proc.pid, signal.SIGINT)
      try:
        proc.wait(grace_s)
      except subprocess.TimeoutExpired:
        _signal_group(proc.pid, signal.SIGKILL)
        proc.wait()
      raise
    finally:
      pump.join(5)
      proc.stdout.close()
    _signal_group(proc.pid, signal.SIGKILL)  # workers the step left behind in its group
  return proc.returncode, stopped, time.time() - t0


# --------------------------------------------------------------------------- the queue
@dataclasses.dataclass
class Settings:
  """How one call runs: time_limit_s (None: no limit), kill_margin_s (a step's own limit is what is
  left less this), grace_s (SIGINT to SIGKILL), reserve_s (kept for the queue's own bookkeeping),
  progress_every_s (a progress line while a step runs), echo (the steps' output on the console)."""

  time_limit_s: float | None = None
  kill_margin_s: float = 90.0
  grace_s: float = 20.0
  reserve_s: float = 10.0
  progress_every_s: float = 60.0
  echo: bool = True
  retry_failed: bool = False
  only: tuple[str, ...] = ()


REDO_FACTOR = 1.1  # a step redone whole after a stop at R seconds is started with 1.1 R + grace left


def _need_s(step: Step, entry: dict, settings: Settings) -> float:
  """Seconds a step needs left to be worth starting: min_s (plus the kill margin for a step that takes
  a time limit); a step that is redone whole after a stop at the limit needs more than it ran then."""
  need = step.min_s + (settings.kill_margin_s if step.time_limit_flag else 0.0)
  if not step.resumable:
    stopped = [h['seconds'] for h in entry['history'] if h.get('outcome', '').startswith('stopped at')]
    if stopped:
      need = max(need, REDO_FACTOR * max(stopped) + settings.grace_s)
  return max(need, 1.0)


def run_queue(
  steps: Sequence[Step],
  plandir: str,
  results_dir: str,
  settings: Settings,
  log: Callable[[str], None] = lambda m: print(f'[queue] {m}', flush=True),
) -> int:
  """Runs pending steps of the plan in dependency order until done, blocked or out of time.
  Returns EXIT_DONE (every step done), EXIT_PAUSED (work remains: call again) or EXIT_FAILED (a
  step failed and nothing else can run)."""
  check_plan(steps, plandir)
  t_call = time.time()
  deadline = None if settings.time_limit_s is None else t_call + settings.time_limit_s
  os.makedirs(plandir, exist_ok=True)
  with folder_lock.hold(plandir, 'queue folder'):
    state = load_state(plandir)
    _recover(state, steps, log)
    for name in queue_units.reconcile(steps, state):  # a fresh machine: rerun what an unfinished unit needs
      log(f'{name}: its files are not on this machine and a unit it serves is unfinished; running it again')
    entries = state['steps']
    if settings.retry_failed:
      for s in steps:
        if entries[s.name]['state'] == 'failed':
          entries[s.name]['state'] = 'pending'
    call = {'started': time.strftime('%Y-%m-%dT%H:%M:%S'), 'time_limit_s': settings.time_limit_s, 'ran': []}
    state['calls'].append(call)

    def save(with_results: bool = False) -> None:
      _save_state(plandir, state)
      if with_results:
        write_status_files(steps, state, results_dir)

    save(True)
    os.makedirs(os.path.join(plandir, 'logs'), exist_ok=True)
    by_name = {s.name: s for s in steps}
    order = [by_name[n] for n in topological_order(steps)]
    if settings.only:
      unknown = sorted(set(settings.only) - set(by_name))
      if unknown:
        raise ValueError(f'--only names unknown step(s) {unknown}.')
    counts = {k: sum(entries[st.name]['state'] == k for st in steps) for k in STATES}
    budget = 'no time limit' if deadline is None else f'time limit {settings.time_limit_s:g} s'
    log(f'{len(steps)} steps: ' + ', '.join(f'{v} {k}' for k, v in counts.items() if v) + f'; {budget}')
    tried: set[str] = set()
    try:
      while True:
        ready = [
          s
          for s in order
          if entries[s.name]['state'] in ('pending', 'paused')
          and s.name not in tried
          and (not settings.only or s.name in settings.only)
          and all(entries[d]['state'] == 'done' for d in s.deps)
        ]
        if not ready:
          break
        step = ready[0]
        tried.add(step.name)
        entry = entries[step.name]
        left = None if deadline is None else deadline - time.time() - settings.reserve_s
        need = _need_s(step, entry, settings)
        whole_call = None if deadline is None else settings.time_limit_s - settings.reserve_s
        if whole_call is not None and need > whole_call and not step.resumable and entry['calls']:
          outcome = (
            f'failed: it must run whole and needs {need:.0f} s, more than a call of --time_limit_s='
            f'{settings.time_limit_s:g} gives (split it or give a call more time)'
          )
          entry['state'] = 'failed'
          entry['error'] = outcome
          entry['history'].append({'outcome': outcome})
          log(f'{step.name}: {outcome}')
          save(True)
          continue
        if left is not None and left < need:
          log(f'{step.name}: not started, it needs {need:.0f} s and {max(left, 0):.0f} s are left')
          continue
        _run_step(step, entry, left, plandir, results_dir, settings, lambda: save(True), log)
        call['ran'].append(step.name)
    finally:
      call['seconds'] = time.time() - t_call
      code = _exit_code(steps, entries, settings)
      call['exit'] = code
      save(True)
    rows = status_rows(steps, state, results_dir)
    log(f'call done in {_fmt_s(time.time() - t_call)}, exit {code}\n' + status_table(rows))
    return code


def _exit_code(steps: Sequence[Step], entries: dict, settings: Settings) -> int:
  wanted = [s for s in steps if not settings.only or s.name in settings.only]
  if all(entries[s.name]['state'] == 'done' for s in wanted):
    return EXIT_DONE
  failed = {n for n, e in entries.items() if e['state'] == 'failed'}
  blocked: set[str] = set(failed)
  for name in topological_order(steps):
    if any(d in blocked for d in next(s for s in steps if s.name == name).deps):
      blocked.add(name)
  runnable = [s for s in wanted if entries[s.name]['state'] != 'done' and s.name not in blocked]
  if not runnable:
    return EXIT_FAILED
  return EXIT_PAUSED


def _run_step(
  step: Step,
  entry: dict,
  left: float | None,
  plandir: str,
  results_dir: str,
  settings: Settings,
  save: Callable[[], None],
  log: Callable[[str], None],
) -> None:
  """Runs one step once and records its outcome, its log tail and its results; `save` writes the
  queue's state (and the results folder's status files)."""
  soft = None
  hard = None
  if left is not None:
    hard = max(left - settings.grace_s, 1.0)
    if step.time_limit_flag:
      soft = max(left - settings.kill_margin_s, 1.0)
  argv = step.argv(soft)
  log_path = os.path.join(plandir, 'logs', f'{step.name}.log')
  budget = 'no time limit' if left is None else f'{left:.0f} s of the budget left'
  log(f'{step.name}: call {entry["calls"] + 1} ({budget}): {shlex.join(argv)}')
  with open(log_path, 'a') as f:
    f.write(f'\n===== queue call {time.strftime("%Y-%m-%dT%H:%M:%S")}: {shlex.join(argv)}\n')

  def on_start(pid: int) -> None:
    entry.update(state='running', pid=pid, pid_start=_process_start(pid), since=time.time())
    save()

  def progress(elapsed: float) -> None:
    rest = '' if left is None else f', {max(left - elapsed, 0):.0f} s of the budget left'
    log(f'{step.name}: running for {_fmt_s(elapsed)}{rest}')

  t0 = time.time()
  rc, stopped, seconds = None, False, 0.0
  try:
    rc, stopped, seconds = run_process(
      argv,
      log_path,
      hard,
      settings.grace_s,
      step.env,
      sys.stdout if settings.echo else None,
      on_start,
      progress,
      settings.progress_every_s,
    )
  except BaseException:
    seconds = time.time() - t0
    entry['state'] = 'paused' if step.resumable else 'pending'
    entry['history'].append({'seconds': seconds, 'outcome': 'stopped: the queue was interrupted'})
    entry['calls'] += 1
    entry['seconds'] += seconds
    _forget_process(entry)
    raise
  _forget_process(entry)
  entry['calls'] += 1
  entry['seconds'] += seconds
  if stopped:
    new = 'paused' if step.resumable else 'pending'
    outcome = f'stopped at the time limit (exit {rc}); ' + ('resumes' if step.resumable else 'redone')
  elif rc == EXIT_DONE and step.done():
    new, outcome = 'done', 'done'
  elif rc == EXIT_DONE:
    new, outcome = 'paused', 'exit 0 before its done_when fields hold; continues next call'
  elif rc == EXIT_PAUSED:
    new, outcome = 'paused', 'paused (exit 3); continues next call'
  else:
    new, outcome = 'failed', f'failed (exit {rc})'
  entry['state'] = new
  record: dict[str, Any] = {'started': time.strftime('%Y-%m-%dT%H:%M:%S', time.localtime(t0))}
  record.update(seconds=seconds, exit=rc, outcome=outcome)
  entry['history'].append(record)
  tail = _log_tail(log_path)
  dest = os.path.join(results_dir, step.name)
  os.makedirs(dest, exist_ok=True)
  write_text_atomic(os.path.join(dest, 'log_tail.txt'), tail + '\n')
  if new == 'failed':
    entry['error'] = tail
    log(f'{step.name}: {outcome} after {_fmt_s(seconds)}; the end of its log ({log_path}):\n{tail}')
  else:
    entry.pop('error', None)
    log(f'{step.name}: {outcome} after {_fmt_s(seconds)}')
  entry['results'] = copy_results(step, dest, skip=(results_dir,))
  save()


def plan_listing(steps: Sequence[Step]) -> str:
  """Every step in run order with its dependencies, workdir and command line (--list)."""
  by_name = {s.name: s for s in steps}
  lines = []
  for i, name in enumerate(topological_order(steps), 1):
    s = by_name[name]
    extra = f' [time limit {s.time_limit_flag}=...]' if s.time_limit_flag else ''
    lines += [
      f'{i}. {s.name}' + (f' (after {", ".join(s.deps)})' if s.deps else ''),
      f'   {shlex.join(s.argv())}{extra}',
    ]
    if s.workdir:
      lines.append(f'   workdir {s.workdir}')
  return '\n'.join(lines)


def reset_steps(steps: Sequence[Step], plandir: str, names: Sequence[str]) -> None:
  """Marks steps pending again (--reset); their files stay, so the commands resume or skip their work."""
  unknown = sorted(set(names) - {s.name for s in steps})
  if unknown:
    raise ValueError(f'--reset names unknown step(s) {unknown}.')
  os.makedirs(plandir, exist_ok=True)
  with folder_lock.hold(plandir, 'queue folder'):
    state = load_state(plandir)
    for name in names:
      entry = state['steps'].setdefault(name, _blank_entry())
      entry['state'] = 'pending'
      entry['history'].append({'outcome': 'reset to pending (--reset)'})
    _save_state(plandir, state)
