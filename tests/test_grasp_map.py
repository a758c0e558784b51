"""The grasp map G*prob: the paper's post-processing on analytic images, the projection of
points into the hand-eye image against its inverse, the grasp labels against C MuJoCo's ray
casts, and a GG-CNN that learns from labelled views (CPU, a 16 x 16 hand-eye camera)."""


import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from benchmarks import train_ggcnn as tg
from dpadapt_jax import ggcnn
from envs.cameras import HAND_CAMERA, camera_pose, depth_to_points, pixel_directions
from envs.grasp_views import LABEL_RADIUS, grasp_facts, sample_view

TINY_CAMERA = HAND_CAMERA.replace(width=16, height=16)
TINY_MAP = ggcnn.GraspMapConfig(
    camera=TINY_CAMERA, features=(8, 8, 4), radius_px=ggcnn.paper_radius(TINY_CAMERA)
)


def test_paper_radius_scales_30_pixels_of_300():
    assert ggcnn.paper_radius(HAND_CAMERA) == pytest.approx(6.4)
    assert ggcnn.GraspMapConfig().radius_px == pytest.approx(6.4)
    assert ggcnn.GraspMapConfig().threshold == 0.7


def test_grasp_map_threshold_centroid_disc():
    q = np.zeros((20, 30), np.float32)
    q[4:7, 10:14] = 0.9  # 12 pixels above the threshold: centroid (5, 11.5)
    q[15, 25] = 0.69  # below it: ignored
    disc, centroid, found = ggcnn.grasp_map(jnp.asarray(q), 0.7, 3.0)
    assert bool(found)
    np.testing.assert_allclose(np.asarray(centroid), [5.0, 11.5], atol=1e-6)
    rows, cols = np.mgrid[0:20, 0:30]
    want = ((rows - 5.0) ** 2 + (cols - 11.5) ** 2 <= 9.0).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(disc), want)
    empty, _, found = ggcnn.grasp_map(jnp.zeros((8, 8)), 0.7, 3.0)
    assert not bool(found) and not np.asarray(empty).any()


def test_config_round_trips_and_refuses_bad_fields():
    assert ggcnn.GraspMapConfig.from_dict(TINY_MAP.to_dict()) == TINY_MAP
    with pytest.raises(ValueError, match="threshold"):
        ggcnn.GraspMapConfig(threshold=1.5)
    with pytest.raises(ValueError, match="camera.width"):
        ggcnn.GraspMapConfig(camera=HAND_CAMERA.replace(width=20))
    with pytest.raises(ValueError, match="unknown fields"):
        ggcnn.GraspMapConfig.from_dict({"thresh": 0.7})


@pytest.fixture(scope="module")
def block_env():
    return envs.load("pick_place", robot="franka", gripper=["G0", "G1"])


@pytest.fixture(scope="module")
def views(block_env):
    facts = grasp_facts(block_env)
    fn = jax.jit(jax.vmap(lambda k, c: sample_view(block_env, TINY_CAMERA, facts, k, c)))
    keys = jax.random.split(jax.random.PRNGKey(0), 48)
    return jax.device_get(fn(keys, jnp.zeros((48,), jnp.int32)))


def test_projection_inverts_back_projection(block_env):
    env = block_env
    state = env.reset(jax.random.PRNGKey(1), 0)
    m, d = env.model_at(0), state.data
    depth = jnp.full((16, 16), 0.4) + 0.01 * jnp.arange(16)[None, :]
    pos, xmat = camera_pose(TINY_CAMERA, m, d)
    points, _ = depth_to_points(TINY_CAMERA, depth, pos, xmat)
    pix, ahead = ggcnn.project_points(TINY_CAMERA, points, pos, xmat)
    rows, cols = np.mgrid[0:16, 0:16]
    np.testing.assert_allclose(
        np.asarray(pix), np.stack([rows, cols], -1).reshape(-1, 2), atol=2e-3
    )
    assert np.asarray(ahead).all()
    behind, ok = ggcnn.project_points(TINY_CAMERA, 2 * pos[None] - points[:1], pos, xmat)
    assert not bool(ok[0])
    back = ggcnn.pixel_to_world(TINY_CAMERA, depth, jnp.array([3.0, 7.0]), pos, xmat)
    np.testing.assert_allclose(np.asarray(back), np.asarray(points[3 * 16 + 7]), atol=1e-6)


def test_drawn_views_are_labelled(views):
    """Views of boxes of drawn sizes: each grasp pixel's point (back-projected from the view's
    own depth) lies within LABEL_RADIUS of the grasp centre; the angle is a unit 2-theta
    vector; the width is the drawn box's side (6-7 cm at most); most views see a grasp."""
    depth, labels, info = views
    dirs = pixel_directions(TINY_CAMERA)
    grasp_views = 0
    for i in range(depth.shape[0]):
        q = labels["quality"][i]
        if not q.any():
            continue
        grasp_views += 1
        for r, c in zip(*np.nonzero(q), strict=True):
            vec = np.asarray(info["cam_xmat"][i], np.float64) @ dirs[r, c]
            point = info["cam_pos"][i] + vec * depth[i][r, c] / -dirs[r, c, 2]
            assert np.linalg.norm(point[:2] - info["grasp_centre"][i][:2]) <= LABEL_RADIUS + 1e-4
        on = q > 0
        np.testing.assert_allclose(
            labels["cos2"][i][on] ** 2 + labels["sin2"][i][on] ** 2, 1.0, atol=1e-5
        )
        assert np.all(
            (labels["width"][i][on] >= 0.03 - 1e-6) & (labels["width"][i][on] <= 0.07 + 1e-6)
        )
        assert not labels["width"][i][~on].any()
    assert grasp_views >= depth.shape[0] // 2


def test_labels_of_the_unchanged_block_match_c_mujoco(block_env):
    """At the task's own block (no drawn size) seen from 15 cm above, the labelled pixels are
    exactly those whose C MuJoCo ray hits the block within LABEL_RADIUS of its centre."""
    from envs.controller import solve_flange_ik
    from envs.grasp_views import view_labels

    env = block_env
    facts = grasp_facts(env)
    state = env.reset(jax.random.PRNGKey(4), 0)
    mx = env.model_at(0)
    rot = state.start.flange_rot
    flange = state.start.object_pos + jnp.array([0.0, 0.0, 0.15]) - rot[:, 2] * 0.1
    d = jax.jit(lambda d: solve_flange_ik(mx, d, env.idx, flange, rot))(state.data)
    jaw = d.site_xmat[env.ids.tcp_site].reshape(3, 3)[:, 1]
    camera = HAND_CAMERA
    depth, labels = jax.jit(lambda d: view_labels(camera, facts, mx, d, jaw))(d)
    m = env.mj_models[0]
    cd = mujoco.MjData(m)
    cd.qpos[:] = np.asarray(d.qpos)
    mujoco.mj_forward(m, cd)
    pos, xmat = camera_pose(camera, m, cd)
    dirs = pixel_directions(camera)
    radial = np.full((64, 64), np.inf)  # horizontal distance to the centre, on the block
    body_pos, body_rot = cd.xpos[facts.body], cd.xmat[facts.body].reshape(3, 3)
    groups = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    for r in range(64):
        for c in range(64):
            vec = xmat @ dirs[r, c]
            geomid = np.zeros(1, np.int32)
            dist = mujoco.mj_ray(m, cd, pos, vec, groups, 0, -1, geomid)
            if geomid[0] in facts.geoms and dist > 0:
                local = body_rot.T @ (pos + dist * vec - body_pos)
                radial[r, c] = np.linalg.norm(local[:2])
    got = np.asarray(labels["quality"]) > 0
    # float32 against float64: a pixel within 0.1 mm of the label's edge may go either way
    inside, outside = radial <= LABEL_RADIUS - 1e-4, radial > LABEL_RADIUS + 1e-4
    assert inside.sum() >= 3
    assert got[inside].all() and not got[outside].any()


def test_ggcnn_learns_and_saves(tmp_path, views, monkeypatch):
    depth, labels, _ = views
    args = type(
        "Args",
        (),
        {
            "seed": 0,
            "learning_rate": 3e-3,
            "positive_weight": 20.0,
            "batch_size": 16,
            "steps": 200,
            "log_every": 100,
        },
    )()
    params0 = ggcnn.init_ggcnn(TINY_MAP, jax.random.key(0))
    loss0 = ggcnn.ggcnn_loss(
        ggcnn.predict(TINY_MAP, params0, jnp.asarray(depth)),
        {k: jnp.asarray(v) for k, v in labels.items()},
        20.0,
    )
    params, record = tg.train_network(
        TINY_MAP, depth, labels, args, tmp_path / "log.jsonl", lambda s: None
    )
    out = ggcnn.predict(TINY_MAP, params, jnp.asarray(depth))
    loss1 = ggcnn.ggcnn_loss(out, {k: jnp.asarray(v) for k, v in labels.items()}, 20.0)
    assert float(loss1) < 0.5 * float(loss0)
    quality, on = np.asarray(out["quality"]), labels["quality"] > 0
    assert quality[on].mean() > 5 * quality[~on].mean()  # it finds the grasp pixels
    ggcnn.save(tmp_path / "net", TINY_MAP, params, {"training": record})
    config, loaded, card = ggcnn.load(tmp_path / "net")
    assert config == TINY_MAP and card["training"]["steps"] == 200
    for a, b in zip(
        jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # --measure: the same weights measured again in place; the training record and log stay.
    (tmp_path / "net" / "log.jsonl").write_text('{"step": 100}\n')
    argv = ["--measure", "net", "--out", "net", "--train-objects", "block", "--test-objects", ""]
    argv += ["--test-grippers", "", "--test-views", "2", "--episodes", "0"]
    monkeypatch.chdir(tmp_path)  # the relative paths above
    assert tg.main(argv) == 0
    config, again, card = ggcnn.load(tmp_path / "net")
    assert config == TINY_MAP and card["training"]["steps"] == 200
    assert list(card["measured"]["images"]) == ["block/G0"] and "training_device" in card
    assert card["measured_on"] == {"images": card["device"]}
    assert (tmp_path / "net" / "log.jsonl").read_text() == '{"step": 100}\n'
    # --parts grasps: the images are the card's, kept with the device that measured them.
    card["measured_on"] = {"images": "another device"}
    ggcnn.save(tmp_path / "net", config, again, card)
    kept = [*argv[:3], "again", *argv[4:], "--parts", "grasps"]
    assert tg.main(kept) == 0
    _, _, card2 = ggcnn.load(tmp_path / "again")
    assert card2["measured"]["images"] == card["measured"]["images"]
    assert card2["measured_on"] == {"images": "another device"}
    for a, b in zip(
        jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(again), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    weights = tmp_path / "net" / ggcnn.WEIGHTS_FILE
    blob = bytearray(weights.read_bytes())
    blob[-1] ^= 1
    weights.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="sha256"):
        ggcnn.load(tmp_path / "net")


def test_point_mask_marks_points_in_the_disc(block_env):
    env = block_env
    state = env.reset(jax.random.PRNGKey(2), 0)
    m, d = env.model_at(0), state.data
    pos, xmat = camera_pose(TINY_CAMERA, m, d)
    depth = jnp.full((16, 16), 0.5)
    points, _ = depth_to_points(TINY_CAMERA, depth, pos, xmat)
    mask = ggcnn.point_mask(TINY_MAP, points, pos, xmat, jnp.array([8.0, 4.0]), jnp.bool_(True))
    rows, cols = np.mgrid[0:16, 0:16]
    want = ((rows - 8.0) ** 2 + (cols - 4.0) ** 2 <= TINY_MAP.radius_px**2).reshape(-1)
    np.testing.assert_array_equal(np.asarray(mask) > 0, want)
    none = ggcnn.point_mask(TINY_MAP, points, pos, xmat, jnp.array([8.0, 4.0]), jnp.bool_(False))
    assert not np.asarray(none).any()


def test_train_ggcnn_refuses_bad_input(tmp_path, capsys):
    for argv, needle in (
        (["--out", tmp_path / "a", "--train-objects", "spoon"], "--train-objects"),
        (["--out", tmp_path / "b", "--test-grippers", "G0"], "--test-grippers"),
        (["--out", tmp_path / "c", "--steps", "0"], "--steps"),
        (["--out", tmp_path / "d", "--robot", "ur5"], "--robot"),
        (["--out", tmp_path / "e", "--measure", tmp_path / "none"], "--measure"),
        (["--out", tmp_path / "f", "--parts", "images,videos"], "--parts"),
        (["--out", tmp_path / "g", "--grasp-batch", "0"], "--grasp-batch"),
    ):
        with pytest.raises(SystemExit) as exit_:
            tg.main([str(a) for a in argv])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1
        assert not (tmp_path / argv[1].name).exists()


def test_the_grasp_test_looks_from_above_the_nominal_grasp(block_env):
    """`train_ggcnn.look_data`: the TCP stands LOOK_HEIGHT over the nominal grasp centre with
    the start's tool rotation, and the object's grasp region is in the hand-eye view there,
    for either gripper, while the episode's start (the reference TCP) shows it at most at the
    edge: a handful of pixels against the look pose's many (the shipped 64 x 64 camera)."""
    from envs.grasp_views import object_grasp_centre, view_labels

    env = block_env
    facts = grasp_facts(env)
    nominal = np.asarray(env.nominal_object_pos())

    def views(key, config):
        state = env.reset(key, config)
        m = env.model_at(state.config)
        offset = object_grasp_centre(env, facts, state.data) - state.start.object_pos
        d = tg.look_data(env, m, state, offset)
        out = []
        for data in (state.data, d):
            jaw = data.site_xmat[env.ids.tcp_site].reshape(3, 3)[:, 1]
            out.append(view_labels(HAND_CAMERA, facts, m, data, jaw)[1]["quality"].sum())
        tool = d.site_xmat[env.ids.tcp_site].reshape(3, 3)
        return d.site_xpos[env.ids.tcp_site], tool, state.start.flange_rot, offset, *out

    run = jax.jit(jax.vmap(views))
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    tcp, tool, start_rot, offset, at_start, at_look = jax.device_get(
        run(keys, jnp.array([0, 1, 0, 1], jnp.int32))
    )
    want = nominal + offset
    want[:, 2] += tg.LOOK_HEIGHT
    np.testing.assert_allclose(tcp, want, atol=2e-3)
    np.testing.assert_allclose(tool[:, :, 2], start_rot[:, :, 2], atol=1e-2)  # tool down
    # Measured: 1-2 grasp pixels at the start, 16 (G0) and 7-8 (G1, its fingers in the view)
    # at the look pose.
    assert (at_look >= 5).all() and at_look.sum() > 4 * at_start.sum(), (at_start, at_look)


def test_grasp_batch_defaults_to_64_on_cpu_and_all_on_gpu():
    assert tg.grasp_batch(None, "cpu") == 64 == tg.GRASP_BATCH["cpu"]
    assert tg.grasp_batch(None, "gpu") is None  # one call for every episode
    assert tg.grasp_batch(8, "cpu") == 8 and tg.grasp_batch(8, "gpu") == 8
