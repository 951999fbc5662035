"""torchvision ResNet-18 -> Flax conversion against outputs torchvision computed (fixture made offline)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from act_jax import train as train_lib
from act_jax.backbone import ResNet18
from act_jax.convert import (
  convert_resnet18,
  export_resnet18,
  load_backbone_weights,
  load_state_dict,
  read_torch_file,
  resnet18_key_map,
)
from act_jax.model import default_config, init_params
from experiments.configs import paper

FIXTURES = os.path.join(os.path.dirname(__file__), os.pardir, 'act_jax', 'fixtures')
NPZ = os.path.join(FIXTURES, 'resnet18_stem_layer12.npz')


@pytest.fixture(scope='module')
def fixture():
  with np.load(NPZ) as z:
    return {k: z[k] for k in z.files}


def _nchw(x):
  return np.transpose(np.asarray(x), (0, 3, 1, 2))


def test_converted_backbone_reproduces_torchvision(fixture):
  sd = {k[len('sd/') :]: v for k, v in fixture.items() if k.startswith('sd/')}
  variables = convert_resnet18(sd, stages=2)
  x = jnp.asarray(np.transpose(fixture['input'], (0, 2, 3, 1)))  # NCHW -> NHWC
  outs = jax.jit(lambda v, x: ResNet18(stages=2).apply(v, x, return_stages=True))(variables, x)
  for name in ('stem', 'layer1', 'layer2'):
    ref = fixture[f'out_{name}']
    got = _nchw(outs[name])
    assert got.shape == ref.shape, name
    err = np.abs(got - ref).max()
    print(f'{name}: max abs err {err:.2e} (max |ref| {np.abs(ref).max():.2f})')
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=1e-4)


def test_torch_free_pth_reader_matches_the_npz(fixture):
  sd = read_torch_file(os.path.join(FIXTURES, 'resnet18_stem.pth'))
  assert set(sd) == {k[len('sd/') :] for k in fixture if k.startswith(('sd/conv1', 'sd/bn1'))}
  for k, v in sd.items():
    np.testing.assert_array_equal(v, fixture['sd/' + k].astype(v.dtype))
  assert sd['conv1.weight'].dtype == np.float32 and sd['bn1.num_batches_tracked'].dtype == np.int64
  cases = read_torch_file(os.path.join(FIXTURES, 'torch_save_cases.pth'))
  base = np.arange(24, dtype=np.float32).reshape(4, 6)
  np.testing.assert_array_equal(cases['transposed'], base.T)
  np.testing.assert_array_equal(cases['offset_slice'], base[1:3, 2:])
  assert cases['half'].dtype == np.float16
  np.testing.assert_allclose(cases['half'], np.linspace(-2, 2, 7), atol=1e-3)
  np.testing.assert_array_equal(cases['long'], [3, -1, 7])
  np.testing.assert_array_equal(cases['bool'], [True, False, True])
  assert cases['scalar'].shape == () and float(cases['scalar']) == 2.5


def _full_synthetic_state_dict(seed=0):
  rng = np.random.default_rng(seed)
  sd = {k: rng.normal(size=shape).astype(np.float32) for k, (_, _, shape) in resnet18_key_map(4).items()}
  sd['fc.weight'] = np.zeros((1000, 512), np.float32)
  sd['fc.bias'] = np.zeros((1000,), np.float32)
  sd['bn1.num_batches_tracked'] = np.array(0)
  return sd


def test_full_state_dict_matches_the_module_tree():
  sd = _full_synthetic_state_dict()
  converted = convert_resnet18(sd)
  shapes = jax.eval_shape(ResNet18().init, jax.random.key(0), jnp.zeros((1, 64, 64, 3)))
  for collection in ('params', 'frozen_bn'):
    assert jax.tree_util.tree_structure(shapes[collection]) == jax.tree_util.tree_structure(
      converted[collection]
    )
    for a, b in zip(
      jax.tree_util.tree_leaves(shapes[collection]), jax.tree_util.tree_leaves(converted[collection])
    ):
      assert a.shape == b.shape
  np.testing.assert_array_equal(
    converted['params']['layer3_0']['downsample_conv']['kernel'][0, 0],
    sd['layer3.0.downsample.0.weight'][:, :, 0, 0].T,
  )
  np.testing.assert_array_equal(
    converted['frozen_bn']['layer4_1']['bn2']['var'], sd['layer4.1.bn2.running_var']
  )
  # Prefixed keys (e.g. a model that holds the backbone) and .npz files.
  prefixed = {f'model.backbone.{k}': v for k, v in sd.items()}
  prefixed['model.head.weight'] = np.zeros(3)
  again = convert_resnet18(prefixed, prefix='model.backbone.')
  np.testing.assert_array_equal(again['params']['conv1']['kernel'], converted['params']['conv1']['kernel'])


def test_npz_source_and_load_into_act_variables(tmp_path):
  cfg = default_config()
  cfg.hidden_dim, cfg.nheads, cfg.dim_feedforward, cfg.chunk_size = 16, 2, 32, 4
  shapes = jax.eval_shape(lambda r: init_params(cfg, r, (64, 64)), jax.random.key(0))
  variables = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
  sd = _full_synthetic_state_dict(1)
  path = tmp_path / 'r18.npz'
  np.savez(path, **sd)
  assert set(load_state_dict(str(path))) == set(sd)
  loaded = load_backbone_weights(variables, str(path))
  np.testing.assert_array_equal(
    loaded['params']['backbone']['layer2_1']['conv2']['kernel'],
    sd['layer2.1.conv2.weight'].transpose(2, 3, 1, 0),
  )
  np.testing.assert_array_equal(loaded['frozen_bn']['backbone']['bn1']['scale'], sd['bn1.weight'])
  assert loaded['params']['query_embed'] is variables['params']['query_embed']  # rest untouched


def test_clear_errors():
  sd = _full_synthetic_state_dict()
  broken = dict(sd)
  del broken['layer2.0.downsample.0.weight']
  with pytest.raises(ValueError, match=r'missing keys.*layer2\.0\.downsample\.0\.weight'):
    convert_resnet18(broken)
  broken = dict(sd)
  broken['layer1.0.conv1.weight'] = np.zeros((64, 64, 1, 1), np.float32)
  with pytest.raises(ValueError, match=r'wrong shapes.*layer1\.0\.conv1\.weight.*\(64, 64, 3, 3\)'):
    convert_resnet18(broken)
  with pytest.raises(ValueError, match='unknown keys.*prefix'):
    convert_resnet18({f'backbone.{k}': v for k, v in sd.items()})
  with pytest.raises(ValueError, match='prefix'):
    convert_resnet18(sd, prefix='nothing.')
  with pytest.raises(ValueError, match='does not exist'):
    convert_resnet18('/nonexistent/resnet18.pth')


def test_train_state_starts_from_config_backbone_weights(tmp_path):
  """config.backbone_weights puts a torchvision state dict into the initial train state."""
  m = default_config()
  m.hidden_dim, m.nheads, m.dim_feedforward, m.chunk_size = 16, 2, 32, 4
  m.enc_layers = m.cvae_enc_layers = 1
  config = paper.training_config(m)
  config.data.image_height, config.data.image_width = 64, 64
  sd = _full_synthetic_state_dict(2)
  path = tmp_path / 'r18.npz'
  np.savez(path, **sd)
  config.backbone_weights = str(path)
  state = train_lib.create_train_state(config, jax.random.PRNGKey(0))
  np.testing.assert_array_equal(
    state.params['backbone']['layer4_0']['conv1']['kernel'], sd['layer4.0.conv1.weight'].transpose(2, 3, 1, 0)
  )
  np.testing.assert_array_equal(
    state.model_state['frozen_bn']['backbone']['layer1_0']['bn2']['mean'], sd['layer1.0.bn2.running_mean']
  )
  config.backbone_weights = str(tmp_path / 'missing.pth')
  with pytest.raises(ValueError, match='backbone_weights'):
    train_lib.create_train_state(config, jax.random.PRNGKey(0))


def test_export_resnet18_is_the_inverse_of_convert():
  """Flax backbone -> torchvision-layout state dict -> Flax backbone gives the same arrays back."""
  variables = ResNet18().init(jax.random.PRNGKey(3), jnp.zeros((1, 32, 32, 3)))
  rng = np.random.default_rng(0)
  frozen = jax.tree.map(lambda x: rng.normal(size=x.shape).astype(np.float32), variables['frozen_bn'])
  backbone = {'params': variables['params'], 'frozen_bn': frozen}
  sd = export_resnet18(backbone)
  assert set(sd) == set(resnet18_key_map())
  assert sd['layer2.0.downsample.0.weight'].shape == (128, 64, 1, 1)
  back = convert_resnet18(sd)
  for col in ('params', 'frozen_bn'):
    for a, b in zip(jax.tree.leaves(backbone[col]), jax.tree.leaves(back[col])):
      np.testing.assert_array_equal(np.asarray(a), b)
  with pytest.raises(ValueError, match='backbone has no'):
    export_resnet18({'params': {}, 'frozen_bn': {}})
