"""The FLOP counter behind the training benchmark's MFU, against XLA's own CPU cost analysis."""

import jax
import jax.numpy as jnp
import pytest

from act_jax import train as train_lib
from experiments.lib import cli, trace_reader
from experiments.bench import common
from experiments.bench import train as bench_train


def _loss(w, x):
  y = jax.lax.conv_general_dilated(x, w['conv'], (2, 2), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
  y = jax.nn.relu(y).reshape(y.shape[0], -1) @ w['dense']  # (4, 10)
  y = jax.lax.scan(lambda c, _: (c @ w['square'], None), y, None, length=3)[0]
  return (y**2).sum()


def test_jaxpr_flops_matches_hand_count_and_xla():
  w = {'conv': jnp.ones((3, 3, 16, 32)), 'dense': jnp.ones((16 * 16 * 32, 10)), 'square': jnp.ones((10, 10))}
  x = jnp.ones((4, 32, 32, 16))
  conv = 2 * 4 * 16 * 16 * 32 * 9 * 16
  dense = 2 * 4 * 8192 * 10
  square = 2 * 4 * 10 * 10
  assert common.jaxpr_flops(jax.make_jaxpr(_loss)(w, x)) == pytest.approx(conv + dense + 3 * square)
  # forward + backward (weights and input): every product counted three times
  grad = jax.grad(_loss, argnums=(0, 1))
  ours = common.jaxpr_flops(jax.make_jaxpr(grad)(w, x))
  assert ours == pytest.approx(3 * (conv + dense + 3 * square), rel=0.01)
  xla = bench_train._flops(jax.jit(grad).lower(w, x).compile())  # pylint: disable=protected-access
  assert ours == pytest.approx(xla, rel=0.06)  # XLA also counts elementwise ops and drops padding


def test_peak_flops_per_arithmetic():
  assert common.peak_flops('NVIDIA H100 80GB HBM3', 'bfloat16', None) == 989e12
  assert common.peak_flops('NVIDIA H100 80GB HBM3', 'float32', None) == 494e12
  assert common.peak_flops('NVIDIA H100 80GB HBM3', 'float32-full', None) == 67e12
  assert common.peak_flops('cpu', 'float32', None) is None
  assert common.peak_flops('cpu', 'float32', 2.0) == 2e12


def test_device_counts_and_scaling_efficiency():
  assert common.device_counts(1) == [1]
  assert common.device_counts(2) == [1, 2]
  assert common.device_counts(6) == [1, 2, 4, 6]
  assert common.device_counts(8) == [1, 2, 4, 8]
  assert common.scaling_efficiency(340.0, 4, 100.0) == pytest.approx(0.85)
  with pytest.raises(ValueError, match='devices'):
    common.device_counts(0)


@pytest.mark.integration
def test_profile_writes_a_trace_per_row(tmp_path, capsys):
  cli.call(
    bench_train,
    [
      '--config=tiny',
      '--batches=2',
      '--dtypes=float32',
      '--steps=1',
      '--parts=model',
      f'--profile={tmp_path}',
      '--profile_steps=1',
      '--fold_bn',
    ],
  )
  out = capsys.readouterr().out
  assert 'frozen BN folded' in out
  row = tmp_path / 'float32_b2_default'
  assert trace_reader.find_trace(str(row)).endswith('.trace.json.gz')
  # the CPU trace has no device timeline: the bench says so instead of printing an empty table
  assert f'profile ({row})' in out and 'no kernel table: the trace has no device timeline' in out
  with pytest.raises(ValueError, match='--profile_steps must be >= 1'):
    cli.call(bench_train, ['--profile_steps=0'])


@pytest.mark.integration
def test_variants_run_as_labelled_row_groups_with_their_own_traces(tmp_path, capsys):
  cli.call(
    bench_train,
    [
      '--config=tiny',
      '--batches=2',
      '--dtypes=float32',
      '--steps=1',
      '--parts=model',
      f'--profile={tmp_path}',
      '--profile_steps=1',
      '--set',
      'dropout_rng_impl=rbg',
      '--variants=base;model.stem_space_to_depth=True,model.maxpool_impl=strided_max',
    ],
  )
  out = capsys.readouterr().out
  assert 'config overrides (every row): dropout_rng_impl=rbg' in out
  assert 'variant v0: base (no change)' in out
  assert "variant v1: model.stem_space_to_depth=True, model.maxpool_impl='strided_max'" in out
  rows = [l.split() for l in out.splitlines() if l.startswith(('v0 ', 'v1 '))]
  assert [r[0] for r in rows] == ['v0', 'v1'] and rows[0][6] == '1.00'  # 'x base' of the first variant
  assert {p.name for p in tmp_path.iterdir()} == {'v0_float32_b2_default', 'v1_float32_b2_default'}


def test_config_overrides_parse_and_refuse_unknown_keys():
  assert bench_train.parse_overrides(['model.fold_frozen_bn=true', 'batch_size=3', 'lr=0.5', 'x=rbg']) == [
    ('model.fold_frozen_bn', True),
    ('batch_size', 3),
    ('lr', 0.5),
    ('x', 'rbg'),
  ]
  assert bench_train.parse_variants('base; model.dropout=0.2') == [
    ('v0', []),
    ('v1', [('model.dropout', 0.2)]),
  ]
  config = bench_train.load_config('tiny')
  bench_train.apply_overrides(config, [('model.stem_space_to_depth', True), ('dropout_rng_impl', 'rbg')])
  assert config.model.stem_space_to_depth and config.dropout_rng_impl == 'rbg'
  with pytest.raises(ValueError, match="cannot take 'yes'"):
    bench_train.apply_overrides(config, [('model.fold_frozen_bn', 'yes')])
  with pytest.raises(ValueError, match="unknown config key 'model.no_such_field'"):
    cli.call(bench_train, ['--config=tiny', '--set=model.no_such_field=1'])
  with pytest.raises(ValueError, match="unknown config key 'nope.x'"):
    cli.call(bench_train, ['--config=tiny', '--variants=base;nope.x=1'])
  with pytest.raises(ValueError, match='is not KEY=VALUE'):
    cli.call(bench_train, ['--config=tiny', '--set=model.dropout'])


def test_model_flops_do_not_count_the_space_to_depth_stems_zero_taps():
  config = bench_train.load_config('tiny')
  qpos, images, actions, is_pad = train_lib.dummy_inputs(config, batch_size=2)
  batch = dict(qpos=qpos, actions=actions, is_pad=is_pad, images=images.astype(jnp.uint8))
  key = jax.random.PRNGKey(0)

  def counts(**model_overrides):
    c = config.copy_and_resolve_references()
    with c.unlocked():
      c.model.update(model_overrides)
    state = train_lib.create_train_state(c, key)
    naive = common.jaxpr_flops(jax.make_jaxpr(train_lib.make_train_step(c))(state, batch, key))
    return naive, bench_train.model_flops(c, state, batch, key, None)

  base_naive, base = counts()
  s2d_naive, s2d = counts(stem_space_to_depth=True)
  assert base == base_naive
  assert s2d_naive > base_naive  # 8x8 taps of which 15 are zeros, counted as done
  assert s2d == base
