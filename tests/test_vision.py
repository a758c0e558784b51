"""Point-cloud policies end to end, on CPU at shrunk sizes: a dataset keeps its states, a
point-cloud policy trains from clouds rendered from them, its config survives the
checkpoint, it runs in the one rollout program beside a state policy (methods dp3 and dp3_ap
as traced switches), and bad input is refused before anything compiles.

The dataset is push on Franka + G0 with 3 episodes, collected as test_collect.py collects
it (the same program: this file shares its xdist group).
"""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import F32_ROUNDOFF
from mujoco import mjx

import envs
from benchmarks.collect import main as collect_main
from dpadapt_jax import checkpoint, ggcnn, pointcloud, rollout, vision
from dpadapt_jax import methods as me
from dpadapt_jax.config import PolicyConfig, policy_config, train_config
from dpadapt_jax.data import STATES_FILE, attach_states, load_dataset, save_dataset
from dpadapt_jax.train import read_log, render_dataset, train
from envs.cameras import HAND_CAMERA, SCENE_CAMERA

REPO = Path(__file__).resolve().parents[1]
# A 12 x 10 scene camera and 24 points: every part of the pipeline at a few pixels.
TINY_VISION = vision.VisionConfig(
    camera=SCENE_CAMERA.replace(width=12, height=10),
    cloud=pointcloud.PointCloudSpec(
        n_points=24, box_lo=vision.WORKSPACE_LO, box_hi=vision.WORKSPACE_HI
    ),
    point_channels=(16, 32),
    point_out_dim=16,
    state_mlp_dims=(16,),
)


def _run(argv, main):
    try:
        return main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


@pytest.fixture(scope="module")
def push_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("vision") / "push_g0"
    argv = ["--task", "push", "--robot", "franka", "--gripper", "G0", "--episodes", 3]
    assert _run([*argv, "--out", out, "--no-progress"], collect_main) == 0
    return out


@pytest.fixture(scope="module")
def trained(push_data, tmp_path_factory):
    data = load_dataset(push_data)
    config = policy_config("tiny", obs_dim=data.obs_dim, action_dim=7, vision=TINY_VISION)
    tcfg = train_config("tiny", total_steps=6, warmup_steps=2, log_every=3, checkpoint_every=6)
    tcfg = tcfg.replace(batch_size=8)
    run = tmp_path_factory.mktemp("vision_run")
    train(config, tcfg, push_data, run, progress=False)
    return config, run


def test_collect_keeps_the_states(push_data):
    data = load_dataset(push_data)
    env = envs.load("push", robot="franka", gripper="G0")
    assert data.has_states
    assert data.qpos.shape == (data.obs.shape[0], env.mj_models[0].nq)
    assert data.qvel.shape == (data.obs.shape[0], env.mj_models[0].nv)
    # Each state is the one its observation was made from. The observation's poses are
    # MuJoCo's kinematics at the last substep's start (mj_step computes them before it
    # integrates), so they trail the stored positions by one 5 ms substep: under 2 mm here,
    # where a state one control step off would be 10-30 mm off while the arm moves.
    m = env.mj_models[0]
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    flange = []
    for q in data.qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        flange.append(d.site_xpos[site].copy())
    gap = np.abs(np.asarray(flange) - data.obs[:, env.obs_layout.span("flange_pos")])
    assert gap.max() < 2e-3
    shifted = np.abs(np.asarray(flange)[1:] - data.obs[:-1, env.obs_layout.span("flange_pos")])
    assert shifted.max() > 5e-3


def test_states_are_checked(push_data, tmp_path):
    data = load_dataset(push_data)
    copy = tmp_path / "copy"
    save_dataset(copy, data.obs, data.action, data.episode_ends, data.meta)
    assert not load_dataset(copy).has_states  # saved without: a state-only dataset
    attach_states(copy, data.qpos, data.qvel)
    again = load_dataset(copy)
    np.testing.assert_array_equal(again.qpos, data.qpos)
    assert again.fingerprint == load_dataset(copy).fingerprint
    with pytest.raises(ValueError, match="data/qpos has dtype float32 and shape"):
        attach_states(copy, data.qpos[:-1], data.qvel[:-1])
    (copy / STATES_FILE).write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="does not match the states_sha256"):
        load_dataset(copy)
    with pytest.raises(ValueError, match="qpos and qvel go together"):
        save_dataset(copy, data.obs, data.action, data.episode_ends, data.meta, qpos=data.qpos)


def test_vision_config_round_trips_and_checks():
    config = PolicyConfig(obs_dim=22, action_dim=7, vision=TINY_VISION)
    assert PolicyConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert config.obs_cond_dim == 2 * (16 + 16)
    assert "vision" not in PolicyConfig(obs_dim=22, action_dim=7).to_dict()  # as before
    assert "mask_arm" not in TINY_VISION.to_dict()  # as before, when off
    masked = TINY_VISION.replace(mask_arm=True)
    assert vision.VisionConfig.from_dict(json.loads(json.dumps(masked.to_dict()))) == masked
    with pytest.raises(ValueError, match="mask_arm='yes' is out of range"):
        TINY_VISION.replace(mask_arm="yes")
    with pytest.raises(ValueError, match=r"cloud.n_points=121 is out of range.*12 x 10 pixels"):
        TINY_VISION.replace(cloud=TINY_VISION.cloud.__class__(n_points=121))
    with pytest.raises(ValueError, match="vision.state_size=30 is out of range"):
        PolicyConfig(obs_dim=22, action_dim=7, vision=TINY_VISION.replace(state_size=30))


def test_mask_arm_leaves_out_exactly_the_arms_pixels(push_data):
    """With ``mask_arm`` the cloud keeps every pixel in the crop box but those whose ray hits
    the arm's links; the gripper stays. Checked against the per-pixel hit geoms (the
    diagnosis's `scene_pixels`) with a cloud of as many points as pixels, over the
    dataset's steps, some of which see the links."""
    from benchmarks.tools.diagnose import PIXEL_KINDS, scene_pixels

    data = load_dataset(push_data)
    env = vision.dataset_scene(data.meta)
    every = TINY_VISION.replace(
        cloud=pointcloud.PointCloudSpec(
            n_points=120, box_lo=vision.WORKSPACE_LO, box_hi=vision.WORKSPACE_HI
        )
    )
    masked = every.replace(mask_arm=True)
    m, d = env.model_at(0), jax.tree_util.tree_map(lambda x: x[0], env.init_data)

    @jax.jit
    @jax.vmap
    def kept(q):
        dk = mjx.kinematics(m, d.replace(qpos=q))
        key = jax.random.PRNGKey(0)
        return tuple(vision.render_frame(v, m, dk, key)[1].sum() for v in (every, masked))

    plain, without_arm = (np.asarray(k) for k in kept(jnp.asarray(data.qpos)))
    seen = scene_pixels(env, masked, data.qpos)
    arm = np.array([s["arm"] for s in seen])
    in_box = np.array([sum(s[k] for k in PIXEL_KINDS) for s in seen])
    np.testing.assert_array_equal(plain, in_box)
    np.testing.assert_array_equal(without_arm, in_box - arm)
    np.testing.assert_array_equal([s["kept"] for s in seen], without_arm)
    assert arm.max() > 0 and max(s["gripper"] for s in seen) > 0


def test_point_cloud_policy_trains_and_restores(trained):
    config, run = trained
    log = read_log(run)
    assert [r["step"] for r in log] == [3, 6]
    assert all(np.isfinite(r["loss"]) for r in log)
    restored, params, _ = checkpoint.load_policy(run)
    assert restored == config and restored.vision == TINY_VISION
    assert set(params) == {"network", "encoder"}


def test_training_and_rollout_render_alike(push_data):
    """The rollout renders a decision's frames with `frames_from_qpos`, training with
    `dataset_clouds`: the same clouds from the same states."""
    data = load_dataset(push_data)
    config = PolicyConfig(obs_dim=22, action_dim=7, vision=TINY_VISION)
    clouds, ok = render_dataset(config, data)
    assert clouds.shape == (data.obs.shape[0], 24, 3) and ok.any(axis=1).all()
    env = vision.dataset_scene(data.meta)
    d = jax.tree_util.tree_map(lambda x: x[0], env.init_data)
    render = jax.jit(lambda q, k: vision.frames_from_qpos(TINY_VISION, env.model_at(0), d, q, k))
    frames, frames_ok = render(jnp.asarray(data.qpos[:2]), jax.random.PRNGKey(0))
    # Two programs (each a jitted batch) may round differently. A point is a ray distance
    # (<= far) times a direction, through the kinematics of up to a dozen bodies (some ten
    # rounded operations each) and the ray's own chain (camera pose, geom frame, hit,
    # back-projection): 128 operations, each off by <= u of the distance, bound it. A frame
    # of another step is millimetres away.
    tol = 128 * F32_ROUNDOFF * TINY_VISION.camera.far
    np.testing.assert_allclose(np.asarray(frames), clouds[:2], atol=tol)
    np.testing.assert_array_equal(np.asarray(frames_ok), ok[:2])
    # Inside the crop box, every point kept.
    lo, hi = np.asarray(vision.WORKSPACE_LO), np.asarray(vision.WORKSPACE_HI)
    kept = clouds[ok]
    assert np.all((kept >= lo - 1e-6) & (kept <= hi + 1e-6))


# The sweep's scene and program: push on G0 and G1, 8 steps (one chunk), batches of 4.
SWEEP_ARGS = ["--task", "push", "--robot", "franka", "--grippers", "G0,G1", "--max-steps", "8"]


def test_point_cloud_methods_in_one_program(trained, ours_trained):
    """dp3 and dp3_ap are switches of one point-cloud policy, ours and ours_wo_ap of the
    grasp-map policy: one program runs both policies and the oracle beside them; a row with
    projection projects in its last k_proj steps, one without never. (The program of the
    sweep below: the same scene, policies and records.)"""
    _, dp3_run = trained
    _, ours_run, _ = ours_trained
    dp3 = checkpoint.load_policy(dp3_run)
    ours = checkpoint.load_policy(ours_run)
    env = envs.load("push", robot="franka", gripper=["G0", "G1"], object="block", max_steps=8)
    policies = [(dp3[0], dp3[2]), (ours[0], ours[2])]
    program = rollout.make_rollout(env, policies, oracle=True, record=())
    methods = ["dp3_ap", "ours", "ours_wo_ap", "dp3"]
    switches = me.mixed_batch(methods, dp3[0].num_inference_steps)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    configs = jnp.asarray([0, 1, 1, 0], jnp.int32)
    sources = jnp.asarray([0, 1, 1, 2], jnp.int32)  # the last episode is the oracle's
    out = program((dp3[1], ours[1]), keys, configs, switches, sources)
    projections = np.asarray(out.stats.num_projections)
    np.testing.assert_array_equal(projections, [5, 5, 0, 0])
    assert np.all(np.asarray(out.length) >= 1)
    assert program.traces() == 1
    assert me.methods_of("dp3") == ("dp3", "dp3_ap")
    assert me.methods_of("ours") == ("ours_wo_ap", "ours")
    assert "dp3" not in me.DIFFUSION_METHODS and "ours" not in me.DIFFUSION_METHODS


def test_smoke_sweep_with_point_cloud_rows(trained, ours_trained, tmp_path):
    from benchmarks.report import read_rows
    from benchmarks.sweep import main

    _, run = trained
    _, ours_run, _ = ours_trained
    out = tmp_path / "vision.csv"
    methods = ("dp3", "dp3_ap", "ours", "oracle")
    argv = [*SWEEP_ARGS, "--methods", ",".join(methods), "--dp3-checkpoint", run]
    argv += ["--ours-checkpoint", ours_run]
    assert _run([*argv, "--episodes", 2, "--batch", 4, "--out", out, "--quiet"], main) == 0
    rows = read_rows(out)
    cells = {(r["gripper"], r["method"]) for r in rows}
    assert cells == {(g, m) for g in ("G0", "G1") for m in methods}
    for r in rows:
        assert r["episodes"] == "2"
        label = {"oracle": "expert", "ours": f"{Path(ours_run).as_posix()}@4"}.get(
            r["method"], f"{Path(run).as_posix()}@6"
        )
        assert r["checkpoint"] == label
        assert (r["qp_max_violation"] != "") == (r["method"] in ("dp3_ap", "ours"))


def test_train_cli_refuses_bad_vision_input(push_data, tmp_path):
    from benchmarks.train import main

    base = ["--task", "push", "--data", push_data, "--out", tmp_path / "run"]
    cases = {
        "unknown observation": (["--observation", "rgb"], "unknown --observation 'rgb'"),
        "unknown camera": (
            ["--observation", "pointcloud", "--camera", "top"],
            "unknown --camera 'top'; known: scene, hand",
        ),
        "more points than pixels": (
            ["--observation", "pointcloud", "--camera-size", "8x8", "--points", "65"],
            "--points=65 is out of range: allowed integers [1, 64]",
        ),
        "bad size": (["--observation", "pointcloud", "--camera-size", "big"], "must look like"),
    }
    for name, (extra, message) in cases.items():
        proc = subprocess.run(
            [sys.executable, "-m", "benchmarks.train", *map(str, base), *extra],
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        assert proc.returncode == 2, name
        assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, name
        assert not (tmp_path / "run").exists(), name
    del main


def test_camera_that_sees_nothing_is_refused(push_data):
    data = load_dataset(push_data)
    sky = SCENE_CAMERA.replace(
        name="sky", pos=(0.5, 0.0, 2.0), lookat=(0.5, 0.0, 3.0), up=(1, 0, 0)
    )
    with pytest.raises(ValueError, match="camera 'sky' sees none of the workspace"):
        vision.check_dataset_view(sky, data)
    assert vision.check_dataset_view(SCENE_CAMERA.replace(width=12, height=10), data) > 0


def _assert_sweep_refuses(cases, tmp_path):
    """Each (extra sweep arguments, message) exits 2 with that one-line message, writing nothing."""
    for extra, message in cases:
        argv = ["--task", "push", "--grippers", "G0", "--episodes", "1", *extra]
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "benchmarks.sweep",
                *map(str, argv),
                "--out",
                tmp_path / "x.csv",
            ],
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
        assert not list(tmp_path.iterdir())


def test_sweep_refuses_a_checkpoint_of_the_other_kind(trained, tmp_path):
    """dp3 rows need a point-cloud policy and dp rows a state one: one line, exit 2."""
    _, run = trained
    cases = [
        (["--methods", "dp", "--checkpoint", run], "is a point-cloud policy"),
        (
            ["--methods", "dp3", "--dp3-checkpoint", REPO / "results/policies/push/diffusion"],
            "is a state policy",
        ),
    ]
    _assert_sweep_refuses(cases, tmp_path)


def test_attach_states_reproduces_before_it_writes(push_data, tmp_path):
    """A dataset without states gets them only where rerunning its recorded collection
    reproduces its observations and actions exactly (the same program as the fixture's)."""
    from benchmarks.tools.attach_states import main

    data = load_dataset(push_data)
    bare = tmp_path / "bare"
    save_dataset(bare, data.obs, data.action, data.episode_ends, data.meta)
    assert _run(["--data", bare, "--no-progress"], main) == 0
    again = load_dataset(bare)
    np.testing.assert_array_equal(again.qpos, data.qpos)
    np.testing.assert_array_equal(again.qvel, data.qvel)

    tampered = tmp_path / "tampered"
    obs = data.obs.copy()
    obs[5, 0] += 1e-3
    save_dataset(tampered, obs, data.action, data.episode_ends, data.meta)
    before = sorted(p.name for p in tampered.iterdir())
    assert _run(["--data", tampered, "--no-progress"], main) == 1
    assert sorted(p.name for p in tampered.iterdir()) == before
    assert not load_dataset(tampered).has_states


# The grasp map G*prob at a few pixels: a 16 x 16 hand-eye camera and a 3-level GG-CNN of
# 4 filters (random weights: these tests are of the pipeline, test_grasp_map of the network).
TINY_MAP = ggcnn.GraspMapConfig(
    camera=HAND_CAMERA.replace(width=16, height=16),
    features=(4, 4, 4),
    radius_px=ggcnn.paper_radius(HAND_CAMERA.replace(width=16, height=16)),
)
TINY_OURS = TINY_VISION.replace(grasp_map=TINY_MAP)


@pytest.fixture(scope="module")
def ours_trained(push_data, tmp_path_factory):
    data = load_dataset(push_data)
    config = policy_config("tiny", obs_dim=data.obs_dim, action_dim=7, vision=TINY_OURS)
    tcfg = train_config("tiny", total_steps=4, warmup_steps=1, log_every=2, checkpoint_every=4)
    tcfg = tcfg.replace(batch_size=8)
    grasp = ggcnn.init_ggcnn(TINY_MAP, jax.random.key(7))
    run = tmp_path_factory.mktemp("ours_run")
    train(config, tcfg, push_data, run, progress=False, grasp=grasp)
    return config, run, grasp


def test_grasp_map_policy_trains_with_its_ggcnn_frozen(ours_trained, push_data, tmp_path):
    config, run, grasp = ours_trained
    restored, params, _ = checkpoint.load_policy(run)
    assert restored == config and restored.vision.grasp_map == TINY_MAP
    assert set(params) == {"network", "encoder", "grasp"}
    for a, b in zip(
        jax.tree_util.tree_leaves(params["grasp"]), jax.tree_util.tree_leaves(grasp), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # bit for bit
    # Its clouds carry the G*prob mask as a fourth channel, 0 or 1.
    data = load_dataset(push_data)
    clouds, ok = render_dataset(config, data, grasp=grasp)
    assert clouds.shape == (data.obs.shape[0], 24, 4)
    assert set(np.unique(clouds[..., 3])) <= {0.0, 1.0}
    # Resuming with other GG-CNN weights, or training one without them, is refused.
    other = jax.tree_util.tree_map(lambda x: x + 1.0, grasp)
    tcfg = train_config("tiny", total_steps=4, warmup_steps=1, log_every=2, checkpoint_every=4)
    with pytest.raises(ValueError, match="other GG-CNN weights"):
        train(config, tcfg.replace(batch_size=8), push_data, run, progress=False, grasp=other)
    with pytest.raises(ValueError, match="needs its GG-CNN"):
        train(config, train_config("tiny"), push_data, tmp_path / "x", progress=False)


def test_sweep_refuses_a_policy_without_the_grasp_map(trained, ours_trained, tmp_path):
    _, dp3_run = trained
    _, ours_run, _ = ours_trained
    cases = [
        (["--methods", "ours", "--ours-checkpoint", dp3_run], "without the grasp map"),
        (["--methods", "dp3", "--dp3-checkpoint", ours_run], "with the grasp map"),
    ]
    _assert_sweep_refuses(cases, tmp_path)
