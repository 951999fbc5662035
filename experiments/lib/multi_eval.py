"""Closed-loop evaluation of every model of a multi-model workdir (act_jax.multi_model) in one program.

`run(checkpoint_eval.settings(WORKDIR, ...), model_dirs)` loads model i's checkpoint from
WORKDIR/model_<i>/ for every i and evaluates all of them on the same start states in one vmapped
rollout: the env batch holds N copies of each start (env e of model i at position e*N + i), and the
policy reshapes each group's observations to (envs, N, ...) and vmaps the policy over the stacked
parameters and normalisation stats, so each model acts on its own copy of each start. Groups are
multiples of N envs (on the CPU at most constants.CPU_MAX_BATCH envs: N <= 8 there).

Outputs, in OUT (default WORKDIR/eval/<checkpoint>_<mode>_n<envs>_seed<S>/): OUT/model_<i>/ holds
model i's results.json, videos and joint plot exactly as `experiments.eval --workdir=WORKDIR/model_<i>`
writes them for the same starts, and OUT/results.json the table: each model's success (paper metric,
strict) with Wilson 95 % intervals, and their mean +- sd over the models.
"""

from __future__ import annotations

import dataclasses
import os
import time
import types
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from act_jax import evaluate, folder_lock, multi_model
from act_jax import policy as policy_lib
from envs_mjx import constants, registry
from experiments.lib import checkpoint_eval, eval_sweep
from act_jax.atomic_io import write_json_atomic


def stacked_policy(act, n: int, impl: str = 'vmap'):
  """`policy(params (N, ...), obs (G*N, ...)) -> (G*N, K, A)`: `act` mapped over N stacked policy params,
  env j of the batch going to model j % N, by IMPL (act_jax.multi_model.map_models: 'vmap', 'conv_loop'
  with one plain convolution per model, 'unroll')."""
  mapped = multi_model.map_models(act, impl, (0, 0))

  def policy(params, obs):
    g = obs['qpos'].shape[0] // n
    per = jax.tree.map(lambda x: jnp.swapaxes(x.reshape(g, n, *x.shape[1:]), 0, 1), dict(obs))  # (N, G, ...)
    chunk = mapped(params, per)  # (N, G, K, A)
    return jnp.swapaxes(chunk, 0, 1).reshape(g * n, *chunk.shape[2:])

  return policy


def split_result(res: evaluate.EvalResult, i: int, n: int) -> evaluate.EvalResult:
  """Model i's envs (every n-th, from i) of an evaluation over n interleaved models."""
  fields = {}
  for f in dataclasses.fields(res):
    v = getattr(res, f.name)
    fields[f.name] = v[i::n] if isinstance(v, np.ndarray) else v
  fields['env_ids'] = res.env_ids[i::n]
  return evaluate.EvalResult(**fields)


def _mean_sd(values: Sequence[float]) -> dict:
  v = np.asarray(values, np.float64)
  return {'mean': float(v.mean()), 'sd': float(v.std(ddof=1)) if len(v) > 1 else 0.0, 'n': int(len(v))}


def run(args: types.SimpleNamespace, dirs: Sequence[str]) -> dict:
  """Evaluates the models in DIRS on the same starts in one program; returns OUT/results.json's dict."""
  t_start = time.perf_counter()
  sweep, video_size = checkpoint_eval.check_settings(args)
  if len(sweep) > 1:
    raise ValueError(
      'an --ensemble_m / --query_period sweep evaluates one model; pass --workdir=WORKDIR/model_<i> for a '
      'sweep of one model of this multi-model workdir.'
    )
  n = len(dirs)
  cap = constants.CPU_MAX_BATCH if jax.default_backend() == 'cpu' else None
  if cap is not None and n > cap:
    raise ValueError(
      f'{args.workdir} holds {n} models, more than the {cap} envs of one CPU program; evaluate its '
      'model_<i> folders in parts (--workdir=WORKDIR/model_<i>).'
    )
  pols = [policy_lib.load_policy(d, which=args.which, step=args.step, bf16=args.bf16) for d in dirs]
  p0 = pols[0]
  for d, p in zip(dirs, pols):
    if (p.chunk_size, p.cameras, p.image_size, p.task) != (p0.chunk_size, p0.cameras, p0.image_size, p0.task):
      raise ValueError(
        f'{d} is not a model of the same program as {dirs[0]} (chunk, cameras, image size or task).'
      )
    if jax.tree.structure(p.params) != jax.tree.structure(p0.params):
      raise ValueError(f'{d} holds parameters of another layout than {dirs[0]}.')
  setting = sweep[0]
  eval_sweep.check_periods(sweep, p0.chunk_size)
  task = checkpoint_eval.resolve_task(p0.task, args.task, args.workdir)
  cameras = checkpoint_eval.resolve_cameras(p0.cameras, args.cameras)
  env = registry.make(task, 'joint')
  episode_len = int(env.config.episode_len if args.episode_len is None else args.episode_len)
  load_s = time.perf_counter() - t_start
  mode = 'temporal_agg' if setting['temporal_agg'] else 'open_loop'
  steps = sorted({p.step for p in pols})
  name = f'{p0.which}{steps[0] if len(steps) == 1 else "_steps"}_{mode}'
  out_dir = args.out or os.path.join(args.workdir, 'eval', f'{name}_n{args.num_envs}_seed{args.seed}')

  with folder_lock.hold(out_dir, 'evaluation folder'):
    envs_per_group = max(1, min(args.group_size, args.num_envs, (cap or n * args.group_size) // n))
    keys = evaluate.env_keys(args.seed, args.num_envs)
    if not args.quiet:
      print(
        f'act-jax eval: {n} models of {args.workdir} in one program ({p0.which} steps '
        f'{[p.step for p in pols]}), {task}, {eval_sweep.describe(setting, p0.chunk_size)}, '
        f'{args.num_envs} envs each ({envs_per_group} x {n} per group), device {jax.devices()[0].device_kind}',
        flush=True,
      )
      print(checkpoint_eval.compile_note(envs_per_group * n, episode_len, cameras), flush=True)
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *[p.params for p in pols])
    res = evaluate.evaluate(
      env,
      stacked_policy(p0.act, n, multi_model.resolve_impl(p0.config.multi_impl)),
      params,
      chunk_size=p0.chunk_size,
      reset_keys=jnp.repeat(keys, n, axis=0),  # env e of model i at e * n + i
      env_ids=np.repeat(np.arange(args.num_envs, dtype=np.int32), n),
      episode_len=episode_len,
      group_size=envs_per_group * n,
      cameras=cameras,
      image_size=p0.image_size,
      temporal_agg=setting['temporal_agg'],
      m=setting['m'],
      query_period=setting['query_period'],
      verbose=not args.quiet,
    )
    ctx = dict(
      task=task,
      cameras=cameras,
      env=env,
      episode_len=episode_len,
      load_s=load_s,
      video_size=video_size,
      device=jax.devices()[0].device_kind,
      num_devices=jax.device_count(),
    )
    quiet = types.SimpleNamespace(**{**vars(args), 'quiet': True})
    models = []
    for i, (d, p) in enumerate(zip(dirs, pols)):
      r = checkpoint_eval.write_results(
        quiet,
        dict(ctx, pol=p),
        setting,
        os.path.join(out_dir, f'model_{i}'),
        split_result(res, i, n),
        t_start,
      )
      models.append(r)
    table = {
      'workdir': os.path.abspath(args.workdir),
      'task': task,
      'num_models': n,
      'num_envs': args.num_envs,
      'seed': args.seed,
      'mode': mode,
      'checkpoint': {'which': p0.which, 'steps': [p.step for p in pols]},
      'models': [
        {
          'model_dir': os.path.abspath(d),
          'step': p.step,
          'success': r['success'],
          'strict_success': r.get('strict_success'),
          'mean_return': r['mean_return'],
          'results': os.path.join(r['out_dir'], 'results.json'),
        }
        for d, p, r in zip(dirs, pols, models)
      ],
      'success': _mean_sd([r['success']['rate'] for r in models]),
      'mean_return': _mean_sd([r['mean_return'] for r in models]),
      'timing': {
        'load_s': load_s,
        'compile_s': res.compile_s,
        'rollout_s': res.run_s,
        'env_steps_per_s': res.env_steps_per_s,
        'group_size': res.group_size,
        'total_s': time.perf_counter() - t_start,
      },
    }
    if all(r.get('strict_success') for r in models):
      table['strict_success'] = _mean_sd([r['strict_success']['rate'] for r in models])
    write_json_atomic(os.path.join(out_dir, 'results.json'), table)
  if not args.quiet:
    print(format_table(table))
    print(f'Wrote {out_dir}/results.json and model_<i>/ per model')
  table['out_dir'] = out_dir
  return table


def format_table(table: dict) -> str:
  """Per-model success with Wilson 95 % intervals, then the mean +- sd over the models."""

  def pct(s):
    return f'{s["rate"] * 100:5.1f}% [{s["ci95"][0] * 100:5.1f}, {s["ci95"][1] * 100:5.1f}]'

  lines = [f'{"model":>5} {"step":>6} {"success (paper) [95% CI]":>26} {"strict [95% CI]":>26}']
  for i, m in enumerate(table['models']):
    strict = pct(m['strict_success']) if m.get('strict_success') else '-'
    lines.append(f'{i:5d} {m["step"]:6d} {pct(m["success"]):>26} {strict:>26}')
  s = table['success']
  line = f'mean +- sd over {s["n"]} models: success {s["mean"] * 100:.1f} +- {s["sd"] * 100:.1f}%'
  if 'strict_success' in table:
    st = table['strict_success']
    line += f', strict {st["mean"] * 100:.1f} +- {st["sd"] * 100:.1f}%'
  return '\n'.join(lines + [line])
