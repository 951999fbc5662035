"""Pretrain ACT's ResNet-18 on scene-state regression from rendered frames (stand-in for ImageNet weights).

  python -m experiments.pretrain_backbone --dataset=DIR --out=backbone.npz \
      [--config=experiments/configs/paper.py] [--pretrain.steps=3000 --pretrain.batch_size=16 ...]
  python -m experiments.train --dataset=DIR --workdir=W --config.backbone_weights=backbone.npz

The camera, image size, compute dtype, matmul precision and train/validation split come from the ACT
--config, so the backbone sees exactly the frames ACT training will render. Writes OUT (a
torchvision-layout ResNet-18 state dict, written whole or not at all), OUT's stem + '.json' (settings,
held-out object and joint errors before and after, the whole history) and + '.png' (the curves). An
existing OUT is kept and the command says so, unless --overwrite. See act_jax/pretrain.py for the
method and BUILD_NOTES.md for why it exists.
"""

from __future__ import annotations

import os

from absl import flags
from ml_collections import config_flags

from act_jax import pretrain
from experiments.lib import backbone_pretraining, cli, compile_cache

_CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'configs')


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('dataset', None, 'state-only dataset directory (experiments.collect).', required=True)
  flags.DEFINE_string('out', None, 'output .npz file (torchvision ResNet-18 state dict).', required=True)
  flags.DEFINE_bool('overwrite', False, 'replace an existing --out instead of keeping it.')
  config_flags.DEFINE_config_file(
    'config',
    os.path.join(_CONFIG_DIR, 'paper.py'),
    'ACT training config (camera, image size, dtype, split).',
    lock_config=True,
  )
  config_flags.DEFINE_config_dict(
    'pretrain', pretrain.default_config(), 'pretraining settings (act_jax/pretrain.py).'
  )
  compile_cache.define_flag()


def main(argv):
  cli.no_positional(argv)
  f = flags.FLAGS
  compile_cache.enable(f.compilation_cache)
  backbone_pretraining.run(f.config, f.pretrain, f.dataset, f.out, overwrite=f.overwrite)


if __name__ == '__main__':
  cli.run(main, define_flags)
