"""Where does a policy fail? Evaluation outcomes against the initial object positions and the demos.

  python -m experiments.analysis.failure_map --results=WORKDIR/eval/temporal_agg/results.json \
      --dataset=WORKDIR/data [--out=DIR] [--train_config=TRAIN_WORKDIR/config.json]

Recomputes every evaluated env's initial object poses from the evaluation seed (env i is reset with
fold_in(PRNGKey(seed), i)), reads the demos' initial poses from the dataset's episode metadata, and
writes `failure_map.png` (object positions on the table coloured by the highest reward stage reached,
demo positions overlaid) and `failure_map.json` (success rate by distance to the nearest demo, in
quartiles, by thirds of each axis of every object's start range, and by the 3 x 3 cells of those
thirds with the number of demos starting in each). A policy that mostly replays the nearest
demo instead of locating the object succeeds near demos and fails between them.
"""

from __future__ import annotations

from typing import Sequence

from absl import flags

from experiments.lib import cli
from experiments.analysis import failure_analysis


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('results', None, 'results.json of an evaluation', required=True)
  flags.DEFINE_string('dataset', None, 'the dataset the policy was trained on', required=True)
  flags.DEFINE_string('out', None, 'output folder (default: beside results.json)')
  flags.DEFINE_string(
    'train_config',
    None,
    "the training run's config.json, for the training split when the results' "
    'checkpoint is not on this machine (default: all episodes of the dataset)',
  )


def main(argv: Sequence[str]) -> dict:
  cli.no_positional(argv)
  a = flags.FLAGS
  s = failure_analysis.run(a.results, a.dataset, a.out, a.train_config)

  def rate(x):  # a bin without envs has no rate
    return f'{100 * x:.1f} %' if x is not None else '-'

  for row in s['by_nearest_demo_distance']:
    print(
      f"nearest demo {row['from_cm']:.1f}-{row['to_cm']:.1f} cm: success {rate(row['success'])} "
      f"({row['envs']} envs)"
    )
  for obj in s.get('by_object', []):
    for name in ('x', 'y'):
      cells = ', '.join(
        f"{r['from']:.3f}-{r['to']:.3f}: {rate(r['success'])} ({r['envs']})" for r in obj[f'by_{name}_third']
      )
      print(f"object {obj['object']} {name} thirds: {cells}")
    for c in obj['by_cell']:
      print(
        f"object {obj['object']} cell x{c['x_third'] + 1} y{c['y_third'] + 1}: {rate(c['success'])} "
        f"({c['envs']} envs, {c['demos']} demos)"
      )
  return s


if __name__ == '__main__':
  cli.run(main, define_flags)
