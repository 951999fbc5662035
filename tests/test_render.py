"""Tests of the in-graph ray-cast renderer (envs_mjx/render.py).

The reference is MuJoCo's own OpenGL renderer (mujoco.Renderer through OSMesa). It runs in a
subprocess started with MUJOCO_GL=osmesa, because mujoco picks its GL backend once at import time and
other test modules may have imported mujoco already in this process (and setting MUJOCO_GL here would
change the backend of every later `import mujoco`). Needs the apt package libosmesa6.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile

import mujoco
import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A small primitive scene: plane floor, box table, every supported primitive type, a free cube, a
# two-link capsule arm with a wrist camera, a fixed camera, a targetbody camera, two directional lights,
# an invisible (alpha 0) geom and a group-3 geom that must not be drawn.
SCENE_XML = """
<mujoco model="render_test">
  <default><geom contype="0" conaffinity="0"/></default>
  <visual><headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0 0 0"/></visual>
  <worldbody>
    <light name="sun" pos="0 0 2" dir="0 0 -1" directional="true"/>
    <light name="side" pos="1 0.6 1.5" dir="-0.5 0 -1" directional="true" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" size="0 0 0.05" pos="0 0 -0.75" rgba="0.2 0.3 0.4 1"/>
    <geom name="table" type="box" pos="0 0.6 -0.02" size="0.6 0.4 0.02" rgba="0.6 0.5 0.4 1"/>
    <geom name="hidden" type="box" pos="0 0.6 0.3" size="0.05 0.05 0.05" rgba="1 1 1 0"/>
    <geom name="group3" type="sphere" pos="0.1 0.6 0.3" size="0.05" group="3"/>
    <geom name="marker" type="sphere" pos="-0.31 0.83 0.1" size="0.004" rgba="1 1 1 1"/>
    <camera name="top" pos="0 0.6 0.8" fovy="78"/>
    <camera name="angle" pos="0 -0.1 0.5" mode="targetbody" target="cube" fovy="60"/>
    <body name="cube" pos="0.1 0.5 0.02">
      <freejoint/>
      <geom name="cube" type="box" size="0.02 0.02 0.02" rgba="1 0 0 1"/>
    </body>
    <body name="ball" pos="-0.2 0.7 0.05">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.05" rgba="0 1 0 1"/>
    </body>
    <body name="egg" pos="0.25 0.8 0.05">
      <freejoint/>
      <geom name="egg" type="ellipsoid" size="0.06 0.03 0.04" rgba="0.9 0.9 0.1 1"/>
    </body>
    <body name="can" pos="-0.25 0.4 0.05">
      <freejoint/>
      <geom name="can" type="cylinder" size="0.03 0.05" rgba="0 0.4 1 1"/>
    </body>
    <body name="arm" pos="0.3 0.5 0.1">
      <joint name="waist" type="hinge" axis="0 0 1"/>
      <geom name="upper" type="capsule" fromto="0 0 0 0 0 0.2" size="0.02" rgba="0.8 0.8 0.8 1"/>
      <body name="fore" pos="0 0 0.2">
        <joint name="elbow" type="hinge" axis="1 0 0"/>
        <geom name="fore" type="capsule" fromto="0 0 0 0 -0.2 0" size="0.015" rgba="0.3 0.3 0.3 1"/>
        <geom name="hand" type="box" pos="0 -0.22 0" size="0.03 0.02 0.01" rgba="0.1 0.1 0.1 1"/>
        <camera name="wrist" pos="0 -0.2 -0.02" euler="-30 0 0" fovy="75"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _gl_reference_main(spec_path: str, out_path: str) -> None:
  """Subprocess mode: OpenGL rgb, depth and geom segmentation for every job in spec_path."""
  sys.path.insert(0, REPO)
  spec = np.load(spec_path, allow_pickle=True)["jobs"]
  out, models, renderers = {}, {}, {}
  for n, job in enumerate(spec):
    key = job["model"]
    if key not in models:
      if key == "own":
        models[key] = mujoco.MjModel.from_xml_string(SCENE_XML)
      elif key.lstrip().startswith("<mujoco"):
        models[key] = mujoco.MjModel.from_xml_string(key)
      else:
        from envs_mjx import scene  # noqa: PLC0415  (subprocess mode: after sys.path has the repo)

        models[key] = scene.make_model(key)
    m = models[key]
    d = mujoco.MjData(m)
    d.qpos[:] = job["qpos"]
    mujoco.mj_forward(m, d)
    rkey = (key, job["height"], job["width"])
    if rkey not in renderers:
      renderers[rkey] = mujoco.Renderer(m, job["height"], job["width"])
    r = renderers[rkey]
    r.update_scene(d, job["camera"])
    out[f"rgb{n}"] = r.render().copy()
    r.enable_depth_rendering()
    r.update_scene(d, job["camera"])
    out[f"depth{n}"] = r.render().copy()
    r.disable_depth_rendering()
    r.enable_segmentation_rendering()
    r.update_scene(d, job["camera"])
    seg = r.render()
    r.disable_segmentation_rendering()
    out[f"seg{n}"] = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1).astype(np.int32)
  for r in renderers.values():
    r.close()
  np.savez(out_path, **out)


def gl_reference(jobs: list[dict]) -> list[dict]:
  """Renders jobs (model: 'own' | task | MJCF text, qpos, camera, height, width) with
  mujoco.Renderer in a fresh process."""
  with tempfile.TemporaryDirectory() as tmp:
    spec, out = os.path.join(tmp, "spec.npz"), os.path.join(tmp, "out.npz")
    np.savez(spec, jobs=np.array(jobs, dtype=object))
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", JAX_PLATFORMS="cpu")
    res = subprocess.run(
      [sys.executable, os.path.abspath(__file__), "--gl-reference", spec, out],
      env=env,
      cwd=REPO,
      capture_output=True,
      text=True,
      timeout=300,
    )
    if res.returncode != 0:
      raise RuntimeError(
        "OpenGL reference renderer failed (is libosmesa6 installed? "
        f"apt-get install -y libosmesa6):\n{res.stderr[-3000:]}"
      )
    z = np.load(out)
    return [{k: z[f"{k}{n}"] for k in ("rgb", "depth", "seg")} for n in range(len(jobs))]


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "--gl-reference":
  _gl_reference_main(sys.argv[2], sys.argv[3])
  sys.exit(0)

# ------------------------------------------------------------------------------------------------------
import dataclasses  # noqa: E402

import imageio.v3 as iio  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from mujoco import mjx  # noqa: E402

from act_jax import data as data_lib  # noqa: E402
from envs_mjx import constants  # noqa: E402
from envs_mjx import dataset as ds_lib  # noqa: E402
from envs_mjx import render as R  # noqa: E402
from envs_mjx import scene as scene_lib  # noqa: E402
from experiments.lib import cli  # noqa: E402
from experiments import render as render_cli  # noqa: E402

H, W = 120, 160


STD = dict(depth=True, segmentation=True)  # rgb (with shadows) + depth + segmentation
_COMPILED: dict = {}


def renderer(mx, height: int, width: int, **kw):
  """Jitted render(mx, data, camera_id) shared between tests (one compile per configuration)."""
  key = (id(mx), height, width, tuple(sorted(kw.items())))
  if key not in _COMPILED:
    _COMPILED[key] = (mx, jax.jit(lambda d, cam: R.render(mx, d, cam, height, width, **kw)))
  fn = _COMPILED[key][1]
  return lambda d, camera: jax.tree.map(np.asarray, fn(d, jnp.asarray(R.camera_id(mx, camera), jnp.int32)))


def _jrender(mx, d, camera, height, width, **kw):
  return renderer(mx, height, width, **kw)(d, camera)


@pytest.fixture(scope="module")
def own():
  m = mujoco.MjModel.from_xml_string(SCENE_XML)
  opts = R.register_model(m)
  return m, mjx.put_model(m), opts


def _data(m: mujoco.MjModel, qpos: np.ndarray) -> mjx.Data:
  """mjx.Data from MuJoCo's CPU forward kinematics (the state the OpenGL reference sees)."""
  d = mujoco.MjData(m)
  d.qpos[:] = qpos
  mujoco.mj_forward(m, d)
  return mjx.put_data(m, d)


def _own_states(m: mujoco.MjModel) -> list[np.ndarray]:
  rng = np.random.default_rng(0)
  states = [m.qpos0.copy()]
  for _ in range(2):
    q = m.qpos0.copy()
    for b in ("cube", "ball", "egg", "can"):  # move and turn the free bodies
      adr = m.jnt_qposadr[m.body(b).jntadr[0]]
      q[adr : adr + 2] += rng.uniform(-0.08, 0.08, 2)
      quat = rng.normal(size=4)
      q[adr + 3 : adr + 7] = quat / np.linalg.norm(quat)
    q[-2:] = rng.uniform(-1.0, 1.0, 2)  # waist, elbow
    states.append(q)
  return states


def _aloha_states(m: mujoco.MjModel) -> list[np.ndarray]:
  rng = np.random.default_rng(1)
  reset = m.qpos0.copy()
  reset[:16] = np.r_[constants.START_ARM_POSE, constants.START_ARM_POSE]
  states = [reset]
  for _ in range(2):
    q = reset.copy()
    joints = np.r_[np.ones(6), 0, 0, np.ones(6), 0, 0].astype(bool)
    q[:16][joints] += rng.uniform(-0.4, 0.4, joints.sum())
    q[[6, 14]] = rng.uniform(0.03, 0.05, 2)  # open the grippers
    q[[7, 15]] = -q[[6, 14]]
    q[16:18] += rng.uniform(-0.05, 0.05, 2)  # move the (first) object in x, y
    states.append(q)
  return states


def _check_agreement(ours: dict, ref: dict, what: str, rgb_tol: float = 8.0) -> tuple[float, float]:
  seg_ok = np.mean(ours["segmentation"] == ref["seg"])
  same = (ours["segmentation"] == ref["seg"]) & (ref["seg"] >= 0)
  assert same.sum() > 0.3 * same.size, what
  derr = np.abs(ours["depth"] - ref["depth"])[same]
  rgb_err = np.abs(ours["rgb"].astype(np.float32) - ref["rgb"]).mean()
  assert seg_ok >= 0.97, f"{what}: segmentation agrees on {seg_ok:.4f} of pixels"
  assert derr.max() <= 0.01, f"{what}: depth differs by up to {derr.max():.4f} m on the same geom"
  assert rgb_err <= rgb_tol, f"{what}: mean |rgb difference| {rgb_err:.2f}"
  return seg_ok, float(derr.max())


# --------------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.opengl
def test_opengl_agreement_own_scene(own):
  m, mx, _ = own
  f = renderer(mx, H, W, **STD)
  jobs, ours = [], []
  for q in _own_states(m):
    d = _data(m, q)
    for cam in ("top", "angle", "wrist"):
      jobs.append(dict(model="own", qpos=q, camera=cam, height=H, width=W))
      ours.append(f(d, cam))
  for n, (o, ref) in enumerate(zip(ours, gl_reference(jobs))):
    _check_agreement(o, ref, f"own scene, state {n // 3}, camera {jobs[n]['camera']}")


@pytest.mark.slow
@pytest.mark.opengl
@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_opengl_agreement_aloha(task):
  scene = pytest.importorskip("envs_mjx.scene")
  m = scene.make_model(task)
  R.register_model(m)
  mx = mjx.put_model(m)
  f = renderer(mx, H, W, **STD)
  cams = ("top", "left_wrist", "right_wrist")
  jobs, ours = [], []
  for q in _aloha_states(m):
    d = _data(m, q)
    for cam in cams:
      jobs.append(dict(model=task, qpos=q, camera=cam, height=H, width=W))
      ours.append(f(d, cam))
  for n, (o, ref) in enumerate(zip(ours, gl_reference(jobs))):
    _check_agreement(o, ref, f"{task}, state {n // len(cams)}, camera {jobs[n]['camera']}")


MATERIAL_XML = """
<mujoco>
  <asset>
    <material name="shiny" rgba="0 0.8 0.2 1" specular="0.9" shininess="0.9" emission="0.2"/>
    <material name="ghost" rgba="1 1 1 0"/>
  </asset>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <light pos="0.3 0 0.6" dir="0 0 -1" cutoff="40" diffuse="0.8 0.8 0.8"/>
    <geom type="plane" size="1 1 0.1" rgba="0.6 0.6 0.6 1"/>
    <geom name="ball" type="sphere" pos="0 0 0.1" size="0.1" material="shiny"/>
    <geom name="red" type="box" pos="0.25 0 0.05" size="0.05 0.05 0.05" material="shiny" rgba="1 0 0 1"/>
    <geom name="ghost" type="box" pos="-0.25 0 0.05" size="0.05 0.05 0.05" material="ghost"/>
    <camera name="c" pos="0 -0.8 0.6" xyaxes="1 0 0 0 0.6 0.8" fovy="50"/>
  </worldbody>
</mujoco>
"""


@pytest.mark.slow
@pytest.mark.opengl
def test_opengl_agreement_materials_and_spotlight():
  """Material colour/specular/emission, a geom rgba overriding its material, a material with alpha 0
  (invisible) and a spotlight cone, against OpenGL."""
  m = mujoco.MjModel.from_xml_string(MATERIAL_XML)
  R.register_model(m)
  mx = mjx.put_model(m)
  ours = renderer(mx, H, W, **STD)(_data(m, m.qpos0), "c")
  ref = gl_reference([dict(model=MATERIAL_XML, qpos=m.qpos0, camera="c", height=H, width=W)])[0]
  _check_agreement(ours, ref, "material scene", rgb_tol=4.0)
  assert m.geom("ghost").id not in ours["segmentation"]
  red = ours["rgb"][ours["segmentation"] == m.geom("red").id].mean(0)
  assert red[0] > 150 and red[1] < 100, red  # geom rgba wins over the (green) material colour


def test_projected_pixel_of_known_point(own):
  """A 4 mm marker sphere lands on the pixel the pinhole model (fovy, pixel centres) predicts."""
  m, mx, _ = own
  d = _data(m, m.qpos0)
  hh, ww = 120, 160
  p = np.array([-0.31, 0.83, 0.1])  # the marker's centre
  # Independent pinhole projection: the top camera sits at (0, 0.6, 0.8) with identity orientation.
  f = (hh / 2) / np.tan(np.deg2rad(78) / 2)
  rel = p - np.array([0, 0.6, 0.8])
  want = np.array([hh / 2 - f * rel[1] / -rel[2], ww / 2 + f * rel[0] / -rel[2]])  # (row, col)
  px, depth = R.project_points(mx, d, "top", hh, ww, p[None])
  np.testing.assert_allclose(np.asarray(px[0]), want, atol=1e-3)
  np.testing.assert_allclose(float(depth[0]), 0.7, atol=1e-5)
  seg = _jrender(mx, d, "top", hh, ww, **STD)["segmentation"]
  marker = m.geom("marker").id
  rows, cols = np.nonzero(seg == marker)
  assert rows.size > 0
  assert seg[int(want[0]), int(want[1])] == marker
  np.testing.assert_allclose([rows.mean() + 0.5, cols.mean() + 0.5], want, atol=0.6)


def test_depth_is_along_camera_axis(own):
  """Depth of the table top seen from `top` is the camera height above it at every pixel."""
  m, mx, _ = own
  d = _data(m, m.qpos0)
  out = _jrender(mx, d, "top", 60, 80, **STD)
  seg, depth = np.asarray(out["segmentation"]), np.asarray(out["depth"])
  table = seg == m.geom("table").id
  assert table.mean() > 0.3
  np.testing.assert_allclose(depth[table], 0.8, atol=1e-5)


def test_batch_equals_single_and_camera_vmap(own):
  """vmap over envs and cameras at once equals rendering each (env, camera) alone; deterministic."""
  m, mx, _ = own
  datas = [_data(m, q) for q in _own_states(m)]
  batch = jax.tree.map(lambda *x: jnp.stack(x), *datas)
  cams = jnp.arange(m.ncam, dtype=jnp.int32)
  fn = lambda d, cam: R.render(mx, d, cam, 60, 80, block_size=1000, shadows=False, **STD)  # 5 blocks
  batched = jax.jit(jax.vmap(jax.vmap(fn, in_axes=(None, 0)), in_axes=(0, None)))(batch, cams)
  batched = jax.tree.map(np.asarray, batched)  # (envs, cameras, ...)
  single = renderer(mx, 60, 80, shadows=False, **STD)  # one block
  for n, d in enumerate(datas):
    for c, name in enumerate(R.camera_names(mx)):
      s = single(d, name)
      np.testing.assert_array_equal(batched["segmentation"][n, c], s["segmentation"])
      # two XLA programs round float32 differently (quadratic roots near grazing): 1e-4 relative
      np.testing.assert_allclose(batched["depth"][n, c], s["depth"], rtol=1e-4, atol=1e-5)
      assert np.abs(batched["rgb"][n, c].astype(int) - s["rgb"]).max() <= 1
  np.testing.assert_array_equal(single(datas[2], "top")["rgb"], single(datas[2], "top")["rgb"])


GRAZING_XML = """
<mujoco>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 1" rgba="0.5 0.5 0.5 1"/>
    <geom name="box" type="box" pos="0 1 0.1" size="0.1 0.1 0.1" rgba="1 0 0 1"/>
    <geom name="cyl" type="cylinder" pos="0.3 1 0.1" size="0.05 0.1" rgba="0 1 0 1"/>
    <geom name="caps" type="capsule" pos="-0.3 1 0.1" size="0.05 0.1" rgba="0 0 1 1"/>
    <geom name="ell" type="ellipsoid" pos="0 1.5 0.1" size="0.2 0.05 0.1" rgba="1 1 0 1"/>
    <geom name="ball" type="sphere" pos="0.6 1 0.1" size="0.1" rgba="1 0 1 1"/>
    <camera name="level" pos="0 0 0" xyaxes="1 0 0 0 0 1" fovy="60"/>
    <camera name="edge" pos="0 0 0.2" xyaxes="1 0 0 0 0 1" fovy="60"/>
    <camera name="sky" pos="0 0 1" xyaxes="1 0 0 0 -1 0" fovy="60"/>
  </worldbody>
</mujoco>
"""


def test_no_nan_at_grazing_angles_and_misses():
  """Camera exactly in the floor plane, rays along box/cylinder faces and caps, and rays into the
  empty sky (odd width: the centre column has an exactly zero x direction)."""
  m = mujoco.MjModel.from_xml_string(GRAZING_XML)
  mx = mjx.put_model(m)
  d = _data(m, m.qpos0)
  f = jax.jit(lambda cam: R.render(mx, d, cam, 41, 61, depth=True, segmentation=True))
  for cam in ("level", "edge", "sky"):
    out = jax.tree.map(np.asarray, f(R.camera_id(mx, cam)))
    assert np.all(np.isfinite(out["depth"])), cam
    assert (out["depth"] > 0).all(), cam
    if cam == "sky":
      assert (out["segmentation"] == -1).all()
      np.testing.assert_array_equal(out["rgb"], 0)
    else:
      assert (out["segmentation"] >= 0).any() and (out["segmentation"] == -1).any(), cam
  # An edge-on view of the box's top face (camera at its height, 0.2) still sees the box's front face.
  out = jax.tree.map(np.asarray, f(R.camera_id(mx, "edge")))
  assert (out["segmentation"] == m.geom("box").id).sum() > 10


def test_invisible_and_hidden_groups_are_not_drawn(own):
  m, mx, opts = own
  d = _data(m, m.qpos0)
  seg = _jrender(mx, d, "top", 60, 80, **STD)["segmentation"]
  assert m.geom("hidden").id not in seg and m.geom("group3").id not in seg
  assert m.geom("table").id in seg and m.geom("cube").id in seg
  # Turning geom group 3 on makes the group-3 sphere appear.
  show3 = dataclasses_replace(opts, geomgroup=(True,) * 4 + (False,) * 2)
  seg3 = _jrender(mx, d, "top", 60, 80, rgb=False, segmentation=True, options=show3)["segmentation"]
  assert m.geom("group3").id in seg3


def dataclasses_replace(obj, **kw):
  return dataclasses.replace(obj, **kw)


def test_shadows_darken_only_the_occluded_floor(own):
  m, mx, _ = own
  d = _data(m, m.qpos0)
  lit = _jrender(mx, d, "top", 60, 80, shadows=False, **STD)["rgb"].astype(int)
  out = _jrender(mx, d, "top", 60, 80, **STD)
  shaded, seg = out["rgb"].astype(int), out["segmentation"]
  diff = lit.sum(-1) - shaded.sum(-1)
  assert (diff >= 0).all()
  assert 0.003 < (diff > 0).mean() < 0.2  # the shadows of the few objects under the overhead sun
  assert np.all(seg[diff > 0] == m.geom("table").id)  # only the table receives shadows here


def test_domain_randomisation_is_a_pure_function_of_the_key(own):
  m, mx, _ = own
  d = _data(m, m.qpos0)
  f = jax.jit(lambda key: R.render(mx, d, "top", 60, 80, shadows=False, dr_key=key, dr_config=R.DEFAULT_DR))
  a, b = np.asarray(f(jax.random.key(0))), np.asarray(f(jax.random.key(0)))
  c = np.asarray(f(jax.random.key(1)))
  np.testing.assert_array_equal(a, b)
  assert np.abs(a.astype(int) - c).mean() > 1.0
  plain = _jrender(mx, d, "top", 60, 80, shadows=False, **STD)["rgb"]
  assert np.abs(a.astype(int) - plain).mean() < 40  # a perturbation, not a different scene


def test_render_qpos_runs_mjx_kinematics(own):
  """kinematics_data (MJX kinematics + camlight, incl. the targetbody camera) reproduces MuJoCo's
  geom and camera poses, and render_qpos_cameras renders exactly that state."""
  m, mx, _ = own
  q = _own_states(m)[1]
  # (render_qpos itself is exercised by the experiments.render test below.)
  both = jax.jit(
    lambda q: (R.kinematics_data(mx, q), R.render_qpos_cameras(mx, q, ("wrist",), 6, 8, shadows=False))
  )
  got, multi = both(jnp.asarray(q))
  want = _data(m, q)
  for field in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat"):
    np.testing.assert_allclose(
      np.asarray(getattr(got, field)), np.asarray(getattr(want, field)), atol=1e-5, err_msg=field
    )
  a = _jrender(mx, got, "angle", 60, 80, **STD)
  b = _jrender(mx, want, "angle", 60, 80, **STD)
  assert np.mean(a["segmentation"] == b["segmentation"]) > 0.999
  assert multi.shape == (1, 6, 8, 3)
  assert (
    np.abs(np.asarray(multi[0]).astype(int) - _jrender(mx, want, "wrist", 6, 8, shadows=False)).max() <= 1
  )


@pytest.mark.parametrize("size", [(240, 320), (480, 640)])
def test_cube_clearly_visible_from_top(size):
  """The 4 cm red cube of transfer_cube covers the expected area from `top` and stands out."""
  scene = pytest.importorskip("envs_mjx.scene")
  m = scene.make_model("transfer_cube")
  R.register_model(m)
  mx = mjx.put_model(m)
  q = m.qpos0.copy()
  q[:16] = np.r_[constants.START_ARM_POSE, constants.START_ARM_POSE]
  q[16:19] = (0.1, 0.5, 0.02)  # cube resting on the table
  hh, ww = size
  out = _jrender(mx, _data(m, q), "top", hh, ww, segmentation=True)
  cube = out["segmentation"] == m.geom("red_box").id
  # Its top face (4 cm at 0.76 m) alone spans 0.04 * f / 0.76 pixels per side.
  f = (hh / 2) / np.tan(np.deg2rad(78) / 2)
  side = 0.04 * f / 0.76
  assert cube.sum() >= 0.9 * side**2, (cube.sum(), side**2)
  rgb = out["rgb"].astype(int)
  cube_rgb = rgb[cube].mean(0)
  table_rgb = rgb[out["segmentation"] == m.geom("table").id].mean(0)
  assert cube_rgb[0] > 200 and cube_rgb[1] < 120 and cube_rgb[2] < 120, cube_rgb
  assert np.abs(cube_rgb - table_rgb).sum() > 150


def test_bad_input_raises_clear_errors(own):
  m, mx, _ = own
  d = _data(m, m.qpos0)
  with pytest.raises(ValueError, match="unknown camera 'nope'"):
    R.render(mx, d, "nope", 10, 10)
  with pytest.raises(ValueError, match="out of range"):
    R.render(mx, d, 99, 10, 10)
  with pytest.raises(ValueError, match="physics qpos"):
    R.render_qpos(mx, jnp.zeros(3), "top", 10, 10)
  with pytest.raises(ValueError, match="positive"):
    R.render(mx, d, "top", 0, 10)
  mesh_xml = """<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
    <worldbody><geom type="mesh" mesh="t"/><camera name="c" pos="0 0 3"/></worldbody></mujoco>"""
  mm = mujoco.MjModel.from_xml_string(mesh_xml)
  with pytest.raises(ValueError, match="does not support"):
    R.render(mjx.put_model(mm), _data(mm, mm.qpos0), "c", 10, 10)


def test_render_cli_writes_mp4_and_rejects_bad_input(own, tmp_path, monkeypatch, capsys):
  """experiments.render on a stub dataset (the reader and the scene are replaced by the own scene)."""
  m, _, _ = own
  qs = np.stack(_own_states(m)).astype(np.float32)  # (3, nq): a 3-step "episode"
  eps = [{"physics_qpos": qs, "images": {}, "metadata": {"episode_index": 0}}]
  stub = ds_lib.Dataset(path=str(tmp_path), task="transfer_cube", cameras=(), image_size=None, episodes=eps)
  monkeypatch.setattr(ds_lib, "read_dataset", lambda path: stub)
  monkeypatch.setattr(scene_lib, "make_model", lambda task, control="joint": m)
  out = str(tmp_path / "ep.mp4")
  cli.call(
    render_cli,
    [
      f"--dataset={tmp_path}",
      "--episode=0",
      "--camera=top",
      f"--out={out}",
      "--image_size=24x32",
      "--batch=2",
      "--no_shadows",
    ],
  )
  frames = iio.imread(out)
  assert frames.shape == (3, 24, 32, 3)
  for bad, msg in (
    (["--episode=1"], "out of range"),
    (["--camera=nope"], "unknown camera"),
    (["--image_size=24"], "HEIGHTxWIDTH"),
    (["--compare"], "no images"),
  ):
    args = [f"--dataset={tmp_path}", "--episode=0", "--camera=top", f"--out={out}"]
    args = [a for a in args if a.split("=")[0] not in {b.split("=")[0] for b in bad}] + bad
    with pytest.raises(ValueError, match=msg):
      cli.call(render_cli, args)
  monkeypatch.undo()
  with pytest.raises(OSError, match="no dataset"):
    cli.call(render_cli, [f"--dataset={tmp_path / 'missing'}", f"--out={out}"])


def test_project_scenes_get_their_visual_settings_without_registration():
  scene = pytest.importorskip("envs_mjx.scene")
  m = scene.make_model("insertion", "ee")
  opts = R.options_for(mjx.put_model(m))  # never registered by hand in this test
  assert opts == R.RenderOptions.from_model(m)
  np.testing.assert_allclose(opts.headlight_ambient, m.vis.headlight.ambient)
  other = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
  with pytest.warns(UserWarning, match="not registered"):
    assert R.options_for(mjx.put_model(other)) == R.RenderOptions()


def test_block_size_for_spreads_rays_over_the_batch():
  n, budget = 480 * 640, R.RAYS_PER_STEP
  assert R.block_size_for(8, n, budget) == n  # 8 x 307200 rays fit in one 4M-ray step: one block per image
  assert R.block_size_for(1, 5000, budget) == 5000  # never more than the image
  if jax.default_backend() == "cpu":  # CPU default: about MIN_BLOCK_SIZE per image, whatever the batch
    assert R.block_size_for(8, n) == R.block_size_for(1, n) == -(-n // 38)
  for batch in (14, 64, 250, 512, 4096):
    bs = R.block_size_for(batch, n, budget)
    blocks = -(-n // bs)
    assert bs * blocks - n < blocks  # pixels spread evenly: less than one padded ray per block
    per_image = max(R.MIN_BLOCK_SIZE, R.RAYS_PER_STEP // batch)  # the budget, or the minimum block
    assert bs <= per_image and blocks == -(-n // per_image)  # as few blocks as the budget allows
  with pytest.raises(ValueError, match="positive"):
    R.block_size_for(8, 0)


@pytest.mark.integration
def test_batch_render_fn_images_do_not_depend_on_the_block_size():
  """act_jax.data.make_render_fn with 8192-ray blocks (2 per 96x128 image) equals one block per image."""
  m = scene_lib.make_model("transfer_cube")
  mx = mjx.put_model(m)
  q = np.tile(m.qpos0[None].astype(np.float32), (3, 1))
  q[:, :6] += 0.1 * np.random.default_rng(0).normal(size=(3, 6))
  fixed = jax.jit(data_lib.make_render_fn(mx, ("top",), 96, 128, rays_per_step=0))(q)
  spread = jax.jit(data_lib.make_render_fn(mx, ("top",), 96, 128, rays_per_step=R.RAYS_PER_STEP))(q)
  assert fixed.shape == (3, 1, 96, 128, 3)
  assert (fixed > 0).any()
  np.testing.assert_array_equal(np.asarray(fixed), np.asarray(spread))


# --------------------------------------------------------------------------------------------------
# Culling (tiles with candidate lists) against the full loop over geoms (culling=False).
# The two compute the same (ray, geom) arithmetic, but XLA fuses and vectorises the two programs
# differently, which moves the last bits of a ray parameter found by a cancelling quadratic: depth
# differs by a few float32 roundings (measured: up to 2.2e-5 m at 480x640, 6.7e-6 m at 120x160), and
# where a shadow ray grazes an occluder's edge that can flip it (measured: 8 of 614,400 pixels differ at
# 480x640 top, one of them by 24 levels; none at 120x160 and below). Segmentation must be equal.
DEPTH_TOL = 1e-4  # metres
CULL_KW = dict(depth=True, segmentation=True)


def _all_cameras(mx, qs, h, w, **kw):
  """Outputs (states, cameras, ...) of every state x camera, one jitted program (cameras vmapped)."""
  cams = jnp.arange(mx.ncam, dtype=jnp.int32)
  one = lambda q, c: R.render_qpos(mx, q, c, h, w, **CULL_KW, **kw)
  fn = jax.jit(jax.vmap(jax.vmap(one, (None, 0)), (0, None)))
  return jax.tree.map(np.asarray, fn(jnp.asarray(np.asarray(qs, np.float32)), cams))


def _assert_same_images(full, culled, what):
  np.testing.assert_array_equal(culled["segmentation"], full["segmentation"], err_msg=what)
  rgb = np.abs(culled["rgb"].astype(int) - full["rgb"].astype(int)).max(-1)
  assert np.mean(rgb > 0) <= 2e-3, f"{what}: rgb differs on {np.mean(rgb > 0):.2%} of pixels"
  derr = np.abs(culled["depth"] - full["depth"]).max()
  assert derr <= DEPTH_TOL, f"{what}: depth differs by up to {derr:.2e} m"
  assert (full["segmentation"] >= 0).mean() > 0.2, f"{what}: the test images hardly show anything"


def _tile_counts(mx, q, camera, h, w, tile, k):
  """Candidates per tile and culled segment of one camera image (the lists the renderer builds)."""
  opts = R.options_for(mx)
  st = R._static_info(mx, opts)
  fr = R._frame(
    mx, R.kinematics_data(mx, jnp.asarray(q, jnp.float32)), st, R.camera_id(mx, camera), opts, None, None
  )
  culled = R._culled_segments(st, k)
  n_tiles = -(-h // tile) * -(-w // tile)
  masks = R._screen_masks(fr, st, culled, h, w, tile, jnp.arange(n_tiles))
  return [np.asarray(mk).sum(1) for mk in masks if mk is not None]


@pytest.mark.integration
def test_culling_matches_the_full_loop_with_overflowing_tiles(own):
  """Own scene (every primitive type), shadows on, 36x52 images (partial tiles), two states: with one
  candidate slot per pass every culled type's lists overflow, and the overflow passes must find every
  geom the full loop finds."""
  m, mx, _ = own
  qs = _own_states(m)[1:]
  counts = np.concatenate(_tile_counts(mx, qs[0], "top", 36, 52, 8, 1))
  assert counts.max() > 1, "the overflow case is not exercised"
  d = [_data(m, q) for q in qs]
  full = renderer(mx, 36, 52, culling=False, **CULL_KW)
  culled = renderer(mx, 36, 52, culling=True, tile_size=8, tile_candidates=1, **CULL_KW)
  for n, dn in enumerate(d):
    _assert_same_images(full(dn, "top"), culled(dn, "top"), f"own scene, state {n}")


@pytest.mark.integration
def test_culling_matches_the_full_loop_with_a_spotlight_shadow():
  """Shadow rays towards a spot light (the positional-light lists) and material colours."""
  m = mujoco.MjModel.from_xml_string(MATERIAL_XML)
  R.register_model(m)
  mx = mjx.put_model(m)
  d = _data(m, m.qpos0)
  full = renderer(mx, 40, 48, culling=False, **CULL_KW)(d, "c")
  culled = renderer(mx, 40, 48, culling=True, tile_size=8, tile_candidates=1, **CULL_KW)(d, "c")
  _assert_same_images(full, culled, "material scene")


@pytest.mark.integration
def test_culling_matches_the_full_loop_on_all_cameras_of_the_own_scene(own):
  """All cameras (vmapped), three states, one and two slots per pass, 8 and 16 pixel tiles."""
  m, mx, _ = own
  qs = _own_states(m)
  full = _all_cameras(mx, qs, 36, 52, culling=False)
  for kw in (dict(tile_size=8, tile_candidates=1), dict(tile_size=16, tile_candidates=2)):
    _assert_same_images(full, _all_cameras(mx, qs, 36, 52, culling=True, **kw), f"own scene {kw}")


@pytest.mark.integration
@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_culling_matches_the_full_loop_on_aloha(task):
  """Both tasks, all seven cameras (the wrist cameras see their own grippers up close: spheres that
  reach behind the camera plane cover every tile), three arm poses, 24x32 with 8x8 tiles."""
  scene = pytest.importorskip("envs_mjx.scene")
  m = scene.make_model(task)
  R.register_model(m)
  mx = mjx.put_model(m)
  qs = _aloha_states(m)
  full = _all_cameras(mx, qs, 24, 32, culling=False)
  culled = _all_cameras(mx, qs, 24, 32, culling=True, tile_size=8)
  _assert_same_images(full, culled, task)


@pytest.mark.integration
def test_culled_tiles_equal_the_full_loop_outside_jit(own):
  """Op by op (no jit around the renderer), the tiled path with one slot per pass (every culled type's
  lists overflow) gives the same hit geoms as the full loop and depths within a few roundings
  (measured: 7.7e-7 m; the while loop's body is still compiled on its own),
  for every tile of a 24x40 image with partial tiles, shadows on, three states and two cameras."""
  m, mx, opts = own
  st = R._static_info(mx, opts)
  h, w, tile = 24, 40, 16  # 2 x 3 tiles, the last column of tiles half outside the image
  idx = jnp.arange(h * w, dtype=jnp.int32)
  overflow = False
  for q in _own_states(m):
    d = _data(m, q)
    for cam in ("top", "wrist"):
      fr = R._frame(mx, d, st, R.camera_id(mx, cam), opts, None, None)
      full = R._render_block(
        fr,
        st,
        R._pixel_dirs(fr, idx // w, idx % w, h, w),
        True,
        True,
        lambda o, dd, tmin, tmax, any_hit=False, light=None, rays_valid=None: R._intersect(
          fr, st.segments, o, dd, tmin, tmax, any_hit=any_hit
        ),
      )
      raw = lambda r: {"k": r["k"], "depth": r["depth"], "rgb_f": jnp.stack(r["rgb_f"], -1)}  # planar
      tiled = R._render_tiles(fr, st, h, w, True, True, 1 << 20, tile, 1, raw)
      np.testing.assert_array_equal(np.asarray(tiled["k"]), np.asarray(full["k"]), err_msg=cam)
      np.testing.assert_allclose(np.asarray(tiled["depth"]), np.asarray(full["depth"]), atol=DEPTH_TOL)
      np.testing.assert_allclose(np.asarray(tiled["rgb_f"]), np.asarray(full["rgb_f"]), atol=2e-3)
      counts = np.concatenate(_tile_counts(mx, q, cam, h, w, tile, 1))
      overflow |= counts.max() > 1
  assert overflow, "the overflow case is not exercised"
