"""Binomial statistics of evaluations: Wilson score intervals for success rates, McNemar's exact test
for two evaluations on the same starts. Both are scipy's (`scipy.stats.binomtest`)."""

from __future__ import annotations

from scipy import stats as sps

CONFIDENCE = 0.95


def wilson_interval(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
  """Wilson score interval (no continuity correction) for k successes in n trials; inside [0, 1], with
  lo = 0 at k = 0 and hi = 1 at k = n."""
  k, n = int(successes), int(trials)
  if n <= 0:
    raise ValueError(f'trials must be >= 1, got {trials}.')
  if not 0 <= k <= n:
    raise ValueError(f'successes must be in [0, trials={n}], got {successes}.')
  if not 0 < confidence < 1:
    raise ValueError(f'confidence must be in (0, 1), got {confidence}.')
  ci = sps.binomtest(k, n).proportion_ci(confidence_level=confidence, method='wilson')
  lo, hi = max(0.0, float(ci.low)), min(1.0, float(ci.high))
  return (0.0 if k == 0 else lo), (1.0 if k == n else hi)


def mcnemar_exact_p(a_only: int, b_only: int) -> float:
  """Two-sided exact McNemar p-value of paired outcomes: the binomial test of a_only successes among the
  a_only + b_only discordant pairs against 1/2 (1 when no pair is discordant)."""
  if a_only < 0 or b_only < 0:
    raise ValueError(f'discordant counts must be >= 0, got {a_only}, {b_only}.')
  n = int(a_only) + int(b_only)
  if n == 0:
    return 1.0
  return float(sps.binomtest(int(a_only), n, 0.5).pvalue)


def rate_summary(successes: int, trials: int) -> dict:
  """{'successes', 'trials', 'rate', 'ci95': [lo, hi]} for results.json."""
  lo, hi = wilson_interval(successes, trials)
  return {'successes': int(successes), 'trials': int(trials), 'rate': successes / trials, 'ci95': [lo, hi]}
