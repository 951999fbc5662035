"""Shared fixtures: expensive MJX collections are run once per session and reused by several tests."""

from __future__ import annotations

import atexit
import fcntl
import gc
import os
import shutil
import tempfile

import numpy as np
import pytest

from envs_mjx import constants  # numpy only: no JAX before the env vars below

# One temporary folder per test session, removed at exit, shared by every process of the session: the
# pytest-xdist workers README runs and every command line a test starts as a subprocess (they all
# inherit _SESSION_VAR). It holds two things:
# - xla/: JAX's compilation cache. The command lines keep it under ~/.cache by default; the tests never
#   write there. With it, a process loads the MJX and training programs that another process or an
#   earlier test compiled, even where a new closure or a subprocess would otherwise compile the same
#   program again (minutes each on 2 cores). Results do not change: JAX keys an entry by the whole
#   program, the JAX/XLA version and the device. ACT_JAX_TEST_COMPILATION_CACHE=none turns it off (every
#   program compiled afresh). tests/test_compile_cache.py sets its own folders.
# - demos/: the `demos` fixture's collections, so that the 64 demos of a task are collected once per
#   session, not once per worker that needs them.
# The folder is made once per session: this file is executed twice per process, as pytest's `conftest`
# and as `tests.conftest` (tests/test_collect.py imports N_DEMOS), and once in every worker; all but
# the first execution find the folder in _SESSION_VAR.
_SESSION_VAR = '_ACT_JAX_TESTS_SESSION_DIR'
SESSION_DIR = os.environ.get(_SESSION_VAR)
MADE_SESSION_DIR = not SESSION_DIR or not os.path.isdir(SESSION_DIR)  # by this execution
if MADE_SESSION_DIR:
  SESSION_DIR = tempfile.mkdtemp(prefix='act_jax_tests_')
  atexit.register(shutil.rmtree, SESSION_DIR, True)
  os.environ[_SESSION_VAR] = SESSION_DIR
DEMOS_DIR = os.path.join(SESSION_DIR, 'demos')
if os.environ.get('ACT_JAX_TEST_COMPILATION_CACHE', '').strip().lower() == 'none':
  SESSION_CACHE = None
  os.environ['ACT_JAX_COMPILATION_CACHE'] = 'none'
else:
  SESSION_CACHE = os.path.join(SESSION_DIR, 'xla')
  os.makedirs(SESSION_CACHE, exist_ok=True)
  os.environ['ACT_JAX_COMPILATION_CACHE'] = SESSION_CACHE

N_DEMOS = (
  64  # demos per task of the statistical scripted-success checks (C engine; MJX in the integration tier)
)
N_MJX_DEMOS = (
  2  # demos per task of the default tier's MJX collection (the MJX-vs-C tolerance and recording checks)
)

# The tests check results, not speed: XLA:CPU compiles the test session's programs at LLVM optimisation
# level 0, which compiles an MJX step program 4-5x faster and runs it about 3x slower (BUILD_NOTES, "Test
# tiers"). Compile time is most of a test's time on a 2-core box. The command lines that tests start
# inherit the flag. ACT_JAX_TEST_XLA_OPT=default compiles as the command lines do outside the tests.
if os.environ.get('ACT_JAX_TEST_XLA_OPT', '').strip().lower() != 'default':
  _flag = '--xla_backend_optimization_level=0'
  if _flag not in os.environ.get('XLA_FLAGS', ''):
    os.environ['XLA_FLAGS'] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

# Every XLA:CPU program compiled in this process stays mapped while JAX's caches hold it. Over the whole
# suite (an hour on 2 cores) that ran one CI-like run out of memory mappings or memory: LLVM's "Cannot
# allocate memory" in a late test. Past these marks the caches are dropped after a test (later tests
# load what they need from the session's compilation cache, or compile it again; results do not change).
# Under pytest-xdist (README runs the suite as two workers) two such processes share the machine's
# memory, so each drops its caches at a lower mark.
_MAX_MAPPINGS = 30000  # the kernel's default limit (vm.max_map_count) is 65530
_MAX_RSS_BYTES = (6 if os.environ.get('PYTEST_XDIST_WORKER') else 10) * 2**30


def _mappings_and_rss() -> tuple[int, int]:
  """(memory mappings, resident bytes) of this process; (0, 0) where /proc is not there."""
  try:
    with open('/proc/self/maps', 'rb') as f:
      maps = sum(1 for _ in f)
    with open('/proc/self/statm') as f:
      rss = int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE')
  except OSError:
    return 0, 0
  return maps, rss


def pytest_configure(config):
  """The test process uses the session's compilation cache too (before anything compiles)."""
  from experiments.lib import compile_cache  # noqa: PLC0415  (imports JAX: after the env vars above)

  compile_cache.enable(SESSION_CACHE or 'none')
  config.addinivalue_line(
    'markers',
    'opengl: compares with MuJoCo\'s OpenGL renderer through OSMesa (apt package libosmesa6); skipped where '
    'it is absent, a failure with ACT_JAX_REQUIRE_GL=1',
  )


# The renderer-agreement tests need MuJoCo's OpenGL renderer through OSMesa (the apt package libosmesa6,
# which a pip install does not bring). Where it is absent they are skipped with one line naming the
# package; ACT_JAX_REQUIRE_GL=1 (CI, which installs it) makes that a failure, so that a broken install
# cannot pass as skipped tests.
REQUIRE_GL_VAR = 'ACT_JAX_REQUIRE_GL'


def osmesa_missing() -> str | None:
  """Why the OpenGL reference renderer cannot run here (None when it can): libOSMesa or PyOpenGL absent."""
  import ctypes.util  # noqa: PLC0415  (only for the OpenGL tests)
  import importlib.util  # noqa: PLC0415  (only for the OpenGL tests)

  if ctypes.util.find_library('OSMesa') is None:
    return 'OpenGL reference renderer unavailable: libOSMesa not found (apt-get install -y libosmesa6)'
  if importlib.util.find_spec('OpenGL') is None:
    return 'OpenGL reference renderer unavailable: PyOpenGL not installed (pip install PyOpenGL)'
  return None


def opengl_gate(missing: str | None, environ=os.environ) -> None:
  """Skips the running test when `missing` says why OpenGL cannot run, or fails it when REQUIRE_GL_VAR
  is set (to anything but '', '0', 'false', 'no')."""
  if missing is None:
    return
  if environ.get(REQUIRE_GL_VAR, '').strip().lower() not in ('', '0', 'false', 'no'):
    pytest.fail(f'{missing}; {REQUIRE_GL_VAR} is set, so this is a failure', pytrace=False)
  pytest.skip(missing)


_OSMESA_MISSING: list = []  # computed once per process, on the first OpenGL test


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
  """The `opengl` mark: skip (or, with REQUIRE_GL_VAR, fail) before any fixture is built."""
  if item.get_closest_marker('opengl') is not None:
    if not _OSMESA_MISSING:
      _OSMESA_MISSING.append(osmesa_missing())
    opengl_gate(_OSMESA_MISSING[0])


@pytest.fixture(autouse=True)
def _drop_compiled_programs_when_large():
  yield
  maps, rss = _mappings_and_rss()
  if maps > _MAX_MAPPINGS or rss > _MAX_RSS_BYTES:
    import jax  # noqa: PLC0415  (imports JAX: after the env vars above)

    jax.clear_caches()
    gc.collect()


def _session_demos(task: str, n: int = N_MJX_DEMOS) -> dict:
  """collect.collect(task, 0, n), run once per test session: the first process to ask collects and
  saves it under DEMOS_DIR (written to a temporary name, then renamed), while the others wait on the
  task's lock and load the file. The loaded arrays are bit-identical to the collected ones."""
  from envs_mjx import collect  # noqa: PLC0415  (heavy: only the fixtures that use it)

  os.makedirs(DEMOS_DIR, exist_ok=True)
  path = os.path.join(DEMOS_DIR, f'{task}_seed0_{n}.npz')
  with open(path + '.lock', 'w') as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file is closed
    if not os.path.exists(path):
      batch = collect.collect(task, 0, n)
      tmp = path + '.partial.npz'
      np.savez(tmp, **batch)
      os.replace(tmp, path)
    with np.load(path) as f:
      return {k: f[k] for k in f.files}


@pytest.fixture(scope="session")
def demos():
  """demos(task, n=N_MJX_DEMOS): n scripted demos (verified or not) of the batched MJX pipeline, seed 0,
  collected once per test session (see _session_demos). The default tier asks for N_MJX_DEMOS only; the
  integration tier's statistical MJX check asks for N_DEMOS."""
  cache = {}

  def get(task: str, n: int = N_MJX_DEMOS):
    if (task, n) not in cache:
      cache[task, n] = _session_demos(task, n)
    return cache[task, n]

  return get


@pytest.fixture(scope="session")
def native_demos():
  """native_demos(task, n=N_DEMOS): the first n scripted demos of seed 0 on MuJoCo's C engine
  (envs_mjx.native.scripted_demo, the same episode keys and recipe as the MJX collection), stacked into
  a batch dict with collect's keys; computed once per process (under a second per demo)."""
  from envs_mjx import collect, native, scene  # noqa: PLC0415  (heavy: only the fixtures that use it)

  cache: dict = {}

  def get(task: str, n: int = N_DEMOS):
    have = cache.setdefault(task, [])
    if len(have) < n:
      models = (scene.make_model(task, "ee"), scene.make_model(task, "joint"))
      keys = collect.episode_keys(0, len(have), n - len(have))
      have += [native.scripted_demo(task, k, models=models) for k in keys]
    out = {k: np.stack([np.asarray(d[k]) for d in have[:n]]) for k in have[0]}
    return {
      k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in out.items()
    }  # collect's dtypes

  return get


def _write_tiny_checkpoint(workdir, task='transfer_cube', camera_names=('top',), seed=0):
  """An untrained tiny ACT checkpoint (hidden 32, chunk 5, 32x64 images) written through the public
  API, with norm stats of the start pose so that its chunks stay near it."""
  import jax  # noqa: PLC0415  (imports JAX: after the env vars above)
  import jax.numpy as jnp  # noqa: PLC0415  (imports JAX: after the env vars above)

  from act_jax import checkpoint as ckpt_lib  # noqa: PLC0415  (heavy: only the fixtures that use it)
  from act_jax import data as data_lib  # noqa: PLC0415  (heavy: only the fixtures that use it)
  from act_jax import model as model_lib  # noqa: PLC0415  (heavy: only the fixtures that use it)
  from act_jax import train as train_lib  # noqa: PLC0415  (heavy: only the fixtures that use it)
  from experiments.configs import paper  # noqa: PLC0415  (heavy: only the fixtures that use it)

  m = model_lib.default_config()
  m.hidden_dim, m.nheads, m.dim_feedforward = 32, 2, 64
  m.enc_layers, m.dec_layers, m.cvae_enc_layers = 1, 1, 1
  m.chunk_size, m.latent_dim, m.camera_names = 5, 4, tuple(camera_names)
  config = paper.training_config(m)
  config.data.image_height, config.data.image_width = 32, 64
  state = train_lib.create_train_state(config, jax.random.PRNGKey(seed)).replace(step=jnp.int32(3))
  start = np.concatenate([constants.START_ARM_POSE[:6], [1.0], constants.START_ARM_POSE[:6], [1.0]])
  stats = data_lib.NormStats(
    qpos_mean=start.astype(np.float32),
    qpos_std=np.full(14, 0.1, np.float32),
    action_mean=start.astype(np.float32),
    action_std=np.full(14, 0.01, np.float32),
  )
  meta = {
    'norm_stats': stats.to_dict(),
    'config': train_lib.config_to_json(config),
    'task': task,
    'step': 3,
    'val_loss': 1.0,
    'best_val_loss': 1.0,
  }
  ck = ckpt_lib.Checkpointer(str(workdir), async_save=False)
  ck.save_best(3, state, meta)
  ck.wait()
  ck.close()


@pytest.fixture(scope="session")
def write_tiny_checkpoint():
  """The writer of tiny untrained checkpoints: write_tiny_checkpoint(workdir, task=, camera_names=, seed=)."""
  return _write_tiny_checkpoint
