"""act-jax: experiments (the command lines, `python -m experiments.NAME`; the code they share is in experiments/lib/).

Importing the package makes MuJoCo MJX's import quiet: its optional NVIDIA Warp backend prints
"Failed to import warp: No module named 'warp'" (and the same for mujoco_warp) on stdout when Warp is
not installed, which is the normal case here (MJX's JAX backend is used). A finder on sys.meta_path
runs that one module (mujoco.mjx.warp) with its stdout captured, whenever something imports it, and
drops only those two expected lines; anything else it prints (Warp installed but broken) is printed.
"""

import contextlib
import importlib.abc
import importlib.util
import io
import re
import sys

_ABSENT_WARP = re.compile(r"^Failed to import (mujoco_)?warp: No module named '?warp'?$")
_MODULE = 'mujoco.mjx.warp'


class _QuietWarpImport(importlib.abc.MetaPathFinder):
  """Finds mujoco.mjx.warp through the other finders and filters what its module body prints."""

  def find_spec(self, name, path=None, target=None):
    if name != _MODULE:
      return None
    sys.meta_path.remove(self)  # once: the real spec comes from the other finders
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None or not hasattr(spec.loader, 'exec_module'):
      return spec
    run = spec.loader.exec_module

    def exec_module(module):
      buf = io.StringIO()
      try:
        with contextlib.redirect_stdout(buf):
          run(module)
      finally:
        for line in buf.getvalue().splitlines():
          if not _ABSENT_WARP.match(line):
            print(line)

    spec.loader.exec_module = exec_module
    return spec


if _MODULE not in sys.modules:
  sys.meta_path.insert(0, _QuietWarpImport())
