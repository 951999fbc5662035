"""Inference benchmarks: policy query latency, temporal-ensemble step cost, evaluation throughput.

  python -m experiments.bench infer [flags]            (dispatcher)
  python -m experiments.bench.infer [flags]

1. Single-query latency of ``act`` (batch 1, paper config, 480x640 top camera by default).
2. Per-step cost of temporal ensembling, measured in the same run for the ring buffer
   (act_jax.ensemble, O(K^2 A) memory) and the original's growing-array formula (a T x (T+K) x A
   array of every prediction, written here in JAX with fixed shapes), and their ratio.
3. One control step of the evaluation taken apart (``step``): at the evaluation's group size, the
   camera render (previous and culled renderer), the policy query, the temporal-ensemble update and
   the env step (its physics substeps) each jitted alone, and the whole scan body, in ms per step
   and as shares of the whole; says where an evaluation's time goes on this device.
4. Closed-loop evaluation throughput (env-steps/s, compile excluded) and compile time for each
   ``--eval_envs`` count with the same policy, rendering its camera every step, with the temporal
   ensemble (query every step) and open loop (query every K steps), each with the previous renderer
   (``old``: culling=False, every ray against every geom) and the culled one (``new``) in the same
   run; new/old is the ratio of their env-steps/s.

The defaults are the paper's sizes (for a GPU); shrink them for CPU, e.g.
  --hidden_dim=64 --dim_feedforward=256 --enc_layers=2 --chunk_size=20 --image_size=64x80
  --eval_envs=1,64 --eval_episode_len=20
"""

from __future__ import annotations

import functools
import time
from typing import Sequence

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from act_jax import ensemble, evaluate, model as model_lib, policy as policy_lib
from envs_mjx import registry, render as render_lib
from envs_mjx.constants import parse_image_size
from act_jax import atomic_io

FLAGS = flags.FLAGS
PROG = 'python -m experiments.bench infer'


def define_flags() -> None:
  """The benchmark's flags (defined once, when it runs, so that importing the module defines none)."""
  if 'eval_envs' in FLAGS:
    return
  flags.DEFINE_integer('hidden_dim', 512, 'transformer width')
  flags.DEFINE_integer('dim_feedforward', 3200, 'feed-forward width')
  flags.DEFINE_integer('nheads', 8, 'attention heads')
  flags.DEFINE_integer('enc_layers', 4, 'encoder layers')
  flags.DEFINE_integer('dec_layers', 1, 'decoder layers (the original runs 1 of its 7)')
  flags.DEFINE_integer('chunk_size', 100, 'K, actions per query')
  flags.DEFINE_string('image_size', '480x640', 'HxW of the top camera')
  flags.DEFINE_bool('bf16', False, 'model compute in bfloat16')
  flags.DEFINE_integer('latency_iters', 20, 'timed single queries')
  flags.DEFINE_integer('episode_len', 400, 'T of the ensembling comparison')
  flags.DEFINE_string('ensemble_batch', '1,64', 'rollout batch sizes for the ensembling comparison')
  flags.DEFINE_string('eval_envs', '1,64,1000', 'env counts for the throughput measurement')
  flags.DEFINE_integer('eval_episode_len', 400, 'control steps per evaluation episode')
  flags.DEFINE_integer('group_size', 1000, 'envs per compiled evaluation scan')
  flags.DEFINE_string(
    'renderers', 'old,new', 'renderers of the evaluation: comma list of old (culling=False), new'
  )
  flags.DEFINE_string(
    'modes', 'te,open', 'evaluation modes: comma list of te (temporal ensemble), open (open loop)'
  )
  flags.DEFINE_string('task', 'transfer_cube', 'evaluation task')
  flags.DEFINE_string('skip', '', 'comma list of parts to skip: latency,ensemble,step,eval')
  flags.DEFINE_integer('step_iters', 5, 'timed calls per component of the step breakdown')
  flags.DEFINE_bool(
    'step_closed_params',
    False,
    'step breakdown: also time the scan body with the parameters closed over (compile-time constants) '
    'instead of passed as an argument',
  )
  flags.DEFINE_string('json', None, 'also write the numbers to this JSON file')


def _choices(text: str, allowed: Sequence[str], flag: str) -> list[str]:
  vals = [v for v in text.split(',') if v]
  if not vals or set(vals) - set(allowed):
    raise ValueError(f'--{flag}={text!r}: give a comma list of {", ".join(allowed)}.')
  return vals


def _ints(s: str) -> list[int]:
  out = [int(x) for x in s.split(',') if x.strip()]
  if not out or min(out) < 1:
    raise ValueError(f'expected a comma list of positive integers, got {s!r}.')
  return out


def _model_config():
  c = model_lib.default_config()
  c.hidden_dim, c.dim_feedforward, c.nheads = FLAGS.hidden_dim, FLAGS.dim_feedforward, FLAGS.nheads
  c.enc_layers, c.dec_layers, c.chunk_size = FLAGS.enc_layers, FLAGS.dec_layers, FLAGS.chunk_size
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
  return jnp.zeros((batch, t_len, t_len + k, a), jnp.float32)  # (B, T, T+K, A)


def original_agg_step(all_time_actions, chunk, t, m: float = 0.01):
  """all_time_actions[[t], t:t+K] = chunk; mean of the populated column t with exp weights."""

  def one(buf, c):
    buf = jax.lax.dynamic_update_slice(buf, c[None], (t, t, 0))  # row t, columns t..t+K-1
    col = jax.lax.dynamic_slice_in_dim(buf, t, 1, axis=1)[:, 0]  # (T, A) every prediction for t
    populated = jnp.all(col != 0, axis=1)  # (T,)
    i = jnp.cumsum(populated) - 1  # index among the populated rows, oldest first
    w = jnp.where(populated, jnp.exp(-m * i), 0.0)
    return buf, (w[:, None] * col).sum(0) / w.sum()

  return jax.vmap(one)(all_time_actions, chunk)


def bench_ensemble(t_len: int, k: int, batches: Sequence[int], a: int = 14) -> list[dict]:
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


def bench_step(pol, h: int, w: int, chunk_size: int) -> list[dict]:
  """ms per control step of each part of the evaluation's scan body at the first --eval_envs count's
  group size (each part jitted alone on the same states, timed after a compiling call)."""
  n = _ints(FLAGS.eval_envs)[0]
  g = evaluate.group_size_for(min(FLAGS.group_size, n), n)
  env = registry.make(FLAGS.task, 'joint')
  state = jax.jit(jax.vmap(env.reset))(evaluate.env_keys(0, g))
  mx = env.mjx_model
  bs = render_lib.block_size_for(g, h * w)
  cam = pol.cameras[0] if pol.cameras else 'top'

  def images(data, culling):
    one = lambda d: evaluate.render_physics(mx, d, cam, h, w, block_size=bs, culling=culling)
    return jnp.stack([jax.vmap(one)(data)] * max(len(pol.cameras), 1), axis=1)  # (B, N_cam, H, W, 3)

  imgs = jax.jit(lambda d: images(d, True))(state.data)
  obs = {'qpos': state.obs['qpos'].astype(jnp.float32), 'images': imgs}
  buf = ensemble.init(chunk_size, 14, (g,))
  chunk = jnp.zeros((g, chunk_size, 14), jnp.float32)
  action = state.obs['qpos'].astype(jnp.float32)

  def whole(params, state, buf):  # the scan body of a TE evaluation (query every step), record=False
    o = {'qpos': state.obs['qpos'].astype(jnp.float32), 'images': images(state.data, True)}
    buf, a = ensemble.update(buf, pol.act(params, o).astype(jnp.float32), jnp.int32(3))
    return jax.vmap(env.step)(state, a), buf

  parts = [
    ('render (old)', jax.jit(lambda d: images(d, False)), (state.data,)),
    ('render (new)', jax.jit(lambda d: images(d, True)), (state.data,)),
    ('policy query', jax.jit(pol.act), (pol.params, obs)),
    ('ensemble update', jax.jit(lambda b, c: ensemble.update(b, c, jnp.int32(3))), (buf, chunk)),
    ('env step (physics)', jax.jit(jax.vmap(env.step)), (state, action)),
    # the parameters are an argument of the program, as in act_jax.evaluate's rollout
    ('whole step (new)', jax.jit(whole), (pol.params, state, buf)),
  ]
  if FLAGS.step_closed_params:  # the parameters closed over: constants folded into the program
    parts.append(('whole, params const', jax.jit(functools.partial(whole, pol.params)), (state, buf)))
  rows = []
  print(f'one control step at {g} envs, {h}x{w}, {FLAGS.step_iters} timed calls each:', flush=True)
  for name, fn, args in parts:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    med, _ = _timeit(lambda fn=fn, args=args: jax.block_until_ready(fn(*args)), FLAGS.step_iters)
    rows.append({'part': name, 'envs': g, 'ms_per_step': med * 1e3, 'compile_s': compile_s})
  total = sum(
    r['ms_per_step']
    for r in rows
    if r['part'] in {'render (new)', 'policy query', 'ensemble update', 'env step (physics)'}
  )
  for r in rows:
    r['share_of_parts'] = (
      r['ms_per_step'] / total if not r['part'].startswith(('whole', 'render (old)')) else None
    )
    share = f"{r['share_of_parts']:6.1%}" if r['share_of_parts'] is not None else f"{'-':>6}"
    print(
      f"  {r['part']:20s} {r['ms_per_step']:10.2f} ms  {share}  (compile {r['compile_s']:.1f} s)", flush=True
    )
  print(f'  sum of the new parts {total:.2f} ms; the scan body fuses them into one program', flush=True)
  return rows


def bench_eval(pol, h: int, w: int, chunk_size: int) -> list[dict]:
  """Closed-loop env-steps/s (compile excluded) and compile seconds per env count x mode x renderer."""
  renderers = _choices(FLAGS.renderers, ('old', 'new'), 'renderers')
  modes = _choices(FLAGS.modes, ('te', 'open'), 'modes')
  env = registry.make(FLAGS.task, 'joint')
  rows = []
  print(
    f"{'envs':>6} {'mode':>5} {'renderer':>8} {'env-steps/s':>12} {'rollout s':>10} {'compile s':>10} "
    f"{'new/old':>8}",
    flush=True,
  )
  for n in _ints(FLAGS.eval_envs):
    g = evaluate.group_size_for(min(FLAGS.group_size, n), n)
    for mode in modes:
      rates = {}
      for name in renderers:
        render_fn = functools.partial(
          evaluate.render_physics, block_size=render_lib.block_size_for(g, h * w), culling=name == 'new'
        )
        kw = dict(
          chunk_size=chunk_size,
          num_envs=n,
          episode_len=FLAGS.eval_episode_len,
          group_size=g,
          cameras=pol.cameras,
          image_size=(h, w),
          temporal_agg=mode == 'te',
          render_fn=render_fn,
          record=False,
        )
        first = evaluate.evaluate(env, pol.act, pol.params, **kw)  # compiles; the first run warms up
        res = evaluate.evaluate(env, pol.act, pol.params, seed=1, **kw)  # cached executable, timed
        rates[name] = res.env_steps_per_s
        ratio = rates['new'] / rates['old'] if len(rates) == 2 else None
        row = {
          'num_envs': n,
          'group_size': res.group_size,
          'mode': mode,
          'renderer': name,
          'env_steps_per_s': res.env_steps_per_s,
          'rollout_s': res.run_s,
          'compile_s': first.compile_s,
          'new_over_old': ratio,
        }
        rows.append(row)
        print(
          f"{n:>6} {mode:>5} {name:>8} {res.env_steps_per_s:12.1f} {res.run_s:10.1f} {first.compile_s:10.1f} "
          f"{f'{ratio:8.2f}' if ratio else f'{chr(45):>8}'}",
          flush=True,
        )
  return rows


def run() -> dict:
  """Runs the parts of the parsed FLAGS; prints them and returns the numbers."""
  skip = {s for s in FLAGS.skip.split(',') if s}
  bad = skip - {'latency', 'ensemble', 'step', 'eval'}
  if bad:
    raise ValueError(f'--skip takes latency, ensemble, step, eval; got {sorted(bad)}.')
  h, w = parse_image_size(FLAGS.image_size)
  cfg = _model_config()
  names = ('hidden_dim', 'dim_feedforward', 'nheads', 'enc_layers', 'dec_layers', 'chunk_size', 'image_size')
  names += ('bf16', 'episode_len', 'ensemble_batch', 'eval_envs', 'eval_episode_len', 'group_size', 'task')
  out = {
    'device': jax.devices()[0].device_kind,
    'config': {k: FLAGS[k].value for k in names + ('renderers', 'modes')},
  }
  print(
    f'bench infer on {out["device"]}: hidden {cfg.hidden_dim}, ff {cfg.dim_feedforward}, enc '
    f'{cfg.enc_layers}, dec {cfg.dec_layers}, chunk {cfg.chunk_size}, top camera {h}x{w}, '
    f'{"bf16" if FLAGS.bf16 else "fp32"}',
    flush=True,
  )

  pol = None
  if not {'latency', 'step', 'eval'} <= skip:
    t0 = time.perf_counter()
    variables = jax.jit(lambda r: model_lib.init_params(cfg, r, (h, w)))(jax.random.PRNGKey(0))
    pol = policy_lib.from_variables(
      cfg, variables, policy_lib.identity_stats(), image_size=(h, w), bf16=FLAGS.bf16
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
    med, best = _timeit(lambda: pol.act(pol.params, obs).block_until_ready(), FLAGS.latency_iters)
    out['latency'] = {'batch': 1, 'median_ms': med * 1e3, 'min_ms': best * 1e3, 'compile_s': compile_s}
    print(
      f'latency   batch 1: median {med * 1e3:.2f} ms, min {best * 1e3:.2f} ms per query '
      f'(compile {compile_s:.1f} s; the original reports ~10 ms on a GPU)',
      flush=True,
    )

  if 'ensemble' not in skip:
    out['ensemble'] = bench_ensemble(FLAGS.episode_len, cfg.chunk_size, _ints(FLAGS.ensemble_batch))

  if 'step' not in skip:
    out['step'] = bench_step(pol, h, w, cfg.chunk_size)

  if 'eval' not in skip:
    out['eval'] = bench_eval(pol, h, w, cfg.chunk_size)

  if FLAGS.json:
    atomic_io.write_json_atomic(FLAGS.json, out)
  return out


def main(argv: Sequence[str]) -> None:
  """`python -m experiments.bench infer [flags]`: argv holds the flags only."""
  define_flags()
  FLAGS([PROG, *argv])
  run()


if __name__ == '__main__':
  define_flags()
  app.run(lambda argv: run())
