"""Shared fixtures: expensive MJX collections are run once per session and reused by several tests."""

from __future__ import annotations

import os

import pytest

# The command lines keep JAX's compilation cache under ~/.cache by default; the tests (and the command
# lines they start as subprocesses, which inherit this) never write there. tests/test_compile_cache.py
# turns it on explicitly.
os.environ['ACT_JAX_COMPILATION_CACHE'] = 'none'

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
