"""Timing helpers shared by the benchmarks under experiments/bench/."""

from __future__ import annotations


def time_back_to_back(fn, args, calls: int) -> float:
  """Seconds per call of `calls` calls queued back to back after one warm-up call, as a training loop
  runs them (JAX dispatches asynchronously, so each call's dispatch overlaps the previous one's work)."""
  import time  # pylint: disable=import-outside-toplevel
  import jax  # pylint: disable=import-outside-toplevel

  jax.block_until_ready(fn(*args))
  t = time.perf_counter()
  outs = [fn(*args) for _ in range(calls)]
  jax.block_until_ready(outs)
  return (time.perf_counter() - t) / calls


def device_counts(n: int) -> list[int]:
  """1, 2, 4, ... up to n, and n itself: the device counts a scaling benchmark measures."""
  if n < 1:
    raise ValueError(f"--devices must be >= 1, got {n}")
  counts, k = [], 1
  while k < n:
    counts.append(k)
    k *= 2
  return counts + [n]


def scaling_efficiency(throughput: float, n: int, one_device_throughput: float) -> float:
  """throughput / (n x one-device throughput)."""
  return throughput / (n * one_device_throughput)
