"""A tiny pure-JAX env with the MJX registry's State contract, and a cheap exact image function.

The MJX scenes take minutes to compile on a small CPU; this env compiles in well under a second, so
tests of code built around an env (the deployment policy, the gymnasium wrappers) use it, and the
MJX scenes are exercised in the integration tier.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import struct


@struct.dataclass
class ToyData:
  qpos: jax.Array  # (14,) plays the physics qpos


@struct.dataclass
class ToyState:
  data: ToyData
  obs: dict
  reward: jax.Array
  max_reward: jax.Array
  step: jax.Array
  info: dict


class ToyEnv:
  """qpos chases the 14-dim action with a nonlinearity; the stage (0..4) counts how many of 4 distance
  thresholds to a per-episode goal are met; the strict condition is stage 4."""

  mjx_model = None
  action_size = 14

  def __init__(self, task: str = 'transfer_cube', episode_len: int = 400):
    self.task = task
    self.config = ml_collections.ConfigDict({'episode_len': episode_len})

  @staticmethod
  def stage(q, goal):
    d = jnp.linalg.norm(q - goal)
    return jnp.sum(d < jnp.array([2.0, 1.0, 0.5, 0.1])).astype(jnp.int32)

  def reset(self, rng):
    k0, k1, k2 = jax.random.split(rng, 3)
    q = 0.3 * jax.random.normal(k0, (14,))
    d = jax.random.normal(k1, (14,))
    goal = jax.random.uniform(k2, (), minval=0.5, maxval=1.5) * d / jnp.linalg.norm(d)
    r = self.stage(q, goal)
    info = {'goal': goal, 'strict': r >= 4}
    return ToyState(ToyData(q), {'qpos': q, 'qvel': jnp.zeros(14)}, r, r, jnp.int32(0), info)

  def step(self, state, action):
    q = state.data.qpos
    q = q + 0.5 * (action - q) + 0.01 * jnp.sin(3.0 * q)
    r = self.stage(q, state.info['goal'])
    return state.replace(
      data=ToyData(q),
      obs={'qpos': q, 'qvel': jnp.zeros(14)},
      reward=r,
      max_reward=jnp.maximum(state.max_reward, r),
      step=state.step + 1,
      info={**state.info, 'strict': r >= 4},
    )


def toy_render(mx, data, camera, height, width):  # pylint: disable=unused-argument
  """uint8 (H, W, 3) image of data.qpos made with integer arithmetic only (bit-equal in and out of jit);
  each camera name gives another picture."""
  v = jnp.floor(data.qpos * 100.0).astype(jnp.int32)  # (14,)
  h = jnp.arange(height, dtype=jnp.int32)[:, None, None]
  w = jnp.arange(width, dtype=jnp.int32)[None, :, None]
  c = jnp.arange(3, dtype=jnp.int32)[None, None, :]
  salt = sum(ord(ch) for ch in str(camera))
  img = v[(h + 2 * w + 5 * c + salt) % 14] + 7 * h + 3 * w + salt
  return (img % 256).astype(jnp.uint8)
