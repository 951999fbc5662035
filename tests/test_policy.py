"""Policy wrapper: normalisation, z = 0 inference, batching, bf16, checkpoint loading and its errors."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from act_jax import checkpoint as ckpt_lib
from act_jax import data as data_lib
from act_jax import model as model_lib
from act_jax import policy as policy_lib
from act_jax import train as train_lib
from experiments.configs import paper


def _tiny_model_config():
  c = model_lib.default_config()
  c.hidden_dim = 32
  c.nheads = 2
  c.dim_feedforward = 64
  c.enc_layers = 1
  c.dec_layers = 1
  c.cvae_enc_layers = 1
  c.chunk_size = 6
  c.latent_dim = 4
  c.camera_names = ('top',)
  return c


H, W = 32, 64


def _stats(seed=0):
  rng = np.random.default_rng(seed)
  return data_lib.NormStats(
    qpos_mean=rng.normal(size=14).astype(np.float32),
    qpos_std=rng.uniform(0.5, 2.0, 14).astype(np.float32),
    action_mean=rng.normal(size=14).astype(np.float32),
    action_std=rng.uniform(0.5, 2.0, 14).astype(np.float32),
  )


B = 4  # one batch size for most calls: every distinct shape is another compile of the ResNet


def _obs(b, seed=1):
  rng = np.random.default_rng(seed)
  return {
    'qpos': rng.normal(size=(b, 14)).astype(np.float32),
    'images': rng.integers(0, 256, size=(b, 1, H, W, 3), dtype=np.uint8),
  }


def _save_checkpoint(workdir, task='transfer_cube', step=7):
  """A checkpoint written through the training engineer's public API (Checkpointer + TrainState)."""
  config = paper.training_config(_tiny_model_config())
  config.data.image_height, config.data.image_width = H, W
  state = train_lib.create_train_state(config, jax.random.PRNGKey(1))
  state = state.replace(step=jnp.int32(step))
  stats = _stats(5)
  meta = {
    'norm_stats': stats.to_dict(),
    'config': train_lib.config_to_json(config),
    'task': task,
    'step': step,
    'val_loss': 1.0,
    'best_val_loss': 1.0,
  }
  ck = ckpt_lib.Checkpointer(str(workdir), async_save=False)
  ck.save_best(step, state, meta)
  ck.save_latest(step, state, meta)
  ck.wait()
  ck.close()
  return config, state, stats


@pytest.fixture(scope='module')
def saved(tmp_path_factory):
  workdir = tmp_path_factory.mktemp('run')
  config, state, stats = _save_checkpoint(workdir)
  return str(workdir), config, state.variables(), stats


def test_act_normalises_and_unnormalises(saved):
  _, config, variables, stats = saved
  act = policy_lib.make_act_fn(config.model)
  obs = _obs(B)
  chunk = np.asarray(act(policy_lib.policy_params(variables, stats), obs))
  assert chunk.shape == (B, config.model.chunk_size, 14)
  # Same compiled function with identity stats on hand-normalised qpos, un-normalised by hand.
  qn = (obs['qpos'] - stats.qpos_mean) / stats.qpos_std
  raw = np.asarray(act(policy_lib.policy_params(variables, policy_lib.identity_stats()), dict(obs, qpos=qn)))
  np.testing.assert_allclose(chunk, raw * stats.action_std + stats.action_mean, rtol=1e-5, atol=1e-5)
  assert not np.allclose(raw, chunk, atol=1e-2)  # the stats really changed the output
  # Deterministic inference (train=False: no dropout; z = 0: no latent sampling).
  np.testing.assert_array_equal(np.asarray(act(policy_lib.policy_params(variables, stats), obs)), chunk)
  # What act runs: the model without target actions, so the CVAE encoder is skipped (z = 0).
  _, (mu, logvar) = jax.eval_shape(
    lambda v, q, im: model_lib.ACT(config.model).apply(v, q, im, None, None, train=False),
    variables,
    jnp.asarray(qn),
    jnp.asarray(obs['images'], jnp.float32),
  )
  assert mu is None and logvar is None


def test_act_is_batchable_and_accepts_float_images(saved):
  _, config, variables, stats = saved
  act = policy_lib.make_act_fn(config.model)
  params = policy_lib.policy_params(variables, stats)
  obs = _obs(B, seed=2)
  full = np.asarray(act(params, obs))
  for i in range(B):
    one = np.asarray(act(params, {k: v[i : i + 1] for k, v in obs.items()}))
    np.testing.assert_allclose(one[0], full[i], rtol=1e-4, atol=1e-4)
  as_float = dict(obs, images=obs['images'].astype(np.float32) / 255.0)
  np.testing.assert_allclose(np.asarray(act(params, as_float)), full, rtol=1e-5, atol=1e-5)


def test_bf16_close_to_float32(saved):
  _, config, variables, stats = saved
  params = policy_lib.policy_params(variables, stats)
  obs = _obs(B, seed=3)
  f32 = np.asarray(policy_lib.make_act_fn(config.model)(params, obs))
  bf = np.asarray(policy_lib.make_act_fn(config.model, bf16=True)(params, obs))
  assert bf.dtype == np.float32 and np.all(np.isfinite(bf))
  assert not np.array_equal(bf, f32)  # it really computed in another precision
  assert np.abs(bf - f32).max() < 0.05 * np.abs(f32).max()


def test_load_policy_roundtrip(saved):
  workdir, config, variables, stats = saved
  pol = policy_lib.load_policy(workdir)
  assert pol.cameras == ('top',) and pol.image_size == (H, W) and pol.chunk_size == 6
  assert pol.step == 7 and pol.task == 'transfer_cube' and pol.which == 'best'
  np.testing.assert_allclose(pol.stats.action_std, stats.action_std)
  obs = _obs(B, seed=4)
  direct = policy_lib.make_act_fn(config.model)(policy_lib.policy_params(variables, stats), obs)
  np.testing.assert_allclose(np.asarray(pol(obs)), np.asarray(direct), rtol=1e-6, atol=1e-6)
  assert pol.act is policy_lib.make_act_fn(config.model)  # one compiled function per architecture
  assert policy_lib.load_policy(workdir, which='latest').step == 7


def test_load_policy_errors(tmp_path):
  with pytest.raises(ValueError, match='does not exist'):
    policy_lib.load_policy(str(tmp_path / 'nope'))
  os.makedirs(tmp_path / 'empty')
  with pytest.raises(ValueError, match='no checkpoints'):
    policy_lib.load_policy(str(tmp_path / 'empty'))
  with pytest.raises(ValueError, match="'best' or 'latest'"):
    policy_lib.load_policy(str(tmp_path), which='final')


def test_load_policy_bad_step_and_obs(saved):
  workdir = saved[0]
  with pytest.raises(ValueError, match='step 99'):
    policy_lib.load_policy(workdir, step=99)
  pol = policy_lib.load_policy(workdir)
  with pytest.raises(ValueError, match='images'):
    pol.act(pol.params, {'qpos': _obs(B)['qpos']})


def test_object_state_policy_reads_the_physics_qpos():
  """A state-only, object-state policy (the diagnostic preset's shape) appends the objects' positions
  from obs['physics_qpos'] before normalising, and says so when they are missing."""
  c = _tiny_model_config()
  c.camera_names, c.state_dim = (), 17
  variables = jax.jit(lambda r: model_lib.init_params(c, r, (H, W)))(jax.random.PRNGKey(0))
  rng = np.random.default_rng(3)
  stats = data_lib.NormStats(
    qpos_mean=rng.normal(size=17).astype(np.float32),
    qpos_std=rng.uniform(0.5, 2.0, 17).astype(np.float32),
    action_mean=np.zeros(14, np.float32),
    action_std=np.ones(14, np.float32),
  )
  act = policy_lib.make_act_fn(c, object_state=True)
  params = policy_lib.policy_params(variables, stats)
  qpos = rng.normal(size=(2, 14)).astype(np.float32)
  physics = rng.normal(size=(2, 23)).astype(np.float32)
  got = act(params, {'qpos': qpos, 'physics_qpos': physics})
  full = (np.concatenate([qpos, physics[:, 16:19]], -1) - stats.qpos_mean) / stats.qpos_std
  want, _ = jax.jit(lambda v, q: model_lib.ACT(c).apply(v, q, jnp.zeros((2, 0, 1, 1, 3)), train=False))(
    variables, jnp.asarray(full)
  )
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match='physics_qpos'):
    act(params, {'qpos': qpos})


def test_matmul_precision_reaches_every_conv_and_matmul(saved):
  """config.model.matmul_precision is applied to the traced policy and train step (TF32 on GPUs)."""
  _, config, variables, stats = saved
  params = policy_lib.policy_params(variables, stats)
  obs = _obs(1)

  def precisions(jaxpr_text):
    return {
      line.split('precision=')[1].split(')')[0] + ')'
      for line in jaxpr_text.splitlines()
      if 'precision=' in line
    }

  for name, want in (
    ('tensorfloat32', '(Precision.HIGH, Precision.HIGH)'),
    ('float32', '(Precision.HIGHEST, Precision.HIGHEST)'),
    ('default', 'None)'),
  ):
    cfg = config.model.copy_and_resolve_references()
    cfg.matmul_precision = name
    act = policy_lib.make_act_fn(cfg)
    assert precisions(str(jax.make_jaxpr(act)(params, obs))) == {want}, name
  # the train step (forward and backward) of the paper default
  tcfg = config.copy_and_resolve_references()
  assert tcfg.model.matmul_precision == 'tensorfloat32'
  state = train_lib.create_train_state(tcfg, jax.random.PRNGKey(0))
  batch = {
    'qpos': np.zeros((2, 14), np.float32),
    'actions': np.zeros((2, 6, 14), np.float32),
    'is_pad': np.zeros((2, 6), bool),
    'images': np.zeros((2, 1, H, W, 3), np.uint8),
  }
  step = train_lib.make_train_step(tcfg)
  assert precisions(str(jax.make_jaxpr(step)(state, batch, jax.random.PRNGKey(0)))) == {
    '(Precision.HIGH, Precision.HIGH)'
  }
  bad = config.model.copy_and_resolve_references()
  bad.matmul_precision = 'fast'
  with pytest.raises(ValueError, match='matmul_precision'):
    model_lib.validate_config(bad)
