"""The physics backends (`envs.physics`): MJX-Warp against MJX's JAX implementation and C
MuJoCo on the pick-and-place scene, and the switch's bad input.

The Warp tests need ``warp-lang`` (the ``warp`` extra) and are skipped without it; CI does not
install it. On a CPU, Warp compiles its kernels on first use (about a minute, cached under
``~/.cache/warp``)."""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from benchmarks.perf import cpu_reference as ref
from envs import physics
from envs.tasks import OUTCOMES
from envs.tasks.base import ACTION_SIZE, OBS_FLANGE_POS, OBS_OBJECT_POS
from envs.unroll import episode_keys, make_scripted_rollout

needs_warp = pytest.mark.skipif(not physics.warp_available(), reason="warp-lang is not installed")
GRIPPERS = ["G0", "G1"]  # one batched model, a gripper per episode


def test_an_unknown_backend_is_named():
    with pytest.raises(ValueError, match=r"backend='mjx' is unknown: allowed jax, warp"):
        envs.load("pick_place", backend="mjx")


def test_warp_without_warp_lang_says_how_to_install(monkeypatch):
    monkeypatch.setattr(physics, "warp_available", lambda: False)
    with pytest.raises(RuntimeError, match=r'pip install -e "\.\[warp\]"'):
        envs.load("pick_place", backend="warp")


@pytest.mark.parametrize("field", ["contacts", "rows"])
def test_warp_sizes_are_checked(field):
    with pytest.raises(ValueError, match=rf"{field}=0: allowed integers >= 1"):
        physics.WarpSizes(**{field: 0})


def _expert(env, n: int = 2):
    run = make_scripted_rollout(env)
    rngs = episode_keys(0, 0, n)
    configs = jnp.arange(n, dtype=jnp.int32) % len(env.grippers)
    out = run(rngs, configs, jnp.zeros((n, env.max_steps, ACTION_SIZE)), jnp.zeros(n, bool))
    return out, rngs


@pytest.fixture(scope="module")
def both():
    """The pick-and-place expert on Franka G0 and G1 (one program each backend)."""
    return {
        b: _expert(envs.load("pick_place", gripper=GRIPPERS, backend=b)) for b in ("jax", "warp")
    }


@needs_warp
def test_warp_expert_episodes_end_as_the_jax_ones(both):
    """Same resets, same expert: both grasp, lift, place and succeed, and the block rises
    and is squeezed alike (contact details differ at the mm level between the solvers)."""
    (jax_out, _), (warp_out, _) = both["jax"], both["warp"]
    assert [OUTCOMES[int(o)] for o in warp_out.outcome] == ["success", "success"]
    np.testing.assert_array_equal(warp_out.outcome, jax_out.outcome)
    np.testing.assert_allclose(warp_out.length, jax_out.length, atol=2)
    mj, mw = jax_out.final.metrics, warp_out.final.metrics
    np.testing.assert_allclose(mw.max_rise, mj.max_rise, atol=5e-3)
    assert np.all(np.asarray(mw.lifted))
    obs_j = np.asarray(jax_out.trace["obs_before"])
    obs_w = np.asarray(warp_out.trace["obs_before"])
    # Before the jaws touch the block (the first 24 steps) the two agree to the JAX
    # implementation's own distance from C MuJoCo there: up to 2.4e-3 in one component of
    # the flange's rotation at steps 4-10, where Warp stays within 1e-4 of C MuJoCo (below).
    np.testing.assert_allclose(obs_w[:, :24], obs_j[:, :24], atol=3e-3)
    # Over the whole episode the flange and the block stay within a centimetre, their
    # rotations (rot6 components) within 0.05 (the held block turns by up to 1 degree more
    # or less in the jaws).
    for part in (OBS_FLANGE_POS, OBS_OBJECT_POS):
        np.testing.assert_allclose(obs_w[..., part], obs_j[..., part], atol=1e-2)
    np.testing.assert_allclose(obs_w, obs_j, atol=5e-2)


@needs_warp
def test_warp_matches_c_mujoco_on_the_approach(both):
    """The Warp expert's first 24 actions replayed by C MuJoCo (float64) with the numpy
    controller from the same resets: the observations stay within 1e-4 of Warp's (float32),
    closer than MJX's JAX implementation comes (1e-3 at steps 4-10, measured here)."""
    out, rngs = both["warp"]
    env = envs.load("pick_place", gripper=GRIPPERS)
    obs_warp = np.asarray(out.trace["obs_before"])
    actions = np.asarray(out.trace["action"])
    for b in range(2):
        scene = ref.Scene(env, env.mj_models[b], b)
        pos, yaw = env.sample_object(rngs[b])
        obs = ref.replay(scene, mujoco.MjData(scene.model), pos, yaw, actions[b, :24])
        np.testing.assert_allclose(obs[0], obs_warp[b, 0], atol=1e-5)
        np.testing.assert_allclose(obs[1:], obs_warp[b, 1:24], atol=1e-4)


@needs_warp
def test_a_full_contact_pool_ends_the_episode_as_a_simulation_error():
    """Two contact rows a world cannot hold the block resting on the table (four contacts):
    the first step overflows, and the episode ends as ``sim_error`` instead of running on
    with contacts dropped."""
    env = envs.load("pick_place", gripper=["G0"], backend="warp", max_steps=3)
    env = type(env)(
        env.robot,
        env.grippers,
        env.config,
        backend="warp",
        warp_sizes=physics.WarpSizes(contacts=2),
    )
    out, _ = _expert(env)
    assert [OUTCOMES[int(o)] for o in out.outcome] == ["sim_error", "sim_error"]
    assert np.all(np.asarray(out.length) == 1)


@pytest.mark.parametrize(
    "entry, argv",
    [
        ("sweep", ["--config", "smoke", "--methods", "oracle"]),
        (
            "collect",
            ["--task", "pick_place", "--robot", "franka", "--gripper", "G0", "--episodes", "1"],
        ),
    ],
)
def test_backend_warp_without_warp_lang_is_refused_before_anything_runs(
    entry, argv, tmp_path, capsys, monkeypatch
):
    import importlib

    monkeypatch.setattr(physics, "warp_available", lambda: False)
    main = importlib.import_module(f"benchmarks.{entry}").main
    out = tmp_path / ("sweep.csv" if entry == "sweep" else "data")
    with pytest.raises(SystemExit) as err:
        main([*argv, "--backend", "warp", "--out", str(out)])
    assert err.value.code == 2
    assert '--backend warp needs the warp-lang package: pip install -e ".[warp]"' in (
        capsys.readouterr().err
    )
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--episodes", "0"], "--episodes"),
        (["--grippers", "G9"], "G9"),
        (["--option", "colour=red"], "colour"),
        (["--early", "1000"], "--early"),
    ],
)
def test_the_side_by_side_tool_checks_its_input_first(argv, message, tmp_path, capsys):
    from benchmarks.perf import backends

    out = tmp_path / "b.json"
    with pytest.raises(SystemExit) as err:
        backends.main([*argv, "--out", str(out)])
    assert err.value.code == 2
    err_text = capsys.readouterr().err
    assert message in err_text and len(err_text.strip().splitlines()) == 1
    assert not out.exists()


def test_the_side_by_side_tool_refuses_a_foreign_record(tmp_path, capsys, monkeypatch):
    from benchmarks.perf import backends

    monkeypatch.setattr(physics, "warp_available", lambda: True)
    out = tmp_path / "b.json"
    out.write_text('{"rows": []}')
    with pytest.raises(SystemExit):
        backends.main(["--out", str(out)])
    assert "is not a benchmarks.perf.backends record" in capsys.readouterr().err
    assert out.read_text() == '{"rows": []}'


@needs_warp
def test_warp_follows_converged_c_mujoco_on_the_kukas_marginal_lift():
    """The Kuka's pick-and-place lift (G5, 22 cm platform) is a marginal grip: under Warp the
    block slides along the pads and is thrown out at step 36. C MuJoCo with its solver
    converged (100 / 50 iterations instead of the scenes' 5 / 8), replaying Warp's actions
    from the same reset, does the same to a few mm. (The JAX backend holds this block in a
    batch of 2 or 4 episodes and throws it at step 44 alone: docs/design.md, section 11.)"""
    env_w = envs.load("pick_place", "kuka", ["G5"], backend="warp", platform_h=0.22)
    out, rngs = _expert(env_w, 1)
    assert OUTCOMES[int(out.outcome[0])] == "missed_grasp" and int(out.length[0]) == 37
    obs_w = np.asarray(out.trace["obs_before"])[0]
    actions = np.asarray(out.trace["action"])[0]
    env = envs.load("pick_place", "kuka", ["G5"], platform_h=0.22)
    scene = ref.Scene(env, env.mj_models[0], 0)
    scene.model.opt.iterations, scene.model.opt.ls_iterations = 100, 50
    pos, yaw = env.sample_object(rngs[0])
    obs = ref.replay(scene, mujoco.MjData(scene.model), pos, yaw, actions[:37])
    np.testing.assert_allclose(obs[:, OBS_OBJECT_POS], obs_w[:37, OBS_OBJECT_POS], atol=5e-3)
    # By step 36 the block had slid 2.7 cm along x in both.
    assert obs_w[36, OBS_OBJECT_POS][0] - obs_w[30, OBS_OBJECT_POS][0] > 0.02
