"""The original's real-robot ALOHA settings (tonyzhaozh/act imitate_episodes.py and constants.py TASK_CONFIGS,
aloha_scripts): for a folder of `episode_<i>.hdf5` recorded on the real robot, or a LeRobot ALOHA dataset.

  python -m experiments.train --dataset=DIR --workdir=W --config=experiments/configs/aloha_real.py

4 cameras cam_high, cam_low, cam_left_wrist, cam_right_wrist at 480x640, chunk 100, KL weight 10,
hidden 512, feedforward 3200, batch 8, lr 1e-5 (backbone 1e-5), weight decay 1e-4. The episode length
comes from the data: every episode is sampled over its own length (real tasks set theirs, e.g. 400 to
1000 steps), actions zero-padded to it as the original pads them. Actions are read from
max(0, start_ts - 1), the original's real-robot alignment: hdf5 episodes with attrs['sim'] False get it
whatever this config says; `data.action_offset = 1` here gives it to LeRobot datasets too (their
files carry no sim flag). Evaluation in MJX needs our scene's cameras, so this config trains only.
"""

import ml_collections

from act_jax import model as model_lib
from experiments.configs import paper

CAMERAS = ('cam_high', 'cam_low', 'cam_left_wrist', 'cam_right_wrist')


def get_config() -> ml_collections.ConfigDict:
  m = model_lib.default_config()  # hidden 512, ff 3200, chunk 100, KL 10, 4 encoder layers
  m.camera_names = CAMERAS
  c = paper.training_config(m)
  c.data.image_height, c.data.image_width = 480, 640
  c.data.action_offset = 1
  c.batch_size = 8
  c.val_batch_size = 8
  c.lr = 1e-5
  c.lr_backbone = 1e-5
  return c
