"""The performance rows in one command: every benchmark as its own process, one markdown table and JSON.

  python -m experiments.bench all --out=DIR [--rows=render,infer,train,collect,data] [--backend=auto]
      [--models=3] [--extra='infer=--eval_envs=1,64'] [--timeout_s=3600]

Runs, each `python -m experiments.bench NAME ...` in a subprocess (so that one benchmark's device
memory, compile caches or crash never touch the next):
  render   images/s of the culled JAX renderer at 240x320 and 480x640, batches 1, 64, 512, beside
           MuJoCo's OpenGL renderer (experiments/bench/render.py)
  infer    query latency (batch 1) and closed-loop evaluation env-steps/s at 1, 64 and 1000 envs with
           the temporal ensemble and open loop, paper model, 480x640 (experiments/bench/infer.py; its
           ensembling and step-breakdown parts are left out)
  train    the paper config's train step, fp32 (TF32) and bf16, batches 8 and 64, for one model
           (train_1) and for --models models trained together (train_N, config.num_models: the row
           fails where the config has no such field) (experiments/bench/train.py)
  collect  scripted demos/s of MJX at 4096 envs against the C engine on every host core
           (experiments/bench/collect.py)
  data     the recorded-data input pipeline's samples/s (synthetic hdf5 and LeRobot, 1 and 4 cameras at
           480x640, 0, 2 and 4 workers) against the paper train step's consumption (experiments/bench/data.py)
These are the GPU sizes; on a CPU backend (--backend=auto asks JAX in a subprocess) every run takes
small sizes instead, a smoke test of the whole command. --extra=RUN=FLAGS appends flags to one run's
(later flags win), e.g. --extra='collect=--batches=512,4096'.

DIR/<run>.json and DIR/<run>.log hold each run's own output; DIR/bench.json (every run: command, exit,
seconds, rows) and DIR/bench.md (one table: run, case, metric, value) the summary. A run that fails or
times out is reported as failed with the end of its log, and the others still run. Exit 0 when every
run succeeded, 1 otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import subprocess
import sys
import time
from typing import Any, Callable

from absl import flags

from experiments.lib import cli
from act_jax.atomic_io import write_json_atomic, write_text_atomic

ROWS = ('render', 'infer', 'train', 'collect', 'data')


@dataclasses.dataclass(frozen=True)
class Run:
  """One benchmark process: `bench` its name under experiments/bench/, the flags on a GPU and on a CPU
  backend, how it is told where to write JSON (None: its printed table is parsed)."""

  name: str
  row: str
  bench: str
  gpu: tuple[str, ...]
  cpu: tuple[str, ...]
  json_flag: str | None = '--json'


def runs(models: int) -> list[Run]:
  """Every run of the rows, in order."""
  train_gpu = ('--config=paper', '--batches=8,64', '--dtypes=float32,bfloat16', '--steps=10')
  train_cpu = ('--config=tiny', '--batches=2', '--dtypes=float32', '--steps=2', '--parts=model')
  n_models = (f'--set=num_models={models}',)
  return [
    Run('render', 'render', 'render', ('--sizes=240x320,480x640', '--batches=1,64,512', '--gl_frames=50'),
        ('--sizes=24x32', '--batches=2', '--repeats=1', '--gl_frames=2')),
    Run(
      'infer',
      'infer',
      'infer',
      ('--skip=ensemble,step', '--eval_envs=1,64,1000', '--modes=te,open', '--renderers=new'),
      ('--skip=ensemble,step', '--eval_envs=2', '--modes=te,open', '--renderers=new', '--hidden_dim=32',
       '--dim_feedforward=64', '--nheads=4', '--enc_layers=1', '--chunk_size=5', '--image_size=32x40',
       '--eval_episode_len=10', '--group_size=2', '--latency_iters=2'),
    ),
    Run('train_1', 'train', 'train', train_gpu, train_cpu, json_flag=None),
    Run(f'train_{models}', 'train', 'train', train_gpu + n_models, train_cpu + n_models, json_flag=None),
    Run('collect', 'collect', 'collect', ('--batches=4096',), ('--batches=2', '--native_demos=2', '--procs=1'),
        json_flag='--out'),
    Run(
      'data',
      'data',
      'data',
      ('--make=hdf5,lerobot', '--episodes=4', '--length=400', '--cameras=1,4', '--image_size=480x640',
       '--workers=0,2,4', '--config=paper'),
      ('--make=hdf5', '--episodes=2', '--length=25', '--cameras=1', '--image_size=32x40', '--workers=0',
       '--batches=2', '--train_steps=1', '--config=tiny'),
      json_flag='--out',
    ),
  ]  # fmt: skip


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string(
    'out', None, 'output folder (bench.md, bench.json, one JSON and log per run)', required=True
  )
  flags.DEFINE_list('rows', list(ROWS), f'which rows: comma list of {", ".join(ROWS)}')
  flags.DEFINE_enum('backend', 'auto', ['auto', 'gpu', 'cpu'], 'sizes: GPU or small CPU ones (auto: ask JAX)')
  flags.DEFINE_integer('models', 3, 'models trained together in the train_N run (config.num_models)')
  flags.DEFINE_multi_string('extra', [], 'RUN=FLAGS: flags appended to one run (repeatable)')
  flags.DEFINE_float('timeout_s', 3600.0, 'a run still going after this many seconds is stopped (failed)')


def probe_backend() -> str:
  """JAX's default backend ('gpu', 'cpu', ...), asked in a subprocess: this process never takes the
  accelerator (JAX would keep most of its memory while the runs need it)."""
  r = subprocess.run(
    [sys.executable, '-c', 'import jax; print(jax.default_backend())'],
    capture_output=True,
    text=True,
    timeout=600,
  )
  if r.returncode != 0:
    raise RuntimeError(f'cannot start JAX to find the backend: {r.stderr.strip()[-500:]}')
  return r.stdout.strip().splitlines()[-1]


def parse_extra(items: list[str], names: list[str]) -> dict[str, list[str]]:
  out: dict[str, list[str]] = {}
  for item in items:
    name, sep, text = item.partition('=')
    if not sep or name not in names:
      raise ValueError(f'--extra takes RUN=FLAGS with RUN one of {", ".join(names)}; got {item!r}.')
    out.setdefault(name, []).extend(shlex.split(text))
  return out


# --------------------------------------------------------------------------- reading each run's output
def parse_train_table(text: str) -> list[dict]:
  """The rows of experiments.bench train's printed table (it writes no JSON): one dict per line under
  the header, keyed by the header's column names; a batch that ran out of memory is {'oom': True}."""
  lines = text.splitlines()
  head = next((i for i, l in enumerate(lines) if l.split()[:1] == ['variant'] and 'step_ms' in l), None)
  if head is None:
    return []
  names = lines[head].replace('x base', 'x_base').split()
  rows = []
  for line in lines[head + 1 :]:
    tokens = line.split()
    if not tokens or tokens[0].endswith(':'):
      break
    if 'out of memory' in line:
      rows.append({'variant': tokens[0], 'dtype': tokens[1], 'batch': tokens[3], 'oom': True})
      continue
    if len(tokens) < len(names):
      continue
    row: dict[str, Any] = {}
    for k, v in zip(names, tokens):
      try:
        row[k] = float(v.rstrip('%'))
      except ValueError:
        row[k] = v
    rows.append(row)
  return rows


def _num(v) -> float | None:
  return float(v) if isinstance(v, (int, float)) else None


def summary_rows(run: Run, data: Any, models: int) -> list[tuple[str, str, float | None]]:
  """(case, metric, value) lines of the markdown table for one run's output."""
  out: list[tuple[str, str, float | None]] = []
  if run.row == 'render':
    for r in data:
      case = f"{r['height']}x{r['width']}, batch {r['batch']}"
      for key, metric in (('new_img_s', 'JAX renderer images/s'), ('opengl_fps', 'OpenGL frames/s')):
        if r.get(key) is not None:
          out.append((case, metric, r[key]))
  elif run.row == 'infer':
    if 'latency' in data:
      out.append(('batch 1', 'query latency ms (median)', data['latency']['median_ms']))
    for r in data.get('eval', []):
      mode = 'temporal ensemble' if r['mode'] == 'te' else 'open loop'
      renderer = '' if r.get('renderer', 'new') == 'new' else f", {r['renderer']} renderer"
      out.append((f"{r['num_envs']} envs, {mode}{renderer}", 'eval env-steps/s', r['env_steps_per_s']))
  elif run.row == 'train':
    n = 1 if run.name == 'train_1' else models
    for r in data:
      case = f"{n} model{'s' if n > 1 else ''}, {r.get('dtype')}, batch {int(float(r.get('batch', 0)))}"
      if r.get('oom'):
        out.append((case, 'out of memory', None))
        continue
      out.append((case, 'samples/s', _num(r.get('samples/s'))))
      out.append((case, 'step ms', _num(r.get('step_ms'))))
      if _num(r.get('MFU%')) is not None:
        out.append((case, 'MFU %', _num(r.get('MFU%'))))
  elif run.row == 'collect':
    for r in data:
      case = f"{r['engine']}, batch {r['batch']}"
      out.append((case, 'demos/s', r['demos_per_s']))
      out.append((case, 'physics steps/s', r['physics_steps_per_s']))
  elif run.row == 'data':
    for r in data:
      case = f"{r['format']}, {r['cameras']} cam {r['image_size']}, {r['workers']} workers"
      out.append((case, 'samples/s', r['samples_per_s']))
      step = _num(r.get('step_samples_per_s'))
      if step:
        out.append((case, 'pipeline / train step', r['samples_per_s'] / step))
  return out


def _fmt(v: float | None) -> str:
  if v is None:
    return '-'
  if abs(v) >= 1e6:
    return f'{v:.3e}'
  return f'{v:.1f}' if abs(v) >= 100 else f'{v:.3g}'


def _tail(path: str, n: int = 15) -> str:
  with open(path, errors='replace') as f:
    lines = [l.rsplit('\r', 1)[-1] for l in f.read().splitlines()]
  return '\n'.join(lines[-n:])


def run_one(run: Run, argv: list[str], out: str, timeout_s: float, log: Callable[[str], None]) -> dict:
  """Runs one benchmark process; returns its record (status, exit, seconds, data or error)."""
  json_path = os.path.join(out, f'{run.name}.json')
  log_path = os.path.join(out, f'{run.name}.log')
  if os.path.exists(json_path):
    os.remove(json_path)  # a stale file of an earlier call must not pass for this run's output
  cmd = [sys.executable, '-m', 'experiments.bench', run.bench, *argv]
  if run.json_flag:
    cmd.append(f'{run.json_flag}={json_path}')
  log(f'{run.name}: {shlex.join(cmd)}')
  t0 = time.time()
  rec: dict[str, Any] = {'run': run.name, 'row': run.row, 'command': shlex.join(cmd)}
  with open(log_path, 'w') as f:
    try:
      rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s, check=False).returncode
    except subprocess.TimeoutExpired:
      rc = None
  rec['seconds'] = time.time() - t0
  rec['exit'] = rc
  try:
    if rc != 0:
      raise RuntimeError('timed out' if rc is None else f'exit {rc}')
    if run.json_flag:
      with open(json_path) as f:
        data = json.load(f)
    else:
      with open(log_path, errors='replace') as f:
        data = parse_train_table(f.read())
      if not data:
        raise RuntimeError('no table rows in its output')
    rec.update(status='ok', data=data)
  except (RuntimeError, OSError, ValueError) as e:
    rec.update(status='failed', error=f'{e}: ' + _tail(log_path))
  log(
    f'{run.name}: {rec["status"]} in {rec["seconds"]:.1f} s'
    + ('' if rec['status'] == 'ok' else f' ({rec["error"][:300]})')
  )
  return rec


def error_line(text: str) -> str:
  """The line of a log tail that says what went wrong: the last `XxxError: ...` or `error: ...` line
  (a traceback's own message), else the last line."""
  lines = [l.strip() for l in text.strip().splitlines() if l.strip()]
  hits = [l for l in lines if re.match(r'^(error: |[\w.]*(Error|Exception)\b)', l)]
  return (hits or lines or [''])[-1]


def markdown(records: list[dict], backend: str, models: int) -> str:
  """The one table of bench.md: a line per (run, case, metric); a failed run is one line with its error."""
  lines = [
    f'# act-jax performance rows ({backend} backend sizes)',
    '',
    '| run | case | metric | value |',
    '|---|---|---|---|',
  ]
  by_name = {r.name: r for r in runs(models)}
  for rec in records:
    if rec['status'] != 'ok':
      last = error_line(rec['error'])
      lines.append(
        f"| {rec['run']} | failed ({rec['error'].split(':')[0]}) | {last.replace('|', '/')[:200]} | |"
      )
      continue
    for case, metric, value in summary_rows(by_name[rec['run']], rec['data'], models):
      lines.append(f"| {rec['run']} | {case} | {metric} | {_fmt(value)} |")
  lines += ['', '| run | status | seconds | command |', '|---|---|---|---|']
  for rec in records:
    lines.append(f"| {rec['run']} | {rec['status']} | {rec['seconds']:.1f} | `{rec['command']}` |")
  return '\n'.join(lines) + '\n'


def main(argv: list[str]) -> int:
  cli.no_positional(argv)
  f = flags.FLAGS
  bad = [r for r in f.rows if r not in ROWS]
  if bad:
    raise ValueError(f'--rows takes {", ".join(ROWS)}; got {bad}.')
  if f.models < 2:
    raise ValueError(f'--models must be >= 2 (the train_N run), got {f.models}.')
  selected = [r for r in runs(f.models) if r.row in f.rows]
  extra = parse_extra(f.extra, [r.name for r in runs(f.models)])
  backend = probe_backend() if f.backend == 'auto' else f.backend
  sizes = 'cpu' if backend == 'cpu' else 'gpu'
  os.makedirs(f.out, exist_ok=True)
  log = lambda m: print(f'[bench all] {m}', flush=True)
  log(f'backend {backend}: {sizes.upper()} sizes; runs {", ".join(r.name for r in selected)}')
  records = []
  for i, run in enumerate(selected, 1):
    log(f'run {i} of {len(selected)}')
    args = [*(run.cpu if sizes == 'cpu' else run.gpu), *extra.get(run.name, [])]
    records.append(run_one(run, args, f.out, f.timeout_s, log))
    summary = {'backend': backend, 'sizes': sizes, 'models': f.models, 'runs': records}
    write_json_atomic(os.path.join(f.out, 'bench.json'), summary)
    write_text_atomic(os.path.join(f.out, 'bench.md'), markdown(records, backend, f.models))
  with open(os.path.join(f.out, 'bench.md')) as fh:
    print(fh.read(), flush=True)
  return 0 if all(r['status'] == 'ok' for r in records) else 1
