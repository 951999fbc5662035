"""Tests for act_jax/metrics_io.py: JSONL rows that survive a resume, and the curve figures."""

import json
import os

import matplotlib.pyplot as plt

from act_jax import metrics_io


def test_writer_drops_rows_after_the_resume_step(tmp_path):
  w = metrics_io.MetricsWriter(str(tmp_path), tensorboard=False)
  for s in (1, 2, 3):
    w.write(s, {'train/loss': 1.0 / s})
  w.close()
  with open(tmp_path / 'metrics.jsonl', 'a') as f:
    f.write('{"step": 4, "train/lo')  # a row cut short by a kill
  w = metrics_io.MetricsWriter(str(tmp_path), resume_step=2, tensorboard=False)
  w.close()
  assert [r['step'] for r in metrics_io.read_jsonl(str(tmp_path / 'metrics.jsonl'))] == [1, 2]


def test_split_curves_figure_has_one_panel_per_key_with_train_and_val_lines():
  rows = [{'step': s, 'train/loss': 2.0 / s, 'train/err': 0.0} for s in range(1, 6)]
  rows += [{'step': 5, 'val/loss': 0.5}]
  fig = metrics_io.split_curves_figure(
    rows, [('loss', 'loss', 'the loss'), ('err', 'error', None)], val_label='held-out'
  )
  loss_ax, err_ax = fig.axes
  assert [l.get_label() for l in loss_ax.get_lines()] == ['train', 'held-out']
  assert loss_ax.get_title() == 'the loss' and loss_ax.get_yscale() == 'log'
  assert err_ax.get_yscale() == 'linear'  # no positive train value: a log axis would be empty
  assert [l.get_label() for l in err_ax.get_lines()] == ['train']
  plt.close(fig)


def test_plot_curves_writes_a_png(tmp_path):
  path = tmp_path / 'metrics.jsonl'
  path.write_text(
    ''.join(json.dumps({'step': s, 'train/loss': 1.0 / s, 'train/l1': 0.5 / s}) + '\n' for s in range(1, 4))
  )
  out = metrics_io.plot_curves(str(path), str(tmp_path / 'curves.png'))
  assert os.path.getsize(out) > 1000
