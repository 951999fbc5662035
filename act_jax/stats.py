"""Binomial confidence intervals for success rates (Wilson score interval)."""

from __future__ import annotations

import math

Z95 = 1.959963984540054  # two-sided 95 % standard-normal quantile


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
  """Wilson score interval for a binomial proportion; stays inside [0, 1] and is sane at 0 and n.

  With p = k/n: centre (p + z^2/2n) / (1 + z^2/n), half width z/(1 + z^2/n) sqrt(p(1-p)/n + z^2/4n^2).
  """
  k, n = int(successes), int(trials)
  if n <= 0:
    raise ValueError(f'trials must be >= 1, got {trials}.')
  if not 0 <= k <= n:
    raise ValueError(f'successes must be in [0, trials={n}], got {successes}.')
  if z <= 0:
    raise ValueError(f'z must be > 0, got {z}.')
  p = k / n
  z2 = z * z
  denom = 1.0 + z2 / n
  centre = (p + z2 / (2 * n)) / denom
  half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
  lo, hi = max(0.0, centre - half), min(1.0, centre + half)
  if k == 0:
    lo = 0.0
  if k == n:
    hi = 1.0
  return lo, hi


def rate_summary(successes: int, trials: int) -> dict:
  """{'successes', 'trials', 'rate', 'ci95': [lo, hi]} for results.json."""
  lo, hi = wilson_interval(successes, trials)
  return {'successes': int(successes), 'trials': int(trials), 'rate': successes / trials, 'ci95': [lo, hi]}
