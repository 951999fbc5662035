"""experiments.failure_map: outcome vs start position, against hand-made layouts and the env's reset."""

import jax
import numpy as np

from experiments import failure_map


def test_analyse_bins_by_nearest_demo_distance():
  demo = np.array([[[0.0, 0.5]], [[0.2, 0.5]]])  # (2 demos, 1 object, xy)
  # 8 envs at growing distance from the demo at x=0 (1..8 cm); the nearest four succeed
  ev = np.array([[[0.01 * k, 0.5]] for k in range(1, 9)])
  ev[:, 0, 0] = [0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08]
  stages = np.array([4, 4, 4, 4, 2, 1, 0, 3])
  out = failure_map.analyse(ev, stages, demo, start_range=(np.array([0.0, 0.4, 0.05]), np.array([0.2, 0.6, 0.05])))
  assert out['success'] == 0.5 and out['envs'] == 8
  rows = out['by_nearest_demo_distance']
  assert [r['envs'] for r in rows] == [2, 2, 2, 2]
  assert [r['success'] for r in rows] == [1.0, 1.0, 0.0, 0.0]
  assert abs(rows[0]['from_cm'] - 1.0) < 1e-9 and abs(rows[-1]['to_cm'] - 8.0) < 1e-9
  assert [r['envs'] for r in out['by_x_third']] == [6, 2, 0]  # x in [0, .067], [.067, .133], [.133, .2]


def test_eval_positions_are_the_evaluation_reset():
  from act_jax import evaluate
  from envs_mjx import registry
  env = registry.make('transfer_cube', 'joint')
  ids = np.array([0, 3, 7])
  keys = evaluate.env_keys(5, 8)
  want = np.asarray(jax.jit(jax.vmap(env.reset))(keys[ids]).info['object_poses'])[..., :2]
  np.testing.assert_allclose(failure_map.eval_object_xy('transfer_cube', 5, ids), want, atol=1e-7)
