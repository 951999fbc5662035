"""Deployment policy (act_jax.policy.load / RobotPolicy): same actions as the vmapped evaluation
loop on the same observations, both modes; observation checks; the latency measurement.

The default tier drives a cheap two-camera chunk function through the same Policy container (the
loop's logic: observation plumbing, camera order, buffers); the integration tier repeats the
comparison with a tiny untrained ACT checkpoint (its ResNet compiles take minutes on a small CPU).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from act_jax import evaluate
from act_jax import policy as policy_lib
from tests import toy_env

EPISODE = 12
N_ENVS = 2
K = 5
H, W = 8, 12
CAMERAS = ('top', 'left_wrist')


def _toy_act(params, obs):
  """(B, K, 14) chunk that depends on qpos, each camera's image (in the given order) and the offset."""
  images = obs['images'].astype(jnp.float32) / 255.0  # (B, N_cam, H, W, 3)
  feats = jnp.mean(images * params['pix'], axis=(2, 3, 4))  # (B, N_cam)
  base = jnp.tanh(obs['qpos'] @ params['w'] + feats @ params['cam'])  # (B, 14)
  ramp = jnp.arange(K, dtype=jnp.float32)[None, :, None]
  return base[:, None, :] * (1.0 + 0.3 * ramp) + 0.1 * ramp * jnp.sin(obs['qpos'])[:, None, :]


def _toy_policy() -> policy_lib.Policy:
  rng = np.random.default_rng(0)
  params = {
    'w': jnp.asarray(rng.normal(size=(14, 14)) * 0.5, jnp.float32),
    'cam': jnp.asarray(rng.normal(size=(len(CAMERAS), 14)), jnp.float32),
    'pix': jnp.asarray(rng.normal(size=(H, W, 3)), jnp.float32),
  }
  return policy_lib.Policy(
    act=_toy_act,
    params=params,
    config=ml_collections.ConfigDict({'data': {'object_state': False}}),
    stats=policy_lib.identity_stats(),
    cameras=CAMERAS,
    image_size=(H, W),
    chunk_size=K,
    task='transfer_cube',
    step=0,
  )


@pytest.fixture(scope='module')
def toy():
  return _toy_policy()


@pytest.fixture(scope='module')
def tiny_workdir(tmp_path_factory, write_tiny_checkpoint):
  d = tmp_path_factory.mktemp('tiny_run')
  write_tiny_checkpoint(d)
  return str(d)


@pytest.fixture(scope='module')
def loaded(tiny_workdir):
  return policy_lib.load_policy(tiny_workdir)


@functools.partial(jax.jit, static_argnames=('cam', 'size'))
def _render(q, cam, size):
  return toy_env.toy_render(None, toy_env.ToyData(q), cam, *size)


def _replay_through_api(robot, res, env_index):
  """Feeds the evaluation's recorded observations of one env to the robot policy, step by step."""
  render = functools.partial(_render, size=tuple(robot.image_size))
  robot.reset()
  actions, queried = [], []
  for t in range(res.episode_len):
    images = {cam: np.asarray(render(res.physics_qpos[env_index, t], cam=cam)) for cam in robot.cameras}
    actions.append(robot.act({'qpos': res.qpos[env_index, t], 'images': images}))
    queried.append(robot.last_step_queried)
  return np.stack(actions), np.asarray(queried)


MODES = [dict(temporal_agg=True), dict(temporal_agg=True, m=0.5), dict(temporal_agg=False, query_period=3)]


def _check_equal_to_evaluation(pol, mode, atol):
  env = toy_env.ToyEnv()
  kw = dict(m=mode.get('m', 0.01), query_period=mode.get('query_period'))
  res = evaluate.evaluate(
    env,
    pol.act,
    pol.params,
    chunk_size=pol.chunk_size,
    num_envs=N_ENVS,
    seed=4,
    episode_len=EPISODE,
    cameras=pol.cameras,
    image_size=pol.image_size,
    temporal_agg=mode['temporal_agg'],
    render_fn=toy_env.toy_render,
    **kw,
  )
  robot = policy_lib.RobotPolicy(pol, temporal_agg=mode['temporal_agg'], **kw)
  period = 1 if mode['temporal_agg'] else mode['query_period']
  for i in range(N_ENVS):
    actions, queried = _replay_through_api(robot, res, i)
    # Batch 1 here vs the rollout's batch of N_ENVS inside one scan: float rounding only.
    np.testing.assert_allclose(actions, res.targets[i], rtol=0, atol=atol)
    np.testing.assert_array_equal(queried, np.arange(EPISODE) % period == 0)
  assert robot.t == EPISODE
  # The comparison can fail: the other mode's actions differ by far more than the tolerance.
  other = policy_lib.RobotPolicy(pol, temporal_agg=not mode['temporal_agg'])
  actions, _ = _replay_through_api(other, res, 0)
  assert np.abs(actions - res.targets[0]).max() > 50 * atol


@pytest.mark.parametrize('mode', MODES)
def test_actions_equal_the_evaluation_loop(toy, mode):
  _check_equal_to_evaluation(toy, mode, atol=1e-6)


@pytest.mark.integration
@pytest.mark.parametrize('mode', [MODES[0], MODES[2]])
def test_checkpoint_actions_equal_the_evaluation_loop(loaded, mode):
  """The same on a tiny untrained ACT checkpoint (its actions stay within ~0.01 of the start pose)."""
  _check_equal_to_evaluation(loaded, mode, atol=2e-6)


def test_gymnasium_observation_layout_and_open_loop(toy):
  robot = policy_lib.RobotPolicy(toy, temporal_agg=False)
  assert robot.cameras == CAMERAS and robot.image_size == (H, W) and robot.query_period == K
  rng = np.random.default_rng(0)
  imgs = {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in CAMERAS}
  qpos = rng.normal(size=14).astype(np.float32)
  a = robot.act({'qpos': qpos, 'images': {**imgs, 'angle': imgs['top'][:4]}})  # unused cameras: ignored
  robot.reset()
  b = robot.act({'agent_pos': qpos.astype(np.float64), 'pixels': dict(reversed(imgs.items()))})
  np.testing.assert_array_equal(a, b)
  assert a.shape == (14,) and a.dtype == np.float32 and robot.t == 1
  want = np.asarray(
    _toy_act(toy.params, {'qpos': qpos[None], 'images': np.stack([imgs[c] for c in CAMERAS])[None]})
  )
  np.testing.assert_allclose(np.asarray(robot.last_chunk), want[0], atol=1e-6)
  # Open loop: steps 1..4 execute the first chunk as predicted, whatever they observe.
  blank = {'qpos': qpos * 0, 'images': {c: v * 0 for c, v in imgs.items()}}
  later = [robot.act(blank) for _ in range(K - 1)]
  np.testing.assert_array_equal(np.stack([b] + later), np.asarray(robot.last_chunk))
  assert not robot.last_step_queried and robot.needs_query()
  robot.act(blank)
  assert robot.last_step_queried and not np.allclose(np.asarray(robot.last_chunk), want[0])


def test_observation_errors_say_what_is_wrong(toy):
  robot = policy_lib.RobotPolicy(toy)
  imgs = {c: np.zeros((H, W, 3), np.uint8) for c in CAMERAS}
  q = np.zeros(14, np.float32)
  for obs, match in [
    ({'images': imgs}, "needs 'qpos'"),
    ({'qpos': np.zeros((2, 14)), 'images': imgs}, r'shape \(2, 14\)'),
    ({'qpos': q}, "needs 'images'"),
    ({'qpos': q, 'images': {'top': imgs['top']}}, r"lacks camera\(s\) \['left_wrist'\].*\['top'\]"),
    (
      {'qpos': q, 'images': dict(imgs, top=np.zeros((48, 64, 3), np.uint8))},
      r"'top'.*\(48, 64, 3\).*\(8, 12, 3\)",
    ),
    ({'qpos': q, 'images': dict(imgs, left_wrist=imgs['top'].astype(np.float32))}, 'dtype float32.*uint8'),
    ({'qpos': q * np.nan, 'images': imgs}, 'non-finite'),
    ([q], 'must be a dict'),
  ]:
    with pytest.raises(ValueError, match=match):
      robot.act(obs)
  assert robot.t == 0  # nothing was executed
  with pytest.raises(ValueError, match='temporal_agg=False'):
    policy_lib.RobotPolicy(toy, query_period=2)
  with pytest.raises(ValueError, match='open-loop period'):
    policy_lib.RobotPolicy(toy, temporal_agg=False, query_period=K + 1)


def _check_latency(pol, temporal_agg):
  robot = policy_lib.RobotPolicy(pol, temporal_agg=temporal_agg)
  out = policy_lib.measure_latency(robot, num_calls=10)
  q, e = out['query'], out['ensemble_only']
  assert out['mode'] == ('temporal_agg' if temporal_agg else 'open_loop') and out['chunk_size'] == K
  # Open loop with period 5: calls 0 and 5 of the 10 query the model, the other 8 only read the buffer.
  assert q['calls'] == (10 if temporal_agg else 2) and e['calls'] == (10 if temporal_agg else 8)
  for s in (q, e):
    assert 0 < s['median_ms'] <= s['p90_ms']
  assert robot.t == 0


@pytest.mark.parametrize('temporal_agg', [True, False])
def test_measure_latency_runs(toy, temporal_agg):
  _check_latency(toy, temporal_agg)


_COMPILES = []
jax.monitoring.register_event_duration_secs_listener(
  lambda name, secs, **kw: (
    _COMPILES.append(name) if name == '/jax/core/compile/backend_compile_duration' else None
  )
)


def _compiles_per_call(robot, calls=3):
  """The programs each of CALLS act() calls of a fresh episode lowered (compiled or loaded)."""
  robot.reset()
  h, w = robot.image_size
  obs = {
    'qpos': np.zeros(14, np.float32),
    'images': {c: np.zeros((h, w, 3), np.uint8) for c in robot.cameras},
  }
  counts = []
  for _ in range(calls):
    before = len(_COMPILES)
    robot.act(obs)
    counts.append(len(_COMPILES) - before)
  return counts


def test_a_placed_policy_compiles_its_query_once(toy):
  """Parameters placed on the device, as load() gives them: the first act() compiles the query, the second
  and third reuse it (the fresh buffer is placed where the parameters are, like the query's output);
  open loop compiles its buffer-only step once at the first step between queries."""
  act = functools.partial(_toy_act)  # a chunk function of its own: no program of another test is reused
  placed = dataclasses.replace(toy, act=act, params=jax.device_put(toy.params, jax.devices()[0]))
  assert _compiles_per_call(policy_lib.RobotPolicy(placed)) == [1, 0, 0]
  assert _compiles_per_call(policy_lib.RobotPolicy(placed), 3) == [0, 0, 0]  # a second robot: all cached
  other = dataclasses.replace(placed, act=functools.partial(_toy_act))
  assert _compiles_per_call(policy_lib.RobotPolicy(other, temporal_agg=False), 3)[0::2] == [1, 0]


@pytest.mark.integration
def test_load_and_measure_latency_of_a_checkpoint(tiny_workdir):
  robot = policy_lib.load(tiny_workdir, temporal_agg=False, query_period=2)
  assert robot.cameras == ('top',) and robot.image_size == (32, 64) and robot.query_period == 2
  te = policy_lib.load(tiny_workdir)
  assert _compiles_per_call(te) == [1, 0, 0]  # the loaded policy's query compiles once
  _check_latency(robot.policy, True)
  _check_latency(robot.policy, False)
