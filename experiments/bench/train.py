"""Training throughput: step time, samples/s, model FLOP utilisation, share of time rendering.

  python -m experiments.bench train [--config=paper|tiny|PATH] [--batches=8,64,128]
      [--dtypes=float32,bfloat16] [--steps=10] [--height=H --width=W] [--peak_tflops=X]
      [--rays_per_step=0,4194304]   (renderer block sizes to compare, one row each)
      [--profile=DIR]   (trace each row's steps; prints device time by kernel and category)
      [--set KEY=VALUE ...]   (config overrides for every row, e.g. --set model.maxpool_impl=strided_max)
      [--variants='base;KEY=VALUE,KEY=VALUE;...']   (config variants to compare, one row group each)
      [--num_models=1,2,4,8 [--multi_impls=vmap,conv_loop,unroll]]   (N models in one program, by each
                                implementation, against N separate programs)

For every (dtype, batch) it times three jitted functions on the same synthetic state-only
data (physics qpos of the task scene, rendered in-graph like a real run):
  full   the train step as used in training: sample + render + forward/backward + AdamW
         (timed back to back like the training loop, and one call at a time: sync_ms);
  model  the same step on a pre-rendered batch (no sampling or rendering);
  render sample + render only.
Model FLOPs are the matmul + convolution FLOPs of the step's jaxpr (forward, backward; counted
from the shapes, see `jaxpr_flops`); XLA's own cost analysis of the compiled step is printed beside
them (on GPU it can leave out library calls such as cuDNN convolutions). MFU = model FLOPs / step
time / dense peak of the row's arithmetic: bf16 tensor cores for bfloat16, TF32 tensor cores for
float32 (the paper config's `matmul_precision='tensorfloat32'`), plain fp32 for float32-full.
Batches run in increasing order; the first that does not fit in memory ends the
list for that dtype ("largest batch that fits" is the last one printed). Ratios are
against the first (variant, dtype, batch) of the run.

--variants: ';'-separated variants, each 'base' (no change) or a ','-separated list of KEY=VALUE
config overrides (applied on top of --config, --set and --fold_bn); every variant runs all rows,
labelled v0, v1, ... (legend printed first) so that 'x base' compares them in one process, e.g.
  --variants='base;model.fold_frozen_bn=True;model.fold_frozen_bn=True,model.stem_space_to_depth=True'
VALUEs are Python literals where they parse as one (True, 3, 0.5, ('top',)), true/false as booleans,
anything else a string; KEY must be an existing config field.

--num_models=1,2,4,...: multi-model training instead (act_jax.multi_model). For every (dtype, batch)
and N it times the full step of N models in one program (seeds 0..N-1, on the same synthetic
data) back to back by every implementation of --multi_impls ('vmap': every op batched over the
models, convolutions grouped; 'conv_loop': vmap with one plain convolution per model; 'unroll': the
one-model step N times in the program), and, in the same run, N separate single-model programs: the single-model step
called on N states in turn per step, as N training processes sharing the device one after another
would. Printed: the N-model step time, the N separate steps' total, per-model samples/s of each,
the speed-up (separate / vmapped), and the N-model step time and per-model throughput against one model
alone (the goal: 8 models in at most 2x one model's step time, >= 4x its per-model throughput).
"""

from __future__ import annotations

import ast
import importlib.util
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags
from mujoco import mjx

from act_jax import data as data_lib
from act_jax import multi_model
from act_jax import train as train_lib
from envs_mjx import scene
from experiments.lib import cli, trace_reader
from act_jax.atomic_io import write_json_atomic
from experiments.bench.common import (
  FP32_PRECISION,
  device_counts,
  is_out_of_memory,
  jaxpr_flops,
  peak_flops,
  scaling_efficiency,
  time_back_to_back,
)


def load_config(name: str):
  path = name
  if not os.path.exists(path):
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'configs', f'{name}.py')
  if not os.path.exists(path):
    raise ValueError(f'config {name!r} is neither a file nor a preset in experiments/configs/.')
  spec = importlib.util.spec_from_file_location('bench_config', path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config()


def parse_overrides(items) -> list[tuple[str, object]]:
  """['model.x=True', ...] -> [('model.x', True), ...] (values as in the module docstring)."""

  out = []
  for item in items:
    key, sep, text = item.partition('=')
    if not sep or not key.strip():
      raise ValueError(f'config override {item!r} is not KEY=VALUE.')
    text = text.strip()
    if text.lower() in ('true', 'false'):
      value = text.lower() == 'true'
    else:
      try:
        value = ast.literal_eval(text)
      except (ValueError, SyntaxError):
        value = text
    out.append((key.strip(), value))
  return out


def apply_overrides(config, overrides) -> None:
  """Sets each (dotted key, value) on `config` in place; unknown keys and ill-typed values raise
  ValueError naming the key."""
  for key, value in overrides:
    *parents, leaf = key.split('.')
    node = config
    for name in parents:
      node = node.get(name) if hasattr(node, 'get') else None
    if node is None or not hasattr(node, 'keys') or leaf not in node.keys():
      raise ValueError(f'unknown config key {key!r} (no such field in the config).')
    try:
      node[leaf] = value
    except TypeError as e:
      raise ValueError(f'config key {key!r} cannot take {value!r}: {e}') from e


def parse_variants(spec: str) -> list[tuple[str, list[tuple[str, object]]]]:
  """--variants -> [(label, overrides), ...]; '' -> one unlabelled base variant."""
  parts = [v.strip() for v in spec.split(';') if v.strip()]
  if not parts:
    return [('base', [])]
  return [
    (f'v{i}', [] if v == 'base' else parse_overrides(x for x in v.split(',') if x.strip()))
    for i, v in enumerate(parts)
  ]


def _time(fn, args, steps: int) -> float:
  """Median seconds per call after one warm-up call (args fixed; outputs discarded)."""

  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(steps):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t)
  times.sort()
  return times[len(times) // 2]


def _flops(compiled) -> float | None:
  ca = compiled.cost_analysis()
  if isinstance(ca, (list, tuple)):
    ca = ca[0] if ca else {}
  f = (ca or {}).get('flops')
  return float(f) if f and f > 0 else None


# Switches that compute the same function with extra arithmetic: the space-to-depth stem convolves
# 8x8 taps of which 15 are zeros where the model has a 7x7 kernel. MFU counts the model's FLOPs, so
# they are counted with these set as here (see model_flops).
SAME_FUNCTION_FLOP_SETTINGS = {'stem_space_to_depth': False}


def model_flops(config, state, batch, key, mesh) -> float:
  """FLOPs of one train step of the model as defined (jaxpr count), whatever implementation switches
  of SAME_FUNCTION_FLOP_SETTINGS the row uses."""

  flop_config = config.copy_and_resolve_references()
  with flop_config.unlocked():
    for k, v in SAME_FUNCTION_FLOP_SETTINGS.items():
      flop_config.model[k] = v
  state = state.replace(apply_fn=train_lib.default_model(flop_config).apply)
  return jaxpr_flops(jax.make_jaxpr(train_lib.make_train_step(flop_config, mesh=mesh))(state, batch, key))


def bench_one(
  config,
  batch: int,
  dtype: str,
  steps: int,
  mx_render,
  nq: int,
  qpos0,
  parts: str = 'full',
  devices: int = 0,
  profile_dir: str | None = None,
  profile_steps: int = 3,
):
  config = config.copy_and_resolve_references()
  with config.unlocked():
    config.batch_size = batch
    config.model.dtype = 'bfloat16' if dtype == 'bfloat16' else 'float32'
    if dtype in FP32_PRECISION:
      config.model.matmul_precision = FP32_PRECISION[dtype]
  mesh = train_lib.make_mesh(jax.devices()[:devices] if devices else None)
  train_lib.check_batch_divisible(config, mesh)
  rng = np.random.default_rng(0)
  e_n, t_len = 8, max(2 * config.model.chunk_size, 50)
  phys = np.tile(np.asarray(qpos0, np.float32)[None, None], (e_n, t_len, 1))
  k = min(16, nq)  # jiggle the arm joints so the rendered images vary
  phys[..., :k] += 0.05 * rng.normal(size=(e_n, t_len, k)).astype(np.float32)
  data = data_lib.EpisodeData(
    qpos=rng.normal(size=(e_n, t_len, 14)).astype(np.float32),
    action=rng.normal(size=(e_n, t_len, 14)).astype(np.float32),
    lengths=np.full((e_n,), t_len, np.int32),
    action_pad=np.zeros(14, np.float32),
    physics_qpos=phys,
  )
  data = train_lib.replicate(data, mesh)
  state = train_lib.replicate(train_lib.create_train_state(config, jax.random.PRNGKey(0)), mesh)
  key = jax.random.PRNGKey(1)

  full = train_lib.jit_train_step(
    train_lib.make_train_step(config, render_fn=mx_render, mesh=mesh), mesh, donate=False
  )

  def render_only(data, key):
    b = train_lib._get_batch(config, data, key, jnp.int32(0))  # pylint: disable=protected-access
    b = jax.lax.with_sharding_constraint(
      b, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec('data'))
    )
    return dict(b, images=mx_render(b.pop('physics_qpos')))

  render_jit = jax.jit(render_only)
  batch_in = jax.block_until_ready(render_jit(data, key))
  batch_in = {k: batch_in[k] for k in ('qpos', 'actions', 'is_pad', 'images')}
  model = train_lib.jit_train_step(
    train_lib.make_train_step(config, mesh=mesh), mesh, donate=False, batch_input=True
  )
  t0 = time.perf_counter()
  model_c = model.lower(state, batch_in, key).compile()
  full_c = full.lower(state, data, key).compile() if parts == 'full' else None
  compile_s = time.perf_counter() - t0
  flops = model_flops(config, state, batch_in, key, mesh)

  t_model = time_back_to_back(model_c, (state, batch_in, key), steps)
  if parts == 'full':
    t_full = time_back_to_back(full_c, (state, data, key), steps)
    t_sync = _time(full_c, (state, data, key), steps)
    t_render = time_back_to_back(render_jit, (data, key), steps)
  else:
    t_full, t_render, t_sync = t_model, None, _time(model_c, (state, batch_in, key), steps)
  if profile_dir:  # trace back-to-back calls of the row's step (see experiments.analysis.profile_trace)
    fn, args = (full_c, (state, data, key)) if parts == 'full' else (model_c, (state, batch_in, key))
    with jax.profiler.trace(profile_dir):
      jax.block_until_ready([fn(*args) for _ in range(profile_steps)])
  return dict(
    t_full=t_full,
    t_model=t_model,
    t_render=t_render,
    t_sync=t_sync,
    flops=flops,
    compile_s=compile_s,
    xla_flops=_flops(model_c),
  )


def _synthetic_data(config, nq: int, qpos0, mesh) -> data_lib.EpisodeData:
  """bench_one's synthetic state-only episodes (8 of max(2 x chunk, 50) steps), replicated on the mesh."""
  rng = np.random.default_rng(0)
  e_n, t_len = 8, max(2 * config.model.chunk_size, 50)
  phys = np.tile(np.asarray(qpos0, np.float32)[None, None], (e_n, t_len, 1))
  k = min(16, nq)  # jiggle the arm joints so the rendered images vary
  phys[..., :k] += 0.05 * rng.normal(size=(e_n, t_len, k)).astype(np.float32)
  data = data_lib.EpisodeData(
    qpos=rng.normal(size=(e_n, t_len, 14)).astype(np.float32),
    action=rng.normal(size=(e_n, t_len, 14)).astype(np.float32),
    lengths=np.full((e_n,), t_len, np.int32),
    action_pad=np.zeros(14, np.float32),
    physics_qpos=phys,
  )
  return train_lib.replicate(data, mesh)


def bench_models(
  config, batch: int, dtype: str, steps: int, mx_render, nq: int, qpos0, counts, impls=('vmap',), on_row=None
) -> list[dict]:
  """Per N in COUNTS and implementation in IMPLS (act_jax.multi_model.MULTI_IMPLS): {'n', 'impl',
  't_multi' (s per N-model step), 't_separate' (s for N single-model steps), 'compile_s'}; 't_one'
  (one model's step) is the same in every row. ON_ROW(row) is called as each row is measured."""
  config = config.copy_and_resolve_references()
  with config.unlocked():
    config.batch_size = batch
    config.model.dtype = 'bfloat16' if dtype == 'bfloat16' else 'float32'
    if dtype in FP32_PRECISION:
      config.model.matmul_precision = FP32_PRECISION[dtype]
  mesh = train_lib.make_mesh()
  train_lib.check_batch_divisible(config, mesh)
  data = _synthetic_data(config, nq, qpos0, mesh)
  single = train_lib.jit_train_step(
    train_lib.make_train_step(config, render_fn=mx_render, mesh=mesh), mesh, donate=False
  )
  n_max = max(counts)
  run_cfg = config.copy_and_resolve_references()
  with run_cfg.unlocked():
    run_cfg.num_models = n_max
    run_cfg.model_overrides = ''
  configs = multi_model.model_configs(run_cfg)  # seeds 0 .. n_max - 1
  prog = multi_model.program_config(configs)
  variables = multi_model.initial_variables(configs, prog, None)  # one vmapped init for all
  first = train_lib.state_from_variables(config, variables[0])
  states = [  # one apply_fn / optimiser for all, so the one compiled step takes every state
    train_lib.replicate(
      first.replace_from_tree(train_lib.state_from_variables(config, v).checkpoint_tree()), mesh
    )
    for v in variables
  ]
  keys = [jax.random.PRNGKey(100 + i) for i in range(n_max)]
  single_c = single.lower(states[0], data, keys[0]).compile()
  t_one = time_back_to_back(single_c, (states[0], data, keys[0]), steps)
  rows = []
  for n in counts:

    def separate(n=n):  # N single-model programs, one after another (dispatched asynchronously)
      return [single_c(states[i], data, keys[i]) for i in range(n)]

    t_sep = time_back_to_back(separate, (), steps)
    state = train_lib.replicate(multi_model.stacked_state(prog, variables[:n], None), mesh)
    rngs = train_lib.replicate(jnp.stack(keys[:n]), mesh)
    for impl in impls:
      step = train_lib.jit_train_step(
        multi_model.make_multi_train_step(prog, {}, render_fn=mx_render, mesh=mesh, impl=impl),
        mesh,
        donate=False,
      )
      t0 = time.perf_counter()
      multi_c = step.lower(state, data, rngs).compile()
      compile_s = time.perf_counter() - t0
      t_multi = time_back_to_back(multi_c, (state, data, rngs), steps)
      rows.append(dict(n=n, impl=impl, t_multi=t_multi, t_separate=t_sep, t_one=t_one, compile_s=compile_s))
      if on_row is not None:
        on_row(rows[-1])
      del multi_c
    del state
  return rows


def parse_counts(text: str) -> list[int]:
  """--num_models '1,2,4,8' -> [1, 2, 4, 8] ('' -> [], the usual rows)."""
  try:
    counts = [int(x) for x in text.split(',') if x.strip()]
  except ValueError:
    counts = [0]
  if text.strip() and (not counts or min(counts) < 1):
    raise ValueError(f'--num_models takes comma-separated model counts >= 1, got {text!r}.')
  return counts


def parse_impls(text: str) -> list[str]:
  """--multi_impls 'vmap,conv_loop' -> the implementations (act_jax.multi_model.MULTI_IMPLS but 'auto')."""
  impls = [x.strip() for x in text.split(',') if x.strip()]
  known = [i for i in multi_model.MULTI_IMPLS if i != 'auto']
  if not impls or any(i not in known for i in impls):
    raise ValueError(f'--multi_impls takes a comma-separated list of {known}, got {text!r}.')
  return impls


def run_models(a, counts, config, batches, dtypes, m, render) -> list[dict]:
  """--num_models: the multi-model rows (bench_models) for every (dtype, batch) and implementation,
  each printed (and written to --json) as soon as it is measured; returns them, and prints which
  implementation was fastest at each N."""
  impls = parse_impls(a.multi_impls)
  out = []

  def show(r, dtype, b):
    n = r['n']
    out.append(dict(r, dtype=dtype, batch=b))
    print(
      f'{dtype:12} {b:5d} {n:6d} {r["impl"]:>9} {1e3 * r["t_multi"]:9.1f} {1e3 * r["t_separate"]:11.1f} '
      f'{n * b / r["t_multi"]:11.1f} {n * b / r["t_separate"]:10.1f} {r["t_separate"] / r["t_multi"]:8.2f} '
      f'{r["t_multi"] / r["t_one"]:8.2f} {n * r["t_one"] / r["t_multi"]:13.2f} {r["compile_s"]:9.1f}',
      flush=True,
    )
    if a.json:
      write_json_atomic(a.json, out)

  print(
    f'{"dtype":12} {"batch":>5} {"models":>6} {"impl":>9} {"step_ms":>9} {"separate_ms":>11} {"per-model/s":>11} '
    f'{"separate/s":>10} {"speed-up":>8} {"x 1 step":>8} {"x 1 per-model":>13} {"compile_s":>9}',
    flush=True,
  )
  for dtype in dtypes:
    for b in batches:
      try:
        bench_models(
          config, b, dtype, a.steps, render, m.nq, m.qpos0, counts, impls, lambda r: show(r, dtype, b)
        )
      except Exception as e:  # pylint: disable=broad-except
        if is_out_of_memory(e):
          print(f'{dtype:12} {b:5d}  out of memory: the largest batch that fits is the row above', flush=True)
          break
        raise
  best = {}
  for r in out:  # the fastest implementation per (dtype, batch, N)
    key = (r['dtype'], r['batch'], r['n'])
    if key not in best or r['t_multi'] < best[key]['t_multi']:
      best[key] = r
  for (dtype, b, n), r in best.items():
    sep = 'beats' if r['t_multi'] < r['t_separate'] else 'does not beat'
    print(
      f'fastest {dtype} batch {b} N={n}: {r["impl"]} ({1e3 * r["t_multi"]:.1f} ms; {sep} separate programs)'
    )
  print(
    'step_ms: one step of N models in one program (impl: act_jax.multi_model.MULTI_IMPLS; back to back, as in training); separate_ms: '
    'N single-model programs stepped one after another, measured in the same run; per-model/s and '
    'separate/s: samples per second summed over the N models; speed-up: separate_ms / step_ms; '
    "x 1 step: step_ms over one model's step (goal for 8 models: <= 2); x 1 per-model: the N-model "
    "program's samples/s over one model's (goal: >= 4)."
  )
  return out


def print_profile(folder: str, steps: int) -> None:
  """Where a profiled row's device time went; a trace without a device timeline (CPU) says so."""
  try:
    table = trace_reader.format_tables(
      trace_reader.kernel_table(trace_reader.load_events(folder)), top=15, steps=steps
    )
  except ValueError as e:
    table = f'no kernel table: {e}'
  print(f'profile ({folder}):\n' + '\n'.join('  ' + l for l in table.splitlines()), flush=True)


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string('config', 'paper', 'preset name (paper, tiny) or config file')
  flags.DEFINE_string('batches', '8,16,32,64,128', 'comma-separated, increasing')
  flags.DEFINE_string(
    'dtypes',
    'float32,bfloat16',
    'float32 (TF32 tensor cores, the paper config), float32-full (no TF32), bfloat16',
  )
  flags.DEFINE_enum(
    'parts',
    'full',
    ['full', 'model'],
    'full: also time the step with in-graph rendering and rendering alone; '
    'model: only the step on a pre-rendered batch (faster to compile)',
  )
  flags.DEFINE_string(
    'rays_per_step',
    '',
    'comma-separated renderer rays per step over the batch, one row each (default: the '
    "backend's, see envs_mjx.render.block_size_for; 0: fixed 8192-ray blocks per image, "
    'the earlier behaviour)',
  )
  flags.DEFINE_bool(
    'fold_bn', False, 'fold the frozen batch norms into their convolutions (config.model.fold_frozen_bn)'
  )
  flags.DEFINE_multi_string(
    'set',
    [],
    'KEY=VALUE config override for every row (repeatable), e.g. --set=model.stem_space_to_depth=True '
    '--set=dropout_rng_impl=rbg',
  )
  flags.DEFINE_string(
    'variants',
    '',
    "';'-separated config variants, one row group each: 'base' or KEY=VALUE[,KEY=VALUE...] (see above)",
  )
  flags.DEFINE_integer('steps', 10, 'timed calls per function (median)')
  flags.DEFINE_integer('height', 0, 'override image height')
  flags.DEFINE_integer('width', 0, 'override image width')
  flags.DEFINE_string(
    'profile',
    '',
    'folder: also trace --profile_steps back-to-back steps of each row with jax.profiler '
    'into FOLDER/<row>/ (FOLDER/<variant>_<row>/ with --variants) and print where the '
    'device time goes (experiments.analysis.profile_trace)',
  )
  flags.DEFINE_integer('profile_steps', 3, 'steps traced per row with --profile')
  flags.DEFINE_string(
    'num_models',
    '',
    'comma-separated model counts, e.g. 1,2,4,8: time N models in one vmapped step against N separate '
    'single-model programs (multi-model training) instead of the usual rows',
  )
  flags.DEFINE_string(
    'multi_impls',
    'vmap,conv_loop,unroll',
    'with --num_models: the implementations to time (act_jax.multi_model.MULTI_IMPLS: vmap, conv_loop, unroll)',
  )
  flags.DEFINE_string('json', None, 'with --num_models: also write the rows to this JSON file')
  flags.DEFINE_float('peak_tflops', 0.0, 'peak FLOP/s for MFU on unknown devices')
  flags.DEFINE_integer(
    'devices',
    0,
    'data-parallel scaling: measure on 1, 2, 4, ... and this many devices, each batch in '
    '--batches per device (global batch = batch x devices), with the scaling efficiency '
    'against 1 device (default: one run over all devices)',
  )


def main(argv: list[str]) -> None:
  cli.no_positional(argv)
  a = flags.FLAGS
  set_overrides = list(a.set)
  if a.profile_steps < 1:
    raise ValueError(f'--profile_steps must be >= 1, got {a.profile_steps}')
  counts = parse_counts(a.num_models)
  if counts and (a.variants or a.profile or a.devices or a.parts != 'full'):
    raise ValueError(
      '--num_models times the full step on one device; drop --variants/--profile/--devices/--parts.'
    )

  config = load_config(a.config)
  if a.fold_bn:
    config.model.fold_frozen_bn = True
  if a.height:
    config.data.image_height = a.height
  if a.width:
    config.data.image_width = a.width
  apply_overrides(config, parse_overrides(set_overrides))
  variant_configs = []
  for label, overrides in parse_variants(a.variants):
    vc = config.copy_and_resolve_references()
    apply_overrides(vc, overrides)
    variant_configs.append((label, overrides, vc))
  batches = [int(b) for b in a.batches.split(',') if b]
  dtypes = [d for d in a.dtypes.split(',') if d]
  m = scene.make_model('transfer_cube')
  rays = [int(r) for r in a.rays_per_step.split(',') if r] or [None]
  mx = mjx.put_model(m)
  renders = {}

  def render_fn(cfg, r):  # one per (cameras, image size, rays), shared by the config variants
    key = (tuple(cfg.model.camera_names), cfg.data.image_height, cfg.data.image_width, r)
    if key not in renders:
      renders[key] = data_lib.make_render_fn(mx, key[0], key[1], key[2], rays_per_step=r)
    return renders[key]

  kind = jax.devices()[0].device_kind
  print(
    f'bench_train: config={a.config} images {config.data.image_height}x{config.data.image_width} '
    f'cameras {tuple(config.model.camera_names)} chunk {config.model.chunk_size} hidden '
    f'{config.model.hidden_dim}, frozen BN {"folded" if config.model.fold_frozen_bn else "separate"}; '
    f'{jax.device_count()} x {kind} ({jax.default_backend()})',
    flush=True,
  )
  if set_overrides:
    print(f'config overrides (every row): {", ".join(set_overrides)}', flush=True)
  if counts:
    run_models(a, counts, config, batches, dtypes, m, render_fn(config, rays[0]))
    return
  if a.variants:
    for label, overrides, _ in variant_configs:
      print(
        f'variant {label}: {", ".join(f"{k}={v!r}" for k, v in overrides) or "base (no change)"}', flush=True
      )
  print(
    f'{"variant":7} {"dtype":12} {"rays/step":>9} {"batch":>5} {"step_ms":>9} {"samples/s":>10} {"x base":>7} {"model_ms":>9} '
    f'{"render_ms":>9} {"render%":>8} {"GFLOP/step":>11} {"XLA_GFLOP":>9} {"MFU%":>6} {"sync_ms":>8} {"compile_s":>9}',
    flush=True,
  )

  counts = device_counts(a.devices) if a.devices else [0]
  if counts[-1] > jax.device_count():
    raise ValueError(f'--devices={a.devices} but only {jax.device_count()} devices are visible')
  base = None
  for (label, _, vconfig), dtype in ((v, dt) for v in variant_configs for dt in dtypes):
    for r_step, b_dev, d in ((r, b, d) for r in rays for b in batches for d in counts):
      render = render_fn(vconfig, r_step)
      r_name = 'default' if r_step is None else str(r_step)
      b = b_dev * max(d, 1)
      try:
        row = f'{dtype}_b{b}_{r_name.replace("/", "-")}'
        prof = os.path.join(a.profile, f'{label}_{row}' if a.variants else row) if a.profile else None
        r = bench_one(vconfig, b, dtype, a.steps, render, m.nq, m.qpos0, a.parts, d, prof, a.profile_steps)
      except Exception as e:  # pylint: disable=broad-except
        if is_out_of_memory(e):
          print(
            f'{label:7} {dtype:12} {r_name:>9} {b:5d}  out of memory: the largest batch that fits is the row above',
            flush=True,
          )
          break
        raise
      sps = b / r['t_full']
      base = sps if base is None else base
      if d <= 1:
        one_device = sps
      eff = (
        f'  {d} devices: scaling efficiency {100 * scaling_efficiency(sps, d, one_device):.1f} %'
        if d > 1
        else ''
      )
      peak = peak_flops(kind, dtype, a.peak_tflops)
      mfu = f'{100 * r["flops"] / r["t_full"] / peak:6.2f}' if (peak and r['flops']) else '   n/a'
      gfl = f'{r["flops"] / 1e9:11.1f}' if r['flops'] else '        n/a'
      xla = f'{r["xla_flops"] / 1e9:9.1f}' if r['xla_flops'] else '      n/a'
      rend = (
        f'{1e3 * r["t_render"]:9.1f} {100 * r["t_render"] / r["t_full"]:7.1f}%'
        if r['t_render'] is not None
        else f'{"-":>9} {"-":>8}'
      )
      print(
        f'{label:7} {dtype:12} {r_name:>9} {b:5d} {1e3 * r["t_full"]:9.1f} {sps:10.1f} {sps / base:7.2f} '
        f'{1e3 * r["t_model"]:9.1f} {rend} {gfl} {xla} {mfu} {1e3 * r["t_sync"]:8.1f} '
        f'{r["compile_s"]:9.1f}{eff}',
        flush=True,
      )
      if prof:
        print_profile(prof, a.profile_steps)
  print(
    'step_ms: time per step of back-to-back steps (as in training) of the full step (sample + render + '
    'forward/backward + AdamW) with --parts=full, of the step on a pre-rendered batch with '
    '--parts=model; model_ms and render_ms likewise; sync_ms: one step waited for on its own '
    '(dispatch latency included). MFU: matmul + convolution FLOPs counted from the '
    "step's jaxpr (forward, backward) over step_ms, against the dense peak of the row's arithmetic "
    '(H100 SXM: bf16 989, TF32 494, fp32 67 TFLOP/s).'
  )


if __name__ == '__main__':
  cli.run(main, define_flags)
