"""The one place where configs that lack a key get it: saved configs of older runs, hand-built ones.

The config files (`experiments/configs/`) hold every default, so a config made from them is complete
and `upgrade` leaves it as it is. A config saved by a run written before a key existed (a workdir's
config.json) lacks it; the value here is what such a run did without the key, which is not always
today's default: a run from before `model.matmul_precision` ran at JAX's default precision, while
the config files now ask for TF32. Code past an entry point (training, loading a policy,
pretraining) reads attributes only.

  upgrade(config)        a copy with every missing key of OLDER_RUNS filled (`val_batch_size`: the
                         config's `batch_size`); the config itself is not changed
  upgrade_model(model)   the same for a model config alone (the `model.` keys)
"""

from __future__ import annotations

from typing import Any

import ml_collections

from act_jax import data as data_lib

# dotted key -> the value a run written before the key existed used
OLDER_RUNS: dict[str, Any] = {
  'backbone_train_from': 'stem',
  'backbone_weights': '',
  'backbone_bn_calibration': 0,
  'dropout_rng_impl': 'threefry',
  'early_stop_patience': 0,
  'tensorboard': True,
  'num_models': 1,
  'multi_impl': 'auto',
  'model.state_dim': data_lib.STATE_DIM,
  'model.action_dim': data_lib.STATE_DIM,
  'model.dtype': 'float32',
  'model.matmul_precision': 'default',
  'model.maxpool_impl': 'reduce_window',
  'model.conv_impl': 'auto',
  'model.fold_frozen_bn': False,
  'model.stem_space_to_depth': False,
  'model.stem_relu_after_pool': False,
  'data.object_state': False,
  'data.num_train_episodes': 0,
  'data.loader_workers': -1,
  'data.loader_threads': 2,
  'data.loader_prefetch': 4,
}


def missing_keys(config: ml_collections.ConfigDict) -> list[str]:
  """The keys of OLDER_RUNS (and val_batch_size) that CONFIG lacks, in dotted form."""
  out = []
  for key in (*OLDER_RUNS, *(('val_batch_size',) if 'batch_size' in config else ())):
    node: Any = config
    *parents, leaf = key.split('.')
    for p in parents:
      node = node.get(p) if hasattr(node, 'get') else None
    if node is not None and leaf not in node:
      out.append(key)
  return out


def upgrade(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A copy of CONFIG with every key that older runs lack filled with the value they ran with."""
  if not isinstance(config, ml_collections.ConfigDict):
    config = ml_collections.ConfigDict(config)
  out = config.copy_and_resolve_references()
  with out.unlocked():
    for key in missing_keys(out):
      *parents, leaf = key.split('.')
      node = out
      for p in parents:
        node = node[p]
      node[leaf] = out.batch_size if key == 'val_batch_size' else OLDER_RUNS[key]
  return out


def upgrade_model(model_config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A copy of a model config (a config's `model` section) with the `model.` keys of OLDER_RUNS filled."""
  wrapped = upgrade(ml_collections.ConfigDict({'model': model_config, 'batch_size': 1}))
  return wrapped.model
