"""Multi-model training (act_jax.multi_model): N models in one vmapped program, each equal to its own
single-model run; the per-model overrides; the evaluation of a multi-model workdir; bench train's rows."""

import json
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from act_jax import backbone as backbone_lib
from act_jax import checkpoint as ckpt_lib
from act_jax import data as data_lib
from act_jax import evaluate, multi_model, validate
from act_jax import policy as policy_lib
from act_jax import train as train_lib
from act_jax import training
from envs_mjx import collect, registry
from experiments.lib import checkpoint_eval, cli, multi_eval
from experiments import eval as eval_cli
from experiments.bench import train as bench_train
from experiments.configs import tiny
from tests.test_evaluate import _ToyEnv, _toy_policy
from tests.test_train import FakeDataset, make_episodes, tiny_config, tiny_loss

# vmap batches the models' matmuls and convolutions, which may sum in another order than one model's:
# model i equals its single run to float32 rounding, not bit for bit (measured: <= 3e-8 absolute on
# parameters of order 0.1-1 after 10 steps of the stand-in; see the notes for the tiny config).
RTOL, ATOL = 1e-5, 1e-6

ALL_OVERRIDES = (
  'seed=0,1;kl_weight=1,0.5;use_cvae=on,off;lr=1e-3,5e-4;augmentation=none,brightness;num_train_episodes=0,3'
)


class LatentTinyACT(nn.Module):
  """tests.test_train's stand-in with ACT's `latent_on` switch (CVAE off inside a CVAE graph)."""

  config: ml_collections.ConfigDict

  @nn.compact
  def __call__(self, qpos, images, actions=None, is_pad=None, *, train, latent_on=None):
    cfg = self.config
    b, n, h, w, _ = images.shape
    feat = nn.Conv(4, (3, 3), strides=(2, 2), name='backbone')(images.reshape(b * n, h, w, 3))
    feat = backbone_lib.FrozenBatchNorm(name='backbone_bn')(feat)
    feat = feat.mean((1, 2)).reshape(b, n * 4)  # (B, N*4)
    mu = logvar = None
    if cfg.use_cvae and actions is not None:
      keep = (~is_pad)[..., None].astype(actions.dtype)
      hid = nn.relu(
        nn.Dense(32, name='cvae_enc')(jnp.concatenate([qpos, (actions * keep).reshape(b, -1)], -1))
      )
      ml = nn.Dense(2 * cfg.latent_dim, name='cvae_out')(hid)
      mu, logvar = ml[:, : cfg.latent_dim], ml[:, cfg.latent_dim :]
      z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(self.make_rng('latent'), mu.shape)
      if latent_on is not None:
        z = jnp.where(latent_on, z, 0.0)
        mu, logvar = jnp.where(latent_on, mu, 0.0), jnp.where(latent_on, logvar, 0.0)
    else:
      z = jnp.zeros((b, cfg.latent_dim))
    x = nn.relu(nn.Dense(cfg.hidden_dim, name='trunk')(jnp.concatenate([qpos, feat, z], -1)))
    x = nn.Dropout(cfg.dropout, deterministic=not train)(x)
    a = nn.Dense(cfg.chunk_size * 14, name='head')(x).reshape(b, cfg.chunk_size, 14)
    return a, (mu, logvar)


def multi_config(n=2, overrides=ALL_OVERRIDES, **kw):
  c = tiny_config(**kw)
  c.num_models = n
  c.model_overrides = overrides
  return c


def assert_params_close(a, b, rtol=RTOL, atol=ATOL):
  """Every parameter of B (a single run) is in A (a model of a multi-model run) and close to it."""
  flat = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(a)[0]}
  for path, vb in jax.tree_util.tree_flatten_with_path(b)[0]:
    np.testing.assert_allclose(np.asarray(flat[jax.tree_util.keystr(path)]), np.asarray(vb), rtol, atol)


def rows(workdir):
  with open(os.path.join(workdir, 'metrics.jsonl')) as f:
    return [json.loads(l) for l in f]


# --------------------------------------------------------------------------- config


def test_model_overrides_give_each_model_its_single_run_config():
  c = multi_config(
    3,
    'seed=4,5,6;kl_weight=10,1,0;cvae=on,off,on;lr=1e-3,1e-4,0;lr_backbone=1e-5,2e-5,3e-5;'
    'augmentation=none,brightness,crop_resize;data.num_train_episodes=0,2,3',
  )
  cs = multi_model.model_configs(c)
  assert [x.seed for x in cs] == [4, 5, 6]
  assert [x.model.kl_weight for x in cs] == [10.0, 1.0, 0.0]
  assert [x.model.use_cvae for x in cs] == [True, False, True]
  assert [x.lr for x in cs] == [1e-3, 1e-4, 0.0] and [x.lr_backbone for x in cs] == [1e-5, 2e-5, 3e-5]
  assert [x.data.augmentation for x in cs] == ['none', 'brightness', 'crop_resize']
  assert [x.data.num_train_episodes for x in cs] == [0, 2, 3]
  assert all(x.num_models == 1 and x.model_overrides == '' for x in cs)
  assert c.num_models == 3 and c.seed == 0  # the run's config is not changed
  prog = multi_model.program_config(cs)
  assert prog.model.use_cvae  # the CVAE encoder is in the graph when any model uses it
  hp = multi_model.hyper_values(cs, num_train=5)
  assert sorted(hp) == ['augmentation', 'kl_weight', 'lr', 'lr_backbone', 'num_sampled', 'use_cvae']
  assert hp['num_sampled'].tolist() == [5, 2, 3] and hp['augmentation'].tolist() == [0, 2, 1]
  # without overrides: seeds seed + i, and nothing else varies (no traced values in the program)
  plain = multi_model.model_configs(multi_config(3, '', seed=7))
  assert [x.seed for x in plain] == [7, 8, 9] and multi_model.hyper_values(plain) == {}
  assert validate.model_overrides(tiny_config()) == [{}]


@pytest.mark.parametrize(
  'n, overrides, match',
  [
    (2, 'model.chunk_size=5,10', 'model.chunk_size changes the shapes.*run separate programs'),
    (2, 'data.image_height=8,16', 'data.image_height changes the shapes.*separate programs'),
    (2, 'model.camera_names=top,left', 'camera_names changes the shapes'),
    (2, 'batch_size=8,16', 'batch_size changes the shapes'),
    (2, 'weight_decay=0,1', "'weight_decay' is not a per-model field"),
    (3, 'kl_weight=1,2', '2 value.*num_models=3; give one per model'),
    (2, 'seed=1,2;seed=3,4', 'gives seed twice'),
    (2, 'use_cvae=maybe,on', 'use_cvae takes true/false'),
    (2, 'augmentation=none,blur', 'augmentation takes none'),
    (2, 'lr=-1,1', 'lr takes numbers >= 0'),
    (2, 'seed', 'is not KEY=V0,V1'),
    (1, 'seed=1', 'needs config.num_models > 1'),
    (0, '', 'num_models must be an integer >= 1'),
  ],
)
def test_bad_overrides_are_refused_before_anything_is_written(tmp_path, n, overrides, match):
  config = multi_config(n, overrides)
  wd = str(tmp_path / 'wd')
  with pytest.raises(ValueError, match=match):
    training.train_and_evaluate(config, '', wd, dataset=FakeDataset(make_episodes()), progress=False)
  assert not os.path.exists(wd)


def test_early_stopping_is_refused_for_several_models():
  with pytest.raises(ValueError, match='early_stop_patience > 0 with config.num_models=2'):
    validate.train_config(multi_config(2, '', early_stop_patience=3))


def test_subset_sampling_draws_the_first_episodes_and_the_whole_set_is_unchanged():
  rng = jax.random.PRNGKey(3)
  for mode in ('epoch', 'uniform'):
    whole = [data_lib.sample_episode_ids(rng, s, 4, 7, mode) for s in range(6)]
    same = [data_lib.sample_episode_ids(rng, s, 4, 7, mode, count=jnp.int32(7)) for s in range(6)]
    np.testing.assert_array_equal(np.stack(whole), np.stack(same))
    sub = np.concatenate([data_lib.sample_episode_ids(rng, s, 3, 7, mode, count=3) for s in range(6)])
    assert sub.min() >= 0 and sub.max() <= 2
    if mode == 'epoch':  # every epoch visits each of the 3 episodes once
      assert all(sorted(sub[i : i + 3]) == [0, 1, 2] for i in range(0, len(sub), 3))


# --------------------------------------------------------------------------- training


def test_vmapped_steps_equal_each_models_single_steps():
  """Every override at once, 2 train steps: model 1 of the vmapped program (init included; CVAE off beside
  a CVAE model, 3 of 6 episodes, brightness, its own lr and KL weight) against its config trained alone
  with make_train_step (the validation step: the integration test below, through the loop)."""
  config = multi_config()
  configs = multi_model.model_configs(config)
  loaded, train_data, _, per_model = multi_model.load_data(configs, '', FakeDataset(make_episodes(n=8)))
  assert per_model  # the two subsets have their own normalisation stats
  prog = multi_model.program_config(configs)
  hp = multi_model.hyper_values(configs, loaded[0].train.num_episodes)
  state = multi_model.stacked_state(
    prog, multi_model.initial_variables(configs, prog, LatentTinyACT(prog.model)), LatentTinyACT(prog.model)
  )
  step = jax.jit(multi_model.make_multi_train_step(prog, hp, per_model_data=True, loss_fn=tiny_loss))
  rngs = jnp.stack([jax.random.PRNGKey(c.seed) for c in configs])
  train_dev = data_lib.put_replicated(train_data)
  metrics = []
  for _ in range(2):
    state, m = step(state, train_dev, rngs)
    metrics.append(m)
  # model 1 has every non-default value (model 0, seed 0 and defaults: the integration tests)
  c = configs[1]
  rng = jax.random.PRNGKey(c.seed)
  alone = train_lib.create_train_state(c, jax.random.fold_in(rng, 100), LatentTinyACT(c.model))
  one = jax.jit(train_lib.make_train_step(c, loss_fn=tiny_loss))
  data_1 = data_lib.put_replicated(loaded[1].train)
  for t in range(2):
    alone, m = one(alone, data_1, rng)
    for k, v in m.items():
      np.testing.assert_allclose(metrics[t][k][1], v, rtol=RTOL, atol=ATOL, err_msg=f'{k} step {t}')
  assert_params_close(unstack_params(state, 1), alone.params)
  assert float(metrics[0]['kl'][1]) == 0.0 and float(metrics[0]['kl'][0]) > 0  # model 1: CVAE off


def unstack_params(state, i):
  return jax.tree.map(lambda x: x[i], state.params)


@pytest.mark.integration
def test_two_models_equal_their_single_runs_across_a_resume(tmp_path):
  """Every override at once; the multi-model run is paused after 4 of 8 steps and resumed. Model i's
  parameters, validation losses and best step equal those of a single run with model i's config."""
  ds = FakeDataset(make_episodes(n=8))
  config = multi_config(num_steps=8, log_every=4, eval_every=4, checkpoint_every=4, num_val_batches=2)
  kw = dict(model=LatentTinyACT(config.model), loss_fn=tiny_loss, dataset=ds, progress=False)
  wd = str(tmp_path / 'multi')
  first = training.train_and_evaluate(config, '', wd, max_steps=4, **kw)
  assert first['final_step'] == 4 and not first['complete']
  done = training.train_and_evaluate(config, '', wd, **kw)
  assert done['complete'] and done['steps_this_call'] == 4 and len(done['models']) == 2
  assert json.load(open(os.path.join(wd, 'config.json')))['num_models'] == 2
  for i, c in enumerate(multi_model.model_configs(config)):
    md = multi_model.model_dir(wd, i)
    for f in ('metrics.jsonl', 'loss_curves.png', 'config.json', 'norm_stats.json', 'summary.json'):
      assert os.path.exists(os.path.join(md, f)), f
    assert json.load(open(os.path.join(md, 'config.json')))['seed'] == i
    single = str(tmp_path / f'single{i}')
    s = training.train_and_evaluate(c, '', single, **dict(kw, model=LatentTinyACT(c.model)))
    a, b = ckpt_lib.load_checkpoint(md, 'latest'), ckpt_lib.load_checkpoint(single, 'latest')
    assert a['step'] == b['step'] == 8
    assert_params_close(a['params'], b['params'])
    assert a['meta']['train_episodes'] == b['meta']['train_episodes']
    assert a['norm_stats'].to_dict() == b['norm_stats'].to_dict()
    val_a = [(r['step'], r['val/loss']) for r in rows(md) if 'val/loss' in r]
    val_b = [(r['step'], r['val/loss']) for r in rows(single) if 'val/loss' in r]
    assert [v[0] for v in val_a] == [v[0] for v in val_b] == [4, 8]
    np.testing.assert_allclose([v[1] for v in val_a], [v[1] for v in val_b], rtol=RTOL)
    assert os.listdir(os.path.join(md, 'checkpoints', 'best')) == os.listdir(
      os.path.join(single, 'checkpoints', 'best')
    )
    assert done['models'][i]['best_val_loss'] == pytest.approx(s['best_val_loss'], rel=RTOL)
  assert len(a['meta']['train_episodes']) == 3  # model 1 trained on 3 of the 6 training episodes
  # a workdir of 2 models resumes only as 2 models
  with pytest.raises(ValueError, match='holds a run of 2 model'):
    training.train_and_evaluate(multi_config(3, '', num_steps=8), '', wd, **kw)


@pytest.mark.integration  # 22 s on the 2-core box (load ~4.5), most of it compiling
def test_paused_and_resumed_run_equals_the_uninterrupted_one(tmp_path):
  """The loop's checkpoints: 2 models (seeds 0, 1) paused after 1 of 2 steps and resumed end bit for bit
  where the uninterrupted 2-model run ends (same program); each model folder is a single run's workdir."""
  ds = FakeDataset(make_episodes())
  config = multi_config(2, '', num_steps=2, log_every=1, eval_every=1, checkpoint_every=1, num_val_batches=1)
  config.tensorboard = False
  kw = dict(model=LatentTinyACT(config.model), loss_fn=tiny_loss, dataset=ds, progress=False)
  wd, whole = str(tmp_path / 'paused'), str(tmp_path / 'whole')
  assert training.train_and_evaluate(config, '', wd, max_steps=1, **kw)['final_step'] == 1
  done = training.train_and_evaluate(config, '', wd, **kw)
  assert done['complete'] and done['steps_this_call'] == 1 and len(done['models']) == 2
  training.train_and_evaluate(config, '', whole, **kw)
  assert json.load(open(os.path.join(wd, 'config.json')))['num_models'] == 2
  for i in range(2):
    md = multi_model.model_dir(wd, i)
    for f in ('metrics.jsonl', 'loss_curves.png', 'config.json', 'norm_stats.json', 'summary.json'):
      assert os.path.exists(os.path.join(md, f)), f
    assert sorted(os.listdir(os.path.join(md, 'checkpoints', 'latest'))) == ['1', '2']
    a = ckpt_lib.load_checkpoint(md, 'latest')
    b = ckpt_lib.load_checkpoint(multi_model.model_dir(whole, i), 'latest')
    assert a['step'] == b['step'] == 2 and a['config']['seed'] == b['config']['seed'] == i
    jax.tree.map(np.testing.assert_array_equal, a['params'], b['params'])
    timeless = [  # the rows without the wall-clock rate
      [{k: v for k, v in r.items() if 'steps_per_s' not in k} for r in rows(x)]
      for x in (md, multi_model.model_dir(whole, i))
    ]
    assert timeless[0] == timeless[1] and any('val/loss' in r for r in timeless[0])
  assert not np.allclose(
    np.asarray(ckpt_lib.load_checkpoint(multi_model.model_dir(wd, 0))['params']['head']['kernel']),
    np.asarray(ckpt_lib.load_checkpoint(multi_model.model_dir(wd, 1))['params']['head']['kernel']),
  )  # two different models
  with pytest.raises(ValueError, match='holds a run of 2 model'):  # not as 3 models, nor as one in place
    training.train_and_evaluate(multi_config(3, '', num_steps=2), '', wd, **kw)
  with pytest.raises(ValueError, match='holds a run of 2 model'):
    training.train_and_evaluate(tiny_config(num_steps=2), '', wd, **kw)


def check_fifty_step_agreement(rows_multi, rows_single, params_multi, params_single, lr):
  """Model i of the 50-step tiny-config run against its single run (metrics rows logged at 25 and 50).

  The first 25 steps (their mean training loss) and the validation after them agree to float rounding;
  then the runs drift apart slowly: AdamW normalises each gradient component, so where a component is
  near 0, a rounding-level difference (vmap turns the per-model convolutions into one grouped
  convolution, summed in another order) moves a parameter by up to ~lr per step. Measured at step 50
  (CPU): training loss <= 8e-4 and validation loss <= 2e-3 relative, parameters <= 2.9e-3 = 29 lr
  absolute (layer4 kernels), 1.1 lr on average."""
  train_a, train_b = [[r['train/loss'] for r in x if 'train/loss' in r] for x in (rows_multi, rows_single)]
  val_a, val_b = [[r['val/loss'] for r in x if 'val/loss' in r] for x in (rows_multi, rows_single)]
  assert len(train_a) == len(train_b) == len(val_a) == len(val_b) == 2
  np.testing.assert_allclose(train_a[0], train_b[0], rtol=1e-5)  # measured <= 2e-6
  np.testing.assert_allclose(val_a[0], val_b[0], rtol=2e-4)  # measured <= 5e-5
  np.testing.assert_allclose(train_a[1], train_b[1], rtol=1e-2)
  np.testing.assert_allclose(val_a[1], val_b[1], rtol=1e-2)
  assert_params_close(params_multi, params_single, rtol=0, atol=50 * lr)
  flat = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(params_multi)[0]}
  diffs = [
    np.abs(np.asarray(flat[jax.tree_util.keystr(p)]) - np.asarray(v)).ravel()
    for p, v in jax.tree_util.tree_flatten_with_path(params_single)[0]
  ]
  assert np.concatenate(diffs).mean() < 2 * lr


@pytest.mark.integration
def test_tiny_config_fifty_steps_equal_single_runs(tmp_path, native_demos):
  """experiments/configs/tiny.py (ACT, ResNet-18, rendered 64x80 top camera) on 6 C-engine demos: 2 models
  with other seeds, KL weights and CVAE on/off, 50 steps paused at 25, against the 2 single runs."""
  batch = native_demos('transfer_cube', 6)
  ds = FakeDataset(collect.split_episodes(batch, 'transfer_cube', 0, 0))
  config = tiny.get_config()
  config.num_steps, config.log_every, config.eval_every, config.checkpoint_every = 50, 25, 25, 25
  config.num_val_batches = 1
  config.num_models = 2
  config.model_overrides = 'seed=0,1;kl_weight=10,1;use_cvae=on,off'
  wd = str(tmp_path / 'multi')
  training.train_and_evaluate(config, '', wd, dataset=ds, progress=False, max_steps=25)
  training.train_and_evaluate(config, '', wd, dataset=ds, progress=False)
  for i, c in enumerate(multi_model.model_configs(config)):
    single = str(tmp_path / f'single{i}')
    training.train_and_evaluate(c, '', single, dataset=ds, progress=False)
    a = ckpt_lib.load_checkpoint(multi_model.model_dir(wd, i), 'latest')
    b = ckpt_lib.load_checkpoint(single, 'latest')
    assert a['step'] == b['step'] == 50
    ra, rb = rows(multi_model.model_dir(wd, i)), rows(single)
    check_fifty_step_agreement(ra, rb, a['params'], b['params'], config.lr)
  # the CVAE-off model's checkpoint (with the unused CVAE encoder parameters) loads as a policy
  pol = policy_lib.load_policy(multi_model.model_dir(wd, 1), which='latest')
  assert not pol.config.model.use_cvae
  chunk = pol({'qpos': jnp.zeros((2, 14)), 'images': jnp.zeros((2, 1, 64, 80, 3), jnp.uint8)})
  assert chunk.shape == (2, 20, 14) and bool(jnp.isfinite(chunk).all())


# --------------------------------------------------------------------------- evaluation


@pytest.fixture(scope='module')
def two_model_workdir(tmp_path_factory, write_tiny_checkpoint):
  """A multi-model workdir of two untrained state-only tiny ACT checkpoints (seeds 0 and 1)."""
  wd = tmp_path_factory.mktemp('two_models')
  for i in range(2):
    write_tiny_checkpoint(multi_model.model_dir(str(wd), i), camera_names=(), seed=i)
  config = tiny_config()
  config.num_models = 2
  with open(os.path.join(wd, 'config.json'), 'w') as f:
    json.dump(train_lib.config_to_json(config), f)
  return str(wd)


@pytest.mark.parametrize('impl', ['vmap', 'unroll'])
def test_stacked_policy_on_interleaved_envs_equals_each_model_alone_toy(impl):
  """multi_eval's layout on the toy env: 3 policies (another gain each) mapped (IMPL) over 4 starts
  repeated per model (groups of 2 starts x 3 models, the last padded) act as each policy alone."""
  env, k, n, starts = _ToyEnv(), 5, 3, 4
  pol = lambda w, obs: _toy_policy({'k': k, 'w': w}, obs)
  gains = jnp.asarray([0.2, -0.4, 0.7], jnp.float32)
  keys = evaluate.env_keys(3, starts)
  res = evaluate.evaluate(
    env,
    multi_eval.stacked_policy(pol, n, impl),
    gains,
    chunk_size=k,
    reset_keys=jnp.repeat(keys, n, axis=0),
    env_ids=np.repeat(np.arange(starts, dtype=np.int32), n),
    episode_len=20,
    group_size=2 * n,
  )
  outcomes = []
  for i in range(n):
    alone = evaluate.evaluate(env, pol, gains[i], chunk_size=k, reset_keys=keys, episode_len=20)
    mine = multi_eval.split_result(res, i, n)
    np.testing.assert_array_equal(mine.env_ids, np.arange(starts))
    np.testing.assert_array_equal(mine.rewards, alone.rewards)
    np.testing.assert_allclose(mine.targets, alone.targets, rtol=1e-5, atol=1e-6)
    outcomes.append(mine.targets)
  assert np.abs(outcomes[0] - outcomes[1]).max() > 1e-2  # the models differ


@pytest.mark.integration
def test_stacked_policy_evaluation_equals_each_model_alone(two_model_workdir):
  """The interleaved env batch with the policy vmapped over the models: model i's rollouts are those
  of model i evaluated alone on the same starts."""
  dirs = multi_model.model_dirs(two_model_workdir)
  assert dirs == [multi_model.model_dir(two_model_workdir, i) for i in range(2)]
  pols = [policy_lib.load_policy(d) for d in dirs]
  env = registry.make('transfer_cube', 'joint')
  keys = evaluate.env_keys(5, 3)
  kw = dict(chunk_size=pols[0].chunk_size, episode_len=6, temporal_agg=True)
  params = jax.tree.map(lambda *xs: jnp.stack(xs), *[p.params for p in pols])
  res = evaluate.evaluate(
    env,
    multi_eval.stacked_policy(pols[0].act, 2),
    params,
    reset_keys=jnp.repeat(keys, 2, axis=0),
    env_ids=np.repeat(np.arange(3, dtype=np.int32), 2),
    group_size=6,
    **kw,
  )
  targets = []
  for i, p in enumerate(pols):
    alone = evaluate.evaluate(env, p.act, p.params, reset_keys=keys, group_size=3, **kw)
    mine = multi_eval.split_result(res, i, 2)
    np.testing.assert_array_equal(mine.env_ids, [0, 1, 2])
    np.testing.assert_allclose(mine.targets, alone.targets, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(mine.rewards, alone.rewards)
    targets.append(mine.targets)
  assert np.abs(targets[0] - targets[1]).max() > 1e-3  # two different models


@pytest.mark.integration
def test_eval_cli_evaluates_every_model_with_mean_and_sd(two_model_workdir, tmp_path, capsys):
  out = str(tmp_path / 'ev')
  res = cli.call(
    eval_cli,
    [f'--workdir={two_model_workdir}', '--num_envs=2', '--episode_len=4', f'--out={out}', '--num_videos=0'],
  )
  saved = json.load(open(os.path.join(out, 'results.json')))
  assert saved['num_models'] == 2 and res['num_models'] == 2 and len(saved['models']) == 2
  rates = []
  for i, m in enumerate(saved['models']):
    own = json.load(open(os.path.join(out, f'model_{i}', 'results.json')))
    assert own['num_envs'] == 2 and own['success'] == m['success'] and m['step'] == 3
    assert own['workdir'] == os.path.abspath(multi_model.model_dir(two_model_workdir, i))
    lo, hi = m['success']['ci95']
    assert 0 <= lo <= m['success']['rate'] <= hi <= 1
    rates.append(m['success']['rate'])
  assert saved['success']['mean'] == pytest.approx(np.mean(rates)) and saved['success']['n'] == 2
  assert saved['success']['sd'] == pytest.approx(np.std(rates, ddof=1))
  assert 'mean +- sd over 2 models' in capsys.readouterr().out
  with pytest.raises(ValueError, match='sweep evaluates one model'):
    cli.call(eval_cli, [f'--workdir={two_model_workdir}', '--temporal_agg', '--ensemble_m=0,0.01'])
  # one model's folder is an ordinary workdir
  one = checkpoint_eval.run(
    checkpoint_eval.settings(
      multi_model.model_dir(two_model_workdir, 1), num_envs=2, episode_len=4, num_videos=0, quiet=True
    )
  )
  assert one['per_env'] == json.load(open(os.path.join(out, 'model_1', 'results.json')))['per_env']


# --------------------------------------------------------------------------- benchmark


def test_bench_train_num_models_refuses_bad_counts_and_other_modes():
  with pytest.raises(ValueError, match='--num_models takes'):
    cli.call(bench_train, ['--config=tiny', '--num_models=0'])
  with pytest.raises(ValueError, match='drop --variants'):
    cli.call(bench_train, ['--config=tiny', '--num_models=1,2', '--parts=model'])
  with pytest.raises(ValueError, match='--multi_impls takes'):
    bench_train.parse_impls('vmap,grouped')
  assert bench_train.parse_impls('unroll, vmap') == ['unroll', 'vmap']


@pytest.mark.integration
def test_bench_train_num_models_rows(capsys):
  cli.call(
    bench_train,
    [
      '--config=tiny',
      '--batches=2',
      '--dtypes=float32',
      '--steps=1',
      '--num_models=1,2',
      '--multi_impls=vmap,unroll',
      '--height=32',
      '--width=32',
      '--set=model.hidden_dim=16',
      '--set=model.dim_feedforward=32',
      '--set=model.chunk_size=4',
    ],
  )
  out = capsys.readouterr().out
  lines = [l.split() for l in out.splitlines() if l.startswith('float32')]
  assert [(int(l[2]), l[3]) for l in lines] == [(1, 'vmap'), (1, 'unroll'), (2, 'vmap'), (2, 'unroll')]
  for l in lines:
    step_ms, separate_ms = float(l[4]), float(l[5])
    assert step_ms > 0 and separate_ms > 0 and float(l[8]) == pytest.approx(separate_ms / step_ms, rel=0.02)
  assert 'x 1 per-model' in out and 'fastest float32 batch 2 N=2: ' in out


def _tiny_act_models(n_layers: int):
  """Everything a 2-model program of the real ACT needs on the tiny config (32x40 images, the smallest
  ResNet-18 input), with seeds 0, 1 and learning rates 1e-3, 5e-4."""
  config = tiny.get_config()
  config.data.image_height, config.data.image_width = 32, 40
  config.model.chunk_size = 5
  if n_layers == 1:
    config.model.enc_layers = config.model.dec_layers = 1
    config.model.dim_feedforward = 64
  config.batch_size, config.num_models, config.model_overrides = 2, 2, 'seed=0,1;lr=1e-3,5e-4'
  configs = multi_model.model_configs(config)
  episodes = make_episodes(n=4)
  for i, ep in enumerate(episodes):
    ep['images'] = {'top': np.random.default_rng(i).integers(0, 256, (len(ep['qpos']), 32, 40, 3), np.uint8)}
  loaded, train_data, _, per_model = multi_model.load_data(configs, '', FakeDataset(episodes))
  prog = multi_model.program_config(configs)
  hp = multi_model.hyper_values(configs, loaded[0].train.num_episodes)
  init = multi_model.stacked_state(prog, multi_model.initial_variables(configs, prog, None), None)
  rngs = jnp.stack([jax.random.PRNGKey(c.seed) for c in configs])
  return prog, hp, per_model, init, data_lib.put_replicated(train_data), rngs


def _impl_steps(impls, steps, n_layers):
  prog, hp, per_model, init, train_dev, rngs = _tiny_act_models(n_layers)
  out = {}
  for impl in impls:
    step = jax.jit(multi_model.make_multi_train_step(prog, hp, per_model_data=per_model, impl=impl))
    lowered = step.lower(init, train_dev, rngs)
    grouped = 'feature_group_count = 2' in lowered.as_text()
    compiled = lowered.compile()
    state, metrics = init, []
    for _ in range(steps):
      state, m = compiled(state, train_dev, rngs)
      metrics.append(jax.device_get(m))
    out[impl] = (state, metrics, grouped)
  return out


def _assert_within_adam_rounding(a, b, steps, lr=1e-3):
  """A and B agree to float32 rounding after STEPS AdamW steps at learning rate <= LR: all but a few in
  10^4 elements within 1e-6, and none further apart than the STEPS updates can take them (Adam
  normalises each gradient element, so one whose gradient is rounding noise may move by up to lr)."""
  da, db = jax.tree.leaves(a), jax.tree.leaves(b)
  assert len(da) == len(db)
  diff = np.concatenate([np.abs(np.asarray(x) - np.asarray(y)).ravel() for x, y in zip(da, db)])
  assert diff.max() <= steps * lr * 1.01 + 1e-6, diff.max()
  assert np.mean(diff > 1e-6) < 1e-4, np.mean(diff > 1e-6)


def _assert_impls_agree(out, steps):
  ref_state, ref_metrics, ref_grouped = out['vmap']
  assert ref_grouped  # vmap makes grouped convolutions of the models' convolutions
  for impl, (state, metrics, grouped) in out.items():
    if impl == 'vmap':
      continue
    assert not grouped, impl
    for t in range(steps):
      for k, v in ref_metrics[t].items():
        np.testing.assert_allclose(metrics[t][k], v, rtol=RTOL, atol=ATOL, err_msg=f'{impl} {k} step {t}')
    for i in range(2):
      _assert_within_adam_rounding(unstack_params(state, i), unstack_params(ref_state, i), steps)
  assert not np.allclose(ref_metrics[-1]['loss'][0], ref_metrics[-1]['loss'][1])  # two different models


@pytest.mark.integration
def test_every_multi_impl_equals_the_vmapped_program():
  """The real ACT on the tiny config (32x40 images), 2 models with their own seeds and learning rates,
  2 steps: 'conv_loop' (one plain convolution per model) and 'unroll' (the one-model step per model)
  give the vmapped program's metrics and parameters to float32 rounding, and only 'vmap' builds
  grouped convolutions. (The default tier checks looped_conv itself, tests/test_backbone.py, and both
  implementations on the stand-in model below.)"""
  _assert_impls_agree(_impl_steps(('vmap', 'conv_loop', 'unroll'), 2, n_layers=2), 2)


def test_multi_impl_names():
  assert multi_model.resolve_impl('unroll') == 'unroll'
  assert multi_model.resolve_impl('auto') == multi_model.AUTO_IMPL.get(jax.default_backend(), 'vmap')
  with pytest.raises(ValueError, match='multi_impl must be one of'):
    multi_model.resolve_impl('grouped')


def test_unrolled_models_on_the_stand_in_equal_vmap():
  """Every override at once on the small stand-in model: 'unroll' (the one-model step once per model,
  one program) gives the vmapped program's 2 steps."""
  impl = 'unroll'
  config = multi_config()
  configs = multi_model.model_configs(config)
  loaded, train_data, _, _ = multi_model.load_data(configs, '', FakeDataset(make_episodes(n=8)))
  prog = multi_model.program_config(configs)
  hp = multi_model.hyper_values(configs, loaded[0].train.num_episodes)
  model = LatentTinyACT(prog.model)
  init = multi_model.stacked_state(prog, multi_model.initial_variables(configs, prog, model), model)
  rngs = jnp.stack([jax.random.PRNGKey(c.seed) for c in configs])
  train_dev = data_lib.put_replicated(train_data)
  states = {}
  for name in ('vmap', impl):
    step = jax.jit(
      multi_model.make_multi_train_step(prog, hp, per_model_data=True, loss_fn=tiny_loss, impl=name)
    )
    state = init
    for _ in range(2):
      state, m = step(state, train_dev, rngs)
    states[name] = (state, jax.device_get(m))
  for k, v in states['vmap'][1].items():
    np.testing.assert_allclose(states[impl][1][k], v, rtol=RTOL, atol=ATOL, err_msg=k)
  for i in range(2):
    assert_params_close(unstack_params(states[impl][0], i), unstack_params(states['vmap'][0], i))
