"""Re-renders a stored episode from its physics qpos with the JAX ray caster and writes an mp4.

  python -m experiments.render --dataset=DIR --episode=0 --camera=top --out=x.mp4 [--image_size=240x320]

The frames come from `envs_mjx.render.render_qpos` on the episode's 'physics_qpos' in the scene
`envs_mjx.scene.make_model(task)` of the dataset's task. With --compare, the camera's stored images
(when the dataset has them) are put to the left of the re-rendered frames.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from act_jax import validate
from act_jax.atomic_io import atomic_path
from envs_mjx.constants import parse_image_size
from experiments import compile_cache


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m experiments.render", description=__doc__.split("\n")[0])
  p.add_argument(
    "--dataset", required=True, help="dataset folder (a collect --out folder or the versioned folder)"
  )
  p.add_argument("--episode", type=int, default=0, help="episode index (0-based, in episode_index order)")
  p.add_argument("--camera", default="top", help="camera name of the scene")
  p.add_argument("--out", required=True, help="output .mp4 path")
  p.add_argument("--image_size", default="480x640", help="HEIGHTxWIDTH of the rendered frames")
  p.add_argument("--fps", type=float, default=50.0, help="frames per second of the video (50 = real time)")
  p.add_argument("--stride", type=int, default=1, help="render every n-th step")
  p.add_argument("--batch", type=int, default=16, help="frames rendered per vmapped call")
  p.add_argument("--no_shadows", action="store_true", help="render without shadow rays")
  p.add_argument(
    "--compare", action="store_true", help="put the stored images of --camera next to the renders"
  )
  compile_cache.add_argparse_flag(p)
  return p


def main(argv: list[str] | None = None) -> str:
  args = _parser().parse_args(argv)
  try:
    height, width = parse_image_size(args.image_size)
    if args.stride < 1 or args.batch < 1 or args.fps <= 0:
      raise ValueError("--stride and --batch must be >= 1 and --fps > 0")
    validate.output_file(args.out, "--out", (".mp4",))
    compile_cache.enable(args.compilation_cache)
    return _render_episode(args, height, width)
  except (ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)


def _render_episode(args, height: int, width: int) -> str:
  import imageio  # pylint: disable=import-outside-toplevel
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from mujoco import mjx  # pylint: disable=import-outside-toplevel

  from envs_mjx import dataset as ds_lib  # pylint: disable=import-outside-toplevel
  from envs_mjx import render as R  # pylint: disable=import-outside-toplevel
  from envs_mjx import scene  # pylint: disable=import-outside-toplevel

  ds = ds_lib.read_dataset(args.dataset)
  if not 0 <= args.episode < len(ds.episodes):
    raise ValueError(
      f"--episode={args.episode} out of range: the dataset at {ds.path} has "
      f"{len(ds.episodes)} episodes (0..{len(ds.episodes) - 1})"
    )
  ep = ds.episodes[args.episode]
  m = scene.make_model(ds.task)
  R.register_model(m)
  mx = mjx.put_model(m)
  names = R.camera_names(mx)
  if args.camera not in names:
    raise ValueError(f"unknown camera {args.camera!r}: the {ds.task} scene has cameras {list(names)}")
  qpos = np.asarray(ep["physics_qpos"], np.float32)[:: args.stride]  # (T, nq)
  if qpos.shape[-1] != m.nq:
    raise ValueError(
      f"episode physics_qpos has {qpos.shape[-1]} entries per step but the {ds.task} scene "
      f"has nq={m.nq}: the dataset was made with a different scene version"
    )
  stored = None
  if args.compare:
    if args.camera not in ep["images"]:
      raise ValueError(
        f"--compare: the dataset stores no images for camera {args.camera!r} (it has {list(ep['images'])})"
      )
    stored = ep["images"][args.camera][:: args.stride]
  cam = R.camera_id(mx, args.camera)
  fn = jax.jit(jax.vmap(lambda q: R.render_qpos(mx, q, cam, height, width, shadows=not args.no_shadows)))
  n = qpos.shape[0]
  pad = (-n) % args.batch
  q_all = np.concatenate([qpos, np.repeat(qpos[-1:], pad, 0)]) if pad else qpos
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  t0 = time.time()
  with (
    atomic_path(args.out) as tmp,  # the mp4 appears at --out only when complete
    imageio.get_writer(tmp, fps=args.fps, codec="libx264", quality=8, macro_block_size=1) as w,
  ):
    for s in range(0, q_all.shape[0], args.batch):
      frames = np.asarray(fn(jnp.asarray(q_all[s : s + args.batch])))[: max(0, min(args.batch, n - s))]
      for k, f in enumerate(frames):
        if stored is not None:
          ref = stored[s + k]
          if ref.shape[:2] != f.shape[:2]:  # nearest-neighbour resize of the stored frame
            ri = np.arange(f.shape[0]) * ref.shape[0] // f.shape[0]
            ci = np.arange(f.shape[1]) * ref.shape[1] // f.shape[1]
            ref = ref[ri][:, ci]
          f = np.concatenate([ref, f], axis=1)
        w.append_data(f)
  print(
    f"wrote {args.out}: {n} frames of {args.camera} at {height}x{width} "
    f"({ds.task}, episode {args.episode}) in {time.time() - t0:.1f}s"
  )
  return args.out


if __name__ == "__main__":
  main()
