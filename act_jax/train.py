"""ACT training: train state, AdamW with a backbone learning rate, jitted data-parallel steps.

The whole update (sample a batch from device-resident episodes, render the cameras from
the stored physics qpos, augment, forward with dropout/latent rngs, loss, grads, AdamW)
is one jitted function. Data parallelism uses `jax.sharding`: a 1-D Mesh over all
devices with axis 'data'; params and optimiser state are replicated, the sampled batch
is constrained to be sharded along 'data', and XLA inserts the gradient all-reduce.

`train_loop` is one model's loop behind `python -m experiments.train` (Flax ImageNet-example
style): resumable orbax checkpoints (latest and best-by-validation), JSONL + TensorBoard metrics, a
PNG of the loss curves. `act_jax.training.train_and_evaluate` is the entry point that picks it or
act_jax.multi_model's loop.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from typing import Any, Callable, Mapping

import flax.struct
import flax.traverse_util
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from act_jax import atomic_io
from act_jax import backbone as backbone_lib
from act_jax import checkpoint as ckpt_lib
from act_jax import convert
from act_jax import data as data_lib
from act_jax import losses
from act_jax import metrics_io
from act_jax import model as model_lib

# rng stream tags (fold_in constants), fixed so that a resumed run replays the same stream
_SAMPLE, _DROPOUT, _LATENT, _AUGMENT, _VAL, _CALIBRATE = 0, 1, 2, 3, 4, 5
# config.dropout_rng_impl: the PRNG implementation of the dropout masks (see dropout_key).
DROPOUT_RNG_IMPLS = ('threefry', 'rbg', 'unsafe_rbg')


@flax.struct.dataclass
class TrainState:
  """Everything that changes during training (and is checkpointed)."""

  step: jax.Array  # () int32
  params: Any
  opt_state: Any
  model_state: Any  # non-trainable variable collections (e.g. frozen batch stats); {} if none
  apply_fn: Callable = flax.struct.field(pytree_node=False)
  tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)

  def variables(self, params=None) -> dict:
    return {'params': self.params if params is None else params, **self.model_state}

  def checkpoint_tree(self) -> dict:
    return {
      'step': self.step,
      'params': self.params,
      'opt_state': self.opt_state,
      'model_state': self.model_state,
    }

  def replace_from_tree(self, tree: Mapping[str, Any]) -> 'TrainState':
    return self.replace(
      step=tree['step'], params=tree['params'], opt_state=tree['opt_state'], model_state=tree['model_state']
    )


# --------------------------------------------------------------------------- model / optimiser


def default_model(config: ml_collections.ConfigDict):
  return model_lib.ACT(config.model)


def default_loss():
  return losses.act_loss


# ``config.backbone_train_from`` names the first trained ResNet-18 stage. ACT trains the whole backbone
# ('stem', the default): its copy of DETR's BackboneBase has DETR's loop that freezes everything but
# layer2..layer4 commented out. 'layer2' is DETR's own choice (conv1 and layer1 keep the loaded
# weights), 'none' freezes the backbone.
BACKBONE_STAGES = ('stem', 'layer1', 'layer2', 'layer3', 'layer4')
BACKBONE_TRAIN_FROM = BACKBONE_STAGES + ('none',)


def backbone_train_from(config: ml_collections.ConfigDict) -> str:
  """The first trained backbone stage ('stem' .. 'layer4', or 'none' = backbone frozen)."""
  value = str(config.backbone_train_from)
  if value not in BACKBONE_TRAIN_FROM:
    raise ValueError(
      f'config.backbone_train_from={value!r} is not one of {", ".join(BACKBONE_TRAIN_FROM)} '
      "('stem' trains the whole backbone, as ACT does; 'layer2' is DETR's choice)."
    )
  return value


def dropout_rng_impl(config: ml_collections.ConfigDict) -> str:
  """config.dropout_rng_impl, checked ('threefry' when the config predates the field)."""
  impl = str(config.dropout_rng_impl)
  if impl not in DROPOUT_RNG_IMPLS:
    raise ValueError(f'config.dropout_rng_impl={impl!r} is not one of {", ".join(DROPOUT_RNG_IMPLS)}.')
  return impl


def dropout_key(impl: str, key: jax.Array) -> jax.Array:
  """The step's dropout key in PRNG implementation ``impl``, derived deterministically from the
  (threefry) ``key``: 'threefry' returns it as it is; 'rbg' / 'unsafe_rbg' wrap threefry bits of it as
  a typed key of that implementation, whose random bits come from XLA's RngBitGenerator (cheaper
  than threefry's hashing for dropout-sized masks, but a different stream, and one JAX does not
  promise to be identical across backends or shardings)."""
  if impl == 'threefry':
    return key
  shape = jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0, impl=impl))).shape
  return jax.random.wrap_key_data(jax.random.bits(key, shape, jnp.uint32), impl=impl)


def _backbone_stage(child: str) -> str | None:
  """ResNet18 child module name -> its stage ('conv1' -> 'stem', 'layer3_1' -> 'layer3'); None if unknown."""
  if child == 'conv1':
    return 'stem'
  head = child.split('_')[0]
  return head if head in BACKBONE_STAGES else None


def param_labels(params: Any, train_from: str = 'stem') -> Any:
  """'backbone' for every parameter under a module whose name contains 'backbone', else 'rest'; backbone
  parameters of ResNet-18 stages before ``train_from`` are labelled 'frozen' (see BACKBONE_TRAIN_FROM)."""
  first = len(BACKBONE_STAGES) if train_from == 'none' else BACKBONE_STAGES.index(train_from)

  def label(path, _):
    names = [str(p) for p in path]
    hits = [i for i, p in enumerate(names) if 'backbone' in p.lower()]
    if not hits:
      return 'rest'
    child = names[hits[0] + 1] if hits[0] + 1 < len(names) else ''
    stage = _backbone_stage(child)
    if train_from == 'none' or (stage is not None and BACKBONE_STAGES.index(stage) < first):
      return 'frozen'
    return 'backbone'

  return flax.traverse_util.path_aware_map(label, params)


def make_optimizer(
  config: ml_collections.ConfigDict,
  params: Any,
  *,
  lr: float | jax.Array | None = None,
  lr_backbone: float | jax.Array | None = None,
) -> optax.GradientTransformation:
  """AdamW (lr, weight decay as in the original) with its own backbone learning rate; the backbone
  stages before ``config.backbone_train_from`` get no update at all (no weight decay either).

  ``lr`` / ``lr_backbone`` replace config.lr / config.lr_backbone; they may be traced scalars (one per
  model of a multi-model step, act_jax.multi_model): the state layout does not depend on them."""
  lr = config.lr if lr is None else lr
  lr_backbone = config.lr_backbone if lr_backbone is None else lr_backbone

  def adamw(lr):
    return optax.adamw(lr, b1=0.9, b2=0.999, eps=1e-8, weight_decay=config.weight_decay)

  labels = param_labels(params, backbone_train_from(config))
  transforms = {'backbone': adamw(lr_backbone), 'rest': adamw(lr)}
  frozen = jax.tree.map(lambda l: l == 'frozen', labels)
  any_frozen = any(jax.tree.leaves(frozen))
  if any_frozen:  # only then, so the optimiser state of a fully trained backbone keeps its old layout
    transforms['frozen'] = optax.set_to_zero()
  tx = optax.multi_transform(transforms, labels)
  if config.grad_clip_norm and config.grad_clip_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), tx)
    if any_frozen:  # a frozen (requires_grad=False) torch weight has no gradient: keep them out of the norm
      tx = optax.chain(optax.masked(optax.set_to_zero(), frozen), tx)
  return tx


def check_state_dim(config, width: int) -> None:
  """The model's state_dim must be the width of the observation the data gives (14 joints, +3 per
  object with config.data.object_state)."""
  state_dim = int(config.model.state_dim)
  if state_dim != width:
    hint = (
      ' (14 joints + 3 per object, since config.data.object_state is on)' if config.data.object_state else ''
    )
    raise ValueError(
      f'config.model.state_dim is {state_dim} but the observation has {width} '
      f'dims{hint}; pass --config.model.state_dim={width}.'
    )


def num_cameras(config) -> int:
  return len(tuple(config.model.camera_names))


def dummy_inputs(config, batch_size: int = 1) -> tuple[jax.Array, ...]:
  k, n = config.model.chunk_size, num_cameras(config)
  h, w = config.data.image_height, config.data.image_width
  state_dim = config.model.state_dim
  action_dim = config.model.action_dim
  return (
    jnp.zeros((batch_size, state_dim), jnp.float32),
    jnp.zeros((batch_size, n, h, w, 3), jnp.float32),
    jnp.zeros((batch_size, k, action_dim), jnp.float32),
    jnp.zeros((batch_size, k), bool),
  )


def init_variables(config: ml_collections.ConfigDict, rng: jax.Array, model=None) -> dict:
  """All variable collections of the model (jitted init, CVAE encoder included)."""
  model = default_model(config) if model is None else model
  qpos, images, actions, is_pad = dummy_inputs(config)
  k_p, k_d, k_l = jax.random.split(rng, 3)

  def init():
    return model.init(
      {'params': k_p, 'dropout': k_d, 'latent': k_l}, qpos, images, actions, is_pad, train=True
    )

  # On CPU, XLA's optimising backend spends ~40 s compiling ResNet-18's random initialisers;
  # without its LLVM optimisations the init compiles ~4x faster (values agree to ~1e-7 relative).
  opts = {'xla_backend_optimization_level': 0} if jax.default_backend() == 'cpu' else None
  return dict(jax.jit(init).lower().compile(compiler_options=opts)())


def state_from_variables(
  config: ml_collections.ConfigDict, variables: Mapping[str, Any], model=None
) -> TrainState:
  """TrainState at step 0 around given variables ('params' + frozen collections)."""
  model = default_model(config) if model is None else model
  variables = dict(variables)
  params = variables.pop('params')
  tx = make_optimizer(config, params)
  return TrainState(
    step=jnp.zeros((), jnp.int32),
    params=params,
    opt_state=jax.jit(tx.init)(params),
    model_state=variables,
    apply_fn=model.apply,
    tx=tx,
  )


def create_train_state(config: ml_collections.ConfigDict, rng: jax.Array, model=None) -> TrainState:
  """Initialises parameters and the AdamW state."""
  model = default_model(config) if model is None else model
  variables = init_variables(config, rng, model)
  weights = config.backbone_weights
  if weights:  # e.g. torchvision's ImageNet resnet18-f37072fd.pth, as the original starts from
    if not os.path.exists(weights):
      raise ValueError(
        f'config.backbone_weights={weights!r} does not exist; pass the path of a '
        "torchvision ResNet-18 state dict (.pth/.npz) or '' for random init."
      )
    variables = convert.load_backbone_weights(variables, weights)
  return state_from_variables(config, variables, model)


def calibrate_backbone(
  config: ml_collections.ConfigDict,
  state: TrainState,
  data: 'data_lib.EpisodeData | Mapping[str, Any]',
  render_fn: Callable | None,
  rng: jax.Array,
) -> TrainState:
  """Sets the frozen batch-norm statistics from ``config.backbone_bn_calibration`` training frames.

  For a randomly initialised backbone (no ``backbone_weights``): one inference pass over frames drawn
  uniformly from the training episodes, each batch norm storing its batch's statistics
  (:func:`act_jax.backbone.calibrate_frozen_bn`). A deviation from the original, which starts from
  ImageNet weights and statistics; see BUILD_NOTES.md.
  """
  n = int(config.backbone_bn_calibration)
  if not config.model.camera_names:
    return state
  if isinstance(data, data_lib.EpisodeData):
    batch = data_lib.sample_batch(
      data, rng, 0, n, config.model.chunk_size, episode_sampling='uniform', num_sampled=num_sampled(config)
    )
  else:  # a host batch of n frames (recorded datasets)
    batch = dict(data)
  images = prepare_images(batch, render_fn)  # (n, N_cam, H, W, 3) uint8

  def calibrate(variables, qpos, images_u8):
    with model_lib.precision_scope(config.model):
      return backbone_lib.calibrate_frozen_bn(
        state.apply_fn, variables, qpos, unit_images(images_u8), train=False
      )

  variables = jax.jit(calibrate)(state.variables(), batch['qpos'], images)
  model_state = {k: v for k, v in variables.items() if k != 'params'}
  return state.replace(model_state=model_state)


def count_params(params: Any) -> int:
  return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


# --------------------------------------------------------------------------- steps


def prepare_images(batch: Mapping[str, jax.Array], render_fn: Callable | None) -> jax.Array | None:
  """uint8 camera images of the batch (B, N, H, W, 3): stored ones or rendered in-graph."""
  if 'images' in batch:
    return batch['images']
  if 'physics_qpos' in batch:
    if render_fn is None:
      raise ValueError('the batch needs rendering (state-only dataset) but no render_fn was given.')
    return render_fn(batch['physics_qpos'])
  return None


def unit_images(images_u8: jax.Array) -> jax.Array:
  """uint8 camera images -> float32 in [0, 1], what the model sees in training (and calibration)."""
  return images_u8.astype(jnp.float32) / 255.0


def _model_images(config, batch, images_u8) -> jax.Array:
  """(B, N, H, W, 3) float images in [0, 1] for the model; zeros for a state-only setup."""
  if images_u8 is None:
    b = batch['qpos'].shape[0]
    return jnp.zeros(
      (b, num_cameras(config), config.data.image_height, config.data.image_width, 3), jnp.float32
    )
  return unit_images(images_u8)


# Per-model values a step can take as traced scalars instead of the config's constants (`hp` of
# make_model_step; act_jax.multi_model stacks one per model): 'kl_weight', 'lr', 'lr_backbone' (float32),
# 'use_cvae' (bool: off = z 0 and no KL term, see model.ACT's latent_on), 'augmentation' (int32 index
# into hp_augmentations), 'num_sampled' (int32: sample the first that many training episodes).
HP_KEYS = ('kl_weight', 'lr', 'lr_backbone', 'use_cvae', 'augmentation', 'num_sampled')


def _augment(images, rng, name_or_index, choices: tuple[str, ...]):
  """config.data.augmentation `name_or_index` (a name, or a traced index into `choices`) of the images."""
  if isinstance(name_or_index, str):
    return images if name_or_index == 'none' else data_lib.augment_images(images, rng, name_or_index)
  branches = [lambda x, r, a=a: data_lib.augment_images(x, r, a) for a in choices]
  return jax.lax.switch(name_or_index, branches, images, rng)


def _forward_loss(config, apply_fn, loss_fn, variables, batch, images_u8, rngs, train: bool, hp=None):
  """Forward + loss; returns (loss, metrics). Compute dtype is config.model.dtype (the model
  casts internally and keeps float32 parameters), the loss is computed in float32. `hp`: per-model
  traced values replacing config ones (HP_KEYS; {} or None = the config's)."""
  hp = hp or {}
  images = _model_images(config, batch, images_u8)
  aug_rng = rngs.pop('augment', None)
  if train and images_u8 is not None:
    if 'augmentation' in hp:
      images = _augment(images, aug_rng, hp['augmentation'], hp_augmentations(config))
    elif config.data.augmentation != 'none':
      images = data_lib.augment_images(images, aug_rng, config.data.augmentation)
  kw = {'latent_on': hp['use_cvae']} if 'use_cvae' in hp else {}
  with model_lib.precision_scope(config.model):
    a_hat, (mu, logvar) = apply_fn(
      variables, batch['qpos'], images, batch['actions'], batch['is_pad'], train=train, rngs=rngs, **kw
    )
  a_hat = a_hat.astype(jnp.float32)
  if mu is not None:
    mu, logvar = mu.astype(jnp.float32), logvar.astype(jnp.float32)
  kl_weight = hp.get('kl_weight', config.model.kl_weight)
  loss, parts = loss_fn(a_hat, batch['actions'], batch['is_pad'], mu, logvar, kl_weight)
  return loss, {k: jnp.asarray(v, jnp.float32) for k, v in parts.items()}


def hp_augmentations(config) -> tuple[str, ...]:
  """The augmentations a traced hp['augmentation'] indexes: data_lib.AUGMENTATIONS."""
  del config
  return data_lib.AUGMENTATIONS


def num_sampled(config) -> int | None:
  """config.data.num_train_episodes as sample_batch's num_sampled (None: every training episode)."""
  n = int(config.data.num_train_episodes or 0)
  return n or None


def _get_batch(config, data_or_batch, rng, step, count=None):
  """A training batch: sampled in-graph from EpisodeData (from its first `count` episodes when given)
  or a ready batch."""
  if isinstance(data_or_batch, data_lib.EpisodeData):
    return data_lib.sample_batch(
      data_or_batch,
      rng,
      step,
      config.batch_size,
      config.model.chunk_size,
      episode_sampling=config.data.episode_sampling,
      action_offset=config.data.action_offset,
      num_sampled=count,
    )
  return dict(data_or_batch)


def make_train_step(
  config: ml_collections.ConfigDict,
  *,
  loss_fn: Callable | None = None,
  render_fn: Callable | None = None,
  mesh: Mesh | None = None,
) -> Callable:
  """Returns the pure `train_step(state, data_or_batch, rng) -> (state, metrics)`.

  `data_or_batch` is an EpisodeData (sampled in-graph) or a ready batch dict. `rng` is the
  run's base key; the step's keys are folded in from state.step, so resuming from a
  checkpoint replays exactly the same stream.
  """
  step = make_model_step(config, loss_fn=loss_fn, render_fn=render_fn, mesh=mesh)
  return lambda state, data_or_batch, rng: step(state, data_or_batch, rng, {})


def make_model_step(
  config: ml_collections.ConfigDict,
  *,
  loss_fn: Callable | None = None,
  render_fn: Callable | None = None,
  mesh: Mesh | None = None,
) -> Callable:
  """`train_step(state, data_or_batch, rng, hp) -> (state, metrics)`: make_train_step's step with `hp`,
  a dict of per-model traced values (HP_KEYS) that replace the config's; hp={} is make_train_step.
  act_jax.multi_model vmaps it over a leading model axis."""
  loss_fn = default_loss() if loss_fn is None else loss_fn
  dropout_impl = dropout_rng_impl(config)
  static_count = num_sampled(config)

  def train_step(state: TrainState, data_or_batch, rng: jax.Array, hp: Mapping[str, jax.Array]):
    step_rng = jax.random.fold_in(rng, state.step)
    count = hp.get('num_sampled', static_count)
    batch = _get_batch(config, data_or_batch, jax.random.fold_in(rng, _SAMPLE), state.step, count)
    if mesh is not None:
      batch = jax.lax.with_sharding_constraint(batch, NamedSharding(mesh, P('data')))
    images = prepare_images(batch, render_fn)  # (B, N, H, W, 3) uint8

    def loss_of(params):
      rngs = {
        'dropout': dropout_key(dropout_impl, jax.random.fold_in(step_rng, _DROPOUT)),
        'latent': jax.random.fold_in(step_rng, _LATENT),
        'augment': jax.random.fold_in(step_rng, _AUGMENT),
      }
      return _forward_loss(
        config, state.apply_fn, loss_fn, state.variables(params), batch, images, rngs, train=True, hp=hp
      )

    (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
    tx = state.tx
    if 'lr' in hp or 'lr_backbone' in hp:  # the same transformation with this model's learning rates
      tx = make_optimizer(config, state.params, lr=hp.get('lr'), lr_backbone=hp.get('lr_backbone'))
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = dict(metrics, loss=loss, grad_norm=optax.tree.norm(grads))
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

  return train_step


def make_eval_step(
  config: ml_collections.ConfigDict,
  *,
  loss_fn: Callable | None = None,
  render_fn: Callable | None = None,
  mesh: Mesh | None = None,
) -> Callable:
  """Returns `eval_step(state, data_or_batch, rng, index) -> metrics`: validation loss.

  Like the original's validation: no dropout (train=False) but the CVAE encoder runs on
  the ground-truth chunk, so the loss is comparable to the training loss. Batch `index`
  walks the validation episodes in a permutation fixed by `rng`.
  """
  loss_fn = default_loss() if loss_fn is None else loss_fn

  def eval_step(
    state: TrainState, data_or_batch, rng: jax.Array, index: jax.Array | int = 0, hp: Mapping | None = None
  ):
    batch = _get_batch(config, data_or_batch, jax.random.fold_in(rng, _SAMPLE), index)
    if mesh is not None:
      batch = jax.lax.with_sharding_constraint(batch, NamedSharding(mesh, P('data')))
    images = prepare_images(batch, render_fn)
    rngs = {'latent': jax.random.fold_in(jax.random.fold_in(rng, index), _LATENT)}
    loss, metrics = _forward_loss(
      config, state.apply_fn, loss_fn, state.variables(), batch, images, rngs, train=False, hp=hp
    )
    return dict(metrics, loss=loss, **_prior_l1_by_horizon(config, state, batch, images))

  return eval_step


# Horizon bands of the prior-L1 diagnostic, as fractions of the chunk: [0, 0.1), [0.1, 0.5), [0.5, 1].
HORIZON_BANDS = (('near', 0.0, 0.1), ('mid', 0.1, 0.5), ('far', 0.5, 1.0))


def _prior_l1_by_horizon(config, state: TrainState, batch, images_u8) -> dict[str, jax.Array]:
  """L1 of the chunk predicted as at inference (z = 0, no CVAE encoder), overall and per horizon band.

  Not part of the loss or of checkpoint selection. Temporal ensembling averages, for each executed step,
  predictions made at horizons 0..K-1 with near-equal weights (m = 0.01), so how fast this error grows
  with the horizon bears on how much the ensemble blurs; the validation loss itself runs the CVAE
  encoder on the true chunk (as the original) and does not show it. Padded steps are left out
  (a masked mean, unlike the loss's mean over all steps).
  """
  images = _model_images(config, batch, images_u8)
  with model_lib.precision_scope(config.model):
    a_hat, _ = state.apply_fn(state.variables(), batch['qpos'], images, None, None, train=False)
  err = jnp.abs(batch['actions'].astype(jnp.float32) - a_hat.astype(jnp.float32)).mean(-1)  # (B, K)
  keep = ~batch['is_pad'].astype(bool)  # (B, K)
  k = err.shape[1]
  h = jnp.arange(k)
  out = {'prior_l1': jnp.sum(jnp.where(keep, err, 0.0)) / jnp.maximum(jnp.sum(keep), 1)}
  for name, lo, hi in HORIZON_BANDS:
    first, end = int(lo * k), int(round(hi * k))
    if end <= first:  # a band with no horizon at this chunk size (e.g. 'near' for K < 10) is left out
      continue
    band = keep & ((h >= first) & (h < end))[None]  # (B, K)
    out[f'prior_l1_{name}'] = jnp.sum(jnp.where(band, err, 0.0)) / jnp.maximum(jnp.sum(band), 1)
  return out


def make_mesh(devices=None) -> Mesh:
  """1-D data-parallel mesh over all (global) devices, axis 'data'."""
  devices = jax.devices() if devices is None else devices
  return Mesh(np.asarray(devices), ('data',))


def jit_train_step(
  train_step: Callable, mesh: Mesh, *, donate: bool = True, batch_input: bool = False
) -> Callable:
  """jit with explicit shardings: state/data/rng replicated (a given batch: sharded on 'data')."""
  rep = NamedSharding(mesh, P())
  data_sh = NamedSharding(mesh, P('data')) if batch_input else rep
  return jax.jit(
    train_step,
    in_shardings=(rep, data_sh, rep),
    out_shardings=(rep, rep),
    donate_argnums=(0,) if donate else (),
  )


def jit_eval_step(eval_step: Callable, mesh: Mesh) -> Callable:
  rep = NamedSharding(mesh, P())
  return jax.jit(eval_step, in_shardings=(rep, rep, rep, rep), out_shardings=rep)


def replicate(tree, mesh: Mesh):
  """Places a host pytree replicated over the mesh (multi-host safe)."""
  sh = NamedSharding(mesh, P())

  def put(x):
    if isinstance(x, jax.Array) and x.is_fully_addressable and len(mesh.devices.flat) == 1:
      return jax.device_put(x, sh)
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])

  return jax.tree.map(put, tree)


def check_batch_divisible(config, mesh: Mesh) -> None:
  n = mesh.devices.size
  for key in ('batch_size', 'val_batch_size'):
    b = config[key]
    if b % n:
      raise ValueError(
        f'{key} {b} is not divisible by the {n} devices of the data-parallel mesh; '
        f'set --config.{key} to a multiple of {n}.'
      )


# --------------------------------------------------------------------------- loop


def config_to_json(config: ml_collections.ConfigDict) -> dict:
  return json.loads(config.to_json_best_effort())


def make_scene_render_fn(config, task: str) -> Callable:
  """Render function for state-only datasets: MJX model of the dataset's task scene."""
  # the scene and renderer (mujoco, mujoco.mjx: about 1.5 s to import) serve camera configs only
  from mujoco import mjx  # noqa: PLC0415  (heavy, camera configs only)

  from envs_mjx import scene  # noqa: PLC0415  (heavy, camera configs only)

  if not task:
    raise ValueError('the dataset names no task, so the scene to render cannot be built.')

  mx = mjx.put_model(scene.make_model(task))
  return data_lib.make_render_fn(
    mx,
    tuple(config.model.camera_names),
    config.data.image_height,
    config.data.image_width,
  )


def evaluate(eval_step, state, val_data, config, rng) -> dict[str, float]:
  """Mean validation metrics over config.num_val_batches fixed batches."""
  sums: dict[str, float] = {}
  n = config.num_val_batches
  for i in range(n):
    data_i = val_data[i] if isinstance(val_data, list) else val_data  # host batches or device episodes
    m = jax.device_get(eval_step(state, data_i, rng, jnp.int32(i)))
    for k, v in m.items():
      sums[k] = sums.get(k, 0.0) + float(v) / n
  return sums


def close_after_error(ckpts, others) -> None:
  """What a training loop holds open, closed on its way out with an error (or a second Ctrl-C): the
  progress bar, input pipeline and metrics writers in `others` (None entries skipped), then each
  Checkpointer of `ckpts` by abort(): the saves in flight are waited for (a failed one removed), so the
  newest intact checkpoint is the resume point and nothing writes on while the interpreter exits. Errors
  on closing (a full disk) are not raised over the first."""
  for close in [getattr(o, 'close', None) for o in others] + [c.abort for c in ckpts]:
    if close is not None:
      try:
        close()
      except Exception:  # pylint: disable=broad-except
        pass


def drop_rows_past_the_resume_point(e: BaseException, writers) -> None:
  """After a failed checkpoint save (`e` a CheckpointSaveError): the rows of each metrics writer of
  `writers` (None entries skipped) past the step a rerun resumes from are dropped, so that no
  metrics.jsonl holds a row that no checkpoint stands behind. (A multi-model run resumes all its models
  from the newest step they all have: the failed model's last good one.)"""
  if not isinstance(e, ckpt_lib.CheckpointSaveError):
    return
  for writer in writers:
    if writer is not None:
      try:
        writer.truncate_after(e.resume_step)
      except OSError:  # the file gone too: the rerun's MetricsWriter drops them
        pass


class NonFiniteLossError(FloatingPointError, ValueError):
  """The training or validation loss became NaN or infinite. A ValueError: bad data is its usual cause,
  so the command lines print its message as one `error:` line."""


def _nonfinite_episodes(split: 'data_lib.EpisodeData') -> dict[str, list[int]]:
  """{field: indices of the episodes holding NaN or infinite values} of a device-resident split."""
  out = {}
  for field in ('qpos', 'action', 'physics_qpos'):
    x = getattr(split, field, None)
    if x is None:
      continue
    x = np.asarray(jax.device_get(x))
    bad = np.flatnonzero(~np.isfinite(x.reshape(x.shape[0], -1)).all(axis=1))
    if bad.size:
      out[field] = bad.tolist()
  return out


def _data_note(loaded, split: str, streamed: bool) -> tuple[bool | None, str]:
  """(whether the data is known to hold non-finite values — None when it cannot be checked here, a
  recorded dataset streamed from disk —, a phrase saying where)."""
  stats = loaded.stats
  if not all(
    np.isfinite(np.asarray(getattr(stats, f))).all()
    for f in ('qpos_mean', 'qpos_std', 'action_mean', 'action_std')
  ):
    return True, 'the normalisation statistics of the training data are NaN or infinite'
  if streamed:
    return None, ''
  ids = np.asarray(loaded.train_ids if split == 'train' else loaded.val_ids)
  bad = _nonfinite_episodes(loaded.train if split == 'train' else loaded.val)
  if not bad:
    return False, ''
  where = '; '.join(
    f'{field} of episode(s) {[int(ids[i]) if i < len(ids) else i for i in idx][:8]}'
    for field, idx in bad.items()
  )
  return (
    True,
    f'the {"training" if split == "train" else "validation"} data holds NaN or infinite values ({where})',
  )


def train_loss_message(loss: float, step: int, loaded, streamed: bool) -> str:
  """Why a non-finite training loss at `step` happened and what to do: the data first, the learning rate
  only when the data is known to be finite."""
  bad, where = _data_note(loaded, 'train', streamed)
  head = f'training loss became {loss} at step {step}'
  if bad:
    return f'{head}: {where}; fix or remove those episodes of the dataset and train into a new --workdir.'
  if bad is None:
    return (
      f'{head}: check the dataset for NaN or infinite values first (a recorded dataset is read as it '
      'is); if it is finite, lower --config.lr or enable --config.grad_clip_norm.'
    )
  return f'{head} on finite data (training diverged): lower --config.lr or enable --config.grad_clip_norm.'


def val_loss_message(loss: float, step: int, loaded, streamed: bool) -> str:
  """The error of a non-finite validation loss at `step` (the run would otherwise finish without a
  best checkpoint, every validation loss NaN)."""
  bad, where = _data_note(loaded, 'val', streamed)
  head = f'validation loss became {loss} at step {step}'
  if bad:
    return f'{head}: {where}; fix or remove those episodes of the dataset and train into a new --workdir.'
  return (
    f'{head} while the training loss is finite: check the validation episodes of the dataset for NaN or '
    'infinite values; if they are finite, lower --config.lr or enable --config.grad_clip_norm.'
  )


# Set by the first Ctrl-C (SIGINT) of a training call (act_jax.training): the loop stops after the
# current step and saves.
STOP_REQUESTED = threading.Event()


def train_loop(
  config: ml_collections.ConfigDict,
  dataset_dir: str,
  workdir: str,
  *,
  model,
  loss_fn: Callable | None,
  dataset: Any,
  render_fn: Callable | None,
  progress: bool,
  max_steps: int | None,
  time_limit_s: float | None,
  take_lock: Callable[[str, str], str],
) -> dict:
  """One model's training loop behind act_jax.training.train_and_evaluate; takes the workdir's lock with
  `take_lock` (folder_lock.deferred)."""
  if config.num_steps <= 0:
    raise ValueError(f'num_steps must be positive, got {config.num_steps}.')
  if max_steps is not None and max_steps <= 0:
    raise ValueError(f'max_steps must be positive, got {max_steps}.')
  t_call = time.time()
  patience = int(config.early_stop_patience)
  cams = tuple(config.model.camera_names)
  recorded = None  # an hdf5 folder or LeRobot root: sampled and read on the host (act_jax.input_pipeline)
  if dataset is None:
    # recorded-data readers (h5py, av, pyarrow: about 1.8 s to import) only when training from disk
    from act_jax import datasets as datasets_lib  # noqa: PLC0415  (heavy, training from disk only)

    if datasets_lib.detect_format(dataset_dir) != 'tfds':
      recorded = datasets_lib.open_dataset(dataset_dir)
  if recorded is not None:
    from act_jax import input_pipeline  # noqa: PLC0415  (heavy: grain, recorded datasets only)

    if config.data.object_state:
      raise ValueError(
        f'{dataset_dir}: config.data.object_state needs simulator states, which recorded data lacks.'
      )
    if num_sampled(config):
      raise ValueError(
        f'{dataset_dir}: config.data.num_train_episodes applies to collected (TFDS) datasets only; '
        'for a recorded dataset, point --dataset at a folder holding the episodes to train on.'
      )
    loaded = input_pipeline.load_recorded_data(
      recorded,
      cameras=cams,
      image_size=(config.data.image_height, config.data.image_width),
      chunk_size=config.model.chunk_size,
      seed=config.data.split_seed,
      train_ratio=config.data.train_ratio,
      action_offset=config.data.action_offset,
    )
  else:
    loaded = data_lib.load_training_data(
      dataset_dir,
      cameras=cams,
      image_size=(config.data.image_height, config.data.image_width),
      chunk_size=config.model.chunk_size,
      seed=config.data.split_seed,
      train_ratio=config.data.train_ratio,
      need_images=bool(cams),
      dataset=dataset,
      object_state=bool(config.data.object_state),
      num_train_episodes=num_sampled(config) or 0,
    )
  check_state_dim(config, loaded.train.qpos.shape[-1])
  if loaded.image_source == 'render' and render_fn is None:
    render_fn = make_scene_render_fn(config, loaded.task)

  mesh = make_mesh()
  check_batch_divisible(config, mesh)
  if jax.process_index() == 0:  # one lock per run: the hosts of a multi-host run share the workdir
    take_lock(workdir, 'training workdir')  # creates it: the first write, after the input checks
  else:
    os.makedirs(workdir, exist_ok=True)
  ckpt = ckpt_lib.Checkpointer(workdir)
  writer = bar = train_iter = None
  try:
    config_json = config_to_json(config)
    ckpt.check_compatible(config_json)  # raises a clear error for a workdir of another config

    rng = jax.random.PRNGKey(config.seed)
    state = create_train_state(config, jax.random.fold_in(rng, 100), model)
    restored = ckpt.restore_latest(state)
    best_val = math.inf
    stale = 0  # validations in a row without a new best (early stopping)
    if restored is not None:
      state, meta = restored
      best_val = float(meta.get('best_val_loss', math.inf))
      stale = int(meta.get('stale_validations', 0))
      # The best validation a best checkpoint stands behind: a failed save of `best` (a full disk) leaves
      # the previous one, and a later validation that beats that one is to be saved.
      try:
        on_disk = ckpt.read_meta('best')
      except ValueError:  # an unreadable best checkpoint: the next validation that beats meta's replaces it
        on_disk = {}
      if on_disk is not None:
        best_val = max(best_val, float(on_disk.get('val_loss', best_val)))
      else:
        best_val = math.inf
      saved_stats = data_lib.NormStats.from_dict(meta['norm_stats'])
      if not all(
        np.allclose(getattr(saved_stats, f), getattr(loaded.stats, f), atol=1e-6)
        for f in ('qpos_mean', 'qpos_std', 'action_mean', 'action_std')
      ):
        raise ValueError(
          f'workdir {workdir!r} was trained on a dataset with other normalisation stats '
          'than --dataset; use the same dataset to resume or a new --workdir.'
        )
    elif int(config.backbone_bn_calibration) > 0 and not config.backbone_weights:
      calib = loaded.train
      if recorded is not None:
        calib = input_pipeline.reference_batch(
          loaded.train,
          seed=config.seed * 10 + _CALIBRATE,
          batch_size=int(config.backbone_bn_calibration),
          chunk_size=config.model.chunk_size,
          step=0,
          mode='uniform',
        )
      state = calibrate_backbone(config, state, calib, render_fn, jax.random.fold_in(rng, _CALIBRATE))
    start_step = int(state.step)
    loaded.stats.save(os.path.join(workdir, 'norm_stats.json'))
    atomic_io.write_json_atomic(os.path.join(workdir, 'config.json'), config_json)

    state = replicate(state, mesh)
    if recorded is None:
      train_data = data_lib.put_replicated(loaded.train, NamedSharding(mesh, P()))
      val_data = data_lib.put_replicated(loaded.val, NamedSharding(mesh, P()))
    else:  # fixed validation batches read once; training batches streamed from disk by worker processes
      train_data = None
      val_data = [
        input_pipeline.reference_batch(
          loaded.val,
          seed=config.seed * 10 + _VAL,
          batch_size=config.val_batch_size,
          chunk_size=config.model.chunk_size,
          step=i,
        )
        for i in range(config.num_val_batches)
      ]
    train_step = jit_train_step(
      make_train_step(config, loss_fn=loss_fn, render_fn=render_fn, mesh=mesh),
      mesh,
      batch_input=recorded is not None,
    )
    eval_cfg = config.copy_and_resolve_references()
    with eval_cfg.unlocked():
      eval_cfg.data.episode_sampling = 'epoch'
      eval_cfg.batch_size = config.val_batch_size
    eval_step = jit_eval_step(make_eval_step(eval_cfg, loss_fn=loss_fn, render_fn=render_fn, mesh=mesh), mesh)
    val_rng = jax.random.fold_in(rng, _VAL)

    writer = metrics_io.MetricsWriter(workdir, resume_step=start_step, tensorboard=config.tensorboard)
    if jax.process_index() == 0:
      print(
        f'act-jax train: {count_params(state.params):,} params, {len(loaded.train_ids)} train / '
        f'{len(loaded.val_ids)} val episodes, images: {loaded.image_source}, '
        f'devices: {mesh.devices.size} x {jax.devices()[0].device_kind}, start step {start_step}',
        flush=True,
      )
      if start_step < config.num_steps:
        print(
          'compiling the train step first (on a CPU minutes, on a GPU about a minute; a rerun loads it '
          'from the compilation cache); the step rate and ETA count this call\'s steps only',
          flush=True,
        )
    bar = None
    if progress and jax.process_index() == 0:
      bar = tqdm.tqdm(total=config.num_steps, initial=start_step, dynamic_ncols=True, unit='step')

    # The last validation and training-window metrics travel in the checkpoint meta, so a call that
    # resumes (or reruns a finished training) reports the latest ones even if it validates nothing.
    last_val: dict[str, float] = dict(meta.get('last_val') or {}) if restored is not None else {}
    acc: dict[str, float] = dict(meta.get('last_train') or {}) if restored is not None else {}
    meta = {
      'norm_stats': loaded.stats.to_dict(),
      'config': config_json,
      'task': loaded.task,
      'train_episodes': loaded.sampled_ids.tolist(),
      'val_episodes': loaded.val_ids.tolist(),
    }
    acc_dev, n_acc = None, 0  # on-device running sums over the logging window (no host sync)
    t_last = time.time()
    early_stopped = stale >= patience > 0
    end_step = start_step if early_stopped else config.num_steps
    if max_steps is not None:
      end_step = min(end_step, start_step + max_steps)
    saved_at = start_step
    train_iter = None
    if recorded is not None:
      train_iter = input_pipeline.batches(
        loaded.train,
        seed=config.seed * 10 + _SAMPLE,
        batch_size=config.batch_size,
        chunk_size=config.model.chunk_size,
        first_step=start_step,
        last_step=max(end_step, start_step),
        mode=config.data.episode_sampling,
        options=input_pipeline.options_from_config(config.data),
      )
    wait_s = 0.0  # host time spent waiting for the input pipeline over the logging window

    def progress_meta(done: int, **extra) -> dict:  # meta of a save at step `done`
      return dict(
        meta,
        step=done,
        best_val_loss=best_val,
        stale_validations=stale,
        last_val=last_val,
        last_train=acc,
        **extra,
      )

    for step in range(start_step, end_step):
      if train_iter is not None:
        t_wait = time.time()
        train_data = next(train_iter)
        wait_s += time.time() - t_wait
      state, metrics = train_step(state, train_data, rng)
      ckpt.check_saves()  # a save that failed in the background stops training here, at the first one
      acc_dev = metrics if acc_dev is None else jax.tree.map(jnp.add, acc_dev, metrics)
      n_acc += 1
      done = step + 1
      logged = validated = False
      if done % config.log_every == 0 or done == config.num_steps:
        acc = {k: float(v) / n_acc for k, v in jax.device_get(acc_dev).items()}
        now = time.time()
        row = {f'train/{k}': v for k, v in acc.items()}
        row['train/steps_per_s'] = n_acc / max(now - t_last, 1e-9)
        if train_iter is not None:
          row['train/data_wait_frac'] = wait_s / max(now - t_last, 1e-9)
          wait_s = 0.0
        acc_dev, n_acc, t_last = None, 0, now
        if not np.isfinite(acc['loss']):
          raise NonFiniteLossError(train_loss_message(acc['loss'], done, loaded, recorded is not None))
        ckpt.wait()  # no row past a failed save: a save still being written (rare by now) is waited for
        writer.write(done, row)
        logged = True
      if done % config.eval_every == 0 or done == config.num_steps:
        last_val = evaluate(eval_step, state, val_data, eval_cfg, val_rng)
        if not np.isfinite(last_val['loss']):  # before anything is written or saved for this step
          raise NonFiniteLossError(val_loss_message(last_val['loss'], done, loaded, recorded is not None))
        validated = True
        writer.write(done, {f'val/{k}': v for k, v in last_val.items()})
        improved = last_val['loss'] < best_val
        if improved:
          best_val = last_val['loss']
        stale = 0 if improved else stale + 1
        early_stopped = stale >= patience > 0
        meta_now = progress_meta(done, val_loss=last_val['loss'])
        if improved:
          ckpt.save_best(done, state, meta_now)
        if done % config.checkpoint_every == 0 or done == config.num_steps or early_stopped:
          ckpt.save_latest(done, state, meta_now)
          saved_at = done
      elif done % config.checkpoint_every == 0:
        ckpt.save_latest(done, state, progress_meta(done))
        saved_at = done
      if bar is not None and (logged or validated):  # after the validation: val= is this step's
        bar.set_postfix(
          loss=f'{acc["loss"]:.4f}' if 'loss' in acc else '-',
          val=f'{last_val["loss"]:.4f}' if 'loss' in last_val else '-',  # '-' until the first validation
          refresh=False,
        )
      if bar is not None:
        bar.update(1)
      if early_stopped:
        if jax.process_index() == 0:
          print(
            f'early stop at step {done}: {stale} validations without improvement '
            f'(best validation loss {best_val:.5f})',
            flush=True,
          )
        break
      if (time_limit_s is not None and time.time() - t_call > time_limit_s) or STOP_REQUESTED.is_set():
        break
    done = int(state.step)
    if done > saved_at and done < config.num_steps and not early_stopped:
      # Stopped by max_steps / time_limit_s between checkpoints: save so that a rerun continues here.
      ckpt.save_latest(done, state, progress_meta(done))
    if bar is not None:
      bar.close()
    if train_iter is not None:  # stops the input pipeline's worker processes
      train_iter.close()
    ckpt.wait()
    writer.close()
    summary = {
      'final_step': done,
      'best_val_loss': best_val,
      'last_val': last_val,
      'last_train': acc,
      'complete': done >= config.num_steps or early_stopped,
      'early_stopped': early_stopped,
      'steps_this_call': done - start_step,
      'call_s': time.time() - t_call,
    }
    if jax.process_index() == 0:
      metrics_io.plot_curves(os.path.join(workdir, 'metrics.jsonl'), os.path.join(workdir, 'loss_curves.png'))
      atomic_io.write_json_atomic(os.path.join(workdir, 'summary.json'), summary)
    ckpt.close()
    return summary
  except BaseException as e:  # an error or a second Ctrl-C: no background save or writer is left running
    drop_rows_past_the_resume_point(e, [writer])
    close_after_error([ckpt], [bar, train_iter, writer])
    raise
