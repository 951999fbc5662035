"""Collection benchmark: MJX batched demos vs the native C engine on all CPU cores, in one run.

  python -m experiments.bench collect --task=transfer_cube --batches=64,512,4096 [--devices=N]

The work per demo is the whole recipe: EE rollout (400 control steps x 10 physics steps) plus the
joint-space replay, i.e. 8,000 physics steps. Native MuJoCo runs the same demos with `mujoco.mj_step`,
one process per CPU core. Prints physics steps/s, demos/s and verified demos/s and the MJX/native ratio.

On the CPU backend MJX batches run as calls of at most `--cpu_chunk` envs (envs_mjx.constants.
CPU_MAX_BATCH): `--cpu_chunk=64 --batches=64` runs the 64-env program whole, the check of whether the
XLA:CPU deadlock that set that cap is still there. A watchdog stops the run with an `error:` line and
exit status 3 when the MJX stage uses no CPU time for `--stall_s` seconds (a hang, not slow work).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import platform
import time

import jax
import jax.numpy as jp
import numpy as np
from absl import flags

from act_jax import atomic_io
from envs_mjx import collect, native, scripted, tasks
from envs_mjx import constants as c
from experiments.lib import cli
from experiments.bench.common import StallWatchdog, device_counts, scaling_efficiency

PHYSICS_STEPS_PER_DEMO = 2 * c.EPISODE_LEN * c.N_SUBSTEPS  # EE rollout + joint replay
USABLE_CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def _worker_init():
  # native workers never touch the accelerator (JAX starts its backend lazily, after this)
  os.environ["JAX_PLATFORMS"] = "cpu"


def _native_worker(args):
  task, poses, ee_actions = args
  r = native.rollout(task, "ee", poses, ee_actions)
  joint = r["qpos"].copy()
  joint[:, 6], joint[:, 13] = ee_actions[:, 7], ee_actions[:, 15]
  j = native.rollout(task, "joint", poses, joint)
  return bool(tasks.strict_success(task, j["strict"]))


def _native_inputs(task, n, seed):
  keys = collect.episode_keys(seed, 0, n)
  pose_keys = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
  poses = jax.vmap(lambda k: tasks.sample_object_poses(task, k))(pose_keys)
  acts = jax.vmap(
    lambda p: jax.vmap(lambda t: scripted.ee_action(scripted.waypoints(task, p), t))(jp.arange(400.0))
  )(poses)
  return [(task, np.asarray(poses[i], np.float64), np.asarray(acts[i], np.float64)) for i in range(n)]


def bench_native(task: str, n: int, procs: int, seed: int = 0) -> dict:
  inputs = _native_inputs(task, n, seed)
  ctx = mp.get_context("spawn")
  with ctx.Pool(procs, initializer=_worker_init) as pool:
    pool.map(_native_worker, inputs[:procs])  # warm up imports in every worker
    t0 = time.perf_counter()
    ok = pool.map(_native_worker, inputs)
    dt = time.perf_counter() - t0
  return dict(
    engine=f"native C x{procs} procs",
    batch=n,
    seconds=dt,
    demos_per_s=n / dt,
    verified_per_s=sum(ok) / dt,
    physics_steps_per_s=n * PHYSICS_STEPS_PER_DEMO / dt,
    strict=sum(ok) / n,
  )


def bench_mjx(
  task: str,
  n: int,
  devices: int,
  seed: int = 0,
  cpu_chunk: int = c.CPU_MAX_BATCH,
  watchdog: StallWatchdog | None = None,
) -> dict:
  def stage(text):
    if watchdog is not None:
      watchdog.stage = text

  # collect_batch splits only one-device CPU batches (map_in_cpu_chunks)
  per_call = min(n, cpu_chunk) if jax.default_backend() == "cpu" and devices == 1 else n
  calls = f"calls of at most {per_call} envs" if per_call < n else "one program"
  print(f"MJX batch {n} as {calls}: compiling ...", flush=True)
  keys = collect.episode_keys(seed, 0, n)
  stage(f"compiling and running the first {n}-env batch")
  t0 = time.perf_counter()
  collect.collect_batch(task, keys, devices=devices, cpu_chunk=cpu_chunk)  # compile + first run
  t_first = time.perf_counter() - t0
  print(f"    first call incl. compilation {t_first:.1f} s; timing a second {n}-env batch ...", flush=True)
  keys = collect.episode_keys(seed + 1, 0, n)
  stage(f"running the timed {n}-env batch")
  t0 = time.perf_counter()
  out = collect.collect_batch(task, keys, devices=devices, cpu_chunk=cpu_chunk)
  dt = time.perf_counter() - t0
  ok = int(out["strict_success"].sum())
  return dict(
    engine=f"MJX {jax.devices()[0].platform} x{devices}",
    batch=n,
    cpu_chunk=per_call,
    seconds=dt,
    first_call_s=t_first,
    demos_per_s=n / dt,
    verified_per_s=ok / dt,
    physics_steps_per_s=n * PHYSICS_STEPS_PER_DEMO / dt,
    strict=ok / n,
  )


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_enum("task", "transfer_cube", list(c.TASKS), "task of the demos")
  flags.DEFINE_string("batches", "64,512", "comma-separated MJX batch sizes")
  flags.DEFINE_integer("native_demos", 0, "demos for the native baseline (0: 4 per core)")
  flags.DEFINE_integer("procs", USABLE_CORES, "native worker processes (default: all usable cores)")
  flags.DEFINE_integer(
    "devices",
    1,
    "measure on 1, 2, 4, ... and this many devices: each batch in --batches is then per "
    "device (global batch = batch x devices), with the scaling efficiency against 1 device",
  )
  flags.DEFINE_integer(
    "cpu_chunk",
    c.CPU_MAX_BATCH,
    "on the CPU backend, the most envs one MJX call runs (a larger batch runs as consecutive calls); "
    "set it to the batch to run the whole batch as one program",
    lower_bound=1,
  )
  flags.DEFINE_float(
    "stall_s",
    300.0,
    "stop with exit status 3 when an MJX stage uses no CPU time for this many seconds (0: never)",
    lower_bound=0.0,
  )
  flags.DEFINE_string("out", "", "optional JSON file for the results")


def main(argv: list[str]) -> None:
  cli.no_positional(argv)
  a = flags.FLAGS
  batches = [int(b) for b in a.batches.split(",") if b]

  print(
    f"machine: {platform.processor() or platform.machine()}, {USABLE_CORES} usable cores of "
    f"{os.cpu_count()}, "
    f"jax devices: {jax.devices()}"
  )
  rows = [bench_native(a.task, a.native_demos or 4 * a.procs, a.procs)]
  print(
    f"{'engine':28s} {'batch':>6s} {'time s':>8s} {'phys steps/s':>14s} {'demos/s':>9s} {'verified/s':>10s} "
    f"{'strict':>7s} {'x native':>8s}"
  )

  def show(r):
    ratio = r["physics_steps_per_s"] / rows[0]["physics_steps_per_s"]
    print(
      f"{r['engine']:28s} {r['batch']:6d} {r['seconds']:8.2f} {r['physics_steps_per_s']:14.3e} "
      f"{r['demos_per_s']:9.2f} {r['verified_per_s']:10.2f} {100 * r['strict']:6.1f}% {ratio:8.2f}",
      flush=True,
    )

  counts = device_counts(a.devices)
  if counts[-1] > jax.device_count():
    raise ValueError(f"--devices={a.devices} but only {jax.device_count()} devices are visible")
  show(rows[0])
  with StallWatchdog(a.stall_s) if a.stall_s else contextlib.nullcontext() as watchdog:
    for n in batches:
      one = None
      for d in counts:
        r = bench_mjx(a.task, n * d, d, cpu_chunk=a.cpu_chunk, watchdog=watchdog)
        one = r if one is None else one
        r["devices"] = d
        r["scaling_efficiency"] = scaling_efficiency(r["demos_per_s"], d, one["demos_per_s"])
        rows.append(r)
        show(r)
        if d > 1:
          print(f"    {d} devices: scaling efficiency {100 * r['scaling_efficiency']:.1f} %", flush=True)
  if a.out:
    atomic_io.write_json_atomic(a.out, rows, indent=2)


if __name__ == "__main__":
  cli.run(main, define_flags)
