"""A trained ACT checkpoint as a pure, batchable policy function for closed-loop evaluation.

``act(params, obs) -> chunk`` (params = model variables + normalisation stats) normalises qpos
with the training set's stats, scales the uint8 camera images to float [0, 1], runs the model at inference (style latent z = 0: no actions, no
CVAE encoder, train=False) and un-normalises the predicted chunk back to joint targets. It is a
pure function of (params, obs), so it can be jitted, vmapped and used inside the evaluation scan;
a scripted oracle with the same signature goes through the same path.

For deployment on one robot, ``load(workdir)`` wraps the loaded Policy in a :class:`RobotPolicy`:
``reset()`` per episode and ``act(observation) -> action (14,)`` per control step, with the chunk
query and the temporal ensemble (or open-loop execution) inside and its state kept between calls;
``measure_latency`` times it at batch 1.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from act_jax import checkpoint as ckpt_lib
from act_jax import config_compat
from act_jax import data as data_lib
from act_jax import ensemble
from act_jax import model as model_lib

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
  object_state: bool = False  # the policy reads true object poses appended to qpos (config.data.object_state)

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
  cfg = config_compat.upgrade_model(ml_collections.ConfigDict(json.loads(model_config_json)))
  if 'camera_names' in cfg:
    cfg.camera_names = tuple(cfg.camera_names)
  with cfg.unlocked():
    cfg.dtype = 'bfloat16' if bf16 else cfg.dtype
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
  for task in (
    meta.get('task'),
    dataset.get('task') if isinstance(dataset, Mapping) else None,
    config.data.task if 'task' in config.data else None,
    config.task if 'task' in config else None,
  ):
    if isinstance(task, str) and task:
      return task
  return None


def load_policy(workdir: str, *, which: str = 'best', step: int | None = None, bf16: bool = False) -> Policy:
  """Loads the training engineer's checkpoint in ``workdir`` (act_jax.checkpoint layout) as a Policy.

  which: 'best' (lowest validation loss, what the original evaluates) or 'latest'; step: a specific
  saved step (default: the newest of that kind).
  """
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
  if 'data' not in config or 'image_height' not in config.data:
    raise ValueError(
      f'the checkpoint config in {workdir!r} does not record the training image size '
      '(config.data.image_height/width).'
    )
  config = config_compat.upgrade(config)  # a run from before a config key existed
  model_cfg = config.model
  variables = {'params': ck['params'], **(ck['model_state'] or {})}
  variables = jax.tree.map(jnp.asarray, variables)
  stats = ck['norm_stats']
  object_state = bool(config.data.object_state)
  act = make_act_fn(model_cfg, bf16=bf16, object_state=object_state)
  return Policy(
    act=act,
    params=policy_params(variables, stats),
    config=config,
    stats=stats,
    cameras=tuple(model_cfg.camera_names),
    image_size=(int(config.data.image_height), int(config.data.image_width)),
    chunk_size=int(model_cfg.chunk_size),
    task=_checkpoint_task(ck['meta'], config),
    step=int(ck['step']),
    workdir=os.path.abspath(workdir),
    which=which,
    object_state=object_state,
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
  z, o = np.zeros(dim, np.float32), np.ones(dim, np.float32)
  return data_lib.NormStats(qpos_mean=z, qpos_std=o, action_mean=z, action_std=o)


# ------------------------------------------------------------------------------------------------
# Deployment: one robot's closed loop around a loaded Policy.


def _update_only(buffer, t):
  """The buffer step without a policy query (open loop between queries): the chunk is ignored."""
  chunk = jnp.zeros(buffer.batch_shape + (buffer.chunk_size, _buffer_action_dim(buffer)), jnp.float32)
  return ensemble.update(buffer, chunk, t)


def _buffer_action_dim(buffer) -> int:
  return int((buffer.chunks if isinstance(buffer, ensemble.EnsembleBuffer) else buffer.chunk).shape[-1])


def _query_update(act_fn, params, buffer, obs, t):
  """Batch-1 policy query on the unbatched observation, then the buffer step: (buffer, action, chunk)."""
  batched = jax.tree.map(lambda x: x[None], obs)
  chunk = act_fn(params, batched)[0].astype(jnp.float32)  # (K, A)
  buffer, action = ensemble.update(buffer, chunk, t)
  return buffer, action, chunk


_query_update_jit = jax.jit(_query_update, static_argnums=0)
_update_only_jit = jax.jit(_update_only)


class RobotPolicy:
  """A trained ACT policy driving one robot: ``reset()`` at the start of an episode, then
  ``act(observation) -> action (14,)`` once per control step (50 Hz in the ALOHA setup).

  observation: {'qpos': (14,) joint positions (6 joints + normalised gripper per arm, left first),
  'images': {camera: uint8 (H, W, 3)}}, or the gymnasium layout of ``envs_mjx.gym`` / gym-aloha
  ({'agent_pos': (14,), 'pixels': {camera: ...}}). Every camera the checkpoint was trained on must be
  there at the training image size (nothing is resized: a different size or camera set is a
  ValueError naming both); cameras the policy does not use are ignored.

  Inside, jitted and with its state kept on the device between calls: normalisation of qpos and images,
  the chunk query (style latent z = 0) and either the paper's temporal ensemble (query every step,
  weights exp(-m i), i = 0 the oldest prediction; ``temporal_agg=True``) or open-loop execution
  (query every ``query_period`` steps, default the chunk size, execute the chunk as predicted). The
  actions are those of ``act_jax.evaluate``'s vmapped rollout on the same observations.
  """

  def __init__(
    self,
    policy: Policy,
    *,
    temporal_agg: bool = True,
    m: float = ensemble.DEFAULT_M,
    query_period: int | None = None,
  ):
    if temporal_agg and query_period not in (None, 1):
      raise ValueError(
        f'query_period={query_period} needs temporal_agg=False: the temporal ensemble queries every step.'
      )
    self.policy = policy
    self.temporal_agg = bool(temporal_agg)
    self.m = float(m)
    self.action_dim = int(np.shape(policy.stats.action_mean)[0])
    self.object_state = bool(policy.object_state)
    self.qpos_dim = 14 if self.object_state else int(np.shape(policy.stats.qpos_mean)[0])
    self._new_buffer = (
      (lambda: ensemble.init(policy.chunk_size, self.action_dim, m=self.m))
      if self.temporal_agg
      else (lambda: ensemble.open_loop_init(policy.chunk_size, self.action_dim, period=query_period))
    )
    self.query_period = ensemble.query_period(self._new_buffer())
    # The buffer lives where the parameters do: a fresh one placed elsewhere (or not placed at all)
    # would make the first query's program a different one from the second's, a second compile.
    leaves = [x for x in jax.tree.leaves(policy.params) if isinstance(x, jax.Array)]
    self._placement = leaves[0].sharding if leaves else None
    self.last_chunk: np.ndarray | None = None  # (K, A) the chunk of the latest query
    self.last_step_queried = False
    self.reset()

  @property
  def cameras(self) -> tuple[str, ...]:
    return self.policy.cameras

  @property
  def image_size(self) -> tuple[int, int]:
    return self.policy.image_size

  @property
  def chunk_size(self) -> int:
    return self.policy.chunk_size

  @property
  def t(self) -> int:
    """Control steps taken since ``reset()``."""
    return self._t

  def reset(self) -> None:
    """Starts a new episode: empties the chunk buffer and sets the step counter to 0."""
    buffer = self._new_buffer()
    self._buffer = buffer if self._placement is None else jax.device_put(buffer, self._placement)
    self._t = 0
    self.last_chunk = None
    self.last_step_queried = False

  def needs_query(self, t: int | None = None) -> bool:
    """Whether step ``t`` (default: the next one) runs the model (else only the buffer is read)."""
    t = self._t if t is None else int(t)
    return t % self.query_period == 0

  def prepare(self, observation: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The checked, stacked model input of one observation: {'qpos' (14,) float32, 'images'
    (N_cam, H, W, 3) uint8 in the checkpoint's camera order[, 'physics_qpos' (nq,)]}."""
    if not isinstance(observation, Mapping):
      raise ValueError(f'observation must be a dict with qpos and images, got {type(observation).__name__}.')
    key = 'qpos' if 'qpos' in observation else 'agent_pos' if 'agent_pos' in observation else None
    if key is None:
      raise ValueError(
        f"observation needs 'qpos' (or gymnasium's 'agent_pos') of shape ({self.qpos_dim},); "
        f'it has keys {sorted(observation)}.'
      )
    qpos = np.asarray(observation[key], np.float32)
    if qpos.shape != (self.qpos_dim,):
      raise ValueError(
        f"observation['{key}'] has shape {qpos.shape}, the policy takes one robot's ({self.qpos_dim},) "
        'joint positions (batch the robots with act_jax.evaluate, not here).'
      )
    if not np.all(np.isfinite(qpos)):
      raise ValueError(f"observation['{key}'] has non-finite values: {qpos}.")
    out = {'qpos': qpos}
    if self.object_state:
      if 'physics_qpos' not in observation:
        raise ValueError(
          'this policy was trained with config.data.object_state: the observation needs '
          "'physics_qpos' (nq,), the simulator's full qpos, to read the object positions from."
        )
      out['physics_qpos'] = np.asarray(observation['physics_qpos'], np.float32)
    if not self.cameras:
      return out
    ikey = 'images' if 'images' in observation else 'pixels' if 'pixels' in observation else None
    if ikey is None or not isinstance(observation[ikey], Mapping):
      raise ValueError(
        f"observation needs 'images' (or gymnasium's 'pixels'): a dict camera -> uint8 (H, W, 3) "
        f'for the cameras {list(self.cameras)} this policy was trained on.'
      )
    given = observation[ikey]
    missing = [c for c in self.cameras if c not in given]
    if missing:
      raise ValueError(
        f'observation[{ikey!r}] lacks camera(s) {missing}: the checkpoint was trained on '
        f'{list(self.cameras)}, the observation has {sorted(given)}.'
      )
    h, w = self.image_size
    images = []
    for cam in self.cameras:
      img = np.asarray(given[cam])
      if img.shape != (h, w, 3) or img.dtype != np.uint8:
        raise ValueError(
          f'camera {cam!r}: image of shape {img.shape} and dtype {img.dtype}, the checkpoint was '
          f'trained on uint8 ({h}, {w}, 3) images (H, W, RGB); render or capture at that size '
          '(act does not resize).'
        )
      images.append(img)
    out['images'] = np.stack(images)  # (N_cam, H, W, 3)
    return out

  def act(self, observation: Mapping[str, Any]) -> np.ndarray:
    """The joint targets (14,) float32 to execute at this control step; advances the step counter."""
    obs = self.prepare(observation)
    t = np.int32(self._t)
    if self.needs_query():
      self._buffer, action, chunk = _query_update_jit(
        self.policy.act, self.policy.params, self._buffer, obs, t
      )
      self.last_chunk = chunk
      self.last_step_queried = True
    else:
      self._buffer, action = _update_only_jit(self._buffer, t)
      self.last_step_queried = False
    self._t += 1
    return np.asarray(action)

  __call__ = act


def load(
  workdir: str,
  *,
  which: str = 'best',
  step: int | None = None,
  temporal_agg: bool = True,
  m: float = ensemble.DEFAULT_M,
  query_period: int | None = None,
  bf16: bool = False,
) -> RobotPolicy:
  """The checkpoint in ``workdir`` as a :class:`RobotPolicy` for one robot (see there).

  which/step/bf16 as :func:`load_policy`; temporal_agg (default, the paper's setting) or open loop with
  ``query_period`` steps between queries (default the chunk size); m: the ensemble's weight decay.
  """
  return RobotPolicy(
    load_policy(workdir, which=which, step=step, bf16=bf16),
    temporal_agg=temporal_agg,
    m=m,
    query_period=query_period,
  )


def _ms_stats(seconds: list[float]) -> dict[str, float] | None:
  if not seconds:
    return None
  ms = np.asarray(seconds) * 1e3
  return {'median_ms': float(np.median(ms)), 'p90_ms': float(np.percentile(ms, 90)), 'calls': len(ms)}


def measure_latency(
  robot: RobotPolicy,
  *,
  num_calls: int = 100,
  warmup: int | None = None,
  observation: Mapping[str, Any] | None = None,
  seed: int = 0,
) -> dict[str, Any]:
  """Batch-1 latency of ``robot.act`` (wall time per call, host input to host action), in ms.

  Warm-up calls (default: enough for one query and, in open loop, one step between queries, i.e.
  every compile) come first and are not counted; then ``num_calls`` timed calls from a fresh episode.
  Returns {'query': {'median_ms', 'p90_ms', 'calls'} of the calls that ran the model (every call under
  the temporal ensemble), 'ensemble_only': the same for the calls that only stepped the buffer (open
  loop between queries), or, under the temporal ensemble, for the ensemble update alone on a
  precomputed chunk (the jitted buffer step ``act`` runs after the model), 'mode', 'query_period',
  'chunk_size', 'cameras', 'image_size'}. observation: what to feed every call (default: qpos at the
  training mean and random uint8 images). The robot is reset before and after.
  """
  if num_calls < 1:
    raise ValueError(f'num_calls must be >= 1, got {num_calls}.')
  if observation is None:
    rng = np.random.default_rng(seed)
    h, w = robot.image_size
    qpos = np.asarray(robot.policy.stats.qpos_mean, np.float32)[: robot.qpos_dim]
    observation = {
      'qpos': qpos,
      'images': {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in robot.cameras},
    }
  warmup = (robot.query_period + 1) if warmup is None else int(warmup)
  robot.reset()
  for _ in range(warmup):
    robot.act(observation)
  robot.reset()
  query, buffer_only = [], []
  for _ in range(num_calls):
    t0 = time.perf_counter()
    robot.act(observation)
    dt = time.perf_counter() - t0
    (query if robot.last_step_queried else buffer_only).append(dt)
  if robot.temporal_agg:  # the buffer step alone, as act runs it after the model
    buf = robot._buffer  # pylint: disable=protected-access
    chunk = jnp.asarray(robot.last_chunk)
    step = jax.jit(ensemble.update)
    jax.block_until_ready(step(buf, chunk, np.int32(robot.t)))
    for i in range(num_calls):
      t0 = time.perf_counter()
      _, action = step(buf, chunk, np.int32(robot.t + i))
      np.asarray(action)
      buffer_only.append(time.perf_counter() - t0)
  robot.reset()
  return {
    'mode': 'temporal_agg' if robot.temporal_agg else 'open_loop',
    'query_period': robot.query_period,
    'chunk_size': robot.chunk_size,
    'cameras': list(robot.cameras),
    'image_size': list(robot.image_size),
    'query': _ms_stats(query),
    'ensemble_only': _ms_stats(buffer_only),
  }
