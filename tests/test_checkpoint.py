"""Orbax checkpoints: bit-identical restore, atomicity against killed saves, bad checkpoints."""

import os
import shutil

import jax
import numpy as np
import pytest

from act_jax import checkpoint as ckpt_lib
from act_jax import data as data_lib
from act_jax import train as train_lib
import test_train as tt  # stand-in model and config (tests only)


def _state(hidden=32, seed=0):
  cfg = tt.tiny_config()
  cfg.model.hidden_dim = hidden
  return cfg, tt.tiny_state(cfg, seed)


def _meta(cfg, **kw):
  st = data_lib.compute_norm_stats(tt.make_episodes(2))
  return dict(config=train_lib.config_to_json(cfg), norm_stats=st.to_dict(), **kw)


@pytest.fixture(scope='module')
def trained():
  """A state at step 3 with non-trivial params and Adam moments (host numpy, no train compile)."""
  cfg, state = _state()
  rng = np.random.default_rng(0)
  noisy = lambda t: jax.tree.map(
    lambda x: (
      np.asarray(x) + rng.normal(size=np.shape(x)).astype(np.asarray(x).dtype)
      if np.issubdtype(np.asarray(x).dtype, np.floating)
      else np.asarray(x)
    ),
    t,
  )
  return cfg, state.replace(step=np.int32(3), params=noisy(state.params), opt_state=noisy(state.opt_state))


def test_save_restore_bit_identical(tmp_path, trained):
  cfg, state = trained
  ck = ckpt_lib.Checkpointer(str(tmp_path))
  ck.save_latest(3, state, _meta(cfg, best_val_loss=1.5))
  ck.save_best(3, state, _meta(cfg, val_loss=1.5))
  ck.wait()
  _, fresh = _state(seed=9)
  restored, meta = ckpt_lib.Checkpointer(str(tmp_path)).restore_latest(fresh)
  assert int(restored.step) == 3 and meta['best_val_loss'] == 1.5
  jax.tree.map(np.testing.assert_array_equal, restored.params, state.params)
  jax.tree.map(np.testing.assert_array_equal, restored.opt_state, state.opt_state)
  loaded = ckpt_lib.load_checkpoint(str(tmp_path), 'best')  # no target (evaluation side)
  jax.tree.map(np.testing.assert_array_equal, loaded['params'], jax.device_get(state.params))
  assert loaded['step'] == 3 and loaded['config'].model.hidden_dim == 32
  np.testing.assert_array_equal(
    loaded['norm_stats'].qpos_std, np.asarray(meta['norm_stats']['qpos_std'], np.float32)
  )
  ck.close()


def test_half_written_save_leaves_last_good_checkpoint(tmp_path, trained):
  cfg, state = trained
  ck = ckpt_lib.Checkpointer(str(tmp_path), async_save=False)
  ck.save_latest(3, state, _meta(cfg))
  ck.close()
  # what a process killed during the step-7 save leaves behind: orbax's tmp directory
  tmp = tmp_path / 'checkpoints' / 'latest' / '7.orbax-checkpoint-tmp-1765580000000000'
  (tmp / 'state').mkdir(parents=True)
  (tmp / 'state' / 'manifest.ocdbt').write_bytes(b'\x00half written')
  ck2 = ckpt_lib.Checkpointer(str(tmp_path))
  assert ck2.latest_step() == 3
  restored, _ = ck2.restore_latest(_state(seed=5)[1])
  assert int(restored.step) == 3
  jax.tree.map(np.testing.assert_array_equal, restored.params, state.params)
  ck2.close()


def test_corrupt_checkpoint_clear_error(tmp_path, trained):
  cfg, state = trained
  ck = ckpt_lib.Checkpointer(str(tmp_path), async_save=False)
  ck.save_latest(3, state, _meta(cfg))
  ck.close()
  step_dir = tmp_path / 'checkpoints' / 'latest' / '3' / 'state'
  for root, _, files in os.walk(step_dir):
    for f in files:
      with open(os.path.join(root, f), 'wb') as fh:
        fh.write(b'garbage')
  with pytest.raises(ValueError, match='step 3.* is corrupt'):
    ckpt_lib.load_checkpoint(str(tmp_path), 'latest')  # evaluation refuses it
  with pytest.raises(ValueError, match='corrupt.*No intact checkpoint'):
    ckpt_lib.Checkpointer(str(tmp_path)).restore_latest(_state()[1])  # training sets it aside
  assert os.listdir(tmp_path / 'checkpoints' / 'corrupt') and not step_dir.exists()
  # A step without a checksum manifest (saved before manifests were kept) that orbax cannot read.
  ck = ckpt_lib.Checkpointer(str(tmp_path), async_save=False)
  ck.save_latest(3, state, _meta(cfg))
  ck.close()
  os.remove(tmp_path / 'checkpoints' / 'latest' / '3' / ckpt_lib.MANIFEST_NAME)
  shutil.rmtree(step_dir)
  with pytest.raises(ValueError, match='corrupt or incompatible'):
    ckpt_lib.load_checkpoint(str(tmp_path), 'latest')


def test_incompatible_config_clear_error(tmp_path, trained):
  cfg, state = trained
  ck = ckpt_lib.Checkpointer(str(tmp_path), async_save=False)
  ck.save_latest(3, state, _meta(cfg))
  other_cfg, other = _state(hidden=16)
  with pytest.raises(ValueError, match=r'different config.*model.hidden_dim: 32 -> 16'):
    ck.check_compatible(train_lib.config_to_json(other_cfg))
  ck.check_compatible(train_lib.config_to_json(cfg))  # same config passes
  with pytest.raises(ValueError, match='corrupt'):
    ck.restore_latest(other)  # shapes differ even without the config check
  ck.close()
  with pytest.raises(ValueError, match='no checkpoints'):
    ckpt_lib.load_checkpoint(str(tmp_path / 'nothing'))


def test_fold_frozen_bn_does_not_block_a_resume():
  """model.fold_frozen_bn (and the stem options, and dropout_rng_impl) change how, not what:
  checkpoints resume across them, and older ones lack them."""
  saved = {'model': {'hidden_dim': 32}, 'data': {'image_height': 8}}
  assert (
    ckpt_lib.config_differences(
      saved,
      {
        'model': {
          'hidden_dim': 32,
          'fold_frozen_bn': True,
          'stem_space_to_depth': True,
          'maxpool_impl': 'strided_max',
          'conv_impl': 'patches',
        },
        'data': {'image_height': 8},
        'dropout_rng_impl': 'rbg',
      },
    )
    == []
  )
  assert ckpt_lib.config_differences(
    saved, {'model': {'hidden_dim': 16, 'fold_frozen_bn': False}, 'data': {'image_height': 8}}
  ) == ['model.hidden_dim: 32 -> 16']
