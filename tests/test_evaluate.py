"""Vmapped evaluation: batching/grouping invariance, replay oracle, open loop vs ensemble paths."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from act_jax import evaluate


# ---------------------------------------------------------------------------------------------
# A tiny pure-JAX env with the registry's State contract (used for fast checks of the loop logic;
# the MJX scenes are exercised below).
@struct.dataclass
class _ToyData:
  qpos: jax.Array  # (14,)


@struct.dataclass
class _ToyState:
  data: _ToyData
  obs: dict
  reward: jax.Array
  max_reward: jax.Array
  step: jax.Array
  info: dict


class _ToyEnv:
  """qpos chases the action with a nonlinearity; stage = how many of 4 thresholds to a goal are met."""
  mjx_model = None

  def _stage(self, q, goal):
    d = jnp.linalg.norm(q - goal)
    return jnp.sum(d < jnp.array([2.0, 1.0, 0.5, 0.1])).astype(jnp.int32)

  def reset(self, rng):
    q = jax.random.normal(rng, (14,))
    k1, k2 = jax.random.split(jax.random.fold_in(rng, 1))
    d = jax.random.normal(k1, (14,))
    goal = jax.random.uniform(k2, (), minval=0.0, maxval=2.5) * d / jnp.linalg.norm(d)
    r = self._stage(q, goal)
    return _ToyState(_ToyData(q), {'qpos': q, 'qvel': jnp.zeros(14)}, r, r, jnp.int32(0),
                     {'goal': goal, 'strict': r >= 3})

  def step(self, state, action):
    q = state.data.qpos
    q = q + 0.3 * (action - q) + 0.05 * jnp.sin(3.0 * q)
    r = self._stage(q, state.info['goal'])
    return state.replace(data=_ToyData(q), obs={'qpos': q, 'qvel': jnp.zeros(14)}, reward=r,
                         max_reward=jnp.maximum(state.max_reward, r), step=state.step + 1,
                         info={**state.info, 'strict': r >= 3})


def _toy_policy(params, obs):
  """Closed-loop policy that depends on the observation: chunk of steps toward a fixed point."""
  k = params['k']
  target = params['w'] * jnp.tanh(obs['qpos'])  # (B, 14)
  ramp = jnp.linspace(0.0, 1.0, k)[None, :, None]
  return obs['qpos'][:, None, :] + ramp * (target - obs['qpos'])[:, None, :]  # (B, K, 14)


def _toy_params(k):
  return {'k': k, 'w': jnp.float32(0.2)}


def test_vmapped_equals_separate_evaluations_toy():
  env, k, n, t_len = _ToyEnv(), 5, 6, 30
  pol = lambda p, o: _toy_policy({'k': k, 'w': p}, o)
  full = evaluate.evaluate(env, pol, jnp.float32(0.2), chunk_size=k, num_envs=n, seed=3, episode_len=t_len)
  keys = evaluate.env_keys(3, n)
  for i in range(n):
    one = evaluate.evaluate(env, pol, jnp.float32(0.2), chunk_size=k, reset_keys=keys[i:i + 1],
                            env_ids=[i], episode_len=t_len)
    np.testing.assert_array_equal(one.rewards[0], full.rewards[i])
    np.testing.assert_allclose(one.targets[0], full.targets[i], rtol=1e-5, atol=1e-6)
  # Groups (with a padded last group) give the same outcomes as one batch.
  grouped = evaluate.evaluate(env, pol, jnp.float32(0.2), chunk_size=k, num_envs=n, seed=3,
                              episode_len=t_len, group_size=4)
  np.testing.assert_array_equal(grouped.rewards, full.rewards)
  np.testing.assert_allclose(grouped.qpos, full.qpos, rtol=1e-5, atol=1e-6)
  assert grouped.num_envs == n and grouped.group_size == 4
  # Outcomes actually vary across envs (the check above is not vacuous) and success = max stage 4.
  assert len(set(full.max_reward.tolist())) > 1
  np.testing.assert_array_equal(full.success, full.max_reward == 4)
  np.testing.assert_array_equal(full.episode_return, full.rewards.sum(1))


def test_env_keys_do_not_depend_on_count():
  np.testing.assert_array_equal(np.asarray(evaluate.env_keys(5, 10))[3:7],
                                np.asarray(evaluate.env_keys(5, 4, first_env=3)))
  assert not np.array_equal(np.asarray(evaluate.env_keys(5, 2)), np.asarray(evaluate.env_keys(6, 2)))


@pytest.mark.parametrize('temporal_agg', [True, False])
def test_replay_oracle_reproduces_open_loop_actions(temporal_agg):
  """Replayed demo actions come out unchanged through the ensemble (all chunks agree) and open loop."""
  env, k, n, t_len = _ToyEnv(), 7, 3, 25
  rng = np.random.default_rng(0)
  demos = rng.normal(size=(n, t_len, 14)).astype(np.float32)
  pol, params = evaluate.replay_policy(demos, k)
  res = evaluate.evaluate(env, pol, params, chunk_size=k, num_envs=n, episode_len=t_len,
                          temporal_agg=temporal_agg)
  np.testing.assert_allclose(res.targets, demos, rtol=1e-5, atol=1e-5)


def test_open_loop_queries_only_every_period():
  env, k, n, t_len = _ToyEnv(), 6, 2, 20
  calls = []

  def pol(params, obs):
    jax.debug.callback(lambda s: calls.append(int(s[0])), obs['step'])
    return _toy_policy(_toy_params(k), obs)

  evaluate.evaluate(env, pol, None, chunk_size=k, num_envs=n, episode_len=t_len, temporal_agg=False,
                    query_period=4)
  assert calls == list(range(0, t_len, 4))


def test_stage_shares_and_strict_fn():
  env, k, n, t_len = _ToyEnv(), 4, 5, 15
  pol = lambda p, o: _toy_policy(_toy_params(k), o)
  strict = lambda flags: np.all(flags[:, -2:], axis=1)  # like tasks.strict_success with a window of 2
  res = evaluate.evaluate(env, pol, None, chunk_size=k, num_envs=n, episode_len=t_len, strict_fn=strict)
  np.testing.assert_array_equal(res.strict_flags, res.rewards >= 3)
  np.testing.assert_array_equal(res.strict_success, np.all(res.rewards[:, -2:] >= 3, axis=1))
  shares = res.stage_shares()
  assert shares[0] == 1.0
  for r in range(5):
    assert shares[r] == pytest.approx(np.mean(res.max_reward >= r))
  assert res.env_steps_per_s > 0 and res.compile_s > 0


def test_evaluate_bad_inputs():
  env = _ToyEnv()
  pol = lambda p, o: _toy_policy(_toy_params(4), o)
  with pytest.raises(ValueError, match='num_envs'):
    evaluate.evaluate(env, pol, None, chunk_size=4, num_envs=0, episode_len=5)
  with pytest.raises(ValueError, match='expected'):  # policy chunk size disagrees with chunk_size
    evaluate.evaluate(env, pol, None, chunk_size=5, num_envs=2, episode_len=5)
  with pytest.raises(ValueError, match='image_size'):
    evaluate.evaluate(env, pol, None, chunk_size=4, num_envs=2, episode_len=5, cameras=('top',))
  with pytest.raises(ValueError, match='group_size'):
    evaluate.evaluate(env, pol, None, chunk_size=4, num_envs=2, episode_len=5, group_size=0)
