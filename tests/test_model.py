"""ACT model: shapes, CVAE behaviour, dropout/determinism, jit, config variants and the paper's size."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from act_jax.losses import act_loss
from act_jax.model import ACT, count_params, default_config, init_params
from act_jax.transformer import (
  DecoderLayer,
  EncoderLayer,
  MultiHeadAttention,
  sine_position_embedding_2d,
  sinusoid_table,
)

H = W = 64
# unsafe_rbg keys compile far faster than threefry on CPU; the model is agnostic to the key type.
KEY = lambda seed: jax.random.key(seed, impl='unsafe_rbg')


def tiny_config(**overrides):
  c = default_config()
  c.hidden_dim, c.nheads, c.dim_feedforward = 32, 4, 64
  c.enc_layers, c.cvae_enc_layers, c.dec_layers = 2, 2, 1
  c.chunk_size, c.latent_dim = 8, 4
  for k, v in overrides.items():
    setattr(c, k, v)
  return c


@pytest.fixture(scope='module')
def tiny():
  cfg = tiny_config()
  variables = jax.jit(lambda r: init_params(cfg, r, (H, W)))(KEY(0))
  return cfg, variables


def _inputs(batch, n_cam, chunk=8, seed=0):
  rng = np.random.default_rng(seed)
  qpos = jnp.asarray(rng.normal(size=(batch, 14)), jnp.float32)
  images = jnp.asarray(rng.uniform(size=(batch, n_cam, H, W, 3)), jnp.float32)
  actions = jnp.asarray(rng.normal(size=(batch, chunk, 14)), jnp.float32)
  is_pad = np.zeros((batch, chunk), bool)
  is_pad[:, chunk - 3 :] = True
  return qpos, images, actions, jnp.asarray(is_pad)


def _fill_like(shapes, existing, seed=0):
  """Variables shaped like ``shapes``: values from ``existing`` where the path exists, small noise elsewhere
  (cheap stand-in for a second real init)."""
  rng = np.random.default_rng(seed)
  flat_existing = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_leaves_with_path(existing)}

  def fill(path, s):
    key = jax.tree_util.keystr(path)
    if key in flat_existing and flat_existing[key].shape == s.shape:
      return flat_existing[key]
    return jnp.asarray(rng.normal(scale=0.1, size=s.shape), s.dtype)

  return jax.tree_util.tree_map_with_path(fill, shapes)


def original_act_param_count(
  hidden=512, ff=3200, enc=4, dec=7, cvae_enc=4, chunk=100, latent=32, state=14, action=14
):
  """Trainable parameters of tonyzhaozh/act's DETRVAE (sim, one camera), from its architecture:
  torchvision ResNet-18 convolutions (FrozenBatchNorm2d holds buffers; avgpool/fc dropped), DETR
  transformer (post-norm, decoder LayerNorm), CVAE encoder, heads (incl. the unused is_pad head)."""
  conv = lambda cin, cout, k: cin * cout * k * k
  resnet = conv(3, 64, 7)
  cin = 64
  for width, _stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
    resnet += conv(cin, width, 3) + conv(width, width, 3) + 2 * conv(width, width, 3)
    if cin != width:
      resnet += conv(cin, width, 1)
    cin = width
  linear = lambda i, o: i * o + o
  mha = 3 * hidden * hidden + 3 * hidden + linear(hidden, hidden)
  ln = 2 * hidden
  ffn = linear(hidden, ff) + linear(ff, hidden)
  enc_layer = mha + ffn + 2 * ln
  dec_layer = 2 * mha + ffn + 3 * ln
  total = resnet + linear(512, hidden)  # input_proj 1x1 conv
  total += enc * enc_layer + dec * dec_layer + ln  # transformer (+ decoder norm)
  total += cvae_enc * enc_layer  # CVAE encoder (no final norm)
  total += linear(hidden, action) + linear(hidden, 1)  # action_head, is_pad_head
  total += chunk * hidden  # query_embed
  total += linear(state, hidden)  # input_proj_robot_state
  total += hidden + linear(action, hidden) + linear(state, hidden)  # cls_embed, encoder_action/joint_proj
  total += linear(hidden, 2 * latent) + linear(latent, hidden)  # latent_proj, latent_out_proj
  total += 2 * hidden  # additional_pos_embed
  return total


IS_PAD_HEAD = 512 + 1  # the original's unused is_pad head, not built here


@pytest.mark.parametrize('dec_layers', [1, 7])
def test_paper_config_param_count(dec_layers):
  cfg = default_config()
  cfg.dec_layers = dec_layers
  shapes = jax.eval_shape(lambda r: init_params(cfg, r, (480, 640)), jax.random.key(0))
  ours = count_params(shapes['params'])
  original = original_act_param_count(dec=dec_layers)
  print(f'ACT paper config, dec_layers={dec_layers}: {ours:,} trainable params here, original {original:,}')
  assert ours + IS_PAD_HEAD == original
  assert abs(ours - original) / original < 0.02
  expected_m = {1: 51.6, 7: 83.9}[dec_layers]  # "about 52M" / the original prints 83.92M for 7 layers
  assert abs(ours / 1e6 - expected_m) < 0.05
  # Frozen BN statistics are not parameters: 4 vectors for each of the 20 BNs (4800 channels).
  assert count_params(shapes['frozen_bn']) == 4 * 4800
  # No batch-norm vector sneaks into the trainable tree.
  names = {jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(shapes['params'])}
  assert not any("'bn" in n or 'downsample_bn' in n for n in names)


def test_output_shapes_one_and_two_cameras(tiny):
  cfg, variables = tiny
  for n_cam, batch in ((1, 2), (2, 1)):
    c = tiny_config(camera_names=tuple(f'cam{i}' for i in range(n_cam)))
    model = ACT(c)
    qpos, images, actions, is_pad = _inputs(batch, n_cam)
    a_hat, (mu, logvar) = model.apply(
      variables, qpos, images, actions, is_pad, train=False, rngs={'latent': KEY(1)}
    )
    assert a_hat.shape == (batch, 8, 14) and a_hat.dtype == jnp.float32
    assert mu.shape == logvar.shape == (batch, 4)
    a_inf, (mu_i, lv_i) = model.apply(variables, qpos, images, train=False)
    assert a_inf.shape == (batch, 8, 14)
    assert mu_i is None and lv_i is None
    assert np.all(np.isfinite(a_hat)) and np.all(np.isfinite(a_inf))


def test_state_only_model_without_cameras():
  """camera_names=() builds no backbone: the encoder reads the [latent, proprio] tokens alone, and the
  whole state vector (here 14 joints + 3 object coordinates) reaches the prediction."""
  c = tiny_config(camera_names=(), state_dim=17)
  variables = jax.jit(lambda r: init_params(c, r, (H, W)))(KEY(0))
  assert 'backbone' not in variables['params'] and 'input_proj' not in variables['params']
  assert 'frozen_bn' not in variables
  rng = np.random.default_rng(0)
  qpos = jnp.asarray(rng.normal(size=(3, 17)), jnp.float32)
  no_images = jnp.zeros((3, 0, 1, 1, 3), jnp.float32)
  model = ACT(c)
  a_hat, _ = model.apply(variables, qpos, no_images, train=False)
  assert a_hat.shape == (3, 8, 14) and np.all(np.isfinite(a_hat))
  moved = model.apply(variables, qpos.at[:, 14:].add(0.5), no_images, train=False)[0]
  assert np.abs(np.asarray(moved) - np.asarray(a_hat)).max() > 1e-4
  with pytest.raises(ValueError, match=r'qpos must be \(B, 17\)'):
    model.apply(variables, qpos[:, :14], no_images, train=False)


def test_second_camera_changes_the_prediction(tiny):
  cfg, variables = tiny
  model = ACT(tiny_config(camera_names=('a', 'b')))
  qpos, images, _, _ = _inputs(1, 2)
  out = model.apply(variables, qpos, images, train=False)[0]
  out2 = model.apply(variables, qpos, images.at[:, 1].set(1.0 - images[:, 1]), train=False)[0]
  assert np.abs(np.asarray(out) - np.asarray(out2)).max() > 1e-4


def test_jit_matches_unjitted(tiny):
  cfg, variables = tiny
  model = ACT(cfg)
  qpos, images, actions, is_pad = _inputs(2, 1)
  eager = model.apply(variables, qpos, images, actions, is_pad, train=False, rngs={'latent': KEY(3)})
  jitted = jax.jit(lambda v, q, i, a, p, r: model.apply(v, q, i, a, p, train=False, rngs={'latent': r}))(
    variables, qpos, images, actions, is_pad, KEY(3)
  )
  for x, y in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5, rtol=1e-5)


def test_eval_deterministic_and_dropout_active_in_train(tiny):
  cfg, variables = tiny
  model = ACT(cfg)
  qpos, images, _, _ = _inputs(2, 1)
  e1 = model.apply(variables, qpos, images, train=False, rngs={'dropout': KEY(1)})[0]
  e2 = model.apply(variables, qpos, images, train=False, rngs={'dropout': KEY(2)})[0]
  np.testing.assert_array_equal(np.asarray(e1), np.asarray(e2))
  t1 = model.apply(variables, qpos, images, train=True, rngs={'dropout': KEY(1)})[0]
  t1b = model.apply(variables, qpos, images, train=True, rngs={'dropout': KEY(1)})[0]
  t2 = model.apply(variables, qpos, images, train=True, rngs={'dropout': KEY(2)})[0]
  np.testing.assert_array_equal(np.asarray(t1), np.asarray(t1b))
  assert np.abs(np.asarray(t1) - np.asarray(t2)).max() > 1e-4
  assert np.abs(np.asarray(t1) - np.asarray(e1)).max() > 1e-4


def test_cvae_latent_sampling_and_padding_mask(tiny):
  cfg, variables = tiny
  model = ACT(cfg)
  qpos, images, actions, is_pad = _inputs(2, 1)
  run = lambda a, r: model.apply(variables, qpos, images, a, is_pad, train=False, rngs={'latent': r})
  out1, (mu1, lv1) = run(actions, KEY(1))
  out2, (mu2, lv2) = run(actions, KEY(2))
  np.testing.assert_array_equal(np.asarray(mu1), np.asarray(mu2))  # posterior depends on data only
  assert np.abs(np.asarray(out1) - np.asarray(out2)).max() > 1e-5  # the sample depends on the rng
  # Padded steps are masked out of the CVAE encoder; valid steps are not.
  pad_changed = jnp.where(is_pad[..., None], 50.0, actions)
  _, (mu3, lv3) = run(pad_changed, KEY(1))
  np.testing.assert_allclose(np.asarray(mu3), np.asarray(mu1), atol=1e-5)
  np.testing.assert_allclose(np.asarray(lv3), np.asarray(lv1), atol=1e-5)
  _, (mu4, _) = run(actions.at[:, 0].add(1.0), KEY(1))
  assert np.abs(np.asarray(mu4) - np.asarray(mu1)).max() > 1e-5
  with pytest.raises(ValueError, match="'latent'"):
    model.apply(variables, qpos, images, actions, is_pad, train=False)


def test_use_cvae_false_removes_the_encoder(tiny):
  cfg, variables = tiny
  c = tiny_config(use_cvae=False)
  shapes = jax.eval_shape(lambda r: init_params(c, r, (H, W)), jax.random.key(0))
  assert not any(k.startswith('cvae') for k in shapes['params'])
  assert count_params(shapes['params']) < count_params(variables['params'])
  no_cvae = {
    'params': {k: v for k, v in variables['params'].items() if not k.startswith('cvae')},
    'frozen_bn': variables['frozen_bn'],
  }
  qpos, images, actions, is_pad = _inputs(2, 1)
  a_hat, (mu, logvar) = ACT(c).apply(no_cvae, qpos, images, actions, is_pad, train=False)
  assert mu is None and logvar is None
  # z = 0 always: same as the CVAE model at inference.
  ref = ACT(cfg).apply(variables, qpos, images, train=False)[0]
  np.testing.assert_allclose(np.asarray(a_hat), np.asarray(ref), atol=1e-6)


def test_seven_decoder_layers_all_applied(tiny):
  cfg, variables = tiny
  c = tiny_config(dec_layers=7)
  shapes = jax.eval_shape(lambda r: init_params(c, r, (H, W)), jax.random.key(0))
  assert sorted(k for k in shapes['params']['decoder'] if k.startswith('layer')) == [
    f'layer{i}' for i in range(7)
  ]
  v7 = _fill_like(shapes, variables)
  model = ACT(c)
  qpos, images, _, _ = _inputs(2, 1)
  out = model.apply(v7, qpos, images, train=False)[0]
  assert out.shape == (2, 8, 14) and np.all(np.isfinite(out))
  # Unlike the original (which returned the first layer's output), the last layer matters.
  v7b = jax.tree_util.tree_map(lambda x: x, v7)
  # (a kernel, not a bias: a constant shift would vanish in the post-norm LayerNorm)
  kernel = v7['params']['decoder']['layer6']['ffn']['linear2']['kernel']
  noise = np.random.default_rng(1).normal(scale=0.5, size=kernel.shape).astype(np.float32)
  v7b['params']['decoder']['layer6']['ffn']['linear2']['kernel'] = kernel + noise
  out_b = model.apply(v7b, qpos, images, train=False)[0]
  assert np.abs(np.asarray(out_b) - np.asarray(out)).max() > 1e-4


def test_bfloat16_compute(tiny):
  cfg, variables = tiny
  qpos, images, _, _ = _inputs(2, 1)
  ref = ACT(cfg).apply(variables, qpos, images, train=False)[0]
  bf16 = ACT(tiny_config(dtype='bfloat16'))
  out = jax.jit(lambda v, q, i: bf16.apply(v, q, i, train=False)[0])(variables, qpos, images)
  assert out.dtype == jnp.float32
  err = np.abs(np.asarray(out) - np.asarray(ref)).max() / (np.abs(np.asarray(ref)).max() + 1e-6)
  assert err < 0.1, err
  shapes = jax.eval_shape(lambda r: init_params(tiny_config(dtype='bfloat16'), r, (H, W)), jax.random.key(0))
  assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(shapes))


def test_bad_inputs_raise(tiny):
  cfg, variables = tiny
  model = ACT(cfg)
  qpos, images, actions, is_pad = _inputs(2, 1)
  with pytest.raises(ValueError, match='images'):
    model.apply(variables, qpos, jnp.concatenate([images, images], 1), train=False)
  with pytest.raises(ValueError, match='actions'):
    model.apply(
      variables, qpos, images, actions[:, :-1], is_pad[:, :-1], train=False, rngs={'latent': KEY(0)}
    )
  with pytest.raises(ValueError, match='qpos'):
    model.apply(variables, qpos[:, :7], images, train=False)
  with pytest.raises(ValueError, match='nheads'):
    init_params(tiny_config(nheads=5), KEY(0), (H, W))
  with pytest.raises(ValueError, match='dtype'):
    init_params(tiny_config(dtype='float16'), KEY(0), (H, W))
  with pytest.raises(ValueError, match='maxpool_impl must be one of'):
    init_params(tiny_config(maxpool_impl='avg'), KEY(0), (H, W))
  with pytest.raises(ValueError, match='conv_impl must be one of'):
    init_params(tiny_config(conv_impl='im2col'), KEY(0), (H, W))


def test_position_encodings_match_their_formulas():
  h, w, f = 3, 5, 8
  pe = sine_position_embedding_2d(h, w, f)
  assert pe.shape == (h, w, 2 * f)
  for y, x, c in [(0, 0, 0), (2, 4, 3), (1, 3, 8), (2, 1, 13)]:
    axis_pos, idx = ((y + 1) / (h + 1e-6), c) if c < f else ((x + 1) / (w + 1e-6), c - f)
    angle = axis_pos * 2 * math.pi / 10000 ** (2 * (idx // 2) / f)
    ref = math.sin(angle) if idx % 2 == 0 else math.cos(angle)
    assert abs(pe[y, x, c] - ref) < 1e-5
  table = sinusoid_table(10, 6)
  for p, j in [(0, 0), (0, 1), (7, 2), (9, 5)]:
    angle = p / 10000 ** (2 * (j // 2) / 6)
    assert abs(table[p, j] - (math.sin(angle) if j % 2 == 0 else math.cos(angle))) < 1e-6


def _torch_mha(w, p):
  return {
    'in_proj_kernel': w[f'{p}in_proj_weight'].T,
    'in_proj_bias': w[f'{p}in_proj_bias'],
    'out_proj': {'kernel': w[f'{p}out_proj.weight'].T, 'bias': w[f'{p}out_proj.bias']},
  }


def _torch_layer_params(w, prefix, attn_names):
  tree = {ours: _torch_mha(w, f'{prefix}/{theirs}.') for ours, theirs in attn_names}
  tree['ffn'] = {
    n: {'kernel': w[f'{prefix}/{n}.weight'].T, 'bias': w[f'{prefix}/{n}.bias']}
    for n in ('linear1', 'linear2')
  }
  for n in ('norm1', 'norm2', 'norm3'):
    if f'{prefix}/{n}.weight' in w:
      tree[n] = {'scale': w[f'{prefix}/{n}.weight'], 'bias': w[f'{prefix}/{n}.bias']}
  return {'params': tree}


def test_layers_match_torch_building_blocks():
  """Against torch's nn.MultiheadAttention / nn.TransformerEncoderLayer / nn.TransformerDecoderLayer
  (the blocks DETR's layers are built from; with no position embedding the layers coincide).
  Fixture made by act_jax/fixtures/make_resnet_fixture.py."""
  path = os.path.join(os.path.dirname(__file__), os.pardir, 'act_jax', 'fixtures', 'torch_layers.npz')
  with np.load(path) as z:
    w = {k: z[k] for k in z.files}
  bf = lambda x: np.swapaxes(x, 0, 1)  # torch (L, B, D) <-> ours (B, L, D)
  mha = MultiHeadAttention(16, 4, 0.0)
  out = mha.apply(
    {'params': _torch_mha(w, 'mha/')},
    bf(w['mha_q']),
    bf(w['mha_kv']),
    bf(w['mha_kv']),
    jnp.asarray(w['mha_mask']),
    train=False,
  )
  np.testing.assert_allclose(bf(np.asarray(out)), w['mha_out'], atol=2e-5, rtol=1e-4)
  enc = EncoderLayer(16, 4, 32, 0.0)
  out = enc.apply(
    _torch_layer_params(w, 'enc', [('self_attn', 'self_attn')]),
    bf(w['enc_src']),
    None,
    jnp.asarray(w['enc_mask']),
    train=False,
  )
  np.testing.assert_allclose(bf(np.asarray(out)), w['enc_out'], atol=2e-5, rtol=1e-4)
  dec = DecoderLayer(16, 4, 32, 0.0)
  zeros = lambda x: np.zeros_like(bf(x))
  out = dec.apply(
    _torch_layer_params(w, 'dec', [('self_attn', 'self_attn'), ('cross_attn', 'multihead_attn')]),
    bf(w['dec_tgt']),
    bf(w['dec_memory']),
    zeros(w['dec_memory']),
    zeros(w['dec_tgt']),
    train=False,
  )
  np.testing.assert_allclose(bf(np.asarray(out)), w['dec_out'], atol=2e-5, rtol=1e-4)


def test_module_is_hashable_and_keeps_a_frozen_config():
  cfg = tiny_config()
  model = ACT(cfg)
  assert hash(model) == hash(ACT(tiny_config())) and model == ACT(tiny_config())  # usable as a static jit arg
  cfg.hidden_dim = 64
  assert model.config.hidden_dim == 32


@pytest.mark.slow
def test_gradients_reach_every_parameter(tiny):
  """Every trainable parameter gets a gradient from the ACT loss, except the first decoder layer's
  self-attention projections of q, k and v: its targets are zeros, so its values are the constant bias
  b_v whatever the attention weights (a property of the original's architecture, kept). At init that layer's
  biases are zero (torch MHA init), so the attention output b_v is 0 (no gradient for out_proj's kernel) and
  the self-attention output is exactly 0 (none for norm1's scale either), until the biases move."""
  cfg, variables = tiny
  model = ACT(cfg)
  qpos, images, actions, is_pad = _inputs(2, 1)

  def loss_fn(params):
    a_hat, (mu, logvar) = model.apply(
      {**variables, 'params': params},
      qpos,
      images,
      actions,
      is_pad,
      train=True,
      rngs={'dropout': KEY(5), 'latent': KEY(6)},
    )
    return act_loss(a_hat, actions, is_pad, mu, logvar, cfg.kl_weight)[0]

  grads = jax.jit(jax.grad(loss_fn))(variables['params'])
  d = cfg.hidden_dim
  for path, g in jax.tree_util.tree_leaves_with_path(grads):
    name = jax.tree_util.keystr(path)
    g = np.asarray(g)
    assert np.all(np.isfinite(g)), name
    if "['decoder']['layer0']['self_attn']['in_proj_kernel']" in name:
      assert np.abs(g).max() == 0.0, name
    elif (
      "['decoder']['layer0']['norm1']['scale']" in name
      or "['decoder']['layer0']['self_attn']['out_proj']['kernel']" in name
    ):
      assert np.abs(g).max() == 0.0, name
    elif "['decoder']['layer0']['self_attn']['in_proj_bias']" in name:
      assert np.abs(g[: 2 * d]).max() == 0.0 and np.abs(g[2 * d :]).max() > 0, name
    else:
      assert np.abs(g).max() > 0, f'no gradient reaches {name}'


@pytest.mark.parametrize(
  'options',
  [
    {'fold_frozen_bn': True},
    {'fold_frozen_bn': True, 'stem_space_to_depth': True, 'maxpool_impl': 'strided_max'},
    {
      'fold_frozen_bn': True,
      'stem_space_to_depth': True,
      'maxpool_impl': 'separable',
      'stem_relu_after_pool': True,
    },
    {'conv_impl': 'xla'},
    {'conv_impl': 'patches', 'stem_space_to_depth': True},
  ],
)
def test_folded_frozen_bn_gives_the_same_predictions(tiny, options):
  """config.fold_frozen_bn (alone, and with the stem options stem_space_to_depth and
  maxpool_impl='strided_max', and every stem option together) computes the same function with the same variables (float32 arithmetic)."""
  cfg, variables = tiny
  rng = np.random.default_rng(5)
  # non-trivial frozen statistics, as ImageNet weights or calibration would give
  stats = jax.tree.map(
    lambda v: jnp.asarray(rng.uniform(0.5, 1.5, v.shape), jnp.float32), variables['frozen_bn']
  )
  variables = {**variables, 'frozen_bn': stats}
  folded_cfg = tiny_config(**options)
  qpos, images, actions, is_pad = _inputs(2, 1)
  with jax.default_matmul_precision('float32'):
    ref = ACT(cfg).apply(variables, qpos, images, actions, is_pad, train=False, rngs={'latent': KEY(3)})
    got = ACT(folded_cfg).apply(
      variables, qpos, images, actions, is_pad, train=False, rngs={'latent': KEY(3)}
    )
  for x, y in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-4, rtol=1e-4)
