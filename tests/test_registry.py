"""envs_mjx.registry: the env takes its config, one instance per setting, bad settings are one clear error."""

import pytest

from envs_mjx import constants as c
from envs_mjx import registry


def test_defaults_are_the_originals_and_overrides_reach_the_env():
  env = registry.make("transfer_cube")
  assert (env.config.episode_len, env.config.n_substeps) == (c.EPISODE_LEN, c.N_SUBSTEPS) == (400, 10)
  short = registry.make("transfer_cube", "joint", episode_len=60)
  assert short.config.episode_len == 60 and short.config.n_substeps == 10
  assert registry.make("transfer_cube", "joint", episode_len=60) is short  # cached per setting
  assert registry.make("transfer_cube") is env and short is not env
  assert registry.make("transfer_cube", "ee").action_size == 16


def test_bad_settings_are_one_clear_error():
  with pytest.raises(ValueError, match="did you mean 'episode_len'"):
    registry.make("transfer_cube", episode_length=10)
  with pytest.raises(ValueError, match="n_substeps must be an integer >= 1"):
    registry.make("transfer_cube", n_substeps=0)
  with pytest.raises(ValueError, match="unknown control mode"):
    registry.make("transfer_cube", "torque")
  with pytest.raises(ValueError):
    registry.make("stack_blocks")
