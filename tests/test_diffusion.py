"""DDPM schedule and DDIM sampler against analytic references; the per-step hook contract."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpadapt_jax.diffusion import (
    DDIMStep,
    add_noise,
    cosine_schedule,
    ddim_sample,
    ddim_timesteps,
    last_steps_mask,
)

T = 100
SCHEDULE = cosine_schedule(T)
ABAR = np.asarray(SCHEDULE.alphas_cumprod, np.float64)

# Data x0 ~ N(MU, SIGMA^2) per dimension; beyond [-1, 1] for one dim, so no clipping here.
MU = np.array([0.5, -0.5, 0.0, 1.5])
SIGMA = np.array([0.5, 0.3, 0.8, 0.6])
N_SAMPLES = 8192
# Sampling error of a mean is sigma / sqrt(N), of a std ~ sigma / sqrt(2N); 5 of them.
MEAN_TOL = 5 * SIGMA / np.sqrt(N_SAMPLES)
STD_TOL = 5 * SIGMA / np.sqrt(2 * N_SAMPLES)
# float32 arithmetic against the float64 reference formulas of one step.
STEP_TOL = 1e-5


def assert_within(actual, desired, tol):
    """|actual - desired| <= tol elementwise (tol may be per dimension)."""
    err = np.abs(np.asarray(actual) - np.asarray(desired))
    assert np.all(err <= tol), f"error {err} exceeds tolerance {tol}"


def gaussian_eps(x, t):
    """Exact eps prediction E[eps | x_t] for x0 ~ N(MU, SIGMA^2)."""
    a = SCHEDULE.alphas_cumprod[t]
    mu, var = jnp.asarray(MU, jnp.float32), jnp.asarray(SIGMA**2, jnp.float32)
    return (x - jnp.sqrt(a) * mu) * jnp.sqrt(1 - a) / (a * var + 1 - a)


def ddim_gaussian_moments(num_steps):
    """Exact mean and std after DDIM (eta 0) from N(0, 1) with the exact eps: the map is affine."""
    ts = ddim_timesteps(T, num_steps)
    mean, std = np.zeros_like(MU), np.ones_like(MU)
    for t, t_prev in zip(ts, ts - T // num_steps, strict=True):
        a, a_prev = ABAR[t], (ABAR[t_prev] if t_prev >= 0 else 1.0)
        gain = np.sqrt(1 - a) / (a * SIGMA**2 + 1 - a)  # eps = gain * (x - sqrt(a) mu)
        eps_mean, eps_std = gain * (mean - np.sqrt(a) * MU), gain * std
        x0_mean = (mean - np.sqrt(1 - a) * eps_mean) / np.sqrt(a)
        x0_std = (std - np.sqrt(1 - a) * eps_std) / np.sqrt(a)
        mean = np.sqrt(a_prev) * x0_mean + np.sqrt(1 - a_prev) * eps_mean
        std = np.sqrt(a_prev) * x0_std + np.sqrt(1 - a_prev) * eps_std
    return mean, std


@functools.partial(jax.jit, static_argnames=("num_steps", "eta"))
def sample_gaussian(key, num_steps, eta):
    key_init, key_steps = jax.random.split(key)
    x_init = jax.random.normal(key_init, (N_SAMPLES, MU.size))
    return ddim_sample(
        gaussian_eps,
        SCHEDULE,
        x_init,
        key_steps,
        num_inference_steps=num_steps,
        eta=eta,
        clip_sample=False,
    )


def test_schedule_and_leading_timesteps_follow_diffusers():
    betas = np.asarray(SCHEDULE.betas)
    assert betas.shape == (T,) and betas[-1] == np.float32(0.999)  # the cap binds at t = T - 1
    assert np.all(np.diff(ABAR) < 0) and 0.999 < ABAR[0] < 1.0
    np.testing.assert_array_equal(ddim_timesteps(T, 10), np.arange(90, -1, -10))
    np.testing.assert_array_equal(ddim_timesteps(T, 100), np.arange(99, -1, -1))
    x0, eps, t = jnp.ones((2, 3)), jnp.full((2, 3), 2.0), jnp.array([0, 50])
    want = np.sqrt(ABAR[[0, 50]])[:, None] + 2 * np.sqrt(1 - ABAR[[0, 50]])[:, None]
    np.testing.assert_allclose(
        add_noise(SCHEDULE, x0, eps, t), np.broadcast_to(want, (2, 3)), rtol=STEP_TOL
    )


def test_ddim10_matches_exact_gaussian_moments_and_roughly_recovers_mu_sigma():
    samples = np.asarray(sample_gaussian(jax.random.key(0), 10, 0.0), np.float64)
    want_mean, want_std = ddim_gaussian_moments(10)
    assert_within(samples.mean(0), want_mean, MEAN_TOL)
    assert_within(samples.std(0), want_std, STD_TOL)
    # Ten leading-spaced steps are biased even with exact eps: they start at t = 90 where
    # sqrt(alpha_bar) = 0.14, so the N(0, 1) start lacks that share of MU (bias ~8% of |MU|),
    # and each coarse step shrinks the spread (std 0.8-0.9 x SIGMA). The exact moments above
    # show it; these bounds would catch a sampler that is worse than DDIM itself.
    DDIM10_MEAN_BIAS, DDIM10_STD_RATIO = 0.1 * np.abs(MU), (0.8, 1.0)
    assert_within(samples.mean(0), MU, DDIM10_MEAN_BIAS + MEAN_TOL)
    ratio = samples.std(0) / SIGMA
    assert np.all((ratio > DDIM10_STD_RATIO[0]) & (ratio < DDIM10_STD_RATIO[1]))


def test_ddim100_eta1_matches_ddpm_ancestral_and_recovers_mu_sigma():
    ddim = np.asarray(sample_gaussian(jax.random.key(1), 100, 1.0), np.float64)
    # Reference: DDPM ancestral sampling (Ho et al. eq. 6-7) in float64 numpy.
    rng = np.random.default_rng(0)
    x = rng.standard_normal((N_SAMPLES, MU.size))
    betas = np.asarray(SCHEDULE.betas, np.float64)
    for t in range(T - 1, -1, -1):
        a, a_prev = ABAR[t], (ABAR[t - 1] if t > 0 else 1.0)
        eps = (x - np.sqrt(a) * MU) * np.sqrt(1 - a) / (a * SIGMA**2 + 1 - a)
        x0 = (x - np.sqrt(1 - a) * eps) / np.sqrt(a)
        mean = np.sqrt(a_prev) * betas[t] * x0 + np.sqrt(1 - betas[t]) * (1 - a_prev) * x
        mean /= 1 - a
        var = (1 - a_prev) / (1 - a) * betas[t]
        x = mean + np.sqrt(var) * rng.standard_normal(x.shape)
    two_sample = np.sqrt(2)  # both sides carry sampling error
    assert_within(ddim.mean(0), x.mean(0), two_sample * MEAN_TOL)
    assert_within(ddim.std(0), x.std(0), two_sample * STD_TOL)
    # 100 ancestral steps with exact eps: within sampling error of the data distribution,
    # plus 2% under-dispersion (E[x0 | x_t] drops the posterior variance of x0).
    ANCESTRAL_STD_BIAS = 0.02
    assert_within(ddim.mean(0), MU, MEAN_TOL)
    assert_within(ddim.std(0), SIGMA, STD_TOL + ANCESTRAL_STD_BIAS * SIGMA)


K = 4  # a shrunk DDIM for the hook tests
X_INIT = jax.random.normal(jax.random.key(3), (16, MU.size))


def _run(hook, mask, context=None):
    return ddim_sample(
        gaussian_eps,
        SCHEDULE,
        X_INIT,
        jax.random.key(4),
        num_inference_steps=K,
        clip_sample=False,
        hook=hook,
        hook_mask=mask,
        context=context,
    )


def test_hook_runs_only_at_masked_steps_and_sees_consistent_step_info():
    seen = []

    def record(i, x_in_out, x0, eps, a_prev):
        seen.append((int(i), np.asarray(x_in_out), np.asarray(x0), np.asarray(eps), float(a_prev)))

    def hook(i, chunk, context, step: DDIMStep):
        jax.debug.callback(record, i, chunk, step.x0, step.eps, step.alpha_bar_prev)
        return chunk

    mask = jnp.array([True, False, True, True])
    jax.block_until_ready(jax.jit(_run, static_argnums=0)(hook, mask))
    jax.effects_barrier()
    assert sorted(s[0] for s in seen) == [0, 2, 3]
    for i, chunk, x0, eps, a_prev in seen:
        # chunk is the sample after the step's (eta = 0) DDIM update from x0 and eps.
        np.testing.assert_allclose(
            chunk, np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps, atol=STEP_TOL
        )
        if i == 3:
            assert a_prev == 1.0  # the last step lands on alpha_bar = 1, so chunk == x0
    by_step = {s[0]: s for s in seen}
    # Step 3's input is step 2's output: its x0 is then the exact posterior mean.
    t3 = ddim_timesteps(T, K)[3]
    a = ABAR[t3]
    x_in = by_step[2][1]
    posterior_mean = MU + (x_in - np.sqrt(a) * MU) * np.sqrt(a) * SIGMA**2 / (a * SIGMA**2 + 1 - a)
    np.testing.assert_allclose(by_step[3][2], posterior_mean, atol=STEP_TOL)


def test_hook_zeroing_last_step_gives_zeros_and_masks_do_not_recompile():
    traces = []

    def zero_hook(i, chunk, context, step):
        traces.append(1)  # Python side effect: runs once per trace, not per call
        return jnp.zeros_like(chunk) * context

    run = jax.jit(_run, static_argnums=0)
    scale = jnp.float32(1.0)
    last = run(zero_hook, last_steps_mask(K, 1), context=scale)
    np.testing.assert_array_equal(last, 0.0)
    first = run(zero_hook, jnp.array([True, False, False, False]), context=scale)
    none = run(zero_hook, jnp.zeros(K, bool), context=scale)
    assert len(traces) == 1, "a different hook_mask must not retrace"
    assert not np.allclose(first, 0.0)  # denoising goes on from the zeroed chunk
    np.testing.assert_allclose(none, _run(None, None), atol=STEP_TOL)
    with pytest.raises(ValueError, match="hook_mask"):
        _run(None, last_steps_mask(K, 1))


def test_sampler_vmaps_over_keys_and_inits_with_a_shared_mask():
    def shift_hook(i, chunk, context, step):
        return chunk + context

    keys = jax.random.split(jax.random.key(5), 3)
    inits = jax.random.normal(jax.random.key(6), (3, 2, MU.size))
    mask = last_steps_mask(K, 2)
    batched = jax.jit(
        jax.vmap(
            lambda k, x: ddim_sample(
                gaussian_eps,
                SCHEDULE,
                x,
                k,
                num_inference_steps=K,
                eta=0.5,
                clip_sample=True,
                hook=shift_hook,
                hook_mask=mask,
                context=0.1,
            )
        )
    )(keys, inits)
    for b in range(3):
        one = ddim_sample(
            gaussian_eps,
            SCHEDULE,
            inits[b],
            keys[b],
            num_inference_steps=K,
            eta=0.5,
            clip_sample=True,
            hook=shift_hook,
            hook_mask=mask,
            context=0.1,
        )
        np.testing.assert_allclose(batched[b], one, atol=STEP_TOL)
    # Clipping x0 and then shifting at the last step (alpha_bar_prev = 1, x = x0): <= 1 + 0.1.
    assert float(jnp.max(jnp.abs(batched))) <= 1.1 + STEP_TOL
