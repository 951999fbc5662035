"""Training data for ACT: episode split, normalisation, and in-graph sampling.

The original (tonyzhaozh/act utils.py) draws one uniformly random start step t per
episode and returns qpos and images at t together with the actions t..end, zero padded
to the episode length, and an `is_pad` mask; the policy keeps the first chunk_size
steps. Here the episodes are stacked into device arrays `(E, T, ...)` with their
lengths, and `sample_batch` is a pure, jittable function of an rng and the step
number, so sampling, rendering and the update fuse into one jitted train step.

Deviations from the original (also in docs/notes/train.md):
- normalisation statistics come from the TRAINING episodes only (the original uses all
  episodes, validation included);
- episodes are visited in per-epoch random permutations that run on across batch
  boundaries (the original's shuffled DataLoader ends an epoch with a short batch when
  the episode count is not a multiple of the batch size; ours wraps into the next epoch).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Callable, Mapping, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from act_jax import atomic_io
from act_jax.datasets import episodes as episodes_lib
from envs_mjx import constants

STATE_DIM = constants.STATE_DIM  # the 14-dim ALOHA qpos/action
# physics qpos[:16]: both arms' 6 joints + 2 fingers; each object's free joint follows (7 each)
ARM_DOFS, FREE_JOINT_QPOS = constants.OBJECT_QPOS_ADR, constants.FREE_JOINT_QPOS
MIN_STD = 0.01
MAX_STD = 10.0  # the original clips std to [0.01, 10]

# --------------------------------------------------------------------------- split


def split_episodes(
  num_episodes: int, seed: int = 0, train_ratio: float = 0.8
) -> tuple[np.ndarray, np.ndarray]:
  """Deterministic seeded split by episode: first int(ratio*E) of a permutation train."""
  if num_episodes < 2:
    raise ValueError(
      f'need at least 2 episodes to split into train and validation, got {num_episodes}; '
      'collect more episodes (e.g. 50 as in the paper).'
    )
  if not 0.0 < train_ratio < 1.0:
    raise ValueError(f'train_ratio must lie in (0, 1), got {train_ratio}.')
  perm = np.random.default_rng(seed).permutation(num_episodes)
  n_train = int(train_ratio * num_episodes)
  n_train = min(max(n_train, 1), num_episodes - 1)  # both splits non-empty
  return np.sort(perm[:n_train]), np.sort(perm[n_train:])


# --------------------------------------------------------------------------- stats


@dataclasses.dataclass(frozen=True)
class NormStats:
  """Per-dimension mean/std of qpos and actions (std clipped to [0.01, 10])."""

  qpos_mean: np.ndarray  # (14,)
  qpos_std: np.ndarray  # (14,)
  action_mean: np.ndarray  # (14,)
  action_std: np.ndarray  # (14,)

  def to_dict(self) -> dict[str, list[float]]:
    return {k: np.asarray(v, np.float64).tolist() for k, v in dataclasses.asdict(self).items()}

  @classmethod
  def from_dict(cls, d: Mapping[str, Sequence[float]]) -> 'NormStats':
    missing = {'qpos_mean', 'qpos_std', 'action_mean', 'action_std'} - set(d)
    if missing:
      raise ValueError(
        f'normalisation stats lack {sorted(missing)}; the stats file is not one '
        'written by act_jax.data.NormStats.save.'
      )
    return cls(
      **{k: np.asarray(d[k], np.float32) for k in ('qpos_mean', 'qpos_std', 'action_mean', 'action_std')}
    )

  def save(self, path: str) -> None:
    atomic_io.write_json_atomic(path, self.to_dict())

  @classmethod
  def load(cls, path: str) -> 'NormStats':
    with open(path) as f:
      return cls.from_dict(json.load(f))

  def normalize_qpos(self, q):
    return (q - self.qpos_mean) / self.qpos_std

  def normalize_action(self, a):
    return (a - self.action_mean) / self.action_std

  def unnormalize_action(self, a):
    return a * self.action_std + self.action_mean


def compute_norm_stats(episodes: Sequence[Mapping[str, Any]], min_std: float = MIN_STD) -> NormStats:
  """Mean and (unbiased, like torch.std) std over every step of the given episodes."""
  if not episodes:
    raise ValueError('cannot compute normalisation stats from zero episodes.')
  qpos = np.concatenate([np.asarray(e['qpos'], np.float64) for e in episodes], 0)
  act = np.concatenate([np.asarray(e['action'], np.float64) for e in episodes], 0)

  def _std(x):
    s = x.std(0, ddof=1) if len(x) > 1 else np.zeros(x.shape[1])
    return np.clip(s, min_std, MAX_STD)

  return NormStats(
    qpos_mean=qpos.mean(0).astype(np.float32),
    qpos_std=_std(qpos).astype(np.float32),
    action_mean=act.mean(0).astype(np.float32),
    action_std=_std(act).astype(np.float32),
  )


# --------------------------------------------------------------------------- object state


def object_state(physics_qpos: Any) -> Any:
  """(..., nq) physics qpos -> (..., 3 n_obj): every object's free-joint position (x, y, z).

  The objects are whatever follows the 16 arm dofs, 7 numbers each (xyz + quaternion), so the count
  comes from nq (23: the cube; 30: peg and socket). Works on numpy and jax arrays.
  """
  nq = physics_qpos.shape[-1]
  if nq <= ARM_DOFS or (nq - ARM_DOFS) % FREE_JOINT_QPOS:
    raise ValueError(
      f'physics qpos of size {nq} is not {ARM_DOFS} arm dofs + {FREE_JOINT_QPOS} per free object.'
    )
  n_obj = (nq - ARM_DOFS) // FREE_JOINT_QPOS
  obj = physics_qpos[..., ARM_DOFS:].reshape(physics_qpos.shape[:-1] + (n_obj, FREE_JOINT_QPOS))
  return obj[..., :3].reshape(physics_qpos.shape[:-1] + (3 * n_obj,))


def with_object_state(episodes: Sequence[Mapping[str, Any]]) -> list[dict]:
  """Episodes whose 'qpos' observation is [joint qpos (14), object xyz (3 per object)] (copies).

  The privileged-state diagnostic (``config.data.object_state``): a policy told exactly where the
  objects are, to measure how much of the camera policy's failure is localisation.
  """
  out = []
  for i, ep in enumerate(episodes):
    if 'physics_qpos' not in ep:
      raise ValueError(
        f'episode {i} has no physics_qpos, so config.data.object_state cannot read the '
        'object positions; re-collect the dataset with envs_mjx.collect.'
      )
    q = np.asarray(ep['qpos'], np.float32)
    obj = object_state(np.asarray(ep['physics_qpos'], np.float32))
    out.append(dict(ep, qpos=np.concatenate([q, obj], axis=-1)))
  return out


# --------------------------------------------------------------------------- arrays


@flax.struct.dataclass
class EpisodeData:
  """Episodes stacked on device. Steps beyond an episode's length are zero-filled.

  qpos and action are already normalised; `action_pad` is the normalised value of a zero
  action (the original pads raw zeros and normalises afterwards).
  """

  qpos: jax.Array  # (E, T, 14) float32, normalised (+3 per object with object_state)
  action: jax.Array  # (E, T, 14) float32, normalised
  lengths: jax.Array  # (E,) int32
  action_pad: jax.Array  # (14,) float32 = (0 - mean) / std
  physics_qpos: jax.Array | None = None  # (E, T, nq) float32, for in-graph rendering
  images: jax.Array | None = None  # (E, T, N_cam, H, W, 3) uint8, when the dataset stores them

  @property
  def num_episodes(self) -> int:
    return self.qpos.shape[0]


def _episode_label(i: int, ep: Mapping[str, Any]) -> str:
  meta = ep.get('metadata') or {}
  where = f'file {meta["file"]}' if meta.get('file') else None
  if where is None and 'episode_index' in meta:
    where = f'episode_index {int(meta["episode_index"])}'
  return f'episode {i}' + (f' ({where})' if where else '')


def validate_episodes(
  episodes: Sequence[Mapping[str, Any]],
  cameras: Sequence[str],
  image_size: tuple[int, int] | None,
  need_images: bool,
) -> str:
  """Checks dims and cameras; returns 'images' or 'render' (how images are obtained)."""
  if not episodes:
    raise ValueError(
      'the dataset holds no episodes; collect some with envs_mjx.collect and '
      'write them with envs_mjx.dataset.write_dataset.'
    )
  for i, ep in enumerate(episodes):
    for key in ('qpos', 'action'):
      if key not in ep:
        raise ValueError(f'episode {i} has no {key!r} array; the dataset is not an ACT dataset.')
      a = np.asarray(ep[key])
      if a.ndim != 2 or a.shape[1] != STATE_DIM:
        raise ValueError(
          f'episode {i}: {key!r} has shape {a.shape}, expected (T, {STATE_DIM}); '
          'this dataset does not match the 14-dim ALOHA state/action of the config.'
        )
    t = len(ep['qpos'])
    if len(ep['action']) != t or t == 0:
      raise ValueError(
        f'episode {i}: qpos has {t} steps but action has {len(ep["action"])}; '
        'every episode needs equally long, non-empty qpos and action arrays.'
      )
  # The readers check this too (naming their files); here for episodes given in memory.
  episodes_lib.check_finite(
    episodes,
    [_episode_label(i, ep) for i, ep in enumerate(episodes)],
    'fix or drop that episode before training',
  )
  if not need_images or not cameras:
    return 'none'
  stored = [set((ep.get('images') or {}).keys()) for ep in episodes]
  if all(set(cameras) <= s for s in stored):
    h, w = image_size
    for i, ep in enumerate(episodes):
      for cam in cameras:
        im = np.asarray(ep['images'][cam])
        if im.shape != (len(ep['qpos']), h, w, 3) or im.dtype != np.uint8:
          raise ValueError(
            f'episode {i} camera {cam!r}: stored images have shape {im.shape} {im.dtype}, the config '
            f'asks for ({len(ep["qpos"])}, {h}, {w}, 3) uint8; set --config.data.image_height/'
            'image_width to the stored size or re-write the dataset without images (state only) '
            'so that they are rendered at the configured size.'
          )
    return 'images'
  if any(s for s in stored):
    have = sorted(set.intersection(*stored)) if stored else []
    raise ValueError(
      f'the config asks for cameras {list(cameras)} but the dataset stores images of '
      f'{have} only; set --config.model.camera_names to stored cameras or use a '
      'state-only dataset (images are then rendered from physics_qpos).'
    )
  for i, ep in enumerate(episodes):
    if 'physics_qpos' not in ep:
      raise ValueError(
        f'episode {i} has neither stored images nor physics_qpos; cannot render the '
        'camera images. Re-collect with envs_mjx.collect.'
      )
  return 'render'


def stack_episodes(
  episodes: Sequence[Mapping[str, Any]],
  stats: NormStats,
  *,
  image_source: str = 'none',
  cameras: Sequence[str] = (),
) -> EpisodeData:
  """Pads the episodes to the longest one and stacks them as numpy (host) arrays."""
  lengths = np.array([len(e['qpos']) for e in episodes], np.int32)
  e_n, t_max = len(episodes), int(lengths.max())
  qpos = np.zeros(
    (e_n, t_max, np.asarray(episodes[0]['qpos']).shape[1]), np.float32
  )  # 14, +3/object with object_state
  action = np.zeros((e_n, t_max, STATE_DIM), np.float32)
  for i, ep in enumerate(episodes):
    qpos[i, : lengths[i]] = stats.normalize_qpos(np.asarray(ep['qpos'], np.float32))
    action[i, : lengths[i]] = stats.normalize_action(np.asarray(ep['action'], np.float32))
  physics_qpos = images = None
  if image_source == 'render':
    nq = np.asarray(episodes[0]['physics_qpos']).shape[1]
    physics_qpos = np.zeros((e_n, t_max, nq), np.float32)
    for i, ep in enumerate(episodes):
      physics_qpos[i, : lengths[i]] = np.asarray(ep['physics_qpos'], np.float32)
  elif image_source == 'images':
    h, w = np.asarray(episodes[0]['images'][cameras[0]]).shape[1:3]
    images = np.zeros((e_n, t_max, len(cameras), h, w, 3), np.uint8)
    for i, ep in enumerate(episodes):
      for c, cam in enumerate(cameras):
        images[i, : lengths[i], c] = np.asarray(ep['images'][cam])
  pad = stats.normalize_action(np.zeros(STATE_DIM, np.float32)).astype(np.float32)
  return EpisodeData(
    qpos=qpos, action=action, lengths=lengths, action_pad=pad, physics_qpos=physics_qpos, images=images
  )


def put_replicated(data: EpisodeData, sharding: jax.sharding.Sharding | None = None) -> EpisodeData:
  """Places the (numpy) episode arrays on device(s), replicated (works multi-host too)."""
  if sharding is None:
    return jax.tree.map(jnp.asarray, data)

  def put(x):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

  return jax.tree.map(put, data)


# --------------------------------------------------------------------------- sampling


def sample_episode_ids(
  rng: jax.Array,
  step: jax.Array,
  batch_size: int,
  num_episodes: int,
  mode: str = 'epoch',
  count: jax.Array | int | None = None,
) -> jax.Array:
  """Episode index per batch slot.

  'epoch': sample slot i of step s is element (s*B+i) of an endless sequence of
  independent random permutations of the episodes, i.e. every episode once per epoch
  as with the original's shuffled DataLoader. 'uniform': iid uniform episodes.

  ``count`` (an int or a traced int32 scalar, <= num_episodes): draw from the first ``count``
  episodes only (``config.data.train_episodes``). The arrays keep their shapes, so models with
  different counts share one program: an epoch's permutation is the argsort of the same
  num_episodes uniforms with those of episodes >= count set to +inf, which orders the first count
  episodes first. ``count=None`` is the whole set (the same draws as ``count=num_episodes``).
  """
  n = num_episodes if count is None else count
  if mode == 'uniform':
    return jax.random.randint(jax.random.fold_in(rng, step), (batch_size,), 0, n)
  if mode != 'epoch':
    raise ValueError(f"episode_sampling must be 'epoch' or 'uniform', got {mode!r}.")
  g = jnp.asarray(step, jnp.int32) * batch_size + jnp.arange(batch_size, dtype=jnp.int32)
  epoch, pos = g // n, g % n

  def one(ep, p):  # permutation of epoch `ep` as the argsort of iid uniforms (one sort)
    u = jax.random.uniform(jax.random.fold_in(rng, ep), (num_episodes,))
    if count is not None:  # episodes past the subset sort last
      u = jnp.where(jnp.arange(num_episodes) < count, u, jnp.inf)
    return jnp.argsort(u)[p].astype(jnp.int32)

  return jax.vmap(one)(epoch, pos)


def sample_batch(
  data: EpisodeData,
  rng: jax.Array,
  step: jax.Array | int,
  batch_size: int,
  chunk_size: int,
  *,
  episode_sampling: str = 'epoch',
  action_offset: int = 0,
  num_sampled: jax.Array | int | None = None,
) -> dict[str, jax.Array]:
  """One training batch, a pure function of (data, rng, step).

  ``num_sampled``: draw from the first that many episodes only (:func:`sample_episode_ids`'s count).

  Returns 'qpos' (B,14), 'actions' (B,K,14), 'is_pad' (B,K) bool, 'episode' (B,),
  'timestep' (B,), plus 'images' (B,N,H,W,3) uint8 or 'physics_qpos' (B,nq) for rendering.
  action_offset=0 is the original's sim behaviour (actions from t); 1 is its real-robot
  hack (actions from max(0, t-1)).
  """
  step = jnp.asarray(step, jnp.int32)
  ep_rng, t_rng = jax.random.split(rng)
  ep = sample_episode_ids(ep_rng, step, batch_size, data.num_episodes, episode_sampling, num_sampled)  # (B,)
  length = data.lengths[ep]  # (B,)
  t = jax.random.randint(jax.random.fold_in(t_rng, step), (batch_size,), 0, length)  # (B,)
  start = jnp.maximum(t - action_offset, 0)  # (B,)
  k = start[:, None] + jnp.arange(chunk_size)[None, :]  # (B, K)
  valid = k < length[:, None]  # (B, K)
  t_max = data.action.shape[1]
  acts = data.action[ep[:, None], jnp.minimum(k, t_max - 1)]  # (B, K, 14)
  acts = jnp.where(valid[..., None], acts, data.action_pad)
  batch = {'qpos': data.qpos[ep, t], 'actions': acts, 'is_pad': ~valid, 'episode': ep, 'timestep': t}
  if data.images is not None:
    batch['images'] = data.images[ep, t]  # (B, N, H, W, 3) uint8
  elif data.physics_qpos is not None:
    batch['physics_qpos'] = data.physics_qpos[ep, t]  # (B, nq)
  return batch


# --------------------------------------------------------------------------- images


def make_render_fn(
  mx: Any,
  cameras: Sequence[str],
  height: int,
  width: int,
  rays_per_step: int | None = None,
) -> Callable[[jax.Array], jax.Array]:
  """(B, nq) physics qpos -> (B, N_cam, H, W, 3) uint8 via envs_mjx.render.render_qpos.

  rays_per_step: rays the renderer casts per step over the whole batch (None: the backend's default
  of `envs_mjx.render.block_size_for`; 0: fixed blocks of MIN_BLOCK_SIZE rays per image, the
  renderer's own default). The renderer is the default culled one (`envs_mjx.render.render`).
  """
  from envs_mjx import render as render_lib  # noqa: PLC0415  (heavy: mujoco.mjx, about 1.3 s; cameras only)

  cameras = tuple(cameras)
  multi = getattr(render_lib, 'render_qpos_cameras', None)  # one kinematics pass for all cameras

  def one(q, block_size):  # (nq,) -> (N_cam, H, W, 3)
    if multi is not None and len(cameras) > 1:
      return multi(mx, q, cameras, height, width, block_size=block_size)
    return jnp.stack(
      [render_lib.render_qpos(mx, q, c, height, width, block_size=block_size) for c in cameras]
    )

  def render_batch(qpos: jax.Array) -> jax.Array:  # (B, nq) -> (B, N_cam, H, W, 3)
    # rays per renderer step spread over the whole batch (a batch of 8 at 480x640: one block)
    if rays_per_step == 0:
      bs = render_lib.MIN_BLOCK_SIZE
    else:
      bs = render_lib.block_size_for(qpos.shape[0] * len(cameras), height * width, rays_per_step)
    return jax.vmap(lambda q: one(q, bs))(qpos)

  return render_batch


AUGMENTATIONS = ('none', 'crop_resize', 'brightness')


def augment_images(
  images: jax.Array, rng: jax.Array, name: str = 'none', crop_ratio: float = 0.95, brightness: float = 0.2
) -> jax.Array:
  """In-graph augmentation of float images (B, N, H, W, 3) in [0, 1]; 'none' is identity.

  'crop_resize': random crop of crop_ratio of each side, resized back (per image).
  'brightness': multiply by a random factor in [1-b, 1+b] (per image), clipped to [0, 1].
  """
  if name == 'none':
    return images
  b, n, h, w, c = images.shape
  if name == 'crop_resize':
    ch, cw = max(1, int(round(h * crop_ratio))), max(1, int(round(w * crop_ratio)))
    flat = images.reshape(b * n, h, w, c)
    ky, kx = jax.random.split(rng)
    y0 = jax.random.randint(ky, (b * n,), 0, h - ch + 1)
    x0 = jax.random.randint(kx, (b * n,), 0, w - cw + 1)

    def one(img, y, x):
      crop = jax.lax.dynamic_slice(img, (y, x, 0), (ch, cw, c))
      return jax.image.resize(crop, (h, w, c), 'bilinear')

    return jax.vmap(one)(flat, y0, x0).reshape(b, n, h, w, c)
  if name == 'brightness':
    f = jax.random.uniform(rng, (b, n, 1, 1, 1), minval=1 - brightness, maxval=1 + brightness)
    return jnp.clip(images * f, 0.0, 1.0)
  raise ValueError(f'unknown augmentation {name!r}; choose one of {AUGMENTATIONS}.')


# --------------------------------------------------------------------------- loading


@dataclasses.dataclass
class LoadedData:
  """Host-side result of `load_training_data`."""

  train: EpisodeData
  val: EpisodeData
  stats: NormStats
  train_ids: np.ndarray
  val_ids: np.ndarray
  task: str
  image_source: str  # 'images' | 'render' | 'none'
  nq: int | None
  # config.data.num_train_episodes: training samples come from train[:num_sampled] only (None: all)
  num_sampled: int | None = None

  @property
  def sampled_ids(self) -> np.ndarray:
    """Dataset indices of the training episodes that are sampled."""
    return self.train_ids if self.num_sampled is None else self.train_ids[: self.num_sampled]


def load_training_data(
  path: str,
  *,
  cameras: Sequence[str],
  image_size: tuple[int, int],
  chunk_size: int,
  seed: int = 0,
  train_ratio: float = 0.8,
  need_images: bool = True,
  dataset: Any = None,
  object_state: bool = False,
  num_train_episodes: int = 0,
) -> LoadedData:
  """Reads the dataset at `path`, checks it against the config, splits, normalises, stacks.

  object_state=True appends each object's position to the qpos observation (:func:`with_object_state`).
  num_train_episodes=n > 0 (``config.data.num_train_episodes``) trains on the first n episodes of the
  training split only: the normalisation stats come from those n, and sampling draws from them
  (``num_sampled``), while the stacked arrays keep every training episode, so that runs with other n
  keep the same array shapes (and can be trained side by side, act_jax.multi_model). The validation
  split does not change.
  """
  if dataset is None:
    if not path or not os.path.exists(path):
      raise ValueError(
        f'dataset directory {path!r} does not exist; pass --dataset=DIR pointing at a '
        'dataset written by envs_mjx.dataset.write_dataset.'
      )
    # tensorflow_datasets (about 0.3 s to import) only when a collected dataset is read from disk
    from envs_mjx import dataset as dataset_lib  # noqa: PLC0415  (heavy, reading from disk only)

    try:
      dataset = dataset_lib.read_dataset(path)
    except ValueError:
      raise
    except Exception as e:  # a broken or empty directory
      raise ValueError(
        f'could not read a dataset from {path!r} ({type(e).__name__}: {e}); pass a '
        'directory written by envs_mjx.dataset.write_dataset.'
      ) from e
  episodes = list(dataset.episodes)
  source = validate_episodes(episodes, cameras, image_size, need_images)
  if object_state:
    episodes = with_object_state(episodes)
  max_len = max(len(e['qpos']) for e in episodes)
  if chunk_size > max_len:
    raise ValueError(
      f'chunk_size {chunk_size} exceeds the longest episode ({max_len} steps); lower '
      '--config.model.chunk_size.'
    )
  train_ids, val_ids = split_episodes(len(episodes), seed, train_ratio)
  num_sampled = None
  if num_train_episodes:
    if not 1 <= num_train_episodes <= len(train_ids):
      raise ValueError(
        f'config.data.num_train_episodes={num_train_episodes} but the training split has '
        f'{len(train_ids)} episodes; pass 1..{len(train_ids)} (0 = all).'
      )
    num_sampled = int(num_train_episodes)
  stats = compute_norm_stats([episodes[i] for i in train_ids[:num_sampled]])
  mk = lambda ids: stack_episodes([episodes[i] for i in ids], stats, image_source=source, cameras=cameras)
  nq = np.asarray(episodes[0]['physics_qpos']).shape[1] if 'physics_qpos' in episodes[0] else None
  return LoadedData(
    train=mk(train_ids),
    val=mk(val_ids),
    stats=stats,
    train_ids=train_ids,
    val_ids=val_ids,
    task=getattr(dataset, 'task', ''),
    image_source=source,
    nq=nq,
    num_sampled=num_sampled,
  )
