"""N independent ACT models trained in one jitted program: a leading model axis under jax.vmap.

``config.num_models = N`` (with ``config.model_overrides``, parsed by act_jax.validate.model_overrides)
trains N models side by side. Parameters, optimiser state, rng keys, the sampled batches and the
validation all carry a leading model axis; the single-model step (act_jax.train.make_model_step) is
vmapped over it, with the per-model values that keep shapes passed as traced scalars (`hp`: kl_weight,
learning rates, CVAE on/off, augmentation, training-subset size). Model i computes what a single run
with its own config computes (``model_configs(config)[i]``, which is what WORKDIR/model_<i>/config.json
records):

- its init key is fold_in(PRNGKey(seed_i), 100) and its step keys fold in from PRNGKey(seed_i), so it
  draws the batches, dropout masks and latents of that single run;
- CVAE off inside a program where other models have it: the graph has the CVAE encoder, the model's
  ``latent_on`` flag sets z = 0 and mu = logvar = 0 (KL exactly 0, no gradient). Its parameters are
  initialised as the single use_cvae=False run initialises them, plus CVAE encoder parameters that it
  never uses (they stay in its checkpoint; inference never runs the CVAE encoder);
- num_train_episodes: each model samples the first n_i training episodes of the same stacked arrays
  (act_jax.data.sample_episode_ids' count), normalised with its own stats (then its qpos / action
  arrays, small, carry the model axis; the images or physics states are shared).

vmap may change the order of floating-point reductions (batched matmuls and convolutions), so model i
agrees with its single run to float tolerance rather than bit for bit (tests/test_multi_model.py).

Layout: WORKDIR/config.json (the run's config, num_models and model_overrides included),
WORKDIR/summary.json (every model's summary), and per model WORKDIR/model_<i>/ with what a single run
writes into its workdir (checkpoints/latest and best, metrics.jsonl, tb/, loss_curves.png, config.json,
norm_stats.json, summary.json). Saves happen at the same steps for every model; a resume restores all N
from the newest step every model has. Early stopping and recorded (hdf5 / LeRobot) datasets are
single-model only.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import tqdm
from jax.sharding import NamedSharding, PartitionSpec as P

from act_jax import atomic_io
from act_jax import backbone as backbone_lib
from act_jax import checkpoint as ckpt_lib
from act_jax import config_compat
from act_jax import convert
from act_jax import data as data_lib
from act_jax import metrics_io
from act_jax import train as train_lib
from act_jax import validate

MODEL_DIR = 'model_{}'
# How one program computes N models (config.multi_impl; see make_multi_train_step). 'auto' is
# AUTO_IMPL[backend]: the implementation `python -m experiments.bench train --num_models=...` measured
# fastest there (BUILD_NOTES, "Multi-model training"); 'vmap' where none was measured.
MULTI_IMPLS = ('auto', 'vmap', 'conv_loop', 'unroll')
AUTO_IMPL = {'cpu': 'conv_loop'}
# override field -> the hp key of act_jax.train.make_model_step that carries it as a traced value
_HP_OF_FIELD = {
  'lr': 'lr',
  'lr_backbone': 'lr_backbone',
  'model.kl_weight': 'kl_weight',
  'model.use_cvae': 'use_cvae',
  'data.augmentation': 'augmentation',
  'data.num_train_episodes': 'num_sampled',
}


def model_dir(workdir: str, i: int) -> str:
  """WORKDIR/model_<i>: model i's folder of a multi-model run."""
  return os.path.join(workdir, MODEL_DIR.format(i))


def _set(config: ml_collections.ConfigDict, dotted: str, value: Any) -> None:
  *parents, leaf = dotted.split('.')
  node = config
  for p in parents:
    node = node[p]
  node[leaf] = value


def _get(config: ml_collections.ConfigDict, dotted: str) -> Any:
  node = config
  for p in dotted.split('.'):
    node = node[p]
  return node


def model_configs(config: ml_collections.ConfigDict) -> list[ml_collections.ConfigDict]:
  """Model i's config: the run's with model i's overrides, num_models 1 and no overrides, i.e. the config
  of the single run that model i equals."""
  out = []
  for values in validate.model_overrides(config):
    c = config.copy_and_resolve_references()
    with c.unlocked():
      for field, v in values.items():
        _set(c, field, v)
      c.num_models = 1
      c.model_overrides = ''
    out.append(c)
  return out


def varying_fields(configs: Sequence[ml_collections.ConfigDict]) -> list[str]:
  """The override fields (besides seed) whose value differs between the models."""
  return [f for f in _HP_OF_FIELD if len({json.dumps(_get(c, f)) for c in configs}) > 1]


def program_config(configs: Sequence[ml_collections.ConfigDict]) -> ml_collections.ConfigDict:
  """The config the shared program is built from: model 0's, with the CVAE encoder in the graph when any
  model uses it (the fields that vary are read from hp, not from here)."""
  c = configs[0].copy_and_resolve_references()
  with c.unlocked():
    c.model.use_cvae = any(bool(x.model.use_cvae) for x in configs)
  return c


def hyper_values(
  configs: Sequence[ml_collections.ConfigDict], num_train: int | None = None
) -> dict[str, np.ndarray]:
  """{hp key: (N,) values} of the fields that vary between the models (act_jax.train.HP_KEYS).
  num_train: training episodes in the stacked arrays (what num_train_episodes=0 stands for)."""
  hp: dict[str, np.ndarray] = {}
  for field in varying_fields(configs):
    key = _HP_OF_FIELD[field]
    vals = [_get(c, field) for c in configs]
    if key == 'use_cvae':
      hp[key] = np.asarray(vals, bool)
    elif key == 'augmentation':
      hp[key] = np.asarray([data_lib.AUGMENTATIONS.index(v) for v in vals], np.int32)
    elif key == 'num_sampled':
      hp[key] = np.asarray([int(v) or int(num_train or 0) for v in vals], np.int32)
    else:
      hp[key] = np.asarray(vals, np.float32)
  return hp


def stack(trees: Sequence[Any]) -> Any:
  """The trees stacked along a new leading model axis (numpy on the host)."""
  return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def unstack(tree: Any, i: int) -> Any:
  """Model i's slice of a stacked tree (host arrays stay arrays, 0-d ones included)."""
  return jax.tree.map(lambda x: np.asarray(x[i]) if isinstance(x, np.ndarray) else x[i], tree)


def model_dirs(workdir: str) -> list[str] | None:
  """The model folders of a multi-model workdir (its config.json has num_models > 1), else None."""
  path = os.path.join(workdir, 'config.json')
  if not os.path.isfile(path):
    return None
  try:
    with open(path) as f:
      n = int(config_compat.upgrade(json.load(f)).num_models or 1)
  except (OSError, ValueError, TypeError, AttributeError):
    return None
  return [model_dir(workdir, i) for i in range(n)] if n > 1 else None


# --------------------------------------------------------------------------- states


def _module_for(model, config: ml_collections.ConfigDict):
  """The model module built for CONFIG's model config (the given module re-configured, or ACT)."""
  return train_lib.default_model(config) if model is None else model.clone(config=config.model)


def _init_batched(config: ml_collections.ConfigDict, model, keys: jax.Array) -> dict:
  """train.init_variables for each key (K, 2), vmapped in one program: leaves (K, ...)."""
  qpos, images, actions, is_pad = train_lib.dummy_inputs(config)

  def init(rng):
    k_p, k_d, k_l = jax.random.split(rng, 3)
    return model.init(
      {'params': k_p, 'dropout': k_d, 'latent': k_l}, qpos, images, actions, is_pad, train=True
    )

  # as train.init_variables: the CPU compiles the random initialisers much faster without LLVM optimisations
  opts = {'xla_backend_optimization_level': 0} if jax.default_backend() == 'cpu' else None
  return dict(jax.jit(jax.vmap(init)).lower(keys).compile(compiler_options=opts)(keys))


def _merge(base: Any, own: Any) -> Any:
  """BASE's nested dict with every leaf that OWN has replaced by OWN's (OWN's paths are a subset)."""
  if not isinstance(base, Mapping):
    return own
  return {k: _merge(v, own[k]) if k in own else v for k, v in base.items()}


def initial_variables(
  configs: Sequence[ml_collections.ConfigDict], prog: ml_collections.ConfigDict, model
) -> list[dict]:
  """Each model's initial variables, as its single run initialises them (create_train_state with key
  fold_in(PRNGKey(seed_i), 100), backbone weights loaded), in the program's layout: a CVAE-off model
  in a program with the CVAE encoder also gets (unused) CVAE parameters, from the same key."""
  keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(int(c.seed)), 100) for c in configs])
  full = jax.device_get(_init_batched(prog, _module_for(model, prog), keys))  # host: slicing compiles nothing
  out = [unstack(full, i) for i in range(len(configs))]
  off = [i for i, c in enumerate(configs) if bool(c.model.use_cvae) != bool(prog.model.use_cvae)]
  if off:
    cfg_off = configs[off[0]]
    own = jax.device_get(_init_batched(cfg_off, _module_for(model, cfg_off), keys[np.asarray(off)]))
    for j, i in enumerate(off):
      out[i] = _merge(out[i], unstack(own, j))
  weights = prog.backbone_weights
  if weights:  # the same file for every model, as each single run loads it
    if not os.path.exists(weights):
      raise ValueError(
        f'config.backbone_weights={weights!r} does not exist; pass the path of a '
        "torchvision ResNet-18 state dict (.pth/.npz) or '' for random init."
      )
    out = [convert.load_backbone_weights(v, weights) for v in out]
  return [jax.device_get(dict(v)) for v in out]


def stacked_state(prog: ml_collections.ConfigDict, variables: Sequence[dict], model) -> train_lib.TrainState:
  """The N models' TrainState, every leaf with a leading model axis (step (N,), fresh AdamW state)."""
  v = jax.tree.map(jnp.asarray, stack(variables))
  params = v.pop('params')
  net = _module_for(model, prog)
  tx = train_lib.make_optimizer(prog, unstack(params, 0))
  return train_lib.TrainState(
    step=jnp.zeros((len(variables),), jnp.int32),
    params=params,
    opt_state=jax.jit(jax.vmap(tx.init))(params),
    model_state=v,
    apply_fn=net.apply,
    tx=tx,
  )


# --------------------------------------------------------------------------- steps


def data_axes(data: data_lib.EpisodeData, per_model: bool) -> data_lib.EpisodeData:
  """vmap in_axes of stacked episode data: normalised arrays per model (axis 0) or shared (None)."""
  ax = 0 if per_model else None
  return data_lib.EpisodeData(qpos=ax, action=ax, lengths=None, action_pad=ax, physics_qpos=None, images=None)


def resolve_impl(impl: str | None) -> str:
  """'vmap', 'conv_loop' or 'unroll' for a config's multi_impl ('auto' or None: AUTO_IMPL of the backend)."""
  impl = impl or 'auto'
  if impl not in MULTI_IMPLS:
    raise ValueError(f'config.multi_impl must be one of {MULTI_IMPLS}, got {impl!r}.')
  return AUTO_IMPL.get(jax.default_backend(), 'vmap') if impl == 'auto' else impl


def map_models(fn: Callable, impl: str, in_axes: Sequence[Any]) -> Callable:
  """FN(*args) applied to every model: vmapped over IN_AXES ('vmap'; 'conv_loop' traced inside
  act_jax.backbone.per_model_convolutions), or for 'unroll' called
  once per model on the model's slices (an in_axes entry None: shared) with the outputs stacked, in
  one program. N is the leading size of the first argument mapped on axis 0."""
  if impl == 'vmap':
    return jax.vmap(fn, in_axes=tuple(in_axes))
  if impl == 'conv_loop':
    vmapped = jax.vmap(fn, in_axes=tuple(in_axes))

    def looped(*args):
      with backbone_lib.per_model_convolutions():  # traced here: convolutions one per model
        return vmapped(*args)

    return looped

  def unrolled(*args):
    parts = [_split_by_axes(a, ax) for a, ax in zip(args, in_axes)]
    n = next(leaf.shape[0] for subs, _, axes in parts for sub, a in zip(subs, axes) if a == 0
             for leaf in jax.tree.leaves(sub))  # fmt: skip
    outs = []
    for i in range(n):
      sliced = [
        treedef.unflatten(
          [sub if a is None else jax.tree.map(lambda x: x[i], sub) for sub, a in zip(subs, axes)]
        )
        for subs, treedef, axes in parts
      ]
      outs.append(fn(*sliced))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *outs)

  return unrolled


def _split_by_axes(tree: Any, axes: Any) -> tuple[list, Any, list]:
  """TREE cut at the structure of AXES (an in_axes entry: None, 0 or a pytree prefix of TREE with those
  leaves): (subtrees, the prefix's treedef, each subtree's axis)."""
  leaves, treedef = jax.tree.flatten(axes, is_leaf=lambda x: x is None)
  return treedef.flatten_up_to(tree), treedef, leaves


def make_multi_train_step(
  prog: ml_collections.ConfigDict,
  hp: dict[str, np.ndarray],
  *,
  per_model_data: bool = False,
  loss_fn: Callable | None = None,
  render_fn: Callable | None = None,
  mesh=None,
  impl: str | None = None,
) -> Callable:
  """`train_step(state, data, rngs) -> (state, metrics)` of N models: make_model_step mapped over the
  leading model axis of the state, the rng keys (N, 2), hp and (per_model_data) the normalised arrays,
  by IMPL (resolve_impl; default prog.multi_impl)."""
  impl = resolve_impl(impl or prog.multi_impl)
  step = train_lib.make_model_step(prog, loss_fn=loss_fn, render_fn=render_fn, mesh=mesh)
  hp_dev = {k: jnp.asarray(v) for k, v in hp.items()}

  def train_step(state, data, rngs):
    axes = data_axes(data, per_model_data) if isinstance(data, data_lib.EpisodeData) else 0
    return map_models(step, impl, (0, axes, 0, 0))(state, data, rngs, hp_dev)

  return train_step


def make_multi_eval_step(
  eval_cfg: ml_collections.ConfigDict,
  hp: dict[str, np.ndarray],
  *,
  per_model_data: bool = False,
  loss_fn: Callable | None = None,
  render_fn: Callable | None = None,
  mesh=None,
  impl: str | None = None,
) -> Callable:
  """`eval_step(state, val_data, rngs, index) -> metrics (N,)`: make_eval_step mapped over the models
  (IMPL as make_multi_train_step's)."""
  impl = resolve_impl(impl or eval_cfg.multi_impl)
  step = train_lib.make_eval_step(eval_cfg, loss_fn=loss_fn, render_fn=render_fn, mesh=mesh)
  hp_dev = {k: jnp.asarray(v) for k, v in hp.items() if k in ('use_cvae', 'kl_weight')}

  def eval_step(state, data, rngs, index):
    axes = data_axes(data, per_model_data)
    return map_models(step, impl, (0, axes, 0, None, 0))(state, data, rngs, index, hp_dev)

  return eval_step


def evaluate(eval_step, state, val_data, num_batches: int, rngs) -> list[dict[str, float]]:
  """Each model's mean validation metrics over num_batches fixed batches (train.evaluate per model)."""
  sums: dict[str, np.ndarray] = {}
  for i in range(num_batches):
    m = jax.device_get(eval_step(state, val_data, rngs, jnp.int32(i)))
    for k, v in m.items():
      sums[k] = sums.get(k, 0.0) + np.asarray(v, np.float64) / num_batches
  n = len(next(iter(sums.values())))
  return [{k: float(v[j]) for k, v in sums.items()} for j in range(n)]


# --------------------------------------------------------------------------- data


def load_data(
  configs: Sequence[ml_collections.ConfigDict], dataset_dir: str, dataset: Any
) -> tuple[list[data_lib.LoadedData], data_lib.EpisodeData, data_lib.EpisodeData, bool]:
  """Each model's LoadedData (one load per distinct num_train_episodes) and the stacked device-ready
  train / validation EpisodeData; the last value says whether the normalised arrays are per model."""
  c0 = configs[0]
  if dataset is None:
    # the readers of recorded and collected data (h5py, av, pyarrow, tensorflow_datasets: about 2 s to
    # import) only when training from disk
    from act_jax import datasets as datasets_lib  # noqa: PLC0415  (heavy, training from disk only)

    if datasets_lib.detect_format(dataset_dir) != 'tfds':
      raise ValueError(
        f'{dataset_dir}: config.num_models > 1 trains on collected (TFDS) datasets, whose episodes stay on '
        'the device; a recorded dataset (hdf5 folder, LeRobot root) is read by host workers per model: '
        'train its models as separate programs (num_models=1).'
      )
    from envs_mjx import dataset as dataset_lib  # noqa: PLC0415  (heavy, training from disk only)

    if not os.path.exists(dataset_dir):
      raise ValueError(f'dataset directory {dataset_dir!r} does not exist; pass --dataset=DIR.')
    dataset = dataset_lib.read_dataset(dataset_dir)  # read once, split and normalised per subset below
  cams = tuple(c0.model.camera_names)
  by_n: dict[int, data_lib.LoadedData] = {}
  for c in configs:
    n = train_lib.num_sampled(c) or 0
    if n not in by_n:
      by_n[n] = data_lib.load_training_data(
        dataset_dir,
        cameras=cams,
        image_size=(c0.data.image_height, c0.data.image_width),
        chunk_size=c0.model.chunk_size,
        seed=c0.data.split_seed,
        train_ratio=c0.data.train_ratio,
        need_images=bool(cams),
        dataset=dataset,
        object_state=bool(c0.data.object_state),
        num_train_episodes=n,
      )
  loaded = [by_n[train_lib.num_sampled(c) or 0] for c in configs]
  per_model = len(by_n) > 1

  def stacked(split: str) -> data_lib.EpisodeData:
    first = getattr(loaded[0], split)
    if not per_model:
      return first
    return first.replace(
      qpos=np.stack([getattr(l, split).qpos for l in loaded]),  # (N, E, T, d)
      action=np.stack([getattr(l, split).action for l in loaded]),  # (N, E, T, 14)
      action_pad=np.stack([getattr(l, split).action_pad for l in loaded]),  # (N, 14)
    )

  return loaded, stacked('train'), stacked('val'), per_model


# --------------------------------------------------------------------------- checkpoints


def _common_latest(ckpts: Sequence[ckpt_lib.Checkpointer], dirs: Sequence[str]) -> int | None:
  """The newest latest step every model has (None when none has one); steps newer than it (a save cut
  short between models) are removed with a warning, so the resumed run saves them again."""
  steps = []
  for ck in ckpts:
    ck.drop_corrupt_latest()
    steps.append(set(ck.latest.all_steps()))
  if not any(steps):
    return None
  common = set.intersection(*steps)
  if not common:
    have = ', '.join(f'{os.path.basename(d)}: {sorted(s) or "none"}' for d, s in zip(dirs, steps))
    raise ValueError(
      f'the models of {os.path.dirname(dirs[0])!r} hold no common latest checkpoint step ({have}); '
      'delete the model folders to start again, or use a new --workdir.'
    )
  step = max(common)
  for ck, s in zip(ckpts, steps):
    newer = sorted(x for x in s if x > step)
    for x in newer:
      shutil.rmtree(ck.step_dir('latest', x))
      print(
        f'warning: removed {ck.step_dir("latest", x)} (not every model reached it); resuming from {step}.'
      )
    if newer:
      ck.latest.reload()
  return step


def check_run_config(workdir: str, config_json: dict) -> None:
  """A workdir with checkpoints resumes only with the same number of models."""
  path = os.path.join(workdir, 'config.json')
  if not os.path.isfile(path):
    return
  with open(path) as f:
    saved = json.load(f)
  was = int(config_compat.upgrade(saved).num_models or 1)
  now = int(config_compat.upgrade(config_json).num_models)
  trained = os.path.isdir(os.path.join(workdir, 'checkpoints')) or any(
    os.path.isdir(os.path.join(model_dir(workdir, i), 'checkpoints')) for i in range(was)
  )
  if was != now and trained:
    raise ValueError(
      f'workdir {workdir!r} holds a run of {was} model(s), not {now}; resume it with '
      f'--config.num_models={was} or use a new --workdir.'
    )


# --------------------------------------------------------------------------- loop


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
  """act_jax.training.train_and_evaluate's loop for config.num_models > 1 (called by it, which checks the
  config, handles Ctrl-C and passes `take_lock`). Returns the run's summary: the fields of a single run
  (over all models: final_step, complete, steps_this_call, call_s; best_val_loss the models' mean) and
  'models', each model's own summary."""
  if config.num_steps <= 0:
    raise ValueError(f'num_steps must be positive, got {config.num_steps}.')
  if max_steps is not None and max_steps <= 0:
    raise ValueError(f'max_steps must be positive, got {max_steps}.')
  t_call = time.time()
  configs = model_configs(config)
  n_models = len(configs)
  prog = program_config(configs)
  loaded, train_np, val_np, per_model_data = load_data(configs, dataset_dir, dataset)
  train_lib.check_state_dim(prog, loaded[0].train.qpos.shape[-1])
  if loaded[0].image_source == 'render' and render_fn is None:
    render_fn = train_lib.make_scene_render_fn(prog, loaded[0].task)
  hp = hyper_values(configs, loaded[0].train.num_episodes)

  mesh = train_lib.make_mesh()
  train_lib.check_batch_divisible(prog, mesh)
  dirs = [model_dir(workdir, i) for i in range(n_models)]
  take_lock(workdir, 'training workdir')  # creates it: the first write, after the input checks
  config_jsons = [train_lib.config_to_json(c) for c in configs]
  run_json = train_lib.config_to_json(config)
  check_run_config(workdir, run_json)
  ckpts = []
  for d, cj in zip(dirs, config_jsons):
    os.makedirs(d, exist_ok=True)
    ck = ckpt_lib.Checkpointer(d)
    ck.check_compatible(cj)
    ckpts.append(ck)
  common = _common_latest(ckpts, dirs)

  variables = initial_variables(configs, prog, model)
  state = stacked_state(prog, variables, model)
  best = [math.inf] * n_models
  last_val: list[dict] = [{} for _ in range(n_models)]
  acc: list[dict] = [{} for _ in range(n_models)]
  host = jax.device_get(state)  # per-model slices are taken on the host (on the device each compiles)
  if common is not None:
    trees = []
    for i, (ck, l) in enumerate(zip(ckpts, loaded)):
      restored, meta = ck.restore(unstack(host, i), 'latest', common)
      trees.append(restored.checkpoint_tree())
      best[i] = float(meta.get('best_val_loss', math.inf))
      last_val[i] = dict(meta.get('last_val') or {})
      acc[i] = dict(meta.get('last_train') or {})
      saved_stats = data_lib.NormStats.from_dict(meta['norm_stats'])
      if not all(
        np.allclose(getattr(saved_stats, f), getattr(l.stats, f), atol=1e-6)
        for f in ('qpos_mean', 'qpos_std', 'action_mean', 'action_std')
      ):
        raise ValueError(
          f'{dirs[i]!r} was trained on a dataset with other normalisation stats than --dataset; use the '
          'same dataset to resume or a new --workdir.'
        )
    state = state.replace_from_tree(stack(trees))
  elif int(prog.backbone_bn_calibration) > 0 and not prog.backbone_weights:
    trees = []
    for i, (c, l) in enumerate(zip(configs, loaded)):  # each model as its single run calibrates
      own = train_lib.state_from_variables(c, variables[i], _module_for(model, c))
      key = jax.random.fold_in(jax.random.PRNGKey(int(c.seed)), train_lib._CALIBRATE)  # pylint: disable=protected-access
      cal = train_lib.calibrate_backbone(c, own, l.train, render_fn, key)
      trees.append(dict(unstack(host, i).checkpoint_tree(), model_state=jax.device_get(cal.model_state)))
    state = state.replace_from_tree(stack(trees))
  start_step = int(np.asarray(state.step)[0])
  for d, l, cj in zip(dirs, loaded, config_jsons):
    l.stats.save(os.path.join(d, 'norm_stats.json'))
    atomic_io.write_json_atomic(os.path.join(d, 'config.json'), cj)
  atomic_io.write_json_atomic(os.path.join(workdir, 'config.json'), run_json)

  state = train_lib.replicate(state, mesh)
  train_data = data_lib.put_replicated(train_np, NamedSharding(mesh, P()))
  val_data = data_lib.put_replicated(val_np, NamedSharding(mesh, P()))
  rngs = train_lib.replicate(jnp.stack([jax.random.PRNGKey(int(c.seed)) for c in configs]), mesh)
  val_rngs = jax.vmap(lambda r: jax.random.fold_in(r, train_lib._VAL))(rngs)  # pylint: disable=protected-access
  train_step = train_lib.jit_train_step(
    make_multi_train_step(
      prog, hp, per_model_data=per_model_data, loss_fn=loss_fn, render_fn=render_fn, mesh=mesh
    ),
    mesh,
  )
  eval_cfg = prog.copy_and_resolve_references()
  with eval_cfg.unlocked():
    eval_cfg.data.episode_sampling = 'epoch'
    eval_cfg.batch_size = prog.val_batch_size
  rep = NamedSharding(mesh, P())
  eval_step = jax.jit(
    make_multi_eval_step(
      eval_cfg, hp, per_model_data=per_model_data, loss_fn=loss_fn, render_fn=render_fn, mesh=mesh
    ),
    in_shardings=(rep, rep, rep, rep),
    out_shardings=rep,
  )
  writers = [
    metrics_io.MetricsWriter(d, resume_step=start_step, tensorboard=config.tensorboard) for d in dirs
  ]
  if jax.process_index() == 0:
    varying = ', '.join(f'{f}={[_get(c, f) for c in configs]}' for f in varying_fields(configs))
    print(
      f'act-jax train: {n_models} models in one program ({train_lib.count_params(unstack(host.params, 0)):,} '
      f'params each; seeds {[int(c.seed) for c in configs]}{"; " + varying if varying else ""}), '
      f'{len(loaded[0].train_ids)} train / {len(loaded[0].val_ids)} val episodes, images: '
      f'{loaded[0].image_source}, devices: {mesh.devices.size} x {jax.devices()[0].device_kind}, '
      f'start step {start_step}',
      flush=True,
    )
    if start_step < config.num_steps:
      print(
        'compiling the train step first (on a CPU minutes, on a GPU about a minute; a rerun loads it '
        "from the compilation cache); the step rate and ETA count this call's steps only",
        flush=True,
      )
  bar = None
  if progress and jax.process_index() == 0:
    bar = tqdm.tqdm(total=config.num_steps, initial=start_step, dynamic_ncols=True, unit='step')

  metas = [
    {
      'norm_stats': l.stats.to_dict(),
      'config': cj,
      'task': l.task,
      'train_episodes': l.sampled_ids.tolist(),
      'val_episodes': l.val_ids.tolist(),
      'model_index': i,
      'num_models': n_models,
    }
    for i, (l, cj) in enumerate(zip(loaded, config_jsons))
  ]

  def progress_meta(i: int, done: int, **extra) -> dict:
    return dict(
      metas[i],
      step=done,
      best_val_loss=best[i],
      stale_validations=0,
      last_val=last_val[i],
      last_train=acc[i],
      **extra,
    )

  def save_latest(done: int) -> None:
    host = jax.device_get(state)
    for i, ck in enumerate(ckpts):
      ck.save_latest(done, unstack(host, i), progress_meta(i, done))

  end_step = config.num_steps if max_steps is None else min(config.num_steps, start_step + max_steps)
  saved_at = start_step
  acc_dev, n_acc, t_last = None, 0, time.time()
  try:
    for step in range(start_step, end_step):
      state, metrics = train_step(state, train_data, rngs)
      for ck in ckpts:  # a save that failed in the background stops training here, at the first one
        ck.check_saves()
      acc_dev = metrics if acc_dev is None else jax.tree.map(jnp.add, acc_dev, metrics)
      n_acc += 1
      done = step + 1
      if done % config.log_every == 0 or done == config.num_steps:
        host = jax.device_get(acc_dev)
        acc = [{k: float(v[i]) / n_acc for k, v in host.items()} for i in range(n_models)]
        now = time.time()
        rate = n_acc / max(now - t_last, 1e-9)
        acc_dev, n_acc, t_last = None, 0, now
        for ck in ckpts:  # no row past a failed save: a save still being written (rare by now) is waited for
          ck.wait()
        for i, a in enumerate(acc):
          if not np.isfinite(a['loss']):
            raise train_lib.NonFiniteLossError(
              f'model {i} ({dirs[i]}): {train_lib.train_loss_message(a["loss"], done, loaded[i], False)}'
            )
          writers[i].write(done, {**{f'train/{k}': v for k, v in a.items()}, 'train/steps_per_s': rate})
        if bar is not None:
          bar.set_postfix(loss=f'{np.mean([a["loss"] for a in acc]):.4f} (mean)', refresh=False)
      if done % config.eval_every == 0 or done == config.num_steps:
        last_val = evaluate(eval_step, state, val_data, prog.num_val_batches, val_rngs)
        for i, v in enumerate(last_val):  # before anything is written or saved for this step
          if not np.isfinite(v['loss']):
            raise train_lib.NonFiniteLossError(
              f'model {i} ({dirs[i]}): {train_lib.val_loss_message(v["loss"], done, loaded[i], False)}'
            )
        improved = []
        for i, v in enumerate(last_val):
          writers[i].write(done, {f'val/{k}': x for k, x in v.items()})
          improved.append(v['loss'] < best[i])
          if improved[i]:
            best[i] = v['loss']
        if any(improved):
          host = jax.device_get(state)
          for i, ck in enumerate(ckpts):
            if improved[i]:
              ck.save_best(done, unstack(host, i), progress_meta(i, done, val_loss=last_val[i]['loss']))
      if done % config.checkpoint_every == 0 or done == config.num_steps:
        save_latest(done)
        saved_at = done
      if bar is not None:
        bar.update(1)
      if (
        time_limit_s is not None and time.time() - t_call > time_limit_s
      ) or train_lib.STOP_REQUESTED.is_set():
        break
    done = int(np.asarray(jax.device_get(state.step))[0])
    if saved_at < done < config.num_steps:  # stopped between checkpoints: save so that a rerun continues here
      save_latest(done)
    if bar is not None:
      bar.close()
    for ck in ckpts:
      ck.wait()
    for w in writers:
      w.close()
  except BaseException as e:  # an error or a second Ctrl-C: no background save or writer is left running
    train_lib.drop_rows_past_the_resume_point(e, writers)
    train_lib.close_after_error(ckpts, [bar, *writers])
    raise
  complete = done >= config.num_steps
  summaries = []
  for i, d in enumerate(dirs):
    s = {
      'final_step': done,
      'best_val_loss': best[i],
      'last_val': last_val[i],
      'last_train': acc[i],
      'complete': complete,
      'early_stopped': False,
      'steps_this_call': done - start_step,
      'call_s': time.time() - t_call,
    }
    summaries.append(s)
    if jax.process_index() == 0:
      metrics_io.plot_curves(os.path.join(d, 'metrics.jsonl'), os.path.join(d, 'loss_curves.png'))
      atomic_io.write_json_atomic(os.path.join(d, 'summary.json'), s)
  summary = {
    'final_step': done,
    'best_val_loss': float(np.mean(best)),
    'complete': complete,
    'early_stopped': False,
    'steps_this_call': done - start_step,
    'call_s': time.time() - t_call,
    'num_models': n_models,
    'models': summaries,
  }
  if jax.process_index() == 0:
    atomic_io.write_json_atomic(os.path.join(workdir, 'summary.json'), summary)
  for ck in ckpts:
    ck.close()
  return summary
