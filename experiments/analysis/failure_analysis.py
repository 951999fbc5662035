"""Where does a policy fail? Evaluation outcomes against the initial object positions and the demos.

Recomputes every evaluated env's initial object poses from the evaluation seed (env i is reset with
fold_in(PRNGKey(seed), i)), reads the demos' initial poses from the dataset's episode metadata, and
writes `failure_map.png` (object positions on the table coloured by the highest reward stage reached,
demo positions overlaid) and `failure_map.json` (success rate by distance to the nearest demo, in
quartiles, by thirds of each axis of every object's start range, and by the 3 x 3 cells of those
thirds with the number of demos starting in each). A policy that mostly replays the nearest
demo instead of locating the object succeeds near demos and fails between them. Used by
`python -m experiments.analysis.failure_map` and the reproduce pipeline's report.
"""

from __future__ import annotations

import json
import os

import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from act_jax import checkpoint as ckpt_lib
from act_jax import data as data_lib
from act_jax import evaluate
from envs_mjx import constants, dataset, tasks


def eval_object_xy(task: str, seed: int, env_ids: np.ndarray) -> np.ndarray:
  """(N, n_obj, 2) initial object xy of the evaluated envs (the same draw as the evaluation's reset)."""

  keys = evaluate.env_keys(seed, int(env_ids.max()) + 1)[np.asarray(env_ids)]
  poses = jax.vmap(lambda k: tasks.sample_object_poses(task, k))(keys)  # (N, n_obj, 7)
  return np.asarray(poses)[..., :2]


def analyse(
  eval_xy: np.ndarray, max_reward: np.ndarray, demo_xy: np.ndarray, max_stage: int = 4, start_range=None
) -> dict:
  """Success rate by nearest-demo distance (quartiles) and by thirds of each start-range axis.

  `start_range` is one object's (lo, hi) or a sequence of them, one per object; with it the result
  has `by_object` (each object's x and y thirds) and object 0's thirds at the top level.
  """
  success = np.asarray(max_reward) >= max_stage
  flat_e = eval_xy.reshape(len(eval_xy), -1)
  flat_d = demo_xy.reshape(len(demo_xy), -1)
  dist = np.sqrt(((flat_e[:, None] - flat_d[None]) ** 2).sum(-1)).min(1)  # (N,) metres
  edges = np.quantile(dist, [0.0, 0.25, 0.5, 0.75, 1.0])
  by_dist = []
  for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
    m = (dist >= lo) & ((dist < hi) if i < 3 else (dist <= hi))
    by_dist.append(
      {
        'from_cm': 100 * lo,
        'to_cm': 100 * hi,
        'envs': int(m.sum()),
        'success': float(success[m].mean()) if m.any() else None,
      }
    )
  out = {
    'success': float(success.mean()),
    'envs': int(len(success)),
    'by_nearest_demo_distance': by_dist,
    'median_nearest_demo_cm': float(100 * np.median(dist)),
  }
  if start_range is not None:
    # one (lo, hi) range for object 0, or one per object (insertion: peg, socket)
    ranges = [start_range] if np.ndim(start_range[0]) == 1 else list(start_range)
    out['by_object'] = [
      dict(object=j, **_thirds(eval_xy[:, j], success, r, demo_xy[:, j])) for j, r in enumerate(ranges)
    ]
    out.update(out['by_object'][0])  # by_x_third / by_y_third of object 0 at the top level too
    del out['object']
  return out


def _third_index(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
  """0, 1 or 2: which third of [lo, hi] each value lies in (a value on a cut goes to the lower third)."""
  cuts = np.linspace(lo, hi, 4)
  return np.clip(np.searchsorted(cuts, v, side='left') - 1, 0, 2)


def _thirds(xy: np.ndarray, success: np.ndarray, start_range, demo_xy: np.ndarray) -> dict:
  """Success by thirds of each axis of one object's start range, and by the 3 x 3 cells they make
  (with the number of demos that start in each cell: a policy that interpolates poorly fails where
  demos are sparse); xy (N, 2), demo_xy (D, 2)."""
  lo, hi = (np.asarray(v) for v in start_range)
  out = {}
  for ax, name in ((0, 'x'), (1, 'y')):
    cuts = np.linspace(lo[ax], hi[ax], 4)
    rows = []
    for a, b in zip(cuts[:-1], cuts[1:]):
      m = (xy[:, ax] >= a) & (xy[:, ax] <= b)
      rows.append(
        {
          'from': float(a),
          'to': float(b),
          'envs': int(m.sum()),
          'success': float(success[m].mean()) if m.any() else None,
        }
      )
    out[f'by_{name}_third'] = rows
  ex, ey = (_third_index(xy[:, ax], lo[ax], hi[ax]) for ax in (0, 1))
  dx, dy = (_third_index(demo_xy[:, ax], lo[ax], hi[ax]) for ax in (0, 1))
  cells = []
  for i in range(3):
    for j in range(3):
      m = (ex == i) & (ey == j)
      cells.append(
        {
          'x_third': i,
          'y_third': j,
          'envs': int(m.sum()),
          'success': float(success[m].mean()) if m.any() else None,
          'demos': int(((dx == i) & (dy == j)).sum()),
        }
      )
  out['by_cell'] = cells
  return out


def plot(path: str, eval_xy: np.ndarray, max_reward: np.ndarray, demo_xy: np.ndarray, title: str) -> None:
  matplotlib.use('Agg')

  n_obj = eval_xy.shape[1]
  fig, axes = plt.subplots(1, n_obj, figsize=(6.5 * n_obj, 5.2), squeeze=False)
  for j, ax in enumerate(axes[0]):
    sc = ax.scatter(eval_xy[:, j, 0], eval_xy[:, j, 1], c=max_reward, cmap='RdYlGn', vmin=0, vmax=4, s=14)
    ax.scatter(demo_xy[:, j, 0], demo_xy[:, j, 1], marker='x', c='k', s=40, label='demo start')
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_aspect('equal')
    ax.set_title(f'object {j}')
    ax.legend(loc='upper right', fontsize=8)
  fig.colorbar(sc, ax=axes[0].tolist(), label='highest reward stage')
  fig.suptitle(title, fontsize=10)
  fig.savefig(path, dpi=100)
  plt.close(fig)


def _train_episode_ids(workdir: str | None) -> list[int] | None:
  """The training split recorded in the checkpoint metadata, when the training workdir is at hand."""
  if not workdir or not os.path.isdir(os.path.join(workdir, 'checkpoints')):
    return None

  ckpt = ckpt_lib.Checkpointer(workdir)
  meta = ckpt.read_meta('best') or {}
  ckpt.close()
  return meta.get('train_episodes')


def _split_from_config(config_path: str, num_episodes: int) -> list[int]:
  """The training split a run's config.json implies (act_jax.data.split_episodes of its data fields)."""

  if not os.path.isfile(config_path):
    raise ValueError(
      f'{config_path} does not exist; pass the config.json a training run wrote beside its checkpoints.'
    )
  with open(config_path) as f:
    d = json.load(f).get('data', {})
  if 'split_seed' not in d or 'train_ratio' not in d:
    raise ValueError(
      f'{config_path} has no data.split_seed / data.train_ratio: is it a training config.json?'
    )
  return data_lib.split_episodes(num_episodes, int(d['split_seed']), float(d['train_ratio']))[0].tolist()


def run(
  results_path: str, dataset_dir: str, out_dir: str | None = None, train_config: str | None = None
) -> dict:
  if not os.path.exists(results_path):
    raise ValueError(f'{results_path} does not exist; pass the results.json of python -m experiments.eval.')
  with open(results_path) as f:
    res = json.load(f)
  task = res['task']
  env_ids = np.asarray(res['per_env']['env_id'])
  max_reward = np.asarray(res['per_env']['max_reward'])
  episodes = dataset.read_dataset(dataset_dir).episodes
  demo = np.stack([np.asarray(e['metadata']['init_object_poses'])[..., :2] for e in episodes])
  train_ids = _train_episode_ids(res.get('workdir'))
  if train_ids is None and train_config:  # the checkpoint is not at hand, but the run's config is
    train_ids = _split_from_config(train_config, len(demo))
  if train_ids is not None:  # distances to the demos the policy was trained on, not the validation ones
    demo = demo[np.asarray(train_ids)]
  ev = eval_object_xy(task, int(res['seed']), env_ids)
  ranges = list(constants.OBJECT_START_RANGES[task])
  summary = analyse(ev, max_reward, demo, start_range=ranges)
  summary.update(
    task=task,
    mode=res.get('mode'),
    seed=res['seed'],
    demos=len(demo),
    demos_are='training split' if train_ids is not None else 'all episodes of the dataset',
  )
  out_dir = out_dir or os.path.dirname(os.path.abspath(results_path))
  os.makedirs(out_dir, exist_ok=True)
  plot(
    os.path.join(out_dir, 'failure_map.png'),
    ev,
    max_reward,
    demo,
    f'{task} {res.get("mode", "")}: success {100 * summary["success"]:.1f} % of {len(ev)}',
  )
  with open(os.path.join(out_dir, 'failure_map.json'), 'w') as f:
    json.dump(summary, f, indent=1)
  return summary
