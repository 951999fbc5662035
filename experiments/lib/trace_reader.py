"""Reading a JAX profiler trace: kernel and category totals of the device timelines.

A `jax.profiler.trace(DIR)` log folder (or a `*.trace.json.gz` file in it) holds the trace's device
timelines (processes named `/device:...`, one per GPU), with one event per kernel launch. This sums
their durations by kernel name and by category (convolution, matmul, XLA fusion, copy, ...), so that
a benchmark row's MFU can be read against what the device actually ran. Used by
`python -m experiments.analysis.profile_trace` and `python -m experiments.bench train --profile=DIR`.
"""

from __future__ import annotations

import glob
import gzip
import json
import os
import re
from typing import Any

# First match wins. Kernel names are cuDNN/cuBLAS/CUTLASS/XLA symbols; the patterns cover the
# families these libraries use on Ampere/Hopper.
CATEGORIES = (
  (
    'convolution',
    re.compile(
      r'conv|cudnn|implicit_gemm|xmma_fprop|xmma_dgrad|xmma_wgrad|'
      r'fprop|dgrad|wgrad|winograd',
      re.I,
    ),
  ),
  ('matmul', re.compile(r'gemm|cublas|cutlass|nvjet|sm\d+_xmma|triton_gemm|dot', re.I)),
  ('copy/transpose', re.compile(r'memcpy|memset|copy|transpose', re.I)),
  ('reduction', re.compile(r'reduce|reduction', re.I)),
  ('xla fusion', re.compile(r'fusion|loop_|input_|wrapped_', re.I)),
)


_DERIVED_LINES = ('XLA Modules', 'XLA Ops', 'Steps', 'Framework', 'Source', 'TensorFlow')


def category(name: str) -> str:
  for cat, pat in CATEGORIES:
    if pat.search(name):
      return cat
  return 'other'


def find_trace(path: str) -> str:
  """The newest `*.trace.json.gz` under a profiler log folder (or `path` itself if it is one)."""
  if os.path.isfile(path):
    return path
  found = glob.glob(os.path.join(path, '**', '*.trace.json.gz'), recursive=True)
  if not found:
    raise FileNotFoundError(
      f'no *.trace.json.gz under {path!r}: pass the folder given to '
      'jax.profiler.trace (or bench train --profile).'
    )
  return max(found, key=os.path.getmtime)


def load_events(path: str) -> dict[str, Any]:
  with gzip.open(find_trace(path), 'rt') as f:
    return json.load(f)


def kernel_table(trace: dict[str, Any], device_prefix: str = '/device:') -> list[dict[str, Any]]:
  """Per kernel name on the device timelines: total_us, calls, category; longest first.

  Only complete events ('ph' == 'X') of processes whose name starts with `device_prefix` count, so
  host-side work (Python, dispatch) is left out, and only the stream lines of those processes, so a
  kernel is not counted again on the derived per-module and per-op lines.
  """
  procs, threads = {}, {}
  for e in trace.get('traceEvents', []):
    if e.get('ph') == 'M' and e.get('name') == 'process_name':
      procs[e['pid']] = e.get('args', {}).get('name', '')
    elif e.get('ph') == 'M' and e.get('name') == 'thread_name':
      threads[(e['pid'], e.get('tid'))] = e.get('args', {}).get('name', '')
  dev = {pid for pid, n in procs.items() if n.startswith(device_prefix)}
  if not dev:
    raise ValueError(
      f'the trace has no device timeline (no process named {device_prefix}...): '
      f'processes are {sorted(set(procs.values()))}. Profile on an accelerator.'
    )
  # GPU traces put each kernel on its stream's line ('Stream #N(...)') and repeat the same time on
  # derived lines ('XLA Modules', 'XLA Ops', 'Steps', ...): keep the stream lines where there are any.
  dev_threads = {k: n for k, n in threads.items() if k[0] in dev}
  streams = {k for k, n in dev_threads.items() if n.startswith('Stream')}
  rows: dict[str, dict[str, Any]] = {}
  for e in trace['traceEvents']:
    if e.get('ph') != 'X' or e.get('pid') not in dev:
      continue
    key = (e['pid'], e.get('tid'))
    if streams and key not in streams:
      continue
    if not streams and dev_threads.get(key, '').startswith(_DERIVED_LINES):
      continue
    name = e.get('name', '?')
    r = rows.setdefault(name, dict(name=name, category=category(name), total_us=0.0, calls=0))
    r['total_us'] += float(e.get('dur', 0.0))
    r['calls'] += 1
  return sorted(rows.values(), key=lambda r: -r['total_us'])


def category_table(kernels: list[dict[str, Any]]) -> list[dict[str, Any]]:
  """Totals by category with their share of all device kernel time; largest first."""
  total = sum(k['total_us'] for k in kernels) or 1.0
  cats: dict[str, dict[str, Any]] = {}
  for k in kernels:
    c = cats.setdefault(k['category'], dict(category=k['category'], total_us=0.0, calls=0))
    c['total_us'] += k['total_us']
    c['calls'] += k['calls']
  out = sorted(cats.values(), key=lambda c: -c['total_us'])
  for c in out:
    c['share'] = c['total_us'] / total
  return out


def format_tables(kernels: list[dict[str, Any]], top: int = 20, steps: int = 1) -> str:
  """Category and top-kernel tables, times per step (`steps` = how many steps the trace holds)."""
  total = sum(k['total_us'] for k in kernels)
  lines = [
    f'device kernel time {total / 1e3 / steps:.2f} ms per step ({steps} step(s) traced)',
    f'{"category":16} {"ms/step":>8} {"share":>6} {"calls/step":>10}',
  ]
  for c in category_table(kernels):
    lines.append(
      f'{c["category"]:16} {c["total_us"] / 1e3 / steps:8.2f} {100 * c["share"]:5.1f}% '
      f'{c["calls"] / steps:10.1f}'
    )
  lines.append(f'{"top kernels":60} {"ms/step":>8} {"share":>6} {"calls":>6}  category')
  for k in kernels[:top]:
    n = k['name'] if len(k['name']) <= 60 else k['name'][:57] + '...'
    lines.append(
      f'{n:60} {k["total_us"] / 1e3 / steps:8.3f} {100 * k["total_us"] / (total or 1):5.1f}% '
      f'{k["calls"]:6d}  {k["category"]}'
    )
  return '\n'.join(lines)
