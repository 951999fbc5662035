"""Sim-supervised pretraining of the ACT image backbone, written as a torchvision ResNet-18 state dict.

`run(config, cfg, dataset_dir, out)` pretrains (act_jax.pretrain) on frames rendered from a state-only
dataset's stored physics states with the objects moved, and writes OUT (.npz), OUT.json (held-out
errors, settings, history) and OUT.png (curves). Used by `python -m experiments.pretrain_backbone` and
the reproduce / ablate pipelines (--pretrain_steps).
"""

from __future__ import annotations

import os
import time

import matplotlib.pyplot as plt
import numpy as np

from act_jax import convert, metrics_io, pretrain
from act_jax import data as data_lib
from act_jax import train as train_lib
from act_jax import atomic_io


def _format(row: dict) -> str:
  parts = [f'step {row["step"]}']
  for key, label, fmt in (
    ('train/loss', 'loss', '.4f'),
    ('train/object_err_cm', 'object err', '.2f'),
    ('val/loss', 'val loss', '.4f'),
    ('val/object_err_cm', 'val object err', '.2f'),
    ('val/arm_err', 'val arm err', '.4f'),
    ('steps_per_s', 'steps/s', '.2f'),
  ):
    if key in row:
      parts.append(f'{label} {row[key]:{fmt}}{" cm" if key.endswith("_cm") else ""}')
  if 'eta_s' in row:
    parts.append(f'ETA {row["eta_s"]:.0f} s')
  return ', '.join(parts)


def plot_history(history: list[dict], png_path: str) -> None:
  """Loss and object position error (train and held-out) against step."""

  fig = metrics_io.split_curves_figure(
    history,
    [('loss', 'loss (MSE, normalised)', None), ('object_err_cm', 'object error (cm)', None)],
    val_label='held-out',
  )
  atomic_io.save_figure_atomic(fig, png_path, dpi=100)
  plt.close(fig)


def run(config, cfg, dataset_dir: str, out: str, *, overwrite: bool = False, log=print) -> dict:
  """Pretrains and writes OUT, OUT.json, OUT.png; returns the summary (or None if OUT was kept)."""

  if not out.endswith('.npz'):
    raise ValueError(f'--out={out!r} must name a .npz file.')
  if os.path.exists(out) and not overwrite:
    log(f'{out} exists: kept (pass --overwrite to pretrain again).')
    return None
  if not config.model.camera_names:
    raise ValueError('the ACT config has no cameras, so there is no image backbone to pretrain.')
  t0 = time.time()
  loaded = data_lib.load_training_data(
    dataset_dir,
    cameras=tuple(config.model.camera_names),
    image_size=(config.data.image_height, config.data.image_width),
    chunk_size=1,
    seed=config.data.split_seed,
    train_ratio=config.data.train_ratio,
  )
  if loaded.image_source != 'render':
    raise ValueError(
      f'{dataset_dir!r} stores images; pretraining renders moved-object frames from '
      'stored physics states, so it needs a state-only dataset (experiments.collect).'
    )
  render_fn = train_lib.make_scene_render_fn(config, loaded.task)
  log(
    f'pretraining the backbone on {loaded.task}: {len(loaded.train_ids)} train / {len(loaded.val_ids)} '
    f'held-out episodes, {cfg.steps} steps of batch {cfg.batch_size}, camera(s) '
    f'{",".join(config.model.camera_names)} at {config.data.image_height}x{config.data.image_width}'
  )
  backbone, history = pretrain.pretrain_backbone(
    config, cfg, loaded, render_fn, log=lambda r: log(_format(r))
  )
  state_dict = convert.export_resnet18(backbone)
  os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
  tmp = f'{out}.tmp.npz'
  with open(tmp, 'wb') as f:
    np.savez(f, **state_dict)
  os.replace(tmp, out)
  result = {
    **pretrain.summary(history),
    'task': loaded.task,
    'wall_s': time.time() - t0,
    'train_episodes': loaded.train_ids.tolist(),
    'val_episodes': loaded.val_ids.tolist(),
    'pretrain_config': cfg.to_dict(),
    'camera_names': list(config.model.camera_names),
    'image_size': [config.data.image_height, config.data.image_width],
    'history': history,
  }
  atomic_io.write_json_atomic(summary_path(out), result)
  plot_history(history, os.path.splitext(out)[0] + '.png')
  s, e = result['val_at_start'], result['val_at_end']
  log(
    f'held-out object error {s["object_err_cm"]:.2f} -> {e["object_err_cm"]:.2f} cm, arm error '
    f'{s["arm_err"]:.4f} -> {e["arm_err"]:.4f}; wrote {out} ({result["wall_s"]:.0f} s). Train ACT with '
    f'--config.backbone_weights={out}'
  )
  return result


def summary_path(out: str) -> str:
  """Where `run` writes the pretraining summary (held-out errors, settings) of weights file OUT."""
  return os.path.splitext(out)[0] + '.json'
