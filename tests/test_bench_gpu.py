"""bench gpu's time split: no row can take the time the rows after it need, and unused time moves on."""

import pytest

from experiments.bench import gpu


def test_each_row_leaves_the_later_rows_their_shares():
  rows = list(gpu.ROWS)
  budget = 500.0
  share = {r: gpu.SHARES[r] / sum(gpu.SHARES.values()) * budget for r in rows}
  # the first row may use all but the later rows' shares
  assert gpu.allowed_s(rows, 0, budget, budget) == pytest.approx(share['multi'])
  # it finished early: the second row gets its share plus what the first left unused
  left = budget - 100.0
  assert gpu.allowed_s(rows, 1, left, budget) == pytest.approx(left - share['render'] - share['latency'])
  # the first row overran (a timeout at its share): the next still gets its own share, never more than is left
  left = budget - share['multi'] - 5.0
  assert gpu.allowed_s(rows, 1, left, budget) == pytest.approx(min(left, share['eval']))
  assert gpu.allowed_s(rows, 3, 20.0, budget) == 20.0
  # a subset of rows splits the whole budget among themselves
  assert gpu.allowed_s(['eval', 'latency'], 0, budget, budget) == pytest.approx(
    budget * gpu.SHARES['eval'] / (gpu.SHARES['eval'] + gpu.SHARES['latency'])
  )
