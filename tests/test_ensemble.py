"""Temporal ensembling and open-loop execution against a direct reference of the original formula."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from act_jax import ensemble


def original_temporal_agg(chunks: np.ndarray, m: float) -> np.ndarray:
  """The original's eval_bc formula written out: full T x (T+K) x A buffer of every prediction.

  At step t: all_time_actions[t, t:t+K] = chunk_t; the predictions for t are column t; a row counts
  as populated when all its entries are non-zero; weights exp(-m * i) over the populated rows in row
  order (i = 0 the oldest), normalised.
  """
  t_len, k, a = chunks.shape
  all_time_actions = np.zeros((t_len, t_len + k, a), np.float64)
  out = np.zeros((t_len, a), np.float64)
  for t in range(t_len):
    all_time_actions[t, t : t + k] = chunks[t]
    for_curr = all_time_actions[:, t]  # (T, A)
    populated = np.all(for_curr != 0, axis=1)
    for_curr = for_curr[populated]
    w = np.exp(-m * np.arange(len(for_curr)))
    w = w / w.sum()
    out[t] = (for_curr * w[:, None]).sum(axis=0)
  return out


def random_chunks(seed: int, t_len: int, k: int, a: int) -> np.ndarray:
  rng = np.random.default_rng(seed)
  # Bounded away from zero so the original's "populated = non-zero" test sees every prediction.
  mag = rng.uniform(0.1, 2.0, size=(t_len, k, a))
  sign = rng.choice([-1.0, 1.0], size=(t_len, k, a))
  return (mag * sign).astype(np.float32)


@pytest.mark.parametrize(
  't_len,k,a,m',
  [
    (1, 1, 3, 0.01),
    (7, 1, 2, 0.01),
    (5, 8, 3, 0.01),  # episode shorter than a chunk: only the first-K regime
    (40, 10, 14, 0.01),
    (33, 6, 4, 0.0),  # plain mean
    (50, 16, 5, 0.5),  # steep decay: strong preference for the oldest prediction
    (25, 25, 2, 0.1),  # episode exactly one chunk long
    (130, 100, 2, 1.0),  # paper chunk, weights down to exp(-99): no underflow to 0/0
    (60, 20, 3, -0.1),  # m < 0: the newest prediction weighs most
    (130, 100, 2, -1.0),  # ... steeply, weights up to exp(99) before normalising: no overflow
  ],
)
def test_ring_buffer_matches_original_formula(t_len, k, a, m):
  chunks = random_chunks(t_len * 1000 + k, t_len, k, a)
  ref = original_temporal_agg(chunks, m)
  buf = ensemble.init(k, a, m=m)
  step = jax.jit(ensemble.update)
  got = []
  for t in range(t_len):
    buf, action = step(buf, chunks[t], t)
    got.append(np.asarray(action))
  got = np.stack(got)
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
  # The scan form gives the same actions as stepping one by one.
  np.testing.assert_allclose(np.asarray(ensemble.ensemble_episode(chunks, m)), got, rtol=1e-6, atol=1e-6)


def test_first_steps_are_exact_weighted_means():
  """Hand check of the first two steps: t=0 takes chunk_0[0]; t=1 weights chunk_0[1] by 1, chunk_1[0] by e^-m."""
  k, a, m = 4, 2, 0.3
  chunks = random_chunks(3, 6, k, a)
  out = np.asarray(ensemble.ensemble_episode(chunks, m))
  np.testing.assert_allclose(out[0], chunks[0, 0], rtol=1e-6)
  w = np.array([1.0, np.exp(-m)])
  w /= w.sum()
  np.testing.assert_allclose(out[1], w[0] * chunks[0, 1] + w[1] * chunks[1, 0], rtol=1e-6)
  # At t = K the chunk queried at 0 has expired: predictions from chunks 1..K only.
  w = np.exp(-m * np.arange(k))
  w /= w.sum()
  expect = sum(w[i] * chunks[1 + i, k - 1 - i] for i in range(k))
  np.testing.assert_allclose(out[k], expect, rtol=1e-5)


def test_buffer_memory_is_independent_of_episode_length():
  buf = ensemble.init(100, 14)
  assert buf.chunks.shape == (100, 100, 14) and buf.made_at.shape == (100,)
  step = jax.jit(ensemble.update)
  chunk = jnp.ones((100, 14))
  for t in (0, 1, 399, 5000):  # shapes never change, whatever t
    buf, _ = step(buf, chunk, t)
    assert buf.chunks.shape == (100, 100, 14)


def test_batched_buffer_equals_per_rollout_buffers():
  t_len, k, a, b = 12, 5, 3, 4
  chunks = np.stack([random_chunks(s, t_len, k, a) for s in range(b)], axis=1)  # (T, B, K, A)
  buf = ensemble.init(k, a, batch_shape=(b,), m=0.05)
  step = jax.jit(ensemble.update)
  batched = []
  for t in range(t_len):
    buf, action = step(buf, chunks[t], t)
    assert action.shape == (b, a)
    batched.append(np.asarray(action))
  batched = np.stack(batched, axis=1)  # (B, T, A)
  for i in range(b):
    np.testing.assert_allclose(batched[i], original_temporal_agg(chunks[:, i], 0.05), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize('k,period', [(5, None), (6, 3), (4, 1)])
def test_open_loop_executes_chunks_as_given(k, period):
  t_len, a = 17, 3
  chunks = random_chunks(11, t_len, k, a)
  n = k if period is None else period
  expect = np.stack([chunks[(t // n) * n, t % n] for t in range(t_len)])
  buf = ensemble.open_loop_init(k, a, period=period)
  assert ensemble.query_period(buf) == n
  step = jax.jit(ensemble.update)
  got = []
  for t in range(t_len):
    assert bool(ensemble.needs_query(buf, t)) == (t % n == 0)
    # Chunks passed at non-query steps are ignored: give garbage there.
    given = chunks[t] if t % n == 0 else np.full((k, a), 1e6, np.float32)
    buf, action = step(buf, given, t)
    got.append(np.asarray(action))
  np.testing.assert_array_equal(np.stack(got), expect)
  np.testing.assert_array_equal(np.asarray(ensemble.open_loop_actions(chunks, period)), expect)


def test_temporal_ensemble_always_needs_query():
  buf = ensemble.init(3, 2)
  assert ensemble.query_period(buf) == 1
  assert all(bool(ensemble.needs_query(buf, t)) for t in range(5))


def test_bad_inputs():
  with pytest.raises(ValueError, match='chunk_size'):
    ensemble.init(0, 14)
  with pytest.raises(ValueError, match='m must be a finite number'):
    ensemble.init(10, 14, m=float('nan'))
  with pytest.raises(ValueError, match='m must be a finite number'):
    ensemble.ensemble_episode(jnp.ones((3, 2, 1)), m=float('inf'))
  with pytest.raises(ValueError, match='period'):
    ensemble.open_loop_init(10, 14, period=11)
  buf = ensemble.init(10, 14)
  with pytest.raises(ValueError, match='expects'):
    ensemble.update(buf, jnp.zeros((9, 14)), 0)
  with pytest.raises(ValueError, match='EnsembleBuffer or OpenLoopBuffer'):
    ensemble.update({'chunks': 1}, jnp.zeros((10, 14)), 0)
  with pytest.raises(ValueError, match=r'\(T, K, A\)'):
    ensemble.ensemble_episode(jnp.zeros((10, 14)))


def test_spread_is_the_weighted_std_of_the_original_populated_predictions():
  t_len, k, a, m = 30, 8, 3, 0.2
  chunks = random_chunks(11, t_len, k, a)
  buf = prev = ensemble.init(k, a, (2,), m=m)
  both = np.stack([chunks, -chunks], axis=1)  # (T, 2, K, A): two rollouts
  all_time = np.zeros((t_len, t_len + k, a), np.float64)
  for t in range(t_len):
    buf, action, got = ensemble.update_with_spread(buf, both[t], t)
    got = np.asarray(got)  # (2, A)
    _, plain = ensemble.update(prev, both[t], t)  # the same action as without the spread
    np.testing.assert_array_equal(np.asarray(action), np.asarray(plain))
    prev = buf
    all_time[t, t : t + k] = chunks[t]
    preds = all_time[:, t][np.all(all_time[:, t] != 0, axis=1)]  # the original's populated rows
    w = np.exp(-m * np.arange(len(preds)))
    w = w / w.sum()
    mean = (w[:, None] * preds).sum(0)
    ref = np.sqrt((w[:, None] * (preds - mean) ** 2).sum(0))
    np.testing.assert_allclose(got[0], ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got[1], ref, rtol=1e-4, atol=1e-5)  # sign flip: same spread
  assert np.all(got > 0)  # the last step's predictions really disagree
  # identical predictions for a step: zero spread
  same = ensemble.init(k, a, m=m)
  const = np.ones((k, a), np.float32)
  for t in range(5):
    same, _, sp = ensemble.update_with_spread(same, const, t)
  np.testing.assert_allclose(np.asarray(sp), 0.0, atol=1e-6)
  with pytest.raises(ValueError, match='EnsembleBuffer'):
    ensemble.update_with_spread(ensemble.open_loop_init(k, a), const, 0)
