"""push and pour in MJX: reset, the G0 experts on a few seeds, and the props they rely on.

One compiled program per task (B episodes of the task's length); pour runs only as many
steps as its expert needs. The pick_place expert, the outcomes and the shift test are in
test_tasks.py.
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.tasks import experts, pour, push
from envs.tasks import outcomes as oc
from envs.tasks.base import OBS_CUP, OBS_FLANGE_Z, OBS_OBJECT_POS, OBS_TARGET, OBS_WIDTH
from envs.unroll import episode_keys, make_scripted_rollout

PUSH_B = 3  # the collect test's CLI run shares this program (same signature and batch)
POUR_B = 2
POUR_STEPS = 112  # the pour expert releases the pot by step 108
PENETRATION_TOL = 8e-3  # m, both pads together at the squeeze (as test_grasp.py)


def _expert_run(env, b, n_steps=None):
    run = make_scripted_rollout(env, n_steps)
    t = env.max_steps if n_steps is None else n_steps
    return run(
        episode_keys(0, 0, b),
        jnp.zeros(b, jnp.int32),
        jnp.zeros((b, t, 7)),
        jnp.zeros(b, bool),
    )


@pytest.fixture(scope="module")
def push_env():
    return envs.load("push", robot="franka", gripper="G0")


@pytest.fixture(scope="module")
def push_run(push_env):
    return _expert_run(push_env, PUSH_B)


def test_push_starts_grasped(push_env, push_run):
    obs0 = np.asarray(push_run.trace["obs_before"][:, 0])
    g0 = envs.GRIPPERS["G0"]
    # Jaws closed on the 5 cm block, TCP at the grasp height (pad top 1 cm below the top).
    assert np.all(np.abs(obs0[:, OBS_WIDTH] - 0.05) < PENETRATION_TOL)
    tcp_z = obs0[:, OBS_FLANGE_Z] - g0.tcp_offset
    np.testing.assert_allclose(tcp_z, 0.05 - 0.01 - g0.pad_height / 2, atol=2e-3)
    np.testing.assert_allclose(obs0[:, OBS_OBJECT_POS][:, 2], 0.025, atol=1e-3)
    goal = obs0[:, OBS_TARGET]
    np.testing.assert_allclose(goal[:, 0], push_env.config.object_xy[0] + 0.12, atol=1e-6)


def test_push_expert_succeeds(push_env, push_run):
    assert np.all(np.isfinite(np.asarray(push_run.trace["obs_before"])))
    assert [oc.OUTCOMES[int(o)] for o in push_run.outcome] == ["success"] * PUSH_B
    m = push_run.final.metrics
    assert float(np.max(m.max_rise)) < push_env.config.max_rise
    assert float(np.max(m.max_surface_force)) < 1.0
    obs = np.asarray(push_run.trace["obs_before"])
    for b in range(PUSH_B):
        advance = push_run.final.obs[b, OBS_OBJECT_POS][0] - obs[b, 0, OBS_OBJECT_POS][0]
        assert float(advance) >= 0.12


def test_push_from_above_grasps_then_pushes_on_both_lengths():
    """``start_pose="tcp"``: G0 and the 11 cm longer G1 start with their TCPs at one spot,
    jaws open; the expert descends to each one's grasp, closes and pushes (one program)."""
    env = envs.load("push", gripper=["G0", "G1"], start_pose="tcp", max_steps=56)
    run = make_scripted_rollout(env)
    out = run(
        episode_keys(0, 0, 2),
        jnp.arange(2, dtype=jnp.int32),
        jnp.zeros((2, 56, 7)),
        jnp.zeros(2, bool),
    )
    assert [oc.OUTCOMES[int(o)] for o in out.outcome] == ["success", "success"]
    obs0 = np.asarray(out.trace["obs_before"][:, 0])
    tcp0 = obs0[:, OBS_FLANGE_Z] - np.array([envs.GRIPPERS[g].tcp_offset for g in ("G0", "G1")])
    np.testing.assert_allclose(tcp0[0], tcp0[1], atol=2e-3)  # one start height
    assert np.all(obs0[:, OBS_WIDTH] > 0.07)  # open
    assert bool(np.all(np.asarray(out.final.metrics.gripped)))
    assert float(np.max(out.final.metrics.max_surface_force)) < 1.0


def test_push_from_above_needs_the_steps():
    with pytest.raises(ValueError, match="max_steps=40 is too short for start_pose='joint'"):
        push.default_config().replace(start_pose="joint")
    with pytest.raises(ValueError, match="start_pose='home' is unknown: allowed grasped, tcp"):
        push.default_config().replace(start_pose="home", max_steps=60)


@pytest.fixture(scope="module")
def pour_env():
    return envs.load("pour", robot="franka", gripper="G0")


@pytest.fixture(scope="module")
def pour_run(pour_env):
    return _expert_run(pour_env, POUR_B, POUR_STEPS)


def test_pour_expert_succeeds(pour_env, pour_run):
    obs = np.asarray(pour_run.trace["obs_before"])
    assert obs.shape == (POUR_B, POUR_STEPS, 25) and np.all(np.isfinite(obs))
    np.testing.assert_allclose(obs[:, 0, OBS_CUP], [[0.55, 0.12, 0.08]] * POUR_B, atol=1e-6)
    assert [oc.OUTCOMES[int(o)] for o in pour_run.outcome] == ["success"] * POUR_B
    m = pour_run.final.metrics
    assert np.all(np.asarray(m.poured)) and np.all(np.asarray(m.lifted))
    assert float(np.max(m.max_surface_force)) < 1.0
    # The pot went past the pour angle somewhere along the way (rot6 -> column 2 of R).
    pot_x = obs[:, :, 13:16]
    pot_y = obs[:, :, 16:19]
    tilt = np.arccos(np.clip(np.cross(pot_x, pot_y)[..., 2], -1, 1))
    assert np.all(tilt.max(axis=1) > pour_env.config.pour_angle)
    # And it is back upright on the platform.
    assert np.all(tilt[:, -1] < pour.UPRIGHT)


def test_teapot_constants_match_the_model():
    m = envs.make_model("franka", "G0", task="pour")
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "spout_tip")
    np.testing.assert_allclose(m.site_pos[site], experts.TEAPOT_SPOUT_TIP, atol=1e-9)

    def geom(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

    post, body = geom("teapot_post"), geom("teapot_body")
    np.testing.assert_allclose(m.geom_pos[post][0], experts.TEAPOT_POST_X, atol=1e-9)
    top = m.geom_pos[post][2] + m.geom_size[post][2]
    np.testing.assert_allclose(top, experts.TEAPOT_POST_TOP, atol=1e-9)
    np.testing.assert_allclose(m.geom_size[post][1] * 2, pour.POST_WIDTH, atol=1e-9)
    np.testing.assert_allclose(m.geom_size[body][0], experts.TEAPOT_BODY_HALF_X, atol=1e-9)
    np.testing.assert_allclose(m.geom_size[body][2], pour.TEAPOT_REST, atol=1e-9)


def test_pour_judgement_is_geometric():
    env = pour.Pour("franka", "G0", pour.default_config())
    mouth = np.array([0.55, 0.12, 0.08])
    inside = [mouth + [0.03, -0.03, 0.01], mouth + [0.0, 0.0, 0.09], mouth + [0, 0, -0.02]]
    outside = [mouth + [0.04, 0.0, 0.01], mouth + [0.0, 0.0, 0.11], mouth + [0.0, 0.0, -0.05]]
    assert all(bool(env.over_cup(jnp.asarray(p))) for p in inside)
    assert not any(bool(env.over_cup(jnp.asarray(p))) for p in outside)


def test_push_and_pour_configs_validate():
    with pytest.raises(ValueError, match="push_distance"):
        push.default_config().replace(push_distance=0.5)
    with pytest.raises(ValueError, match="out of reach"):
        push.default_config().replace(object_xy=(0.7, 0.0))
    with pytest.raises(ValueError, match="pour_angle"):
        pour.default_config().replace(pour_angle=math.radians(80))
    with pytest.raises(ValueError, match="cup_xy"):
        pour.default_config().replace(cup_xy=(1.0, 0.0))
    assert pour.default_config() is not pour.default_config()
    with pytest.raises(ValueError, match="return_height=0.3 is out of range"):
        pour.default_config().replace(return_height=0.3)


def test_the_pot_turns_by_object_yaw():
    """``object_yaw`` turns the sampled pot about z, the noise around it unchanged."""
    key = jax.random.PRNGKey(3)
    plain = envs.load("pour", object_yaw=0.0)
    turned = envs.load("pour")  # the default: the spout sideways
    (p0, y0), (p1, y1) = plain.sample_object(key), turned.sample_object(key)
    np.testing.assert_allclose(p0, p1)
    assert float(y1 - y0) == pytest.approx(math.pi / 2, abs=1e-6)
    assert abs(float(y0)) <= plain.config.yaw_noise
