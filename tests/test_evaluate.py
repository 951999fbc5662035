"""Vmapped evaluation: batching/grouping invariance, replay oracle, open loop vs ensemble paths."""

from __future__ import annotations

import json
import os

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from act_jax import evaluate
from envs_mjx import collect, constants, registry
from experiments.lib import checkpoint_eval, cli
from experiments import eval as eval_cli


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
    return _ToyState(
      _ToyData(q), {'qpos': q, 'qvel': jnp.zeros(14)}, r, r, jnp.int32(0), {'goal': goal, 'strict': r >= 3}
    )

  def step(self, state, action):
    q = state.data.qpos
    q = q + 0.3 * (action - q) + 0.05 * jnp.sin(3.0 * q)
    r = self._stage(q, state.info['goal'])
    return state.replace(
      data=_ToyData(q),
      obs={'qpos': q, 'qvel': jnp.zeros(14)},
      reward=r,
      max_reward=jnp.maximum(state.max_reward, r),
      step=state.step + 1,
      info={**state.info, 'strict': r >= 3},
    )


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
    one = evaluate.evaluate(
      env, pol, jnp.float32(0.2), chunk_size=k, reset_keys=keys[i : i + 1], env_ids=[i], episode_len=t_len
    )
    np.testing.assert_array_equal(one.rewards[0], full.rewards[i])
    np.testing.assert_allclose(one.targets[0], full.targets[i], rtol=1e-5, atol=1e-6)
  # Groups (with a padded last group) give the same outcomes as one batch.
  grouped = evaluate.evaluate(
    env, pol, jnp.float32(0.2), chunk_size=k, num_envs=n, seed=3, episode_len=t_len, group_size=4
  )
  np.testing.assert_array_equal(grouped.rewards, full.rewards)
  np.testing.assert_allclose(grouped.qpos, full.qpos, rtol=1e-5, atol=1e-6)
  assert grouped.num_envs == n and grouped.group_size == 4
  # A group larger than the number of envs is padded, not shrunk; outcomes unchanged.
  padded = evaluate.evaluate(
    env,
    pol,
    jnp.float32(0.2),
    chunk_size=k,
    reset_keys=keys[1:3],
    env_ids=[1, 2],
    episode_len=t_len,
    group_size=4,
  )
  np.testing.assert_array_equal(padded.rewards, full.rewards[1:3])
  assert padded.num_envs == 2
  # Outcomes actually vary across envs (the check above is not vacuous) and success = max stage 4.
  assert len(set(full.max_reward.tolist())) > 1
  np.testing.assert_array_equal(full.success, full.max_reward == 4)
  np.testing.assert_array_equal(full.episode_return, full.rewards.sum(1))


def test_cpu_groups_are_capped_with_unchanged_outcomes(monkeypatch):
  # On the CPU backend a group larger than constants.CPU_MAX_BATCH runs as groups of that size (the
  # XLA:CPU deadlock workaround); other backends keep the requested size.
  assert evaluate.group_size_for(250, 500, backend='cpu') == constants.CPU_MAX_BATCH
  assert evaluate.group_size_for(250, 500, backend='gpu') == 250
  assert evaluate.group_size_for(None, 6, backend='gpu') == 6
  with pytest.raises(ValueError, match='group_size'):
    evaluate.group_size_for(0, 6, backend='gpu')
  env, k, n, t_len = _ToyEnv(), 5, 6, 30
  pol = lambda p, o: _toy_policy({'k': k, 'w': p}, o)
  whole = evaluate.evaluate(env, pol, jnp.float32(0.2), chunk_size=k, num_envs=n, seed=3, episode_len=t_len)
  assert whole.group_size == n  # 6 <= CPU_MAX_BATCH: one group
  monkeypatch.setattr(constants, 'CPU_MAX_BATCH', 4)
  capped = evaluate.evaluate(
    env, pol, jnp.float32(0.2), chunk_size=k, num_envs=n, seed=3, episode_len=t_len, group_size=6
  )
  assert capped.group_size == (4 if jax.default_backend() == 'cpu' else 6)
  np.testing.assert_array_equal(capped.rewards, whole.rewards)
  np.testing.assert_allclose(capped.qpos, whole.qpos, rtol=1e-5, atol=1e-6)


def test_env_keys_do_not_depend_on_count():
  np.testing.assert_array_equal(
    np.asarray(evaluate.env_keys(5, 10))[3:7], np.asarray(evaluate.env_keys(5, 4, first_env=3))
  )
  assert not np.array_equal(np.asarray(evaluate.env_keys(5, 2)), np.asarray(evaluate.env_keys(6, 2)))


@pytest.mark.parametrize('temporal_agg', [True, False])
def test_replay_oracle_reproduces_open_loop_actions(temporal_agg):
  """Replayed demo actions come out unchanged through the ensemble (all chunks agree) and open loop."""
  env, k, n, t_len = _ToyEnv(), 7, 3, 25
  rng = np.random.default_rng(0)
  demos = rng.normal(size=(n, t_len, 14)).astype(np.float32)
  pol, params = evaluate.replay_policy(demos, k)
  res = evaluate.evaluate(
    env, pol, params, chunk_size=k, num_envs=n, episode_len=t_len, temporal_agg=temporal_agg
  )
  np.testing.assert_allclose(res.targets, demos, rtol=1e-5, atol=1e-5)
  if temporal_agg:  # every averaged prediction of a step is the same demo action: no spread
    assert res.ensemble_spread.shape == (n, t_len, 14)
    np.testing.assert_allclose(res.ensemble_spread, 0.0, atol=1e-5)
  else:
    assert res.ensemble_spread is None


def test_open_loop_queries_only_every_period():
  env, k, n, t_len = _ToyEnv(), 6, 2, 20
  calls = []

  def pol(params, obs):
    jax.debug.callback(lambda s: calls.append(int(s[0])), obs['step'])
    return _toy_policy(_toy_params(k), obs)

  evaluate.evaluate(
    env, pol, None, chunk_size=k, num_envs=n, episode_len=t_len, temporal_agg=False, query_period=4
  )
  assert calls == list(range(0, t_len, 4))


def test_verbose_progress_per_group(capsys):
  """Each group prints envs done, env-steps/s, episodes/s and the ETA of the groups left."""
  env, k = _ToyEnv(), 4
  pol = lambda p, o: _toy_policy({'k': k, 'w': p}, o)
  evaluate.evaluate(
    env, pol, jnp.float32(0.2), chunk_size=k, num_envs=5, episode_len=6, group_size=2, verbose=True
  )
  lines = [l for l in capsys.readouterr().out.splitlines() if l.strip().startswith('envs ')]
  assert [l.split()[1] for l in lines] == ['2/5', '4/5', '5/5']
  assert all('env-steps/s' in l and 'episodes/s' in l and 'ETA' in l for l in lines)
  assert lines[-1].rstrip().endswith('ETA 0 s)')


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


# ---------------------------------------------------------------------------------------------
# The MJX scenes: a replay oracle through the evaluation path, and batch independence.
ORACLE_ENVS, ORACLE_SEED, ORACLE_K = 2, 0, 20  # the session `demos` fixture (conftest): N_MJX_DEMOS, seed 0


@pytest.fixture(scope='module')
def oracle_run(demos):
  """Scripted demos (envs_mjx.collect via the session fixture) replayed through evaluate(), 400 steps.

  A handful of the collected episodes: the failed ones first (if the scripted policy failed any),
  then successes, so the replay has to reproduce both outcomes.
  """

  batch = demos('transfer_cube')
  order = np.concatenate(
    [np.flatnonzero(~batch['strict_success'])[:2], np.flatnonzero(batch['strict_success'])]
  )
  idx = np.sort(order[:ORACLE_ENVS])
  demo = {k: np.asarray(v)[idx] for k, v in batch.items()}
  # collect() draws the initial object poses from the first half of each episode key's split.
  keys = collect.episode_keys(ORACLE_SEED, 0, len(batch['action']))[idx]
  reset_keys = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
  env = registry.make('transfer_cube', 'joint')
  pol, params = evaluate.replay_policy(demo['action'], ORACLE_K)
  res = evaluate.evaluate(
    env,
    pol,
    params,
    chunk_size=ORACLE_K,
    reset_keys=reset_keys,
    episode_len=constants.EPISODE_LEN,
    temporal_agg=False,
    group_size=ORACLE_ENVS,
  )
  return demo, env, pol, params, reset_keys, res


@pytest.mark.integration
def test_oracle_replay_reaches_scripted_success_rate(oracle_run):
  demo, _, _, _, _, res = oracle_run
  assert res.episode_len == 400 and res.num_envs == ORACLE_ENVS
  # Same initial object poses as the collected demos, exactly the demo actions executed.
  np.testing.assert_array_equal(res.physics_qpos[:, 0], demo['physics_qpos'][:, 0])
  np.testing.assert_array_equal(res.targets, demo['action'])
  # The same trajectory up to float rounding: XLA's CPU kernels round evaluate's program differently
  # than collect's (1e-10 after one step), which contact amplifies later on, so
  # compare closely before the grasp and by outcome after it.
  np.testing.assert_allclose(res.physics_qpos[:, :120], demo['physics_qpos'][:, :120], atol=1e-4)
  # Per env and in aggregate: the oracle reaches the scripted outcomes (paper and strict metric).
  msg = (
    f"oracle {res.max_reward} / {res.strict_success} vs demos {demo['max_reward']} / {demo['strict_success']}"
  )
  np.testing.assert_array_equal(res.success, demo['success'], err_msg=msg)
  np.testing.assert_array_equal(res.strict_success, demo['strict_success'], err_msg=msg)
  assert res.success.mean() == demo['success'].mean() and res.success.any()


@pytest.mark.integration
def test_mjx_vmapped_equals_separate_evaluations(oracle_run):
  """Each env evaluated on its own (a group of copies of itself) gives what the batch gave it."""
  _, env, pol, params, reset_keys, res = oracle_run
  for i in range(ORACLE_ENVS):
    one = evaluate.evaluate(
      env,
      pol,
      params,
      chunk_size=ORACLE_K,
      reset_keys=reset_keys[i : i + 1],
      env_ids=[i],
      episode_len=400,
      temporal_agg=False,
      group_size=ORACLE_ENVS,
    )
    assert one.num_envs == 1
    np.testing.assert_array_equal(one.rewards[0], res.rewards[i])
    np.testing.assert_array_equal(one.physics_qpos[0], res.physics_qpos[i])
    assert one.success[0] == res.success[i] and one.strict_success[0] == res.strict_success[i]


# ---------------------------------------------------------------------------------------------
# The CLI end to end on a checkpoint written through the training engineer's public API.
@pytest.fixture(scope='module')
def tiny_workdir(tmp_path_factory, write_tiny_checkpoint):
  d = tmp_path_factory.mktemp('tiny_run')
  write_tiny_checkpoint(d)
  return str(d)


@pytest.fixture(scope='module')
def state_only_workdir(tmp_path_factory, write_tiny_checkpoint):
  d = tmp_path_factory.mktemp('tiny_state_only_run')
  write_tiny_checkpoint(d, camera_names=())
  return str(d)


@pytest.mark.slow
def test_cli_end_to_end(state_only_workdir, tmp_path):
  """The command on a state-only checkpoint: the rollout skips the renderer (camera policies roll out
  in tests/test_robot_policy.py and the integration tier); the videos are rendered from the recorded
  physics states all the same."""
  out = str(tmp_path / 'ev')
  res = cli.call(
    eval_cli,
    [
      '--workdir',
      state_only_workdir,
      '--num_envs',
      '3',
      '--group_size',
      '2',
      '--episode_len',
      '12',
      '--temporal_agg',
      '--seed',
      '1',
      '--out',
      out,
      '--num_videos',
      '1',
      '--quiet',
    ],
  )
  with open(os.path.join(out, 'results.json')) as f:
    saved = json.load(f)
  assert saved['task'] == 'transfer_cube' and saved['num_envs'] == 3 and saved['mode'] == 'temporal_agg'
  assert saved['checkpoint'] == {'which': 'best', 'step': 3, 'dataset_task': 'transfer_cube'}
  for key in ('success', 'strict_success'):
    s = saved[key]
    assert 0 <= s['ci95'][0] <= s['rate'] <= s['ci95'][1] <= 1 and s['trials'] == 3
  assert saved['reward_at_least']['0']['share'] == 1.0 and len(saved['per_env']['max_reward']) == 3
  assert saved['timing']['env_steps_per_s'] > 0
  vids = [v['path'] for v in saved['videos']]
  assert vids and all(os.path.getsize(p) > 0 and p.endswith('.mp4') for p in vids)

  frames = imageio.mimread(vids[0])
  assert len(frames) == 12 and frames[0].shape == (32, 64, 3)
  assert os.path.getsize(saved['joint_plot']) > 0 and saved['joint_plot'].endswith('.png')
  spread = saved['ensemble_spread']  # a trained (noisy) policy's successive chunks disagree a little
  assert len(spread['joint_names']) == len(spread['all']) == 14
  assert all(v >= 0 for v in spread['all']) and max(spread['all']) > 0
  assert res['out_dir'] == out


@pytest.mark.integration
def test_cli_ensemble_m_sweep(tiny_workdir, tmp_path):
  """A comma-separated --ensemble_m: one evaluation per m on the same starts, each equal to the
  single-m command, and the sweep table over them."""

  common = [
    '--workdir',
    tiny_workdir,
    '--num_envs',
    '3',
    '--group_size',
    '3',
    '--episode_len',
    '12',
    '--temporal_agg',
    '--seed',
    '2',
    '--num_videos',
    '0',
    '--quiet',
  ]
  out = str(tmp_path / 'sweep')
  res = cli.call(eval_cli, common + ['--ensemble_m', '0.01,2', '--out', out])
  assert res['out_dir'] == out and [r['ensemble_m'] for r in res['runs']] == [0.01, 2.0]
  with open(os.path.join(out, 'sweep.json')) as f:
    table = json.load(f)
  assert [r['label'] for r in table['rows']] == ['m0.01', 'm2']
  runs = []
  for label in ('m0.01', 'm2'):
    with open(os.path.join(out, label, 'results.json')) as f:
      runs.append(json.load(f))
  assert [r['ensemble_m'] for r in runs] == [0.01, 2.0]
  assert table['rows'][1]['success'] == runs[1]['success']
  assert os.path.exists(os.path.join(out, 'sweep.md')) and os.path.getsize(os.path.join(out, 'sweep.png')) > 0
  # m changes what is executed: the averaged predictions' spread differs (m = 2 is nearly the oldest alone)
  assert runs[0]['ensemble_spread']['all'] != runs[1]['ensemble_spread']['all']
  one = cli.call(eval_cli, common + ['--ensemble_m', '2', '--out', str(tmp_path / 'one')])
  assert one['per_env'] == runs[1]['per_env'] and one['ensemble_spread'] == runs[1]['ensemble_spread']
  # A bad period of an open-loop sweep is refused before anything runs (chunk size 5).
  with pytest.raises(ValueError, match='outside'):
    cli.call(eval_cli, ['--workdir', tiny_workdir, '--query_period', '2,6', '--out', str(tmp_path / 'bad')])
  assert not os.path.exists(tmp_path / 'bad')


def test_cli_bad_inputs(tiny_workdir, tmp_path):
  with pytest.raises(ValueError, match='does not exist'):
    cli.call(eval_cli, ['--workdir', str(tmp_path / 'missing')])
  with pytest.raises(ValueError, match='no checkpoints'):
    cli.call(eval_cli, ['--workdir', str(tmp_path)])
  with pytest.raises(ValueError, match='trained on a transfer_cube dataset'):
    cli.call(eval_cli, ['--workdir', tiny_workdir, '--task', 'insertion'])
  with pytest.raises(ValueError, match='unknown task'):
    cli.call(eval_cli, ['--workdir', tiny_workdir, '--task', 'stack_blocks'])
  with pytest.raises(ValueError, match='not trained on'):
    cli.call(eval_cli, ['--workdir', tiny_workdir, '--cameras', 'angle'])
  with pytest.raises(ValueError, match='unknown camera'):
    cli.call(eval_cli, ['--workdir', tiny_workdir, '--cameras', 'ceiling'])
  with pytest.raises(ValueError, match='step 5'):
    cli.call(eval_cli, ['--workdir', tiny_workdir, '--step', '5'])
  with pytest.raises(ValueError, match='num_envs'):
    cli.call(eval_cli, ['--workdir', tiny_workdir, '--num_envs', '0'])


def test_write_video_mp4_and_gif_fallback(tmp_path, monkeypatch):
  """mp4 through ffmpeg; without a working ffmpeg a GIF of the same frames instead."""

  frames = np.random.default_rng(0).integers(0, 256, (6, 16, 24, 3), dtype=np.uint8)
  mp4 = checkpoint_eval.write_video(str(tmp_path / 'a.mp4'), frames, fps=50.0)
  assert mp4.endswith('a.mp4') and len(imageio.mimread(mp4)) == 6

  def no_ffmpeg(*args, **kwargs):
    raise RuntimeError('ffmpeg not found')

  monkeypatch.setattr(imageio, 'get_writer', no_ffmpeg)
  gif = checkpoint_eval.write_video(str(tmp_path / 'b.mp4'), frames, fps=50.0)
  assert gif.endswith('b.gif') and not os.path.exists(tmp_path / 'b.mp4')
  back = np.asarray(imageio.mimread(gif))
  assert back.shape[:3] == (6, 16, 24)
