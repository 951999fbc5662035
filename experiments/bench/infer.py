"""Inference benchmarks: policy query latency, temporal-ensemble step cost, evaluation throughput.

  python -m experiments.bench infer [flags]            (dispatcher)
  python -m experiments.bench.infer [flags]

1. Single-query latency of ``act`` (batch 1, paper config, 480x640 top camera by default).
2. Per-step cost of temporal ensembling, measured in the same run for the ring buffer
   (act_jax.ensemble, O(K^2 A) memory) and the original's growing-array formula (a T x (T+K) x A
   array of every prediction, written here in JAX with fixed shapes), and their ratio.
3. Closed-loop evaluation throughput (env-steps/s, compile excluded) for each ``--eval_envs``
   count with the same policy, rendering its camera every step.

The defaults are the paper's sizes (for a GPU); shrink them for CPU, e.g.
  --hidden_dim=64 --dim_feedforward=256 --enc_layers=2 --chunk_size=20 --image_size=64x80
  --eval_envs=1,64 --eval_episode_len=20
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Sequence

import numpy as np

from envs_mjx.constants import parse_image_size


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog='python -m experiments.bench infer', description=__doc__.split('\n\n')[0])
  p.add_argument('--hidden_dim', type=int, default=512)
  p.add_argument('--dim_feedforward', type=int, default=3200)
  p.add_argument('--nheads', type=int, default=8)
  p.add_argument('--enc_layers', type=int, default=4)
  p.add_argument('--dec_layers', type=int, default=1)
  p.add_argument('--chunk_size', type=int, default=100)
  p.add_argument('--image_size', default='480x640', help='HxW of the top camera')
  p.add_argument('--bf16', action='store_true', help='model compute in bfloat16')
  p.add_argument('--latency_iters', type=int, default=20)
  p.add_argument('--episode_len', type=int, default=400, help='T of the ensembling comparison')
  p.add_argument('--ensemble_batch', default='1,64', help='rollout batch sizes for the ensembling comparison')
  p.add_argument('--eval_envs', default='1,64,1000', help='env counts for the throughput measurement')
  p.add_argument('--eval_episode_len', type=int, default=400)
  p.add_argument('--group_size', type=int, default=1000)
  p.add_argument('--task', default='transfer_cube')
  p.add_argument('--skip', default='', help='comma list of parts to skip: latency,ensemble,eval')
  p.add_argument('--json', default=None, help='also write the numbers to this JSON file')
  return p


def _ints(s: str) -> list[int]:
  out = [int(x) for x in s.split(',') if x.strip()]
  if not out or min(out) < 1:
    raise ValueError(f'expected a comma list of positive integers, got {s!r}.')
  return out


def _model_config(args):
  from act_jax import model as model_lib  # pylint: disable=import-outside-toplevel

  c = model_lib.default_config()
  c.hidden_dim, c.dim_feedforward, c.nheads = args.hidden_dim, args.dim_feedforward, args.nheads
  c.enc_layers, c.dec_layers, c.chunk_size = args.enc_layers, args.dec_layers, args.chunk_size
  c.camera_names = ('top',)
  return c


def _timeit(fn, iters: int) -> tuple[float, float]:
  """(median, min) seconds of fn() over iters calls; fn must block."""
  ts = []
  for _ in range(iters):
    t0 = time.perf_counter()
    fn()
    ts.append(time.perf_counter() - t0)
  return float(np.median(ts)), float(np.min(ts))


# ------------------------------------------------------------------------------------------------
# The original's temporal aggregation with a growing all_time_actions array, in JAX (fixed shapes).
def original_agg_init(t_len: int, k: int, a: int, batch: int):
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel

  return jnp.zeros((batch, t_len, t_len + k, a), jnp.float32)  # (B, T, T+K, A)


def original_agg_step(all_time_actions, chunk, t, m: float = 0.01):
  """all_time_actions[[t], t:t+K] = chunk; mean of the populated column t with exp weights."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel

  def one(buf, c):
    buf = jax.lax.dynamic_update_slice(buf, c[None], (t, t, 0))  # row t, columns t..t+K-1
    col = jax.lax.dynamic_slice_in_dim(buf, t, 1, axis=1)[:, 0]  # (T, A) every prediction for t
    populated = jnp.all(col != 0, axis=1)  # (T,)
    i = jnp.cumsum(populated) - 1  # index among the populated rows, oldest first
    w = jnp.where(populated, jnp.exp(-m * i), 0.0)
    return buf, (w[:, None] * col).sum(0) / w.sum()

  return jax.vmap(one)(all_time_actions, chunk)


def bench_ensemble(t_len: int, k: int, batches: Sequence[int], a: int = 14) -> list[dict]:
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from act_jax import ensemble  # pylint: disable=import-outside-toplevel

  rows = []
  for b in batches:
    chunks = jax.random.uniform(jax.random.PRNGKey(0), (t_len, b, k, a), minval=0.1, maxval=1.0)

    @jax.jit
    def ring_episode(chunks):
      def body(buf, xs):
        c, t = xs
        return ensemble.update(buf, c, t)

      return jax.lax.scan(body, ensemble.init(k, a, (b,)), (chunks, jnp.arange(t_len)))[1]

    @jax.jit
    def orig_episode(chunks):
      def body(buf, xs):
        c, t = xs
        return original_agg_step(buf, c, t)

      return jax.lax.scan(body, original_agg_init(t_len, k, a, b), (chunks, jnp.arange(t_len)))[1]

    r = ring_episode(chunks).block_until_ready()
    o = orig_episode(chunks).block_until_ready()
    err = float(jnp.abs(r - o).max())
    iters = 5 if b * t_len * (t_len + k) * a * 4 > 2e8 else 10
    ring_s, _ = _timeit(lambda: ring_episode(chunks).block_until_ready(), iters)
    orig_s, _ = _timeit(lambda: orig_episode(chunks).block_until_ready(), iters)
    row = {
      'batch': b,
      'episode_len': t_len,
      'chunk_size': k,
      'ring_us_per_step': ring_s / t_len * 1e6,
      'original_us_per_step': orig_s / t_len * 1e6,
      'original_over_ring': orig_s / ring_s,
      'ring_buffer_bytes': b * (k * k * a * 4 + k * 4),
      'original_buffer_bytes': b * t_len * (t_len + k) * a * 4,
      'max_abs_diff': err,
    }
    rows.append(row)
    print(
      f"ensemble  B={b:5d} T={t_len} K={k}: ring {row['ring_us_per_step']:9.1f} us/step, original "
      f"{row['original_us_per_step']:9.1f} us/step, original/ring = {row['original_over_ring']:.2f}x; "
      f"buffers {row['ring_buffer_bytes'] / 2**20:.2f} MiB vs {row['original_buffer_bytes'] / 2**20:.1f} MiB; "
      f"max |diff| {err:.1e}",
      flush=True,
    )
  return rows


def main(argv: Sequence[str]) -> None:
  args = _parser().parse_args(list(argv))
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from act_jax import evaluate, model as model_lib, policy as policy_lib  # pylint: disable=import-outside-toplevel

  skip = {s for s in args.skip.split(',') if s}
  bad = skip - {'latency', 'ensemble', 'eval'}
  if bad:
    raise ValueError(f'--skip takes latency, ensemble, eval; got {sorted(bad)}.')
  h, w = parse_image_size(args.image_size)
  cfg = _model_config(args)
  out = {'device': jax.devices()[0].device_kind, 'config': {k: v for k, v in vars(args).items()}}
  print(
    f'bench infer on {out["device"]}: hidden {cfg.hidden_dim}, ff {cfg.dim_feedforward}, enc '
    f'{cfg.enc_layers}, dec {cfg.dec_layers}, chunk {cfg.chunk_size}, top camera {h}x{w}, '
    f'{"bf16" if args.bf16 else "fp32"}',
    flush=True,
  )

  pol = None
  if not {'latency', 'eval'} <= skip:
    t0 = time.perf_counter()
    variables = jax.jit(lambda r: model_lib.init_params(cfg, r, (h, w)))(jax.random.PRNGKey(0))
    pol = policy_lib.from_variables(
      cfg, variables, policy_lib.identity_stats(), image_size=(h, w), bf16=args.bf16
    )
    print(
      f'  init {time.perf_counter() - t0:.1f} s, {model_lib.count_params(variables["params"]):,} params',
      flush=True,
    )

  if 'latency' not in skip:
    obs = {'qpos': jnp.zeros((1, 14)), 'images': jnp.zeros((1, 1, h, w, 3), jnp.uint8)}
    t0 = time.perf_counter()
    pol.act(pol.params, obs).block_until_ready()
    compile_s = time.perf_counter() - t0
    med, best = _timeit(lambda: pol.act(pol.params, obs).block_until_ready(), args.latency_iters)
    out['latency'] = {'batch': 1, 'median_ms': med * 1e3, 'min_ms': best * 1e3, 'compile_s': compile_s}
    print(
      f'latency   batch 1: median {med * 1e3:.2f} ms, min {best * 1e3:.2f} ms per query '
      f'(compile {compile_s:.1f} s; the original reports ~10 ms on a GPU)',
      flush=True,
    )

  if 'ensemble' not in skip:
    out['ensemble'] = bench_ensemble(args.episode_len, cfg.chunk_size, _ints(args.ensemble_batch))

  if 'eval' not in skip:
    from envs_mjx import registry  # pylint: disable=import-outside-toplevel

    env = registry.make(args.task, 'joint')
    rows = []
    base = None
    for n in _ints(args.eval_envs):
      kw = dict(
        chunk_size=cfg.chunk_size,
        num_envs=n,
        episode_len=args.eval_episode_len,
        group_size=min(args.group_size, n),
        cameras=pol.cameras,
        image_size=(h, w),
        temporal_agg=True,
        record=False,
      )
      first = evaluate.evaluate(env, pol.act, pol.params, **kw)  # compiles; first run warms up
      res = evaluate.evaluate(env, pol.act, pol.params, seed=1, **kw)  # cached executable, timed
      res.compile_s = first.compile_s
      sps = res.env_steps_per_s
      base = sps if base is None else base
      rows.append(
        {
          'num_envs': n,
          'group_size': res.group_size,
          'env_steps_per_s': sps,
          'compile_s': res.compile_s,
          'rollout_s': res.run_s,
          'speedup_vs_first': sps / base,
        }
      )
      print(
        f'eval      {n:5d} envs x {args.eval_episode_len} steps (temporal ensemble, render + query '
        f'every step): {sps:9.1f} env-steps/s ({sps / base:.1f}x the {_ints(args.eval_envs)[0]}-env '
        f'rate), rollout {res.run_s:.1f} s, compile {res.compile_s:.1f} s',
        flush=True,
      )
    out['eval'] = rows

  if args.json:
    with open(args.json, 'w') as f:
      json.dump(out, f, indent=1)


if __name__ == '__main__':
  import sys

  main(sys.argv[1:])
