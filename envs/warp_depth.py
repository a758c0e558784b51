"""Depth images from MuJoCo Warp's renderer, a second path beside the JAX ray caster.

`envs.cameras.render_depth` casts one ray per pixel in JAX; MuJoCo Warp (through MJX,
``mjx.create_render_context`` / ``mjx.render``) casts them in one Warp kernel against a
bounding-volume hierarchy of the geoms. `WarpDepthCamera` wraps that renderer for one
`CameraSpec` so that its images follow the conventions of `envs.cameras` exactly: z-depth in
metres along the optical axis, ``far`` where nothing is hit with a depth in [near, far), row 0
the top row, geom groups 0-2 seen. Two uses: checking that the two renderers agree on the
scenes (``tests/test_warp_depth.py``) and timing them side by side
(`benchmarks/perf/warp_depth_bench.py`).

The camera is the scene's MJCF ``<camera>`` of the spec's name (`envs.cameras.camera_mjcf`);
its pose in each world is taken from the spec and the data's sites (`camera_pose`), as the
JAX renderer takes it, so the data need only kinematics (`mjx.kinematics`), not the camera
pass of `mjx.forward`. Like the physics backend (`envs.physics`) it needs the optional
``warp-lang`` package; this module imports without it and `WarpDepthCamera` raises
`envs.physics.require_warp`'s error.

A render context is Python-side state of fixed size: it holds buffers for exactly ``nworld``
worlds of one C model and must stay alive while programs that render with it run (it frees
its buffers when collected). Render inside a ``vmap`` over those worlds named
`envs.physics.EPISODE_AXIS` (`WarpDepthCamera.render`) or on batched data
(`WarpDepthCamera.render_batch`); `warp_states` makes batched MJX-Warp data from joint
positions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import physics
from envs.cameras import FLANGE_SITE, GEOMGROUP, CameraSpec, camera_pose
from envs.checks import check_range

SEEN_GROUPS = tuple(int(g) for g in np.flatnonzero(GEOMGROUP))  # (0, 1, 2)
_FOVY_TOL = 1e-6  # degrees

# What this module relies on in the MuJoCo Warp source shipped with mujoco-mjx 3.17 (paths
# under mujoco/mjx/; read, not copied):
# - third_party/mujoco_warp/_src/render.py, `_build_megakernel` (its `_render_megakernel`):
#   the depth buffer holds the nearest hit's ray distance times -z of the unit ray in the
#   camera frame, i.e. z-depth along the optical axis; 0.0 where no geom is hit; a hit whose
#   z-depth exceeds the context's ``zfar`` (the model's vis.map.zfar * stat.extent) counts as
#   none; nothing is cut at ``znear``. `_make_cast_ray` skips geoms of alpha 0 (as `mjx.ray`
#   does) and, with ``enable_backface_culling``, drops hits from inside a geom.
# - third_party/mujoco_warp/_src/render_util.py, `create_render_context` / `compute_ray`:
#   one unit ray per pixel centre from the model camera's fovy at ``cam_res`` (perspective,
#   no sensorsize), the same directions as `envs.cameras.pixel_directions`; pixel index
#   x + y * W with y = 0 the top row; the depth buffer is [nworld, sum of W * H over the
#   depth cameras], the i-th active camera's block at ``depth_adr[i]`` (i counts the
#   ``cam_active`` cameras, not MuJoCo camera ids); the scene BVH is built from `mj_forward`
#   at qpos0, tiled over nworld worlds (`bvh.build_scene_bvh`).
# - _src/render_util.py, `get_depth`: slices the camera's block, divides by ``depth_scale``,
#   clips to [0, 1] and reshapes to [..., H, W, 1].
# - warp/bvh.py, `refit_bvh` (third_party/mujoco_warp/_src/bvh.py, `refit_scene_bvh`):
#   recomputes the geoms' bounds from d.geom_xpos / d.geom_xmat; without it the BVH keeps
#   the poses of its last refit (qpos0 at first), so it runs before every render.
# - warp/render.py, `_render_jax_impl` / `_render_shim`: the output shapes and the kernel's
#   worlds are the context's nworld, so the batch must have exactly nworld worlds; the
#   camera pose is read from d.cam_xpos / d.cam_xmat, which MuJoCo Warp's camlight fills
#   only in forward (third_party/mujoco_warp/_src/forward.py, `fwd_position`).
# - warp/render.py and warp/bvh.py: `render` and `refit_bvh` are ``jax.custom_vmap``s that
#   run once on the whole batch under vmap; warp/render_context.py: `RenderContext.pytree`
#   is the handle passed into jit, and `RenderContext.__del__` frees the buffers.


def check_camera(mj_model: mujoco.MjModel, spec: CameraSpec) -> int:
    """Id of the model's camera named ``spec.name``, refusing (one-line ValueError) a camera
    that MuJoCo Warp would render otherwise than `envs.cameras` does: missing, not a
    perspective camera, with intrinsics (sensorsize), another fovy, or a model whose
    ``zfar`` lies before the spec's far; a "flange" spec needs the flange site."""
    cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, spec.name)
    if cid < 0:
        names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
        raise ValueError(f"the model has no camera {spec.name!r}: its cameras are {names}")
    where = f"camera {spec.name!r} of the model"
    if mj_model.cam_projection[cid] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
        raise ValueError(f"{where} is not a perspective camera: the spec is a pinhole camera")
    if np.any(mj_model.cam_sensorsize[cid] != 0):
        raise ValueError(f"{where} sets sensorsize/focal: the spec has only fovy")
    fovy = float(mj_model.cam_fovy[cid])
    if abs(fovy - spec.fovy) > _FOVY_TOL:
        raise ValueError(
            f"{where} has fovy={fovy:g}, the spec fovy={spec.fovy:g}: make the scene's camera "
            "with envs.cameras.camera_mjcf(spec)"
        )
    zfar = float(mj_model.vis.map.zfar * mj_model.stat.extent)
    if zfar < spec.far:
        raise ValueError(
            f"the model's zfar {zfar:g} m (visual map zfar x extent) is below the spec's "
            f"far={spec.far:g}: MuJoCo Warp drops hits beyond it"
        )
    if spec.mount == "flange":
        if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, FLANGE_SITE) < 0:
            raise ValueError(
                f"the model has no site {FLANGE_SITE!r} (a camera with mount 'flange' needs it)"
            )
    return int(cid)


def _warp_device() -> str:
    """The Warp device of JAX's default device (the FFI runs the kernels there)."""
    device = jax.devices()[0]
    return "cpu" if device.platform == "cpu" else f"cuda:{device.id}"


def _episode_axis_size() -> int | None:
    """Size of the `envs.physics.EPISODE_AXIS` vmap axis at trace time; None outside it."""
    try:
        return int(jax.lax.axis_size(physics.EPISODE_AXIS))
    except NameError:
        return None


class WarpDepthCamera:
    """MuJoCo Warp's depth renderer for one camera of one scene and ``nworld`` worlds.

    Args:
      mj_model: the scene's C model; it must carry the spec's camera (`check_camera`).
      spec: the camera; its width x height is the image size rendered.
      nworld: the worlds every render call covers (fixed by the context).

    The context renders depth only (no RGB, segmentation, textures or shadows), geoms of
    groups 0-2 (`SEEN_GROUPS`), and keeps hits from inside a geom (backface culling off),
    as `mj_ray` and the JAX renderer do. It is made on the Warp device of JAX's default
    device. Input is checked before Warp is needed (one-line ValueError); then a missing
    ``warp-lang`` raises `envs.physics.require_warp`'s RuntimeError.
    """

    def __init__(self, mj_model: mujoco.MjModel, spec: CameraSpec, nworld: int):
        check_range("nworld", nworld, 1, None, integer=True)
        self.cam_id = check_camera(mj_model, spec)
        physics.require_warp()
        self.spec = spec
        self.nworld = int(nworld)
        self.mj_model = mj_model
        # Keep the context itself: collecting it frees the buffers the programs render into.
        self.context = mjx.create_render_context(
            mj_model,
            self.nworld,
            devices=[_warp_device()],
            cam_res=[(spec.width, spec.height)],
            cam_active=[spec.name],
            render_rgb=False,
            render_depth=True,
            render_seg=False,
            use_textures=False,
            use_shadows=False,
            enabled_geom_groups=list(SEEN_GROUPS),
            enable_backface_culling=False,
        )
        self.handle = self.context.pytree()

    def _posed(self, d: mjx.Data) -> mjx.Data:
        """``d`` with this camera's pose set from the spec and the sites (`camera_pose`)."""
        pos, xmat = camera_pose(self.spec, self.mj_model, d)
        return d.replace(
            cam_xpos=d.cam_xpos.at[self.cam_id].set(pos.astype(d.cam_xpos.dtype)),
            cam_xmat=d.cam_xmat.at[self.cam_id].set(xmat.astype(d.cam_xmat.dtype)),
        )

    def render(self, m: mjx.Model, d: mjx.Data) -> tuple[jax.Array, mjx.Data]:
        """(z-depth [H, W] float32 in metres, ``d`` after the render) of one world.

        Call it inside a ``vmap`` of exactly ``nworld`` worlds named
        `envs.physics.EPISODE_AXIS` (the vmap then returns [nworld, H, W]); ``m`` is the
        MJX-Warp model of the C model (``mjx.put_model(mj_model, impl="warp")``, unbatched),
        ``d`` one world's MJX-Warp data after kinematics. The BVH is refitted to the data's
        geoms, then rendered; the data that comes back carries Warp's execution token, so
        later Warp calls on it run after this render. Depth is ``far`` where nothing is hit
        with a depth in [near, far), as `envs.cameras.render_depth` gives it.
        """
        size = _episode_axis_size()
        if size is None:
            raise ValueError(
                f"render runs inside a vmap named {physics.EPISODE_AXIS!r} over the "
                f"{self.nworld} worlds: use render_batch for batched data"
            )
        if size != self.nworld:
            raise ValueError(f"the vmap has {size} worlds, the render context {self.nworld}")
        d = self._posed(d)
        d = mjx.refit_bvh(m, d, self.handle)
        _, raw, d = mjx.render(m, d, self.handle)
        spec = self.spec
        # get_depth takes the index among the context's cameras: this one alone, 0. It clips
        # to [0, 1] after dividing by the scale: with the scale far, every depth >= far (and
        # 0, no hit) ends where the mask below puts it.
        depth = mjx.get_depth(self.handle, 0, raw, spec.far)[..., 0] * spec.far
        hit = (depth >= spec.near) & (depth < spec.far)
        return jnp.where(hit, depth, spec.far).astype(jnp.float32), d

    def render_batch(self, m: mjx.Model, d: mjx.Data) -> tuple[jax.Array, mjx.Data]:
        """(z-depth [nworld, H, W], ``d`` after the render) of batched MJX-Warp data: the
        per-world fields with a leading axis of ``nworld`` (what a ``vmap`` over worlds
        returns, e.g. `warp_states`). See `render`."""
        n = int(d.qpos.shape[0]) if d.qpos.ndim == 2 else None
        if n != self.nworld:
            shape = tuple(d.qpos.shape)
            raise ValueError(
                f"the data have qpos of shape {shape}, the render context {self.nworld} worlds"
            )
        return jax.vmap(self.render, in_axes=(None, 0), axis_name=physics.EPISODE_AXIS)(m, d)


def warp_states(
    mj_model: mujoco.MjModel,
    m: mjx.Model,
    template: mjx.Data,
    qpos,
    sizes: physics.WarpSizes | None = None,
) -> mjx.Data:
    """MJX-Warp data of ``len(qpos)`` worlds at joint positions ``qpos`` [nworld, nq], after
    `mjx.kinematics` (``m`` the MJX-Warp model of ``mj_model``).

    Each world starts from ``template`` (JAX-implementation data, e.g. ``mjx.put_data`` of
    the keyframe) with its own qpos, through `envs.physics.initial_data` inside a vmap named
    `envs.physics.EPISODE_AXIS` (the contact pool sized for the batch, `WarpSizes` by
    default; kinematics uses none of it). Jittable.
    """
    sizes = sizes or physics.WarpSizes()

    def one(q):
        d = physics.initial_data(mj_model, template.replace(qpos=q), sizes)
        return mjx.kinematics(m, d)

    return jax.vmap(one, axis_name=physics.EPISODE_AXIS)(jnp.asarray(qpos, jnp.float32))
