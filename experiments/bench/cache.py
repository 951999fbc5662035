"""What the persistent compilation cache saves: one command run with the cache off, cold and warm.

  python -m experiments.bench cache --cmd="experiments.eval --workdir=W --num_envs=4 --episode_len=30 \
      --out={run}/eval"
  python -m experiments.bench cache --cmd="experiments.train --dataset=D --workdir={run}/w \
      --config=experiments/configs/tiny.py --config.num_steps=20"

`--cmd` is a module of this project and its flags, run as `python -m` in a fresh process three times,
the cache chosen through $ACT_JAX_COMPILATION_CACHE (which every command line reads): off (`none`, the
baseline), cold (an empty cache directory, filled by that run) and warm (the same directory again).
`{run}` in --cmd becomes a fresh folder per run, for commands that would otherwise resume from the
previous run's output or overwrite the user's: an `experiments.eval` command without `--out` gets
`--out={run}/eval`, so the bench never writes into the checkpoint's own eval/ folder. Prints wall
seconds per run, and the compile seconds where the command writes a results.json with timing under
its run folder or --out (experiments.eval), with each run's ratio to the baseline.
"""

from __future__ import annotations

import glob
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time

from absl import flags

from experiments.lib import cli
from act_jax.atomic_io import write_json_atomic

MODES = ('off', 'cold', 'warm')


def _compile_s(out_dirs: list[str], since: float) -> float | None:
  """compile_s of the newest results.json written under `out_dirs` after `since` (epoch s), if any."""
  found = []
  for d in out_dirs:
    found += glob.glob(os.path.join(d, '**', 'results.json'), recursive=True)
  found = [p for p in found if os.path.getmtime(p) >= since]
  if not found:
    return None
  with open(max(found, key=os.path.getmtime)) as f:
    return json.load(f).get('timing', {}).get('compile_s')


def command_argv(cmd: str, run_dir: str) -> list[str]:
  """`python -m cmd` with {run} = run_dir; an evaluation without --out writes under run_dir."""
  argv = [sys.executable, '-m', *shlex.split(cmd.replace('{run}', run_dir))]
  if argv[2] == 'experiments.eval' and not any(a == '--out' or a.startswith('--out=') for a in argv):
    argv.append(f'--out={os.path.join(run_dir, "eval")}')
  return argv


def run_modes(cmd: str, work: str, *, timeout_s: float = 3600) -> list[dict]:
  """Runs `python -m cmd` with the cache off, cold and warm; returns one row per mode."""
  cache = os.path.join(work, 'xla_cache')
  rows = []
  for mode in MODES:
    run_dir = os.path.join(work, f'run_{mode}')
    os.makedirs(run_dir)
    argv = command_argv(cmd, run_dir)
    env = dict(os.environ, ACT_JAX_COMPILATION_CACHE='none' if mode == 'off' else cache)
    env.pop('JAX_COMPILATION_CACHE_DIR', None)
    since, t = time.time(), time.perf_counter()
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - t
    if r.returncode != 0:
      raise RuntimeError(
        f'bench cache: {shlex.join(argv)} ({mode}) exited {r.returncode}:\n{r.stderr[-3000:]}'
      )
    out_dirs = [run_dir] + [a.split('=', 1)[1] for a in argv if a.startswith('--out=')]
    entries = len(os.listdir(cache)) if os.path.isdir(cache) else 0
    rows.append(
      {'mode': mode, 'wall_s': wall, 'compile_s': _compile_s(out_dirs, since), 'cache_entries': entries}
    )
    print(f'  cache {mode}: {wall:.1f} s, {entries} cache entries', flush=True)
  base = rows[0]
  for row in rows:
    row['x_wall_vs_off'] = row['wall_s'] / base['wall_s']
    if row['compile_s'] is not None and base['compile_s']:
      row['x_compile_vs_off'] = row['compile_s'] / base['compile_s']
  return rows


def format_table(rows: list[dict]) -> str:
  lines = ['| cache | wall s | x off | compile s | x off | cache entries |', '|---|---|---|---|---|---|']
  for r in rows:
    comp = '' if r['compile_s'] is None else f"{r['compile_s']:.1f}"
    xc = f"{r['x_compile_vs_off']:.2f}" if 'x_compile_vs_off' in r else ''
    lines.append(
      f"| {r['mode']} | {r['wall_s']:.1f} | {r['x_wall_vs_off']:.2f} | {comp} | {xc} | {r['cache_entries']} |"
    )
  return '\n'.join(lines)


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string(
    'cmd', None, 'module and flags to run with python -m; {run} = a fresh folder per run', required=True
  )
  flags.DEFINE_string('work', None, 'folder for the runs and the cache (default: a temp dir)')
  flags.DEFINE_string('json', None, 'also write the rows to this JSON file')


def main(argv: list[str]) -> list[dict]:
  cli.no_positional(argv)
  args = flags.FLAGS
  if not args.cmd.strip() or args.cmd.strip().startswith('-'):
    raise ValueError('--cmd needs a module first, e.g. --cmd="experiments.eval --workdir=W"')
  work = args.work or tempfile.mkdtemp(prefix='bench_cache_')
  if os.path.isdir(work) and os.listdir(work):
    raise ValueError(
      f'{work} is not empty (a cache or runs of an earlier bench); pass an empty or new --work folder'
    )
  rows = run_modes(args.cmd, work)
  print(f'python -m {args.cmd}')
  print(format_table(rows))
  if args.json:
    write_json_atomic(args.json, {'cmd': args.cmd, 'rows': rows})
  return rows


if __name__ == '__main__':
  cli.run(main, define_flags)
