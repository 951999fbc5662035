"""The phase-ambiguity diagnostic on synthetic demos whose answer is known."""

import numpy as np
import pytest

from experiments.lib import cli
from experiments.analysis import phase_ambiguity


def _demo(rng, t_len=300, hold=None):
  """A 14-joint plan moving with time (plus a little per-demo offset); `hold` = (a, b) freezes it."""
  t = np.arange(t_len, dtype=np.float64)
  if hold is not None:
    t = np.where((t >= hold[0]) & (t < hold[1]), hold[0], np.where(t >= hold[1], t - (hold[1] - hold[0]), t))
  base = np.stack([np.sin(t / 40.0 + j) + 0.01 * j * t for j in range(14)], axis=1)
  return base + rng.normal(scale=1e-3, size=(1, 14))


def test_a_plan_that_always_moves_is_unambiguous():
  rng = np.random.default_rng(0)
  errs = phase_ambiguity.phase_errors([_demo(rng) for _ in range(5)], [_demo(rng) for _ in range(2)])
  assert len(errs) == 2 and errs[0].shape == (300,)
  table = phase_ambiguity.summarize(errs, window=100)
  assert table['median'] <= 1 and table['share_above'] == 0.0
  assert [r['from_step'] for r in table['windows']] == [0, 100, 200]


def test_a_hold_makes_the_phase_ambiguous_there_only():
  rng = np.random.default_rng(1)
  hold = (100, 200)  # the plan stands still for 100 steps: qpos cannot tell t = 100 from t = 199
  errs = phase_ambiguity.phase_errors(
    [_demo(rng, hold=hold) for _ in range(5)], [_demo(rng, hold=hold) for _ in range(2)]
  )
  rows = phase_ambiguity.summarize(errs, window=100)['windows']
  # (t = 200 resumes from the held pose itself, so the first steps after the hold are ambiguous too)
  assert rows[0]['share_above'] == 0.0 and rows[2]['share_above'] < 0.05
  assert rows[1]['share_above'] > 0.5 and rows[1]['median'] > 10


def test_bad_input():
  with pytest.raises(ValueError, match='at least one'):
    phase_ambiguity.phase_errors([], [np.zeros((3, 14))])
  with pytest.raises(ValueError, match='window'):
    phase_ambiguity.summarize([np.zeros(3, int)], window=0)
  with pytest.raises(ValueError, match='does not exist'):
    cli.call(phase_ambiguity, ['--dataset', '/nonexistent/demos'])
