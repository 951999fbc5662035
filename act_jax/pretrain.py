"""Sim-supervised pretraining of the ResNet-18 backbone, a stand-in for the original's ImageNet weights.

The original fine-tunes torchvision's ImageNet ResNet-18. No such file is reachable on our machines
(BUILD_NOTES.md), so ACT's backbone otherwise starts from random kernels, and the evaluations show it
localising the objects poorly between demos (``experiments.analysis.failure_map``). This module trains the same
trunk, before ACT training, to read the scene's state out of rendered frames:

* frames: physics states of the *training* demos (uniform episode and time step), each object moved
  with probability ``move_prob`` to a fresh x-y drawn from the task's start distribution, so object
  positions cover the whole range and not only the 40 demo placements; rendered in-graph like ACT's
  training batches;
* targets (the scene state ACT has to infer): every object's position, scaled so the start range is
  [-1, 1], and the 16 arm and finger joints, standardised over the training frames;
* head: a spatial soft-argmax over ``num_keypoints`` feature maps (the expected image position of each)
  beside the globally pooled features, then an MLP. The soft-argmax keeps the supervision spatial,
  which is how ACT's transformer reads the feature map (through its 2D position embedding).

The frozen batch norms are calibrated on training frames first (:func:`act_jax.backbone.calibrate_frozen_bn`)
and stay fixed, as in ACT; only kernels and the head train. The result is the backbone alone, written
as a torchvision-layout state dict (.npz, :func:`act_jax.convert.export_resnet18`) that
``config.backbone_weights`` loads the way it would load ImageNet's. A deviation from the paper, off
unless asked for: ``python -m experiments.pretrain_backbone``.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from act_jax import config_compat
from act_jax import backbone as backbone_lib
from act_jax import data as data_lib
from act_jax import model as model_lib
from envs_mjx import constants

ARM_DOFS = (
  data_lib.ARM_DOFS
)  # both arms' 6 joints + 2 fingers: physics qpos[:16]; the objects' free joints follow
_FRAMES, _MOVE, _HEAD_INIT, _CALIB, _EVAL = 0, 1, 2, 3, 4  # rng stream tags


def default_config() -> ml_collections.ConfigDict:
  """Pretraining settings; the camera, image size, dtype and precision come from the ACT config."""
  c = ml_collections.ConfigDict()
  c.steps = 3000
  c.batch_size = 16
  c.lr = 1e-4
  c.weight_decay = 1e-4
  c.warmup_steps = 100
  c.move_prob = 0.5  # share of frames whose objects get a fresh start-range x-y
  c.num_keypoints = 32
  c.head_hidden = 256
  c.calibration_frames = 64  # frames for the frozen batch-norm statistics (0: keep the identity)
  c.eval_every = 250
  c.eval_batches = 4  # held-out batches (validation episodes) per evaluation
  c.log_every = 50
  c.seed = 0
  return c


# --------------------------------------------------------------------------- scene state


def object_ranges(task: str) -> tuple[np.ndarray, np.ndarray]:
  """(lo, hi), each (n_obj, 3): the task's start ranges, in the order of the objects' free joints."""
  ranges = constants.OBJECT_START_RANGES[constants.check_task(task)]
  lo = np.stack([np.asarray(r[0], np.float32) for r in ranges])
  hi = np.stack([np.asarray(r[1], np.float32) for r in ranges])
  return lo, hi


def object_positions(physics_qpos: jax.Array, n_obj: int) -> jax.Array:
  """(B, nq) -> (B, n_obj, 3): each free joint's position (7 numbers per object: xyz + quaternion)."""
  return data_lib.object_state(physics_qpos[:, : ARM_DOFS + 7 * n_obj]).reshape(
    physics_qpos.shape[0], n_obj, 3
  )


def move_objects(
  physics_qpos: jax.Array, rng: jax.Array, move_prob: float, lo: np.ndarray, hi: np.ndarray
) -> jax.Array:
  """Each object of each frame, with probability ``move_prob``, gets a uniform x-y from [lo, hi].

  Height and orientation stay (a cube held up in the air stays up, at its new x-y).
  """
  physics_qpos = jnp.asarray(physics_qpos)
  b, n_obj = physics_qpos.shape[0], lo.shape[0]
  k_move, k_xy = jax.random.split(rng)
  move = jax.random.bernoulli(k_move, move_prob, (b, n_obj))  # (B, n_obj)
  xy = jax.random.uniform(
    k_xy, (b, n_obj, 2), minval=jnp.asarray(lo[:, :2]), maxval=jnp.asarray(hi[:, :2])
  )  # (B, n_obj, 2)
  cols = ARM_DOFS + 7 * jnp.arange(n_obj)[:, None] + jnp.arange(2)[None, :]  # (n_obj, 2) qpos columns
  old = physics_qpos[:, cols]  # (B, n_obj, 2)
  new = jnp.where(move[..., None], xy, old)
  return physics_qpos.at[:, cols].set(new)


@flax.struct.dataclass
class TargetScale:
  """Affine maps from scene state to regression targets (all float32 arrays)."""

  center: jax.Array  # (n_obj, 3) middle of the start range
  half: jax.Array  # (n_obj, 3) half its width (heights: a fixed 0.05 m)
  arm_mean: jax.Array  # (16,)
  arm_std: jax.Array  # (16,)

  @property
  def num_objects(self) -> int:
    return self.center.shape[0]

  @property
  def dim(self) -> int:
    return 3 * self.num_objects + ARM_DOFS


def target_scale(task: str, physics_qpos: np.ndarray) -> TargetScale:
  """Scales from the task's start ranges and the arm joints of (..., nq) training frames."""
  lo, hi = object_ranges(task)
  half = np.maximum((hi - lo) / 2, 0.05).astype(np.float32)  # start heights are fixed: 5 cm scale
  arm = np.asarray(physics_qpos, np.float32).reshape(-1, physics_qpos.shape[-1])[:, :ARM_DOFS]
  return TargetScale(
    center=jnp.asarray((hi + lo) / 2),
    half=jnp.asarray(half),
    arm_mean=jnp.asarray(arm.mean(0)),
    arm_std=jnp.asarray(np.maximum(arm.std(0), 0.01)),
  )


def scene_targets(physics_qpos: jax.Array, scale: TargetScale) -> jax.Array:
  """(B, nq) -> (B, 3 n_obj + 16) normalised targets: object positions, then arm joints."""
  pos = (object_positions(physics_qpos, scale.num_objects) - scale.center) / scale.half  # (B, n_obj, 3)
  arm = (physics_qpos[:, :ARM_DOFS] - scale.arm_mean) / scale.arm_std  # (B, 16)
  return jnp.concatenate([pos.reshape(pos.shape[0], -1), arm], axis=-1)


# --------------------------------------------------------------------------- network


class SpatialSoftArgmax(nn.Module):
  """(B, h, w, C) -> (B, 2K): expected (x, y) in [-1, 1] of each of K learned feature maps."""

  num_keypoints: int

  @nn.compact
  def __call__(self, feat: jax.Array) -> jax.Array:
    b, h, w, _ = feat.shape
    logits = nn.Dense(self.num_keypoints, name='keypoint_maps')(feat.astype(jnp.float32))  # (B, h, w, K)
    attn = jax.nn.softmax(logits.reshape(b, h * w, self.num_keypoints), axis=1)  # (B, hw, K)
    ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing='ij')
    grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # (hw, 2)
    return jnp.einsum('bpk,pc->bkc', attn, grid).reshape(b, 2 * self.num_keypoints)


class SceneStateNet(nn.Module):
  """ResNet-18 (ACT's, named 'backbone') + soft-argmax keypoints and pooled features -> scene state."""

  out_dim: int
  num_keypoints: int = 32
  head_hidden: int = 256
  dtype: Any = jnp.float32
  conv_impl: str = 'auto'  # the backbone's convolutions, see act_jax.backbone.conv2d

  @nn.compact
  def __call__(self, images: jax.Array) -> jax.Array:
    """images (B, H, W, 3) float in [0, 1] -> (B, out_dim)."""
    x = (images.astype(jnp.float32) - jnp.asarray(model_lib.IMAGENET_MEAN)) / jnp.asarray(
      model_lib.IMAGENET_STD
    )
    feat = backbone_lib.ResNet18(dtype=self.dtype, conv_impl=self.conv_impl, name='backbone')(
      x
    )  # (B, h, w, 512)
    keypoints = SpatialSoftArgmax(self.num_keypoints, name='keypoints')(feat)  # (B, 2K)
    pooled = feat.astype(jnp.float32).mean(axis=(1, 2))  # (B, 512)
    h = nn.relu(nn.Dense(self.head_hidden, name='hidden')(jnp.concatenate([keypoints, pooled], -1)))
    return nn.Dense(self.out_dim, name='out')(h)


# --------------------------------------------------------------------------- training


@flax.struct.dataclass
class PretrainState:
  step: jax.Array
  params: Any
  frozen_bn: Any
  opt_state: Any

  def variables(self, params=None) -> dict:
    return {
      'params': self.params if params is None else params,
      backbone_lib.FROZEN_BN_COLLECTION: self.frozen_bn,
    }


def _flatten_cameras(images_u8: jax.Array) -> jax.Array:
  """(B, N, H, W, 3) uint8 -> (B*N, H, W, 3) float in [0, 1]."""
  b, n = images_u8.shape[:2]
  return images_u8.reshape((b * n,) + images_u8.shape[2:]).astype(jnp.float32) / 255.0


def make_frame_sampler(data: data_lib.EpisodeData, task: str, move_prob: float) -> Callable:
  """(rng, step, batch_size) -> (B, nq) physics states: demo frames with objects moved."""
  lo, hi = object_ranges(task)
  if data.physics_qpos is None:
    raise ValueError(
      'pretraining renders frames from stored physics states; this dataset has none (it stores images only).'
    )
  data = data_lib.put_replicated(data)  # device arrays: the sampler indexes them with traced ids

  def sample(rng, step, batch_size):
    batch = data_lib.sample_batch(
      data, jax.random.fold_in(rng, _FRAMES), step, batch_size, 1, episode_sampling='uniform'
    )
    return move_objects(
      batch['physics_qpos'], jax.random.fold_in(jax.random.fold_in(rng, _MOVE), step), move_prob, lo, hi
    )

  return sample


def _metrics(pred: jax.Array, target: jax.Array, scale: TargetScale) -> dict[str, jax.Array]:
  n3 = 3 * scale.num_objects
  err = (pred[:, :n3] - target[:, :n3]).reshape(-1, scale.num_objects, 3) * scale.half  # metres
  arm_err = (pred[:, n3:] - target[:, n3:]) * scale.arm_std  # radians / metres
  return {
    'loss': jnp.mean(jnp.square(pred - target)),
    'object_err_cm': 100.0 * jnp.mean(jnp.linalg.norm(err, axis=-1)),
    'arm_err': jnp.mean(jnp.abs(arm_err)),
  }


def make_steps(
  net: SceneStateNet,
  tx: optax.GradientTransformation,
  render_fn: Callable,
  train_sampler: Callable,
  val_sampler: Callable,
  scale: TargetScale,
  cfg,
  precision,
) -> tuple:
  """Jitted (train_step(state, rng) -> (state, metrics), eval_step(state, rng, i) -> metrics)."""
  n_cam_targets = lambda t, images: jnp.repeat(t, images.shape[0] // t.shape[0], axis=0)

  def batch(sampler, rng, step):
    q = sampler(rng, step, cfg.batch_size)  # (B, nq)
    images = _flatten_cameras(render_fn(q))  # (B*N, H, W, 3)
    return images, n_cam_targets(scene_targets(q, scale), images)

  def loss_fn(params, state, images, targets):
    with precision:
      pred = net.apply(state.variables(params), images)
    m = _metrics(pred.astype(jnp.float32), targets, scale)
    return m['loss'], m

  def train_step(state: PretrainState, rng):
    images, targets = batch(train_sampler, rng, state.step)
    grads, m = jax.grad(loss_fn, has_aux=True)(state.params, state, images, targets)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    return state.replace(
      step=state.step + 1, params=optax.apply_updates(state.params, updates), opt_state=opt_state
    ), m

  def eval_step(state: PretrainState, rng, i):
    images, targets = batch(val_sampler, rng, i)
    return loss_fn(state.params, state, images, targets)[1]

  return jax.jit(train_step, donate_argnums=0), jax.jit(eval_step)


def check_config(cfg: ml_collections.ConfigDict) -> None:
  """Raises ValueError for settings pretraining cannot run with."""
  if cfg.steps <= 0 or cfg.batch_size <= 0:
    raise ValueError(f'pretraining needs steps > 0 and batch_size > 0, got {cfg.steps} and {cfg.batch_size}.')
  if not 0.0 <= cfg.move_prob <= 1.0:
    raise ValueError(f'pretrain move_prob must be in [0, 1], got {cfg.move_prob}.')
  for key in ('eval_every', 'log_every', 'eval_batches', 'num_keypoints'):
    if cfg[key] <= 0:
      raise ValueError(f'pretrain {key} must be positive, got {cfg[key]}.')


def pretrain_backbone(
  act_config: ml_collections.ConfigDict,
  cfg: ml_collections.ConfigDict,
  loaded: data_lib.LoadedData,
  render_fn: Callable,
  *,
  log: Callable[[dict], None] | None = None,
) -> tuple[dict, list[dict]]:
  """Trains ResNet-18 on scene-state regression; returns (backbone variables, history rows).

  ``loaded`` is :func:`act_jax.data.load_training_data`'s result (frames come from its training split,
  held-out metrics from its validation split). The backbone variables are
  {'params': ..., 'frozen_bn': ...} for :func:`act_jax.convert.export_resnet18`.
  """
  check_config(cfg)
  act_config = config_compat.upgrade(act_config)
  task = loaded.task
  train_sampler = make_frame_sampler(loaded.train, task, cfg.move_prob)
  val_sampler = make_frame_sampler(loaded.val, task, cfg.move_prob)
  lengths = np.asarray(loaded.train.lengths)
  frames = np.concatenate([np.asarray(loaded.train.physics_qpos[e, :n]) for e, n in enumerate(lengths)])
  scale = target_scale(task, frames)
  net = SceneStateNet(
    out_dim=scale.dim,
    num_keypoints=cfg.num_keypoints,
    head_hidden=cfg.head_hidden,
    dtype=jnp.dtype(act_config.model.dtype),
    conv_impl=act_config.model.conv_impl,
  )
  precision = model_lib.precision_scope(act_config.model)
  rng = jax.random.PRNGKey(cfg.seed)
  h, w = act_config.data.image_height, act_config.data.image_width
  variables = jax.jit(net.init)(jax.random.fold_in(rng, _HEAD_INIT), jnp.zeros((1, h, w, 3), jnp.float32))
  if cfg.calibration_frames > 0:
    q = train_sampler(jax.random.fold_in(rng, _CALIB), 0, cfg.calibration_frames)
    images = _flatten_cameras(render_fn(q))

    def calibrate(v, x):
      with precision:
        return backbone_lib.calibrate_frozen_bn(net.apply, v, x)

    variables = jax.jit(calibrate)(variables, images)
  schedule = optax.warmup_cosine_decay_schedule(
    0.0, cfg.lr, max(1, min(cfg.warmup_steps, cfg.steps - 1)), cfg.steps, end_value=0.1 * cfg.lr
  )
  tx = optax.adamw(schedule, weight_decay=cfg.weight_decay)
  state = PretrainState(
    step=jnp.zeros((), jnp.int32),
    params=variables['params'],
    frozen_bn=variables[backbone_lib.FROZEN_BN_COLLECTION],
    opt_state=tx.init(variables['params']),
  )
  train_step, eval_step = make_steps(net, tx, render_fn, train_sampler, val_sampler, scale, cfg, precision)
  eval_rng = jax.random.fold_in(rng, _EVAL)

  def held_out(step: int) -> dict:
    rows = [jax.device_get(eval_step(state, eval_rng, jnp.int32(i))) for i in range(cfg.eval_batches)]
    return {'step': step, **{f'val/{k}': float(np.mean([r[k] for r in rows])) for k in rows[0]}}

  history = [held_out(0)]
  if log:
    log(history[-1])
  t0, acc = None, []
  for step in range(1, cfg.steps + 1):
    state, m = train_step(state, rng)
    acc.append(m)
    if t0 is None:  # rates count from the end of the first (compiling) step
      jax.block_until_ready(m)
      t0 = time.time()
    if step % cfg.log_every == 0 or step == cfg.steps:
      m = jax.device_get(acc)
      row = {'step': step, **{f'train/{k}': float(np.mean([r[k] for r in m])) for k in m[0]}}
      if step > 1:
        row['steps_per_s'] = (step - 1) / max(time.time() - t0, 1e-9)
        row['eta_s'] = (cfg.steps - step) / row['steps_per_s']
      acc = []
      if step % cfg.eval_every == 0 or step == cfg.steps:
        row.update({k: v for k, v in held_out(step).items() if k != 'step'})
      history.append(row)
      if log:
        log(row)
  backbone = {
    'params': jax.device_get(state.params['backbone']),
    backbone_lib.FROZEN_BN_COLLECTION: jax.device_get(state.frozen_bn['backbone']),
  }
  return backbone, history


def summary(history: list[dict]) -> dict[str, Any]:
  """First and last held-out metrics of a history (what the command line prints and saves)."""
  val = [r for r in history if 'val/loss' in r]
  pick = lambda r: {k[4:]: r[k] for k in r if k.startswith('val/')}
  return {'steps': history[-1]['step'], 'val_at_start': pick(val[0]), 'val_at_end': pick(val[-1])}
