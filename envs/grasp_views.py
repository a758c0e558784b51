"""Hand-eye depth views of the task scenes with grasp labels from the objects' true geometry.

A GG-CNN (`dpadapt_jax.ggcnn`) learns, per pixel of a depth image, whether a parallel-jaw
grasp centred there would hold, at what angle and how wide. Its labels here come from the
scene itself: the renderer says which geom every pixel sees (`render_depth_and_geom`), so a
pixel is a grasp pixel when it sees one of the object's grasp geoms at a point within
``radius`` (horizontally, in the object's frame) of the object's grasp centre, the point the
scripted experts grasp:

- block: the centre of the cube; the jaws close across the narrower horizontal side (either
  side of a square one: the side nearer the jaws' current direction);
- banana: the middle of its middle capsule; the jaws close across it (body y);
- teapot: the grip post (its axis); the jaws close across it (body y), as the pour expert's.

Angle and width are labelled on the grasp pixels only, 0 elsewhere, as GG-CNN's label images
are. The angle is the jaw direction's angle in the image plane (camera x right, y up),
labelled as cos 2 theta and sin 2 theta; the width is the object's width across the jaws,
in metres.

`sample_view` draws one labelled view: the task's own object distribution (with extra
jitter and any yaw), the block's box drawn at other sizes ("more shapes": boxes from 3 x 3 to
6 x 7 cm), a hand pose above the object (the approach the experts fly, with yaw, tilt and
height drawn) reached by the controller's inverse kinematics, and the jaws at a drawn opening.
Kinematics only: no physics step, so a view costs one IK solve and one render.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs import props
from envs.cameras import CameraSpec, camera_pose, depth_to_points, render_depth_and_geom
from envs.controller import solve_flange_ik
from envs.geometry import rot_z
from envs.tasks.experts import TEAPOT_POST_X

LABEL_RADIUS = 0.012  # m: grasp pixels lie this close to the grasp centre (horizontally)
BLOCK_HALF_RANGE = ((0.015, 0.03), (0.015, 0.035), (0.015, 0.035))  # m: drawn half extents


@dataclasses.dataclass(frozen=True)
class GraspFacts:
    """Where an object is grasped, in its body frame (static per task scene).

    Attributes:
      body: the object's body id; geoms: ids of the geoms a grasp pixel may see.
      centre: [2] grasp centre (x, y) in the body frame (m).
      box_geom: for the block, the box whose drawn size sets the jaw side and width; else -1.
      width: the width across the jaws (m) when ``box_geom`` is -1.
      sized: whether `sample_view` draws the object's size (the block).
    """

    body: int
    geoms: tuple[int, ...]
    centre: tuple[float, float]
    box_geom: int
    width: float
    sized: bool


def grasp_facts(env) -> GraspFacts:
    """The `GraspFacts` of ``env``'s object (pick_place / push: block or banana; pour: teapot)."""
    ids = env.ids
    names = [_geom_name(env.mj_models[0], int(g)) for g in ids.object_geoms]
    obj = getattr(env.config, "object", "teapot")
    if obj == "block":
        (box,) = [
            int(g) for g, n in zip(ids.object_geoms, names, strict=True) if n.endswith("_geom")
        ]
        return GraspFacts(int(ids.object_body), (box,), (0.0, 0.0), box, props.BLOCK_SIZE, True)
    if obj == "banana":
        geoms = tuple(int(g) for g in ids.object_geoms)
        return GraspFacts(
            int(ids.object_body), geoms, (0.0, 0.0), -1, 2 * props.BANANA_RADIUS, False
        )
    (post,) = [int(g) for g, n in zip(ids.object_geoms, names, strict=True) if n.endswith("_post")]
    return GraspFacts(int(ids.object_body), (post,), (TEAPOT_POST_X, 0.0), -1, 0.024, False)


def _geom_name(m, gid: int) -> str:
    import mujoco

    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, gid) or ""


def image_angle(camera_xmat: jax.Array, direction: jax.Array) -> jax.Array:
    """Angle (rad) of a world direction [3] in the image plane (camera x right, y up)."""
    local = camera_xmat.T @ direction
    return jnp.arctan2(local[1], local[0])


def view_labels(
    camera: CameraSpec,
    facts: GraspFacts,
    m: mjx.Model,
    d: mjx.Data,
    jaw_axis: jax.Array,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(depth [H, W], labels {quality, cos2, sin2, width} [H, W]) of the hand-eye view of ``d``.

    ``jaw_axis`` [3] is the world direction along which the jaws close now (for the square
    block's choice of side); ``d`` holds the kinematics.
    """
    depth, geom = render_depth_and_geom(camera, m, d)
    cam_pos, cam_xmat = camera_pose(camera, m, d)
    points, _ = depth_to_points(camera, depth, cam_pos, cam_xmat)
    body_pos, body_rot = d.xpos[facts.body], d.xmat[facts.body].reshape(3, 3)
    local = (points - body_pos) @ body_rot  # [N, 3] in the body frame
    near = jnp.linalg.norm(local[:, :2] - jnp.asarray(facts.centre), axis=-1) <= LABEL_RADIUS
    on_object = jnp.isin(geom.reshape(-1), jnp.asarray(facts.geoms))
    quality = (near & on_object).astype(jnp.float32)

    if facts.box_geom >= 0:
        half = m.geom_size[facts.box_geom]
        # Across the narrower side; a square block (within 3 mm) takes the side nearer the jaws.
        along_x = jnp.abs(body_rot[:, 0] @ jaw_axis) >= jnp.abs(body_rot[:, 1] @ jaw_axis)
        narrow_x = half[0] < half[1]
        square = jnp.abs(half[0] - half[1]) < 0.003
        use_x = jnp.where(square, along_x, narrow_x)
        axis = jnp.where(use_x, body_rot[:, 0], body_rot[:, 1])
        width = 2 * jnp.where(use_x, half[0], half[1])
    else:
        axis, width = body_rot[:, 1], jnp.float32(facts.width)
    theta = image_angle(cam_xmat, axis)
    shape = depth.shape
    q = quality.reshape(shape)
    labels = {
        "quality": q,
        "cos2": q * jnp.cos(2 * theta),
        "sin2": q * jnp.sin(2 * theta),
        "width": q * width,
    }
    return depth, labels


def sample_view(env, camera: CameraSpec, facts: GraspFacts, key: jax.Array, config: int = 0):
    """One labelled hand-eye view of ``env``'s scene with gripper ``config``.

    Returns (depth [H, W], labels, info {object_pos [3], grasp_centre [3], tcp [3], cam_pos
    [3], cam_xmat [3, 3]}). Jit with the env, camera and facts static; vmap over keys."""
    k_reset, k_xy, k_yaw, k_size, k_hand, k_open = jax.random.split(key, 6)
    state = env.reset(k_reset, config)
    m = env.model_at(state.config)
    d = state.data
    qa = env.ids.object_qpos
    pos = d.qpos[qa : qa + 3]
    sized = facts.sized
    if sized:  # the block drawn as a box of other sizes, resting on the table
        lo = jnp.array([r[0] for r in BLOCK_HALF_RANGE])
        hi = jnp.array([r[1] for r in BLOCK_HALF_RANGE])
        half = jax.random.uniform(k_size, (3,), minval=lo, maxval=hi)
        m = m.replace(geom_size=m.geom_size.at[facts.box_geom].set(half))
        pos = pos.at[2].set(half[2])
    pos = pos.at[:2].add(jax.random.uniform(k_xy, (2,), minval=-0.05, maxval=0.05))
    yaw_span = math.pi if sized or getattr(env.config, "object", "") == "banana" else 0.5
    yaw = jax.random.uniform(k_yaw, (), minval=-yaw_span, maxval=yaw_span)
    quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
    d = d.replace(qpos=d.qpos.at[qa : qa + 3].set(pos).at[qa + 3 : qa + 7].set(quat))

    # A hand pose on the experts' approach: above the grasp, drawn off it, turned and tilted.
    k_off, k_h, k_turn, k_tilt = jax.random.split(k_hand, 4)
    centre_w = pos + rot_z(yaw) @ jnp.array([*facts.centre, 0.0])
    g = state.gripper
    tcp = centre_w.at[:2].add(jax.random.uniform(k_off, (2,), minval=-0.06, maxval=0.06))
    tcp = tcp.at[2].set(centre_w[2] + jax.random.uniform(k_h, (), minval=0.04, maxval=0.30))
    turn = jax.random.uniform(k_turn, (), minval=-math.pi / 2, maxval=math.pi / 2)
    tilt = jax.random.uniform(k_tilt, (2,), minval=-0.15, maxval=0.15)
    rot = _tilt(tilt) @ rot_z(turn) @ state.start.flange_rot
    flange = tcp - rot[:, 2] * g.tcp_offset
    d = solve_flange_ik(m, d, env.idx, flange, rot)
    opening = jax.random.uniform(k_open, (), minval=0.0, maxval=1.0) * g.max_opening
    fq = env.ids.finger_qpos
    d = d.replace(qpos=d.qpos.at[fq].set(opening / 2))
    d = mjx.kinematics(m, d)
    jaw = d.site_xmat[env.ids.tcp_site].reshape(3, 3)[:, 1]
    depth, labels = view_labels(camera, facts, m, d, jaw)
    cam_pos, cam_xmat = camera_pose(camera, m, d)
    info = {
        "object_pos": pos,
        "grasp_centre": centre_w,
        "tcp": tcp,
        "cam_pos": cam_pos,
        "cam_xmat": cam_xmat,
    }
    return depth, labels, info


def _tilt(angles: jax.Array) -> jax.Array:
    """Rotation by small angles about world x then y."""
    cx, sx = jnp.cos(angles[0]), jnp.sin(angles[0])
    cy, sy = jnp.cos(angles[1]), jnp.sin(angles[1])
    rx = jnp.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = jnp.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return ry @ rx


def object_grasp_centre(env, facts: GraspFacts, d: mjx.Data) -> jax.Array:
    """[3] world grasp centre of the object in ``d`` (kinematics done)."""
    rot = d.xmat[facts.body].reshape(3, 3)
    return d.xpos[facts.body] + rot @ jnp.array([*facts.centre, 0.0])
