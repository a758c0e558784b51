"""`benchmarks.perf.throughput` on CPU: a tiny run of every part but the sweep, bad input, and the
C MuJoCo + numpy reference agreeing with `env.step`.

One in-process run (batch 2, 3 physics steps, one 8-step policy chunk) compiles the physics
programs, the policy loop and the policy functions once; the parity test then reuses the
physics program (`make_scripted_rollout` caches it by environment signature and horizon).
"""

import json

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import positive

import envs
from benchmarks.perf import cpu_reference as ref
from benchmarks.perf import throughput as tp
from envs.tasks.base import ACTION_SIZE
from envs.unroll import episode_keys, make_scripted_rollout

STEPS = 3
BATCH = 2
ARGS = [
    "--batch",
    str(BATCH),
    "--steps",
    str(STEPS),
    "--parts",
    "physics,loop,replay,sequential,threaded",
    "--sequential-episodes",
    "1",
    "--threaded-batch",
    str(BATCH),
    "--repeats",
    "1",
    "--loop-chunks",
    "1",
    "--no-exhaustive-solver",
    "--fallback-preset",
    "tiny",
]


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    out = tmp_path_factory.mktemp("perf") / "cpu.json"
    assert tp.main([*ARGS, "--out", str(out)]) == 0
    with open(out) as f:
        return json.load(f)


def test_record_has_every_measure(record):
    for key in ("device", "jax_version", "mujoco_version", "command", "policy"):
        assert record[key], key
    assert positive(record["host_cpus"])
    row = record["per_batch"][str(BATCH)]
    for key in (
        "physics_steps_per_s",
        "physics_env_steps_per_s",
        "physics_compile_s",
        "loop_env_steps_per_s",
        "loop_episodes_per_s",
        "loop_compile_s",
        "predict_dp_chunk_s",
        "predict_dp_ap_chunk_s",
    ):
        assert positive(row[key]), key
    assert row["physics_steps_per_s"] == pytest.approx(20 * row["physics_env_steps_per_s"])
    breakdown = row["breakdown"]
    for key in ("denoiser_s", "physics_s", "denoiser_fraction", "physics_fraction"):
        assert positive(breakdown[key]), key
    assert breakdown["projection_s"] >= 0
    fractions = [breakdown[k] for k in ("denoiser_fraction", "projection_fraction")]
    assert sum(fractions) + breakdown["physics_fraction"] == pytest.approx(1.0)
    for key in (
        "physics_8grippers_env_steps_per_s",
        "sequential_episodes_per_s",
        "threaded_peer_episodes_per_s",
        "threaded_threads",
    ):
        assert positive(record[key]), key
    # The replay part: the loop's actions and the expert through one physics program (the
    # every-iteration bound is skipped here: one compile less); the breakdown uses the replay.
    for key in (
        "replay_physics_env_steps_per_s",
        "expert6_physics_env_steps_per_s",
        "replay_over_expert6",
    ):
        assert positive(row[key]), key
    assert "replay_physics_all_iterations_steady_s" not in row  # --no-exhaustive-solver
    # It replays the physics part's STEPS of the loop's 8 through part 1's 8-gripper program.
    assert row["replay_steps"] == STEPS and "replay_outcome_agreement" not in row
    assert sum(row["expert6_outcomes"].values()) == BATCH == sum(row["replay_outcomes"].values())
    assert breakdown["physics_source"] == "replay"
    assert breakdown["physics_s"] == pytest.approx(row["replay_physics_steady_s"] * 8 / STEPS)
    assert record["physics_8grippers"]["batch"] == BATCH
    assert len(record["physics_8grippers"]["grippers"]) == 8
    assert record["loop"]["steps_per_episode"] == 8
    assert record["threaded"]["finite"] and record["threaded"]["batch"] == BATCH
    # The sweep was not asked for: null, not an error.
    assert record["case1_sweep_wall_s"] is None and record["case1_sweep_error"] is None
    assert "loop env-st/s" in tp.table(record)
    assert record["pad_contact"] == "box"
    assert record["servo"] == "cubic"


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--pad-contact", "edge"], "--pad-contact box"),
        (["--backend", "warp"], "--backend jax, this run uses warp"),
    ],
)
def test_merge_refuses_another_scene_or_backend(
    record, tmp_path, capsys, monkeypatch, flags, message
):
    from envs import physics

    monkeypatch.setattr(physics, "warp_available", lambda: True)  # the check, not the run
    out = tmp_path / "perf.json"
    out.write_text(json.dumps(record))
    before = out.read_bytes()
    with pytest.raises(SystemExit) as err:
        tp.main(["--parts", "physics", *flags, "--out", str(out), "--merge"])
    assert err.value.code == 2
    assert message in capsys.readouterr().err
    assert out.read_bytes() == before and sorted(tmp_path.iterdir()) == [out]


def test_merge_refuses_a_record_of_other_servos(record, tmp_path, capsys):
    """A record without the servo field ran the `hold` servos, the default of its time."""
    old = {k: v for k, v in record.items() if k != "servo"}
    out = tmp_path / "perf.json"
    out.write_text(json.dumps(old))
    before = out.read_bytes()
    with pytest.raises(SystemExit) as err:
        tp.main(["--parts", "physics", "--out", str(out), "--merge"])
    assert err.value.code == 2
    assert "the 'hold' joint servos, this run uses 'cubic'" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_the_case1_sweep_takes_the_backend():
    assert tp.case1_args("box", "warp")[-2:] == ["--backend", "warp"]
    assert "--backend" not in tp.case1_args("box")


def test_edge_pads_reach_the_scene_and_the_sweep():
    plan = tp.validate(tp._parser().parse_args(["--parts", "physics", "--pad-contact", "edge"]))
    names = set(_geom_names(tp.Bench(plan).env_g0.mj_models[0]))
    assert {"edge_left", "edge_right"} <= names
    assert tp.case1_args("edge")[-2:] == ["--pad-contact", "edge"]
    assert "--pad-contact" not in tp.case1_args("box")


def _geom_names(model) -> list[str]:
    return [model.geom(i).name for i in range(model.ngeom)]


@pytest.mark.parametrize(
    "bad",
    [
        ["--batch", "0"],
        ["--batch", "2,x"],
        ["--parts", "physics,bogus"],
        ["--parts", ""],
        ["--task", "juggle"],
        ["--steps", "0"],
        ["--threaded-batch", "0"],
        ["--policy", "no/such/policy"],
        ["--pad-contact", "sphere"],
        ["--backend", "mjx"],
        ["--replay-iterations", "0"],
        ["--replay-ls-iterations", "101"],
    ],
)
def test_bad_input_exits_2_and_writes_nothing(bad, tmp_path, capsys):
    out = tmp_path / "perf.json"
    with pytest.raises(SystemExit) as err:
        tp.main([*bad, "--out", str(out)])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_out_must_not_be_a_directory(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        tp.main(["--parts", "physics", "--out", str(tmp_path)])
    assert err.value.code == 2
    assert list(tmp_path.iterdir()) == []


def test_plot(record, tmp_path):
    from benchmarks.perf import plot_throughput

    path = tmp_path / "perf.json"
    path.write_text(json.dumps(record))
    assert plot_throughput.main([str(path)]) == 0
    assert (tmp_path / "perf.png").stat().st_size > 0


def test_exhaustive_solver_is_its_own_environment():
    env = envs.load("pick_place", gripper=["G0", "G1"])
    twin = tp.exhaustive_solver(env)
    assert float(twin.model_at(1).opt.tolerance) == 0.0
    assert float(env.model_at(1).opt.tolerance) > 0.0  # the original is untouched
    assert twin.signature != env.signature  # so no compiled program is shared
    assert twin.model_at(1).opt.iterations == env.model_at(1).opt.iterations
    np.testing.assert_array_equal(twin.model_at(1).body_mass, env.model_at(1).body_mass)
    fewer = tp.solver_variant(env, iterations=3)
    assert fewer.model_at(0).opt.iterations == 3 and env.model_at(0).opt.iterations == 5
    assert float(fewer.model_at(0).opt.tolerance) == float(env.model_at(0).opt.tolerance)
    shorter = tp.solver_variant(env, ls_iterations=4)
    assert shorter.model_at(0).opt.ls_iterations == 4 and env.model_at(0).opt.ls_iterations == 8
    assert shorter.model_at(0).opt.iterations == 5
    assert len({env.signature, twin.signature, fewer.signature, shorter.signature}) == 4
    with pytest.raises(ValueError, match="iterations and/or ls_iterations"):
        tp.solver_variant(env)


def test_device_slug():
    assert tp.device_slug("NVIDIA H100 80GB HBM3") == "nvidia-h100-80gb-hbm3"
    assert tp.device_slug("cpu") == "cpu"


def test_reference_matches_mjx(record):
    """From the same reset, the C MuJoCo + numpy controller/observation track `env.step`."""
    env = envs.load("pick_place", gripper="G0")
    run = make_scripted_rollout(env, STEPS)  # the program the record's run compiled
    rngs = episode_keys(0, 0, BATCH)
    actions = np.zeros((BATCH, STEPS, ACTION_SIZE), np.float32)
    actions[:, :, :3] = np.array([[0.01, -0.005, -0.01], [-0.005, 0.01, -0.02]])[:, None]
    actions[:, :, 3:6] = [0.02, -0.01, 0.03]
    actions[:, :, 6] = np.array([0.03, 0.07])[:, None]
    out = run(rngs, jnp.zeros(BATCH, jnp.int32), jnp.asarray(actions), jnp.ones(BATCH, bool))
    obs_mjx = np.asarray(out.trace["obs_before"])  # [B, T, Do]: before each action
    qpos_mjx = np.asarray(out.final.data.qpos)
    scene = ref.Scene(env, env.mj_models[0])
    for b in range(BATCH):
        pos, yaw = env.sample_object(rngs[b])
        d = mujoco.MjData(scene.model)
        obs = ref.replay(scene, d, pos, yaw, actions[b, :STEPS])
        np.testing.assert_allclose(obs[0], obs_mjx[b, 0], atol=1e-5)
        np.testing.assert_allclose(obs[1:], obs_mjx[b, 1:STEPS], atol=1e-3)
        np.testing.assert_allclose(d.qpos, qpos_mjx[b], atol=1e-3)


def test_physics_profile_variants_change_what_they_say(tmp_path, capsys):
    """Each variant of `benchmarks.perf.physics_profile` edits the scene as named (C MuJoCo
    compiles every one; the pair counts and options show the edit); bad input exits 2."""
    from benchmarks.perf import physics_profile as pp
    from envs.scene import scene_mjcf

    xml = scene_mjcf("franka", "G0", "pick_place")
    base = mujoco.MjModel.from_xml_string(xml)
    models = {v: mujoco.MjModel.from_xml_string(pp.variant_mjcf(xml, v)) for v in pp.VARIANTS}
    assert models["base"].npair == base.npair == 11
    assert models["pyramidal"].opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert base.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert (models["iter3"].opt.iterations, models["iter3"].opt.ls_iterations) == (3, 4)
    assert models["no_pad_surface"].npair == 11 - 4  # 2 pads x (table, platform)
    edge = models["edge_pad_surface"]
    assert edge.npair == 11
    names = {
        frozenset((edge.geom(int(a)).name, edge.geom(int(b)).name))
        for a, b in zip(edge.pair_geom1, edge.pair_geom2, strict=True)
    }
    assert {"edge_left", "table"} in names and {"pad_left", "table"} not in names
    assert {"pad_left", "block_geom"} in names  # the object still meets the pad boxes
    assert models["object_only"].npair == 2  # block on table and platform
    both = mujoco.MjModel.from_xml_string(pp.variant_mjcf(xml, "edge_pad_surface+iter3"))
    assert both.opt.iterations == 3 and both.npair == 11
    assert (both.pair_geom1 == edge.pair_geom1).all()
    with pytest.raises(ValueError, match="unknown variant 'fast'"):
        pp.variant_mjcf(xml, "fast")
    out = tmp_path / "p.json"
    for argv in (
        ["--variants", "fast"],
        ["--variants", "iter3+fast"],
        ["--variants", "iter3+iter3"],
        ["--batch", "0"],
        ["--steps", "0"],
    ):
        with pytest.raises(SystemExit) as exit_:
            pp.main([*argv, "--out", str(out)])
        assert exit_.value.code == 2
        assert capsys.readouterr().err.count("\n") == 1
    assert not out.exists()
