"""Helpers shared by the benchmarks under experiments/bench/: timing, FLOP counting, device peaks."""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jax_core


def time_back_to_back(fn, args, calls: int) -> float:
  """Seconds per call of `calls` calls queued back to back after one warm-up call, as a training loop
  runs them (JAX dispatches asynchronously, so each call's dispatch overlaps the previous one's work)."""

  jax.block_until_ready(fn(*args))
  t = time.perf_counter()
  outs = [fn(*args) for _ in range(calls)]
  jax.block_until_ready(outs)
  return (time.perf_counter() - t) / calls


EXIT_STALLED = 3  # a watched stage stopped using CPU time (see StallWatchdog)


def _report_stall_and_exit(stage: str, seconds: float) -> None:
  print(
    f"error: no progress for {seconds:.0f} s while {stage} (the process used no CPU time): the "
    "program is stalled; rerun with a smaller batch",
    file=sys.stderr,
    flush=True,
  )
  os._exit(EXIT_STALLED)  # the stalled thread sits inside the runtime and cannot be interrupted


class StallWatchdog:
  """Detects a stage that hangs without working (the XLA:CPU deadlock of large CPU batches).

  A daemon thread samples the process's CPU time once a second; if `stall_s` seconds pass in which it
  grew by less than 5 % of one core, `on_stall(stage, seconds without progress)` runs once (by default an `error:` line
  and exit status 3). A busy compile or run keeps the CPU time growing, so it never fires for slow
  work, only for work that has stopped. `stage` names what is running, for the message.
  """

  def __init__(
    self,
    stall_s: float,
    on_stall: Callable[[str, float], None] = _report_stall_and_exit,
    period_s: float = 1.0,
  ):
    if stall_s <= 0:
      raise ValueError(f"stall_s must be positive, got {stall_s}")
    self.stall_s, self.on_stall, self.period_s = float(stall_s), on_stall, float(period_s)
    self.stage = "starting"
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._watch, daemon=True)

  def _watch(self) -> None:
    last_cpu, last_t = time.process_time(), time.monotonic()
    while not self._stop.wait(self.period_s):
      cpu, t = time.process_time(), time.monotonic()
      if cpu - last_cpu >= 0.05 * (t - last_t):
        last_cpu, last_t = cpu, t
      elif t - last_t >= self.stall_s:
        self.on_stall(self.stage, t - last_t)
        return

  def __enter__(self) -> "StallWatchdog":
    self._thread.start()
    return self

  def __exit__(self, *exc) -> None:
    self._stop.set()
    self._thread.join()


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


# peak dense FLOP/s by device kind (substring match, first hit wins): (bf16, tf32, fp32)
PEAK_FLOPS = (
  ('H100', (989e12, 494e12, 67e12)),  # H100 SXM, dense (no sparsity)
  ('H200', (989e12, 494e12, 67e12)),  # same GH100 compute as H100 SXM
  ('A100', (312e12, 156e12, 19.5e12)),
  ('V100', (125e12, 15.7e12, 15.7e12)),
  ('L4', (121e12, 60e12, 30.3e12)),
)
# --dtypes names -> float32 matmul/conv arithmetic (config.model.matmul_precision)
FP32_PRECISION = {'float32': 'tensorfloat32', 'float32-full': 'float32'}


def is_out_of_memory(e: BaseException) -> bool:
  """Whether an exception is the device running out of memory (XLA's or PyTorch's wording)."""
  msg = str(e)
  return 'RESOURCE_EXHAUSTED' in msg or 'out of memory' in msg.lower()


def peak_flops(device_kind: str, dtype: str, override_tflops: float | None) -> float | None:
  if override_tflops:
    return override_tflops * 1e12
  for key, (bf16, tf32, fp32) in PEAK_FLOPS:
    if key.lower() in device_kind.lower():
      return {'bfloat16': bf16, 'float32': tf32}.get(dtype, fp32)
  return None  # unknown device (e.g. CPU): MFU not reported unless --peak_tflops is given


def _eqn_flops(eqn) -> float:
  """2 x multiply-adds of one dot_general / conv_general_dilated equation (0 for anything else)."""

  name = eqn.primitive.name
  if name == 'dot_general':
    (lc, _), (lb, _) = eqn.params['dimension_numbers']
    lhs = eqn.invars[0].aval.shape
    contract = int(np.prod([lhs[d] for d in lc])) if lc else 1
    out = int(np.prod(eqn.outvars[0].aval.shape))
    return 2.0 * out * contract
  if name == 'conv_general_dilated':
    rhs = eqn.invars[1].aval.shape
    dn = eqn.params['dimension_numbers']
    out_feat = rhs[dn.rhs_spec[0]]
    per_out = int(np.prod(rhs)) // out_feat  # kernel window x input features / groups
    # a strided conv's input gradient dilates its input with zeros: only 1 / prod(dilation) of the
    # window's products touch real entries
    dil = float(np.prod(eqn.params.get('lhs_dilation') or (1,)))
    return 2.0 * int(np.prod(eqn.outvars[0].aval.shape)) * per_out / dil
  return 0.0


def jaxpr_flops(jaxpr) -> float:
  """Matmul + convolution FLOPs of a (closed) jaxpr, recursing into sub-jaxprs (scan bodies times
  their length)."""

  total = 0.0
  for eqn in getattr(jaxpr, 'jaxpr', jaxpr).eqns:
    total += _eqn_flops(eqn)
    mult = eqn.params.get('length', 1) if eqn.primitive.name == 'scan' else 1
    for v in eqn.params.values():
      subs = v if isinstance(v, (list, tuple)) else (v,)
      for sub in subs:
        if isinstance(sub, (jax_core.Jaxpr, jax_core.ClosedJaxpr)):
          total += mult * jaxpr_flops(sub)
  return total


def init_backbone(net: nn.Module, batch: int, height: int, width: int) -> tuple[dict, dict, jax.Array]:
  """(params, frozen collections, input) of a ResNet18 module on a fixed random float32 batch."""

  x = jax.random.normal(jax.random.PRNGKey(0), (batch, height, width, 3), jnp.float32)  # (B, H, W, 3)
  variables = net.init(jax.random.PRNGKey(1), x[:1])
  return variables['params'], {k: v for k, v in variables.items() if k != 'params'}, x
