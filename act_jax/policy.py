"""A trained ACT checkpoint as a pure, batchable policy function for closed-loop evaluation.

``act(params, obs) -> chunk`` (params = model variables + normalisation stats) normalises qpos
with the training set's stats, scales the uint8 camera images to float [0, 1], runs the model at inference (style latent z = 0: no actions, no
CVAE encoder, train=False) and un-normalises the predicted chunk back to joint targets. It is a
pure function of (params, obs), so it can be jitted, vmapped and used inside the evaluation scan;
a scripted oracle with the same signature goes through the same path.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

ActFn = Callable[[Any, Mapping[str, jax.Array]], jax.Array]


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
  """A loaded policy: ``act(params, obs)`` plus what the evaluation needs to feed it."""

  act: ActFn  # pure: (params, {'qpos' (B,14), 'images' (B,N_cam,H,W,3) uint8}) -> (B, K, 14)
  params: Any  # policy_params(variables, stats): {'model': flax variables, 'norm': stats}
  config: ml_collections.ConfigDict  # full training config (config.model is the ACT config)
  stats: Any  # act_jax.data.NormStats
  cameras: tuple[str, ...]
  image_size: tuple[int, int]  # (H, W) the policy was trained on
  chunk_size: int
  task: str | None  # task of the training dataset, when the checkpoint records it
  step: int
  workdir: str | None = None
  which: str | None = None

  def __call__(self, obs: Mapping[str, jax.Array]) -> jax.Array:
    return self.act(self.params, obs)


def norm_params(stats) -> dict[str, jax.Array]:
  """Normalisation stats as a pytree (part of the policy params, so one compiled ``act`` serves all)."""
  return {
    k: jnp.asarray(getattr(stats, k), jnp.float32)
    for k in ('qpos_mean', 'qpos_std', 'action_mean', 'action_std')
  }


def policy_params(variables: Any, stats) -> dict[str, Any]:
  """The params of ``act``: {'model': flax variables, 'norm': normalisation stats}."""
  return {'model': variables, 'norm': norm_params(stats)}


@functools.lru_cache(maxsize=16)
def _cached_act_fn(model_config_json: str, bf16: bool, object_state: bool = False) -> ActFn:
  from act_jax import model as model_lib  # pylint: disable=import-outside-toplevel

  cfg = ml_collections.ConfigDict(json.loads(model_config_json))
  if 'camera_names' in cfg:
    cfg.camera_names = tuple(cfg.camera_names)
  with cfg.unlocked():
    cfg.dtype = 'bfloat16' if bf16 else cfg.get('dtype', 'float32')
  net = model_lib.ACT(cfg)
  cams = tuple(cfg.camera_names)

  def act(params, obs):
    norm = params['norm']
    qpos = jnp.asarray(obs['qpos'], jnp.float32)  # (B, 14)
    if object_state:  # the privileged-state diagnostic: the objects' true positions join the observation
      if 'physics_qpos' not in obs:
        raise ValueError(
          'this policy was trained with config.data.object_state: it needs '
          'obs["physics_qpos"] (B, nq) to read the object positions from.'
        )
      from act_jax import data as data_lib  # pylint: disable=import-outside-toplevel

      qpos = jnp.concatenate([qpos, data_lib.object_state(jnp.asarray(obs['physics_qpos'], jnp.float32))], -1)
    qpos = (qpos - norm['qpos_mean']) / norm['qpos_std']  # (B, state_dim)
    if not cams:  # a state-only policy: no camera, an empty image stack
      obs = dict(obs, images=jnp.zeros((qpos.shape[0], 0, 1, 1, 3), jnp.float32))
    if 'images' not in obs:
      raise ValueError(
        f'the policy needs camera images obs["images"] (B, {len(cams)}, H, W, 3) for '
        f'cameras {cams}; render them (evaluate(..., cameras=policy.cameras)).'
      )
    images = obs['images']
    if images.dtype == jnp.uint8:
      images = images.astype(jnp.float32) / 255.0  # (B, N_cam, H, W, 3) in [0, 1]
    # Inference: no target actions -> no CVAE encoder, style latent z = 0; train=False -> no dropout.
    with model_lib.precision_scope(cfg):
      a_hat, _ = net.apply(params['model'], qpos, images.astype(jnp.float32), None, None, train=False)
    return a_hat.astype(jnp.float32) * norm['action_std'] + norm['action_mean']  # (B, K, 14)

  return jax.jit(act)


def make_act_fn(
  model_config: ml_collections.ConfigDict, *, bf16: bool = False, object_state: bool = False
) -> ActFn:
  """Pure, jitted ``act(params, obs) -> chunk (B, K, action_dim)`` of un-normalised joint targets.

  params = ``policy_params(variables, stats)``; obs = {'qpos': (B, 14), 'images': (B, N_cam, H, W, 3)
  uint8 (or float in [0, 1])}; other obs keys are ignored. bf16: run the model's matmuls and
  convolutions in bfloat16 (parameters stay float32). object_state: the policy was trained with
  ``config.data.object_state``, so obs also needs 'physics_qpos' (B, nq), whose object positions are
  appended to qpos. Cached per model config, so every policy of one architecture shares the compiled
  function.
  """
  return _cached_act_fn(
    json.dumps(model_config.to_dict(), sort_keys=True, default=list), bool(bf16), bool(object_state)
  )


def _checkpoint_task(meta: Mapping[str, Any], config: ml_collections.ConfigDict) -> str | None:
  """The training dataset's task, from the checkpoint metadata or config, if recorded there."""
  dataset = meta.get('dataset')
  data_cfg = config.get('data', None)
  for task in (
    meta.get('task'),
    dataset.get('task') if isinstance(dataset, Mapping) else None,
    data_cfg.get('task', None) if data_cfg is not None else None,
    config.get('task', None),
  ):
    if isinstance(task, str) and task:
      return task
  return None


def load_policy(workdir: str, *, which: str = 'best', step: int | None = None, bf16: bool = False) -> Policy:
  """Loads the training engineer's checkpoint in ``workdir`` (act_jax.checkpoint layout) as a Policy.

  which: 'best' (lowest validation loss, what the original evaluates) or 'latest'; step: a specific
  saved step (default: the newest of that kind).
  """
  from act_jax import checkpoint as ckpt_lib  # pylint: disable=import-outside-toplevel

  if which not in ('best', 'latest'):
    raise ValueError(f"which must be 'best' or 'latest', got {which!r}.")
  if not os.path.isdir(workdir):
    raise ValueError(
      f'workdir {workdir!r} does not exist; pass the --workdir of a training run '
      '(python -m experiments.train --workdir=...).'
    )
  root = os.path.join(workdir, 'checkpoints', which)
  if step is not None and not os.path.isdir(os.path.join(root, str(step))):
    have = sorted(int(d) for d in os.listdir(root) if d.isdigit()) if os.path.isdir(root) else []
    raise ValueError(f'no {which!r} checkpoint at step {step} in {workdir!r}; saved steps: {have or "none"}.')
  ck = ckpt_lib.load_checkpoint(workdir, which=which, step=step)
  config = ck['config']
  if 'model' not in config:
    raise ValueError(
      f'the checkpoint in {workdir!r} has no model config in its metadata; it was not '
      'written by act_jax.train.'
    )
  model_cfg = config.model
  variables = {'params': ck['params'], **(ck['model_state'] or {})}
  variables = jax.tree.map(jnp.asarray, variables)
  data_cfg = config.get('data', None)
  if data_cfg is None or 'image_height' not in data_cfg:
    raise ValueError(
      f'the checkpoint config in {workdir!r} does not record the training image size '
      '(config.data.image_height/width).'
    )
  stats = ck['norm_stats']
  act = make_act_fn(model_cfg, bf16=bf16, object_state=bool(data_cfg.get('object_state', False)))
  return Policy(
    act=act,
    params=policy_params(variables, stats),
    config=config,
    stats=stats,
    cameras=tuple(model_cfg.camera_names),
    image_size=(int(data_cfg.image_height), int(data_cfg.image_width)),
    chunk_size=int(model_cfg.chunk_size),
    task=_checkpoint_task(ck['meta'], config),
    step=int(ck['step']),
    workdir=os.path.abspath(workdir),
    which=which,
  )


def from_variables(
  model_config: ml_collections.ConfigDict,
  variables: Any,
  stats,
  *,
  image_size: tuple[int, int],
  task: str | None = None,
  bf16: bool = False,
) -> Policy:
  """A Policy from in-memory variables (e.g. straight after ``model.init_params``), for tests/benches."""
  config = ml_collections.ConfigDict({'model': model_config.to_dict()})
  return Policy(
    act=make_act_fn(model_config, bf16=bf16),
    params=policy_params(variables, stats),
    config=config,
    stats=stats,
    cameras=tuple(model_config.camera_names),
    image_size=tuple(int(x) for x in image_size),
    chunk_size=int(model_config.chunk_size),
    task=task,
    step=0,
  )


def identity_stats(dim: int = 14):
  """Normalisation stats that change nothing (mean 0, std 1)."""
  from act_jax import data as data_lib  # pylint: disable=import-outside-toplevel

  z, o = np.zeros(dim, np.float32), np.ones(dim, np.float32)
  return data_lib.NormStats(qpos_mean=z, qpos_std=o, action_mean=z, action_std=o)
