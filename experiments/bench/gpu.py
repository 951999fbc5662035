"""The GPU-efficiency rows in one time-boxed command: a table of what matters most per GPU minute.

  python -m experiments.bench gpu --out=DIR [--rows=multi,eval,render,latency] [--budget_s=510]
      [--backend=auto] [--extra='multi=--num_models=3,8']

Runs, each as its own process (experiments.bench NAME, like `bench all`), in this order:
  multi    N models in one training program by every implementation (act_jax.multi_model.MULTI_IMPLS)
           against N separate programs, paper config, batch 8, fp32 (TF32): bench train --num_models
  eval     closed-loop evaluation with the temporal ensemble at 1,000 envs in one group, 100 control
           steps, culled renderer: env-steps/s and compile s (bench infer, eval part)
  render   the culled renderer, top camera, batch 256 at 480x640 and 240x320: images/s (bench render)
  latency  one policy query at batch 1, paper model, 480x640: median ms (bench infer, latency part)
and prints one table, the device named in its title, with each row's target beside it. --budget_s
bounds the whole command: each run's timeout is what is left minus the shares (SHARES) of the rows
after it, at least its own share, and a run that would get less than --min_run_s is reported as not
run, so the command ends inside one time-limited call with every finished row written. DIR/gpu.md (the table) and DIR/gpu.json (every run's record) are
rewritten after every run; DIR/<run>.log holds each run's output. On a CPU backend the runs take
small sizes (a smoke test of the command, not a measurement). Exit 0 when every row ran, 1 otherwise.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

from absl import flags

from experiments.lib import cli
from act_jax.atomic_io import write_json_atomic, write_text_atomic
from experiments.bench import all as bench_all

ROWS = ('multi', 'eval', 'render', 'latency')
_PAPER_TINY = ('--hidden_dim=32', '--dim_feedforward=64', '--nheads=4', '--enc_layers=1', '--chunk_size=5')
RUNS = {
  'multi': bench_all.Run(
    'multi',
    'multi',
    'train',
    ('--config=paper', '--num_models=3', '--batches=8', '--dtypes=float32', '--steps=5',
     '--multi_impls=conv_loop,vmap,unroll'),
    ('--config=tiny', '--num_models=2', '--batches=2', '--dtypes=float32', '--steps=1', '--height=32',
     '--width=32', '--set=model.hidden_dim=16', '--set=model.dim_feedforward=32', '--set=model.chunk_size=4',
     '--multi_impls=vmap,unroll'),
  ),
  'eval': bench_all.Run(
    'eval',
    'infer',
    'infer',
    ('--skip=latency,ensemble,step', '--eval_envs=1000', '--group_size=1000', '--eval_episode_len=100',
     '--modes=te', '--renderers=new'),
    ('--skip=latency,ensemble,step', '--eval_envs=2', '--group_size=2', '--eval_episode_len=5', '--modes=te',
     '--renderers=new', *_PAPER_TINY, '--image_size=32x40'),
  ),
  'render': bench_all.Run(
    'render',
    'render',
    'render',
    ('--sizes=480x640,240x320', '--batches=256', '--renderers=new', '--gl_frames=0'),
    ('--sizes=24x32', '--batches=2', '--renderers=new', '--gl_frames=0', '--repeats=1'),
  ),
  'latency': bench_all.Run(
    'latency',
    'infer',
    'infer',
    ('--skip=ensemble,step,eval', '--latency_iters=50'),
    ('--skip=ensemble,step,eval', '--latency_iters=3', *_PAPER_TINY, '--image_size=32x40'),
  ),
}  # fmt: skip
# Each row's share of --budget_s: a row may run as long as the budget left minus the shares of the rows
# after it (never less than its own share), so a slow compile cannot leave the later rows no time,
# and what an early row leaves unused goes to the next. Sized from one H200's times: the 3-model
# program compiles in about 117 s per implementation, the 1,000-env evaluation in about 127 s.
SHARES = {'multi': 0.42, 'eval': 0.36, 'render': 0.11, 'latency': 0.11}
# (row, what, target) of the table; the values come from summary()
TARGETS = {
  'multi': '3 models <= 1.5x one model\'s step, and faster than 3 separate programs',
  'eval': '>= 10,000 env-steps/s, compile <= 60 s',
  'render': '>= 20,000 images/s at 480x640',
  'latency': '<= 1 ms',
}


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('out', None, 'output folder (gpu.md, gpu.json, one log per run)', required=True)
  flags.DEFINE_list('rows', list(ROWS), f'which rows, in this order: comma list of {", ".join(ROWS)}')
  flags.DEFINE_enum('backend', 'auto', ['auto', 'gpu', 'cpu'], 'sizes: GPU or small CPU ones (auto: ask JAX)')
  flags.DEFINE_float('budget_s', 510.0, 'seconds the whole command may take (each run: what is left)')
  flags.DEFINE_float('min_run_s', 45.0, 'a run with less than this left is not started')
  flags.DEFINE_multi_string('extra', [], 'RUN=FLAGS: flags appended to one run (repeatable)')


def allowed_s(rows: list[str], i: int, left: float, budget_s: float) -> float:
  """Seconds row ROWS[i] may run with LEFT of BUDGET_S left: LEFT minus the shares of the rows after
  it, at least its own share, at most LEFT (shares: SHARES, normalised over ROWS)."""
  total = sum(SHARES[r] for r in rows)
  reserved = sum(SHARES[r] for r in rows[i + 1 :]) / total * budget_s
  return min(left, max(SHARES[rows[i]] / total * budget_s, left - reserved))


def device_name() -> str:
  """The accelerator's name as JAX reports it, asked in a subprocess (this process never holds it)."""
  r = subprocess.run(
    [sys.executable, '-c', 'import jax; d = jax.devices()[0]; print(d.platform, d.device_kind)'],
    capture_output=True,
    text=True,
    timeout=600,
    check=False,
  )
  return r.stdout.strip().splitlines()[-1] if r.returncode == 0 and r.stdout.strip() else 'unknown device'


def summary(name: str, data: Any) -> str:
  """The 'now' cell of one row from its run's output."""
  if name == 'multi':
    cells = []
    for r in data:  # bench train's --json rows (seconds)
      if not cells or cells[-1][0] != (r['dtype'], r['batch']):
        cells.append(
          (
            (r['dtype'], r['batch']),
            [f"{r['dtype']} batch {r['batch']}: one model {1e3 * r['t_one']:.1f} ms"],
          )
        )
      cells[-1][1].append(
        f"N={r['n']} {r['impl']} {1e3 * r['t_multi']:.1f} ms ({r['t_multi'] / r['t_one']:.2f}x one; "
        f"{1e3 * r['t_separate']:.1f} ms as separate programs; compile {r['compile_s']:.0f} s)"
      )
    return '; '.join(c for _, group in cells for c in group)
  if name == 'eval':
    return '; '.join(
      f"{r['num_envs']} envs {r['mode']}: {r['env_steps_per_s']:,.0f} env-steps/s, compile {r['compile_s']:.1f} s"
      for r in data.get('eval', [])
    )
  if name == 'render':
    return '; '.join(
      f"{r['height']}x{r['width']} batch {r['batch']}: {r['new_img_s']:,.0f} img/s" for r in data
    )
  if name == 'latency':
    lat = data.get('latency', {})
    return f"median {lat.get('median_ms', float('nan')):.2f} ms (min {lat.get('min_ms', float('nan')):.2f})"
  raise ValueError(name)


def markdown(records: list[dict], device: str, sizes: str) -> str:
  lines = [
    f'# act-jax GPU-efficiency rows on {device} ({sizes} sizes)',
    '',
    '| row | now | target |',
    '|---|---|---|',
  ]
  for rec in records:
    if rec['status'] in ('ok', 'partial'):
      now = summary(rec['run'], rec['data']) + (
        ' (stopped at the budget)' if rec['status'] == 'partial' else ''
      )
    elif rec['status'] == 'not run':
      now = f"not run: {rec['error']}"
    else:
      now = f"failed: {bench_all.error_line(rec['error'])[:200]}"
    lines.append(f"| {rec['run']} | {now.replace('|', '/')} | {TARGETS[rec['run']]} |")
  lines += ['', '| row | status | seconds | command |', '|---|---|---|---|']
  lines += [
    f"| {r['run']} | {r['status']} | {r['seconds']:.1f} | `{r.get('command', '')}` |" for r in records
  ]
  return '\n'.join(lines) + '\n'


def main(argv: list[str]) -> int:
  cli.no_positional(argv)
  f = flags.FLAGS
  t0 = time.time()
  bad = [r for r in f.rows if r not in ROWS]
  if bad or not f.rows:
    raise ValueError(f'--rows takes a comma list of {", ".join(ROWS)}; got {f.rows}.')
  if f.budget_s <= 0 or f.min_run_s <= 0:
    raise ValueError(f'--budget_s and --min_run_s must be > 0, got {f.budget_s} and {f.min_run_s}.')
  extra = bench_all.parse_extra(f.extra, list(ROWS))
  backend = bench_all.probe_backend() if f.backend == 'auto' else f.backend
  sizes = 'cpu' if backend == 'cpu' else 'gpu'
  device = device_name()
  os.makedirs(f.out, exist_ok=True)
  log = lambda m: print(f'[bench gpu] {m}', flush=True)
  log(f'{device}: {sizes.upper()} sizes; rows {", ".join(f.rows)}; budget {f.budget_s:.0f} s')
  records: list[dict] = []
  for i, name in enumerate(f.rows):
    run = RUNS[name]
    left = f.budget_s - (time.time() - t0)
    allowed = allowed_s(f.rows, i, left, f.budget_s)
    if allowed < f.min_run_s:
      records.append(dict(run=name, status='not run', seconds=0.0, error=f'{left:.0f} s of the budget left'))
    else:
      args = [*(run.cpu if sizes == 'cpu' else run.gpu), *extra.get(name, [])]
      rec = bench_all.run_one(run, args, f.out, allowed, log)
      partial = os.path.join(f.out, f'{name}.json')
      if rec['status'] != 'ok' and name == 'multi' and os.path.exists(partial):
        with open(partial) as fh:  # bench train writes each row as it is measured: keep what finished
          rec.update(status='partial', data=json.load(fh))
      records.append(rec)
    write_json_atomic(os.path.join(f.out, 'gpu.json'), {'device': device, 'sizes': sizes, 'runs': records})
    write_text_atomic(os.path.join(f.out, 'gpu.md'), markdown(records, device, sizes))
  with open(os.path.join(f.out, 'gpu.md')) as fh:
    print(fh.read(), flush=True)
  return 0 if all(r['status'] == 'ok' for r in records) else 1
