"""Re-renders a stored episode from its physics qpos with the JAX ray caster and writes an mp4.

  python -m experiments.render --dataset=DIR --episode=0 --camera=top --out=x.mp4 [--image_size=240x320]

The frames come from `envs_mjx.render.render_qpos` on the episode's 'physics_qpos' in the scene
`envs_mjx.scene.make_model(task)` of the dataset's task. With --compare, the camera's stored images
(when the dataset has them) are put to the left of the re-rendered frames.
"""

from __future__ import annotations

import contextlib
import os
import re
import time

import imageio
import jax
import jax.numpy as jnp
import numpy as np
from absl import flags
from mujoco import mjx

from act_jax import validate
from act_jax.atomic_io import atomic_path
from envs_mjx import dataset as ds_lib
from envs_mjx import render as R
from envs_mjx import scene
from envs_mjx.constants import parse_image_size
from experiments.lib import cli, compile_cache


def define_flags() -> None:
  """The command line's flags (defined only when run as a program)."""
  flags.DEFINE_string(
    "dataset", None, "dataset folder (a collect --out folder or the versioned folder)", required=True
  )
  flags.DEFINE_integer("episode", 0, "episode index (0-based, in episode_index order)")
  flags.DEFINE_string("camera", "top", "camera name of the scene")
  flags.DEFINE_string("out", None, "output .mp4 path", required=True)
  flags.DEFINE_string("image_size", "480x640", "HEIGHTxWIDTH of the rendered frames")
  flags.DEFINE_float("fps", 50.0, "frames per second of the video (50 = real time)")
  flags.DEFINE_integer("stride", 1, "render every n-th step")
  flags.DEFINE_integer("batch", 16, "frames rendered per vmapped call")
  flags.DEFINE_bool("no_shadows", False, "render without shadow rays")
  flags.DEFINE_bool("compare", False, "put the stored images of --camera next to the renders")
  compile_cache.define_flag()


def main(argv: list[str]) -> str:
  cli.no_positional(argv)
  args = flags.FLAGS
  height, width = parse_image_size(args.image_size)
  if args.stride < 1 or args.batch < 1 or args.fps <= 0:
    raise ValueError("--stride and --batch must be >= 1 and --fps > 0")
  validate.output_file(args.out, "--out", (".mp4",))
  compile_cache.enable(args.compilation_cache)
  return _render_episode(args, height, width)


def _writer_alive(pid: int) -> bool:
  if pid == os.getpid():
    return True
  try:
    os.kill(pid, 0)  # signal 0: only asks whether the process exists
  except ProcessLookupError:
    return False
  except PermissionError:  # another user's live process
    return True
  return True


def remove_stale_temporaries(path: str) -> list[str]:
  """Removes the temporaries of PATH (`<root>.tmp-<pid><ext>`, act_jax.atomic_io.temporary_name) whose
  writer process is gone; returns their paths.

  A render killed mid-write leaves its temporary mp4 behind (the orphaned ffmpeg even finishes it into a
  playable file). Only those of dead writers go: a live process (another render of the same --out) keeps
  its temporary; a reused pid only delays a removal to a later run."""
  folder = os.path.dirname(os.path.abspath(path))
  root, ext = os.path.splitext(os.path.basename(path))
  pattern = re.compile(re.escape(root) + r"\.tmp-(\d+)" + re.escape(ext) + "$")
  removed = []
  for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
    m = pattern.match(name)
    if m and not _writer_alive(int(m.group(1))):
      with contextlib.suppress(FileNotFoundError):
        os.remove(os.path.join(folder, name))
        removed.append(os.path.join(folder, name))
  return removed


def _render_episode(args, height: int, width: int) -> str:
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
  for stale in remove_stale_temporaries(args.out):
    print(f"removed {stale}, left by an interrupted render")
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
  cli.run(main, define_flags)
