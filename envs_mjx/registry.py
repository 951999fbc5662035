"""Registry of the MJX ALOHA environments by name."""

from __future__ import annotations

import functools

from envs_mjx import constants as c
from envs_mjx.env import AlohaEnv


@functools.lru_cache(maxsize=None)
def make(task: str, control: str = "joint") -> AlohaEnv:
  """The env for `task` ('transfer_cube' or 'insertion') in `control` mode ('joint' or 'ee'); cached."""
  c.check_task(task)
  if control not in c.CONTROL_MODES:
    raise ValueError(f"unknown control mode {control!r}: choose one of {', '.join(c.CONTROL_MODES)}")
  return AlohaEnv(task, control)


def names() -> tuple[str, ...]:
  return c.TASKS
