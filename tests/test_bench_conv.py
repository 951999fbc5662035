"""The convolution benchmark: its list of ResNet-18's convolutions against the network's own, and its CLI."""

import json

import jax
import jax.numpy as jnp
import pytest

from act_jax.backbone import ResNet18
from experiments.lib import cli
from experiments.bench import conv as bench_conv


def test_listed_convolutions_are_the_networks():
  """resnet18_convs names exactly the distinct (H, W, C_in, C_out, k, stride) the network convolves."""
  h, w = 64, 80
  x = jnp.zeros((1, h, w, 3))
  net = ResNet18(conv_impl='xla')
  jaxpr = jax.make_jaxpr(net.apply)(jax.eval_shape(net.init, jax.random.PRNGKey(0), x), x)
  seen = set()
  for e in jaxpr.jaxpr.eqns:
    if e.primitive.name == 'conv_general_dilated':
      _, hi, wi, ci = e.invars[0].aval.shape
      k, _, _, co = e.invars[1].aval.shape
      seen.add((hi, wi, ci, co, k, e.params['window_strides'][0]))
  listed = bench_conv.resnet18_convs(h, w)
  assert len(listed) == len(set(listed)) == len(seen) == 11
  assert set(listed) == seen


@pytest.mark.integration
def test_cli_rows_ratios_and_json(tmp_path, capsys):
  out = tmp_path / 'conv.json'
  rows = cli.call(
    bench_conv, ['--batch=1', '--height=32', '--width=32', '--steps=1', '--layers=off', f'--json={out}']
  )
  assert [(r['case'], r['impl']) for r in rows] == [('resnet18', 'xla'), ('resnet18', 'patches')]
  assert rows[0]['speedup_fwd_bwd'] == 1.0 and rows[0]['rel_err_vs_baseline'] == 0.0
  assert rows[1]['rel_err_vs_baseline'] < 1e-4 and rows[1]['fwd_ms'] > 0
  assert json.loads(out.read_text())['rows'] == rows
  assert 'baseline xla' in capsys.readouterr().out


def test_cli_refuses_unknown_impl():
  with pytest.raises(ValueError, match="unknown \\['cudnn'\\]"):
    cli.call(bench_conv, ['--impls=xla,cudnn'])
