"""Wilson interval against hand-computed values."""

import math

import pytest

from act_jax import stats


def test_wilson_hand_computed_45_of_50():
  # p = 0.9, z^2 = 3.841459, z^2/n = 0.07682918, denominator 1.07682918;
  # centre = (0.9 + 0.03841459) / 1.07682918 = 0.8714616;
  # half = 1.959964 / 1.07682918 * sqrt(0.0018 + 0.000384146) = 1.820129 * 0.04673485 = 0.0850635.
  lo, hi = stats.wilson_interval(45, 50)
  assert lo == pytest.approx(0.8714616 - 0.0850635, abs=2e-6)
  assert hi == pytest.approx(0.8714616 + 0.0850635, abs=2e-6)


def test_wilson_edges():
  lo, hi = stats.wilson_interval(0, 10)
  assert lo == 0.0 and hi == pytest.approx(3.841459 / (10 + 3.841459), abs=1e-6)  # z^2 / (n + z^2)
  lo, hi = stats.wilson_interval(10, 10)
  assert hi == 1.0 and lo == pytest.approx(10 / (10 + 3.841459), abs=1e-6)
  s = stats.rate_summary(5, 10)
  assert s['rate'] == 0.5 and s['ci95'][0] == pytest.approx(1 - s['ci95'][1])


def test_wilson_bad_input():
  with pytest.raises(ValueError, match='trials'):
    stats.wilson_interval(0, 0)
  with pytest.raises(ValueError, match='successes'):
    stats.wilson_interval(11, 10)


@pytest.mark.parametrize('b, c', [(0, 0), (1, 5), (5, 1), (3, 3), (0, 9), (20, 45), (114, 42), (700, 400)])
def test_mcnemar_exact_p_is_the_two_sided_binomial_tail(b, c):
  """2 P(X <= min(b, c)), X ~ Binomial(b + c, 1/2), capped at 1, summed exactly with integers."""
  n, k = b + c, min(b, c)
  want = 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
  assert stats.mcnemar_exact_p(b, c) == pytest.approx(want, rel=1e-9, abs=1e-300)
  assert stats.mcnemar_exact_p(b, c) == stats.mcnemar_exact_p(c, b)


def test_mcnemar_bad_input():
  with pytest.raises(ValueError, match='discordant'):
    stats.mcnemar_exact_p(-1, 3)
