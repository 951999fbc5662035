"""How well does the proprioception alone tell where in the episode a demo is? (a diagnostic of the
evaluation gap to the original)

  python -m experiments.analysis.phase_ambiguity --dataset=DIR [--window=50] [--out=FILE.json]

For every step t of every validation demo (the training run's 80/20 split), the nearest qpos among all
steps of the training demos (per-dimension standardised, std clipped at 0.01 like the policy's
normalisation) is looked up, and |t - t_nearest| is the phase error. Where it is large, the same joint
configuration occurs at different times of the scripted plan, so a policy that sees it cannot tell how
far along the plan it is, and fresh action chunks there disagree on timing. The table gives the
median phase error and the share above 10 steps per window of the episode.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from absl import flags

from act_jax import data as data_lib
from envs_mjx import dataset as dataset_lib
from experiments.lib import cli
from act_jax.atomic_io import write_json_atomic


def phase_errors(train_qpos: Sequence[np.ndarray], val_qpos: Sequence[np.ndarray]) -> list[np.ndarray]:
  """|t - t_nearest| per validation step: list of (T_v,) int arrays, one per validation episode."""
  if not len(train_qpos) or not len(val_qpos):
    raise ValueError('phase_errors needs at least one training and one validation episode.')
  bank = np.concatenate([np.asarray(q, np.float64) for q in train_qpos])  # (N, D)
  bank_t = np.concatenate([np.arange(len(q)) for q in train_qpos])  # (N,)
  std = np.maximum(bank.std(0), 0.01)
  bank = bank / std
  out = []
  for q in val_qpos:
    x = np.asarray(q, np.float64) / std  # (T, D)
    nearest = np.empty(len(x), np.int64)
    for s in range(0, len(x), 64):  # (64, N) distances at a time
      d2 = ((x[s : s + 64, None, :] - bank[None]) ** 2).sum(-1)
      nearest[s : s + 64] = d2.argmin(1)
    out.append(np.abs(bank_t[nearest] - np.arange(len(x))))
  return out


def summarize(errors: Sequence[np.ndarray], window: int = 50, threshold: int = 10) -> dict:
  """Median phase error and share above `threshold` steps per window of `window` steps, and overall."""
  if window < 1:
    raise ValueError(f'--window must be >= 1, got {window}.')
  t_max = max(len(e) for e in errors)
  rows = []
  for s in range(0, t_max, window):
    w = np.concatenate([e[s : s + window] for e in errors if len(e) > s])
    rows.append(
      {
        'from_step': s,
        'to_step': min(s + window, t_max) - 1,
        'median': float(np.median(w)),
        'share_above': float(np.mean(w > threshold)),
      }
    )
  allv = np.concatenate(list(errors))
  return {
    'threshold_steps': threshold,
    'window_steps': window,
    'windows': rows,
    'median': float(np.median(allv)),
    'share_above': float(np.mean(allv > threshold)),
  }


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('dataset', None, 'a dataset written by experiments.collect', required=True)
  flags.DEFINE_integer('seed', 0, 'split seed (the training default: 0)')
  flags.DEFINE_integer('window', 50, 'steps per row of the table')
  flags.DEFINE_string('out', None, 'write the table as JSON here')


def main(argv: Sequence[str]) -> dict:
  cli.no_positional(argv)
  args = flags.FLAGS
  cli.require_dataset(args.dataset)

  ds = dataset_lib.read_dataset(args.dataset)
  episodes = list(ds.episodes)
  train_ids, val_ids = data_lib.split_episodes(len(episodes), args.seed, 0.8)
  errs = phase_errors([episodes[i]['qpos'] for i in train_ids], [episodes[i]['qpos'] for i in val_ids])
  table = dict(
    summarize(errs, args.window),
    task=getattr(ds, 'task', ''),
    train_episodes=len(train_ids),
    val_episodes=len(val_ids),
  )
  print(
    f"{table['task']}: phase error |t - t_nearest| of {len(val_ids)} validation demos against "
    f"{len(train_ids)} training demos"
  )
  for r in table['windows']:
    print(
      f"  t {r['from_step']:4d}-{r['to_step']:4d}: median {r['median']:5.1f}, "
      f"> {table['threshold_steps']} steps {100 * r['share_above']:5.1f} %"
    )
  print(
    f"  all: median {table['median']:.1f}, > {table['threshold_steps']} steps {100 * table['share_above']:.1f} %"
  )
  if args.out:
    write_json_atomic(args.out, table)
  return table


if __name__ == '__main__':
  cli.run(main, define_flags)
