"""Paper hyperparameters (tonyzhaozh/act imitate_episodes.py, sim tasks): the default config.

batch 8, lr 1e-5 (backbone 1e-5), weight decay 1e-4, KL weight 10, chunk 100, hidden 512,
top camera 480x640. The KL weight (10) and the compute dtype
(--config.model.dtype=bfloat16; parameters stay float32) live in the model config. The original trains 2000 epochs of 40 episodes at batch 8 (10,000
steps) and validates every epoch; here validation runs every `eval_every` steps.
"""

import ml_collections

from act_jax import model as model_lib


def training_config(model: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Everything but the model, at the paper's values, around the given model config."""
  c = ml_collections.ConfigDict()
  c.model = model
  c.data = ml_collections.ConfigDict()
  c.data.image_height = 480
  c.data.image_width = 640
  c.data.train_ratio = 0.8
  c.data.split_seed = 0
  c.data.episode_sampling = 'epoch'  # 'epoch' (every episode once per epoch) | 'uniform'
  c.data.action_offset = 0  # 0: sim data (actions from t); 1: the original's real-robot hack
  c.data.augmentation = 'none'  # 'none' | 'crop_resize' | 'brightness'
  # Diagnostic, not the paper: append every object's true position (x, y, z from the physics state)
  # to the qpos observation, to measure what perfect localisation would give (set model.state_dim to
  # 14 + 3 per object; with model.camera_names=() the policy is state-only). See BUILD_NOTES, "Known issues".
  c.data.object_state = False
  # Recorded datasets (hdf5 folders, LeRobot roots) are read on the host by act_jax.input_pipeline:
  # worker processes (-1: every core but one, up to 16, none below 4 cores; 0: in the training
  # process), read threads per worker, batches buffered per worker.
  c.data.loader_workers = -1
  c.data.loader_threads = 2
  c.data.loader_prefetch = 4
  # Train on the first n episodes of the training split only (0 = all), normalised with their stats;
  # the arrays keep every episode, so models with other n can share one program (num_models).
  c.data.num_train_episodes = 0
  c.seed = 0
  # PRNG implementation of the dropout masks: 'threefry' (JAX's default, the stream of earlier runs) |
  # 'rbg' | 'unsafe_rbg' (XLA's RngBitGenerator: cheaper bits on GPU, another stream; see
  # act_jax.train.dropout_key). Derived from the same per-step key, so resuming replays the same masks.
  c.dropout_rng_impl = 'threefry'
  # torchvision ResNet-18 state dict to start the backbone from ('' = random init). The original uses
  # torchvision's ImageNet weights; nothing here downloads them: pass a file you have.
  c.backbone_weights = ''
  # Without weights: set the frozen batch-norm statistics from this many training frames (one
  # inference pass) instead of the identity; 0 = identity (torchvision's random init as it is).
  c.backbone_bn_calibration = 0
  # First trained backbone stage: 'stem' = all of it, as ACT does (DETR's freezing of conv1 and layer1
  # is commented out in ACT's backbone.py); 'layer2' = DETR's choice; 'none' = frozen.
  c.backbone_train_from = 'stem'
  c.batch_size = 8
  c.val_batch_size = 8
  c.num_steps = 10_000
  c.lr = 1e-5
  c.lr_backbone = 1e-5
  c.weight_decay = 1e-4
  c.grad_clip_norm = 0.0  # 0 = off (the original does not clip)
  c.log_every = 50
  c.eval_every = 500
  # 8 x 8 = 64 fixed (episode, t) samples over the 10 validation episodes: the best-checkpoint choice
  # rests on 64 samples, not on one noisy batch (the original: 10 fresh samples every epoch).
  c.num_val_batches = 8
  # Stop once this many validations in a row did not improve the best (0 = off: the original trains a
  # fixed number of epochs and keeps the best checkpoint, which is what evaluation loads).
  c.early_stop_patience = 0
  c.checkpoint_every = 500
  c.tensorboard = True
  # Train N independent models in one jitted program (act_jax.multi_model), each in WORKDIR/model_<i>/;
  # 1 = one model in WORKDIR itself. model_overrides: per-model values of fields that keep the arrays'
  # shapes, 'KEY=V0,V1,...;KEY=...' (seed, lr, lr_backbone, kl_weight, use_cvae, augmentation,
  # num_train_episodes; seeds default to seed + i). See act_jax.validate.model_overrides.
  c.num_models = 1
  c.model_overrides = ''
  # How one program computes N models (act_jax.multi_model.MULTI_IMPLS): 'vmap' (every op batched over
  # the models; a convolution becomes one grouped convolution), 'conv_loop' (vmap, but one plain
  # convolution per model), 'unroll' (N copies of the one-model step in one program), or 'auto' (the
  # one `bench train --num_models` measured fastest on the backend: multi_model.AUTO_IMPL).
  c.multi_impl = 'auto'
  return c


def get_config() -> ml_collections.ConfigDict:
  return training_config(model_lib.default_config())
