"""Data pipeline: split, normalisation stats, in-graph sampling vs the original __getitem__."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from act_jax import data as data_lib
from envs_mjx import render as render_lib
from envs_mjx import scene


def make_episodes(n=6, lengths=None, nq=20, seed=0, cams=(), hw=(8, 10)):
  rng = np.random.default_rng(seed)
  lengths = lengths or [30] * n
  eps = []
  for i, t_len in enumerate(lengths):
    t = np.arange(t_len)[:, None]
    qpos = np.sin(0.1 * t + np.arange(14) * 0.3 + i) + 0.05 * rng.normal(size=(t_len, 14))
    qpos[:, 5] = 0.25  # a constant dimension: std clipped to 0.01
    ep = {
      'qpos': qpos.astype(np.float32),
      'qvel': rng.normal(size=(t_len, 14)).astype(np.float32),
      'action': (qpos + 0.1 * rng.normal(size=(t_len, 14)) + 1.0).astype(np.float32),
      'physics_qpos': rng.normal(size=(t_len, nq)).astype(np.float32),
      'reward': np.zeros(t_len, np.int32),
      'images': {c: rng.integers(0, 256, size=(t_len, *hw, 3), dtype=np.uint8) for c in cams},
      'metadata': {},
    }
    eps.append(ep)
  return eps


def original_getitem(ep, start_ts, stats, cameras, is_sim=True):
  """Straight numpy transcription of the original EpisodicDataset.__getitem__ for one (ep, t)."""
  episode_len = ep['action'].shape[0]
  qpos = ep['qpos'][start_ts]
  if is_sim:
    action = ep['action'][start_ts:]
    action_len = episode_len - start_ts
  else:
    action = ep['action'][max(0, start_ts - 1) :]
    action_len = episode_len - max(0, start_ts - 1)
  padded = np.zeros(ep['action'].shape, np.float32)
  padded[:action_len] = action
  is_pad = np.zeros(episode_len, bool)
  is_pad[action_len:] = True
  images = np.stack([ep['images'][c][start_ts] for c in cameras], 0) if cameras else None
  action_n = (padded - stats.action_mean) / stats.action_std
  qpos_n = (qpos - stats.qpos_mean) / stats.qpos_std
  return qpos_n, action_n, is_pad, images


def test_split_deterministic_disjoint():
  a_tr, a_va = data_lib.split_episodes(50, seed=3)
  b_tr, b_va = data_lib.split_episodes(50, seed=3)
  np.testing.assert_array_equal(a_tr, b_tr)
  np.testing.assert_array_equal(a_va, b_va)
  assert len(a_tr) == 40 and len(a_va) == 10
  assert set(a_tr).isdisjoint(a_va) and set(a_tr) | set(a_va) == set(range(50))
  c_tr, _ = data_lib.split_episodes(50, seed=4)
  assert not np.array_equal(a_tr, c_tr)
  tr, va = data_lib.split_episodes(2)
  assert len(tr) == 1 and len(va) == 1
  with pytest.raises(ValueError, match='at least 2 episodes'):
    data_lib.split_episodes(1)


def test_norm_stats_match_torch_style_std_and_clip(tmp_path):
  eps = make_episodes(4, lengths=[20, 25, 30, 35])
  st = data_lib.compute_norm_stats(eps)
  q = np.concatenate([e['qpos'] for e in eps]).astype(np.float64)
  a = np.concatenate([e['action'] for e in eps]).astype(np.float64)
  np.testing.assert_allclose(st.qpos_mean, q.mean(0), rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(st.action_std, np.clip(a.std(0, ddof=1), 0.01, 10), rtol=1e-5)
  assert st.qpos_std[5] == pytest.approx(0.01)  # constant dim clipped below
  st.save(str(tmp_path / 's.json'))
  st2 = data_lib.NormStats.load(str(tmp_path / 's.json'))
  for f in ('qpos_mean', 'qpos_std', 'action_mean', 'action_std'):
    np.testing.assert_array_equal(getattr(st, f), getattr(st2, f))
  with pytest.raises(ValueError, match='lack'):
    data_lib.NormStats.from_dict({'qpos_mean': [0.0]})


def test_norm_stats_from_training_split_only():
  eps = make_episodes(10)
  for i in range(10):
    eps[i]['action'] = eps[i]['action'] + 100.0 * i  # every episode distinct
  loaded = data_lib.load_training_data(
    '', cameras=(), image_size=(8, 10), chunk_size=5, dataset=_FakeDataset(eps), need_images=False
  )
  ref = data_lib.compute_norm_stats([eps[i] for i in loaded.train_ids])
  np.testing.assert_array_equal(loaded.stats.action_mean, ref.action_mean)
  allst = data_lib.compute_norm_stats(eps)
  assert not np.allclose(loaded.stats.action_mean, allst.action_mean)


class _FakeDataset:
  def __init__(self, episodes, task='transfer_cube', cameras=()):
    self.episodes, self.task, self.cameras = episodes, task, cameras


@pytest.mark.parametrize('offset', [0, 1])
def test_sampling_matches_original_getitem(offset):
  cams = ('top', 'angle')
  eps = make_episodes(5, lengths=[12, 30, 7, 25, 18], cams=cams)
  stats = data_lib.compute_norm_stats(eps)
  arr = data_lib.put_replicated(data_lib.stack_episodes(eps, stats, image_source='images', cameras=cams))
  k = 10
  sample = jax.jit(lambda r, s: data_lib.sample_batch(arr, r, s, 16, k, action_offset=offset))
  n_checked = 0
  for step in range(4):
    b = jax.device_get(sample(jax.random.PRNGKey(7), step))
    for i in range(16):
      e, t = int(b['episode'][i]), int(b['timestep'][i])
      assert 0 <= t < len(eps[e]['qpos'])
      q, a, p, im = original_getitem(eps[e], t, stats, cams, is_sim=(offset == 0))
      np.testing.assert_allclose(b['qpos'][i], q, rtol=1e-5, atol=1e-5)
      # the original pads to the episode length; the policy keeps the first chunk_size steps
      a_ref = np.concatenate([a, np.broadcast_to((0 - stats.action_mean) / stats.action_std, (k, 14))])[:k]
      p_ref = np.concatenate([p, np.ones(k, bool)])[:k]
      np.testing.assert_allclose(b['actions'][i], a_ref, rtol=1e-5, atol=1e-5)
      np.testing.assert_array_equal(b['is_pad'][i], p_ref)
      np.testing.assert_array_equal(b['images'][i], im)
      n_checked += 1
  assert n_checked == 64


def test_timesteps_cover_episode_uniformly():
  eps = make_episodes(3, lengths=[10, 10, 10])
  arr = data_lib.put_replicated(data_lib.stack_episodes(eps, data_lib.compute_norm_stats(eps)))
  f = jax.jit(
    lambda s: data_lib.sample_batch(arr, jax.random.PRNGKey(0), s, 4000, 4, episode_sampling='uniform')[
      'timestep'
    ]
  )
  ts = np.asarray(f(0))
  counts = np.bincount(ts, minlength=10)
  assert counts.min() > 0.8 * 400 and counts.max() < 1.2 * 400 and ts.max() == 9


def test_epoch_sampling_visits_each_episode_once_per_epoch():
  eps = make_episodes(5)
  arr = data_lib.put_replicated(data_lib.stack_episodes(eps, data_lib.compute_norm_stats(eps)))
  f = jax.jit(lambda s: data_lib.sample_batch(arr, jax.random.PRNGKey(1), s, 4, 3)['episode'])
  ids = np.concatenate([np.asarray(f(s)) for s in range(10)])  # 40 draws = 8 epochs
  for ep in range(8):
    assert sorted(ids[5 * ep : 5 * ep + 5]) == list(range(5))
  assert len({tuple(ids[5 * e : 5 * e + 5]) for e in range(8)}) > 1  # permutations differ
  with pytest.raises(ValueError, match='episode_sampling'):
    data_lib.sample_batch(arr, jax.random.PRNGKey(1), 0, 4, 3, episode_sampling='bogus')


def test_render_source_gathers_physics_qpos():
  eps = make_episodes(3, nq=9)
  loaded = data_lib.load_training_data(
    '', cameras=('top',), image_size=(8, 10), chunk_size=5, dataset=_FakeDataset(eps)
  )
  assert loaded.image_source == 'render' and loaded.nq == 9
  arr = data_lib.put_replicated(loaded.train)
  b = jax.jit(lambda r: data_lib.sample_batch(arr, r, 0, 4, 5))(jax.random.PRNGKey(0))
  for i in range(4):
    src = eps[loaded.train_ids[int(b['episode'][i])]]
    np.testing.assert_array_equal(b['physics_qpos'][i], src['physics_qpos'][int(b['timestep'][i])])


def test_bad_datasets_raise_clear_errors():
  mk = lambda eps, **kw: data_lib.load_training_data(
    '',
    cameras=kw.get('cams', ('top',)),
    image_size=kw.get('hw', (8, 10)),
    chunk_size=kw.get('k', 5),
    dataset=_FakeDataset(eps),
  )
  with pytest.raises(ValueError, match='no episodes'):
    mk([])
  bad = make_episodes(3)
  bad[1]['qpos'] = bad[1]['qpos'][:, :7]
  with pytest.raises(ValueError, match=r'expected \(T, 14\)'):
    mk(bad)
  with pytest.raises(ValueError, match='stores images of'):
    mk(make_episodes(3, cams=('angle',)))
  with pytest.raises(ValueError, match='image_height'):
    mk(make_episodes(3, cams=('top',), hw=(8, 10)), hw=(16, 20))
  nophys = make_episodes(3)
  for e in nophys:
    del e['physics_qpos']
  with pytest.raises(ValueError, match='physics_qpos'):
    mk(nophys)
  with pytest.raises(ValueError, match='chunk_size'):
    mk(make_episodes(3), k=500)
  with pytest.raises(ValueError, match='does not exist'):
    data_lib.load_training_data('/nonexistent/dir', cameras=(), image_size=(8, 8), chunk_size=5)


@pytest.mark.parametrize('task', ['transfer_cube', 'insertion'])
def test_object_state_is_each_objects_position_in_mujoco(task):
  """object_state reads each object's position as MuJoCo's own kinematics places the free bodies."""
  m = scene.make_model(task, 'joint')
  d = mujoco.MjData(m)
  rng = np.random.default_rng(1)
  free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
  for j in free:
    a = m.jnt_qposadr[j]
    d.qpos[a : a + 3] = rng.uniform(-0.3, 0.3, 3) + [0, 0.5, 0.05]
    quat = rng.normal(size=4)
    d.qpos[a + 3 : a + 7] = quat / np.linalg.norm(quat)
  mujoco.mj_kinematics(m, d)
  expected = np.concatenate([d.xpos[m.jnt_bodyid[j]] for j in free])  # (3 n_obj,)
  got = data_lib.object_state(d.qpos[None].astype(np.float32))[0]
  assert got.shape == (3 * len(free),)
  np.testing.assert_allclose(got, expected, atol=1e-6)
  np.testing.assert_allclose(
    np.asarray(data_lib.object_state(jnp.asarray(d.qpos[None], jnp.float32)))[0], expected, atol=1e-6
  )


def test_load_with_object_state_appends_positions_and_normalises_them():
  eps = make_episodes(5, nq=23)  # 16 arm dofs + one free object
  loaded = data_lib.load_training_data(
    '',
    cameras=(),
    image_size=(8, 10),
    chunk_size=5,
    dataset=_FakeDataset(eps),
    need_images=False,
    object_state=True,
  )
  assert loaded.train.qpos.shape[-1] == 17 and loaded.stats.qpos_mean.shape == (17,)
  i = int(loaded.train_ids[0])
  raw = np.concatenate([eps[i]['qpos'], eps[i]['physics_qpos'][:, 16:19]], axis=-1)
  np.testing.assert_allclose(
    loaded.train.qpos[0, :30], loaded.stats.normalize_qpos(raw), rtol=1e-5, atol=1e-5
  )
  assert eps[i]['qpos'].shape[-1] == 14  # the caller's episodes are not changed
  with pytest.raises(ValueError, match='16 arm dofs'):
    data_lib.load_training_data(
      '',
      cameras=(),
      image_size=(8, 10),
      chunk_size=5,
      dataset=_FakeDataset(make_episodes(3, nq=20)),
      need_images=False,
      object_state=True,
    )
  nophys = make_episodes(3, nq=23)
  del nophys[2]['physics_qpos']
  with pytest.raises(ValueError, match='object_state cannot read'):
    data_lib.load_training_data(
      '',
      cameras=(),
      image_size=(8, 10),
      chunk_size=5,
      dataset=_FakeDataset(nophys),
      need_images=False,
      object_state=True,
    )


def test_empty_dataset_dir_clear_error(tmp_path):
  with pytest.raises(ValueError, match='could not read a dataset'):
    data_lib.load_training_data(str(tmp_path), cameras=('top',), image_size=(8, 8), chunk_size=5)


def test_augmentations():
  x = jax.random.uniform(jax.random.PRNGKey(0), (2, 3, 16, 20, 3))
  assert data_lib.augment_images(x, jax.random.PRNGKey(1), 'none') is x
  for name in ('crop_resize', 'brightness'):
    y = data_lib.augment_images(x, jax.random.PRNGKey(1), name)
    assert y.shape == x.shape and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    assert not np.allclose(y, x)
  with pytest.raises(ValueError, match='unknown augmentation'):
    data_lib.augment_images(x, jax.random.PRNGKey(1), 'flip')


def test_make_render_fn_stacks_cameras_in_order(monkeypatch):
  cams = ('top', 'angle', 'left_wrist')
  code = {c: i for i, c in enumerate(cams)}

  block_sizes = []

  def fake_one(mx, q, cam, h, w, block_size):  # image value = 10 * camera index + qpos[0]
    block_sizes.append(block_size)
    return jnp.full((h, w, 3), 10 * code[cam], jnp.uint8) + q[0].astype(jnp.uint8)

  monkeypatch.setattr(render_lib, 'render_qpos', fake_one)
  monkeypatch.setattr(
    render_lib,
    'render_qpos_cameras',
    lambda mx, q, cs, h, w, block_size: jnp.stack([fake_one(mx, q, c, h, w, block_size) for c in cs]),
  )
  q = jnp.array([[1.0, 0.0], [2.0, 0.0]])
  for cameras in (cams, ('angle',)):
    out = np.asarray(data_lib.make_render_fn(None, cameras, 4, 5)(q))
    assert out.shape == (2, len(cameras), 4, 5, 3) and out.dtype == np.uint8
    for b in range(2):
      for n, cam in enumerate(cameras):
        assert (out[b, n] == 10 * code[cam] + b + 1).all()
  assert set(block_sizes) == {4 * 5}  # the renderer is given a block size: here the whole 4x5 image
