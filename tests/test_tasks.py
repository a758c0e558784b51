"""pick_place in MJX: observations, the G0 expert, outcome rules, and why the shift matters.

One compiled program serves most of the module: a Franka pick_place scene batched over the
grippers (G0, G1, G4), started from the robot's home joints (``start_pose="joint"``: the
shift below is a property of that start), running B = 6 episodes of 100 control steps,
each episode either with the expert on its own gripper or replaying a given action sequence
open loop (a traced switch). Constructed action sequences force each outcome.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.tasks import outcomes as oc
from envs.tasks import pick_place
from envs.tasks.base import (
    OBS_FLANGE_POS,
    OBS_FLANGE_ROT,
    OBS_FLANGE_Z,
    OBS_OBJECT_POS,
    OBS_SIZE,
    OBS_TARGET,
    OBS_WIDTH,
    REFERENCE_TCP,
)
from envs.unroll import episode_keys, make_scripted_rollout

GRIPPERS = ("G0", "G1", "G4")
B = 6
POS_TOL = 1e-5  # m, float32 layout values straight from the model
SHIFT_FAILURE_RATE = 0.9  # the bound for the naive replay on G1 and G4


@pytest.fixture(scope="module")
def env():
    return envs.load("pick_place", robot="franka", gripper=GRIPPERS, start_pose="joint")


@pytest.fixture(scope="module")
def run(env):
    return make_scripted_rollout(env)


def _run(env, run, configs, replay=None, use_replay=None, seed=0):
    replay = np.zeros((B, env.max_steps, 7), np.float32) if replay is None else replay
    use = np.zeros(B, bool) if use_replay is None else np.asarray(use_replay)
    return run(episode_keys(seed, 0, B), jnp.asarray(configs, jnp.int32), jnp.asarray(replay), use)


@pytest.fixture(scope="module")
def expert(env, run):
    """The expert on G0, seeds 0..5."""
    return _run(env, run, [0] * B)


def test_reset_observation_layout(env, expert):
    obs0 = np.asarray(expert.trace["obs_before"][:, 0])
    assert obs0.shape == (B, OBS_SIZE) == (B, env.observation_size)
    flange = obs0[:, OBS_FLANGE_POS]
    # Home pose (docs/design.md section 4 check value) with the tool frame x = world x, z down.
    np.testing.assert_allclose(flange[:, 0], 0.3069, atol=1e-3)
    np.testing.assert_allclose(obs0[:, OBS_FLANGE_Z], 0.5903, atol=1e-3)
    np.testing.assert_allclose(obs0[:, OBS_FLANGE_ROT], [[1, 0, 0, 0, -1, 0]] * B, atol=1e-4)
    np.testing.assert_allclose(obs0[:, OBS_WIDTH], envs.GRIPPERS["G0"].max_opening, atol=1e-4)
    obj = obs0[:, OBS_OBJECT_POS]
    c = env.config
    assert np.all(np.abs(obj[:, :2] - np.asarray(c.object_xy)) <= c.position_noise + POS_TOL)
    np.testing.assert_allclose(obj[:, 2], 0.025, atol=POS_TOL)
    np.testing.assert_allclose(obs0[:, OBS_TARGET], [[*c.platform_xy, c.platform_h]] * B)
    # Different seeds sample different poses.
    assert np.unique(np.round(obj[:, 0], 5)).size == B


def test_expert_succeeds_on_g0(env, expert):
    assert np.all(np.isfinite(np.asarray(expert.trace["obs_before"])))
    outcomes = [oc.OUTCOMES[int(o)] for o in expert.outcome]
    assert outcomes == ["success"] * B
    m = expert.final.metrics
    assert np.all(np.asarray(m.lifted))
    # No gripper contact with table or platform at all (force in N).
    assert float(np.max(m.max_surface_force)) < 1.0
    final = np.asarray(expert.final.obs)
    np.testing.assert_allclose(final[:, OBS_OBJECT_POS][:, 2], 0.09 + 0.025, atol=0.01)


def test_shift_matters_naive_replay_fails_on_g1_and_g4(env, run, expert):
    """G0's flange displacements replayed open loop: G1 (11 cm longer) drives its fingertips
    into the table, G4 (3 cm shorter) closes above the block."""
    configs = [1, 1, 1, 2, 2, 2]
    out = _run(env, run, configs, np.asarray(expert.trace["action"]), [True] * B)
    names = [oc.OUTCOMES[int(o)] for o in out.outcome]
    g1, g4 = names[:3], names[3:]
    assert np.mean([n != "success" for n in g1]) >= SHIFT_FAILURE_RATE
    assert np.mean([n != "success" for n in g4]) >= SHIFT_FAILURE_RATE
    assert g1 == ["collision"] * 3, g1
    assert g4 == ["missed_grasp"] * 3, g4
    force = np.asarray(out.final.metrics.max_surface_force)
    assert np.all(force[:3] > env.config.collision_force)


def test_tcp_start_puts_every_tcp_where_g0s_starts():
    """The default start (``tcp``): an IK reset puts G1's and G4's TCP at G0's home TCP
    (`REFERENCE_TCP`) with G0's tool rotation; the flange moves by the offset difference."""
    import jax

    tcp_env = envs.load("pick_place", robot="franka", gripper=GRIPPERS)
    assert tcp_env.config.start_pose == "tcp"
    reset = jax.jit(jax.vmap(tcp_env.reset))
    s = reset(episode_keys(0, 0, 3), jnp.arange(3, dtype=jnp.int32))
    tcp = np.asarray(s.data.site_xpos[:, tcp_env.ids.tcp_site])
    np.testing.assert_allclose(tcp, [REFERENCE_TCP] * 3, atol=2e-4)
    d = np.array([envs.GRIPPERS[g].tcp_offset for g in GRIPPERS])
    obs = np.asarray(s.obs)
    np.testing.assert_allclose(obs[:, OBS_FLANGE_Z], REFERENCE_TCP[2] + d, atol=2e-4)
    np.testing.assert_allclose(obs[:, OBS_FLANGE_ROT], [[1, 0, 0, 0, -1, 0]] * 3, atol=1e-3)
    # The controller holds that pose: its target and the arm's servo targets are the IK's.
    np.testing.assert_allclose(np.asarray(s.ctrl.pos)[:, 2], REFERENCE_TCP[2] + d, atol=2e-4)
    arm = np.asarray(tcp_env.ids.arm_qpos)
    act = np.asarray(tcp_env.ids.arm_act)
    np.testing.assert_allclose(
        np.asarray(s.data.ctrl)[:, act], np.asarray(s.data.qpos)[:, arm], atol=1e-6
    )
    with pytest.raises(ValueError, match="start_pose='home' is unknown: allowed tcp, joint"):
        envs.load("pick_place", start_pose="home")


def _line(start, target, steps, total, width):
    """Actions [total, 7]: move the flange from ``start`` to ``target`` in ``steps``, hold."""
    a = np.zeros((total, 7), np.float32)
    a[:steps, :3] = (np.asarray(target) - np.asarray(start)) / steps
    a[:, 6] = width
    return a


@pytest.fixture(scope="module")
def constructed(env, run, expert):
    """Six episodes on G0 forcing collision, drop, missed grasp, sim_error, timeout, and
    one oracle episode on G4."""
    base = np.asarray(expert.trace["action"]).copy()
    start = np.asarray(expert.trace["obs_before"][0, 0, OBS_FLANGE_POS])
    g0 = envs.GRIPPERS["G0"]
    t = env.max_steps
    replay = np.zeros((B, t, 7), np.float32)
    # Fingertips driven 3 cm below the table top, away from the block.
    replay[0] = _line(start, [0.40, 0.05, g0.fingertip_offset - 0.03], 20, t, g0.max_opening)
    # Open the jaws 3 steps into the transfer, 14 cm above the table.
    replay[1] = base[1]
    replay[1, 42:, 6] = g0.max_opening
    # The whole expert path 5 cm higher: the jaws close above the block.
    replay[2] = base[2]
    replay[2, 0, 2] += 0.05
    # A non-finite action: the physics goes NaN; that episode freezes, the batch goes on.
    replay[3] = base[3]
    replay[3, 10, 0] = np.nan
    # Hold still with open jaws.
    replay[4] = _line(start, start, 1, t, g0.max_opening)
    return _run(env, run, [0, 0, 0, 0, 0, 2], replay, [True] * 5 + [False])


def test_outcomes_of_constructed_cases(constructed):
    names = [oc.OUTCOMES[int(o)] for o in constructed.outcome]
    assert names == ["collision", "drop", "missed_grasp", "sim_error", "timeout", "success"]
    m = constructed.final.metrics
    assert float(m.max_surface_force[0]) > 10.0
    assert bool(m.lifted[1])  # dropped after a real grasp
    assert not bool(m.lifted[2])
    assert int(m.done_step[3]) == 10
    assert int(m.done_step[4]) == 99  # the timeout is decided by the last step


def test_each_episode_is_classified_once_and_frozen(constructed):
    """After its deciding step an episode's state no longer changes, and the frozen state
    of the sim_error episode is the last finite one."""
    obs = np.asarray(constructed.trace["obs_before"])
    assert np.all(np.isfinite(obs))
    assert np.all(np.isfinite(np.asarray(constructed.final.data.qpos)))
    done = np.asarray(constructed.final.metrics.done_step)
    length = np.asarray(constructed.length)
    np.testing.assert_array_equal(length, done + 1)
    for b in range(B):
        after = obs[b, done[b] + 1 :]
        if after.size:
            np.testing.assert_array_equal(after, np.broadcast_to(after[0], after.shape))


def test_outcome_priority_and_classify():
    events = {oc.SUCCESS: jnp.array(True), oc.COLLISION: jnp.array(True)}
    assert int(oc.decide(events)) == oc.COLLISION
    assert int(oc.decide({oc.SUCCESS: jnp.array(False)})) == oc.RUNNING
    codes = oc.classify(jnp.array([oc.RUNNING, oc.DROP]))
    assert [oc.OUTCOMES[int(c)] for c in codes] == ["timeout", "drop"]
    counts = oc.count(np.array([0, 0, 3, -1]))
    assert list(counts) == list(oc.OUTCOMES) and sum(counts.values()) == 4
    assert counts["success"] == 2 and counts["drop"] == 1 and counts["timeout"] == 1


def test_config_defaults_are_fresh_and_validated():
    a, b = pick_place.default_config(), pick_place.default_config()
    assert a == b and a is not b
    assert a.platform_h == 0.09 and math.isclose(a.yaw_noise, math.radians(30))
    with pytest.raises(ValueError, match=r"position_noise=0.2 is out of range: allowed \[0.0"):
        a.replace(position_noise=0.2)
    with pytest.raises(ValueError, match="platform_h"):
        a.replace(platform_h=1.0)
    with pytest.raises(ValueError, match="object='apple' is unknown"):
        a.replace(object="apple")
    with pytest.raises(ValueError, match="max_steps"):
        a.replace(max_steps=0)
    case3 = envs.tasks.make_config("pick_place", platform_h=0.22, object="banana")
    assert case3.platform_h == 0.22 and case3.object == "banana"
    with pytest.raises(ValueError, match="pad_contact='disc' is unknown: allowed box, edge"):
        a.replace(pad_contact="disc")


@pytest.mark.parametrize("task", ["pick_place", "push", "pour"])
def test_pad_contact_reaches_the_scene_and_the_collision_geoms(task):
    """Every task config passes ``pad_contact`` to its scene: with "edge" the collision
    outcome reads the edge capsules' surface forces, by default the pads'."""
    for mode, pads in (("box", ["pad_left", "pad_right"]), ("edge", ["edge_left", "edge_right"])):
        env = envs.load(task, pad_contact=mode)
        m = env.mj_models[0]
        names = [m.geom(int(i)).name for i in env.ids.surface_grip_geoms]
        assert names == [*pads, "palm"]


@pytest.mark.parametrize("task", ["pick_place", "push", "pour"])
def test_solver_iterations_reach_both_models(task):
    """``solver_iterations`` (5 by default, the shipped records') sets the compiled scene's
    ``opt.iterations`` and the MJX model's, and is checked with its range."""
    default = envs.load(task)
    assert default.config.solver_iterations == 5 and default.mj_models[0].opt.iterations == 5
    env = envs.load(task, solver_iterations=20)
    assert env.mj_models[0].opt.iterations == 20 and int(env.model.opt.iterations) == 20
    assert env.mj_models[0].opt.ls_iterations == 8 and env.signature != default.signature
    with pytest.raises(ValueError, match=r"solver_iterations=0 is out of range"):
        envs.tasks.make_config(task, solver_iterations=0)


def test_registry_errors_name_the_known_values():
    with pytest.raises(ValueError, match=r"known tasks are \['pick_place', 'pour', 'push'\]"):
        envs.load("stack")
    with pytest.raises(ValueError, match="unknown pick_place option"):
        envs.load("pick_place", platform_height=0.2)
    with pytest.raises(ValueError, match="too heavy for franka"):
        envs.load("pick_place", robot="franka", gripper="G6")
