"""gymnasium environments over the MJX ALOHA scenes, so external policies can be evaluated in them.

Importing this module registers, for both tasks,

    ActJax/TransferCube-v0, ActJax/Insertion-v0

  gymnasium.make('ActJax/TransferCube-v0', cameras=('top',), image_size=(480, 640))  -> AlohaGymEnv
  gymnasium.make_vec('ActJax/TransferCube-v0', num_envs=64, image_size=(240, 320))  -> AlohaVectorEnv

`AlohaVectorEnv` is a native `gymnasium.vector.VectorEnv`: the whole batch is one jitted, vmapped MJX
program per step (physics, reward stage, strict condition, next-step autoreset and the camera images
of `envs_mjx.render`), not N Python environments. `AlohaGymEnv` is the single-env `gymnasium.Env` on
the same program with a batch of one.

Observations follow gym-aloha's 'pixels_agent_pos' layout:
  {'pixels': {camera: uint8 (H, W, 3)}, 'agent_pos': float64 (14,)}
(agent_pos: per arm 6 joint positions + the normalised gripper, left arm first; with cameras=() only
'agent_pos'). Actions: the original's 14 joint targets (6 joints + normalised gripper 0 closed .. 1 open
per arm). Reward: the original's stage (0..4) after the step. Episodes last ``episode_len`` control
steps (the env config's 400 by default) and end truncated; with ``terminate_on_success`` they end
terminated at the first step of the top stage, as gym-aloha's do. ``info``:
  'is_success'      the top stage has been reached at some step of this episode (the paper's metric)
  'strict_success'  the task's strict check (envs_mjx.tasks.strict_success) over the episode so far;
                    the honest metric once the episode is over
  'max_reward'      the highest stage so far, 'strict' this step's strict condition, 'step' steps taken.
Seeds: ``reset(seed=s)`` starts env i from the object poses ``act_jax.evaluate.env_keys(s, N)[i]`` gives,
i.e. where ``python -m experiments.eval --seed=s`` starts its env i (the single env: env 0).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Sequence

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs_mjx import constants as c
from envs_mjx import registry
from envs_mjx import render as render_lib
from envs_mjx import tasks

ENV_IDS = {'transfer_cube': 'ActJax/TransferCube-v0', 'insertion': 'ActJax/Insertion-v0'}
DEFAULT_CAMERAS = ('top',)
DEFAULT_IMAGE_SIZE = (480, 640)  # the original's camera resolution
RENDER_FPS = int(round(1.0 / c.DT))  # 50 Hz control

RenderFn = Callable[
  [Any, Any, str, int, int], jax.Array
]  # (mjx model, data, camera, H, W) -> uint8 (H, W, 3)


def _render_physics(mx, data, camera: str, height: int, width: int, block_size: int) -> jax.Array:
  return render_lib.render_qpos(mx, data.qpos, camera, height, width, block_size=block_size)


def observation_space(cameras: Sequence[str], image_size: tuple[int, int]) -> spaces.Dict:
  """The single-env observation space (gym-aloha's 'pixels_agent_pos' layout)."""
  h, w = image_size
  obs = {'agent_pos': spaces.Box(-np.pi * 4, np.pi * 4, (c.STATE_DIM,), np.float64)}
  if cameras:
    obs['pixels'] = spaces.Dict({cam: spaces.Box(0, 255, (h, w, 3), np.uint8) for cam in cameras})
  return spaces.Dict(obs)


def action_space(env) -> spaces.Box:
  """Joint targets within the actuators' control ranges; grippers normalised to [0, 1]."""
  mj = getattr(env, 'mj_model', None)
  if mj is None:  # an env without a MuJoCo model (tests): +-pi joints
    arm_lo, arm_hi = np.full(6, -np.pi), np.full(6, np.pi)
    lo = np.concatenate([arm_lo, [0.0]] * 2)
    hi = np.concatenate([arm_hi, [1.0]] * 2)
  else:
    rng = np.asarray(mj.actuator_ctrlrange, np.float64)  # (16, 2): 6 joints + 2 fingers per arm
    lo = np.concatenate([rng[0:6, 0], [0.0], rng[8:14, 0], [0.0]])
    hi = np.concatenate([rng[0:6, 1], [1.0], rng[8:14, 1], [1.0]])
  return spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)


def _check_settings(env, cameras, image_size) -> tuple[tuple[str, ...], tuple[int, int]]:
  if isinstance(cameras, str):
    cameras = tuple(x for x in cameras.split(',') if x)
  cameras = tuple(cameras)
  if len(set(cameras)) != len(cameras):
    raise ValueError(f'cameras must not repeat, got {list(cameras)}.')
  if env.mjx_model is not None:
    have = render_lib.camera_names(env.mjx_model)
    bad = [cam for cam in cameras if cam not in have]
    if bad:
      raise ValueError(f'unknown camera(s) {bad}: the {env.task} scene has cameras {list(have)}.')
  if isinstance(image_size, str):
    image_size = c.parse_image_size(image_size)
  if len(tuple(image_size)) != 2 or min(int(x) for x in image_size) < 1:
    raise ValueError(f'image_size must be (height, width) of positive ints, got {image_size!r}.')
  return cameras, (int(image_size[0]), int(image_size[1]))


def _reset_key(base_key: jax.Array, episode: jax.Array) -> jax.Array:
  """Episode 0 of an env starts from its base key (= act_jax.evaluate.env_keys); later ones fold in."""
  return jnp.where(episode == 0, base_key, jax.random.fold_in(base_key, episode.astype(jnp.uint32)))


@functools.lru_cache(maxsize=32)
def _step_program(env, cameras: tuple[str, ...], image_size: tuple[int, int], render_fn: RenderFn | None):
  """Jitted ``step(state, strict_run, actions (B, 14), reset (B,), base_keys (B, 2), episodes (B,))
  -> (state, strict_run, out)``: envs with ``reset`` start a new episode, the others step; ``out`` holds
  the observation and what ``info`` reports. Cached, so every env instance of one setting shares it."""
  h, w = image_size

  def observe(state):
    obs = {'agent_pos': state.obs['qpos']}
    if cameras:
      b = state.step.shape[0]
      fn = render_fn or functools.partial(_render_physics, block_size=render_lib.block_size_for(b, h * w))
      obs['pixels'] = {
        cam: jax.vmap(lambda d, cam=cam: fn(env.mjx_model, d, cam, h, w))(state.data) for cam in cameras
      }
    return obs

  def step(state, strict_run, actions, reset, base_keys, episodes):
    stepped = jax.vmap(env.step)(state, actions)
    run = jnp.where(stepped.info['strict'], strict_run + 1, 0)

    def with_resets(_):  # only traced into the program's cond: skipped on steps where no env resets
      fresh = jax.vmap(env.reset)(jax.vmap(_reset_key)(base_keys, episodes))
      pick = lambda a, b: jnp.where(reset.reshape(reset.shape + (1,) * (a.ndim - 1)), a, b)
      return jax.tree.map(pick, fresh, stepped), jnp.where(reset, 0, run)

    new, run = jax.lax.cond(jnp.any(reset), with_resets, lambda _: (stepped, run), None)
    window = tasks.STRICT_WINDOW[env.task]
    steps = new.step
    out = {
      'obs': observe(new),
      'reward': new.reward,
      'max_reward': new.max_reward,
      'strict': new.info['strict'].astype(bool),
      # tasks.strict_success over the flags of this episode's steps: the last min(window, steps) hold
      'strict_success': (steps > 0) & (run >= jnp.minimum(window, steps)),
      'step': steps,
    }
    return new, run, out

  return jax.jit(step)


class _Batch:
  """Host side of B MJX envs: the device state, per-env episode counters and reset keys."""

  def __init__(self, env, num_envs, cameras, image_size, render_fn):
    self.env = env
    self.num_envs = int(num_envs)
    self.program = _step_program(env, cameras, image_size, render_fn)
    keys = jnp.zeros((self.num_envs, 2), jnp.uint32)
    shapes = jax.eval_shape(jax.vmap(env.reset), keys)
    self.state = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)  # replaced by the first reset
    self.strict_run = jnp.zeros(self.num_envs, jnp.int32)
    self.base_keys = keys
    self.episodes = np.zeros(self.num_envs, np.int32)

  def run(self, actions: np.ndarray, reset: np.ndarray) -> dict[str, Any]:
    self.state, self.strict_run, out = self.program(
      self.state, self.strict_run, jnp.asarray(actions), jnp.asarray(reset), self.base_keys, self.episodes
    )
    return jax.device_get(out)

  def reset_all(self, base_keys: jax.Array) -> dict[str, Any]:
    self.base_keys = jnp.asarray(base_keys)
    self.episodes = np.zeros(self.num_envs, np.int32)
    zeros = np.zeros((self.num_envs, c.STATE_DIM), np.float32)
    return self.run(zeros, np.ones(self.num_envs, bool))


def _seed_key(seed: int) -> jax.Array:
  if not 0 <= int(seed) < 2**32:
    raise ValueError(f'seed must be in [0, 2**32), got {seed}.')
  return jax.random.PRNGKey(int(seed))


def _check_actions(actions, shape) -> np.ndarray:
  a = np.asarray(actions, np.float32)
  if a.shape != shape:
    raise ValueError(
      f'actions of shape {a.shape}, expected {shape}: 14 joint targets (6 joints + normalised gripper '
      'per arm, left arm first) per env.'
    )
  if not np.all(np.isfinite(a)):
    raise ValueError('actions contain non-finite values.')
  return a


def _obs_out(obs: dict, i: int | slice) -> dict:
  """Observation of env i (or a batch slice) as fresh numpy arrays of the space's dtypes."""
  out = {'agent_pos': np.array(obs['agent_pos'][i], np.float64)}
  if 'pixels' in obs:
    out['pixels'] = {cam: np.array(img[i], np.uint8) for cam, img in obs['pixels'].items()}
  return out


class _Settings:
  """Constructor arguments shared by the single and the vector env."""

  def __init__(
    self, task, cameras, image_size, episode_len, terminate_on_success, render_mode, env, render_fn
  ):
    c.check_task(task)
    if render_mode not in (None, 'rgb_array'):
      raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
    self.env = registry.make(task, 'joint') if env is None else env
    self.cameras, self.image_size = _check_settings(self.env, cameras, image_size)
    if self.cameras and self.env.mjx_model is None and render_fn is None:
      raise ValueError('an env without an MJX model renders its cameras only through a render_fn.')
    if render_mode == 'rgb_array' and not self.cameras:
      raise ValueError("render_mode='rgb_array' shows the first camera: give at least one camera.")
    self.episode_len = int(self.env.config.episode_len if episode_len is None else episode_len)
    if self.episode_len < 1:
      raise ValueError(f'episode_len must be >= 1, got {episode_len}.')
    self.terminate_on_success = bool(terminate_on_success)
    self.render_fn = render_fn


def _infos(out: dict, i: int | slice) -> dict[str, Any]:
  """info of env i (python scalars) or of a batch slice (numpy arrays)."""
  info = {
    'is_success': out['max_reward'][i] >= tasks.MAX_STAGE,
    'strict_success': out['strict_success'][i],
    'max_reward': out['max_reward'][i],
    'strict': out['strict'][i],
    'step': out['step'][i],
  }
  if isinstance(i, slice):
    return {k: np.array(v, np.int64 if k in ('max_reward', 'step') else bool) for k, v in info.items()}
  return {k: int(v) if k in ('max_reward', 'step') else bool(v) for k, v in info.items()}


class AlohaVectorEnv(VectorEnv):
  """``num_envs`` MJX ALOHA envs of one task stepped as one jitted batch (see the module docstring).

  Autoreset follows gymnasium's default next-step mode: the step after an env's episode ends resets
  it (its action is ignored), returning the first observation with reward 0 and neither flag.
  ``env`` / ``render_fn``: another env with the registry's State contract and its image function
  ``(mjx_model, data, camera, H, W) -> uint8 (H, W, 3)`` (default: ``registry.make(task)`` and
  ``envs_mjx.render`` of the physics qpos).
  """

  metadata = {
    'render_modes': ['rgb_array'],
    'render_fps': RENDER_FPS,
    'autoreset_mode': AutoresetMode.NEXT_STEP,
  }

  def __init__(
    self,
    task: str = 'transfer_cube',
    num_envs: int = 1,
    *,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    image_size: tuple[int, int] | str = DEFAULT_IMAGE_SIZE,
    episode_len: int | None = None,
    terminate_on_success: bool = False,
    render_mode: str | None = None,
    env=None,
    render_fn: RenderFn | None = None,
  ):
    if int(num_envs) < 1:
      raise ValueError(f'num_envs must be >= 1, got {num_envs}.')
    s = _Settings(task, cameras, image_size, episode_len, terminate_on_success, render_mode, env, render_fn)
    self.task, self.cameras, self.image_size = task, s.cameras, s.image_size
    self.episode_len, self.terminate_on_success = s.episode_len, s.terminate_on_success
    self.render_mode = render_mode
    self.num_envs = int(num_envs)
    self.single_observation_space = observation_space(self.cameras, self.image_size)
    self.single_action_space = action_space(s.env)
    self.observation_space = batch_space(self.single_observation_space, self.num_envs)
    self.action_space = batch_space(self.single_action_space, self.num_envs)
    self._batch = _Batch(s.env, self.num_envs, self.cameras, self.image_size, s.render_fn)
    self._autoreset = np.zeros(self.num_envs, bool)
    self._last_obs: dict | None = None

  def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
    """Resets every env. seed: an int s (env i starts as ``act_jax.evaluate.env_keys(s, N)[i]``), one seed
    per env (env i as a single env reset with seed[i]), or None (drawn from ``np_random``)."""
    if options:
      raise ValueError(f'reset options are not supported, got {sorted(options)}.')
    if seed is None:
      base = jax.random.PRNGKey(int(self.np_random.integers(2**31)))
      keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(self.num_envs, dtype=jnp.uint32))
    elif isinstance(seed, (int, np.integer)):
      self._np_random, self._np_random_seed = seeding.np_random(int(seed))
      base = _seed_key(seed)
      keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(self.num_envs, dtype=jnp.uint32))
    else:
      seeds = [int(x) for x in seed]
      if len(seeds) != self.num_envs:
        raise ValueError(f'{len(seeds)} seeds for {self.num_envs} envs: give one per env or one int.')
      self._np_random, self._np_random_seed = seeding.np_random(seeds[0])
      keys = jnp.stack([jax.random.fold_in(_seed_key(x), 0) for x in seeds])
    out = self._batch.reset_all(keys)
    self._autoreset[:] = False
    self._last_obs = out['obs']
    return _obs_out(out['obs'], slice(None)), self._vector_info(out)

  def step(self, actions):
    if self._last_obs is None:
      raise ValueError('call reset() before step().')
    a = _check_actions(actions, (self.num_envs, c.STATE_DIM))
    restart = self._autoreset.copy()
    self._batch.episodes = self._batch.episodes + restart.astype(np.int32)
    out = self._batch.run(a, restart)
    reward = np.where(restart, 0.0, out['reward'].astype(np.float64))
    success = out['max_reward'] >= tasks.MAX_STAGE
    terminated = ~restart & self.terminate_on_success & success
    truncated = ~restart & ~terminated & (out['step'] >= self.episode_len)
    self._autoreset = terminated | truncated
    self._last_obs = out['obs']
    return _obs_out(out['obs'], slice(None)), reward, terminated, truncated, self._vector_info(out)

  def _vector_info(self, out: dict) -> dict[str, Any]:
    info = _infos(out, slice(None))
    for k in list(info):
      info[f'_{k}'] = np.ones(self.num_envs, bool)
    return info

  def render(self) -> tuple[np.ndarray, ...] | None:
    """The first camera's latest image of every env (render_mode='rgb_array')."""
    if self.render_mode != 'rgb_array' or self._last_obs is None:
      return None
    img = self._last_obs['pixels'][self.cameras[0]]
    return tuple(np.array(img[i]) for i in range(self.num_envs))


class AlohaGymEnv(gymnasium.Env):
  """One MJX ALOHA env as a ``gymnasium.Env`` (the vector env's program with a batch of one); arguments
  as :class:`AlohaVectorEnv`. After an episode ends, call ``reset()``."""

  metadata = {'render_modes': ['rgb_array'], 'render_fps': RENDER_FPS}

  def __init__(
    self,
    task: str = 'transfer_cube',
    *,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    image_size: tuple[int, int] | str = DEFAULT_IMAGE_SIZE,
    episode_len: int | None = None,
    terminate_on_success: bool = False,
    render_mode: str | None = None,
    env=None,
    render_fn: RenderFn | None = None,
  ):
    s = _Settings(task, cameras, image_size, episode_len, terminate_on_success, render_mode, env, render_fn)
    self.task, self.cameras, self.image_size = task, s.cameras, s.image_size
    self.episode_len, self.terminate_on_success = s.episode_len, s.terminate_on_success
    self.render_mode = render_mode
    self.observation_space = observation_space(self.cameras, self.image_size)
    self.action_space = action_space(s.env)
    self._batch = _Batch(s.env, 1, self.cameras, self.image_size, s.render_fn)
    self._last_obs: dict | None = None

  def reset(self, *, seed: int | None = None, options: dict | None = None):
    """seed s: the start of ``act_jax.evaluate.env_keys(s, 1)[0]``; None: drawn from ``np_random``."""
    super().reset(seed=seed)
    if options:
      raise ValueError(f'reset options are not supported, got {sorted(options)}.')
    base = _seed_key(seed) if seed is not None else jax.random.PRNGKey(int(self.np_random.integers(2**31)))
    out = self._batch.reset_all(jax.random.fold_in(base, 0)[None])
    self._last_obs = out['obs']
    return _obs_out(out['obs'], 0), _infos(out, 0)

  def step(self, action):
    if self._last_obs is None:
      raise ValueError('call reset() before step().')
    a = _check_actions(action, (c.STATE_DIM,))
    out = self._batch.run(a[None], np.zeros(1, bool))
    success = bool(out['max_reward'][0] >= tasks.MAX_STAGE)
    terminated = self.terminate_on_success and success
    truncated = not terminated and bool(out['step'][0] >= self.episode_len)
    self._last_obs = out['obs']
    return _obs_out(out['obs'], 0), float(out['reward'][0]), terminated, truncated, _infos(out, 0)

  def render(self) -> np.ndarray | None:
    """The first camera's latest image (render_mode='rgb_array')."""
    if self.render_mode != 'rgb_array' or self._last_obs is None:
      return None
    return np.array(self._last_obs['pixels'][self.cameras[0]][0])


def register() -> None:
  """Registers ActJax/TransferCube-v0 and ActJax/Insertion-v0 (idempotent; done on import)."""
  for task, env_id in ENV_IDS.items():
    if env_id not in gymnasium.registry:
      gymnasium.register(
        id=env_id,
        entry_point='envs_mjx.gym:AlohaGymEnv',
        vector_entry_point='envs_mjx.gym:AlohaVectorEnv',
        kwargs={'task': task},
      )


register()
