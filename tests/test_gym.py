"""gymnasium wrappers (envs_mjx.gym): check_env, vector stepping with next-step autoreset, seeds, success
flags, registration.

The default tier runs the wrappers over tests/toy_env.py's pure-JAX env (the same State contract as
the MJX registry envs, compiled in a second); the integration tier repeats check_env and the vector
batch on the MJX scenes, whose step programs take minutes to compile on a small CPU.
"""

from __future__ import annotations

import warnings

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from act_jax import evaluate
from envs_mjx import constants
from envs_mjx import gym as gym_lib
from envs_mjx import tasks
from tests import toy_env

H, W = 12, 16
TOY = toy_env.ToyEnv()
toy_reset, toy_step = jax.jit(TOY.reset), jax.jit(TOY.step)  # the reference, jitted (eager is slow)
toy_image = jax.jit(lambda data, cam: toy_env.toy_render(None, data, cam, H, W), static_argnums=1)


def _toy_kw(episode_len=5, cameras=('top', 'left_wrist')):
  # One env object for all: the wrappers' compiled programs are cached per env, cameras and image size.
  return dict(
    env=TOY,
    episode_len=episode_len,
    render_fn=toy_env.toy_render,
    cameras=cameras,
    image_size=(H, W),
  )


def _checked(env):
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter('always')
    check_env(env)
  # Left out: no spec (made without gymnasium.make) and the advice to normalise Box actions to [-1, 1]
  # (the actions are the original's absolute joint targets).
  msgs = [
    str(w.message) for w in caught if 'spec' not in str(w.message) and 'recommend' not in str(w.message)
  ]
  assert not msgs, msgs


def test_single_env_passes_check_env():
  env = gym_lib.AlohaGymEnv(render_mode='rgb_array', **_toy_kw())
  _checked(env)
  obs, info = env.reset(seed=3)
  assert set(obs) == {'agent_pos', 'pixels'} and set(obs['pixels']) == {'top', 'left_wrist'}
  assert obs['pixels']['top'].shape == (H, W, 3) and obs['agent_pos'].dtype == np.float64
  assert info == {
    'is_success': False,
    'strict_success': False,
    'max_reward': info['max_reward'],
    'strict': False,
    'step': 0,
  }
  np.testing.assert_array_equal(env.render(), obs['pixels']['top'])


def test_state_only_env_passes_check_env():
  state_only = gym_lib.AlohaGymEnv(**_toy_kw(cameras=()))
  _checked(state_only)
  assert set(state_only.reset(seed=0)[0]) == {'agent_pos'}


def test_seeded_reset_starts_where_the_evaluation_does():
  single = gym_lib.AlohaGymEnv(**_toy_kw())
  vec = gym_lib.AlohaVectorEnv(num_envs=2, **_toy_kw())
  obs, _ = vec.reset(seed=7)
  keys = evaluate.env_keys(7, 2)
  for i in range(2):
    want = toy_reset(keys[i])
    np.testing.assert_allclose(obs['agent_pos'][i], want.obs['qpos'], atol=1e-6)
    np.testing.assert_array_equal(obs['pixels']['left_wrist'][i], toy_image(want.data, 'left_wrist'))
  np.testing.assert_array_equal(single.reset(seed=7)[0]['agent_pos'], obs['agent_pos'][0])
  per_env, _ = vec.reset(seed=[5, 7])  # one seed per env: as a single env reset with that seed
  np.testing.assert_array_equal(per_env['agent_pos'][1], obs['agent_pos'][0])
  a, _ = vec.reset()
  b, _ = vec.reset()
  assert not np.array_equal(a['agent_pos'], b['agent_pos'])


def test_vector_steps_and_autoresets_next_step():
  n, length = 2, 3
  vec = gym_lib.AlohaVectorEnv(num_envs=n, **_toy_kw(episode_len=length))
  assert vec.metadata['autoreset_mode'] == gymnasium.vector.AutoresetMode.NEXT_STEP
  assert vec.observation_space['pixels']['top'].shape == (n, H, W, 3)
  assert vec.single_action_space.shape == (14,) and vec.action_space.shape == (n, 14)
  obs, info = vec.reset(seed=1)
  assert obs in vec.observation_space and info['_is_success'].all()
  keys = evaluate.env_keys(1, n)
  states = [toy_reset(k) for k in keys]
  rng = np.random.default_rng(0)
  for t in range(1, length + 1):
    actions = rng.uniform(-1, 1, (n, 14)).astype(np.float32)
    obs, reward, term, trunc, info = vec.step(actions)
    states = [toy_step(s, a) for s, a in zip(states, actions)]
    for i, s in enumerate(states):
      np.testing.assert_allclose(obs['agent_pos'][i], s.obs['qpos'], atol=1e-6)
      assert reward[i] == float(s.reward) and info['max_reward'][i] == int(s.max_reward)
    assert obs in vec.observation_space and not term.any() and info['step'].tolist() == [t] * n
    np.testing.assert_array_equal(trunc, [t == length] * n)
  # The step after the last one resets every env (action ignored): reward 0, no flags, a new start.
  obs, reward, term, trunc, info = vec.step(np.full((n, 14), 9.0, np.float32))
  assert not term.any() and not trunc.any() and (reward == 0).all() and (info['step'] == 0).all()
  for i in range(n):
    fresh = toy_reset(jax.random.fold_in(keys[i], 1))  # env i's second episode
    np.testing.assert_allclose(obs['agent_pos'][i], fresh.obs['qpos'], atol=1e-6)
  obs, reward, term, trunc, info = vec.step(np.zeros((n, 14), np.float32))
  assert (info['step'] == 1).all() and not trunc.any()


def test_success_flags_agree_with_the_task_definitions():
  """A driven episode that reaches, leaves and regains the top stage: is_success is the top stage at
  any step so far, strict_success is tasks.strict_success over the step flags so far, per env."""
  length, n = 40, 2
  vec = gym_lib.AlohaVectorEnv(num_envs=n, **_toy_kw(episode_len=length))
  vec.reset(seed=2)
  goals = np.stack([np.asarray(toy_reset(k).info['goal']) for k in evaluate.env_keys(2, n)])
  rewards, flags, success, strict = [], [], [], []
  for t in range(length):
    leave = np.full(n, t < 6) | ((18 <= t < 21) & (np.arange(n) == 0))  # env 0 leaves for 3 steps
    actions = np.where(leave[:, None], goals + 2.0, goals).astype(np.float32)
    _, reward, _, trunc, info = vec.step(actions)
    rewards.append(reward), flags.append(info['strict']), success.append(info['is_success'])
    strict.append(info['strict_success'])
  rewards, flags = np.stack(rewards, 1), np.stack(flags, 1)  # (N, T)
  assert trunc.all() and (rewards.max(1) == 4).all() and (rewards[:, :3] < 4).all()
  for t in range(length):
    np.testing.assert_array_equal(success[t], rewards[:, : t + 1].max(1) >= 4)
    np.testing.assert_array_equal(strict[t], tasks.strict_success('transfer_cube', flags[:, : t + 1]))
  # Both outcomes occur: env 0 left the goal 19 steps before the end (the window is 20), env 1 did not.
  assert strict[-1].tolist() == [False, True] and success[-1].all()


def test_registration_and_bad_arguments():
  kw = _toy_kw()
  env = gymnasium.make('ActJax/TransferCube-v0', **kw)
  assert env.spec.id == 'ActJax/TransferCube-v0' and isinstance(env.unwrapped, gym_lib.AlohaGymEnv)
  assert env.unwrapped.episode_len == 5
  vec = gymnasium.make_vec('ActJax/Insertion-v0', num_envs=2, **kw)
  assert isinstance(vec, gym_lib.AlohaVectorEnv) and vec.num_envs == 2 and vec.task == 'insertion'
  with pytest.raises(ValueError, match='actions of shape'):
    vec.reset(seed=0) and vec.step(np.zeros((3, 14)))
  with pytest.raises(ValueError, match='reset'):
    gym_lib.AlohaGymEnv(**kw).step(np.zeros(14))
  with pytest.raises(ValueError, match='unknown task|task'):
    gym_lib.AlohaGymEnv(task='stack', **kw)
  with pytest.raises(ValueError, match='image_size'):
    gym_lib.AlohaGymEnv(**dict(kw, image_size=(0, 4)))
  with pytest.raises(ValueError, match='render_fn'):
    gym_lib.AlohaGymEnv(env=toy_env.ToyEnv())
  with pytest.raises(ValueError, match='seed'):
    gym_lib.AlohaGymEnv(**kw).reset(seed=2**40)


# ---------------------------------------------------------------------------------------------
# The MJX scenes (integration tier: each batch size's step program compiles for minutes on 2 cores).
MJX_KW = dict(image_size=(48, 64), episode_len=2)


@pytest.mark.integration
def test_mjx_single_env_passes_check_env():
  env = gymnasium.make('ActJax/TransferCube-v0', render_mode='rgb_array', **MJX_KW)
  _checked(env.unwrapped)
  obs, info = env.reset(seed=0)
  assert obs['pixels']['top'].shape == (48, 64, 3) and obs['pixels']['top'].std() > 5  # a real picture
  np.testing.assert_allclose(obs['agent_pos'][:6], constants.START_ARM_POSE[:6], atol=1e-5)
  assert not info['is_success'] and not info['strict_success']
  lo, hi = env.action_space.low, env.action_space.high
  assert lo[6] == 0 and hi[6] == 1 and hi[1] == pytest.approx(1.25664, abs=1e-4)  # shoulder range


@pytest.mark.integration
def test_mjx_vector_batch_steps_and_autoresets():
  vec = gymnasium.make_vec('ActJax/TransferCube-v0', num_envs=2, **MJX_KW)
  assert isinstance(vec, gym_lib.AlohaVectorEnv)
  obs, _ = vec.reset(seed=0)
  assert obs in vec.observation_space
  single = gym_lib.AlohaGymEnv(**MJX_KW)  # env 0 of seed 0 starts the same (same object poses)
  one, _ = single.reset(seed=0)
  np.testing.assert_allclose(one['agent_pos'], obs['agent_pos'][0], atol=1e-6)
  assert np.abs(one['pixels']['top'].astype(int) - obs['pixels']['top'][0]).mean() < 0.5
  assert not np.array_equal(obs['pixels']['top'][0], obs['pixels']['top'][1])  # other cube positions
  hold = np.tile(np.concatenate([constants.START_ARM_POSE[:6], [1.0]] * 2), (2, 1)).astype(np.float32)
  for t in (1, 2):
    obs, reward, term, trunc, info = vec.step(hold)
    assert obs in vec.observation_space and (reward == 0).all() and not term.any()
    assert trunc.tolist() == [t == 2] * 2 and (info['step'] == t).all()
    assert not info['is_success'].any() and not info['strict_success'].any()
  obs, reward, term, trunc, info = vec.step(hold)  # the next-step autoreset
  assert (info['step'] == 0).all() and not trunc.any() and (reward == 0).all()
  np.testing.assert_allclose(
    obs['agent_pos'][:, :6], np.tile(constants.START_ARM_POSE[:6], (2, 1)), atol=1e-5
  )
  with pytest.raises(ValueError, match=r"unknown camera\(s\) \['nope'\].*'top'"):
    gym_lib.AlohaGymEnv(cameras=('top', 'nope'), **MJX_KW)
