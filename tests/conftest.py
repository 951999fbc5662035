"""Shared fixtures: expensive MJX collections are run once per session and reused by several tests."""

from __future__ import annotations

import pytest

N_DEMOS = 64  # the demo count for the scripted success check


@pytest.fixture(scope="session")
def demos():
  """64 verified-or-not scripted demos per task from the batched MJX pipeline (seed 0)."""
  from envs_mjx import collect

  cache = {}

  def get(task: str):
    if task not in cache:
      cache[task] = collect.collect(task, 0, N_DEMOS)
    return cache[task]

  return get
