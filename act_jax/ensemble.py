"""Temporal ensembling and open-loop chunk execution, as pure JAX functions.

ACT predicts a chunk of K future joint targets at every query. Two ways to turn chunks into one
action per control step:

* Temporal ensemble (paper Sec. IV-B): query every step; the action for step t is the weighted mean
  of every prediction made for t, i.e. chunk_s[t - s] for the chunks made at s in (t-K, t], with
  weights exp(-m * i), i = 0 the OLDEST of those predictions, normalised (m >= 0 as in the original;
  m < 0 weights the newest most, a diagnostic the original does not have). The original code keeps a
  T x (T+K) x A array of all predictions; here a ring buffer of the last K chunks holds the same
  information in O(K^2 A) memory independent of the episode length.
* Open loop: query every ``period`` steps (``period = K`` in the original without ensembling) and
  execute the chunk as predicted.

Both buffers share one interface so the evaluation loop can switch between them:
``update(buffer, chunk, t) -> (buffer, action)``; ``needs_query(buffer, t)`` says whether the chunk
passed at step t is used at all (so the caller may skip the policy query).
"""

from __future__ import annotations

import math
from typing import Union

import jax
import jax.numpy as jnp
from flax import struct

DEFAULT_M = 0.01  # exp-weight decay of the original code (imitate_episodes.py, k = 0.01)


@struct.dataclass
class EnsembleBuffer:
  """Ring buffer of the last K chunks; slot t % K holds the chunk queried at step t."""

  chunks: jax.Array  # (*B, K, K, A) slot, offset within the chunk, action dim
  made_at: jax.Array  # (*B, K) int32 step at which the slot's chunk was queried, -1 = empty
  m: float = struct.field(pytree_node=False, default=DEFAULT_M)

  @property
  def chunk_size(self) -> int:
    return self.chunks.shape[-2]

  @property
  def batch_shape(self) -> tuple[int, ...]:
    return self.made_at.shape[:-1]


@struct.dataclass
class OpenLoopBuffer:
  """The chunk being executed and the step it was queried at; re-queried every ``period`` steps."""

  chunk: jax.Array  # (*B, K, A)
  made_at: jax.Array  # (*B,) int32, -1 = nothing queried yet
  period: int = struct.field(pytree_node=False, default=1)

  @property
  def chunk_size(self) -> int:
    return self.chunk.shape[-2]

  @property
  def batch_shape(self) -> tuple[int, ...]:
    return self.made_at.shape


Buffer = Union[EnsembleBuffer, OpenLoopBuffer]


def _check_sizes(chunk_size: int, action_dim: int) -> None:
  if int(chunk_size) < 1:
    raise ValueError(f'chunk_size must be >= 1, got {chunk_size}.')
  if int(action_dim) < 1:
    raise ValueError(f'action_dim must be >= 1, got {action_dim}.')


def _check_m(m) -> None:
  if not math.isfinite(float(m)):
    raise ValueError(
      f'ensemble decay m must be a finite number (0 = plain mean, > 0 favours the oldest '
      f'predictions as in the original, < 0 the newest), got {m}.'
    )


def init(
  chunk_size: int, action_dim: int, batch_shape: tuple[int, ...] = (), m: float = DEFAULT_M, dtype=jnp.float32
) -> EnsembleBuffer:
  """Empty temporal-ensemble buffer for ``batch_shape`` independent rollouts."""
  _check_sizes(chunk_size, action_dim)
  _check_m(m)
  batch_shape = tuple(batch_shape)
  k = int(chunk_size)
  return EnsembleBuffer(
    chunks=jnp.zeros(batch_shape + (k, k, int(action_dim)), dtype),
    made_at=jnp.full(batch_shape + (k,), -1, jnp.int32),
    m=float(m),
  )


def open_loop_init(
  chunk_size: int,
  action_dim: int,
  batch_shape: tuple[int, ...] = (),
  period: int | None = None,
  dtype=jnp.float32,
) -> OpenLoopBuffer:
  """Empty open-loop buffer; ``period`` defaults to the chunk size (the original without ensembling)."""
  _check_sizes(chunk_size, action_dim)
  period = int(chunk_size) if period is None else int(period)
  if not 1 <= period <= int(chunk_size):
    raise ValueError(
      f'open-loop period must be in [1, chunk_size={chunk_size}], got {period}: '
      'a chunk cannot be executed beyond its last prediction.'
    )
  batch_shape = tuple(batch_shape)
  return OpenLoopBuffer(
    chunk=jnp.zeros(batch_shape + (int(chunk_size), int(action_dim)), dtype),
    made_at=jnp.full(batch_shape, -1, jnp.int32),
    period=period,
  )


def _ensemble_single(chunks: jax.Array, made_at: jax.Array, chunk: jax.Array, t: jax.Array, m):
  """One rollout: chunks (K, K, A), made_at (K,), chunk (K, A), t (), m float or traced ().

  Returns (chunks, made_at, action (A,), spread (A,)): spread is the weighted standard deviation of
  the predictions averaged into the action (0 where they all agree).
  """
  k = chunks.shape[0]
  slot = t % k
  chunks = chunks.at[slot].set(chunk.astype(chunks.dtype))  # (K, K, A)
  made_at = made_at.at[slot].set(t)  # (K,)
  age = t - made_at  # (K,) how many steps ago each slot's chunk was queried
  valid = (made_at >= 0) & (age >= 0) & (age < k)
  preds = jnp.take_along_axis(chunks, jnp.clip(age, 0, k - 1)[:, None, None], axis=1)[:, 0]  # (K, A)
  # i = rank of the prediction among the valid ones, oldest first (what the original's row order gives).
  # Steps arrive once each in increasing order, so the n valid slots hold the chunks made at
  # t - n + 1 .. t and the one made `age` steps ago has rank n - 1 - age: O(K) work instead of
  # ranking K x K pairs (the oldest valid prediction keeps weight 1, so no weight underflows to 0/0).
  n = jnp.sum(valid)
  rank = (n - 1 - age).astype(preds.dtype)  # (K,) meaningful where valid
  # For m < 0 the newest prediction (rank n - 1) has the largest weight: its exponent is subtracted so
  # nothing overflows. For m >= 0 the shift is 0 and the weights are the original's exp(-m i) exactly.
  shift = jnp.where(m < 0, -m * (n - 1).astype(preds.dtype), 0.0)
  w = jnp.where(valid, jnp.exp(-m * rank - shift), 0.0)  # (K,)
  total = jnp.sum(w)
  action = jnp.sum(w[:, None] * preds, axis=0) / total  # (A,)
  var = jnp.sum(w[:, None] * (preds - action) ** 2, axis=0) / total  # (A,)
  return chunks, made_at, action, jnp.sqrt(jnp.maximum(var, 0.0))


def _open_loop_single(buffer: OpenLoopBuffer, chunk: jax.Array, t: jax.Array):
  take = (t % buffer.period == 0) | (buffer.made_at < 0)
  new_chunk = jnp.where(take, chunk.astype(buffer.chunk.dtype), buffer.chunk)  # (K, A)
  made_at = jnp.where(take, t, buffer.made_at)
  offset = jnp.clip(t - made_at, 0, buffer.chunk_size - 1)
  return buffer.replace(chunk=new_chunk, made_at=made_at), new_chunk[offset]


def _update(buffer: Buffer, chunk: jax.Array, t) -> tuple[Buffer, jax.Array, jax.Array | None]:
  """`update`, plus the ensemble spread (*B, A) (None for an OpenLoopBuffer)."""
  if isinstance(buffer, EnsembleBuffer):

    def single(buf, c, tt):
      chunks, made_at, action, spread = _ensemble_single(buf.chunks, buf.made_at, c, tt, buf.m)
      return buf.replace(chunks=chunks, made_at=made_at), action, spread

    expected = buffer.batch_shape + (buffer.chunks.shape[-2], buffer.chunks.shape[-1])
  elif isinstance(buffer, OpenLoopBuffer):

    def single(buf, c, tt):
      return (*_open_loop_single(buf, c, tt), None)  # no spread: one chunk, nothing averaged

    expected = buffer.chunk.shape
  else:
    raise ValueError(
      f'update() needs an EnsembleBuffer or OpenLoopBuffer, got {type(buffer).__name__}; '
      'create one with ensemble.init or ensemble.open_loop_init.'
    )
  chunk = jnp.asarray(chunk)
  if chunk.shape != expected:
    raise ValueError(
      f'chunk has shape {chunk.shape}, the buffer expects {expected} '
      '(batch_shape + (chunk_size, action_dim)).'
    )
  t = jnp.asarray(t, jnp.int32)
  nb = len(buffer.batch_shape)
  if t.ndim not in (0, nb) or (t.ndim == nb and t.shape != buffer.batch_shape):
    raise ValueError(f't must be a scalar or have the batch shape {buffer.batch_shape}, got {t.shape}.')
  fn = single
  t_axis = 0 if t.ndim else None
  for _ in range(nb):
    fn = jax.vmap(fn, in_axes=(0, 0, t_axis))
  return fn(buffer, chunk, t)


def update(buffer: Buffer, chunk: jax.Array, t) -> tuple[Buffer, jax.Array]:
  """Insert the chunk queried at step ``t`` and return the action to execute at ``t``.

  buffer: from ``init`` (temporal ensemble) or ``open_loop_init``; chunk: (*B, K, A) un-normalised
  predictions for steps t .. t+K-1; t: int scalar (shared by the batch) or (*B,) int array. Steps
  must be passed in increasing order, once each. For an ``OpenLoopBuffer`` the chunk is only taken
  when ``needs_query(buffer, t)``; otherwise it is ignored (pass anything of the right shape).
  Returns (buffer, action (*B, A)).
  """
  buffer, action, _ = _update(buffer, chunk, t)
  return buffer, action


def update_with_spread(
  buffer: EnsembleBuffer, chunk: jax.Array, t
) -> tuple[EnsembleBuffer, jax.Array, jax.Array]:
  """`update` for the temporal ensemble, also returning the spread (*B, A) of step ``t``.

  The spread is the weighted standard deviation of the predictions averaged into the action, with the
  ensemble's own weights: how much the chunks queried at t-K+1 .. t disagree about step t (0 where
  they agree). A diagnostic: large values show where averaging blends different plans (e.g. when to
  close a gripper).
  """
  if not isinstance(buffer, EnsembleBuffer):
    raise ValueError(f'update_with_spread() needs an EnsembleBuffer, got {type(buffer).__name__}.')
  return _update(buffer, chunk, t)


def needs_query(buffer: Buffer, t) -> jax.Array:
  """Whether the chunk given to ``update`` at step t is used (always for the temporal ensemble)."""
  if isinstance(buffer, EnsembleBuffer):
    return jnp.asarray(True)
  if isinstance(buffer, OpenLoopBuffer):
    return jnp.asarray(t) % buffer.period == 0
  raise ValueError(f'needs_query() needs an EnsembleBuffer or OpenLoopBuffer, got {type(buffer).__name__}.')


def query_period(buffer: Buffer) -> int:
  """Policy query period in steps: 1 for the temporal ensemble, ``period`` for open loop."""
  return 1 if isinstance(buffer, EnsembleBuffer) else buffer.period


def _run_episode(buffer: Buffer, chunks: jax.Array) -> jax.Array:
  def body(buf, xs):
    chunk, t = xs
    buf, action = update(buf, chunk, t)
    return buf, action

  ts = jnp.arange(chunks.shape[0], dtype=jnp.int32)
  _, actions = jax.lax.scan(body, buffer, (chunks, ts))
  return actions


_run_episode_jit = jax.jit(_run_episode)


@jax.jit
def _ensemble_episode(chunks: jax.Array, m: jax.Array) -> jax.Array:
  # m is traced, so one compilation serves every decay value.
  t_len, k, a = chunks.shape

  def body(carry, xs):
    chunk, t = xs
    buf_chunks, made_at, action, _ = _ensemble_single(*carry, chunk, t, m)
    return (buf_chunks, made_at), action

  buf0 = init(k, a, dtype=chunks.dtype)
  ts = jnp.arange(t_len, dtype=jnp.int32)
  _, actions = jax.lax.scan(body, (buf0.chunks, buf0.made_at), (chunks, ts))
  return actions  # (T, A)


def ensemble_episode(chunks: jax.Array, m: float = DEFAULT_M) -> jax.Array:
  """Temporal ensemble of a whole episode of chunks (T, K, A) queried at every step -> actions (T, A)."""
  chunks = jnp.asarray(chunks)
  if chunks.ndim != 3:
    raise ValueError(f'chunks must be (T, K, A), got shape {chunks.shape}.')
  _check_m(m)
  return _ensemble_episode(chunks, jnp.asarray(m, chunks.dtype))


def open_loop_actions(chunks: jax.Array, period: int | None = None) -> jax.Array:
  """Open-loop execution of an episode of per-step chunks (T, K, A) -> actions (T, A)."""
  chunks = jnp.asarray(chunks)
  if chunks.ndim != 3:
    raise ValueError(f'chunks must be (T, K, A), got shape {chunks.shape}.')
  buf = open_loop_init(chunks.shape[1], chunks.shape[2], period=period, dtype=chunks.dtype)
  return _run_episode_jit(buf, chunks)
