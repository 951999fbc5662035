"""act_jax.atomic_io: outputs appear whole or not at all."""

import json
import os

import matplotlib
import matplotlib.pyplot as plt
import pytest

from act_jax import atomic_io


def test_json_and_text_replace_whole_files(tmp_path):
  p = str(tmp_path / 'r.json')
  atomic_io.write_json_atomic(p, {'a': 1})
  atomic_io.write_json_atomic(p, {'b': 2})
  assert json.load(open(p)) == {'b': 2} and os.listdir(tmp_path) == ['r.json']


def test_figure_is_a_png_and_a_failed_save_keeps_the_previous_one(tmp_path):
  matplotlib.use('Agg')
  fig, ax = plt.subplots()
  ax.plot([0, 1], [1, 0])
  p = str(tmp_path / 'plot.png')
  atomic_io.save_figure_atomic(fig, p, dpi=50)
  with open(p, 'rb') as f:
    first = f.read()
  assert first[:8] == b'\x89PNG\r\n\x1a\n' and os.listdir(tmp_path) == ['plot.png']
  fig.savefig = lambda *a, **k: (_ for _ in ()).throw(OSError('disk full'))  # a save that fails
  with pytest.raises(OSError, match='disk full'):
    atomic_io.save_figure_atomic(fig, p, dpi=50)
  with open(p, 'rb') as f:
    assert f.read() == first
  plt.close(fig)
