"""Registry of the MJX ALOHA environments by name: `make(task, control, **overrides)`."""

from __future__ import annotations

import difflib
import functools
import numbers

from envs_mjx import constants as c
from envs_mjx import env as env_lib
from envs_mjx.env import AlohaEnv


def make(task: str, control: str = "joint", **overrides) -> AlohaEnv:
  """The env for `task` ('transfer_cube' or 'insertion') in `control` mode ('joint' or 'ee'), with any
  field of `env.default_config()` overridden (e.g. `episode_len=200`); one instance per setting."""
  c.check_task(task)
  if control not in c.CONTROL_MODES:
    raise ValueError(f"unknown control mode {control!r}: choose one of {', '.join(c.CONTROL_MODES)}")
  known = env_lib.default_config()
  for key, value in overrides.items():
    if key not in known:
      hint = difflib.get_close_matches(key, list(known), n=1)
      raise ValueError(
        f"unknown env setting {key!r}"
        + (f" (did you mean {hint[0]!r}?)" if hint else "")
        + f"; the settings are {', '.join(sorted(known))}"
      )
    if isinstance(known[key], int) and (not isinstance(value, numbers.Integral) or value < 1):
      raise ValueError(f"env setting {key} must be an integer >= 1, got {value!r}")
  return _make(task, control, tuple(sorted(overrides.items())))


@functools.lru_cache(maxsize=None)
def _make(task: str, control: str, overrides: tuple) -> AlohaEnv:
  config = env_lib.default_config()
  config.update({k: int(v) for k, v in overrides})
  return AlohaEnv(task, control, config)


def names() -> tuple[str, ...]:
  return c.TASKS
