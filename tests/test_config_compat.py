"""act_jax.config_compat: the config files hold every default (an upgrade adds nothing to them); a config
saved before a key existed gets the value such a run used, and a policy loads from it."""

from __future__ import annotations

import importlib
import json

import pytest

from act_jax import config_compat

CONFIGS = ('paper', 'tiny', 'object_state', 'aloha_real', 'sim_3cam')


@pytest.mark.parametrize('name', CONFIGS)
def test_the_config_files_hold_every_key(name):
  config = importlib.import_module(f'experiments.configs.{name}').get_config()
  assert config_compat.missing_keys(config) == []
  assert config_compat.upgrade(config).to_dict() == config.to_dict()


def test_an_older_config_gets_what_older_runs_used_and_is_not_changed():
  config = importlib.import_module('experiments.configs.paper').get_config()
  saved = json.loads(json.dumps(config.to_dict(), default=list))
  for key in ('val_batch_size', 'dropout_rng_impl', 'num_models', 'multi_impl'):
    del saved[key]
  for key in ('matmul_precision', 'conv_impl', 'state_dim'):
    del saved['model'][key]
  del saved['data']['object_state']
  before = json.dumps(saved, sort_keys=True)
  up = config_compat.upgrade(saved)
  assert json.dumps(saved, sort_keys=True) == before  # the input is left as it was
  assert up.val_batch_size == saved['batch_size'] == 8 and up.num_models == 1 and up.multi_impl == 'auto'
  assert up.dropout_rng_impl == 'threefry' and up.data.object_state is False
  # what a run from before the field did, not today's default (the config files ask for TF32)
  assert up.model.matmul_precision == 'default' != config.model.matmul_precision
  assert up.model.conv_impl == 'auto' and up.model.state_dim == 14
  assert config_compat.missing_keys(up) == []
  model_only = config_compat.upgrade_model(config_compat.upgrade(saved).model)
  assert model_only.matmul_precision == 'default'


# writes a checkpoint and compiles a policy query: the integration tier
@pytest.mark.integration
def test_a_policy_loads_from_a_checkpoint_written_before_keys_existed(
  tmp_path, write_tiny_checkpoint, monkeypatch
):
  """A checkpoint whose saved config lacks model.matmul_precision, model.conv_impl and data.object_state
  (as a run from before those fields): load_policy fills them and the query runs."""
  import ml_collections  # noqa: PLC0415  (this test only)
  import numpy as np  # noqa: PLC0415

  from act_jax import checkpoint as ckpt_lib  # noqa: PLC0415
  from act_jax import policy as policy_lib  # noqa: PLC0415

  write_tiny_checkpoint(tmp_path)
  real = ckpt_lib.load_checkpoint

  def as_an_older_run(*a, **kw):
    ck = real(*a, **kw)
    saved = ck['config'].to_dict()
    del saved['model']['matmul_precision'], saved['model']['conv_impl'], saved['data']['object_state']
    return {**ck, 'config': ml_collections.ConfigDict(saved)}

  monkeypatch.setattr(ckpt_lib, 'load_checkpoint', as_an_older_run)
  pol = policy_lib.load_policy(str(tmp_path))
  assert pol.config.model.matmul_precision == 'default' and pol.object_state is False
  h, w = pol.image_size
  obs = {'qpos': np.zeros((1, 14), np.float32), 'images': np.zeros((1, len(pol.cameras), h, w, 3), np.uint8)}
  assert np.asarray(pol(obs)).shape == (1, pol.chunk_size, 14)
