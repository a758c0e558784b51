"""Tests of the adaptation maps (paper eq. 1, 2 and the 4-step rotation procedure)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpadapt_jax import adaptation as ad
from envs.grippers import GRIPPERS

# float32 round trips of O(0.1) m / O(1) rad quantities: a few ulps.
ROUND_TRIP_ATOL = 1e-6
# float32 arcsin/sin compositions lose a little more near |theta| -> pi/2.
ANGLE_ATOL = 1e-5

MAX_TILT = 1.4  # rad (80 deg): well past a pour's tilt

G0 = GRIPPERS["G0"]
OBJECT_WIDTH = 0.05  # m: the 5 cm block, held by every gripper at this opening


def params_for(name: str, platform_shift: float = 0.0) -> ad.AdaptationParams:
    new = GRIPPERS[name]
    return ad.adaptation_params(
        G0,
        new,
        grasp_width_base=OBJECT_WIDTH,
        grasp_width_new=OBJECT_WIDTH,
        platform_shift=platform_shift,
    )


def test_calibration_values_from_the_catalogue():
    long = params_for("G1")
    np.testing.assert_allclose(long.dd, 0.1034 - 0.2134, rtol=1e-6)
    assert float(long.dd) < 0  # a longer gripper lowers the base-frame height
    assert float(params_for("G4").dd) > 0
    wide = params_for("G3")
    np.testing.assert_allclose(wide.alpha, (0.08 - 0.05) / (0.10 - 0.05), rtol=1e-6)
    # The two calibration points map onto each other: fully open and grasping.
    np.testing.assert_allclose(ad.adapt_width(wide.gi_max, wide), G0.max_opening, atol=1e-7)
    np.testing.assert_allclose(ad.adapt_width(OBJECT_WIDTH, wide), OBJECT_WIDTH, atol=1e-7)
    np.testing.assert_allclose(long.d1, G0.tcp_offset)
    np.testing.assert_allclose(long.d2, GRIPPERS["G1"].tcp_offset)


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="grasp_width_new"):
        ad.adaptation_params(G0, G0, grasp_width_base=0.05, grasp_width_new=0.08)
    with pytest.raises(ValueError, match="grasp_width_base"):
        ad.adaptation_params(G0, G0, grasp_width_base=-0.01, grasp_width_new=0.05)
    with pytest.raises(ValueError, match="platform_shift"):
        ad.adaptation_params(
            G0, G0, grasp_width_base=0.05, grasp_width_new=0.05, platform_shift=float("nan")
        )


@pytest.mark.parametrize("name", sorted(GRIPPERS))
def test_round_trips(name):
    params = params_for(name, platform_shift=0.13)
    rng = np.random.default_rng(0)
    z = jnp.asarray(rng.uniform(0.0, 0.8, 256), jnp.float32)
    grasped = jnp.asarray(rng.integers(0, 2, 256), jnp.float32)
    back = ad.unadapt_z(ad.adapt_z(z, params, grasped), params, grasped)
    np.testing.assert_allclose(back, z, atol=ROUND_TRIP_ATOL)
    dz = jnp.asarray(rng.uniform(-0.02, 0.02, 256), jnp.float32)
    np.testing.assert_array_equal(ad.unadapt_dz(dz, params), dz)

    width = jnp.asarray(rng.uniform(0.0, float(params.gi_max), 256), jnp.float32)
    back = ad.unadapt_width(ad.adapt_width(width, params), params)
    np.testing.assert_allclose(back, width, atol=ROUND_TRIP_ATOL)

    # Angles: adapt then observe, inside the range where no arcsin clamps and away from
    # pi/2, where sin is flat and float32 arcsin(sin(theta)) loses digits.
    limit = min(MAX_TILT, 0.999 * np.arcsin(min(1.0, float(params.d2 / params.d1))))
    theta = jnp.asarray(rng.uniform(-limit, limit, 256), jnp.float32)
    theta_new, clamps_a = ad.adapt_angle(theta, params)
    theta_back, clamps_o = ad.observe_angle(theta_new, params)
    np.testing.assert_allclose(theta_back, theta, atol=ANGLE_ATOL)
    assert int(clamps_a) == 0 and int(clamps_o) == 0
    # The defining property of eq. (2): equal lateral TCP offsets.
    np.testing.assert_allclose(
        params.d2 * jnp.sin(theta_new), params.d1 * jnp.sin(theta), atol=ROUND_TRIP_ATOL
    )


@pytest.mark.parametrize("name", ["G1", "G4", "G6"])
def test_rotation_procedure_reaches_the_policys_expected_state(name):
    params = params_for(name)
    rng = np.random.default_rng(1)
    limit = 0.9 * np.arcsin(min(1.0, float(params.d1 / params.d2)))
    theta2 = jnp.asarray(rng.uniform(-limit, limit, 512) * 0.8, jnp.float32)
    dtheta1 = jnp.asarray(rng.uniform(-0.05, 0.05, 512), jnp.float32)
    theta1_t0, _ = ad.observe_angle(theta2, params)  # step (1): what the policy sees
    inside = np.abs(np.asarray(theta1_t0 + dtheta1)) < limit  # no clamp in step (3)
    dtheta2, clamps = ad.rotation_command(theta2, dtheta1, params)  # steps (1)-(3)
    # Step (4): the robot executes it; observed again it is where the policy expected.
    theta1_t1, _ = ad.observe_angle(theta2 + dtheta2, params)
    np.testing.assert_allclose(
        np.asarray(theta1_t1)[inside], np.asarray(theta1_t0 + dtheta1)[inside], atol=ANGLE_ATOL
    )
    assert int(clamps) == 0
    # Repeating the procedure with a policy that holds a base-frame target converges to
    # theta* = arcsin(d1/d2 sin(target)) on the new robot.
    target = jnp.float32(0.6 * limit)
    theta = jnp.float32(0.0)
    for _ in range(40):
        seen, _ = ad.observe_angle(theta, params)
        step, _ = ad.rotation_command(theta, 0.3 * (target - seen), params)
        theta = theta + step
    np.testing.assert_allclose(theta, ad.adapt_angle(target, params)[0], atol=ANGLE_ATOL)


def test_cumulative_angle_targets_match_the_pointwise_map():
    params = params_for("G2")
    theta1 = jnp.float32(0.3)
    dtheta = jnp.asarray(np.linspace(0.01, 0.08, 8), jnp.float32)
    targets, clamps = ad.adapted_cumulative_angles(theta1, dtheta, params)
    expected = (
        ad.adapt_angle(theta1 + jnp.cumsum(dtheta), params)[0] - ad.adapt_angle(theta1, params)[0]
    )
    np.testing.assert_allclose(targets, expected, atol=ROUND_TRIP_ATOL)
    assert int(clamps) == 0
    # A longer gripper tilts less for the same lateral offset.
    assert np.all(np.abs(np.asarray(targets)) < np.cumsum(np.asarray(dtheta)))


@pytest.mark.parametrize("name", sorted(GRIPPERS))
def test_identity_params_give_exact_identities(name):
    gripper = GRIPPERS[name]
    params = ad.identity_params(gripper, grasp_width=0.03)
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.uniform(-2.0, 2.0, 512), jnp.float32)  # angles beyond pi/2 too
    grasped = jnp.asarray(rng.integers(0, 2, 512), jnp.float32)
    np.testing.assert_array_equal(ad.adapt_z(x, params, grasped), x)
    np.testing.assert_array_equal(ad.unadapt_z(x, params, grasped), x)
    np.testing.assert_array_equal(ad.adapt_width(x, params), x)
    np.testing.assert_array_equal(ad.unadapt_width(x, params), x)
    for fn in (ad.adapt_angle, ad.observe_angle):
        value, clamps = fn(x, params)
        np.testing.assert_array_equal(value, x)
        assert int(clamps) == 0
    dtheta = jnp.asarray(rng.uniform(-0.1, 0.1, 512), jnp.float32)
    np.testing.assert_array_equal(ad.rotation_command(x, dtheta, params)[0], dtheta)
    chunk = dtheta.reshape(8, 64)
    np.testing.assert_array_equal(
        ad.adapted_cumulative_angles(x[:64], chunk, params)[0], jnp.cumsum(chunk, axis=0)
    )


def test_clamps_are_counted_and_have_finite_gradients():
    params = params_for("G4")  # shorter than G0: d1 / d2 > 1, so large angles clamp
    ratio = float(params.d1 / params.d2)
    critical = float(np.arcsin(1.0 / ratio))
    theta = jnp.asarray([0.0, 0.5 * critical, 1.1 * critical, -1.2 * critical, 1.5], jnp.float32)
    value, clamps = ad.adapt_angle(theta, params)
    assert int(clamps) == 3
    np.testing.assert_allclose(value[2:], [np.pi / 2, -np.pi / 2, np.pi / 2], atol=1e-7)
    grad = jax.grad(lambda t: jnp.sum(ad.adapt_angle(t, params)[0]))(theta)
    assert np.all(np.isfinite(grad))
    np.testing.assert_array_equal(grad[2:], 0.0)
    # Exactly at the edge |argument| == 1 is no clamp, and arcsin(1) is pi/2.
    angle, count = ad.clamped_arcsin(jnp.asarray([1.0, -1.0, 1.0 + 1e-6]))
    np.testing.assert_allclose(angle, [np.pi / 2, -np.pi / 2, np.pi / 2])
    assert int(count) == 1
    # The rotation command counts both of its arcsins: step (3) clamps here (G4: the base
    # frame reaches arcsin(d2/d1) ~ 0.79 rad at most) ...
    _, command_clamps = ad.rotation_command(jnp.asarray([1.2]), jnp.asarray([0.3]), params)
    assert int(command_clamps) == 1
    # ... and step (1) for a longer gripper tilted past arcsin(d1/d2) ~ 0.5 rad (G1).
    _, command_clamps = ad.rotation_command(
        jnp.asarray([0.8]), jnp.asarray([0.0]), params_for("G1")
    )
    assert int(command_clamps) == 1


def test_params_batch_over_gripper_configurations():
    names = ["G0", "G1", "G3", "G5"]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[params_for(n) for n in names])
    width = jnp.full((len(names),), 0.06)
    batched = jax.vmap(ad.adapt_width)(width, stacked)
    single = [ad.adapt_width(0.06, params_for(n)) for n in names]
    np.testing.assert_allclose(batched, single, atol=1e-7)
