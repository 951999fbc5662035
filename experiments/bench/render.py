"""Throughput of the JAX ray-cast renderer against MuJoCo's OpenGL renderer on the same states.

  python -m experiments.bench render [--sizes=240x320,480x640] [--batches=1,64,512] [--camera=top]
  python -m experiments.bench.render --sizes=240x320 --batches=1,8        # quick, on CPU

For every image size and batch, the JAX number is images/s of `jit(vmap(render_qpos))` (MJX kinematics
+ ray casting + shading, shadows on unless --no_shadows) on `batch` different states, after a warm-up
call that compiles. The OpenGL number is frames/s of `mujoco.Renderer` (one frame at a time:
mj_kinematics, mj_camlight, update_scene, render) on the same states; its backend is MUJOCO_GL
(osmesa unless set; on a GPU host MUJOCO_GL=egl is the fair baseline). Ratio = JAX / OpenGL.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before mujoco is imported

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _sizes(text: str) -> list[tuple[int, int]]:
  from envs_mjx.constants import parse_image_size  # pylint: disable=import-outside-toplevel

  return [parse_image_size(s) for s in text.split(",") if s]


def _ints(text: str) -> list[int]:
  vals = [int(s) for s in text.split(",") if s]
  if not vals or min(vals) < 1:
    raise ValueError(f"bad list {text!r}: give positive integers, e.g. 1,64,512")
  return vals


def make_states(m, n: int, seed: int = 0) -> np.ndarray:
  """n physics qpos of the scene: arms perturbed around the start pose, objects moved on the table."""
  from envs_mjx import constants as c  # pylint: disable=import-outside-toplevel

  rng = np.random.default_rng(seed)
  q = np.tile(m.qpos0, (n, 1))
  q[:, :16] = np.r_[c.START_ARM_POSE, c.START_ARM_POSE]
  joints = np.r_[np.ones(6), 0, 0, np.ones(6), 0, 0].astype(bool)
  q[:, :16][:, joints] += rng.uniform(-0.3, 0.3, (n, joints.sum()))
  q[:, 16:18] += rng.uniform(-0.05, 0.05, (n, 2))
  return q.astype(np.float32)


def bench_jax(
  mx, states: np.ndarray, camera: str, height: int, width: int, repeats: int, **kw
) -> tuple[float, float, float]:
  """(images/s, compile seconds, process CPU seconds per image) of jit(vmap(render_qpos)) on `states`.

  CPU seconds per image (all threads) is the steadier number on a shared CPU machine."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from envs_mjx import render as R  # pylint: disable=import-outside-toplevel

  cam = R.camera_id(mx, camera)
  kw.setdefault("block_size", R.block_size_for(states.shape[0], height * width))
  fn = jax.jit(jax.vmap(lambda q: R.render_qpos(mx, q, cam, height, width, **kw)))
  q = jnp.asarray(states)
  t0 = time.perf_counter()
  jax.block_until_ready(fn(q))
  compile_s = time.perf_counter() - t0
  t0, c0 = time.perf_counter(), time.process_time()
  for _ in range(repeats):
    jax.block_until_ready(fn(q))
  n = states.shape[0] * repeats
  return n / (time.perf_counter() - t0), compile_s, (time.process_time() - c0) / n


def bench_opengl(m, states: np.ndarray, camera: str, height: int, width: int) -> float:
  """frames/s of mujoco.Renderer on `states`, one after the other."""
  import mujoco  # pylint: disable=import-outside-toplevel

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


def main(argv: list[str]) -> None:
  p = argparse.ArgumentParser(prog="python -m experiments.bench render", description=__doc__.split("\n")[0])
  p.add_argument("--task", default="transfer_cube")
  p.add_argument("--camera", default="top")
  p.add_argument("--sizes", default="240x320,480x640")
  p.add_argument("--batches", default="1,64,512")
  p.add_argument("--repeats", type=int, default=3, help="timed calls per (size, batch) after the warm-up")
  p.add_argument(
    "--block_size",
    type=int,
    default=None,
    help="rays per lax.map step per image (default: envs_mjx.render.block_size_for the batch)",
  )
  p.add_argument(
    "--geom_loop",
    default="vectorized",
    choices=("vectorized", "unrolled"),
    help="loop order over geoms inside a pixel block (see docs/notes/render.md)",
  )
  p.add_argument("--no_shadows", action="store_true")
  p.add_argument(
    "--gl_frames", type=int, default=50, help="frames timed for the OpenGL baseline (0: skip it)"
  )
  p.add_argument("--seed", type=int, default=0)
  args = p.parse_args(argv)
  sizes, batches = _sizes(args.sizes), _ints(args.batches)

  import jax  # pylint: disable=import-outside-toplevel
  import mujoco  # pylint: disable=import-outside-toplevel
  from mujoco import mjx  # pylint: disable=import-outside-toplevel
  from envs_mjx import render as R  # pylint: disable=import-outside-toplevel
  from envs_mjx import scene  # pylint: disable=import-outside-toplevel

  m = scene.make_model(args.task)
  R.register_model(m)
  mx = mjx.put_model(m)
  if args.camera not in R.camera_names(mx):
    raise SystemExit(f"unknown camera {args.camera!r}: choose from {list(R.camera_names(mx))}")
  states = make_states(m, max(batches + [args.gl_frames]), args.seed)
  kw = dict(shadows=not args.no_shadows, geom_loop=args.geom_loop)
  if args.block_size:
    kw["block_size"] = args.block_size
  print(
    f"jax devices: {jax.devices()}; CPU cores: {os.cpu_count()}; MUJOCO_GL={os.environ.get('MUJOCO_GL')}; "
    f"task {args.task}, camera {args.camera}, {kw}"
  )
  gl = {}
  for h, w in sizes:
    if args.gl_frames > 0:
      try:
        gl[(h, w)] = bench_opengl(m, states[: args.gl_frames], args.camera, h, w)
      except Exception as e:  # pylint: disable=broad-except
        print(f"OpenGL baseline at {h}x{w} unavailable: {type(e).__name__}: {e}")
  print(
    f"{'size':>9} {'batch':>6} {'jax img/s':>11} {'cpu-s/img':>10} {'compile s':>10} {'OpenGL fps':>11} "
    f"{'ratio':>7}"
  )
  for h, w in sizes:
    for b in batches:
      ips, comp, cpu = bench_jax(mx, states[:b], args.camera, h, w, args.repeats, **kw)
      g = gl.get((h, w))
      gl_txt = f"{g:11.1f}" if g else f"{'-':>11}"
      ratio = f"{ips / g:7.2f}" if g else f"{'-':>7}"
      print(f"{f'{h}x{w}':>9} {b:>6} {ips:11.1f} {cpu:10.3f} {comp:10.1f} {gl_txt} {ratio}", flush=True)
  del mujoco


if __name__ == "__main__":
  import sys

  main(sys.argv[1:])
