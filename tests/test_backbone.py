"""ResNet-18 backbone: stride, frozen batch norm collection and its arithmetic."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from act_jax import backbone
from act_jax.backbone import FROZEN_BN_EPS, FrozenBatchNorm, ResNet18, calibrate_frozen_bn


def test_output_stride_and_channels():
  shapes = jax.eval_shape(ResNet18().init, jax.random.key(0), jnp.zeros((1, 480, 640, 3)))
  out = jax.eval_shape(ResNet18().apply, shapes, jnp.zeros((2, 480, 640, 3)))
  assert out.shape == (2, 15, 20, 512)  # stride 32, as in ACT
  stages = jax.eval_shape(
    lambda v, x: ResNet18().apply(v, x, return_stages=True), shapes, jnp.zeros((1, 64, 96, 3))
  )
  assert {k: v.shape for k, v in stages.items()} == {
    'stem': (1, 16, 24, 64),
    'layer1': (1, 16, 24, 64),
    'layer2': (1, 8, 12, 128),
    'layer3': (1, 4, 6, 256),
    'layer4': (1, 2, 3, 512),
  }
  assert set(shapes) == {'params', 'frozen_bn'}
  # conv kernels only in params (no bias: the BN follows), BN vectors only in frozen_bn
  conv_leaves = jax.tree_util.tree_leaves_with_path(shapes['params'])
  assert all(jax.tree_util.keystr(p).endswith("['kernel']") for p, _ in conv_leaves)
  assert len(conv_leaves) == 20
  assert set(shapes['frozen_bn']['bn1']) == {'scale', 'bias', 'mean', 'var'}


def test_frozen_batch_norm_formula_and_identity_init():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(2, 3, 3, 5)).astype(np.float32)
  bn = FrozenBatchNorm()
  v = bn.init(jax.random.key(0), x)
  np.testing.assert_allclose(bn.apply(v, x), x / np.sqrt(1 + FROZEN_BN_EPS), rtol=1e-6)
  stats = {
    'scale': rng.uniform(0.5, 2, 5),
    'bias': rng.normal(size=5),
    'mean': rng.normal(size=5),
    'var': rng.uniform(0.1, 2, 5),
  }
  stats = {k: jnp.asarray(s, jnp.float32) for k, s in stats.items()}
  ref = (x - stats['mean']) / np.sqrt(stats['var'] + 1e-5) * stats['scale'] + stats['bias']
  np.testing.assert_allclose(bn.apply({'frozen_bn': stats}, x), ref, rtol=1e-5, atol=1e-6)
  # Applying never asks for a mutable collection: the statistics cannot change during training.
  out, mutated = bn.apply({'frozen_bn': stats}, x, mutable=['frozen_bn'])
  for k in stats:
    np.testing.assert_array_equal(mutated['frozen_bn'][k], stats[k])


def test_calibrate_frozen_bn_stores_batch_statistics_and_normalises():
  """One calibration pass stores each batch norm's batch mean/var (numpy reference); the frozen
  network then reproduces that pass, and a stage's output is normalised per channel."""
  x = jax.random.normal(jax.random.PRNGKey(0), (6, 5, 7, 3)) * 3.0 + 2.0
  bn = backbone.FrozenBatchNorm()
  v = bn.init(jax.random.PRNGKey(1), x)
  v2 = backbone.calibrate_frozen_bn(bn.apply, v, x)
  xn = np.asarray(x, np.float64)
  np.testing.assert_allclose(v2['frozen_bn']['mean'], xn.mean((0, 1, 2)), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(v2['frozen_bn']['var'], xn.var((0, 1, 2)), rtol=1e-5)
  y = np.asarray(bn.apply(v2, x), np.float64)
  np.testing.assert_allclose(y.mean((0, 1, 2)), 0.0, atol=1e-5)
  np.testing.assert_allclose(y.var((0, 1, 2)), 1.0, rtol=1e-3)
  np.testing.assert_array_equal(v['frozen_bn']['mean'], 0.0)  # the input variables are untouched

  net = backbone.ResNet18(stages=2)
  imgs = jax.random.uniform(jax.random.PRNGKey(2), (4, 64, 64, 3))
  nv = net.init(jax.random.PRNGKey(3), imgs)
  calibrated = backbone.calibrate_frozen_bn(net.apply, nv, imgs)
  out_pass, _ = net.apply(nv, imgs, mutable=['frozen_bn', backbone.CALIBRATE_COLLECTION])  # the pass itself
  np.testing.assert_allclose(net.apply(calibrated, imgs), out_pass, rtol=1e-5, atol=1e-5)
  changed = [
    not np.allclose(a, b)
    for a, b in zip(jax.tree.leaves(nv['frozen_bn']), jax.tree.leaves(calibrated['frozen_bn']))
  ]
  assert sum(changed) == 2 * len(jax.tree.leaves(calibrated['frozen_bn'])) // 4  # every mean and var


def test_folded_batch_norm_same_variables_outputs_gradients_and_calibration():
  """fold_bn=True: the same variables (init included), outputs and kernel gradients as the unfolded
  network, to float32 rounding; calibration passes run unfolded and store the same statistics."""
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 64, 96, 3))
  plain, folded = ResNet18(), ResNet18(fold_bn=True)
  v_plain, v_folded = plain.init(jax.random.PRNGKey(1), x), folded.init(jax.random.PRNGKey(1), x)
  assert jax.tree.structure(v_plain) == jax.tree.structure(v_folded)
  for a, b in zip(jax.tree.leaves(v_plain), jax.tree.leaves(v_folded)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  rng = np.random.default_rng(0)
  frozen = jax.tree.map(
    lambda v: jnp.asarray(rng.uniform(0.5, 1.5, v.shape), jnp.float32), v_plain['frozen_bn']
  )
  variables = {'params': v_plain['params'], 'frozen_bn': frozen}

  def loss(net, params):
    return jnp.mean(jnp.square(net.apply({'params': params, 'frozen_bn': frozen}, x)))

  with jax.default_matmul_precision('float32'):
    y_plain, y_folded = plain.apply(variables, x), folded.apply(variables, x)
    g_plain = jax.grad(lambda p: loss(plain, p))(variables['params'])
    g_folded = jax.grad(lambda p: loss(folded, p))(variables['params'])
  scale = float(jnp.max(jnp.abs(y_plain)))
  np.testing.assert_allclose(np.asarray(y_folded), np.asarray(y_plain), atol=1e-5 * scale)
  for a, b in zip(jax.tree.leaves(g_plain), jax.tree.leaves(g_folded)):
    np.testing.assert_allclose(
      np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-4 * float(jnp.max(jnp.abs(a)))
    )
  cal_plain = calibrate_frozen_bn(plain.apply, v_plain, x)['frozen_bn']
  cal_folded = calibrate_frozen_bn(folded.apply, v_folded, x)['frozen_bn']
  for a, b in zip(jax.tree.leaves(cal_plain), jax.tree.leaves(cal_folded)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_space_to_depth_conv_matches_strided_conv_values_and_gradients():
  """_s2d_conv is the 7x7 stride-2 pad-3 convolution (even and odd sizes), values and gradients."""
  rng = np.random.default_rng(0)
  w = jnp.asarray(rng.normal(size=(7, 7, 3, 8)), jnp.float32)

  def plain(x, w):
    return _lax_conv(x, w, 2, 3)

  for shape in ((2, 32, 48, 3), (1, 15, 22, 3)):
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    with jax.default_matmul_precision('float32'):
      ref, got = plain(x, w), backbone._s2d_conv(x, w, 2, 3)  # pylint: disable=protected-access
      g_ref = jax.grad(lambda w: jnp.sum(jnp.sin(plain(x, w))))(w)
      g_got = jax.grad(lambda w: jnp.sum(jnp.sin(backbone._s2d_conv(x, w, 2, 3))))(w)  # pylint: disable=protected-access
    assert got.shape == ref.shape
    scale = float(jnp.max(jnp.abs(ref)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-5 * scale)
    np.testing.assert_allclose(
      np.asarray(g_got), np.asarray(g_ref), atol=1e-5 * float(jnp.max(jnp.abs(g_ref)))
    )


def test_resnet_stem_options_same_variables_outputs_and_gradients():
  """stem_space_to_depth and maxpool_impl='strided_max' (alone, with fold_bn, in calibration): the
  same variables, outputs and kernel gradients as the default network."""
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 32, 48, 3))
  plain = ResNet18(stages=2, conv_impl='xla')
  v = plain.init(jax.random.PRNGKey(1), x)
  rng = np.random.default_rng(0)
  frozen = jax.tree.map(lambda a: jnp.asarray(rng.uniform(0.5, 1.5, a.shape), jnp.float32), v['frozen_bn'])
  variables = {'params': v['params'], 'frozen_bn': frozen}

  def run(net):
    loss = lambda p: jnp.mean(jnp.square(net.apply({'params': p, 'frozen_bn': frozen}, x)))
    with jax.default_matmul_precision('float32'):
      return net.apply(variables, x), jax.grad(loss)(variables['params'])

  y_ref, g_ref = run(plain)
  scale = float(jnp.max(jnp.abs(y_ref)))
  for kw in (
    {'stem_space_to_depth': True},
    {'maxpool_impl': 'strided_max'},
    {'maxpool_impl': 'separable'},
    {'stem_space_to_depth': True, 'maxpool_impl': 'strided_max', 'fold_bn': True},
  ):
    net = ResNet18(stages=2, **kw)
    v_net = net.init(jax.random.PRNGKey(1), x)
    assert jax.tree.structure(v_net) == jax.tree.structure(v)
    for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(v_net)):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    y, g = run(net)
    np.testing.assert_allclose(np.asarray(y), np.asarray(y_ref), atol=1e-5 * scale, err_msg=str(kw))
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g)):
      np.testing.assert_allclose(
        np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-4 * float(jnp.max(jnp.abs(a))), err_msg=str(kw)
      )
    cal_ref = calibrate_frozen_bn(plain.apply, v, x)['frozen_bn']
    cal = calibrate_frozen_bn(net.apply, v_net, x)['frozen_bn']
    for a, b in zip(jax.tree.leaves(cal_ref), jax.tree.leaves(cal)):
      np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5, err_msg=str(kw))


@pytest.mark.parametrize('impl', ['strided_max', 'separable'])
@pytest.mark.parametrize('shape', [(2, 15, 22, 4), (1, 16, 9, 3)])
def test_max_pool_impls_values_and_gradients(impl, shape):
  """Each pool implementation: exactly nn.max_pool's values (odd and even sizes); the same gradient
  without ties (random floats) and through a ReLU whose zeros tie in many windows."""
  x = jax.random.normal(jax.random.PRNGKey(0), shape)  # (N, H, W, C)
  pool = backbone.max_pool_3x3_s2
  for inp in (x, jax.nn.relu(x)):
    np.testing.assert_array_equal(np.asarray(pool(inp, impl)), np.asarray(pool(inp)))
  ct = jax.random.normal(jax.random.PRNGKey(1), pool(x).shape)
  for f in (lambda v, i: pool(v, i), lambda v, i: pool(jax.nn.relu(v), i)):
    g_ref = jax.grad(lambda v: jnp.sum(f(v, 'reduce_window') * ct))(x)
    g = jax.grad(lambda v: jnp.sum(f(v, impl) * ct))(x)
    # 'separable' adds an entry's gradients from its (overlapping) windows in another order
    np.testing.assert_allclose(
      np.asarray(g), np.asarray(g_ref), rtol=0, atol=0 if impl == 'strided_max' else 1e-6
    )


@pytest.mark.parametrize('dtype', [jnp.float32, jnp.bfloat16])
def test_stem_relu_after_pool_is_bit_identical(dtype):
  """ReLU and the max pool commute exactly: for every pool implementation, the network with the
  stem's ReLU after the pool gives the same outputs and parameter gradients, bit for bit."""
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 30, 44, 3))
  for impl in backbone.MAXPOOL_IMPLS:
    nets = [
      ResNet18(stages=1, dtype=dtype, maxpool_impl=impl, stem_relu_after_pool=after)
      for after in (False, True)
    ]
    v = nets[0].init(jax.random.PRNGKey(1), x)
    outs = []
    for net in nets:
      loss = lambda p, net=net: jnp.sum(net.apply({**v, 'params': p}, x).astype(jnp.float32) ** 2)
      outs.append((net.apply(v, x), jax.grad(loss)(v['params'])))
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
      assert a.dtype == b.dtype
      np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32), err_msg=impl)


def test_stem_relu_after_pool_moves_the_relu_to_the_pooled_tensor(monkeypatch):
  """The switch does what it says: the stem's (first) ReLU sees the conv output, or the pooled one."""
  x = jnp.zeros((1, 30, 44, 3))
  seen = []
  relu = backbone.nn.relu
  monkeypatch.setattr(backbone.nn, 'relu', lambda a: seen.append(a.shape) or relu(a))
  for after, shape in ((False, (1, 15, 22, 64)), (True, (1, 8, 11, 64))):
    seen.clear()
    net = ResNet18(stages=1, stem_relu_after_pool=after)
    net.apply(net.init(jax.random.PRNGKey(0), x), x)
    assert seen[0] == shape, (after, seen[:2])


def test_max_pool_rejects_unknown_impl():
  x = jnp.zeros((1, 4, 4, 1))
  pool = backbone.max_pool_3x3_s2
  with pytest.raises(ValueError, match='strided_max'):
    pool(x, 'avg')


def _lax_conv(x, w, stride, pad):
  return jax.lax.conv_general_dilated(
    x, w, (stride, stride), ((pad, pad), (pad, pad)), dimension_numbers=('NHWC', 'HWIO', 'NHWC')
  )


@pytest.mark.parametrize(
  'x_shape, kernel, stride, c_out',
  [
    ((2, 32, 40, 3), 7, 2, 8),  # the stem
    ((1, 15, 22, 3), 7, 2, 4),  # odd sizes
    ((2, 4, 5, 16), 3, 1, 8),  # a late-stage map
    ((2, 2, 3, 8), 3, 1, 8),  # layer4 at 64x80: fewer positions than taps
    ((2, 4, 5, 8), 3, 2, 16),  # strided 3x3 onto 2x3
    ((1, 9, 7, 8), 1, 2, 16),  # the 1x1 stride-2 shortcut, no padding
  ],
)
def test_patches_conv_matches_xla_conv_values_and_gradients(x_shape, kernel, stride, c_out):
  """conv2d(impl='patches') is lax.conv_general_dilated: values and both gradients."""
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=x_shape), jnp.float32)
  w = jnp.asarray(rng.normal(size=(kernel, kernel, x_shape[-1], c_out)), jnp.float32)
  pad = kernel // 2
  patches = lambda x, w: backbone.conv2d(x, w, stride, pad, 'patches')
  ref = lambda x, w: _lax_conv(x, w, stride, pad)
  with jax.default_matmul_precision('float32'):
    y_ref, y = ref(x, w), patches(x, w)
    g_ref = jax.grad(lambda x, w: jnp.sum(jnp.sin(ref(x, w))), argnums=(0, 1))(x, w)
    g = jax.grad(lambda x, w: jnp.sum(jnp.sin(patches(x, w))), argnums=(0, 1))(x, w)
  assert y.shape == y_ref.shape
  np.testing.assert_allclose(np.asarray(y), np.asarray(y_ref), atol=1e-5 * float(jnp.max(jnp.abs(y_ref))))
  for a, b in zip(g_ref, g):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-5 * float(jnp.max(jnp.abs(a))))


def _count_convs(net, x):
  v = jax.eval_shape(net.init, jax.random.PRNGKey(0), x)
  jaxpr = jax.make_jaxpr(net.apply)(v, x)
  names = [e.primitive.name for e in jaxpr.jaxpr.eqns]
  return names.count('conv_general_dilated'), names.count('dot_general')


def test_auto_conv_impl_uses_patches_for_small_maps_on_cpu_only(monkeypatch):
  """'auto': im2col for maps of <= PATCHES_MAX_POSITIONS positions on the CPU backend, XLA else."""
  assert backbone.resolve_conv_impl('auto', backbone.PATCHES_MAX_POSITIONS) == (
    'patches' if jax.default_backend() == 'cpu' else 'xla'
  )
  assert backbone.resolve_conv_impl('auto', backbone.PATCHES_MAX_POSITIONS + 1) == 'xla'
  assert backbone.resolve_conv_impl('xla', 1) == 'xla'
  assert backbone.resolve_conv_impl('patches', 10**6) == 'patches'
  x = jnp.zeros((1, 64, 80, 3))  # layer3 4x5 = 20 positions, layer4 2x3 = 6
  assert _count_convs(ResNet18(conv_impl='xla'), x) == (20, 0)
  assert _count_convs(ResNet18(conv_impl='patches'), x) == (0, 20)
  monkeypatch.setattr(jax, 'default_backend', lambda: 'cpu')
  assert _count_convs(ResNet18(), x) == (15, 5)  # the default is 'auto': layer4's five convolutions
  monkeypatch.setattr(jax, 'default_backend', lambda: 'gpu')
  assert _count_convs(ResNet18(), x) == (20, 0)


def test_resnet_conv_impls_same_variables_outputs_and_gradients():
  """The whole network through im2col: the same variables, features and kernel gradients as XLA's."""
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 48, 64, 3))  # layer4: 2x2 maps
  ref_net = ResNet18(conv_impl='xla')
  v = jax.jit(ref_net.init)(jax.random.PRNGKey(1), x)

  def run(model):
    loss = lambda p: jnp.mean(jnp.square(model.apply({'params': p, 'frozen_bn': v['frozen_bn']}, x)))
    with jax.default_matmul_precision('float32'):
      return jax.jit(model.apply)(v, x), jax.jit(jax.grad(loss))(v['params'])

  y_ref, g_ref = run(ref_net)
  for conv_impl in ('patches', 'auto'):
    net = ResNet18(conv_impl=conv_impl)
    v_net = jax.jit(net.init)(jax.random.PRNGKey(1), x)
    for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(v_net)):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    y, g = run(net)
    np.testing.assert_allclose(
      np.asarray(y), np.asarray(y_ref), atol=1e-5 * float(jnp.max(jnp.abs(y_ref))), err_msg=conv_impl
    )
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g)):
      np.testing.assert_allclose(
        np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-4 * float(jnp.max(jnp.abs(a))), err_msg=conv_impl
      )


def test_unknown_conv_impl_is_refused():
  x = jnp.zeros((1, 32, 32, 3))
  with pytest.raises(ValueError, match='patches'):
    ResNet18(conv_impl='cudnn').init(jax.random.PRNGKey(0), x)
  with pytest.raises(ValueError, match='patches'):
    backbone.conv2d(x, jnp.zeros((3, 3, 3, 4)), 1, 1, 'im2col')


@pytest.mark.parametrize('stride,pad,shared_input', [(1, 1, False), (2, 3, True)])
def test_looped_conv_under_vmap_equals_the_grouped_one(stride, pad, shared_input):
  """looped_conv under vmap(value_and_grad): XLA's convolution's values and both gradients, with one
  plain convolution per model (no grouped convolution); pointwise_conv is nn.Conv's 1x1 convolution."""
  k = jax.random.split(jax.random.PRNGKey(0), 3)
  x = jax.random.normal(k[0], (2, 9, 11, 4) if shared_input else (3, 2, 9, 11, 4))
  w = jax.random.normal(k[1], (3, 3, 3, 4, 5))

  def grads(conv):
    def loss(x, w):
      return jnp.sum(jnp.sin(conv(x, w, stride, pad)))

    fn = jax.vmap(jax.value_and_grad(loss, argnums=(0, 1)), in_axes=(None if shared_input else 0, 0))
    return jax.jit(fn).lower(x, w)

  ref, looped = grads(backbone._xla_conv), grads(backbone.looped_conv)  # pylint: disable=protected-access
  assert 'feature_group_count = 3' in ref.as_text() and 'feature_group_count = 3' not in looped.as_text()
  for a, b in zip(jax.tree.leaves(ref.compile()(x, w)), jax.tree.leaves(looped.compile()(x, w))):
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
  conv = nn.Conv(5, (1, 1), conv_general_dilated=backbone.pointwise_conv)
  plain = nn.Conv(5, (1, 1))
  v = plain.init(k[2], x)
  np.testing.assert_allclose(conv.apply(v, x), plain.apply(v, x), rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match='1x1 stride-1'):
    nn.Conv(5, (3, 3), conv_general_dilated=backbone.pointwise_conv).init(k[2], x)
