"""Depth cameras (`envs.cameras`): the JAX ray caster against C MuJoCo's `mj_ray` on every task
scene, the cylinder test on its own, back-projection onto the hit surfaces, the default
cameras' views, the spec checks, the MJCF cameras and batching over grippers' models.

The C comparisons run at 16 x 12 pixels; every jitted render goes through `RENDER` (one
compile per scene structure and camera).
"""

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import F32_ROUNDOFF
from mujoco import mjx

from envs import cameras
from envs.batching import batch_models, initial_data
from envs.cameras import HAND_CAMERA, SCENE_CAMERA, CameraSpec
from envs.grippers import GRIPPERS
from envs.robots import ARM_BODIES, get_robot
from envs.scene import make_model, scene_ids

RENDER = jax.jit(cameras.render_depth_and_geom, static_argnums=0)
SMALL = {c.name: c.replace(width=16, height=12) for c in cameras.DEFAULT_CAMERAS}
TASKS = ("pick_place", "push", "pour")
# G0 on both arms, and the other gripper of each arm that differs most from it: G5 (a
# Robotiq 2F-85 with an adapter, the heaviest the Franka carries) and G6 (Kuka only).
OTHER_GRIPPER = {"franka": "G5", "kuka": "G6"}
# An arm pose away from home (rad added to the home joints) with the fingers half closed.
ARM_OFFSET = np.array([0.25, 0.2, -0.2, 0.3, 0.3, -0.25, 0.4])
GROUP = np.asarray(cameras.GEOMGROUP, np.uint8)


def _data(m, pose="home"):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    if pose == "moved":
        ids = scene_ids(m)
        d.qpos[ids.arm_qpos] += ARM_OFFSET
        d.qpos[ids.finger_qpos] *= 0.5
    mujoco.mj_forward(m, d)
    return d


def _render(spec, m, d):
    depth, geom = RENDER(spec, mjx.put_model(m), mjx.put_data(m, d))
    return np.asarray(depth), np.asarray(geom)


def c_render(spec, m, d):
    """Depth [H, W], geom id [H, W] and ray distance [H*W] (-1: none) of `mj_ray`, pixel
    by pixel, with the rays of `pixel_directions` in the pose of `camera_pose`."""
    pos, xmat = cameras.camera_pose(spec, m, d)
    dirs = cameras.pixel_directions(spec).reshape(-1, 3)
    geomid = np.zeros(1, np.int32)
    dist = np.zeros(len(dirs))
    geom = np.full(len(dirs), -1)
    for k, cam_dir in enumerate(dirs):
        dist[k] = mujoco.mj_ray(m, d, pos, xmat @ cam_dir, GROUP, 1, -1, geomid)
        geom[k] = geomid[0]
    depth = dist * -dirs[:, 2]
    hit = (dist >= 0) & (depth >= spec.near) & (depth < spec.far)
    shape = (spec.height, spec.width)
    depth = np.where(hit, depth, spec.far).reshape(shape)
    return depth, np.where(hit, geom, -1).reshape(shape), np.where(hit, dist, -1.0)


def _ray_to_geom(m, d, g, pnt, vec) -> float:
    return mujoco.mju_rayGeom(
        d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], pnt, vec, m.geom_type[g]
    )


@pytest.mark.parametrize("robot", ["franka", "kuka"])
@pytest.mark.parametrize("task", TASKS)
def test_depth_matches_c_mujoco(robot, task):
    """Every pixel of both cameras, at G0 and one other gripper, at home and in a moved arm
    pose: depth within 1e-4 m of `mj_ray`'s and the same hit geom (another geom only where
    its hit is within 1e-6 m of C's)."""
    worst = 0.0
    for gripper in ("G0", OTHER_GRIPPER[robot]):
        m = make_model(robot, gripper, task)
        for pose in ("home", "moved"):
            d = _data(m, pose)
            for spec in SMALL.values():
                depth, geom = _render(spec, m, d)
                c_depth, c_geom, c_dist = c_render(spec, m, d)
                err = np.abs(depth - c_depth)
                worst = max(worst, float(err.max()))
                where = f"{robot} {gripper} {task} {pose} {spec.name}"
                assert err.max() <= 1e-4, f"{where}: depth off by {err.max():.3g} m"
                assert (geom >= 0).sum() > spec.width * spec.height // 4, where
                pos, xmat = cameras.camera_pose(spec, m, d)
                dirs = cameras.pixel_directions(spec).reshape(-1, 3)
                for k in np.flatnonzero(geom.reshape(-1) != c_geom.reshape(-1)):
                    ours = geom.reshape(-1)[k]
                    assert ours >= 0 and c_dist[k] >= 0, f"{where}: pixel {k} hit vs no hit"
                    x = _ray_to_geom(m, d, ours, pos, xmat @ dirs[k])
                    assert abs(x - c_dist[k]) <= 1e-6, f"{where}: pixel {k} hit another geom"
    print(f"\n{robot} {task}: max |depth - mj_ray depth| = {worst:.3g} m")


def test_ray_cylinder_matches_mj_ray():
    """The cylinder test against `mj_ray` on random rays at a lone tilted cylinder: rays
    from outside aimed near it, rays from inside, and rays along its axis."""
    xml = """<mujoco><worldbody>
      <geom type="cylinder" size="0.05 0.12" pos="0.1 -0.05 0.2" euler="0.4 -0.7 0.3"/>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(3)
    n = 3000
    centre, rot = d.geom_xpos[0], d.geom_xmat[0].reshape(3, 3)
    start = centre + rng.normal(size=(n, 3)) * 0.3
    start[:200] = centre + (rng.uniform(-1, 1, (200, 3)) * [0.03, 0.03, 0.1]) @ rot.T
    aim = centre + rng.normal(size=(n, 3)) * 0.07
    vec = aim - start
    vec[200:300] = -rot[:, 2]  # along the axis, from beyond the top cap
    start[200:300] = centre + (rng.uniform(-0.06, 0.06, (100, 3)) * [1, 1, 0] + [0, 0, 0.5]) @ rot.T
    vec /= np.linalg.norm(vec, axis=1, keepdims=True)
    geomid = np.zeros(1, np.int32)
    expected = np.array(
        [mujoco.mj_ray(m, d, s, v, None, 1, -1, geomid) for s, v in zip(start, vec, strict=True)]
    )
    local_pnt = (start - centre) @ rot
    local_vec = vec @ rot
    size = jnp.asarray(m.geom_size[0])
    got = jax.jit(jax.vmap(cameras.ray_cylinder, in_axes=(None, 0, 0)))(
        size, jnp.asarray(local_pnt), jnp.asarray(local_vec)
    )
    got = np.where(np.isinf(got), -1.0, np.asarray(got))
    assert (expected >= 0).sum() > n // 3  # plenty of hits, from inside too
    assert (expected[:200] >= 0).all() and (expected[200:300] >= 0).sum() > 30
    np.testing.assert_array_equal(got >= 0, expected >= 0)
    np.testing.assert_allclose(got, expected, atol=2e-6)


def _surface_distance(m, d, g, point) -> float:
    """Distance of a world point to the surface of geom ``g`` (exact for the types here)."""
    p = d.geom_xmat[g].reshape(3, 3).T @ (point - d.geom_xpos[g])
    size, kind = m.geom_size[g], m.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_PLANE:
        return abs(p[2])
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return abs(np.linalg.norm(p) - size[0])
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        axis = np.array([0.0, 0.0, np.clip(p[2], -size[1], size[1])])
        return abs(np.linalg.norm(p - axis) - size[0])
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        q = np.abs(p) - size
    elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        q = np.array([np.linalg.norm(p[:2]) - size[0], abs(p[2]) - size[1]])
    else:
        raise AssertionError(f"geom type {kind} is not in the scenes")
    return abs(np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0.0))


@pytest.mark.parametrize("robot", ["franka", "kuka"])
def test_back_projection_lies_on_the_hit_surfaces(robot):
    """Render (full size), back-project: every valid point lies on its hit geom's surface
    (within 1e-5 m; the table points at z = 0), and only the hits are valid."""
    m = make_model(robot, "G0", "pour")
    d = _data(m, "moved" if robot == "kuka" else "home")
    dx = mjx.put_data(m, d)
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    kinds = set()
    for spec in cameras.DEFAULT_CAMERAS:
        depth, geom = _render(spec, m, d)
        pos, xmat = cameras.camera_pose(spec, mjx.put_model(m), dx)
        points, valid = map(np.asarray, cameras.depth_to_points(spec, depth, pos, xmat))
        geom = geom.reshape(-1)
        np.testing.assert_array_equal(valid, geom >= 0)
        assert points.shape == (spec.width * spec.height, 3)
        for point, g in zip(points[valid], geom[valid], strict=True):
            assert _surface_distance(m, d, g, point.astype(float)) <= 1e-5, (spec.name, g)
            kinds.add(int(m.geom_type[g]))
        assert np.abs(points[valid & (geom == table), 2]).max() <= 1e-5
    assert {int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_BOX)} <= kinds
    assert int(mujoco.mjtGeom.mjGEOM_CAPSULE) in kinds


def _gripper_bodies(m):
    names = ("tool", "finger_left", "finger_right")
    return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in names]


@pytest.mark.parametrize("robot", ["franka", "kuka"])
def test_default_cameras_see_the_gripper_and_the_object(robot):
    """Home keyframe of each task, full-size renders: both cameras see fingers and the
    object; in the scene camera no arm or gripper geom covers any pixel of the object."""
    counts = {}
    for task in TASKS:
        m = make_model(robot, "G0", task)
        d = _data(m)
        ids = scene_ids(m)
        gripper = _gripper_bodies(m)
        moving = [b for b in range(m.nbody) if m.body_weldid[b] != 0 and b != ids.object_body]
        for spec in cameras.DEFAULT_CAMERAS:
            _, geom = _render(spec, m, d)
            body = np.where(geom >= 0, m.geom_bodyid[np.maximum(geom, 0)], -1)
            n_grip = int(np.isin(body, gripper).sum())
            n_fingers = int(np.isin(body, gripper[1:]).sum())
            n_object = int(np.isin(geom, ids.object_geoms).sum())
            counts[task, spec.name] = (n_grip, n_fingers, n_object)
            assert n_fingers >= 10 and n_object >= 10, (task, spec.name, counts[task, spec.name])
            if spec.mount == "world":  # the arm hides none of the object
                pos, xmat = cameras.camera_pose(spec, m, d)
                dirs = cameras.pixel_directions(spec).reshape(-1, 3) @ xmat.T
                for k, vec in enumerate(dirs):
                    sees = any(_ray_to_geom(m, d, g, pos, vec) >= 0 for g in ids.object_geoms)
                    if sees:
                        assert body.reshape(-1)[k] not in moving, (task, k)
    print(f"\n{robot} (gripper, fingers, object) pixels: {counts}")


@pytest.mark.parametrize("robot", ["franka", "kuka"])
def test_geoms_of_bodies_are_c_mujocos(robot):
    m = make_model(robot, "G5", "pick_place")
    for bodies in (ARM_BODIES, ("tool", "finger_left"), ("world",)):
        ids = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies}
        expected = [g for g in range(m.ngeom) if m.geom_bodyid[g] in ids]
        assert cameras.geoms_of_bodies(m, bodies).tolist() == expected
        assert cameras.geoms_of_bodies(mjx.put_model(m), bodies).tolist() == expected
    assert len(cameras.geoms_of_bodies(m, ARM_BODIES)) == 7  # one segment a link
    with pytest.raises(ValueError, match=r"bodies \['link9'\] are not in the model"):
        cameras.geoms_of_bodies(m, ("link1", "link9"))


def test_default_cameras_see_every_gripper_of_the_catalogue():
    """C ray casts, home keyframe of every task with every gripper each arm carries: the
    fingers and the object are in view of both default cameras."""
    for robot in ("franka", "kuka"):
        for gripper, spec in GRIPPERS.items():
            if spec.mass > get_robot(robot).max_tool_mass:
                continue
            for task in TASKS:
                m = make_model(robot, gripper, task)
                d = _data(m)
                fingers = _gripper_bodies(m)[1:]
                for cam, least in ((SCENE_CAMERA, 5), (HAND_CAMERA, 40)):
                    _, geom, _ = c_render(cam, m, d)
                    body = np.where(geom >= 0, m.geom_bodyid[np.maximum(geom, 0)], -1)
                    n_fingers = np.isin(body, fingers).sum()
                    n_object = np.isin(geom, scene_ids(m).object_geoms).sum()
                    where = (robot, gripper, task, cam.name, n_fingers, n_object)
                    assert n_fingers >= least and n_object >= 15, where


def test_default_cameras_see_the_workspace_and_a_misaimed_camera_is_refused():
    m = make_model("kuka", "G6", "push")
    d = _data(m)
    for spec in cameras.DEFAULT_CAMERAS:
        assert cameras.check_sees_workspace(spec, m, d) > 0.1
    sky = CameraSpec("sky", "world", pos=(0.5, 0.0, 1.0), lookat=(0.5, 0.0, 2.0), up=(1, 0, 0))
    away = CameraSpec("away", "world", pos=(1.2, 0.0, 0.3), lookat=(2.0, 0.0, 0.3))
    for spec in (sky, away):
        assert cameras.sees_workspace(spec, m, d, cameras.WORKSPACE_LO, cameras.WORKSPACE_HI) == 0
        with pytest.raises(ValueError) as err:
            cameras.check_sees_workspace(spec, m, d)
        message = str(err.value)
        assert "\n" not in message
        assert message.startswith(f"camera '{spec.name}' sees none of the workspace box [0.3, -0.3")
        assert message.endswith("point it at the workspace (pos/lookat)")
    # Up in the flange frame: a hand camera turned to look back along the arm sees nothing.
    back = HAND_CAMERA.replace(name="back", lookat=(0.0, 0.0, -0.3))
    with pytest.raises(ValueError, match="camera 'back' sees none"):
        cameras.check_sees_workspace(back, m, d)


BAD_FIELDS = [
    ("name", "", "name="),
    ("mount", "wrist", "mount='wrist' is unknown"),
    ("pos", (0.0, 1.0), "pos="),
    ("pos", (0.0, float("nan"), 1.0), r"pos\[1\]=nan is out of range"),
    ("lookat", ("a", 0.0, 0.0), r"lookat\[0\]='a' is out of range"),
    ("lookat", (1.0, -0.75, 0.6), "lookat=.* equals pos"),
    ("up", (0.0, 0.0, 0.0), "up=.* is parallel to the view direction"),
    ("up", (1.0, -1.5, 0.8), "up=.* is parallel to the view direction"),
    ("up", "up", "up='up' must be a sequence of 3 numbers"),
    ("fovy", 0.0, r"fovy=0.0 is out of range: allowed \(0.0, 180.0\)"),
    ("fovy", 180.0, r"fovy=180.0 is out of range"),
    ("width", 0, r"width=0 is out of range: allowed integers \[1, 512\]"),
    ("width", 16.0, "width=16.0 is out of range"),
    ("height", 513, r"height=513 is out of range: allowed integers \[1, 512\]"),
    ("near", 0.0, r"near=0.0 is out of range: allowed \(0.0, 100.0\)"),
    ("far", 0.05, r"far=0.05 is out of range: allowed \(0.1, 100.0\] \(far > near\)"),
]


@pytest.mark.parametrize("field,value,message", BAD_FIELDS)
def test_camera_spec_refuses_bad_fields(field, value, message):
    base = dict(name="c", mount="world", pos=(1.0, -0.75, 0.6), lookat=(0.5, 0.0, 0.2))
    base.update(near=0.1, far=3.0)
    with pytest.raises(ValueError, match=message) as err:
        CameraSpec(**{**base, field: value})
    assert "\n" not in str(err.value)


def test_pixel_directions_and_pose_follow_mujoco_conventions():
    spec = CameraSpec("c", "world", pos=(0.0, 0.0, 1.0), lookat=(0.0, 0.0, 0.0), up=(0, 1, 0))
    spec = spec.replace(width=4, height=2, fovy=90.0)
    dirs = cameras.pixel_directions(spec)
    assert dirs.shape == (2, 4, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    assert (dirs[0, :, 1] > 0).all() and (dirs[1, :, 1] < 0).all()  # row 0 at the top
    assert (np.diff(dirs[0, :, 0]) > 0).all() and (dirs[..., 2] < 0).all()
    # Pixel centres: the top-right pixel is at (0.75 * aspect, 0.5) on the z = -1 plane.
    np.testing.assert_allclose(dirs[0, 3] / -dirs[0, 3, 2], [1.5, 0.5, -1.0])
    m = make_model("franka", "G0", "push")
    _, xmat = cameras.camera_pose(spec, m, _data(m))
    np.testing.assert_allclose(xmat, np.diag([1.0, 1.0, 1.0]), atol=1e-12)  # looks down -z


@pytest.mark.parametrize("robot", ["franka", "kuka"])
def test_mjcf_cameras_equal_camera_pose(robot):
    """The scene's MJCF cameras "scene" and "hand" sit where `camera_pose` puts the specs
    (C data and MJX data), at home and in a moved pose; fovy and resolution carried."""
    m = make_model(robot, "G6" if robot == "kuka" else "G1", "pour")
    mx = mjx.put_model(m)
    for pose in ("home", "moved"):
        d = _data(m, pose)
        dx = mjx.put_data(m, d)
        for spec in cameras.DEFAULT_CAMERAS:
            cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, spec.name)
            pos, xmat = cameras.camera_pose(spec, m, d)
            np.testing.assert_allclose(pos, d.cam_xpos[cam], atol=1e-6)
            np.testing.assert_allclose(xmat, d.cam_xmat[cam].reshape(3, 3), atol=1e-6)
            pos, xmat = cameras.camera_pose(spec, mx, dx)
            np.testing.assert_allclose(np.asarray(pos), d.cam_xpos[cam], atol=1e-6)
            np.testing.assert_allclose(np.asarray(xmat), d.cam_xmat[cam].reshape(3, 3), atol=1e-6)
            assert m.cam_fovy[cam] == spec.fovy
            assert tuple(m.cam_resolution[cam]) == (spec.width, spec.height)
    assert m.camera(0).name == "front"  # the video camera keeps its id


def test_vmap_over_a_batch_of_grippers_equals_unbatched_renders():
    """`jax.vmap` over `batch_models` (G0, G1) and their data: each image equals the
    unbatched render of that gripper; the two differ only on gripper pixels, and there."""
    models = [make_model("franka", g, "pick_place") for g in ("G0", "G1")]
    batched, axes = batch_models(models)
    data = initial_data(models)
    for spec in cameras.DEFAULT_CAMERAS:
        one = functools.partial(cameras.render_depth_and_geom, spec)
        render = jax.jit(jax.vmap(one, in_axes=(axes, 0)))
        depth, geom = map(np.asarray, render(batched, data))
        assert depth.shape == (2, spec.height, spec.width)
        grip = []
        for i, m in enumerate(models):
            one_depth, one_geom = _render(spec, m, _data(m))
            # Two compiled programs (vmapped and single) may round differently: a depth goes
            # through the kinematics and the ray's chain, some 128 rounded operations each
            # off by <= u of a depth below `far` (as test_vision's clouds). Measured: 20 of
            # 7,056 depths off by up to 5.0e-6 m with the suite's CPU flags. The hit geom is
            # exact.
            tol = 128 * F32_ROUNDOFF * spec.far
            np.testing.assert_allclose(depth[i], one_depth, atol=tol)
            np.testing.assert_array_equal(geom[i], one_geom)
            body = np.where(one_geom >= 0, m.geom_bodyid[np.maximum(one_geom, 0)], -1)
            grip.append(np.isin(body, _gripper_bodies(m)))
        differ = np.abs(depth[0] - depth[1]) > 1e-6
        assert differ.sum() >= 10, spec.name
        assert (grip[0] | grip[1])[differ].all(), spec.name
        fingers_g1 = np.isin(geom[1], [models[1].geom(n).id for n in ("pad_left", "pad_right")])
        assert (differ & fingers_g1).any(), spec.name


def test_jit_and_vmap_over_a_batch_of_data():
    """A batch of 3 arm poses of one model under `jax.vmap`: each image equals its own
    render (the batch axis is the data's only)."""
    m = make_model("kuka", "G0", "push")
    mx = mjx.put_model(m)
    ds = [_data(m), _data(m, "moved")]
    d3 = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d3, 0)
    d3.qpos[scene_ids(m).arm_qpos] -= 0.5 * ARM_OFFSET
    mujoco.mj_forward(m, d3)
    ds.append(d3)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[mjx.put_data(m, d) for d in ds])
    spec = SMALL["hand"]
    depth = np.asarray(jax.jit(jax.vmap(lambda d: cameras.render_depth(spec, mx, d)))(stacked))
    for i, d in enumerate(ds):
        np.testing.assert_allclose(depth[i], _render(spec, m, d)[0], atol=1e-6)
    assert not np.allclose(depth[0], depth[1]) and not math.isnan(depth.sum())
    poses = jax.vmap(lambda d: cameras.camera_pose(spec, mx, d))(stacked)
    points, valid = jax.vmap(functools.partial(cameras.depth_to_points, spec))(depth, *poses)
    assert points.shape == (3, spec.width * spec.height, 3) and valid.shape == points.shape[:2]
    for i in range(3):
        one = cameras.depth_to_points(spec, depth[i], poses[0][i], poses[1][i])
        np.testing.assert_allclose(points[i], one[0], atol=1e-6)
        np.testing.assert_array_equal(valid[i], one[1])
