"""Throughput of the JAX ray-cast renderer: culled (tiles with candidate lists) against the full loop
over geoms (the previous renderer, `culling=False`), and MuJoCo's OpenGL renderer, on the same states.

  python -m experiments.bench render [--sizes=240x320,480x640] [--batches=1,64,512] [--camera=top]
  python -m experiments.bench render --sizes=480x640 --batches=2 --gl_frames=20     # quick, on CPU

For every image size and batch, a JAX number is images/s of `jit(vmap(render_qpos))` (MJX kinematics
+ ray casting + shading, shadows on unless --noshadows) on `batch` different states, timed after a
warm-up call that compiles, from the fastest of --repeats calls made in turns with the other renderer;
`old` renders with culling=False, `new` with culling, in the same run, and ratio = new / old; cpu ratio is the ratio of process CPU seconds per image (old / new), the steadier
number on a shared machine. Each row also checks that both give the same image (max |difference| of the uint8
pixels, printed). The OpenGL number is frames/s of `mujoco.Renderer` (one frame at a time:
mj_kinematics, mj_camlight, update_scene, render) on the same states; its backend is MUJOCO_GL
(osmesa unless set; on a GPU host MUJOCO_GL=egl is the fair baseline).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before mujoco is imported
if os.environ["MUJOCO_GL"] == "osmesa":  # PyOpenGL must look for the same library
  os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import time  # noqa: E402
from typing import Sequence  # noqa: E402

from absl import app  # noqa: E402
from absl import flags  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402
import numpy as np  # noqa: E402

from envs_mjx import constants  # noqa: E402
from envs_mjx import render as R  # noqa: E402
from envs_mjx import scene  # noqa: E402
from envs_mjx.constants import parse_image_size  # noqa: E402
from act_jax import atomic_io  # noqa: E402
from experiments.lib import trace_reader  # noqa: E402

FLAGS = flags.FLAGS
PROG = "python -m experiments.bench render"


def define_flags() -> None:
  """The benchmark's flags (defined once, when it runs, so that importing the module defines none)."""
  if "gl_frames" in FLAGS:
    return
  flags.DEFINE_string("task", "transfer_cube", "scene (a task of envs_mjx.constants.TASKS)")
  flags.DEFINE_string("camera", "top", "camera to render")
  flags.DEFINE_string("sizes", "240x320,480x640", "comma list of HxW image sizes")
  flags.DEFINE_string("batches", "1,64,512", "comma list of batch sizes (states rendered per call)")
  flags.DEFINE_integer(
    "repeats", 5, "timed rounds per (size, batch): one call of each renderer per round, the fastest kept"
  )
  flags.DEFINE_integer("block_size", 0, "rays per lax.map step per image (0: envs_mjx.render.block_size_for)")
  flags.DEFINE_enum("geom_loop", "vectorized", ["vectorized", "unrolled"], "loop order of the old renderer")
  flags.DEFINE_integer("tile_size", 16, "culling tile side in pixels (envs_mjx.render.TILE_SIZE)")
  flags.DEFINE_integer(
    "tile_candidates", 1, "candidate slots per tile and pass (envs_mjx.render.TILE_CANDIDATES)"
  )
  flags.DEFINE_bool("shadows", True, "cast shadow rays")
  flags.DEFINE_string("renderers", "old,new", "which JAX renderers to time: comma list of old, new")
  flags.DEFINE_integer("gl_frames", 50, "frames timed for the OpenGL baseline (0: skip it)")
  flags.DEFINE_integer("seed", 0, "seed of the random states")
  flags.DEFINE_string("json", None, "also write the rows to this JSON file")
  flags.DEFINE_string(
    "profile",
    "",
    "folder: also trace each renderer's timed calls with jax.profiler into FOLDER/<HxW>_b<batch>/<name>/ and "
    "print where the device time goes by kernel (experiments.analysis.profile_trace)",
  )


def _sizes(text: str) -> list[tuple[int, int]]:
  return [parse_image_size(s) for s in text.split(",") if s]


def _ints(text: str) -> list[int]:
  try:
    vals = [int(s) for s in text.split(",") if s]
  except ValueError:
    vals = []
  if not vals or min(vals) < 1:
    raise ValueError(f"bad list {text!r}: give positive integers, e.g. --batches=1,64,512")
  return vals


def make_states(m, n: int, seed: int = 0) -> np.ndarray:
  """n physics qpos of the scene: arms perturbed around the start pose, objects moved on the table."""
  rng = np.random.default_rng(seed)
  q = np.tile(m.qpos0, (n, 1))
  q[:, :16] = np.r_[constants.START_ARM_POSE, constants.START_ARM_POSE]
  joints = np.r_[np.ones(6), 0, 0, np.ones(6), 0, 0].astype(bool)
  q[:, :16][:, joints] += rng.uniform(-0.3, 0.3, (n, joints.sum()))
  q[:, 16:18] += rng.uniform(-0.05, 0.05, (n, 2))
  return q.astype(np.float32)


def bench_jax(
  mx,
  states: np.ndarray,
  camera: str,
  height: int,
  width: int,
  repeats: int,
  kws: dict[str, dict],
  profile_dir: str | None = None,
) -> dict[str, tuple[float, float, float, np.ndarray]]:
  """Per renderer name of `kws` (its render_qpos keywords): (images/s, compile seconds, process CPU
  seconds per image, the images) of jit(vmap(render_qpos)) on `states`.

  The renderers are compiled first, then timed in turns (one call of each per round, `repeats`
  rounds), and each keeps its fastest call: a load that comes and goes on a shared machine then
  meets both alike instead of whichever ran during it. CPU seconds (all threads) are the steadier
  number there."""
  cam = R.camera_id(mx, camera)
  q = jnp.asarray(states)
  fns, compile_s, images = {}, {}, {}
  for name, kw in kws.items():
    kw = dict(kw)
    if not kw.get("block_size"):
      kw["block_size"] = R.block_size_for(states.shape[0], height * width)
    fns[name] = jax.jit(jax.vmap(lambda q, kw=kw: R.render_qpos(mx, q, cam, height, width, **kw)))
    t0 = time.perf_counter()
    images[name] = np.asarray(jax.block_until_ready(fns[name](q)))
    compile_s[name] = time.perf_counter() - t0
  wall = {name: float("inf") for name in kws}
  cpu = dict(wall)
  for _ in range(repeats):
    for name, fn in fns.items():
      t0, c0 = time.perf_counter(), time.process_time()
      jax.block_until_ready(fn(q))
      wall[name] = min(wall[name], time.perf_counter() - t0)
      cpu[name] = min(cpu[name], time.process_time() - c0)
  n = states.shape[0]
  for name, fn in fns.items() if profile_dir else ():
    with jax.profiler.trace(os.path.join(profile_dir, name)):
      jax.block_until_ready([fn(q) for _ in range(repeats)])
    print_profile(os.path.join(profile_dir, name), repeats, f"{name} renderer, {n} x {height}x{width}")
  return {name: (n / wall[name], compile_s[name], cpu[name] / n, images[name]) for name in kws}


def print_profile(folder: str, calls: int, what: str) -> None:
  """Where a traced renderer's device time went, by kernel (a CPU trace without a device timeline says so)."""
  try:
    table = trace_reader.format_tables(
      trace_reader.kernel_table(trace_reader.load_events(folder)), top=15, steps=calls
    )
  except ValueError as e:
    table = f"no kernel table: {e}"
  print(
    f"profile of the {what} ({folder}, per call):\n" + "\n".join("  " + l for l in table.splitlines()),
    flush=True,
  )


def bench_opengl(m, states: np.ndarray, camera: str, height: int, width: int) -> float:
  """frames/s of mujoco.Renderer on `states`, one after the other."""
  d = mujoco.MjData(m)
  r = mujoco.Renderer(m, height, width)
  try:

    def one(q):
      d.qpos[:] = q
      mujoco.mj_kinematics(m, d)
      mujoco.mj_camlight(m, d)
      r.update_scene(d, camera)
      return r.render()

    one(states[0])  # warm-up (context, buffers)
    t0 = time.perf_counter()
    for q in states:
      one(q)
    return states.shape[0] / (time.perf_counter() - t0)
  finally:
    r.close()


def run() -> list[dict]:
  """Runs the benchmark of the parsed FLAGS; prints the table and returns its rows."""
  sizes, batches = _sizes(FLAGS.sizes), _ints(FLAGS.batches)
  which = [s for s in FLAGS.renderers.split(",") if s]
  if not which or set(which) - {"old", "new"}:
    raise ValueError(f"--renderers={FLAGS.renderers!r}: give a comma list of old, new")
  if FLAGS.repeats < 1 or FLAGS.tile_size < 1 or FLAGS.tile_candidates < 1:
    raise ValueError("--repeats, --tile_size and --tile_candidates must be positive")

  m = scene.make_model(FLAGS.task)
  R.register_model(m)
  mx = mjx.put_model(m)
  if FLAGS.camera not in R.camera_names(mx):
    raise ValueError(f"unknown camera {FLAGS.camera!r}: choose from {list(R.camera_names(mx))}")
  states = make_states(m, max(batches + [FLAGS.gl_frames]), FLAGS.seed)
  base = dict(shadows=FLAGS.shadows, block_size=FLAGS.block_size)
  kws = {
    "old": dict(base, culling=False, geom_loop=FLAGS.geom_loop),
    "new": dict(base, culling=True, tile_size=FLAGS.tile_size, tile_candidates=FLAGS.tile_candidates),
  }
  print(
    f"jax devices: {jax.devices()}; CPU cores: {os.cpu_count()}; MUJOCO_GL={os.environ.get('MUJOCO_GL')}; "
    f"task {FLAGS.task}, camera {FLAGS.camera}, shadows {FLAGS.shadows}, old: geom_loop {FLAGS.geom_loop}, "
    f"new: tiles {FLAGS.tile_size}x{FLAGS.tile_size}, {FLAGS.tile_candidates} candidates per pass",
    flush=True,
  )
  gl = {}
  for h, w in sizes:
    if FLAGS.gl_frames > 0:
      try:
        gl[(h, w)] = bench_opengl(m, states[: FLAGS.gl_frames], FLAGS.camera, h, w)
      except Exception as e:  # pylint: disable=broad-except
        print(f"OpenGL baseline at {h}x{w} unavailable: {type(e).__name__}: {e}")
  cols = ["size", "batch", "old img/s", "new img/s", "new/old", "cpu ratio", "old comp s", "new comp s"]
  cols += ["max|diff|", "OpenGL fps", "new/GL"]
  widths = [9, 6, 10, 10, 8, 9, 10, 10, 9, 10, 7]
  print(" ".join(f"{c:>{w}}" for c, w in zip(cols, widths)), flush=True)
  rows = []
  fmt = lambda v, w, p: f"{v:{w}.{p}f}" if v is not None else f"{'-':>{w}}"
  for h, w in sizes:
    for b in batches:
      row = {"height": h, "width": w, "batch": b}
      images = {}
      prof = os.path.join(FLAGS.profile, f"{h}x{w}_b{b}") if FLAGS.profile else None
      timed = bench_jax(mx, states[:b], FLAGS.camera, h, w, FLAGS.repeats, {n: kws[n] for n in which}, prof)
      for name, (ips, comp, cpu, images[name]) in timed.items():
        row.update({f"{name}_img_s": ips, f"{name}_compile_s": comp, f"{name}_cpu_s_per_img": cpu})
      if len(images) == 2:
        row["max_abs_diff"] = int(np.abs(images["old"].astype(int) - images["new"].astype(int)).max())
      g = gl.get((h, w))
      row["opengl_fps"] = g
      old, new = row.get("old_img_s"), row.get("new_img_s")
      ratio = new / old if old and new else None
      vs_gl = (new or old) / g if g else None
      row["new_over_old"] = ratio
      oc, nc = row.get("old_cpu_s_per_img"), row.get("new_cpu_s_per_img")
      row["cpu_ratio"] = cpu_ratio = oc / nc if oc and nc else None
      cells = [f"{f'{h}x{w}':>9}", f"{b:>6}", fmt(old, 10, 1), fmt(new, 10, 1), fmt(ratio, 8, 2)]
      cells += [fmt(cpu_ratio, 9, 2)]
      cells += [fmt(row.get("old_compile_s"), 10, 1), fmt(row.get("new_compile_s"), 10, 1)]
      cells += [f"{row.get('max_abs_diff', '-'):>9}", fmt(g, 10, 1), fmt(vs_gl, 7, 2)]
      print(" ".join(cells), flush=True)
      rows.append(row)
  if FLAGS.json:
    atomic_io.write_json_atomic(FLAGS.json, rows)
  return rows


def main(argv: Sequence[str]) -> None:
  """`python -m experiments.bench render [flags]`: argv holds the flags only."""
  define_flags()
  FLAGS([PROG, *argv])
  run()


if __name__ == "__main__":
  define_flags()
  app.run(lambda argv: run())
