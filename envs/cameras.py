"""Depth cameras of the task scenes, rendered in JAX by casting one ray per pixel.

A `CameraSpec` says where a pinhole camera sits (fixed in the world, or riding on the
``flange`` site of the arm), where it looks and how many pixels it has. `render_depth` turns
an `mjx.Data` into a z-depth image with `mjx.ray` (planes, spheres, capsules, boxes,
ellipsoids, meshes) plus an exact ray-cylinder test of our own for the cylinder geoms, which
`mjx.ray` skips. Geom groups 0-2 are seen (what MuJoCo shows by default); the collision-only
geoms of group 3 are not. Everything after the spec is pure JAX: jittable with the spec
static, and mappable with `jax.vmap` over a batch of data and of models (`batch_models`).
`mjx.ray` (MuJoCo 3.17) looks up ``mat_rgba`` by ``geom_matid`` and fails on a model without
materials (``nmat == 0``, as the scenes are); the renderer then hands it a copy of the model
with one unused material row, so the scene MJCF carries no material.

Conventions are MuJoCo's: the camera looks along its frame's -z, +y is up in the image and
+x to the right; image row 0 is the top row. Depth is the hit point's distance along the
optical axis (a linearised depth buffer), and ``far`` where nothing is hit with a depth in
[near, far). `depth_to_points` inverts the projection into world-frame points for
`dpadapt_jax.pointcloud`. `check_sees_workspace` refuses a camera that sees nothing of the
workspace, in C MuJoCo, before anything compiles.

`camera_mjcf` writes a spec as an MJCF ``<camera>`` element; the scenes carry the two
defaults (`SCENE_CAMERA`, `HAND_CAMERA`) so that the C viewer can show them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.checks import check_range

MOUNTS = ("world", "flange")
FLANGE_SITE = "flange"
GEOMGROUP = (1, 1, 1, 0, 0, 0)  # groups 0-2 are seen, as MuJoCo's viewer shows by default
MAX_PIXELS = 512  # per side
MAX_RANGE = 100.0  # m, upper bound of near and far
# The workspace box of the tasks (world frame, metres): where the objects, platform and cup
# lie (x forward of the robot, y across, z above the table).
WORKSPACE_LO = (0.3, -0.3, 0.0)
WORKSPACE_HI = (0.75, 0.3, 0.35)
_PARALLEL = 1e-6  # |sin| of the angle between up and the view direction below which they align


def _check_vector(name: str, value) -> tuple[float, float, float]:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or len(value) != 3:
        raise ValueError(f"{name}={value!r} must be a sequence of 3 numbers")
    for i, v in enumerate(value):
        check_range(f"{name}[{i}]", v, None, None)
    return tuple(float(v) for v in value)


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A pinhole depth camera; validated at construction (one-line ValueError naming the field).

    Attributes:
      name: identifier (also the MJCF camera's name).
      mount: "world" (fixed in the world frame) or "flange" (attached to the ``flange`` site,
        moving with the arm); `MOUNTS`.
      pos: camera position in the mount's frame (m).
      lookat: a point on the optical axis in the mount's frame (m); not ``pos``.
      up: a direction in the mount's frame that appears upward in the image; not parallel
        to ``lookat - pos``.
      fovy: vertical field of view (degrees), in (0, 180); the horizontal one follows from
        the aspect ratio (square pixels).
      width, height: image size in pixels, 1..512.
      near, far: depth range (m): a hit whose depth is outside [near, far) is no return.
    """

    name: str
    mount: str
    pos: tuple[float, float, float]
    lookat: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fovy: float = 45.0
    width: int = 84
    height: int = 84
    near: float = 0.01
    far: float = 3.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name={self.name!r} must be a non-empty string")
        if self.mount not in MOUNTS:
            raise ValueError(f"mount={self.mount!r} is unknown: allowed {', '.join(MOUNTS)}")
        for field in ("pos", "lookat", "up"):
            object.__setattr__(self, field, _check_vector(field, getattr(self, field)))
        check_range("fovy", self.fovy, 0.0, 180.0, low_open=True, high_open=True)
        check_range("width", self.width, 1, MAX_PIXELS, integer=True)
        check_range("height", self.height, 1, MAX_PIXELS, integer=True)
        check_range("near", self.near, 0.0, MAX_RANGE, low_open=True, high_open=True)
        check_range("far", self.far, self.near, MAX_RANGE, low_open=True, rule="far > near")
        view = np.subtract(self.lookat, self.pos)
        if np.linalg.norm(view) < 1e-9:
            raise ValueError(
                f"lookat={self.lookat!r} equals pos: the camera needs a direction to look in"
            )
        up = np.asarray(self.up)
        cross = np.linalg.norm(np.cross(view, up))
        if cross <= _PARALLEL * np.linalg.norm(view) * np.linalg.norm(up):
            raise ValueError(
                f"up={self.up!r} is parallel to the view direction lookat - pos = "
                f"{tuple(float(v) for v in view)!r}: allowed any direction across it"
            )

    @property
    def local_xmat(self) -> np.ndarray:
        """Camera axes [3, 3] (columns x, y, z) in the mount's frame: -z looks at ``lookat``."""
        forward = np.subtract(self.lookat, self.pos)
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right = right / np.linalg.norm(right)
        back = -forward
        return np.stack([right, np.cross(back, right), back], axis=1)

    def replace(self, **changes) -> CameraSpec:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)


# The fixed third-person camera. DP3's simulated benchmarks render one fixed depth camera at
# 84 x 84 pixels, so this one has that size. It stands in front of the table and off to the
# side where the objects start (y < 0), 0.6 m up, looking down at the middle of the
# workspace: the object is then nearer the camera than the arm, which stands behind it at
# home (x <= 0.35 m), so no arm or gripper geom covers any of its pixels. The 50 degree view
# holds the whole workspace box (`WORKSPACE_LO`, `WORKSPACE_HI`) and the gripper at home;
# among the placements tried, this one saw the most of the shortest fingers (G4) and of
# the object. near/far bracket everything of the scene (0.7-2.5 m away).
SCENE_CAMERA = CameraSpec(
    name="scene",
    mount="world",
    pos=(1.1, -0.75, 0.6),
    lookat=(0.5, 0.0, 0.2),
    up=(0.0, 0.0, 1.0),
    fovy=50.0,
    width=84,
    height=84,
    near=0.1,
    far=3.0,
)

# The hand-eye camera, in the flange site's frame (z = the tool direction, down at home).
# It sits 9 cm off the flange axis, 3 cm down it (beside the palm's top), and looks along
# the tool direction, tilted in toward the axis so that the fingers and the space between
# and beyond them are in view. The offset points at 157.5 degrees about the flange z axis:
# the gripper is mounted on the flange turned by -45 degrees (Franka) or 180 degrees (Kuka),
# so on both arms the camera sits within 22.5 degrees of the gripper's x axis, across the
# fingers' closing direction (y) and outside the palm, which would otherwise hide the
# fingers (at home it is on the +y side of the gripper, looking across toward the objects at
# y < 0). "up" in the image points away from the flange axis, so the fingers appear in the
# lower half. Among the placements tried this one saw the most fingers and object in the
# home pose of every task with every gripper each arm carries. The paper's hand-eye camera
# feeds a GG-CNN, whose own paper takes 300 x 300 depth crops; 64 x 64 is a scaled-down
# choice for a batched simulator. 75 degrees of view; near 1 cm (the fingers are 4-25 cm
# ahead), far 1.5 m (the table from the highest poses).
_HAND_ANGLE = 7 * math.pi / 8
_HAND_DIR = (math.cos(_HAND_ANGLE), math.sin(_HAND_ANGLE), 0.0)
HAND_CAMERA = CameraSpec(
    name="hand",
    mount="flange",
    pos=(0.09 * _HAND_DIR[0], 0.09 * _HAND_DIR[1], 0.03),
    lookat=(0.0, 0.0, 0.3),
    up=_HAND_DIR,
    fovy=75.0,
    width=64,
    height=64,
    near=0.01,
    far=1.5,
)

DEFAULT_CAMERAS = (SCENE_CAMERA, HAND_CAMERA)


# ---------------------------------------------------------------------------------------
# Pose and pixel rays


def _names(m, addresses) -> list[str]:
    """The names at ``addresses`` (e.g. ``m.name_siteadr``) of the static name table of a C
    model or an `mjx.Model`."""
    table = bytes(m.names)
    return [table[a : table.index(b"\0", a)].decode() for a in np.asarray(addresses).tolist()]


def _site_id(m, name: str) -> int:
    """Id of site ``name`` in a C model or an `mjx.Model` (from its static name table)."""
    if isinstance(m, mujoco.MjModel):
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
    else:
        sites = _names(m, m.name_siteadr)
        sid = sites.index(name) if name in sites else -1
    if sid < 0:
        raise ValueError(f"the model has no site {name!r} (a camera with mount 'flange' needs it)")
    return int(sid)


def camera_pose(spec: CameraSpec, m, d):
    """World position [3] and axes [3, 3] (columns x, y, z) of the camera.

    ``d`` is an `mjx.Data` after kinematics (then JAX arrays come back) or a C `MjData`
    after `mj_forward` (numpy). A "flange" camera follows ``d.site_xpos`` / ``d.site_xmat``
    of the flange site, whose id comes from the static fields of ``m``.
    """
    xp = np if isinstance(d, mujoco.MjData) else jnp
    local_pos = np.asarray(spec.pos)
    local_xmat = spec.local_xmat
    if spec.mount == "world":
        dtype = np.float64 if xp is np else d.site_xpos.dtype
        return xp.asarray(local_pos, dtype), xp.asarray(local_xmat, dtype)
    sid = _site_id(m, FLANGE_SITE)
    site_pos = d.site_xpos[sid]
    site_xmat = d.site_xmat[sid].reshape(3, 3)
    dtype = site_pos.dtype
    pos = site_pos + site_xmat @ xp.asarray(local_pos, dtype)
    return pos, site_xmat @ xp.asarray(local_xmat, dtype)


def pixel_directions(spec: CameraSpec) -> np.ndarray:
    """Unit ray directions [H, W, 3] in the camera frame through the pixel centres.

    Row 0 is the top of the image (+y), column 0 its left (-x); every ray has z < 0.
    """
    half_h = math.tan(math.radians(spec.fovy) / 2)
    half_w = half_h * spec.width / spec.height
    cols = ((np.arange(spec.width) + 0.5) / spec.width * 2 - 1) * half_w
    rows = (1 - (np.arange(spec.height) + 0.5) / spec.height * 2) * half_h
    x, y = np.meshgrid(cols, rows)  # [H, W] each
    dirs = np.stack([x, y, -np.ones_like(x)], axis=-1)
    return dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------
# Ray casting


def ray_cylinder(size, pnt, vec):
    """Distance along ``pnt + t * vec`` (t >= 0) to a finite capped cylinder, inf if none.

    All in the cylinder's frame: its axis is z, radius ``size[0]``, half-length ``size[1]``.
    The candidates are the two crossings of the infinite tube that lie between the caps and
    the two cap-plane crossings inside the disc; the nearest non-negative one wins (from a
    start inside, that is the exit). The quadratic is solved from the ray's point nearest
    the cylinder's centre, which keeps float32 rounding small for far-away starts.
    """
    radius, half = size[0], size[1]
    tiny = 1e-12
    shift = -jnp.dot(pnt, vec) / jnp.maximum(jnp.dot(vec, vec), tiny)
    near = pnt + shift * vec  # t = shift + s, with s measured from here
    a = vec[0] * vec[0] + vec[1] * vec[1]
    b = near[0] * vec[0] + near[1] * vec[1]
    c = near[0] * near[0] + near[1] * near[1] - radius * radius
    disc = b * b - a * c
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    tube = (a > tiny) & (disc >= 0)
    a_safe = jnp.where(tube, a, 1.0)
    candidates, valid = [], []
    for s in ((-b - root) / a_safe, (-b + root) / a_safe):
        candidates.append(shift + s)
        valid.append(tube & (jnp.abs(near[2] + s * vec[2]) <= half))
    across = jnp.abs(vec[2]) > tiny
    vz_safe = jnp.where(across, vec[2], 1.0)
    for side in (1.0, -1.0):
        s = (side * half - near[2]) / vz_safe
        x, y = near[0] + s * vec[0], near[1] + s * vec[1]
        candidates.append(shift + s)
        valid.append(across & (x * x + y * y <= radius * radius))
    t = jnp.stack(candidates)
    return jnp.min(jnp.where(jnp.stack(valid) & (t >= 0), t, jnp.inf))


def _seen_by_rays(m, types) -> np.ndarray:
    """Static ids of the geoms of ``types`` in the seen groups."""
    group_on = np.asarray(GEOMGROUP, bool)[np.clip(np.asarray(m.geom_group), 0, 5)]
    return np.nonzero(np.isin(np.asarray(m.geom_type), types) & group_on)[0]


def _visible(m, ids: np.ndarray) -> jax.Array:
    """Which of ``ids`` are not fully transparent (what `mjx.ray` and `mj_ray` also skip)."""
    matid = m.geom_matid[ids]
    alpha = m.geom_rgba[ids, 3]
    if m.mat_rgba.shape[0]:
        alpha = jnp.where(matid >= 0, m.mat_rgba[jnp.maximum(matid, 0), 3], alpha)
    return alpha != 0


def _with_material(m):
    """``m`` with one dummy material row if it has none: `mjx.ray` indexes ``mat_rgba`` by
    ``geom_matid`` (-1 for every geom here), which fails on an empty table."""
    if m.mat_rgba.shape[0]:
        return m
    return m.replace(mat_rgba=jnp.zeros((1, 4), m.geom_rgba.dtype))


def _cast_cylinders(m, d, pnt, vecs):
    """Nearest cylinder hit (distance [N], geom id [N]) of the rays ``pnt + t * vecs``."""
    ids = _seen_by_rays(m, [mujoco.mjtGeom.mjGEOM_CYLINDER])
    n = vecs.shape[0]
    if ids.size == 0:
        return jnp.full((n,), jnp.inf, vecs.dtype), jnp.full((n,), -1, jnp.int32)
    rot = d.geom_xmat[ids]  # [C, 3, 3]
    local_pnt = jnp.einsum("cji,cj->ci", rot, pnt - d.geom_xpos[ids])  # [C, 3]
    local_vec = jnp.einsum("cji,nj->nci", rot, vecs)  # [N, C, 3]
    per_geom = jax.vmap(ray_cylinder, in_axes=(0, 0, 0))
    dist = jax.vmap(lambda v: per_geom(m.geom_size[ids], local_pnt, v))(local_vec)  # [N, C]
    dist = jnp.where(_visible(m, ids)[None, :], dist, jnp.inf)
    best = jnp.argmin(dist, axis=1)
    return jnp.min(dist, axis=1), jnp.asarray(ids, jnp.int32)[best]


def render_depth_and_geom(spec: CameraSpec, m: mjx.Model, d: mjx.Data):
    """Depth image [H, W] (float, metres) and hit geom id [H, W] (int32, -1 for none).

    ``d`` must hold the kinematics of ``m`` (after `mjx.forward` / `mjx.kinematics`, or
    `mjx.put_data` of a C `mj_forward`). Pixels whose nearest hit has a depth outside
    [near, far) read ``far`` and -1. Jit with ``spec`` static; vmap over ``m`` and ``d``.
    """
    m = _with_material(m)
    pos, xmat = camera_pose(spec, m, d)
    cam_dirs = jnp.asarray(pixel_directions(spec).reshape(-1, 3), pos.dtype)  # [N, 3]
    world_dirs = cam_dirs @ xmat.T
    dist, geom = jax.vmap(lambda v: mjx.ray(m, d, pos, v, GEOMGROUP))(world_dirs)
    dist = jnp.where(geom >= 0, dist, jnp.inf)
    cyl_dist, cyl_geom = _cast_cylinders(m, d, pos, world_dirs)
    nearer = cyl_dist < dist
    dist = jnp.where(nearer, cyl_dist, dist)
    geom = jnp.where(nearer, cyl_geom, geom).astype(jnp.int32)
    depth = dist * -cam_dirs[:, 2]
    hit = jnp.isfinite(depth) & (depth >= spec.near) & (depth < spec.far)
    depth = jnp.where(hit, depth, spec.far)
    geom = jnp.where(hit, geom, -1)
    shape = (spec.height, spec.width)
    return depth.reshape(shape), geom.reshape(shape)


def geoms_of_bodies(m, bodies: Sequence[str]) -> np.ndarray:
    """Static ids of the geoms on the bodies named ``bodies`` (of an `mjx.Model` or a
    `mujoco.MjModel`; a name that is not a body is a ValueError). Compare them with the geom
    ids of `render_depth_and_geom` to tell which pixels see those bodies."""
    body_names = _names(m, m.name_bodyadr)
    missing = sorted(set(bodies) - set(body_names))
    if missing:
        raise ValueError(f"bodies {missing} are not in the model; it has {body_names}")
    wanted = np.isin(np.asarray(body_names), list(bodies))
    return np.nonzero(wanted[np.asarray(m.geom_bodyid)])[0].astype(np.int32)


def render_depth(spec: CameraSpec, m: mjx.Model, d: mjx.Data) -> jax.Array:
    """Z-depth image [H, W] (metres): ``far`` where nothing is hit. See
    `render_depth_and_geom`."""
    return render_depth_and_geom(spec, m, d)[0]


def depth_to_points(spec: CameraSpec, depth, cam_pos, cam_xmat):
    """World points [H*W, 3] and valid [H*W] (near <= depth < far) of a depth image.

    The inverse of the projection: pixel (row, col) at depth z lies at ``z / -dz`` along
    its `pixel_directions` ray ``(dx, dy, dz)``, carried into the world by the camera pose
    (`camera_pose`). Pure JAX; vmaps over a leading batch of all three arrays.
    """
    depth = jnp.asarray(depth).reshape(-1)
    cam_dirs = jnp.asarray(pixel_directions(spec).reshape(-1, 3), depth.dtype)
    local = cam_dirs * (depth / -cam_dirs[:, 2])[:, None]
    points = jnp.asarray(cam_pos) + local @ jnp.asarray(cam_xmat).T
    valid = (depth >= spec.near) & (depth < spec.far)
    return points, valid


# ---------------------------------------------------------------------------------------
# Checks in C MuJoCo (numpy)


def sees_workspace(spec: CameraSpec, m: mujoco.MjModel, d: mujoco.MjData, box_lo, box_hi):
    """Fraction of the pixels whose ray hits something inside the box [box_lo, box_hi].

    C MuJoCo (`mj_ray`, same geom groups as `render_depth`); ``d`` after `mj_forward`. A
    hit counts when its depth is in [near, far) and its point lies in the box (bounds
    included, to 1e-6 m).
    """
    lo = np.asarray(box_lo, float) - 1e-6
    hi = np.asarray(box_hi, float) + 1e-6
    pos, xmat = camera_pose(spec, m, d)
    cam_dirs = pixel_directions(spec).reshape(-1, 3)
    group = np.asarray(GEOMGROUP, np.uint8)
    geomid = np.zeros(1, np.int32)
    seen = 0
    for cam_dir in cam_dirs:
        vec = xmat @ cam_dir
        dist = mujoco.mj_ray(m, d, pos, vec, group, 1, -1, geomid)
        depth = dist * -cam_dir[2]
        if dist < 0 or not spec.near <= depth < spec.far:
            continue
        point = pos + dist * vec
        seen += bool(np.all((point >= lo) & (point <= hi)))
    return seen / len(cam_dirs)


def check_sees_workspace(
    spec: CameraSpec,
    m: mujoco.MjModel,
    d: mujoco.MjData,
    box_lo=WORKSPACE_LO,
    box_hi=WORKSPACE_HI,
) -> float:
    """`sees_workspace`, refusing (one-line ValueError) a camera that sees none of the box."""
    fraction = sees_workspace(spec, m, d, box_lo, box_hi)
    if fraction == 0:
        box = f"[{_fmt_list(box_lo)}] - [{_fmt_list(box_hi)}]"
        raise ValueError(
            f"camera {spec.name!r} sees none of the workspace box {box}: point it at the "
            "workspace (pos/lookat)"
        )
    return fraction


def _fmt_list(v) -> str:
    return ", ".join(f"{float(x):g}" for x in v)


# ---------------------------------------------------------------------------------------
# MJCF


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_mjcf(spec: CameraSpec, parent_yaw: float = 0.0) -> str:
    """The spec as an MJCF ``<camera>`` element (fixed mode, with its fovy and resolution).

    It goes in the worldbody ("world") or in a body whose frame is the flange frame turned
    by ``parent_yaw`` (rad) about its z axis ("flange"; the scenes use the tool body, turned
    by the robot's mount yaw). Near and far have no per-camera MJCF attribute.
    """
    to_parent = _rot_z(parent_yaw).T
    pos = to_parent @ np.asarray(spec.pos)
    axes = to_parent @ spec.local_xmat
    xyaxes = np.concatenate([axes[:, 0], axes[:, 1]])

    def fmt(v):
        return " ".join(f"{x:.12g}" for x in v)

    return (
        f'<camera name="{spec.name}" pos="{fmt(pos)}" xyaxes="{fmt(xyaxes)}" '
        f'fovy="{spec.fovy:.12g}" resolution="{spec.width} {spec.height}"/>'
    )
