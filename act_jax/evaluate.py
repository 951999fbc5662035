"""Vmapped closed-loop evaluation of a chunking policy in the MJX scenes.

N environments are reset with independent keys and rolled out for the whole episode inside one
jitted ``lax.scan`` per group of ``group_size`` envs (a python loop over groups bounds memory):
each step renders the policy's cameras for all envs, queries the policy once for the whole batch,
turns chunks into actions with the temporal ensemble or open-loop buffer (``act_jax.ensemble``) and
steps the physics in joint space. The policy is any pure function
``policy_fn(params, obs) -> chunk (B, K, 14)`` of un-normalised joint targets, with

    obs = {'qpos': (B, 14) float32, 'images': (B, N_cam, H, W, 3) uint8 (only when cameras are given),
           'physics_qpos': (B, nq) float32, 'step': (B,) int32 control step, 'env_id': (B,) int32 global env index}

so a scripted oracle goes through exactly the same path as a trained ACT policy.

Outcomes follow the original eval_bc: the reward after each step is recorded, success (the paper's
metric) is reaching the task's max stage at any step, the return is the sum of the per-step stages.
A strict end-of-episode check (``strict_fn``) gives the second, honest metric.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from act_jax import ensemble
from envs_mjx import constants
from envs_mjx import render as render_lib
from envs_mjx import tasks

PolicyFn = Callable[[Any, dict], jax.Array]


@dataclasses.dataclass
class EvalResult:
  """Per-env outcomes (numpy, first axis = env) and timing of one evaluation."""

  env_ids: np.ndarray  # (N,) int32 global env index (fold-in index of the reset key)
  rewards: np.ndarray  # (N, T) int32 stage after each step
  max_reward: np.ndarray  # (N,) int32 highest stage reached
  episode_return: np.ndarray  # (N,) sum of stages over the episode (the original's episode_return)
  success: np.ndarray  # (N,) bool: reached max stage at any step (paper metric)
  strict_success: np.ndarray | None  # (N,) bool from the task's strict end-of-episode check
  strict_flags: np.ndarray | None  # (N, T) bool per-step strict condition (env info['strict'])
  targets: np.ndarray | None  # (N, T, 14) executed joint targets
  qpos: np.ndarray | None  # (N, T, 14) observed qpos before each action
  physics_qpos: np.ndarray | None  # (N, T, nq) full physics qpos before each action (for videos)
  max_stage: int
  compile_s: float
  run_s: float  # wall time of the rollouts, compile excluded
  group_size: int
  # (N, T, 14) weighted std of the predictions the temporal ensemble averaged
  # (ensemble.update_with_spread);
  # None in open loop or without record
  ensemble_spread: np.ndarray | None = None

  @property
  def num_envs(self) -> int:
    return int(self.env_ids.shape[0])

  @property
  def episode_len(self) -> int:
    return int(self.rewards.shape[1])

  @property
  def env_steps_per_s(self) -> float:
    return self.num_envs * self.episode_len / max(self.run_s, 1e-9)

  def stage_shares(self) -> dict[int, float]:
    """Share of episodes whose highest stage is >= r, r = 0..max_stage (the original's table)."""
    return {r: float(np.mean(self.max_reward >= r)) for r in range(self.max_stage + 1)}


def env_keys(seed: int, num_envs: int, first_env: int = 0) -> jax.Array:
  """Reset keys of envs first_env .. first_env + num_envs - 1: fold_in(PRNGKey(seed), env index).

  Env i gets the same key whatever the number of envs or the grouping, so results of different runs
  with the same seed are comparable env by env.
  """
  ids = jnp.arange(first_env, first_env + num_envs, dtype=jnp.uint32)
  base = jax.random.PRNGKey(seed)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(ids)


def render_physics(
  mx, data, camera: str, height: int, width: int, block_size: int | None = None, culling: bool = True
) -> jax.Array:
  """Camera image (H, W, 3) uint8 of the current physics qpos (culling: `envs_mjx.render.render`'s).

  Renders through ``render_qpos`` (kinematics on ``data.qpos``) rather than the kinematics cached in
  ``data``, which after ``mjx.step`` belong to the previous substep: this matches exactly how the
  training images are rendered from the stored physics qpos.
  """
  kw = {} if block_size is None else {'block_size': block_size}
  return render_lib.render_qpos(mx, data.qpos, camera, height, width, culling=culling, **kw)


def _policy_obs(env, state, t, env_ids, cameras, image_size, render_fn):
  b = env_ids.shape[0]
  obs = {
    'qpos': state.obs['qpos'].astype(jnp.float32),  # (B, 14)
    'physics_qpos': state.data.qpos,  # (B, nq), read only by object-state policies
    'step': jnp.full((b,), t, jnp.int32),
    'env_id': env_ids,
  }
  if cameras:
    h, w = image_size
    mx = env.mjx_model
    if render_fn is None:  # render_physics, the renderer's rays per step spread over the group
      render_fn = functools.partial(render_physics, block_size=render_lib.block_size_for(b, h * w))
    imgs = [jax.vmap(lambda d, c=cam: render_fn(mx, d, c, h, w))(state.data) for cam in cameras]
    obs['images'] = jnp.stack(imgs, axis=1)  # (B, N_cam, H, W, 3) uint8
  return obs


@functools.lru_cache(maxsize=32)
def make_rollout(
  env,
  policy_fn: PolicyFn,
  *,
  chunk_size: int,
  episode_len: int,
  cameras: tuple[str, ...] = (),
  image_size: tuple[int, int] | None = None,
  temporal_agg: bool = True,
  m: float = ensemble.DEFAULT_M,
  query_period: int | None = None,
  render_fn: Callable | None = None,
  record: bool = True,
  action_dim: int = 14,
) -> Callable:
  """Jitted ``rollout(params, keys (B, 2), env_ids (B,)) -> dict of (B, ...) arrays`` for one group.

  Cached on its (hashable) arguments, so repeated evaluations of the same policy function reuse the
  compiled scan.
  """
  cameras = tuple(cameras)
  if cameras:
    if image_size is None or len(image_size) != 2:
      raise ValueError(f'image_size (H, W) is required when cameras are rendered, got {image_size!r}.')
  if episode_len < 1:
    raise ValueError(f'episode_len must be >= 1, got {episode_len}.')

  def rollout(params, keys, env_ids):
    b = keys.shape[0]
    state0 = jax.vmap(env.reset)(keys)
    if temporal_agg:
      buf0 = ensemble.init(chunk_size, action_dim, (b,), m=m)
    else:
      buf0 = ensemble.open_loop_init(chunk_size, action_dim, (b,), period=query_period)
    period = ensemble.query_period(buf0)

    def query(state, t):
      obs = _policy_obs(env, state, t, env_ids, cameras, image_size, render_fn)
      chunk = policy_fn(params, obs)
      if chunk.shape != (b, chunk_size, action_dim):
        raise ValueError(
          f'policy returned chunks of shape {chunk.shape}, expected '
          f'{(b, chunk_size, action_dim)} (batch, chunk_size, action_dim).'
        )
      return chunk.astype(jnp.float32)

    def step(carry, t):
      state, buf = carry
      if period == 1:
        chunk = query(state, t)
      else:  # skip rendering and the policy between queries (t is not batched, so cond really skips)
        chunk = jax.lax.cond(
          t % period == 0,
          lambda s: query(s, t),
          lambda s: jnp.zeros((b, chunk_size, action_dim), jnp.float32),
          state,
        )
      out = {}
      if record and temporal_agg:  # also how much the averaged chunks disagree about this step
        buf, action, out['ensemble_spread'] = ensemble.update_with_spread(buf, chunk, t)  # (B, 14) x 2
      else:
        buf, action = ensemble.update(buf, chunk, t)  # (B, 14)
      if record:
        out['qpos'] = state.obs['qpos'].astype(jnp.float32)
        out['physics_qpos'] = state.data.qpos
        out['targets'] = action
      state = jax.vmap(env.step)(state, action)
      out['rewards'] = state.reward.astype(jnp.int32)
      if 'strict' in state.info:  # the task's per-step strict condition (envs_mjx.tasks.strict_step)
        out['strict'] = state.info['strict'].astype(bool)
      return (state, buf), out

    _, outs = jax.lax.scan(step, (state0, buf0), jnp.arange(episode_len, dtype=jnp.int32))
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), outs)  # (B, T, ...)

  return jax.jit(rollout)


_COMPILED: dict = {}


def _compile(rollout, params, keys, ids):
  """AOT-compiles the group scan (timed separately from the rollouts); cached per shapes."""
  sig = jax.tree.map(lambda x: (jnp.shape(x), jnp.result_type(x)), (params, keys, ids))
  key = (rollout, jax.tree.structure((params, keys, ids)), str(sig))
  if key not in _COMPILED:
    t0 = time.perf_counter()
    _COMPILED[key] = (rollout.lower(params, keys, ids).compile(), time.perf_counter() - t0)
    if len(_COMPILED) > 32:
      _COMPILED.pop(next(iter(_COMPILED)))
  return _COMPILED[key]


def group_size_for(group_size: int | None, num_envs: int, backend: str | None = None) -> int:
  """Envs per compiled scan: ``group_size`` (default all ``num_envs``), and on the CPU backend at most
  ``constants.CPU_MAX_BATCH`` (larger XLA:CPU programs can deadlock)."""
  g = num_envs if group_size is None else int(group_size)
  if g < 1:
    raise ValueError(f'group_size must be >= 1, got {group_size}.')
  if (backend or jax.default_backend()) == 'cpu':
    g = min(g, constants.CPU_MAX_BATCH)
  return g


def evaluate(
  env,
  policy_fn: PolicyFn,
  params,
  *,
  chunk_size: int,
  num_envs: int | None = None,
  seed: int = 0,
  reset_keys: jax.Array | None = None,
  env_ids: Sequence[int] | None = None,
  episode_len: int = 400,
  group_size: int | None = None,
  cameras: Sequence[str] = (),
  image_size: tuple[int, int] | None = None,
  temporal_agg: bool = True,
  m: float = ensemble.DEFAULT_M,
  query_period: int | None = None,
  strict_fn: Callable | None = None,
  render_fn: Callable | None = None,
  record: bool = True,
  max_stage: int = tasks.MAX_STAGE,
  verbose: bool = False,
) -> EvalResult:
  """Evaluate ``policy_fn`` on ``num_envs`` envs (or the given ``reset_keys``), ``group_size`` at a time.

  Strict success: when the env reports a per-step ``info['strict']`` flag, ``strict_fn(flags (N, T))
  -> (N,) bool`` turns the episode's flags into the strict outcome; it defaults to
  ``envs_mjx.tasks.strict_success`` for ``env.task``.
  Reset keys default to ``env_keys(seed, num_envs)``; ``env_ids`` (default 0..N-1) are only passed
  to the policy in ``obs['env_id']`` (a replay oracle uses them to look its demo up). The last group
  is padded to the group size (with copies of its last env, dropped afterwards) so every group runs
  the same compiled scan; the group size is :func:`group_size_for` (``group_size``, default N, on the
  CPU at most ``constants.CPU_MAX_BATCH``). ``render_fn(mx, data, camera, H, W)``
  defaults to :func:`render_physics` with a block size for the group (`envs_mjx.render.block_size_for`).
  """
  if reset_keys is None:
    if num_envs is None or num_envs < 1:
      raise ValueError(f'num_envs must be >= 1 (or pass reset_keys), got {num_envs}.')
    reset_keys = env_keys(seed, num_envs)
  reset_keys = jnp.asarray(reset_keys)
  n = int(reset_keys.shape[0])
  if num_envs is not None and num_envs != n:
    raise ValueError(f'num_envs={num_envs} but {n} reset keys were given.')
  ids = np.arange(n, dtype=np.int32) if env_ids is None else np.asarray(env_ids, np.int32)
  if ids.shape != (n,):
    raise ValueError(f'env_ids must have one entry per env ({n}), got shape {ids.shape}.')
  g = group_size_for(group_size, n)

  rollout = make_rollout(
    env,
    policy_fn,
    chunk_size=int(chunk_size),
    episode_len=int(episode_len),
    cameras=tuple(cameras),
    image_size=None if image_size is None else tuple(image_size),
    temporal_agg=temporal_agg,
    m=m,
    query_period=query_period,
    render_fn=render_fn,
    record=record,
  )
  groups = []
  for start in range(0, n, g):
    stop = min(start + g, n)
    pad = g - (stop - start)
    keys, gid = reset_keys[start:stop], ids[start:stop]
    if pad:  # repeat the last env; its duplicates are dropped below
      keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
      gid = np.concatenate([gid, np.repeat(gid[-1:], pad)])
    groups.append((stop - start, keys, jnp.asarray(gid)))
  compiled, compile_s = _compile(rollout, params, groups[0][1], groups[0][2])

  parts = []
  run_s = 0.0
  done = 0
  for count, keys, gid in groups:
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(params, keys, gid))
    run_s += time.perf_counter() - t0
    parts.append(jax.tree.map(lambda x, c=count: np.asarray(x)[:c], out))
    done += count
    if verbose:
      eta = run_s / done * (n - done)  # the remaining groups at this group's pace (compile excluded)
      print(
        f'  envs {done}/{n}  ({run_s:.1f} s, {done * episode_len / run_s:.0f} env-steps/s, '
        f'{done / run_s:.1f} episodes/s, ETA {eta:.0f} s)',
        flush=True,
      )

  cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
  rewards = cat['rewards']
  strict = None
  if 'strict' in cat:
    if strict_fn is None and hasattr(env, 'task'):
      strict_fn = functools.partial(tasks.strict_success, env.task)
    if strict_fn is not None:
      strict = np.asarray(strict_fn(cat['strict'])).astype(bool).reshape(n)
  max_reward = rewards.max(axis=1)
  return EvalResult(
    env_ids=ids,
    rewards=rewards,
    max_reward=max_reward,
    episode_return=rewards.sum(axis=1).astype(np.int64),
    success=max_reward >= max_stage,
    strict_success=strict,
    strict_flags=cat.get('strict'),
    targets=cat.get('targets'),
    qpos=cat.get('qpos'),
    physics_qpos=cat.get('physics_qpos'),
    max_stage=max_stage,
    compile_s=compile_s,
    run_s=run_s,
    group_size=g,
    ensemble_spread=cat.get('ensemble_spread'),
  )


def replay_policy(actions: np.ndarray, chunk_size: int) -> tuple[PolicyFn, jax.Array]:
  """Oracle that replays recorded joint actions (N, T, 14) as chunks: env i, step t -> actions[i, t:t+K].

  Steps past the end repeat the last action. Returns (policy_fn, params); obs['env_id'] picks the demo.
  """
  actions = jnp.asarray(actions, jnp.float32)
  if actions.ndim != 3:
    raise ValueError(f'actions must be (N, T, A), got shape {actions.shape}.')
  t_len = actions.shape[1]

  def policy_fn(params, obs):
    idx = obs['step'][:, None] + jnp.arange(chunk_size)[None, :]  # (B, K)
    idx = jnp.minimum(idx, t_len - 1)
    demo = params[obs['env_id']]  # (B, T, A)
    return jnp.take_along_axis(demo, idx[:, :, None], axis=1)  # (B, K, A)

  return policy_fn, actions
