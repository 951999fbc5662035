"""act-jax: experiments (the command lines, `python -m experiments.NAME`, and their helpers).

Importing the package first imports MuJoCo MJX quietly: its optional NVIDIA Warp backend prints
"Failed to import warp: No module named 'warp'" (and the same for mujoco_warp) on stdout at import
when Warp is not installed, which is the normal case here (the JAX backend is used). Only those two
expected lines are dropped; any other output of the import (Warp installed but broken) is printed.
"""

import contextlib
import importlib.util
import io
import re
import sys

_ABSENT_WARP = re.compile(r"^Failed to import (mujoco_)?warp: No module named '?warp'?$")


def _import_mjx_quietly() -> None:
  if 'mujoco.mjx.warp' in sys.modules or importlib.util.find_spec('warp') is not None:
    return  # already imported, or Warp is installed: let its messages through
  buf = io.StringIO()
  with contextlib.redirect_stdout(buf):
    import mujoco.mjx.warp  # noqa: F401  imported here only to filter what it prints
  for line in buf.getvalue().splitlines():
    if not _ABSENT_WARP.match(line):
      print(line)


_import_mjx_quietly()
