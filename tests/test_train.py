"""Train state, jitted data-parallel steps, and the training loop (tiny stand-in model)."""

import json
import os
import subprocess
import sys
import textwrap

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from act_jax import backbone as backbone_lib
from act_jax import checkpoint as ckpt_lib
from act_jax import config_compat
from act_jax import data as data_lib
from act_jax import train as train_lib
from act_jax import training
from envs_mjx import dataset as ds_lib
from envs_mjx import scene
from experiments import train
from experiments.lib import cli
from experiments.configs import paper

HW = (8, 10)


class TinyACT(nn.Module):
  """Stand-in with ACT's interface: a conv 'backbone', a CVAE head, dropout; tests only."""

  config: ml_collections.ConfigDict

  @nn.compact
  def __call__(self, qpos, images, actions=None, is_pad=None, *, train):
    cfg = self.config
    b, n, h, w, _ = images.shape
    feat = nn.Conv(4, (3, 3), strides=(2, 2), name='backbone')(images.reshape(b * n, h, w, 3))
    feat = backbone_lib.FrozenBatchNorm(name='backbone_bn')(feat)  # identity unless calibrated
    feat = feat.mean((1, 2)).reshape(b, n * 4)  # (B, N*4)
    mu = logvar = None
    if cfg.use_cvae and actions is not None:
      keep = (~is_pad)[..., None].astype(actions.dtype)
      hid = nn.relu(
        nn.Dense(32, name='cvae_enc')(jnp.concatenate([qpos, (actions * keep).reshape(b, -1)], -1))
      )
      ml = nn.Dense(2 * cfg.latent_dim, name='cvae_out')(hid)
      mu, logvar = ml[:, : cfg.latent_dim], ml[:, cfg.latent_dim :]
      z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(self.make_rng('latent'), mu.shape)
    else:
      z = jnp.zeros((b, cfg.latent_dim))
    x = nn.relu(nn.Dense(cfg.hidden_dim, name='trunk')(jnp.concatenate([qpos, feat, z], -1)))
    x = nn.Dropout(cfg.dropout, deterministic=not train)(x)
    a = nn.Dense(cfg.chunk_size * 14, name='head')(x).reshape(b, cfg.chunk_size, 14)
    return a, (mu, logvar)


def tiny_loss(a_hat, actions, is_pad, mu, logvar, kl_weight):
  l1 = (jnp.abs(a_hat - actions) * (~is_pad)[..., None]).mean()
  kl = (-0.5 * (1 + logvar - mu**2 - jnp.exp(logvar))).sum(-1).mean() if mu is not None else 0.0
  return l1 + kl_weight * kl, {'l1': l1, 'kl': kl}


def tiny_config(**kw):
  m = ml_collections.ConfigDict(
    dict(
      hidden_dim=32,
      chunk_size=5,
      latent_dim=4,
      dropout=0.1,
      camera_names=('top',),
      use_cvae=True,
      kl_weight=1.0,
      dtype='float32',
    )
  )
  c = paper.training_config(m)
  c.data.image_height, c.data.image_width = HW
  c.batch_size = 8
  c.val_batch_size = 8
  c.lr = c.lr_backbone = 1e-3
  c.num_steps, c.log_every, c.eval_every, c.checkpoint_every = 12, 4, 6, 6
  c.tensorboard = True
  for k, v in kw.items():
    c[k] = v
  return config_compat.upgrade(c)  # the stand-in model config is hand-built: the keys it lacks filled


def make_episodes(n=6, t_len=20, nq=5, seed=0, cams=('top',)):
  rng = np.random.default_rng(seed)
  eps = []
  for i in range(n):
    t = np.arange(t_len)[:, None]
    qpos = np.sin(0.2 * t + 0.4 * np.arange(14) + i).astype(np.float32)
    eps.append(
      {
        'qpos': qpos,
        'qvel': np.zeros_like(qpos),
        'action': np.roll(qpos, -1, 0) * 0.5 + 0.1,
        'physics_qpos': rng.normal(size=(t_len, nq)).astype(np.float32),
        'reward': np.zeros(t_len, np.int32),
        'images': {c: rng.integers(0, 256, (t_len, *HW, 3), np.uint8) for c in cams},
        'metadata': {},
      }
    )
  return eps


class FakeDataset:
  def __init__(self, episodes, task='transfer_cube'):
    self.episodes, self.task = episodes, task
    self.cameras = tuple(episodes[0]['images']) if episodes else ()


def fake_render(physics_qpos):
  """(B, nq) -> (B, 1, H, W, 3) uint8: a deterministic picture of the qpos (renderer stand-in)."""
  v = jnp.tanh(physics_qpos[:, :3]) * 127 + 128  # (B, 3)
  return jnp.broadcast_to(v[:, None, None, None, :], (physics_qpos.shape[0], 1, *HW, 3)).astype(jnp.uint8)


_VARIABLES = {}


def tiny_state(config, seed=0):
  """TrainState of the stand-in; the (jit-compiled) init is cached per model size and seed."""
  key = (config.model.hidden_dim, seed)
  if key not in _VARIABLES:
    _VARIABLES[key] = train_lib.init_variables(config, jax.random.PRNGKey(seed), TinyACT(config.model))
  return train_lib.state_from_variables(config, _VARIABLES[key], TinyACT(config.model))


def setup(config=None, eps=None):
  config = config or tiny_config()
  eps = eps or make_episodes()
  stats = data_lib.compute_norm_stats(eps)
  arr = data_lib.put_replicated(data_lib.stack_episodes(eps, stats, image_source='images', cameras=('top',)))
  return config, arr, tiny_state(config)


def test_jit_equals_unjitted():
  config, arr, state = setup()
  batch = jax.jit(lambda r: data_lib.sample_batch(arr, r, 0, 8, 5))(jax.random.PRNGKey(2))
  batch = {k: batch[k] for k in ('qpos', 'actions', 'is_pad', 'images')}
  step = train_lib.make_train_step(config, loss_fn=tiny_loss)
  rng = jax.random.PRNGKey(3)
  s_eager, m_eager = step(state, batch, rng)  # op by op, no jit
  s_jit, m_jit = jax.jit(step)(state, batch, rng)
  np.testing.assert_allclose(m_eager['loss'], m_jit['loss'], rtol=1e-5)
  jax.tree.map(
    lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), s_eager.params, s_jit.params
  )
  assert int(s_jit.step) == 1 and int(s_eager.step) == 1


def test_dropout_rng_impl_steps_are_deterministic_and_change_the_stream():
  """config.dropout_rng_impl: each implementation trains; the same (state, batch, rng) gives the same
  step (resume determinism); 'rbg' draws other masks than 'threefry'; unknown values are refused."""
  config, arr, state = setup()
  batch = jax.jit(lambda r: data_lib.sample_batch(arr, r, 0, 8, 5))(jax.random.PRNGKey(2))
  batch = {k: batch[k] for k in ('qpos', 'actions', 'is_pad', 'images')}
  rng = jax.random.PRNGKey(3)
  losses = {}
  for impl in train_lib.DROPOUT_RNG_IMPLS:
    step = jax.jit(train_lib.make_train_step(tiny_config(dropout_rng_impl=impl), loss_fn=tiny_loss))
    (s1, m1), (s2, m2) = step(state, batch, rng), step(state, batch, rng)
    assert np.isfinite(float(m1['loss'])) and float(m1['loss']) == float(m2['loss']), impl
    jax.tree.map(np.testing.assert_array_equal, s1.params, s2.params)
    losses[impl] = float(m1['loss'])
  assert losses['rbg'] != losses['threefry']
  with pytest.raises(ValueError, match='threefry, rbg, unsafe_rbg'):
    train_lib.make_train_step(tiny_config(dropout_rng_impl='philox'), loss_fn=tiny_loss)


def test_overfits_single_batch_and_backbone_lr():
  config = tiny_config(lr_backbone=0.0, lr=1e-2)
  config.model.dropout = 0.0
  config, arr, state = setup(config)
  batch = data_lib.sample_batch(arr, jax.random.PRNGKey(0), 0, 8, config.model.chunk_size)
  step = jax.jit(train_lib.make_train_step(config, loss_fn=tiny_loss))
  labels = train_lib.param_labels(state.params)
  assert labels['backbone']['kernel'] == 'backbone' and labels['head']['kernel'] == 'rest'
  bb0 = np.asarray(state.params['backbone']['kernel'])
  rng = jax.random.PRNGKey(1)
  losses = []
  for _ in range(80):
    state, m = step(state, batch, rng)
    losses.append(float(m['l1']))
  assert losses[-1] < 0.15 * losses[0], (losses[0], losses[-1])
  np.testing.assert_array_equal(state.params['backbone']['kernel'], bb0)  # backbone lr 0


def test_grad_clip_in_optimizer_and_eval_step():
  config, arr, state = setup(tiny_config(grad_clip_norm=1e-3))
  g = jax.tree.map(
    lambda p: 5.0 * jnp.cos(jnp.arange(p.size, dtype=jnp.float32)).reshape(p.shape), state.params
  )  # global norm >> 1e-3
  plain = train_lib.make_optimizer(tiny_config(grad_clip_norm=0.0), state.params)
  clip = optax.clip_by_global_norm(1e-3)

  @jax.jit
  def both(g, p):
    g_clipped, _ = clip.update(g, clip.init(g))
    u_tx, _ = state.tx.update(g, state.tx.init(p), p)
    u_ref, _ = plain.update(g_clipped, plain.init(p), p)
    return optax.tree.norm(g_clipped), u_tx, u_ref

  norm, u_tx, u_ref = both(g, state.params)
  assert float(norm) == pytest.approx(1e-3, rel=1e-4)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9), u_tx, u_ref)
  ev = jax.jit(train_lib.make_eval_step(config, loss_fn=tiny_loss))
  e1 = ev(state, arr, jax.random.PRNGKey(5), 0)
  e2 = ev(state, arr, jax.random.PRNGKey(5), 0)
  e3 = ev(state, arr, jax.random.PRNGKey(5), 1)
  assert float(e1['kl']) > 0  # CVAE encoder on at validation, like the original
  assert float(e1['loss']) == float(e2['loss'])  # no dropout; fixed rng -> repeatable
  assert float(e1['loss']) != float(e3['loss'])  # batch index walks the validation episodes


@pytest.mark.parametrize('chunk,bands', [(20, ('near', 'mid', 'far')), (5, ('mid', 'far'))])
def test_validation_reports_inference_l1_by_horizon(chunk, bands):
  config, arr, state = setup(tiny_config())
  config.model.chunk_size = chunk
  state = train_lib.state_from_variables(
    config,
    train_lib.init_variables(config, jax.random.PRNGKey(0), TinyACT(config.model)),
    TinyACT(config.model),
  )
  batch = dict(data_lib.sample_batch(arr, jax.random.PRNGKey(3), 0, 8, chunk))
  # the last steps of sample 0 marked padded (as past an episode end), so leaving them out is exercised
  batch['is_pad'] = jnp.asarray(batch['is_pad']).at[0, -2:].set(True)
  m = jax.jit(train_lib.make_eval_step(config, loss_fn=tiny_loss))(state, batch, jax.random.PRNGKey(5), 0)
  assert sorted(k for k in m if k.startswith('prior_l1_')) == sorted(f'prior_l1_{b}' for b in bands)
  # Reference: the inference forward (z = 0) written out in numpy, padded steps left out.
  a_hat, _ = state.apply_fn(
    state.variables(), batch['qpos'], train_lib.unit_images(batch['images']), train=False
  )
  err = np.abs(np.asarray(batch['actions']) - np.asarray(a_hat)).mean(-1)  # (B, K)
  keep = ~np.asarray(batch['is_pad'])
  np.testing.assert_allclose(float(m['prior_l1']), err[keep].mean(), rtol=1e-5)
  limits = {'near': (0, chunk // 10), 'mid': (chunk // 10, chunk // 2), 'far': (chunk // 2, chunk)}
  for b in bands:
    lo, hi = limits[b]
    np.testing.assert_allclose(float(m[f'prior_l1_{b}']), err[:, lo:hi][keep[:, lo:hi]].mean(), rtol=1e-5)
  # z = 0 is not the posterior sample the loss uses, so the two L1s differ
  assert abs(float(m['prior_l1']) - float(m['l1'])) > 0


def test_render_path_in_graph():
  config = tiny_config()
  eps = make_episodes(cams=())
  loaded = data_lib.load_training_data(
    '', cameras=('top',), image_size=HW, chunk_size=5, dataset=FakeDataset(eps)
  )
  assert loaded.image_source == 'render'
  arr = data_lib.put_replicated(loaded.train)
  state = tiny_state(config)
  step = jax.jit(train_lib.make_train_step(config, loss_fn=tiny_loss, render_fn=fake_render))
  _, m = step(state, arr, jax.random.PRNGKey(0))
  assert np.isfinite(float(m['loss']))
  with pytest.raises(ValueError, match='render_fn'):
    train_lib.prepare_images({'physics_qpos': jnp.zeros((2, 5))}, None)


def test_batch_not_divisible_by_devices():
  mesh = train_lib.make_mesh()
  cfg = tiny_config(batch_size=8)
  train_lib.check_batch_divisible(cfg, mesh)
  fake = type('M', (), {'devices': np.zeros(3)})()
  with pytest.raises(ValueError, match='batch_size 8 is not divisible.*multiple of 3'):
    train_lib.check_batch_divisible(cfg, fake)


MULTI_DEVICE_SCRIPT = textwrap.dedent('''
    import os, sys
    os.environ['XLA_FLAGS'] = '--xla_force_host_platform_device_count=4'
    sys.path.insert(0, {tests!r}); sys.path.insert(0, {root!r})
    import jax, numpy as np
    from act_jax import train as train_lib
    import test_train as T
    assert len(jax.devices()) == 4, jax.devices()
    config, arr, state = T.setup()
    out = {{}}
    for n in (1, 4):
      mesh = train_lib.make_mesh(jax.devices()[:n])
      step = train_lib.jit_train_step(train_lib.make_train_step(config, loss_fn=T.tiny_loss, mesh=mesh),
                                      mesh, donate=False)
      s = train_lib.replicate(state, mesh)
      d = train_lib.replicate(arr, mesh)
      for _ in range(3):
        s, m = step(s, d, jax.random.PRNGKey(0))
      out[n] = (jax.device_get(s.params), float(m['loss']))
      assert len(s.params['head']['kernel'].sharding.device_set) == n
    np.testing.assert_allclose(out[1][1], out[4][1], rtol=1e-5)
    # Adam divides by sqrt(v): a near-zero gradient's reduction-order noise becomes a visible update,
    # so compare against the update size (lr 1e-3 x 3 steps) rather than to float epsilon
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), out[1][0], out[4][0])
    print('MULTI_OK', out[1][1], out[4][1])
''')


@pytest.mark.integration
def test_multi_device_step_equals_single_device():
  here = os.path.dirname(os.path.abspath(__file__))
  script = MULTI_DEVICE_SCRIPT.format(tests=here, root=os.path.dirname(here))
  env = dict(os.environ, XLA_FLAGS='--xla_force_host_platform_device_count=4')
  r = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, env=env, timeout=240)
  assert r.returncode == 0 and 'MULTI_OK' in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]


def test_train_and_evaluate_outputs_and_resume(tmp_path):
  eps = make_episodes()
  ds = FakeDataset(eps)
  wd = str(tmp_path / 'wd')
  kw = dict(model=TinyACT(tiny_config().model), loss_fn=tiny_loss, dataset=ds, progress=False)
  # 6 steps, then the same call with num_steps 12 continues from the step-6 checkpoint
  s6 = training.train_and_evaluate(tiny_config(num_steps=6), '', wd, **kw)
  s12 = training.train_and_evaluate(tiny_config(), '', wd, **kw)
  assert s6['final_step'] == 6 and s12['final_step'] == 12
  for f in ('metrics.jsonl', 'loss_curves.png', 'config.json', 'norm_stats.json', 'summary.json'):
    assert os.path.exists(os.path.join(wd, f)), f
  assert any(n.startswith('events.out.tfevents') for n in os.listdir(os.path.join(wd, 'tb')))
  rows = [json.loads(l) for l in open(os.path.join(wd, 'metrics.jsonl'))]
  assert [r['step'] for r in rows if 'val/loss' in r] == [6, 12]
  assert sorted(os.listdir(os.path.join(wd, 'checkpoints', 'latest'))) == ['12', '6']
  best_step = int(os.listdir(os.path.join(wd, 'checkpoints', 'best'))[0])
  best_val = min((r['val/loss'], r['step']) for r in rows if 'val/loss' in r)
  assert best_step == best_val[1] and s12['best_val_loss'] == pytest.approx(best_val[0])
  # rerunning the finished training trains nothing and still reports the last validation and window
  again = training.train_and_evaluate(tiny_config(), '', wd, **kw)
  assert again['steps_this_call'] == 0 and again['final_step'] == 12
  assert again['last_val'] == s12['last_val'] and again['last_val']['loss'] == pytest.approx(
    rows[-1]['val/loss']
  )
  assert again['last_train'] == s12['last_train'] and again['last_train']
  assert json.load(open(os.path.join(wd, 'summary.json')))['last_val'] == s12['last_val']
  # reference: the same 12 steps without interruption (same init key and rng stream as the loop)
  config = tiny_config()
  loaded = data_lib.load_training_data('', cameras=('top',), image_size=HW, chunk_size=5, dataset=ds)
  arr = data_lib.put_replicated(loaded.train)
  rng = jax.random.PRNGKey(config.seed)
  state = train_lib.create_train_state(config, jax.random.fold_in(rng, 100), TinyACT(config.model))
  step = jax.jit(train_lib.make_train_step(config, loss_fn=tiny_loss))
  for _ in range(12):
    state, _ = step(state, arr, rng)

  resumed = ckpt_lib.load_checkpoint(wd, 'latest')
  assert resumed['step'] == 12
  jax.tree.map(np.testing.assert_array_equal, resumed['params'], jax.device_get(state.params))
  # another model config in the same workdir: clear error
  bad = tiny_config()
  bad.model.hidden_dim = 16
  with pytest.raises(ValueError, match='different config'):
    training.train_and_evaluate(bad, '', wd, **dict(kw, model=TinyACT(bad.model)))


def test_object_state_needs_a_matching_state_dim(tmp_path):
  """With config.data.object_state the observation grows by 3 per object; a model config that was not
  widened to match is refused before anything is written, with the value to pass."""
  eps = make_episodes(nq=23)
  config = tiny_config(num_steps=2)
  config.data.object_state = True
  with pytest.raises(ValueError, match='state_dim=17'):
    training.train_and_evaluate(
      config,
      '',
      str(tmp_path / 'wd'),
      model=TinyACT(config.model),
      loss_fn=tiny_loss,
      dataset=FakeDataset(eps),
      progress=False,
    )
  assert not os.path.exists(tmp_path / 'wd')


def test_max_steps_pauses_and_resumes_bit_identical(tmp_path):
  """A call capped by max_steps saves where it stops; reruns continue to the same parameters."""
  ds = FakeDataset(make_episodes())
  kw = dict(model=TinyACT(tiny_config().model), loss_fn=tiny_loss, dataset=ds, progress=False)
  wd_a, wd_b = str(tmp_path / 'a'), str(tmp_path / 'b')
  parts = [training.train_and_evaluate(tiny_config(), '', wd_a, max_steps=5, **kw) for _ in range(3)]
  assert [p['final_step'] for p in parts] == [5, 10, 12]
  assert [p['complete'] for p in parts] == [False, False, True]
  assert [p['steps_this_call'] for p in parts] == [5, 5, 2]
  whole = training.train_and_evaluate(tiny_config(), '', wd_b, **kw)
  assert whole['complete'] and whole['final_step'] == 12

  a, b = ckpt_lib.load_checkpoint(wd_a, 'latest'), ckpt_lib.load_checkpoint(wd_b, 'latest')
  jax.tree.map(np.testing.assert_array_equal, a['params'], b['params'])
  # a finished run does nothing more when called again
  again = training.train_and_evaluate(tiny_config(), '', wd_a, max_steps=5, **kw)
  assert again['final_step'] == 12 and again['steps_this_call'] == 0 and again['complete']


def test_early_stopping_after_patience(tmp_path):
  """With lr 0 the validation loss never improves after the first check: stop after `patience` more."""
  ds = FakeDataset(make_episodes())
  kw = dict(model=TinyACT(tiny_config().model), loss_fn=tiny_loss, dataset=ds, progress=False)
  config = tiny_config(
    num_steps=40, eval_every=2, checkpoint_every=100, lr=0.0, lr_backbone=0.0, early_stop_patience=3
  )
  wd = str(tmp_path / 'wd')
  s = training.train_and_evaluate(config, '', wd, **kw)
  assert s['early_stopped'] and s['complete'] and s['final_step'] == 8  # best at 2; 4, 6, 8 stale
  rows = [json.loads(l) for l in open(os.path.join(wd, 'metrics.jsonl'))]
  assert [r['step'] for r in rows if 'val/loss' in r] == [2, 4, 6, 8]
  assert os.listdir(os.path.join(wd, 'checkpoints', 'best')) == ['2']
  # the stop is remembered: rerunning does not train further
  s2 = training.train_and_evaluate(config, '', wd, **kw)
  assert s2['final_step'] == 8 and s2['steps_this_call'] == 0 and s2['early_stopped']


def test_backbone_bn_calibration_sets_statistics_of_training_frames(tmp_path):
  """backbone_bn_calibration=n: the frozen BN statistics saved with the checkpoint are the per-channel
  mean/var of the conv features of n training frames (recomputed here with numpy)."""
  ds = FakeDataset(make_episodes())
  model = TinyACT(tiny_config().model)
  kw = dict(model=model, loss_fn=tiny_loss, dataset=ds, progress=False)
  config = tiny_config(num_steps=2, eval_every=2, checkpoint_every=2, backbone_bn_calibration=16)
  wd = str(tmp_path / 'wd')
  training.train_and_evaluate(config, '', wd, **kw)

  bn = ckpt_lib.load_checkpoint(wd, 'latest')['model_state']['frozen_bn']['backbone_bn']
  # reference: the same frames through the initial conv, statistics in numpy
  loaded = data_lib.load_training_data('', cameras=('top',), image_size=HW, chunk_size=5, dataset=ds)
  rng = jax.random.PRNGKey(config.seed)
  state0 = train_lib.create_train_state(config, jax.random.fold_in(rng, 100), model)
  batch = data_lib.sample_batch(
    loaded.train, jax.random.fold_in(rng, train_lib._CALIBRATE), 0, 16, 5, episode_sampling='uniform'
  )
  imgs = np.asarray(batch['images'], np.float32).reshape(16, *HW, 3) / 255.0  # as training feeds them
  feat = nn.Conv(4, (3, 3), strides=(2, 2)).apply({'params': state0.params['backbone']}, imgs)
  feat = np.asarray(feat, np.float64)
  np.testing.assert_allclose(bn['mean'], feat.mean((0, 1, 2)), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(bn['var'], feat.var((0, 1, 2)), rtol=1e-4)
  assert np.all(np.abs(bn['mean']) > 1e-3)  # really replaced the identity
  np.testing.assert_array_equal(bn['scale'], 1.0)
  # without it the identity stays
  wd2 = str(tmp_path / 'wd2')
  training.train_and_evaluate(tiny_config(num_steps=2, eval_every=2, checkpoint_every=2), '', wd2, **kw)
  bn2 = ckpt_lib.load_checkpoint(wd2, 'latest')['model_state']['frozen_bn']['backbone_bn']
  np.testing.assert_array_equal(bn2['mean'], 0.0)
  np.testing.assert_array_equal(bn2['var'], 1.0)


def _dataset_episodes(n, t_len, nq, cams=(), hw=(16, 20)):
  eps = make_episodes(n=n, t_len=t_len, nq=nq, cams=())
  rng = np.random.default_rng(1)
  for i, ep in enumerate(eps):
    ep['images'] = {c: rng.integers(0, 256, (t_len, *hw, 3), np.uint8) for c in cams}
    ep['metadata'] = {
      'task': 'transfer_cube',
      'seed': i,
      'episode_index': i,
      'init_object_poses': np.zeros((1, 7), np.float32),
      'success': False,
      'strict_success': False,
      'max_reward': 0,
    }
  return eps


def _run_cli(argv, monkeypatch):
  """Runs the command (absl flags, config_flags overrides, the exit convention) in this process with
  the stand-in model."""
  monkeypatch.setattr(train_lib, 'default_model', lambda c: TinyACT(c.model))
  monkeypatch.setattr(train_lib, 'default_loss', lambda: tiny_loss)
  return cli.run_captured(train, argv)


@pytest.mark.slow
def test_cli_end_to_end_and_rerun_continues(tmp_path, monkeypatch):
  """python -m experiments.train on a dataset written by envs_mjx.dataset (stand-in model)."""

  ds_dir = str(tmp_path / 'ds')
  ds_lib.write_dataset(ds_dir, 'transfer_cube', _dataset_episodes(5, 24, 7, cams=('top',)), cameras=('top',))
  wd = str(tmp_path / 'wd')
  here = os.path.dirname(os.path.abspath(__file__))
  cfg = os.path.join(os.path.dirname(here), 'experiments', 'configs', 'tiny.py')
  common = [
    f'--dataset={ds_dir}',
    f'--workdir={wd}',
    f'--config={cfg}',
    '--noprogress',
    '--config.data.image_height=16',
    '--config.data.image_width=20',
    '--config.model.chunk_size=5',
    '--config.model.hidden_dim=16',
    '--config.eval_every=2',
    '--config.log_every=2',
    '--config.checkpoint_every=2',
    '--config.num_val_batches=1',
  ]
  r1 = _run_cli(common + ['--config.num_steps=2'], monkeypatch)
  assert r1.returncode == 0, r1.stderr[-3000:]
  r2 = _run_cli(common + ['--config.num_steps=4'], monkeypatch)  # same command, longer: continues from step 2
  assert r2.returncode == 0, r2.stderr[-3000:]
  assert 'start step 0' in r1.stdout and 'start step 2' in r2.stdout and 'done: step 4' in r2.stdout
  assert sorted(os.listdir(os.path.join(wd, 'checkpoints', 'latest'))) == ['2', '4']
  assert len(os.listdir(os.path.join(wd, 'checkpoints', 'best'))) == 1
  rows = [json.loads(l) for l in open(os.path.join(wd, 'metrics.jsonl'))]
  assert [r['step'] for r in rows if 'val/loss' in r] == [2, 4]
  assert os.path.getsize(os.path.join(wd, 'loss_curves.png')) > 1000
  assert any(n.startswith('events.out.tfevents') for n in os.listdir(os.path.join(wd, 'tb')))
  assert json.load(open(os.path.join(wd, 'config.json')))['model']['hidden_dim'] == 16
  # bad input through the command (in-process): what was wrong and what to do
  with pytest.raises(ValueError, match='does not exist'):
    cli.call(train, [f'--dataset={tmp_path / "missing"}', f'--workdir={wd}', f'--config={cfg}'])


def test_cli_defaults_and_missing_default_dataset(tmp_path, monkeypatch):
  """No flags: collect's default output data/transfer_cube; missing, one error line says to collect."""
  assert train.default_workdir(train.DEFAULT_DATASET) == os.path.join('runs', 'transfer_cube')
  assert train.default_workdir('/x/demos/') == os.path.join('runs', 'demos')
  monkeypatch.chdir(tmp_path)
  with pytest.raises(ValueError, match='run python -m experiments.collect first'):
    cli.call(train, [])


@pytest.mark.slow
def test_state_only_dataset_renders_scene_in_graph(tmp_path):
  """Real envs_mjx.render.render_qpos inside the jitted step, on a state-only written dataset."""

  m = scene.make_model('transfer_cube')
  eps = _dataset_episodes(3, 10, m.nq)
  for ep in eps:
    ep['physics_qpos'] = np.tile(m.qpos0[None].astype(np.float32), (10, 1))
  ds_lib.write_dataset(str(tmp_path / 'ds'), 'transfer_cube', eps)
  config = tiny_config()
  loaded = data_lib.load_training_data(str(tmp_path / 'ds'), cameras=('top',), image_size=HW, chunk_size=5)
  assert loaded.image_source == 'render' and loaded.task == 'transfer_cube'
  render = train_lib.make_scene_render_fn(config, loaded.task)
  arr = data_lib.put_replicated(loaded.train)
  batch = jax.jit(lambda r: data_lib.sample_batch(arr, r, 0, 2, 5))(jax.random.PRNGKey(0))
  images = np.asarray(jax.jit(train_lib.prepare_images, static_argnums=1)(batch, render))
  assert images.shape == (2, 1, *HW, 3) and images.dtype == np.uint8 and images.std() > 1.0


class _BackboneAndHead(nn.Module):
  """ACT's parameter layout in miniature: the real ResNet-18 named 'backbone' and a head ('rest')."""

  @nn.compact
  def __call__(self, x):
    return nn.Dense(3, name='head')(backbone_lib.ResNet18(name='backbone')(x).mean((1, 2)))


@pytest.mark.parametrize('clip', [0.0, 1e-3])
def test_backbone_train_from_freezes_the_stages_before_it(clip):
  net = _BackboneAndHead()
  params = jax.jit(net.init)(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)))['params']
  grads = jax.tree.map(jnp.ones_like, params)

  def first_update(tx, g):  # jitted: one program instead of hundreds of op-by-op dispatches
    return jax.jit(lambda g, p: tx.update(g, tx.init(p), p)[0])(g, params)

  def updates(**kw):
    tx = train_lib.make_optimizer(tiny_config(grad_clip_norm=clip, **kw), params)
    return flax.traverse_util.flatten_dict(first_update(tx, grads), sep='/')

  # DETR's choice: conv1 and layer1 keep their weights, layer2..4 train.
  u = updates(backbone_train_from='layer2')
  frozen = [k for k in u if k.startswith(('backbone/conv1/', 'backbone/layer1_'))]
  assert len(frozen) == 5  # conv1 + the four 3x3 convs of layer1
  for k, v in u.items():
    if k in frozen:
      assert not np.any(np.asarray(v)), k
    else:
      assert np.all(np.abs(np.asarray(v)) > 0), k
  # Clipping sees only the trained gradients: their updates equal those of a run that never had the
  # frozen gradients at all.
  if clip:
    tx_all = train_lib.make_optimizer(tiny_config(grad_clip_norm=clip, backbone_train_from='stem'), params)
    g_masked = flax.traverse_util.unflatten_dict(
      {
        k: (jnp.zeros_like(v) if k in frozen else v)
        for k, v in flax.traverse_util.flatten_dict(grads, sep='/').items()
      },
      sep='/',
    )
    ref = flax.traverse_util.flatten_dict(first_update(tx_all, g_masked), sep='/')
    for k in u:
      if k not in frozen:
        np.testing.assert_allclose(u[k], ref[k], rtol=1e-6)
  # Default 'stem': the whole backbone trains, as in ACT.
  assert tiny_config().backbone_train_from == 'stem'
  assert all(np.all(np.abs(np.asarray(v)) > 0) for v in updates().values())
  assert all(
    not np.any(np.asarray(v))
    for k, v in updates(backbone_train_from='none').items()
    if k.startswith('backbone/')
  )
  with pytest.raises(ValueError, match='backbone_train_from'):
    updates(backbone_train_from='layer5')
