"""Batched scripted demonstrations: EE rollout -> joint trajectory -> joint-space replay -> verification.

`collect_batch` is one jitted program over N envs (vmap over envs, `lax.scan` over time), following the
original's recording recipe: roll out the scripted policy in the end-effector scene, take the joint
trajectory with each gripper replaced by its commanded opening, replay it as joint-position actions in the
joint-space scene, and keep the replayed observations. A demo is verified when its replay passes the
strict check (tasks.strict_success); the paper's metric (stage 4 at any step) is reported beside it.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jp
import numpy as np

from envs_mjx import constants as c
from envs_mjx import demo_style as style_lib
from envs_mjx import registry
from envs_mjx import scripted
from envs_mjx import tasks


def _episode(task: str, rng: jax.Array, noise_scale: float, episode_len: int, demo_style: str) -> dict:
  """One full demo (EE rollout + joint replay) for one env in `demo_style`; vmapped by `collect_batch`."""
  env_ee, env_j = registry.make(task, "ee"), registry.make(task, "joint")  # built outside any trace
  pose_key, noise_key = jax.random.split(rng)
  object_poses = tasks.sample_object_poses(task, pose_key)
  left, right = scripted.waypoints(task, object_poses)
  if noise_scale > 0:
    kl, kr = jax.random.split(noise_key)
    left, right = scripted.add_noise(left, kl, noise_scale), scripted.add_noise(right, kr, noise_scale)
  plan = style_lib.make_plan(task, demo_style, (left, right), style_lib.style_key(rng))

  def ee_body(s, t):
    a = style_lib.action(task, demo_style, plan, t.astype(jp.float32))  # (16,)
    s2 = env_ee.step(s, a)
    return s2, (s.obs["qpos"], a[jp.array([7, 15])], env_ee.tool_positions(s.data), s2.reward)

  s0 = env_ee.reset_to(object_poses)
  _, (ee_qpos, grip_cmd, ee_tool, ee_reward) = jax.lax.scan(ee_body, s0, jp.arange(episode_len))
  # Joint actions: the EE rollout's joint positions observed at step t, grippers replaced by the opening
  # in force at step t. The original reads the EE scene's ctrl from observation t, which the command
  # of step t-1 set (at t = 0 the reset's closed grippers, 0), so arms and grippers lag alike.
  grip_in_force = jp.concatenate([jp.zeros((1, 2), grip_cmd.dtype), grip_cmd[:-1]], axis=0)  # (T, 2)
  actions = ee_qpos.at[:, 6].set(grip_in_force[:, 0]).at[:, 13].set(grip_in_force[:, 1])  # (T, 14)

  def joint_body(s, a):
    s2 = env_j.step(s, a)
    out = dict(
      qpos=s.obs["qpos"],
      qvel=s.obs["qvel"],
      physics_qpos=s.data.qpos,
      reward=s2.reward,
      strict=s2.info["strict"],
      tool=env_j.tool_positions(s.data),
    )
    return s2, out

  j0 = env_j.reset_to(object_poses)
  _, rec = jax.lax.scan(joint_body, j0, actions)
  return dict(
    action=actions,
    qpos=rec["qpos"],
    qvel=rec["qvel"],
    physics_qpos=rec["physics_qpos"],
    reward=rec["reward"],
    strict_flags=rec["strict"],
    init_object_poses=object_poses,
    success=jp.max(rec["reward"]) == 4,
    strict_success=tasks.strict_success(task, rec["strict"]),
    max_reward=jp.max(rec["reward"]),
    ee_success=jp.max(ee_reward) == 4,
    ee_tool=ee_tool,
    replay_tool=rec["tool"],
  )


def resolve_episode_len(task: str, episode_len: int | None) -> int:
  """`episode_len`, or the env config's when None; >= 1."""
  if episode_len is None:
    return int(registry.make(task).config.episode_len)
  if int(episode_len) < 1:
    raise ValueError(f"episode_len must be >= 1, got {episode_len}")
  return int(episode_len)


CPU_MAX_BATCH = c.CPU_MAX_BATCH  # the XLA:CPU deadlock workaround; see constants.CPU_MAX_BATCH


@functools.lru_cache(maxsize=None)
def _batched(task: str, noise_scale: float, episode_len: int, demo_style: str) -> Callable:
  registry.make(task, "ee"), registry.make(task, "joint")  # compile the models before tracing
  return jax.jit(jax.vmap(lambda k: _episode(task, k, noise_scale, episode_len, demo_style)))


def episode_keys(seed: int, start: int, count: int) -> jax.Array:
  """Per-episode keys: episode i of a run with `seed` always gets fold_in(PRNGKey(seed), i)."""
  base = jax.random.PRNGKey(seed)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jp.arange(start, start + count))


def collect_batch(
  task: str,
  keys: jax.Array,
  *,
  noise_scale: float = 0.0,
  episode_len: int | None = None,
  devices: int = 1,
  demo_style: str = "scripted",
  cpu_chunk: int = CPU_MAX_BATCH,
) -> dict[str, np.ndarray]:
  """Runs len(keys) demos at once; returns numpy arrays with a leading episode axis.

  `episode_len` defaults to the env config's (`registry.make(task).config.episode_len`, 400).
  `demo_style` (envs_mjx.demo_style): 'scripted' plays the scripted policy as it is, 'human' in each
  episode's random style (timing, pauses, path wobble, approach side, grasp height).

  With devices > 1 the batch is split evenly over the first `devices` local devices (data parallel:
  the keys are sharded along the episode axis and the jitted program follows that sharding).
  `cpu_chunk` is the largest batch one CPU call runs (`map_in_cpu_chunks`); only the deadlock check of
  `python -m experiments.bench collect --cpu_chunk=N` changes it.
  """
  c.check_task(task)
  style_lib.check_style(demo_style)
  episode_len = resolve_episode_len(task, episode_len)
  if devices > 1:
    avail = jax.local_devices()
    if devices > len(avail):
      raise ValueError(f"asked for {devices} devices but only {len(avail)} are visible")
    if keys.shape[0] % devices:
      raise ValueError(f"batch {keys.shape[0]} does not split evenly over {devices} devices")
    mesh = jax.sharding.Mesh(np.array(avail[:devices]), ("data",))
    keys = jax.device_put(keys, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data")))
  fn = _batched(task, float(noise_scale), int(episode_len), demo_style)
  if devices == 1:
    return map_in_cpu_chunks(fn, keys, chunk=cpu_chunk)
  return jax.tree_util.tree_map(np.asarray, fn(keys))


def map_in_cpu_chunks(fn: Callable, *args, chunk: int = CPU_MAX_BATCH) -> Any:
  """``fn(*args)`` for a jitted, env-vmapped ``fn`` (every arg batched on axis 0), as numpy arrays.

  On the CPU backend a batch of more than `chunk` (CPU_MAX_BATCH) envs runs as consecutive `chunk`-env
  calls of one compiled program (the last chunk padded by repeating the final env; see CPU_MAX_BATCH);
  elsewhere it is one call.
  """
  if chunk < 1:
    raise ValueError(f"chunk must be >= 1, got {chunk}")
  n = jax.tree_util.tree_leaves(args)[0].shape[0]
  if jax.default_backend() != "cpu" or n <= chunk:
    return jax.tree_util.tree_map(np.asarray, fn(*args))
  pad = (-n) % chunk
  padded = jax.tree_util.tree_map(
    lambda x: jp.concatenate([x, jp.repeat(x[-1:], pad, axis=0)]) if pad else x, args
  )
  chunks = [
    jax.tree_util.tree_map(np.asarray, fn(*jax.tree_util.tree_map(lambda x: x[i : i + chunk], padded)))
    for i in range(0, n + pad, chunk)
  ]
  return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *chunks)


def collect(
  task: str,
  rng_seed: int,
  num_envs: int,
  *,
  noise_scale: float = 0.0,
  episode_len: int | None = None,
  start: int = 0,
  demo_style: str = "scripted",
) -> dict[str, np.ndarray]:
  """`num_envs` demos with episode indices start..start+num_envs-1 of the run seeded `rng_seed`."""
  if num_envs <= 0:
    raise ValueError(f"num_envs must be positive, got {num_envs}")
  return collect_batch(
    task,
    episode_keys(rng_seed, start, num_envs),
    noise_scale=noise_scale,
    episode_len=episode_len,
    demo_style=demo_style,
  )


def split_episodes(
  batch: dict[str, np.ndarray], task: str, seed: int, start: int, keep: np.ndarray | None = None
) -> list[dict]:
  """Turns a batch into the per-episode dicts that `dataset.write_dataset` takes."""
  n = batch["action"].shape[0]
  eps = []
  for i in range(n):
    if keep is not None and not keep[i]:
      continue
    eps.append(
      {
        "qpos": batch["qpos"][i],
        "qvel": batch["qvel"][i],
        "physics_qpos": batch["physics_qpos"][i].astype(np.float32),
        "action": batch["action"][i],
        "reward": batch["reward"][i],
        "images": {},
        "metadata": {
          "task": task,
          "seed": seed,
          "episode_index": start + i,
          "init_object_poses": batch["init_object_poses"][i],
          "success": bool(batch["success"][i]),
          "strict_success": bool(batch["strict_success"][i]),
          "max_reward": int(batch["max_reward"][i]),
        },
      }
    )
  return eps
