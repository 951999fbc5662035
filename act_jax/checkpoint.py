"""Orbax checkpoints of ACT training: `latest` (resume) and `best` (lowest validation loss).

Layout of a workdir:
  checkpoints/latest/<step>/{state,meta}   last two saves, for resuming
  checkpoints/best/<step>/{state,meta}     the best validation loss so far
  config.json, norm_stats.json             beside them, for readers without orbax
`meta` (JSON) carries the config, the normalisation stats, the split and the losses.

Orbax writes each save into `<step>.orbax-checkpoint-tmp-*` and renames it when complete,
so a process killed mid-save leaves only a tmp directory that restore ignores; the
previous checkpoint stays intact.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import jax
import ml_collections
import orbax.checkpoint as ocp

from act_jax import data as data_lib

# config fields that must agree for a checkpoint to be resumed with a config
_COMPAT_KEYS = ('model', 'data.image_height', 'data.image_width')
# Fields under those keys that change how the same parameters are computed with, not what they are:
# a checkpoint resumes across them (and older checkpoints, written before the field, lack it).
# (The top-level dropout_rng_impl is not under _COMPAT_KEYS, so it never blocks a resume: it changes
# the dropout masks' stream from then on, not what the parameters mean.)
_COMPAT_IGNORED = (
  'model.fold_frozen_bn',
  'model.stem_space_to_depth',
  'model.maxpool_impl',
  'model.stem_relu_after_pool',
  'model.conv_impl',
)


def _flatten(d: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
  out = {}
  for k, v in d.items():
    key = f'{prefix}{k}'
    if isinstance(v, Mapping):
      out.update(_flatten(v, key + '.'))
    else:
      out[key] = tuple(v) if isinstance(v, list) else v
  return out


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
  """'key: saved -> current' for every resume-relevant field that differs."""
  fs, fc = _flatten(saved), _flatten(current)
  keys = sorted(
    k
    for k in set(fs) | set(fc)
    if any(k == c or k.startswith(c + '.') for c in _COMPAT_KEYS) and k not in _COMPAT_IGNORED
  )
  return [
    f'{k}: {fs.get(k, "<missing>")!r} -> {fc.get(k, "<missing>")!r}'
    for k in keys
    if fs.get(k, '<missing>') != fc.get(k, '<missing>')
  ]


class Checkpointer:
  """Two orbax CheckpointManagers under `workdir/checkpoints`."""

  def __init__(self, workdir: str, *, keep_latest: int = 2, async_save: bool = True):
    self.workdir = os.path.abspath(workdir)
    root = os.path.join(self.workdir, 'checkpoints')

    def mgr(name, keep):
      opts = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=True, enable_async_checkpointing=async_save
      )
      return ocp.CheckpointManager(os.path.join(root, name), options=opts, item_names=('state', 'meta'))

    self.latest = mgr('latest', keep_latest)
    self.best = mgr('best', 1)

  # ------------------------------------------------------------------ save
  @staticmethod
  def _save(mgr, step: int, state, meta: Mapping[str, Any]) -> None:
    mgr.save(
      int(step),
      args=ocp.args.Composite(
        state=ocp.args.StandardSave(state.checkpoint_tree()), meta=ocp.args.JsonSave(dict(meta))
      ),
    )

  def save_latest(self, step: int, state, meta: Mapping[str, Any]) -> None:
    self._save(self.latest, step, state, meta)

  def save_best(self, step: int, state, meta: Mapping[str, Any]) -> None:
    self._save(self.best, step, state, meta)

  def wait(self) -> None:
    self.latest.wait_until_finished()
    self.best.wait_until_finished()

  def close(self) -> None:
    self.latest.close()
    self.best.close()

  # ------------------------------------------------------------------ restore
  def latest_step(self) -> int | None:
    self.latest.reload()
    return self.latest.latest_step()

  def read_meta(self, which: str = 'latest', step: int | None = None) -> dict | None:
    mgr = self._mgr(which)
    mgr.reload()
    step = mgr.latest_step() if step is None else step
    if step is None:
      return None
    try:
      out = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    except Exception as e:  # pylint: disable=broad-except
      raise ValueError(self._corrupt_msg(which, step, e)) from e
    return dict(out['meta'])

  def check_compatible(self, config_json: Mapping[str, Any]) -> None:
    """Raises ValueError when the workdir's checkpoints were trained with another model config."""
    meta = self.read_meta('latest')
    if meta is None:
      return
    diffs = config_differences(meta.get('config', {}), config_json)
    if diffs:
      raise ValueError(
        f'workdir {self.workdir!r} holds checkpoints of a different config, so it cannot be '
        f'resumed with this one ({"; ".join(diffs[:8])}{" ..." if len(diffs) > 8 else ""}). '
        'Use a new --workdir, or pass the config it was trained with (see its config.json).'
      )

  def restore_latest(self, target_state) -> tuple[Any, dict] | None:
    """(state, meta) of the latest checkpoint, or None when there is none."""
    step = self.latest_step()
    if step is None:
      return None
    return self.restore(target_state, 'latest', step)

  def restore(self, target_state, which: str = 'latest', step: int | None = None):
    mgr = self._mgr(which)
    mgr.reload()
    step = mgr.latest_step() if step is None else step
    if step is None:
      raise ValueError(f'no {which!r} checkpoint in {self.workdir!r}; train first.')
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target_state.checkpoint_tree())
    try:
      out = mgr.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
      )
    except Exception as e:  # pylint: disable=broad-except
      raise ValueError(self._corrupt_msg(which, step, e)) from e
    return target_state.replace_from_tree(out['state']), dict(out['meta'])

  def _mgr(self, which: str):
    if which not in ('latest', 'best'):
      raise ValueError(f"which must be 'latest' or 'best', got {which!r}.")
    return self.latest if which == 'latest' else self.best

  def _corrupt_msg(self, which, step, e) -> str:
    path = os.path.join(self.workdir, 'checkpoints', which, str(step))
    return (
      f'checkpoint {path!r} is corrupt or incompatible with this config '
      f'({type(e).__name__}: {str(e)[:300]}). Delete that step directory to fall back to an '
      'earlier checkpoint, or start a new --workdir.'
    )


def load_checkpoint(workdir: str, which: str = 'best', step: int | None = None) -> dict:
  """Reads a trained policy without a target state (for evaluation).

  Returns {'params', 'model_state', 'step', 'config' (ConfigDict), 'norm_stats' (NormStats),
  'meta'}. Arrays come back as orbax restores them without a target.
  """
  if not os.path.isdir(os.path.join(workdir, 'checkpoints')):
    raise ValueError(
      f'{workdir!r} holds no checkpoints/ directory; train with '
      '`python -m experiments.train --workdir=...` first.'
    )
  ckpt = Checkpointer(workdir, async_save=False)
  try:
    mgr = ckpt._mgr(which)  # pylint: disable=protected-access
    step = mgr.latest_step() if step is None else step
    if step is None:
      raise ValueError(
        f'no {which!r} checkpoint in {workdir!r}; train with `python -m experiments.train` first.'
      )
    try:
      out = mgr.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore())
      )
    except Exception as e:  # pylint: disable=broad-except
      raise ValueError(ckpt._corrupt_msg(which, step, e)) from e  # pylint: disable=protected-access
  finally:
    ckpt.close()
  meta = dict(out['meta'])
  tree = out['state']
  return {
    'params': tree['params'],
    'model_state': tree.get('model_state') or {},
    'step': int(tree['step']),
    'config': ml_collections.ConfigDict(meta['config']),
    'norm_stats': data_lib.NormStats.from_dict(meta['norm_stats']),
    'meta': meta,
  }
