"""The backbone benchmark: its FLOP count against a hand count of ResNet-18, and its CLI."""

import jax
import numpy as np
import pytest

from experiments.lib import cli
from experiments.bench import backbone as bench_backbone


# (in, out, kernel, stride) of every ResNet-18 convolution, with the output's downsampling factor
def _resnet18_convs():
  convs = [(3, 64, 7, 2, 2)]  # stem conv, output at /2 (max pool then /4)
  c_in, scale = 64, 4
  for width, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
    scale *= stride
    for b in range(2):
      s = stride if b == 0 else 1
      cin = c_in if b == 0 else width
      convs.append((cin, width, 3, s, scale))
      convs.append((width, width, 3, 1, scale))
      if b == 0 and (s != 1 or cin != width):
        convs.append((cin, width, 1, s, scale))
    c_in = width
  return convs


@pytest.mark.integration
def test_flops_are_three_passes_of_every_conv_but_the_stems_input_grad():
  n, h, w = 2, 64, 96
  fwd = [2.0 * n * (h // sc) * (w // sc) * co * k * k * ci for ci, co, k, _, sc in _resnet18_convs()]
  assert len(fwd) == 20  # 17 3x3/7x7 convs + 3 downsample convs
  # forward, kernel gradient and input gradient of each conv; the image itself is not differentiated
  want = 3 * sum(fwd) - fwd[0]
  _, _, flops = bench_backbone.jax_backbone_pass(n, h, w, 'float32')
  assert flops == pytest.approx(want, rel=1e-6)
  _, _, folded = bench_backbone.jax_backbone_pass(n, h, w, 'float32', fold_bn=True)
  assert folded == pytest.approx(want, rel=1e-6)  # folding moves no convolution FLOPs
  fn, args, fast = bench_backbone.jax_backbone_pass(n, h, w, 'float32', fast_stem=True)
  assert fast == pytest.approx(want, rel=1e-6)  # the model's FLOPs, not the space-to-depth zero taps
  plain_fn, plain_args, _ = bench_backbone.jax_backbone_pass(n, h, w, 'float32')
  g_fast, g_plain = fn(*args), plain_fn(*plain_args)  # the same kernel gradients, so the same function
  for k in ('conv1', 'layer1_0', 'layer4_1'):
    a, b = jax.tree.leaves(g_fast[k]), jax.tree.leaves(g_plain[k])
    assert all(np.allclose(x, y, rtol=1e-4, atol=1e-4 * float(np.abs(y).max())) for x, y in zip(a, b))


@pytest.mark.integration
def test_cli_rows_and_bad_flags(capsys):
  rows = cli.call(
    bench_backbone,
    [
      '--batches=1',
      '--dtypes=bfloat16',
      '--height=32',
      '--width=32',
      '--steps=1',
      '--torch=off',
      '--peak_tflops=1',
      '--fold_bn',
      '--fast_stem',
    ],
  )
  out = capsys.readouterr().out
  assert 'frozen BN folded' in out and 'stem space-to-depth + separable max' in out
  assert 'torchvision reference skipped: switched off' in out
  assert [(r['impl'], r['dtype'], r['batch']) for r in rows] == [('act_jax', 'bfloat16', 1)]
  assert rows[0]['step_s'] > 0 and rows[0]['flops'] > 0
  with pytest.raises(ValueError, match='--dtypes takes float32 and/or bfloat16'):
    cli.call(bench_backbone, ['--dtypes=float16'])
  with pytest.raises(ValueError, match='--batches'):
    cli.call(bench_backbone, ['--batches=0'])


def test_torch_only_without_torch_is_a_clear_error():
  why = bench_backbone.torch_available()
  if why is None:
    pytest.skip('PyTorch with CUDA is available here')
  with pytest.raises(ValueError, match='--torch=only but'):
    cli.call(bench_backbone, ['--torch=only', '--batches=1', '--height=32', '--width=32'])
