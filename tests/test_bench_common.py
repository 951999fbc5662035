"""experiments/bench/common.py: the stall watchdog of the long benchmark stages."""

import threading
import time

import pytest

from experiments.lib import cli
from experiments.bench import collect as bench_collect
from experiments.bench import common


def _watch(work, stall_s=0.6):
  fired = threading.Event()
  seen = []

  def on_stall(stage, seconds):
    seen.append((stage, seconds))
    fired.set()

  with common.StallWatchdog(stall_s, on_stall=on_stall, period_s=0.05) as dog:
    dog.stage = "the watched stage"
    work(fired)
  return seen


def test_watchdog_fires_on_a_stage_that_uses_no_cpu():
  seen = _watch(lambda fired: fired.wait(10.0))
  assert len(seen) == 1
  stage, seconds = seen[0]
  assert stage == "the watched stage" and seconds >= 0.6


def test_watchdog_stays_quiet_while_the_stage_computes():
  def busy(_):
    end = time.monotonic() + 1.5  # 2.5x stall_s of work
    x = 0
    while time.monotonic() < end:
      x += sum(range(1000))

  assert _watch(busy) == []


def test_watchdog_refuses_a_non_positive_limit():
  with pytest.raises(ValueError, match="stall_s must be positive"):
    common.StallWatchdog(0.0)


def test_bench_collect_refuses_a_zero_cpu_chunk():
  r = cli.run_captured(bench_collect, ["--cpu_chunk=0"])
  assert r.returncode == 2
  assert r.stderr.strip().splitlines()[-1].startswith("error:") and "cpu_chunk" in r.stderr
