"""Training metrics on disk: JSONL rows, TensorBoard events (tensorboardX), a PNG of the curves."""

from __future__ import annotations

import json
import os
from typing import Mapping

import jax

from act_jax import atomic_io


class MetricsWriter:
  """Appends {'step', metrics...} rows to workdir/metrics.jsonl and TB events to workdir/tb.

  On resume from step s, rows with step > s (written after the last checkpoint by a run
  that was then killed, or stopped by a failed save) are dropped, so the file matches the resumed
  trajectory.
  """

  def __init__(self, workdir: str, *, resume_step: int = 0, tensorboard: bool = True):
    self.enabled = jax.process_index() == 0
    self.path = os.path.join(workdir, 'metrics.jsonl')
    self._tb = None
    if not self.enabled:
      return
    rows = read_jsonl(self.path) if os.path.exists(self.path) else []
    kept = ''.join(json.dumps(r) + '\n' for r in rows if r.get('step', 0) <= resume_step)
    atomic_io.write_text_atomic(self.path, kept)  # a kill here keeps the old rows, not half of them
    self._f = open(self.path, 'a')
    if tensorboard:
      from tensorboardX import SummaryWriter  # noqa: PLC0415  (heavy, about 0.4 s; TensorBoard logging only)

      self._tb = SummaryWriter(os.path.join(workdir, 'tb'), purge_step=resume_step + 1 or None)

  def write(self, step: int, metrics: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    row = {'step': int(step), **{k: float(v) for k, v in metrics.items()}}
    try:
      self._f.write(json.dumps(row) + '\n')
      self._f.flush()
    except OSError as e:  # a full disk: the error names the file (a bare write error names none)
      raise OSError(e.errno, e.strerror or str(e), self.path) from None
    if self._tb is not None:
      for k, v in metrics.items():
        self._tb.add_scalar(k, float(v), int(step))

  def truncate_after(self, step: int) -> None:
    """Drops the rows past `step` from metrics.jsonl in place and closes the file: a run stopped by a
    failed checkpoint save keeps only the rows its last good checkpoint stands behind. Needs no free space
    (the file is only shortened; rows still buffered are dropped). close() still closes the rest."""
    if not self.enabled:
      return
    try:
      self._f.close()  # a flush that fails on a full disk drops the buffered rows: past `step` anyway
    except OSError:
      pass
    keep = 0
    with open(self.path, 'rb') as f:
      for line in f:
        try:
          row_step = json.loads(line).get('step', 0) if line.strip() else 0
        except ValueError:  # a row cut short by the full disk: the end of what was written
          break
        if row_step > step:
          break
        keep += len(line)
    os.truncate(self.path, keep)

  def close(self) -> None:
    if not self.enabled:
      return
    self._f.close()
    if self._tb is not None:
      self._tb.close()


def read_jsonl(path: str) -> list[dict]:
  rows = []
  with open(path) as f:
    for line in f:
      line = line.strip()
      if line:
        try:
          rows.append(json.loads(line))
        except json.JSONDecodeError:
          pass  # a line cut short by a kill
  return rows


def split_curves_figure(rows: list[dict], panels, val_label: str = 'val'):
  """A matplotlib figure with one panel per (key, y label, title or None) in ``panels``, each showing
  rows' ``train/<key>`` (line) and ``val/<key>`` (dots, labelled ``val_label``) against ``step``; log-scale
  y where the train values are positive. The caller saves and closes it."""
  # matplotlib (about 0.8 s to import) only where a figure is drawn; the Agg backend before pyplot
  import matplotlib  # noqa: PLC0415  (heavy, plots only)

  matplotlib.use('Agg')
  import matplotlib.pyplot as plt  # noqa: PLC0415  (heavy, plots only)

  fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
  for ax, (key, ylabel, title) in zip(axes[0], panels):
    for split, style in (('train', '-'), ('val', 'o-')):
      pts = [(r['step'], r[f'{split}/{key}']) for r in rows if f'{split}/{key}' in r]
      if pts:
        ax.plot(*zip(*pts), style, label=val_label if split == 'val' else split, markersize=3)
    ax.set_xlabel('step')
    ax.set_ylabel(ylabel)
    if title:
      ax.set_title(title)
    if any(f'train/{key}' in r and r[f'train/{key}'] > 0 for r in rows):
      ax.set_yscale('log')
    ax.grid(alpha=0.3)
    if ax.lines:  # before the first logged step there is nothing to label (matplotlib would warn)
      ax.legend()
  fig.tight_layout()
  return fig


def plot_curves(jsonl_path: str, png_path: str) -> str:
  """Train and validation loss (and L1) against step; log-scale y."""
  import matplotlib.pyplot as plt  # noqa: PLC0415  (heavy, plots only)

  rows = read_jsonl(jsonl_path) if os.path.exists(jsonl_path) else []
  fig = split_curves_figure(rows, [(k, k, f'{k} (train vs validation)') for k in ('loss', 'l1')])
  atomic_io.save_figure_atomic(fig, png_path, dpi=100)
  plt.close(fig)
  return png_path
