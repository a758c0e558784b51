"""The ``cubic`` joint servos (`envs.controller.servo_segment`, `servo_ctrl`): the segment
against its closed form, the feed-forward against MuJoCo's position-actuator law, and a
Kuka pour, its expert succeeding and MJX against the C MuJoCo + numpy mirror
(`benchmarks.perf.cpu_reference`)."""

import math

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from benchmarks.perf import cpu_reference as ref
from envs.controller import SERVOS, ControllerConfig, servo_ctrl, servo_segment
from envs.tasks import OUTCOMES, make_config
from envs.tasks.base import ACTION_SIZE
from envs.unroll import episode_keys, make_scripted_rollout

PERIOD, N = 0.1, 20


def test_segment_ends_on_the_target_with_the_mean_velocity():
    rng = np.random.default_rng(0)
    q0, v0, q1 = (jnp.asarray(rng.normal(size=7), jnp.float32) for _ in range(3))
    q, qdot, v1 = servo_segment(q0, v0, q1, PERIOD, N)
    assert q.shape == qdot.shape == (N, 7)
    np.testing.assert_allclose(q[-1], q1, atol=1e-6)
    np.testing.assert_allclose(v1, (q1 - q0) / PERIOD, rtol=1e-6)
    np.testing.assert_allclose(qdot[-1], v1, rtol=1e-5, atol=1e-5)
    # qdot is q's derivative: a central difference of a finely sampled segment agrees
    fine_q, fine_qdot, _ = servo_segment(q0, v0, q1, PERIOD, 200)
    h = PERIOD / 200
    central = (np.asarray(fine_q[2:]) - np.asarray(fine_q[:-2])) / (2 * h)
    np.testing.assert_allclose(central, np.asarray(fine_qdot[1:-1]), rtol=1e-3, atol=1e-2)
    # the segment leaves q0 at v0: the first sample (s = 1/200) lies near them
    np.testing.assert_allclose(fine_q[0], q0 + h * v0, atol=1e-3)


def test_a_target_at_constant_speed_is_a_straight_line():
    q0 = jnp.linspace(-0.5, 0.5, 7)
    v = jnp.full(7, 0.3)
    q, qdot, v1 = servo_segment(q0, v, q0 + v * PERIOD, PERIOD, N)
    s = np.arange(1, N + 1)[:, None] / N
    np.testing.assert_allclose(q, q0 + s * PERIOD * v, atol=1e-6)
    np.testing.assert_allclose(qdot, np.broadcast_to(v, (N, 7)), atol=1e-5)
    np.testing.assert_allclose(v1, v, atol=1e-5)


def test_from_rest_the_reference_moves_one_way():
    """A step of the target from rest: the reference rises monotonically to it (the cubic
    -s^3 + 2 s^2), never past it."""
    q, qdot, _ = servo_segment(jnp.zeros(7), jnp.zeros(7), jnp.full(7, 0.1), PERIOD, N)
    assert np.all(np.diff(np.asarray(q[:, 0])) > 0) and np.all(np.asarray(qdot) >= 0)
    assert np.max(q) <= 0.1 + 1e-7


def test_feed_forward_is_the_position_actuator_law():
    """ctrl = q_ref + (kv / kp) qdot_ref makes MuJoCo's kp (ctrl - q) - kv q' equal
    kp (q_ref - q) + kv (qdot_ref - q'), with the gains the model compiled."""
    env = envs.load("pick_place", robot="kuka", gripper="G5")
    m = env.mj_models[0]
    act = env.ids.arm_act
    q_ref = np.asarray(m.key_qpos[0][env.ids.arm_qpos])
    qdot_ref = np.linspace(-0.5, 0.5, 7)
    ctrl = np.asarray(servo_ctrl(env.model_at(0), env.idx, jnp.asarray(q_ref), qdot_ref))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    d.qvel[env.ids.arm_dof] = 0.2
    d.ctrl[act] = ctrl
    mujoco.mj_forward(m, d)
    kp, kv = m.actuator_gainprm[act, 0], -m.actuator_biasprm[act, 2]
    want = kp * (q_ref - d.qpos[env.ids.arm_qpos]) + kv * (qdot_ref - 0.2)
    np.testing.assert_allclose(d.actuator_force[act], want, rtol=1e-5, atol=1e-4)


def test_servo_is_checked_and_cubic_is_the_default():
    assert SERVOS == ("hold", "cubic")
    assert ControllerConfig().servo == "cubic"
    for task in ("pick_place", "push", "pour"):
        assert make_config(task).servo == "cubic", task
    assert envs.load("push").controller_config.servo == "cubic"
    assert envs.load("pour", servo="hold").controller_config == ControllerConfig(servo="hold")
    with pytest.raises(ValueError, match="servo='linear' is unknown: allowed hold, cubic"):
        make_config("pick_place", servo="linear")


def test_a_record_without_servos_was_made_with_hold():
    """Records written before the servo option (sweep settings, dataset metas) lack the
    field: they were made with ``hold``, the default then, not today's ``cubic``; a field
    added later without a former default takes today's."""
    import dataclasses

    from envs.tasks import FORMER_DEFAULTS, config_from_json, recorded_fields

    assert FORMER_DEFAULTS == {"servo": "hold", "object_yaw": 0.0}
    old = dataclasses.asdict(make_config("push"))
    del old["servo"], old["pad_contact"]
    assert recorded_fields("push", old)["servo"] == "hold"
    assert recorded_fields("push", old)["pad_contact"] == make_config("push").pad_contact
    assert config_from_json("push", old) == make_config("push", servo="hold")
    assert config_from_json("push", {**old, "servo": "cubic"}) == make_config("push")
    # pour's spout: a record without object_yaw poured along +x
    old_pour = dataclasses.asdict(make_config("pour"))
    del old_pour["object_yaw"], old_pour["servo"]
    assert config_from_json("pour", old_pour) == make_config("pour", servo="hold", object_yaw=0.0)
    assert make_config("pour").object_yaw == pytest.approx(math.pi / 2)


@pytest.fixture(scope="module")
def kuka_pour():
    """The Kuka's pour expert on G5 and G6 with ``cubic`` servos and the pot sideways (one
    program): (env, the unroll, its keys)."""
    env = envs.load(
        "pour", robot="kuka", gripper=["G5", "G6"], servo="cubic", object_yaw=math.pi / 2
    )
    steps = 112  # the pour expert releases the pot by step 108
    run = make_scripted_rollout(env, steps)
    rngs = episode_keys(0, 0, 2)
    out = run(
        rngs, jnp.arange(2, dtype=jnp.int32), jnp.zeros((2, steps, ACTION_SIZE)), jnp.zeros(2, bool)
    )
    return env, out, rngs


def test_the_kuka_pours_with_cubic_servos_and_the_pot_sideways(kuka_pour):
    """With ``hold`` servos the Kuka's grip on the post collapsed at the ticks, and with the
    spout along +x its wrist ran into joint 6's limit (`results/README.md`, pour); with
    ``cubic`` servos and the spout along +y it pours on G5 and G6 and puts the pot back."""
    _, out, _ = kuka_pour
    assert [OUTCOMES[int(o)] for o in out.outcome] == ["success", "success"]
    assert np.all(np.asarray(out.final.metrics.poured))


def test_cubic_servos_match_c_mujoco(kuka_pour):
    """The expert's first 24 actions of each episode (the approach, before the jaws touch
    the post) replayed by C MuJoCo (float64) with the numpy controller and servos from the
    same resets: the observations stay with MJX's (float32)."""
    env, out, rngs = kuka_pour
    obs_mjx = np.asarray(out.trace["obs_before"])
    actions = np.asarray(out.trace["action"])
    for b in range(2):
        scene = ref.Scene(env, env.mj_models[b], b)
        pos, yaw = env.sample_object(rngs[b])
        obs = ref.replay(scene, mujoco.MjData(scene.model), pos, yaw, actions[b, :24])
        np.testing.assert_allclose(obs[0], obs_mjx[b, 0], atol=1e-5)
        np.testing.assert_allclose(obs[1:], obs_mjx[b, 1:24], atol=1e-3)


def test_the_batched_peer_servos_are_the_single_episode_ones(kuka_pour):
    """`cpu_reference.servo_batch` (the threaded peer's servos, B episodes a call) gives each
    episode the controls and joint references of `cpu_reference.step`, one episode at a time:
    the same states after 6 control steps of the expert's actions, to the bit."""
    env, out, rngs = kuka_pour
    actions = np.asarray(out.trace["action"])[:, :6].astype(np.float64)
    scenes = [ref.Scene(env, env.mj_models[b], b) for b in range(2)]
    starts = [env.sample_object(rngs[b]) for b in range(2)]
    one = [mujoco.MjData(s.model) for s in scenes]
    many = [mujoco.MjData(s.model) for s in scenes]
    targets = [ref.reset(s, d, *start) for s, d, start in zip(scenes, one, starts, strict=True)]
    batch = ref.stack_targets(
        [ref.reset(s, d, *start) for s, d, start in zip(scenes, many, starts, strict=True)]
    )
    for t in range(actions.shape[1]):
        targets = [
            ref.step(s, d, tgt, actions[b, t])
            for b, (s, d, tgt) in enumerate(zip(scenes, one, targets, strict=True))
        ]
        arm = ref.arm_state(scenes, many)
        ctrl, batch = ref.control(scenes, arm, batch, actions[:, t, :6], actions[:, t, 6])
        ctrls, batch = ref.servo_batch(scenes, batch, ctrl)
        assert ctrls.shape == (2, env.n_substeps, scenes[0].model.nu)
        for s, d, rows in zip(scenes, many, ctrls, strict=True):
            ref.substeps(s, d, rows)
    for b in range(2):
        np.testing.assert_array_equal(many[b].qpos, one[b].qpos)
        np.testing.assert_array_equal(batch.q_ref[b], targets[b].q_ref[0])
