"""Sim tasks with three cameras, `top` and both wrist cameras (`left_wrist`, `right_wrist` ride on the
grippers in envs_mjx/scene.py), the paper's sizes otherwise (paper.py).

  python -m experiments.collect --cameras=top,left_wrist,right_wrist --out=data/tc3
  python -m experiments.export --dataset=data/tc3 --format=hdf5 --cameras=top,left_wrist,right_wrist --out=data/tc3_h5
  python -m experiments.train --dataset=data/tc3_h5 --workdir=W --config=experiments/configs/sim_3cam.py

(or train on the collected dataset directly, its images rendered in the train step).
"""

import ml_collections

from experiments.configs import paper

CAMERAS = ('top', 'left_wrist', 'right_wrist')


def get_config() -> ml_collections.ConfigDict:
  c = paper.get_config()
  c.model.camera_names = CAMERAS
  return c
