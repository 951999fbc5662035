"""Diagnostic preset (not the paper): the paper config without a camera, told where the objects are.

The qpos observation gains every object's true position from the physics state (config.data.object_state:
14 joints + 3 per object), and the model has no camera (a state-only ACT: tokens [latent, proprio]).
Everything else is paper.py: 50 demos, chunk 100, kl 10, batch 8, 10,000 steps, lr 1e-5. The success it
reaches is what ACT's chunking gives with perfect localisation, against which the camera policies'
success measures what their vision costs. state_dim is 17 for transfer_cube (the cube); pass
--config.model.state_dim=20 for insertion (peg and socket).
"""

import ml_collections

from experiments.configs import paper


def get_config() -> ml_collections.ConfigDict:
  c = paper.get_config()
  c.model.camera_names = ()
  c.model.state_dim = 17
  c.data.object_state = True
  return c
