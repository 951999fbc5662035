"""Settings of the reproduce and ablate pipelines (experiments/lib/pipeline.py), one file for both commands.

  python -m experiments.reproduce --pipeline.task=insertion --pipeline.eval_envs=100
  python -m experiments.ablate --study=chunk_size --pipeline.time_limit_s=540 --pipeline.pretrain_steps=4000

The training config is separate (--config=experiments/configs/paper.py). Fields that are None take the
command's default: workdir runs/<command>/<task>, dataset WORKDIR/data (collected), no step or time
limit, the env's 400-step episodes.
"""

import ml_collections
from ml_collections.config_dict import placeholder

from act_jax import pretrain


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.task = 'transfer_cube'  # transfer_cube or insertion
  c.workdir = placeholder(str)  # pipeline folder (default: runs/<command>/<task>)
  c.stages = 'collect,pretrain,train,eval,report'  # comma-separated, of these (each skipped when done)
  # demos: use this collected dataset instead of WORKDIR/data (e.g. one set of demos for several runs)
  c.dataset = placeholder(str)
  c.num_episodes = 50  # scripted demos to collect (the paper: 50)
  c.collect_envs = 64  # most demos simulated at once
  c.seed = 0  # demo seed (episode i: fold_in(PRNGKey(seed), i))
  c.demo_style = 'scripted'  # or 'human': style-randomised demos (envs_mjx.demo_style)
  # experiments.ablate: training seeds per variant, the models of one multi-model program
  c.seeds = 3
  # training: at most this many steps per call / stop after about this many seconds of the call
  c.max_train_steps = placeholder(int)
  c.time_limit_s = placeholder(float)
  c.progress = True  # tqdm progress bar while training
  # evaluation of the best-validation checkpoint, per mode, on the same start states
  c.eval_envs = 500
  c.eval_modes = 'temporal_agg,open_loop'
  c.eval_seed = 1000  # differs from the demo seed
  c.eval_group_size = 250  # envs per jitted evaluation scan (memory bound)
  c.eval_episode_len = placeholder(int)  # control steps per rollout (default: 400)
  c.ensemble_m = 0.01  # temporal-ensemble decay: weights exp(-m i), i = 0 the oldest (the original)
  c.num_videos = 2  # mp4s of this many successes and failures per mode
  c.video_size = '240x320'
  # sim-supervised backbone pretraining before training (0: off, the paper's random init here)
  c.pretrain_steps = 0
  c.pretrain = pretrain.default_config()  # its steps field is replaced by pretrain_steps
  return c
