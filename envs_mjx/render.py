"""In-graph batched camera renderer for MJX scenes: a JAX ray caster over primitive geoms.

MJX's own batch renderer needs MuJoCo Warp, which this project does not use, so images are made by
casting one ray per pixel against every visible geom with vectorised per-primitive intersection
(plane, sphere, capsule, ellipsoid, cylinder, box). Everything is a pure JAX function of
(mjx.Model, mjx.Data): jittable, vmappable over environments and over camera ids, deterministic.

Camera model (the same as mujoco.Renderer): the camera looks along its local -z with y up; the
vertical field of view is `mx.cam_fovy` (degrees); pixel (i, j) is sampled at its centre, row 0 at
the top of the image. Rays are cast with camera-frame direction (x, y, -1), so the ray parameter of a
hit is directly its depth along the camera axis, the quantity MuJoCo's depth buffer returns; hits
closer than the near plane (`znear * extent`, as in MuJoCo) are clipped away.

Shading follows MuJoCo's fixed-function OpenGL model: per light ambient + Lambertian diffuse +
Blinn-Phong specular (default material: specular 0.5, shininess 0.5 -> exponent 64), the headlight as
a directional light from the camera, optional hard shadows (one shadow ray per light that casts
shadows) that remove a light's diffuse and specular terms as MuJoCo's shadow maps do.

Memory: pixels are processed in blocks of `block_size` rays with `lax.map`; inside a block all geoms
of one primitive type are intersected at once as (block, n_geoms_of_type) elementwise arithmetic
ending in one min/argmin reduction, so the largest intermediate is block x n_type per env and no
(envs x pixels x geoms) array is ever built. Per-pixel vectors are kept as tuples of (rays,) arrays
(structure of arrays), which vectorises well on CPU and keeps XLA away from tiny batched matmuls.
Culling (the default; `culling=False` is the previous full loop): the image is cast in tiles whose
rays are tested only against the geoms whose projected bounding spheres touch the tile (shadow rays:
the geoms that can lie between the tile's hit points and the light), in fixed-size passes over
per-tile candidate lists; see the "Culling" section below.
See docs/notes/render.md for measurements and the OpenGL agreement.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np

from envs_mjx import constants, scene

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
_TYPE_NAMES = {int(v): k.replace("mjGEOM_", "").lower() for k, v in mujoco.mjtGeom.__members__.items()}

_LIGHT_DIRECTIONAL = int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
_LIGHT_SPOT = int(mujoco.mjtLightType.mjLIGHT_SPOT)
_CAMLIGHT_TRACK = int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK)
_CAMLIGHT_TRACKCOM = int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)

_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's internal geom rgba default
_EPS = 1e-9
_INF = jnp.inf


# --------------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RenderOptions:
  """Static render settings that an mjx.Model does not carry (MuJoCo's `visual` element etc.).

  Defaults are MuJoCo's defaults, so a scene that keeps its `<visual>` defaults and has its lights in
  the world body renders correctly without options. `from_model(mj_model)` reads them exactly.
  """

  headlight_active: bool = True
  headlight_ambient: tuple[float, float, float] = (0.1, 0.1, 0.1)
  headlight_diffuse: tuple[float, float, float] = (0.4, 0.4, 0.4)
  headlight_specular: tuple[float, float, float] = (0.5, 0.5, 0.5)
  znear: float = 0.01  # near clipping plane, in units of the model extent (vis.map.znear)
  zfar: float = 50.0  # far clipping plane, in units of the model extent (vis.map.zfar)
  # Which geom groups are drawn (mjvOption.geomgroup default: groups 0, 1, 2).
  geomgroup: tuple[bool, ...] = (True, True, True, False, False, False)
  background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rgb in [0, 1] where rays miss
  # Body of each light (mjx.Model has no light_bodyid); None: lights keep their qpos0 world pose.
  light_bodyid: tuple[int, ...] | None = None
  # Geoms of unsupported types (mesh, hfield, sdf) in a drawn group: error (False) or skip (True).
  skip_unsupported: bool = False

  @classmethod
  def from_model(cls, m: mujoco.MjModel, **overrides: Any) -> "RenderOptions":
    """Reads headlight, clipping planes and light bodies of a MuJoCo model; `overrides` win."""
    hl = m.vis.headlight
    kw = dict(
      headlight_active=bool(hl.active),
      headlight_ambient=tuple(float(x) for x in hl.ambient),
      headlight_diffuse=tuple(float(x) for x in hl.diffuse),
      headlight_specular=tuple(float(x) for x in hl.specular),
      znear=float(m.vis.map.znear),
      zfar=float(m.vis.map.zfar),
      light_bodyid=tuple(int(b) for b in m.light_bodyid),
    )
    kw.update(overrides)
    return cls(**kw)


@dataclasses.dataclass(frozen=True)
class DomainRandomization:
  """Amplitudes of the optional per-frame domain randomisation (all zero = off).

  Groups of geoms: `table_rgb` jitters geoms of bodies welded to the world (table, floor, static
  decor), `object_rgb` geoms of bodies with a free joint (cube, peg, socket), `robot_rgb` all other
  geoms. Colour jitter is uniform +-amplitude per channel per geom, clipped to [0, 1].
  """

  light_dir_deg: float = 0.0  # max tilt of each light direction (and position about the origin)
  light_intensity: float = 0.0  # diffuse/specular scale uniform in [1 - a, 1 + a]
  ambient: float = 0.0  # added uniform in [-a, a] to every light's and the headlight's ambient
  table_rgb: float = 0.0
  object_rgb: float = 0.0
  robot_rgb: float = 0.0
  camera_pos: float = 0.0  # camera translation uniform in [-a, a] m per axis
  camera_rot_deg: float = 0.0  # camera rotation about a random axis, angle uniform in [-a, a]


_REGISTRY: dict[tuple, RenderOptions] = {}


def _fingerprint(m: mujoco.MjModel | mjx.Model) -> tuple:
  """Key that identifies a model across mujoco.MjModel and its mjx.put_model copy."""
  return (
    bytes(m.names),
    int(m.ngeom),
    int(m.nbody),
    int(m.ncam),
    int(m.nlight),
    np.asarray(m.geom_type).tobytes(),
  )


def register_model(m: mujoco.MjModel, **overrides: Any) -> RenderOptions:
  """Remembers RenderOptions.from_model(m) for every mjx.Model made from m (matched by names/sizes).

  `render(..., options=None)` then uses the model's own headlight, clipping planes and light bodies;
  without registration (and without `options`) MuJoCo's default visual settings are assumed.
  """
  opts = RenderOptions.from_model(m, **overrides)
  _REGISTRY[_fingerprint(m)] = opts
  return opts


_WARNED: set = set()
_SCENES_REGISTERED = False


def _register_project_scenes() -> None:
  """Registers every envs_mjx.scene model (all tasks x control modes), so that the project's own
  scenes get their <visual> settings without the caller doing anything."""
  global _SCENES_REGISTERED
  if _SCENES_REGISTERED:
    return
  _SCENES_REGISTERED = True
  for task in constants.TASKS:
    for control in constants.CONTROL_MODES:
      register_model(scene.make_model(task, control))


def options_for(mx: mjx.Model) -> RenderOptions:
  """RenderOptions registered for this model (the project's ALOHA scenes are found automatically),
  else MuJoCo's defaults with a one-time warning."""
  key = _fingerprint(mx)
  if key not in _REGISTRY:
    _register_project_scenes()
  if key not in _REGISTRY:
    if key not in _WARNED:
      _WARNED.add(key)
      warnings.warn(
        "render: this model was not registered; using MuJoCo's default headlight and "
        "clipping planes. Call envs_mjx.render.register_model(mj_model) once, or pass "
        "options=RenderOptions.from_model(mj_model).",
        stacklevel=3,
      )
    return RenderOptions()
  return _REGISTRY[key]


DEFAULT_DR = DomainRandomization(
  light_dir_deg=10.0,
  light_intensity=0.2,
  ambient=0.05,
  table_rgb=0.08,
  object_rgb=0.1,
  robot_rgb=0.05,
  camera_pos=0.005,
  camera_rot_deg=1.0,
)


# --------------------------------------------------------------------------------------------------
# Static (Python-side) model information
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Static:
  geom_ids: np.ndarray  # (G,) visible geom ids, grouped by type
  segments: tuple[tuple[int, int, int], ...]  # (type, start, end) into geom_ids
  types: np.ndarray  # (G,) geom type of each visible geom
  geom_group_dr: np.ndarray  # (G,) 0 table/static, 1 free object, 2 robot/other
  casts_shadow: tuple[bool, ...]  # per light; True where castshadow is traced (decided in-graph)
  light_types: tuple[int | None, ...]  # per light; None where light_type is traced
  spec_exponent: int | None  # Phong exponent when the same for every geom (no materials), else None
  headlight_specular_zero: bool


def _concrete(x) -> np.ndarray | None:
  """numpy value of x if it is not a tracer (mjx.Model fields may be traced under jit)."""
  try:
    return np.asarray(x)
  except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError, TypeError):
    return None


def _static_info(mx: mjx.Model, opts: RenderOptions) -> _Static:
  gtype = np.asarray(mx.geom_type)
  group = np.clip(np.asarray(mx.geom_group), 0, len(opts.geomgroup) - 1)
  vis = np.asarray(opts.geomgroup, bool)[group]
  rgba = _concrete(mx.geom_rgba)
  matid = _concrete(mx.geom_matid)
  if rgba is not None and matid is not None:
    # Statically drop transparent geoms (the in-graph alpha test stays for traced models).
    mat_rgba = _concrete(mx.mat_rgba)
    alpha = rgba[:, 3].copy()
    if mat_rgba is not None and len(mat_rgba):
      use_mat = (matid >= 0) & np.all(np.isclose(rgba, _DEFAULT_RGBA), axis=1)
      alpha = np.where(use_mat, mat_rgba[np.maximum(matid, 0), 3], alpha)
    vis &= alpha > 0
  unsupported = vis & ~np.isin(gtype, SUPPORTED_TYPES)
  if unsupported.any():
    if not opts.skip_unsupported:
      bad = np.nonzero(unsupported)[0]
      names = ", ".join(
        f"{_name(mx, mujoco.mjtObj.mjOBJ_GEOM, g) or g} ({_TYPE_NAMES[int(gtype[g])]})" for g in bad[:5]
      )
      raise ValueError(
        f"render: {len(bad)} visible geom(s) have types the ray caster does not support: {names}. "
        "Use primitives (plane, sphere, capsule, ellipsoid, cylinder, box), move them to geom group "
        ">= 3, or pass RenderOptions(skip_unsupported=True) to leave them out."
      )
    vis &= ~unsupported
  ids, segs, start = [], [], 0
  for t in SUPPORTED_TYPES:
    sel = np.nonzero(vis & (gtype == t))[0]
    if sel.size:
      ids.append(sel)
      segs.append((t, start, start + sel.size))
      start += sel.size
  geom_ids = np.concatenate(ids).astype(np.int32) if ids else np.zeros((0,), np.int32)
  # Domain-randomisation colour groups from the kinematic tree.
  body = np.asarray(mx.geom_bodyid)[geom_ids]
  weld = np.asarray(mx.body_weldid)[body]
  root = np.asarray(mx.body_rootid)[body]
  jadr, jnum = np.asarray(mx.body_jntadr), np.asarray(mx.body_jntnum)
  jtype = np.asarray(mx.jnt_type)
  free = np.array([jnum[r] > 0 and jtype[jadr[r]] == mujoco.mjtJoint.mjJNT_FREE for r in root], bool)
  drg = np.where(weld == 0, 0, np.where(free, 1, 2)).astype(np.int32)
  cs = _concrete(mx.light_castshadow)
  casts = tuple(bool(x) for x in cs) if cs is not None else (True,) * mx.nlight
  lt = _concrete(mx.light_type)
  ltypes = tuple(int(x) for x in lt) if lt is not None else (None,) * mx.nlight
  hl_zero = (not opts.headlight_active) or not any(opts.headlight_specular)
  expo = 64 if mx.nmat == 0 else None  # default material: shininess 0.5 -> OpenGL exponent 128 * 0.5
  return _Static(
    geom_ids=geom_ids,
    segments=tuple(segs),
    types=gtype[geom_ids].astype(np.int32),
    geom_group_dr=drg,
    casts_shadow=casts,
    light_types=ltypes,
    headlight_specular_zero=hl_zero,
    spec_exponent=expo,
  )


def _name(mx: mjx.Model, objtype, i: int) -> str:
  adr = {mujoco.mjtObj.mjOBJ_GEOM: mx.name_geomadr, mujoco.mjtObj.mjOBJ_CAMERA: mx.name_camadr}[objtype]
  start = int(adr[i])
  end = mx.names.find(b"\0", start)
  return mx.names[start:end].decode()


def camera_names(mx: mjx.Model) -> tuple[str, ...]:
  """Names of the model's cameras in id order."""
  return tuple(_name(mx, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mx.ncam))


def camera_id(mx: mjx.Model, camera: str | int | jax.Array) -> int | jax.Array:
  """Camera name or id -> id; a traced integer passes through (so cameras can be vmapped)."""
  if isinstance(camera, str):
    names = camera_names(mx)
    if camera not in names:
      raise ValueError(f"render: unknown camera {camera!r}; the model has cameras {list(names)}")
    return names.index(camera)
  if isinstance(camera, (int, np.integer)):
    if not 0 <= int(camera) < mx.ncam:
      raise ValueError(f"render: camera id {camera} out of range; the model has {mx.ncam} cameras")
    return int(camera)
  if mx.ncam == 0:
    raise ValueError("render: the model defines no cameras")
  return jnp.asarray(camera, jnp.int32)


# --------------------------------------------------------------------------------------------------
# Ray-primitive intersection. All arguments are arrays broadcastable to a common shape (rays, geoms):
# local ray origin (ox, oy, oz), local direction (dx, dy, dz), geom sizes s0, s1, s2, interval
# [tmin, tmax]. They return the smallest ray parameter t in [tmin, tmax] of a surface hit, or inf.
# --------------------------------------------------------------------------------------------------
def _nonzero(x):
  """x with exact zeros nudged away from 0 (keeps sign), so divisions never make NaN."""
  return jnp.where(jnp.abs(x) < _EPS, jnp.where(x < 0, -_EPS, _EPS), x)


def _first_root(a, b, c, tmin, tmax):
  """Both roots of a t^2 + 2 b t + c = 0 (a > 0) -> (root0 <= root1), each inf when invalid."""
  det = b * b - a * c
  ok = det >= 0
  sq = jnp.sqrt(jnp.maximum(det, 0.0))
  # Cancellation-free form: qq = -(b + sign(b) sq); roots qq / a and c / qq (their product is c / a).
  # Matters for shadow rays leaving a curved surface, whose small root would otherwise be noise.
  qq = _nonzero(-(b + jnp.where(b >= 0, sq, -sq)))
  ra = qq / jnp.maximum(a, _EPS * _EPS)
  rb = c / qq
  r0, r1 = jnp.minimum(ra, rb), jnp.maximum(ra, rb)
  r0 = jnp.where(ok & (r0 >= tmin) & (r0 <= tmax), r0, _INF)
  r1 = jnp.where(ok & (r1 >= tmin) & (r1 <= tmax), r1, _INF)
  return r0, r1


def _hit_plane(ox, oy, oz, dx, dy, dz, s0, s1, s2, tmin, tmax):
  del s2
  t = -oz / _nonzero(dz)
  px, py = ox + t * dx, oy + t * dy
  ok = (dz < 0) & (t >= tmin) & (t <= tmax)  # front face only, as MuJoCo draws planes
  ok &= ((s0 <= 0) | (jnp.abs(px) <= s0)) & ((s1 <= 0) | (jnp.abs(py) <= s1))
  return jnp.where(ok, t, _INF)


def _hit_ellipsoid(ox, oy, oz, dx, dy, dz, s0, s1, s2, tmin, tmax):
  # Scale to the unit sphere; the ray parameter is unchanged by the scaling.
  ox, oy, oz = ox / s0, oy / s1, oz / s2
  dx, dy, dz = dx / s0, dy / s1, dz / s2
  a = dx * dx + dy * dy + dz * dz
  b = ox * dx + oy * dy + oz * dz
  c = ox * ox + oy * oy + oz * oz - 1.0
  r0, r1 = _first_root(a, b, c, tmin, tmax)
  return jnp.minimum(r0, r1)


def _hit_sphere(ox, oy, oz, dx, dy, dz, s0, s1, s2, tmin, tmax):
  del s1, s2
  a = dx * dx + dy * dy + dz * dz
  b = ox * dx + oy * dy + oz * dz
  c = ox * ox + oy * oy + oz * oz - s0 * s0
  r0, r1 = _first_root(a, b, c, tmin, tmax)
  return jnp.minimum(r0, r1)


def _side(ox, oy, oz, dx, dy, dz, r, h, tmin, tmax):
  """Round side of a z-axis cylinder of radius r, half height h."""
  a = dx * dx + dy * dy
  b = ox * dx + oy * dy
  c = ox * ox + oy * oy - r * r
  r0, r1 = _first_root(a, b, c, tmin, tmax)
  r0 = jnp.where(jnp.abs(oz + r0 * dz) <= h, r0, _INF)
  r1 = jnp.where(jnp.abs(oz + r1 * dz) <= h, r1, _INF)
  return jnp.minimum(r0, r1)


def _hit_capsule(ox, oy, oz, dx, dy, dz, s0, s1, s2, tmin, tmax):
  del s2
  t = _side(ox, oy, oz, dx, dy, dz, s0, s1, tmin, tmax)
  a = dx * dx + dy * dy + dz * dz
  for sign in (1.0, -1.0):  # hemispherical caps at z = +-h
    cz = oz - sign * s1
    b = ox * dx + oy * dy + cz * dz
    c = ox * ox + oy * oy + cz * cz - s0 * s0
    r0, r1 = _first_root(a, b, c, tmin, tmax)
    r0 = jnp.where(sign * (oz + r0 * dz) >= s1, r0, _INF)
    r1 = jnp.where(sign * (oz + r1 * dz) >= s1, r1, _INF)
    t = jnp.minimum(t, jnp.minimum(r0, r1))
  return t


def _hit_cylinder(ox, oy, oz, dx, dy, dz, s0, s1, s2, tmin, tmax):
  del s2
  t = _side(ox, oy, oz, dx, dy, dz, s0, s1, tmin, tmax)
  inv = 1.0 / _nonzero(dz)
  for sign in (1.0, -1.0):  # flat caps
    tc = (sign * s1 - oz) * inv
    px, py = ox + tc * dx, oy + tc * dy
    ok = (px * px + py * py <= s0 * s0) & (tc >= tmin) & (tc <= tmax)
    t = jnp.minimum(t, jnp.where(ok, tc, _INF))
  return t


def _hit_box(ox, oy, oz, dx, dy, dz, s0, s1, s2, tmin, tmax):
  # Slab method; a ray starting inside the box (or cut by the near plane) sees the far faces.
  tnear, tfar = -_INF, _INF
  for o, d, s in ((ox, dx, s0), (oy, dy, s1), (oz, dz, s2)):
    inv = 1.0 / _nonzero(d)
    t1, t2 = (-s - o) * inv, (s - o) * inv
    tnear = jnp.maximum(tnear, jnp.minimum(t1, t2))
    tfar = jnp.minimum(tfar, jnp.maximum(t1, t2))
  ok = tnear <= tfar
  t = jnp.where(
    ok & (tnear >= tmin) & (tnear <= tmax), tnear, jnp.where(ok & (tfar >= tmin) & (tfar <= tmax), tfar, _INF)
  )
  return t


_HIT = {
  PLANE: _hit_plane,
  SPHERE: _hit_sphere,
  CAPSULE: _hit_capsule,
  ELLIPSOID: _hit_ellipsoid,
  CYLINDER: _hit_cylinder,
  BOX: _hit_box,
}


def _normal_local(gtype, q, size, present=SUPPORTED_TYPES):
  """Outward surface normal (unnormalised, 3-tuple) at local point q (3-tuple of (P,)) of geoms of
  type gtype (P,) and size (3-tuple); only the formulas of the `present` types are evaluated."""
  qx, qy, qz = q
  s0, s1, s2 = size
  zero, one = jnp.zeros_like(qx), jnp.ones_like(qx)
  n = (qx, qy, qz)  # sphere: q itself

  def pick(cond, new, old):
    return tuple(jnp.where(cond, a, b) for a, b in zip(new, old))

  if BOX in present:  # the face whose normalised coordinate is largest
    ax = jnp.abs(qx) / jnp.maximum(s0, _EPS)
    ay = jnp.abs(qy) / jnp.maximum(s1, _EPS)
    az = jnp.abs(qz) / jnp.maximum(s2, _EPS)
    bx = (ax >= ay) & (ax >= az)
    by = ~bx & (ay >= az)
    bz = ~bx & ~by
    n = pick(
      gtype == BOX,
      (
        jnp.where(bx, jnp.sign(qx), zero),
        jnp.where(by, jnp.sign(qy), zero),
        jnp.where(bz, jnp.sign(qz), zero),
      ),
      n,
    )
  if CAPSULE in present:
    n = pick(gtype == CAPSULE, (qx, qy, qz - jnp.clip(qz, -s1, s1)), n)
  if CYLINDER in present:
    rho = jnp.sqrt(qx * qx + qy * qy)
    on_cap = (s1 - jnp.abs(qz)) < (s0 - rho)
    n = pick(
      gtype == CYLINDER,
      (jnp.where(on_cap, zero, qx), jnp.where(on_cap, zero, qy), jnp.where(on_cap, jnp.sign(qz), zero)),
      n,
    )
  if ELLIPSOID in present:
    n = pick(gtype == ELLIPSOID, tuple(v / jnp.maximum(sz * sz, _EPS) for v, sz in zip(q, size)), n)
  if PLANE in present:
    n = pick(gtype == PLANE, (zero, zero, one), n)
  return n


def _normalize(v, axis=-1):
  return v / jnp.maximum(jnp.linalg.norm(v, axis=axis, keepdims=True), _EPS)


# --------------------------------------------------------------------------------------------------
# Per-frame scene arrays
# --------------------------------------------------------------------------------------------------
def _frame(mx, data, st: _Static, cam, opts: RenderOptions, dr_key, dr: DomainRandomization | None):
  """Everything per frame that does not depend on the pixel: geom poses, colours, camera, lights."""
  gid = jnp.asarray(st.geom_ids)
  xpos = data.geom_xpos[gid]  # (G, 3)
  xmat = data.geom_xmat[gid]  # (G, 3, 3)
  size = mx.geom_size[gid]  # (G, 3)
  rgba = mx.geom_rgba[gid]  # (G, 4)
  spec = jnp.full((gid.shape[0],), 0.5)
  shin = jnp.full((gid.shape[0],), 0.5)
  emis = jnp.zeros((gid.shape[0],))
  if mx.nmat > 0:
    matid = mx.geom_matid[gid]
    has = matid >= 0
    mi = jnp.maximum(matid, 0)
    use_mat = has & jnp.all(jnp.abs(rgba - _DEFAULT_RGBA) < 1e-6, axis=-1)
    rgba = jnp.where(use_mat[:, None], mx.mat_rgba[mi], rgba)
    spec = jnp.where(has, mx.mat_specular[mi], spec)
    shin = jnp.where(has, mx.mat_shininess[mi], shin)
    emis = jnp.where(has, mx.mat_emission[mi], emis)
  visible = rgba[:, 3] > 0  # in-graph alpha test (model fields may be traced)

  cam_pos = data.cam_xpos[cam]  # (3,)
  cam_mat = data.cam_xmat[cam]  # (3, 3) columns: right, up, backward
  fovy = mx.cam_fovy[cam]
  extent = mx.stat.extent

  nl = mx.nlight
  if nl:
    if opts.light_bodyid is not None:
      if len(opts.light_bodyid) != nl:
        raise ValueError(
          f"render: RenderOptions.light_bodyid has {len(opts.light_bodyid)} entries "
          f"but the model has {nl} lights; build it with RenderOptions.from_model"
        )
      bid = np.asarray(opts.light_bodyid)
      mode = np.asarray(mx.light_mode)
      bpos, bmat = data.xpos[bid], data.xmat[bid]
      fixed_pos = bpos + jnp.einsum("lij,lj->li", bmat, mx.light_pos)
      fixed_dir = jnp.einsum("lij,lj->li", bmat, mx.light_dir)
      track = np.isin(mode, (_CAMLIGHT_TRACK, _CAMLIGHT_TRACKCOM))[:, None]
      lpos = jnp.where(track, bpos + mx.light_pos0, fixed_pos)
      ldir = jnp.where(track, mx.light_dir0, fixed_dir)
    else:
      lpos, ldir = mx.light_pos0, mx.light_dir0
    ldir = _normalize(ldir)
    lamb, ldif, lspe = mx.light_ambient, mx.light_diffuse, mx.light_specular
    ltype, lact, lshadow = mx.light_type, mx.light_active, mx.light_castshadow
    latt, lcut, lexp = mx.light_attenuation, mx.light_cutoff, mx.light_exponent
  else:
    lpos = ldir = lamb = ldif = lspe = latt = jnp.zeros((0, 3))
    ltype = lact = lshadow = lcut = lexp = jnp.zeros((0,))
  hl_amb = jnp.asarray(opts.headlight_ambient) * opts.headlight_active
  hl_dif = jnp.asarray(opts.headlight_diffuse) * opts.headlight_active
  hl_spe = jnp.asarray(opts.headlight_specular) * opts.headlight_active

  if dr is not None and dr_key is not None:
    k = jax.random.split(dr_key, 8)
    amp = jnp.asarray([dr.table_rgb, dr.object_rgb, dr.robot_rgb])[jnp.asarray(st.geom_group_dr)]
    noise = jax.random.uniform(k[0], (gid.shape[0], 3), minval=-1.0, maxval=1.0) * amp[:, None]
    rgba = rgba.at[:, :3].set(jnp.clip(rgba[:, :3] + noise, 0.0, 1.0))
    if nl:
      rot = _random_rotations(k[1], nl, dr.light_dir_deg)
      ldir = jnp.einsum("lij,lj->li", rot, ldir)
      lpos = jnp.einsum("lij,lj->li", rot, lpos)
      scale = 1.0 + dr.light_intensity * jax.random.uniform(k[2], (nl, 1), minval=-1.0, maxval=1.0)
      ldif, lspe = ldif * scale, lspe * scale
      lamb = jnp.clip(lamb + dr.ambient * jax.random.uniform(k[3], (nl, 1), minval=-1.0, maxval=1.0), 0.0)
    hl_amb = jnp.clip(hl_amb + dr.ambient * jax.random.uniform(k[4], (), minval=-1.0, maxval=1.0), 0.0)
    cam_pos = cam_pos + dr.camera_pos * jax.random.uniform(k[5], (3,), minval=-1.0, maxval=1.0)
    cam_mat = _random_rotations(k[6], 1, dr.camera_rot_deg)[0] @ cam_mat
  table = jnp.concatenate(
    [
      xmat.reshape(-1, 9),
      xpos,
      size,
      rgba[:, :3],
      spec[:, None],
      shin[:, None],
      emis[:, None],
      jnp.asarray(st.types, xpos.dtype)[:, None],
    ],
    axis=1,
  )  # (G, 22)
  return dict(
    table=table,
    rbound=_bound_radius(st.types, size) * (1 + _CULL_REL) + _CULL_ABS * extent,
    extent=extent,
    xpos=xpos,
    xmat=xmat,
    size=size,
    rgba=rgba,
    spec=spec,
    shin=shin,
    emis=emis,
    visible=visible,
    types=jnp.asarray(st.types),
    cam_pos=cam_pos,
    cam_mat=cam_mat,
    fovy=fovy,
    znear=opts.znear * extent,
    zfar=opts.zfar * extent,
    lpos=lpos,
    ldir=ldir,
    lamb=lamb,
    ldif=ldif,
    lspe=lspe,
    ltype=ltype,
    lact=lact,
    lshadow=lshadow,
    latt=latt,
    lcut=lcut,
    lexp=lexp,
    hl_amb=hl_amb,
    hl_dif=hl_dif,
    hl_spe=hl_spe,
  )


def _random_rotations(key, n, max_deg):
  """n rotation matrices about uniformly random axes with angles uniform in [-max_deg, max_deg]."""
  ka, kb = jax.random.split(key)
  axis = _normalize(jax.random.normal(ka, (n, 3)))
  ang = jnp.deg2rad(max_deg) * jax.random.uniform(kb, (n,), minval=-1.0, maxval=1.0)
  kx = jnp.cross(axis[:, None, :], jnp.eye(3)[None], axis=-1)  # (n, 3, 3): rows = axis x e_i
  kx = jnp.swapaxes(kx, 1, 2)  # skew matrix K with K v = axis x v
  s, c = jnp.sin(ang)[:, None, None], jnp.cos(ang)[:, None, None]
  return jnp.eye(3)[None] + s * kx + (1 - c) * (kx @ kx)


GEOM_LOOPS = ("vectorized", "unrolled")  # the loop orders over geoms `render` takes (same images)


def _intersect(fr, segs, o, d, tmin, tmax, any_hit=False, geom_loop="vectorized"):
  """Closest hit of rays o + t d against all visible geoms, in structure-of-arrays form.

  o: 3-tuple of world origin components, each a scalar (shared camera origin) or (P,); d: 3-tuple of
  direction components, each (P,) or a scalar (shared direction: directional-light shadow rays);
  tmin/tmax: scalars or (P,). geom_loop 'vectorized': all geoms of one
  primitive type at once as (P, n_type) arrays reduced with one min/argmin; 'unrolled': a Python
  loop over geoms on (P,) arrays with a running minimum (smaller working set, larger program).
  Returns (t (P,), index into the visible-geom list (P,) int32) or, with any_hit, a bool (P,)
  "something is hit in [tmin, tmax]".
  """
  if geom_loop not in GEOM_LOOPS:
    raise ValueError(f"render: geom_loop must be 'vectorized' or 'unrolled', got {geom_loop!r}")
  tmin, tmax = jnp.asarray(tmin), jnp.asarray(tmax)
  shapes = [jnp.shape(v) for v in (*o, *d)]
  n_rays = max((sh[0] for sh in shapes if len(sh)), default=1)
  best_t = jnp.full((n_rays,), _INF)
  best_i = jnp.full((n_rays,), -1, jnp.int32)
  if geom_loop == "unrolled":
    for t_, a, b in segs:
      for k in range(a, b):
        R, x, sz = fr["xmat"][k], fr["xpos"][k], fr["size"][k]
        rel = [o[j] - x[j] for j in range(3)]
        lo = [rel[0] * R[0, i] + rel[1] * R[1, i] + rel[2] * R[2, i] for i in range(3)]
        ld = [d[0] * R[0, i] + d[1] * R[1, i] + d[2] * R[2, i] for i in range(3)]
        t = _HIT[t_](*lo, *ld, sz[0], sz[1], sz[2], tmin, tmax)  # (P,)
        t = jnp.where(fr["visible"][k], t, _INF)
        if any_hit:
          best_t = jnp.minimum(best_t, t)
          continue
        closer = t < best_t
        best_t = jnp.where(closer, t, best_t)
        best_i = jnp.where(closer, k, best_i)
    return jnp.isfinite(best_t) if any_hit else (best_t, best_i)
  o, d, tmin, tmax = _columns(o, d, tmin, tmax)
  for t_, a, b in segs:
    best_t, best_i = _segment_all(fr, t_, a, b, o, d, tmin, tmax, any_hit, best_t, best_i)
  if any_hit:
    return jnp.isfinite(best_t)
  return best_t, best_i


def _columns(o, d, tmin, tmax):
  """Ray arrays as (P, 1) columns for broadcasting against (Gt,) geom rows; scalars stay scalars."""
  col = lambda v: v[:, None] if jnp.ndim(v) == 1 else jnp.asarray(v)
  return tuple(col(v) for v in o), tuple(col(v) for v in d), col(tmin), col(tmax)


def _segment_all(fr, t_, a, b, o, d, tmin, tmax, any_hit, best_t, best_i):
  """Rays (columns, see `_columns`) against every geom a..b-1 of type t_ at once, merged into the
  running (best_t, best_i) (P,): the strict `<` keeps the lower geom index on ties."""
  R, x, sz = fr["xmat"][a:b], fr["xpos"][a:b], fr["size"][a:b]  # (Gt, 3, 3), (Gt, 3), (Gt, 3)
  # Elementwise (no dot_general) so XLA can fuse the transform into the intersection and the min;
  # for the shared camera origin this is a (Gt,) computation done once per frame.
  rel = [o[j] - x[None, :, j] for j in range(3)]  # (1 or P, Gt)
  lo = [rel[0] * R[None, :, 0, i] + rel[1] * R[None, :, 1, i] + rel[2] * R[None, :, 2, i] for i in range(3)]
  ld = [
    d[0] * R[None, :, 0, i] + d[1] * R[None, :, 1, i] + d[2] * R[None, :, 2, i] for i in range(3)
  ]  # (P, Gt)
  t = _HIT[t_](*lo, *ld, sz[None, :, 0], sz[None, :, 1], sz[None, :, 2], tmin, tmax)  # (P, Gt)
  t = jnp.where(fr["visible"][None, a:b], t, _INF)
  if any_hit:
    return jnp.minimum(best_t, jnp.min(t, axis=1)), best_i
  tm, im = _min_argmin(t, a)
  closer = tm < best_t
  return jnp.where(closer, tm, best_t), jnp.where(closer, im, best_i)


_UNROLL_MAX = 4  # segments intersected in full with at most this many geoms: one (P,) pass per geom


def _segment_unrolled(fr, t_, a, b, o, d, tmin, tmax, any_hit, best_t, best_i):
  """`_segment_all` as a loop over the geoms a..b-1 on (P,) rays (o, d: 3-tuples of scalars or (P,)):
  the same per-(ray, geom) arithmetic and tie order (strict `<` in ascending geom order), without the
  (P, n) array and its reduction over a short axis, which XLA:CPU runs as a scalar loop."""
  for g in range(a, b):
    R, x, sz = fr["xmat"][g], fr["xpos"][g], fr["size"][g]
    rel = [o[j] - x[j] for j in range(3)]
    lo = [rel[0] * R[0, i] + rel[1] * R[1, i] + rel[2] * R[2, i] for i in range(3)]
    ld = [d[0] * R[0, i] + d[1] * R[1, i] + d[2] * R[2, i] for i in range(3)]
    t = _HIT[t_](*lo, *ld, sz[0], sz[1], sz[2], tmin, tmax)  # (P,) or scalar
    t = jnp.where(fr["visible"][g], t, _INF)
    if any_hit:
      best_t = jnp.minimum(best_t, t)
      continue
    closer = t < best_t
    best_t, best_i = jnp.where(closer, t, best_t), jnp.where(closer, g, best_i)
  return best_t, best_i


def _min_argmin(t, offset):
  """(min over axis 1, offset + its index) in one variadic reduction (one pass over t on GPU)."""
  return _min_argmin_of(t, jax.lax.broadcasted_iota(jnp.int32, t.shape, 1) + offset, 1)


def _min_argmin_of(t, idx, axis):
  """(min of t over `axis`, the smallest idx among the minima) in one variadic reduction."""

  def pick(x, y):
    take_y = (y[0] < x[0]) | ((y[0] == x[0]) & (y[1] < x[1]))
    return jnp.where(take_y, y[0], x[0]), jnp.where(take_y, y[1], x[1])

  return jax.lax.reduce(
    (t, idx), (jnp.array(_INF, t.dtype), jnp.array(np.iinfo(np.int32).max, jnp.int32)), pick, (axis,)
  )


# --------------------------------------------------------------------------------------------------
# Culling: tiles of pixels, each with fixed-length candidate lists of the geoms its rays can hit
# --------------------------------------------------------------------------------------------------
# Pixels are grouped in TILE_SIZE x TILE_SIZE tiles. Once per frame every geom's bounding sphere is
# projected to the image (the exact x/z and y/z extents of a sphere in front of the camera plane; the
# whole image for a sphere that reaches behind it), and per tile and primitive type the geoms whose
# bounds touch the tile are listed in ascending order. A tile's rays are then intersected with its
# list in passes of TILE_CANDIDATES slots: one pass statically, more in a while loop only when some
# tile of the block lists more geoms (overflow is never an error and never drops a geom; under vmap
# the loop runs as many passes as the fullest tile of the block in any image needs). Types with at most
# TILE_CANDIDATES visible geoms, and planes (unbounded), are intersected in full. Shadow rays of a tile
# use lists of the same form made per light from the tile's hit points: for a directional light, the
# geoms whose spheres overlap the points' extent across the light direction and are not wholly behind
# them; for a point or spot light, those that overlap the box around the points and the light. The
# per-(ray, geom) arithmetic and the tie order (lowest geom index) are those of the full loop, so the
# images are the same.
TILE_SIZE = 16
TILE_CANDIDATES = 1
_CULL_REL = 1e-3  # bounding radii are padded by this fraction plus _CULL_ABS x the model extent
_CULL_ABS = 1e-4
_CULL_PIXELS = 1.0  # and projected bounds by this many pixels, against rounding in both computations


def _bound_radius(types: np.ndarray, size):
  """Radius (G,) of a sphere about each geom's centre that holds the geom; inf for planes."""
  s0, s1, s2 = size[:, 0], size[:, 1], size[:, 2]
  r = jnp.full(s0.shape, _INF, size.dtype)
  for t, val in (
    (SPHERE, s0),
    (CAPSULE, s0 + s1),
    (ELLIPSOID, jnp.maximum(jnp.maximum(s0, s1), s2)),
    (CYLINDER, jnp.sqrt(s0 * s0 + s1 * s1)),
    (BOX, jnp.sqrt(s0 * s0 + s1 * s1 + s2 * s2)),
  ):
    r = jnp.where(types == t, val, r)
  return r


def _culled_segments(st: _Static, k: int) -> tuple[bool, ...]:
  """Per segment of st.segments: True where its geoms are culled per tile (more than k, not planes)."""
  return tuple(t != PLANE and b - a > k for t, a, b in st.segments)


def _candidate_lists(mask):
  """(T, n) bool 'geom may be hit in tile' -> ((T, n) int32 geom slots, listed ones first in ascending
  order; (T,) int32 how many are listed)."""
  order = jnp.argsort(jnp.where(mask, 0, 1).astype(jnp.int32), axis=1, stable=True).astype(jnp.int32)
  return order, jnp.sum(mask, axis=1, dtype=jnp.int32)


def _screen_masks(fr, st, culled, height, width, tile, tile_ids):
  """Per culled segment, (T, n) bool: the geom's projected bounding sphere touches tile tile_ids (T,)."""
  ntx = -(-width // tile)
  r = fr["rbound"]
  rel = fr["xpos"] - fr["cam_pos"][None, :]  # (G, 3)
  m = fr["cam_mat"]
  xc = rel[:, 0] * m[0, 0] + rel[:, 1] * m[1, 0] + rel[:, 2] * m[2, 0]
  yc = rel[:, 0] * m[0, 1] + rel[:, 1] * m[1, 1] + rel[:, 2] * m[2, 1]
  zc = -(rel[:, 0] * m[0, 2] + rel[:, 1] * m[1, 2] + rel[:, 2] * m[2, 2])  # depth along the view axis
  front = zc > r + _CULL_ABS * fr["extent"]  # sphere wholly in front of the camera plane
  gone = (zc + r < fr["znear"]) | (zc - r > fr["zfar"]) | ~fr["visible"]
  zs, rs = jnp.where(front, zc, 1.0), jnp.where(front, r, 0.0)
  den = zs * zs - rs * rs

  def slopes(u):  # extreme u/z over the sphere: the tangents from the eye to its circle in the (u, z) plane
    q = jnp.sqrt(jnp.maximum(u * u + den, 0.0))
    return (u * zs - rs * q) / den, (u * zs + rs * q) / den

  th = jnp.tan(jnp.deg2rad(fr["fovy"]) / 2)
  tw = th * (width / height)
  xlo, xhi = slopes(xc)
  ylo, yhi = slopes(yc)
  # Continuous pixel-centre coordinates (inverse of _pixel_dirs): col + 0.5 = (x / tw + 1) / 2 * W.
  c_lo = jnp.where(front, (xlo / tw + 1) * 0.5 * width - 0.5 - _CULL_PIXELS, -_INF)
  c_hi = jnp.where(front, (xhi / tw + 1) * 0.5 * width - 0.5 + _CULL_PIXELS, _INF)
  r_lo = jnp.where(front, (1 - yhi / th) * 0.5 * height - 0.5 - _CULL_PIXELS, -_INF)
  r_hi = jnp.where(front, (1 - ylo / th) * 0.5 * height - 0.5 + _CULL_PIXELS, _INF)
  n_tiles = -(-height // tile) * ntx
  t0c = ((tile_ids % ntx) * tile).astype(jnp.float32)[:, None]  # first column of each tile
  t0r = ((tile_ids // ntx) * tile).astype(jnp.float32)[:, None]
  inside = (tile_ids < n_tiles)[:, None]
  masks = []
  for (_, a, b), cull in zip(st.segments, culled):
    if not cull:
      masks.append(None)
      continue
    sl = slice(a, b)
    hit = (t0c <= c_hi[None, sl]) & (t0c + (tile - 1) >= c_lo[None, sl])
    hit &= (t0r <= r_hi[None, sl]) & (t0r + (tile - 1) >= r_lo[None, sl])
    masks.append(hit & ~gone[None, sl] & inside)
  return masks


def _shadow_masks(fr, st, culled, l, p, valid):
  """Per culled segment, (Tb, n) bool: the geom may block a shadow ray towards light l from a tile's
  points p (3 x (Tb, TP)) where valid (Tb, TP)."""
  r = fr["rbound"] + _CULL_ABS * fr["extent"]
  c = fr["xpos"]  # (G, 3)
  ldir = fr["ldir"][l]

  def extent(v):  # (Tb, TP) -> (min, max) over the valid points (inf, -inf for a tile without any)
    return jnp.min(jnp.where(valid, v, _INF), axis=1), jnp.max(jnp.where(valid, v, -_INF), axis=1)

  def directional():  # along -ldir to infinity: overlap across the direction, not wholly behind
    L = -ldir
    # An orthonormal pair across L, built from the world axis least aligned with it.
    ax = jnp.where(jnp.abs(L[0]) < 0.6, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    u = _normalize(jnp.cross(L, ax))
    v = jnp.cross(L, u)
    ok = None
    for e, lower_only in ((u, False), (v, False), (L, True)):
      lo, hi = extent(p[0] * e[0] + p[1] * e[1] + p[2] * e[2])
      ce = c @ e  # (G,)
      cond = ce[None, :] + r[None, :] >= lo[:, None]
      if not lower_only:
        cond &= ce[None, :] - r[None, :] <= hi[:, None]
      ok = cond if ok is None else ok & cond
    return ok

  def positional():  # segments to the light: the box around the points and the light position
    ok = None
    for j in range(3):
      lo, hi = extent(p[j])
      lo, hi = jnp.minimum(lo, fr["lpos"][l, j]), jnp.maximum(hi, fr["lpos"][l, j])
      cond = (c[None, :, j] + r[None, :] >= lo[:, None]) & (c[None, :, j] - r[None, :] <= hi[:, None])
      ok = cond if ok is None else ok & cond
    return ok

  ltype = st.light_types[l]
  if ltype == _LIGHT_DIRECTIONAL:
    ok = directional()
  elif ltype is not None:
    ok = positional()
  else:
    ok = jnp.where(fr["ltype"][l] == _LIGHT_DIRECTIONAL, directional(), positional())
  ok &= fr["visible"][None, :]
  return [ok[:, a:b] if cull else None for (_, a, b), cull in zip(st.segments, culled)]


def _segment_listed(fr, t_, a, b, lists, o, d, tmin, tmax, any_hit, best_t, best_i, k):
  """Rays of a tile block (o, d, tmin, tmax: scalars or (Tb, TP, 1)) against the geoms a + slot of
  their tile's list (lists: (order (Tb, n), count (Tb,))) in passes of k slots; merged into the
  running (best_t, best_i) (Tb, TP) as `_segment_all` does."""
  order, count = lists
  n = b - a
  n_pad = -(-n // k) * k
  order = jnp.pad(order, ((0, 0), (0, n_pad - n)))  # slots past count are masked below

  def one_pass(c0, best):
    bt, bi = best
    slot = jax.lax.dynamic_slice_in_dim(order, c0, k, axis=1)  # (Tb, k)
    g = a + slot
    listed = (c0 + jnp.arange(k, dtype=jnp.int32))[None, :] < count[:, None]
    row = lambda v: v[:, None, :]  # (Tb, k) -> (Tb, 1, k)
    R, x, sz = fr["xmat"][g], fr["xpos"][g], fr["size"][g]  # (Tb, k, 3, 3), (Tb, k, 3), (Tb, k, 3)
    rel = [o[j] - row(x[..., j]) for j in range(3)]
    lo = [
      rel[0] * row(R[..., 0, i]) + rel[1] * row(R[..., 1, i]) + rel[2] * row(R[..., 2, i]) for i in range(3)
    ]
    ld = [d[0] * row(R[..., 0, i]) + d[1] * row(R[..., 1, i]) + d[2] * row(R[..., 2, i]) for i in range(3)]
    t = _HIT[t_](*lo, *ld, row(sz[..., 0]), row(sz[..., 1]), row(sz[..., 2]), tmin, tmax)  # (Tb, TP, k)
    t = jnp.where(row(listed & fr["visible"][g]), t, _INF)
    if any_hit:
      return jnp.minimum(bt, jnp.min(t, axis=2)), bi
    if k == 1:  # one slot: nothing to reduce (a reduction over a length-1 axis is a slow loop on CPU)
      tm, im = t[..., 0], jnp.broadcast_to(g[:, :1], t.shape[:2])
    else:
      tm, im = _min_argmin_of(t, jnp.broadcast_to(row(g), t.shape), 2)
    closer = tm < bt
    return jnp.where(closer, tm, bt), jnp.where(closer, im, bi)

  # As many passes as the fullest tile of the block needs: none for a block whose tiles list nothing,
  # more than one where a tile lists more than k geoms (overflow).
  need = jnp.max(count)
  _, best = jax.lax.while_loop(
    lambda s: s[0] < need, lambda s: (s[0] + k, one_pass(s[0], s[1])), (jnp.int32(0), (best_t, best_i))
  )
  return best


def _tiled_intersect(
  fr, st, culled, lists, tb, tp, k, o, d, tmin, tmax, any_hit=False, light=None, rays_valid=None
):
  """`_intersect` for the rays of a block of tb tiles of tp pixels (P = tb x tp rays, tile-major),
  with the culled segments cut to their tile lists: the camera lists `lists` for primary rays, lists
  made here from the points o (where rays_valid) for shadow rays towards `light`."""
  tmin, tmax = jnp.asarray(tmin), jnp.asarray(tmax)
  n_rays = tb * tp
  if light is not None:
    pts = tuple(jnp.broadcast_to(v, (n_rays,)).reshape(tb, tp) for v in o)
    valid = jnp.ones((tb, tp), bool) if rays_valid is None else rays_valid.reshape(tb, tp)
    masks = _shadow_masks(fr, st, culled, light, pts, valid)
    lists = [None if mk is None else _candidate_lists(mk) for mk in masks]
  oc, dc, tminc, tmaxc = _columns(o, d, tmin, tmax)  # for the segments intersected in full
  tile_view = lambda v: v.reshape(tb, tp, 1) if jnp.ndim(v) == 1 else v
  ot, dt = tuple(tile_view(v) for v in o), tuple(tile_view(v) for v in d)
  tmint, tmaxt = tile_view(tmin), tile_view(tmax)
  best_t = jnp.full((n_rays,), _INF)
  best_i = jnp.full((n_rays,), -1, jnp.int32)
  for (t_, a, b), cull, lst in zip(st.segments, culled, lists):
    if not cull and b - a <= _UNROLL_MAX:
      best_t, best_i = _segment_unrolled(fr, t_, a, b, o, d, tmin, tmax, any_hit, best_t, best_i)
      continue
    if not cull:
      best_t, best_i = _segment_all(fr, t_, a, b, oc, dc, tminc, tmaxc, any_hit, best_t, best_i)
      continue
    bt, bi = _segment_listed(
      fr, t_, a, b, lst, ot, dt, tmint, tmaxt, any_hit, best_t.reshape(tb, tp), best_i.reshape(tb, tp), k
    )
    best_t, best_i = bt.reshape(n_rays), bi.reshape(n_rays)
  if any_hit:
    return jnp.isfinite(best_t)
  return best_t, best_i


def _pixel_dirs(fr, row, col, height, width):
  """World ray directions of pixels (row, col) (int arrays) as 3 arrays; camera-frame z is -1."""
  i = row.astype(jnp.float32)
  j = col.astype(jnp.float32)
  th = jnp.tan(jnp.deg2rad(fr["fovy"]) / 2)
  tw = th * (width / height)
  x = ((j + 0.5) / width * 2 - 1) * tw
  y = (1 - (i + 0.5) / height * 2) * th
  m = fr["cam_mat"]
  return tuple(m[r, 0] * x + m[r, 1] * y - m[r, 2] for r in range(3))


# 3-vectors as tuples of equally shaped arrays (structure of arrays: contiguous, vectorises on CPU).
def _dot(a, b):
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(a):
  inv = 1.0 / jnp.maximum(jnp.sqrt(_dot(a, a)), _EPS)
  return tuple(v * inv for v in a)


def _render_block(fr, st, d, want_rgb, shadows, isect, rays_valid=None, planar=False):
  """Hit, depth and shaded colour of the camera rays with world directions d (3 x (P,)).

  isect(o, d, tmin, tmax, any_hit=False, light=None, rays_valid=None) is the ray-scene query: the full
  loop over geoms (`_intersect`) or the culled one of a tile block (`_tiled_intersect`); light: the
  light index of a shadow query; rays_valid (P,) bool: the rays whose result is used. planar: 'rgb_f'
  as a tuple of three (P,) channels instead of one (P, 3) array."""
  o = tuple(fr["cam_pos"][j] for j in range(3))
  segs = st.segments
  t, k = isect(o, d, fr["znear"], fr["zfar"])
  hit = k >= 0
  ks = jnp.maximum(k, 0)
  out = {"depth": jnp.where(hit, t, fr["zfar"]), "k": k}
  if not want_rgb:
    return out
  ts = jnp.where(hit, t, 0.0)
  p = tuple(o[j] + ts * d[j] for j in range(3))  # world hit points
  # One gather of the hit geom's packed row: xmat 9, xpos 3, size 3, rgb 3, spec, shin, emis, type;
  # transposed to rows of (P,) so everything below is contiguous elementwise work.
  g = fr["table"][ks].T  # (22, P)
  R = [[g[3 * r + c] for c in range(3)] for r in range(3)]
  rel = tuple(p[j] - g[9 + j] for j in range(3))
  q = tuple(rel[0] * R[0][i] + rel[1] * R[1][i] + rel[2] * R[2][i] for i in range(3))  # local point
  present = tuple(sorted({t_ for t_, _, _ in segs}))
  nl = _normal_local(g[21].astype(jnp.int32), q, (g[12], g[13], g[14]), present)
  n = _unit(tuple(R[r][0] * nl[0] + R[r][1] * nl[1] + R[r][2] * nl[2] for r in range(3)))
  view = _unit(tuple(-v for v in d))
  flip = jnp.where(_dot(n, view) < 0, -1.0, 1.0)  # back side seen: face the viewer
  n = tuple(v * flip for v in n)
  base = (g[15], g[16], g[17])
  spec, expo = g[18], 128.0 * g[19]
  col = tuple(g[20] * c for c in base)

  def light_term(L, amb, dif, spe, atten, spe_zero=False):
    """(ambient rgb, attenuated diffuse + specular rgb) of one light; L: unit vector to the light."""
    ndl = jnp.maximum(_dot(n, L), 0.0)
    if spe_zero:  # statically known zero specular: skip the highlight
      return (
        tuple(amb[c] * base[c] for c in range(3)),
        tuple(atten * dif[c] * base[c] * ndl for c in range(3)),
      )
    h = _unit(tuple(L[j] + view[j] for j in range(3)))
    ndh = jnp.maximum(_dot(n, h), 0.0)
    # a static integer exponent becomes repeated squaring (no exp/log per pixel and light)
    powed = ndh**st.spec_exponent if st.spec_exponent is not None else ndh**expo
    sp = jnp.where(ndl > 0, powed, 0.0) * spec
    return (
      tuple(amb[c] * base[c] for c in range(3)),
      tuple(atten * (dif[c] * base[c] * ndl + spe[c] * sp) for c in range(3)),
    )

  def add(c, a, ds):
    return tuple(c[i] + a[i] + ds[i] for i in range(3))

  # Headlight: directional light along the viewing direction of the camera.
  hl_L = tuple(jnp.broadcast_to(fr["cam_mat"][j, 2], ts.shape) for j in range(3))
  a, ds = light_term(hl_L, fr["hl_amb"], fr["hl_dif"], fr["hl_spe"], 1.0, spe_zero=st.headlight_specular_zero)
  col = add(col, a, ds)
  # Offset shadow-ray origins along the normal against self-intersection.
  eps = 1e-4 * jnp.maximum(fr["zfar"] / 50.0, 1e-3)
  p_off = tuple(p[j] + eps * n[j] for j in range(3))
  for l in range(fr["lpos"].shape[0]):
    ltype = st.light_types[l]  # static when the model is concrete, else None (decided in-graph)
    ldir = tuple(fr["ldir"][l, j] for j in range(3))
    if ltype == _LIGHT_DIRECTIONAL:
      L = tuple(-v for v in ldir)  # one direction for all pixels: transformed once per geom
      atten = fr["lact"][l]
      tmax = fr["zfar"]
    else:
      directional = fr["ltype"][l] == _LIGHT_DIRECTIONAL
      to_l = tuple(fr["lpos"][l, j] - p[j] for j in range(3))
      dist = jnp.sqrt(_dot(to_l, to_l))
      inv = 1.0 / jnp.maximum(dist, _EPS)
      L = tuple(jnp.where(directional, -ldir[j], to_l[j] * inv) for j in range(3))
      att = fr["latt"][l]
      atten = jnp.where(
        directional, 1.0, 1.0 / jnp.maximum(att[0] + att[1] * dist + att[2] * dist * dist, _EPS)
      )
      cosang = -_dot(L, ldir)
      in_cone = cosang >= jnp.cos(jnp.deg2rad(fr["lcut"][l]))
      spot = jnp.where(in_cone, jnp.maximum(cosang, 0.0) ** fr["lexp"][l], 0.0)
      atten = atten * jnp.where(fr["ltype"][l] == _LIGHT_SPOT, spot, 1.0) * fr["lact"][l]
      tmax = jnp.where(directional, fr["zfar"], dist)
    a, ds = light_term(L, fr["lamb"][l], fr["ldif"][l], fr["lspe"][l], atten)
    if shadows and st.casts_shadow[l]:
      valid = hit if rays_valid is None else hit & rays_valid
      blocked = isect(p_off, L, eps, tmax, any_hit=True, light=l, rays_valid=valid)
      lit = ~(blocked & (fr["lshadow"][l] > 0))
      ds = tuple(jnp.where(lit, v, 0.0) for v in ds)
    a = tuple(v * fr["lact"][l] for v in a)
    col = add(col, a, ds)
  out["rgb_f"] = col if planar else jnp.stack(col, -1)  # 3 x (P,) | (P, 3)
  return out


# Rays cast per lax.map step summed over a batch on an accelerator (see `block_size_for`): large
# enough that a step at a small batch is not a few kernel launches on a mostly idle GPU, small enough
# that a step's (rays x geoms) intermediates stay around a hundred MB.
RAYS_PER_STEP = 1 << 22
MIN_BLOCK_SIZE = 8192  # per image; also the block size on CPU, where larger blocks measured slower


def block_size_for(batch: int, n_pixels: int, rays_per_step: int | None = None) -> int:
  """Block size for `render` under a vmap over `batch` images of `n_pixels` each.

  The renderer walks an image's pixels in blocks with `lax.map`, so each step casts
  batch x block rays. With a fixed 8192-ray block a batch of 8 480x640 images takes 38 sequential
  steps of 65k rays each. This spreads `rays_per_step` over the batch instead (blocks of about
  `MIN_BLOCK_SIZE` or more, at most one per image, the pixels spread evenly over the blocks so that
  little padding is cast). rays_per_step=None: `RAYS_PER_STEP` on GPU/TPU; on CPU blocks of about
  `MIN_BLOCK_SIZE` per image (one 480x640 block ran at 0.77x the speed of 8192-ray blocks on the
  2-core CPU box, cache-bound). The images do not depend on the block size.
  """
  batch, n_pixels = max(int(batch), 1), int(n_pixels)
  if rays_per_step is None:
    rays_per_step = MIN_BLOCK_SIZE * batch if jax.default_backend() == "cpu" else RAYS_PER_STEP
  if n_pixels <= 0 or rays_per_step <= 0:
    raise ValueError(
      f"block_size_for: n_pixels and rays_per_step must be positive, got {n_pixels}, {rays_per_step}"
    )
  per_image = max(MIN_BLOCK_SIZE, rays_per_step // batch)
  if per_image >= n_pixels:
    return n_pixels
  nb = -(-n_pixels // per_image)  # blocks per image; spread the pixels evenly over them
  return -(-n_pixels // nb)


def _render_tiles(fr, st, height, width, want_rgb, shadows, block_size, tile, k, finish):
  """`_render_block` over the image in tiles with culled geom lists, each block's results turned into
  outputs by `finish` (`_finish`); the outputs per pixel (H*W, ...), row-major."""
  if tile <= 0 or k <= 0:
    raise ValueError(f"render: tile_size and tile_candidates must be positive, got {tile}, {k}")
  culled = _culled_segments(st, k)
  tp = tile * tile
  nty, ntx = -(-height // tile), -(-width // tile)
  n_tiles = nty * ntx
  tb = max(1, min(block_size // tp, n_tiles))  # tiles per lax.map step
  nb = -(-n_tiles // tb)
  tile_ids = jnp.arange(nb * tb, dtype=jnp.int32)
  masks = _screen_masks(fr, st, culled, height, width, tile, tile_ids)
  lists = [None if mk is None else _candidate_lists(mk) for mk in masks]  # per frame, all tiles
  # Tiles are cast in the order of their list lengths, so that a block's passes (as many as its
  # fullest tile needs) run in few blocks: the empty tiles' blocks run none, the busiest ones several.
  load = sum((c for _, c in (x for x in lists if x is not None)), jnp.zeros(tile_ids.shape, jnp.int32))
  perm = jnp.argsort(load, stable=True).astype(jnp.int32)  # processing slot -> tile
  tile_ids = tile_ids[perm]
  lists = [None if x is None else (x[0][perm], x[1][perm]) for x in lists]
  local = jnp.arange(tp, dtype=jnp.int32)

  def body(xs):
    ids, lst = xs  # (tb,), per segment (order (tb, n), count (tb,)) or None
    rows = ((ids // ntx) * tile)[:, None] + local[None, :] // tile  # (tb, tp)
    cols = ((ids % ntx) * tile)[:, None] + local[None, :] % tile
    inside = ((rows < height) & (cols < width)).reshape(-1)
    d = _pixel_dirs(fr, rows.reshape(-1), cols.reshape(-1), height, width)
    isect = functools.partial(_tiled_intersect, fr, st, culled, lst, tb, tp, k)
    return finish(_render_block(fr, st, d, want_rgb, shadows, isect, rays_valid=inside, planar=True))

  if nb == 1:
    res = body((tile_ids, lists))
  else:
    split = lambda x: None if x is None else x.reshape((nb, tb) + x.shape[1:])
    res = jax.lax.map(
      body, (tile_ids.reshape(nb, tb), [None if x is None else jax.tree.map(split, x) for x in lists])
    )

  inv = jnp.argsort(perm).astype(jnp.int32)  # tile -> processing slot

  def to_image(x):  # (nb, tb * tp, ...) in processing order -> (H * W, ...) row-major
    x = x.reshape((nb * tb, tile, tile) + x.shape[2 if nb > 1 else 1 :])[inv][:n_tiles]
    x = x.reshape((nty, ntx, tile, tile) + x.shape[3:]).swapaxes(1, 2)
    return x.reshape((nty * tile, ntx * tile) + x.shape[4:])[:height, :width].reshape(
      (height * width,) + x.shape[4:]
    )

  return jax.tree.map(to_image, res)


def render(
  mx: mjx.Model,
  data: mjx.Data,
  camera: str | int | jax.Array,
  height: int,
  width: int,
  *,
  rgb: bool = True,
  depth: bool = False,
  segmentation: bool = False,
  shadows: bool = True,
  block_size: int = 8192,
  geom_loop: str = "vectorized",
  culling: bool = True,
  tile_size: int = TILE_SIZE,
  tile_candidates: int = TILE_CANDIDATES,
  options: RenderOptions | None = None,
  dr_key: jax.Array | None = None,
  dr_config: DomainRandomization | None = None,
) -> jax.Array | dict[str, jax.Array]:
  """Renders camera `camera` of one MJX state.

  Args:
    mx: the mjx.Model. Its geom types, groups, body tree (numpy fields) are read in Python; sizes,
      colours, lights and camera fovy are used in-graph (so they may be traced / randomised).
    data: mjx.Data after kinematics (geom_xpos/xmat) and camlight (cam_xpos/xmat); `render_qpos`
      does both for a bare qpos.
    camera: camera name, id, or a traced int32 id (vmap over cameras).
    height, width: image size in pixels.
    rgb, depth, segmentation: which outputs to make.
    shadows: one hard-shadow ray per light with castshadow (costs one extra pass per light).
    block_size: rays per `lax.map` step; memory per step is about block_size x geoms floats.
    geom_loop: loop order of the full intersection (culling=False): 'vectorized' (geoms of a type as
      one (rays, n) array) or 'unrolled' (a Python loop over geoms on (rays,) arrays); the same image,
      different XLA programs (see docs/notes/render.md).
    culling: test the rays of each tile of tile_size x tile_size pixels only against the geoms whose
      projected bounding spheres touch it (shadow rays: the geoms that can lie between the tile's hit
      points and the light), in passes of tile_candidates geoms per primitive type; the same image as
      culling=False, the previous renderer (every ray against every geom), kept as the baseline.
      block_size then rounds down to whole tiles per lax.map step.
    options: RenderOptions (headlight, clipping planes, geom groups, background, light bodies);
      None: those registered for this model with `register_model(mj_model)`, else MuJoCo's
      defaults. `RenderOptions.from_model(mj_model)` reads them from a model.
    dr_key, dr_config: optional domain randomisation, applied only when both are given.

  Returns:
    With only rgb: uint8 (H, W, 3). Otherwise a dict with the requested keys among
    'rgb' uint8 (H, W, 3), 'depth' float32 (H, W) metres along the camera axis (zfar where nothing is
    hit, as MuJoCo's depth buffer), 'segmentation' int32 (H, W) geom id, -1 for background.
  """
  if not (rgb or depth or segmentation):
    raise ValueError("render: nothing requested; set at least one of rgb, depth, segmentation")
  height, width, block_size = int(height), int(width), int(block_size)
  if height <= 0 or width <= 0 or block_size <= 0:
    raise ValueError(
      f"render: height, width, block_size must be positive, got {height}, {width}, {block_size}"
    )
  opts = options if options is not None else options_for(mx)
  st = _static_info(mx, opts)
  cam = camera_id(mx, camera)
  fr = _frame(mx, data, st, cam, opts, dr_key, dr_config)
  if geom_loop not in GEOM_LOOPS:
    raise ValueError(f"render: geom_loop must be 'vectorized' or 'unrolled', got {geom_loop!r}")
  if culling:
    # Each tile block makes its requested outputs (uint8 rgb), so that lax.map stacks only those.
    finish = functools.partial(
      _finish, st=st, opts=opts, rgb=rgb, depth=depth, segmentation=segmentation, packed=True
    )
    res = _render_tiles(
      fr, st, height, width, rgb, shadows, block_size, int(tile_size), int(tile_candidates), finish
    )
    if rgb:
      res["rgb"] = _unpack(res["rgb"])
  else:
    n_pix = height * width
    bs = min(block_size, n_pix)
    nb = -(-n_pix // bs)

    def isect(o, d, tmin, tmax, any_hit=False, light=None, rays_valid=None):
      del light, rays_valid
      return _intersect(fr, st.segments, o, d, tmin, tmax, any_hit=any_hit, geom_loop=geom_loop)

    def body(idx):
      return _render_block(
        fr, st, _pixel_dirs(fr, idx // width, idx % width, height, width), rgb, shadows, isect
      )

    if nb == 1:
      res = body(jnp.arange(n_pix, dtype=jnp.int32))
    else:
      idx = jnp.arange(nb * bs, dtype=jnp.int32).reshape(nb, bs)
      res = jax.lax.map(body, idx)
      res = jax.tree.map(lambda x: x.reshape((nb * bs,) + x.shape[2:])[:n_pix], res)
    res = _finish(res, st, opts, rgb, depth, segmentation)
  out = {key: v.reshape((height, width) + v.shape[1:]) for key, v in res.items()}
  if rgb and not (depth or segmentation):
    return out["rgb"]
  return out


def _finish(res, st, opts, rgb, depth, segmentation, packed=False):
  """Per-pixel results of `_render_block` (P, ...) -> the requested outputs: 'rgb' uint8 (P, 3) (the
  background where nothing is hit), 'depth' float32 (P,), 'segmentation' int32 (P,) geom id or -1.

  packed (planar 'rgb_f' only): 'rgb' as one uint32 (P,) per pixel, r | g << 8 | b << 16 (`_unpack`
  restores (P, 3)). XLA:CPU fuses the whole shading into the op that makes the image and evaluates
  it once per output element: with one packed element per pixel the shading runs once per pixel,
  with (P, 3) uint8 once per channel, three times the work."""
  out = {}
  k = res["k"]
  if rgb:
    col = res["rgb_f"]
    if packed:
      hit = k >= 0
      ch = [
        jnp.round(jnp.clip(jnp.where(hit, col[c], opts.background[c]), 0.0, 1.0) * 255.0).astype(jnp.uint32)
        for c in range(3)
      ]
      out["rgb"] = ch[0] | (ch[1] << 8) | (ch[2] << 16)
    else:
      if isinstance(col, tuple):
        col = jnp.stack(col, -1)
      col = jnp.where((k >= 0)[:, None], col, jnp.asarray(opts.background))
      out["rgb"] = jnp.round(jnp.clip(col, 0.0, 1.0) * 255.0).astype(jnp.uint8)
  if depth:
    out["depth"] = res["depth"].astype(jnp.float32)
  if segmentation:
    seg = jnp.where(k >= 0, jnp.asarray(st.geom_ids)[jnp.maximum(k, 0)] if st.geom_ids.size else -1, -1)
    out["segmentation"] = seg.astype(jnp.int32)
  return out


def _unpack(rgb32):
  """uint32 (P,) r | g << 8 | b << 16 -> uint8 (P, 3)."""
  return jnp.stack([((rgb32 >> (8 * c)) & 255).astype(jnp.uint8) for c in range(3)], -1)


def kinematics_data(
  mx: mjx.Model, qpos: jax.Array, mocap_pos: jax.Array | None = None, mocap_quat: jax.Array | None = None
) -> mjx.Data:
  """mjx.Data with the poses of bodies, geoms and cameras of physics position `qpos` (nq,)."""
  qpos = jnp.asarray(qpos)
  if qpos.shape != (mx.nq,):
    raise ValueError(
      f"render_qpos: qpos has shape {qpos.shape}, the model needs ({mx.nq},); pass the "
      "stored physics qpos ('physics_qpos'), not the 14-dim joint observation"
    )
  d = mjx.make_data(mx).replace(qpos=qpos.astype(jnp.float32))
  if mocap_pos is not None:
    d = d.replace(mocap_pos=jnp.asarray(mocap_pos, jnp.float32))
  if mocap_quat is not None:
    d = d.replace(mocap_quat=jnp.asarray(mocap_quat, jnp.float32))
  d = mjx.kinematics(mx, d)
  return mjx.camlight(mx, d)


def render_qpos(
  mx: mjx.Model,
  qpos: jax.Array,
  camera: str | int | jax.Array,
  height: int,
  width: int,
  *,
  mocap_pos: jax.Array | None = None,
  mocap_quat: jax.Array | None = None,
  **kw,
):
  """Runs MJX kinematics (+ camlight) on physics position `qpos` (nq,) and renders; kw as `render`."""
  return render(mx, kinematics_data(mx, qpos, mocap_pos, mocap_quat), camera, height, width, **kw)


def render_qpos_cameras(
  mx: mjx.Model, qpos: jax.Array, cameras: Sequence[str | int], height: int, width: int, **kw
) -> jax.Array:
  """Several cameras of one physics state, kinematics run once: uint8 (N_cam, H, W, 3).

  Only rgb output (for the policy's multi-camera input); `kw` as `render` (rgb-only options).
  """
  if not cameras:
    raise ValueError("render_qpos_cameras: give at least one camera")
  d = kinematics_data(mx, qpos)
  return jnp.stack([render(mx, d, cam, height, width, **kw) for cam in cameras])


def project_points(
  mx: mjx.Model, data: mjx.Data, camera: str | int | jax.Array, height: int, width: int, points: jax.Array
) -> tuple[jax.Array, jax.Array]:
  """World points (N, 3) -> (pixel (N, 2) as continuous (row, col), depth (N,)) for this camera.

  Pixel (i, j) covers [i, i + 1) x [j, j + 1); the centre of pixel (i, j) projects to (i + 0.5, j + 0.5).
  """
  cam = camera_id(mx, camera)
  rel = (jnp.asarray(points) - data.cam_xpos[cam]) @ data.cam_xmat[cam]  # (N, 3) in camera frame
  z = -rel[:, 2]
  th = jnp.tan(jnp.deg2rad(mx.cam_fovy[cam]) / 2)
  tw = th * (width / height)
  x, y = rel[:, 0] / z, rel[:, 1] / z
  col = (x / tw + 1) / 2 * width
  row = (1 - y / th) / 2 * height
  return jnp.stack([row, col], -1), z
