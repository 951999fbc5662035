"""experiments.analysis.failure_map: outcome vs start position, against hand-made layouts and the env's reset."""

import json

import jax
import numpy as np
import pytest

from act_jax import data as data_lib
from act_jax import evaluate
from envs_mjx import registry
from experiments.lib import cli
from experiments.analysis import failure_analysis, failure_map


def test_analyse_bins_by_nearest_demo_distance():
  demo = np.array([[[0.0, 0.5]], [[0.2, 0.5]]])  # (2 demos, 1 object, xy)
  # 8 envs at growing distance from the demo at x=0 (1..8 cm); the nearest four succeed
  ev = np.array([[[0.01 * k, 0.5]] for k in range(1, 9)])
  ev[:, 0, 0] = [0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08]
  stages = np.array([4, 4, 4, 4, 2, 1, 0, 3])
  out = failure_analysis.analyse(
    ev, stages, demo, start_range=(np.array([0.0, 0.4, 0.05]), np.array([0.2, 0.6, 0.05]))
  )
  assert out['success'] == 0.5 and out['envs'] == 8
  rows = out['by_nearest_demo_distance']
  assert [r['envs'] for r in rows] == [2, 2, 2, 2]
  assert [r['success'] for r in rows] == [1.0, 1.0, 0.0, 0.0]
  assert abs(rows[0]['from_cm'] - 1.0) < 1e-9 and abs(rows[-1]['to_cm'] - 8.0) < 1e-9
  assert [r['envs'] for r in out['by_x_third']] == [6, 2, 0]  # x in [0, .067], [.067, .133], [.133, .2]


def test_cells_count_envs_success_and_demos():
  """The 3 x 3 cells of the start range: every env and demo lands in exactly one, by its thirds (the
  range's upper end in the last), with the cell's own success rate."""
  rng = (np.array([0.0, 0.4, 0.05]), np.array([0.3, 0.7, 0.05]))  # thirds of 0.1 in x and in y
  ev = np.array([[[0.05, 0.45]], [[0.05, 0.46]], [[0.15, 0.65]], [[0.08, 0.48]], [[0.3, 0.7]]])  # (5, 1, 2)
  stages = np.array([4, 1, 4, 4, 0])
  demo = np.array([[[0.01, 0.41]], [[0.25, 0.65]], [[0.26, 0.69]]])  # cells (0, 0), (2, 2), (2, 2)
  cells = failure_analysis.analyse(ev, stages, demo, start_range=rng)['by_object'][0]['by_cell']
  got = {(c['x_third'], c['y_third']): (c['envs'], c['success'], c['demos']) for c in cells}
  assert len(got) == 9
  assert got[(0, 0)] == (3, 2 / 3, 1)
  assert got[(1, 2)] == (1, 1.0, 0)
  assert got[(2, 2)] == (1, 0.0, 2)  # the far corner itself
  assert got[(1, 1)] == (0, None, 0)
  assert sum(v[0] for v in got.values()) == 5 and sum(v[2] for v in got.values()) == 3


@pytest.mark.integration
def test_eval_positions_are_the_evaluation_reset():
  env = registry.make('transfer_cube', 'joint')
  ids = np.array([0, 3, 7])
  keys = evaluate.env_keys(5, 8)
  want = np.asarray(jax.jit(jax.vmap(env.reset))(keys[ids]).info['object_poses'])[..., :2]
  np.testing.assert_allclose(failure_analysis.eval_object_xy('transfer_cube', 5, ids), want, atol=1e-7)


def test_analyse_splits_every_object_by_its_own_range():
  # two objects (insertion: peg at x in [.1, .2], socket at x in [-.2, -.1]); success only when the
  # socket starts in the first third of its y range, whatever the peg does
  peg_range = (np.array([0.1, 0.4, 0.05]), np.array([0.2, 0.6, 0.05]))
  socket_range = (np.array([-0.2, 0.4, 0.05]), np.array([-0.1, 0.6, 0.05]))
  socket_y = np.array([0.41, 0.42, 0.45, 0.5, 0.52, 0.55, 0.58, 0.59])
  peg_y = np.array([0.41, 0.59, 0.5, 0.42, 0.58, 0.45, 0.55, 0.41])
  ev = np.stack([np.stack([np.full(8, 0.15), peg_y], -1), np.stack([np.full(8, -0.15), socket_y], -1)], 1)
  stages = np.where(socket_y < 0.4 + 0.2 / 3, 4, 1)
  demo = ev[:2]
  out = failure_analysis.analyse(ev, stages, demo, start_range=[peg_range, socket_range])
  assert [o['object'] for o in out['by_object']] == [0, 1]
  sock = out['by_object'][1]['by_y_third']
  assert [r['envs'] for r in sock] == [3, 2, 3] and [r['success'] for r in sock] == [1.0, 0.0, 0.0]
  peg = out['by_object'][0]['by_y_third']
  assert [r['envs'] for r in peg] == [4, 1, 3]  # envs {0, 3, 5, 7}, {2}, {1, 4, 6}
  assert [r['success'] for r in peg] == [1 / 4, 1.0, 1 / 3]  # envs 0, 1, 2 succeed
  assert out['by_y_third'] == peg and 'object' not in out  # object 0 also at the top level
  assert [r['envs'] for r in out['by_object'][1]['by_x_third']] == [0, 8, 0]


def test_training_split_from_a_config_json(tmp_path):
  cfg = tmp_path / 'config.json'
  cfg.write_text(json.dumps({'data': {'split_seed': 3, 'train_ratio': 0.8}}))
  ids = failure_analysis._split_from_config(str(cfg), 50)  # pylint: disable=protected-access
  assert ids == data_lib.split_episodes(50, 3, 0.8)[0].tolist() and len(ids) == 40
  assert ids != data_lib.split_episodes(50, 0, 0.8)[0].tolist()  # the seed is read, not assumed
  (tmp_path / 'bad.json').write_text(json.dumps({'model': {}}))
  with pytest.raises(ValueError, match='no data.split_seed'):
    failure_analysis._split_from_config(str(tmp_path / 'bad.json'), 50)  # pylint: disable=protected-access
  with pytest.raises(ValueError, match='does not exist'):
    failure_analysis._split_from_config(str(tmp_path / 'none.json'), 50)  # pylint: disable=protected-access


def test_cli_prints_the_cells_it_writes(monkeypatch, capsys):
  """The command line's summary lists every 3 x 3 cell with its rate, env count and demo count, and
  prints '-' for a bin without envs (3 envs leave one distance quartile empty)."""
  rng = (np.array([0.0, 0.4, 0.05]), np.array([0.3, 0.7, 0.05]))
  ev = np.array([[[0.05, 0.45]], [[0.05, 0.46]], [[0.25, 0.65]]])  # (3, 1, 2)
  summary = failure_analysis.analyse(ev, np.array([4, 1, 0]), np.array([[[0.01, 0.41]]]), start_range=rng)
  monkeypatch.setattr(failure_analysis, 'run', lambda *a, **k: summary)
  cli.call(failure_map, ['--results=r.json', '--dataset=d'])
  out = capsys.readouterr().out
  assert 'object 0 cell x1 y1: 50.0 % (2 envs, 1 demos)' in out
  assert 'object 0 cell x3 y3: 0.0 % (1 envs, 0 demos)' in out
  assert 'object 0 cell x2 y2: - (0 envs, 0 demos)' in out
  assert 'cm: success - (0 envs)' in out
