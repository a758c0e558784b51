"""Tests of the chunk projection QP against exact references (closed forms, an LDP solver)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import nnls

from dpadapt_jax import projection as proj

TA = 8
BATCH = 4096
NUM_BATCHES = 3  # 12,288 problems through one compiled program

# OSQP runs at tol 1e-5 and the repair pass then removes its residual violation; what is left
# is float32 rounding of cumulative sums of O(1) numbers (~1e-7). The brief asks for 1e-4.
MAX_VIOLATION = 1e-4
# Objective ||nu||^2 (m^2 + rad^2) within 1e-3 relative of the exact optimum ...
OBJ_RTOL = 1e-3
# ... where objectives below (3.2 mm)^2 are compared on this floor instead, i.e. to 1e-8
# absolute: with OSQP's ~1e-5 residual, ||nu||^2 moves by ~2 ||nu|| 1e-5, which exceeds
# 1e-3 ||nu||^2 for corrections below ~2 cm although the solution is right to 1e-5.
OBJ_FLOOR = 1e-5
# Exact windows narrower than this are numerically borderline: their feasible/infeasible
# verdict is not asserted (the float32 problem data round by ~1e-7 * O(1)).
BORDERLINE_GAP = 1e-5
# The float64 reference's own feasibility and KKT residuals (its certificate).
REF_FEAS_TOL = 1e-9
REF_KKT_TOL = 1e-9
# float32 result vs float64 numpy reimplementation of the documented fallback.
FALLBACK_ATOL = 1e-5
# Closed-form single-step clamp vs OSQP + repair (float32, OSQP tol 1e-5).
CLAMP_ATOL = 2e-5


# ---------------------------------------------------------------------------------------------
# Exact numpy references (float64).


def ldp_project(d, lower, upper, a, b):
    """Exact min ||u - d||^2 s.t. lower <= cumsum(u) <= upper, a <= u <= b (one dimension).

    Least-distance programming (Lawson & Hanson, ch. 23): with nu = u - d and the finite rows
    G nu >= h, the NNLS problem min ||E w - f||, w >= 0, E = [G^T; h^T], f = e_last, gives
    nu = -r[:-1] / r[-1] for r = E w - f, and r = 0 iff the rows are infeasible. Returns
    (u, lam, rows) with the multipliers lam >= 0 (nu = G^T lam) as an optimality certificate,
    or None if infeasible.
    """
    ta = d.shape[0]
    if a == b:  # a zero-length range fixes every step (LDP would be degenerate here)
        u = np.full(ta, a)
        cum = np.cumsum(u)
        if np.any(cum < lower - REF_FEAS_TOL) or np.any(cum > upper + REF_FEAS_TOL):
            return None
        return u, None, None
    s = np.tril(np.ones((ta, ta)))
    eye = np.eye(ta)
    g = np.concatenate([s, -s, eye, -eye])
    h = np.concatenate([lower, -upper, np.full(ta, a), np.full(ta, -b)])
    keep = np.isfinite(h)
    g, h = g[keep], h[keep]
    if g.shape[0] == 0:
        return d.copy(), np.zeros(0), (g, h)
    hp = h - g @ d
    e = np.concatenate([g.T, hp[None, :]], axis=0)
    f = np.zeros(ta + 1)
    f[-1] = 1.0
    w, _ = nnls(e, f, maxiter=100 * e.shape[1])
    r = e @ w - f
    if -r[-1] < 1e-12:
        return None
    nu = -r[:ta] / r[-1]
    lam = w / -r[-1]
    return d + nu, lam, (g, hp)


def np_bounds(p, i):
    """Cumulative bounds [4, Ta] of problem i of the numpy batch p (float64)."""
    lower = np.full((4, TA), -np.inf)
    upper = np.full((4, TA), np.inf)
    if p["safety_on"][i] > 0.5:
        lower[0] = p["z_safe"][i] - p["z0"][i]
    for k in range(3):
        if p["rot_on"][i, k] > 0.5:
            lower[k + 1] = p["theta_target"][i, :, k] - p["eps_task"][i]
            upper[k + 1] = p["theta_target"][i, :, k] + p["eps_task"][i]
    return lower, upper


def np_windows(lower, upper, a, b):
    """Backward interval recursion of the module docstring, vectorized: [..., Ta] bounds."""
    lo = np.empty_like(lower)
    hi = np.empty_like(upper)
    lo_next = np.full(lower.shape[:-1], -np.inf)
    hi_next = np.full(lower.shape[:-1], np.inf)
    for j in range(lower.shape[-1] - 1, -1, -1):
        with np.errstate(invalid="ignore"):
            lo_next = np.maximum(lower[..., j], lo_next - b)
            hi_next = np.minimum(upper[..., j], hi_next - a)
        lo[..., j], hi[..., j] = lo_next, hi_next
    gap = np.max(lo - hi, axis=-1)
    gap = np.maximum(gap, np.maximum(lo[..., 0] - b, a - hi[..., 0]))
    return lo, hi, np.maximum(gap, a - b)


def np_repair(proposal, lo, hi, a, b):
    """Forward clamp pass of the module docstring, vectorized over leading dims."""
    cum = np.zeros(proposal.shape[:-1])
    out = np.empty_like(proposal)
    for j in range(proposal.shape[-1]):
        want = cum + proposal[..., j]
        with np.errstate(invalid="ignore"):
            mid = 0.5 * (lo[..., j] + hi[..., j])
        inside = np.clip(want, lo[..., j], hi[..., j])
        target = np.where(lo[..., j] <= hi[..., j], inside, np.where(np.isfinite(mid), mid, want))
        out[..., j] = np.clip(target - cum, a, b)
        cum = cum + out[..., j]
    return out


# ---------------------------------------------------------------------------------------------
# Problem generators (numpy, float32 as the JAX side sees them).

STEP = np.array([0.025, 0.025, 0.025, 0.06, 0.06, 0.06])
SCALE = np.array([0.03, 0.03, 0.03, 0.08, 0.08, 0.08])


def _realistic(rng, n):
    delta = rng.uniform(-1, 1, (n, TA, 6)) * SCALE
    step_lo = -STEP * rng.uniform(0.5, 1.5, (n, 6))
    step_hi = STEP * rng.uniform(0.5, 1.5, (n, 6))
    surface = rng.uniform(0, 0.1, (n, 1)) * np.ones((1, TA))
    edge = rng.integers(0, TA, n)
    platform = rng.choice([0.0, 0.03, 0.09], n)
    surface = surface + platform[:, None] * (np.arange(TA)[None] >= edge[:, None])
    z0 = surface[:, 0] + 0.01 + rng.uniform(-0.01, 0.1, n)
    rate = rng.uniform(-0.06, 0.06, (n, 1, 3))
    theta_target = rate * np.arange(1, TA + 1)[None, :, None] + rng.normal(0, 0.01, (n, TA, 3))
    return dict(
        delta=delta,
        z0=z0,
        z_safe=surface + 0.01,
        safety_on=rng.integers(0, 2, n).astype(float),
        theta_target=theta_target,
        rot_on=rng.integers(0, 2, (n, 3)).astype(float),
        eps_task=rng.uniform(0.01, 0.1, n),
        step_lo=step_lo,
        step_hi=step_hi,
    )


def _through_point(rng, n):
    """Feasible sets whose boundary passes through a known box-feasible chunk u_star.

    The safety bound and one side of each rotation window touch cumsum(u_star) at random
    steps (exactly active constraints, some with eps_task = 0: equalities), and delta is
    pushed outward so that those constraints bind at the optimum.
    """
    p = _realistic(rng, n)
    lo, hi = p["step_lo"], p["step_hi"]
    u_star = rng.uniform(0, 1, (n, TA, 6)) * (hi - lo)[:, None] + lo[:, None]
    cum = np.cumsum(u_star, axis=1)
    touch = rng.uniform(size=(n, TA)) < 0.5
    slack = np.where(touch, 0.0, rng.uniform(0, 0.02, (n, TA)))
    p["z0"] = rng.uniform(0.0, 0.1, n)
    p["z_safe"] = p["z0"][:, None] + cum[:, :, 2] - slack
    eps = np.where(rng.uniform(size=n) < 0.3, 0.0, rng.uniform(0.0, 0.05, n))
    side = rng.choice([-1.0, 1.0], (n, TA, 3))
    p["theta_target"] = cum[:, :, 3:] + side * eps[:, None, None]
    p["eps_task"] = eps
    outward = np.ones((n, TA, 6))
    outward[:, :, 3:] = side  # side +1: the window's lower edge touches, so push down
    p["delta"] = u_star - np.abs(rng.normal(0, 0.02, (n, TA, 6))) * outward
    p["safety_on"] = np.ones(n)
    p["rot_on"] = (rng.uniform(size=(n, 3)) < 0.7).astype(float)
    return p


def _zero_length(rng, n):
    """Zero-length step ranges on random dimensions (step_lo == step_hi)."""
    p = _realistic(rng, n)
    fixed = rng.uniform(size=(n, 6)) < 0.5
    value = rng.uniform(-0.02, 0.02, (n, 6))
    p["step_lo"] = np.where(fixed, value, p["step_lo"])
    p["step_hi"] = np.where(fixed, value, p["step_hi"])
    # Half of them have constraints that the fixed trajectory meets exactly.
    exact = rng.uniform(size=n) < 0.5
    cum = value[:, None, :] * np.arange(1, TA + 1)[None, :, None]
    z_safe = p["z0"][:, None] + cum[:, :, 2] - rng.uniform(0, 0.005, (n, TA)) * ~fixed[:, 2:3]
    p["z_safe"] = np.where(exact[:, None], z_safe, p["z_safe"])
    p["theta_target"] = np.where(exact[:, None, None], cum[:, :, 3:], p["theta_target"])
    return p


def _extreme_scale(rng, n):
    """Huge (x100) or tiny (x1e-6) deltas, finite or infinite boxes."""
    p = _realistic(rng, n)
    scale = rng.choice([100.0, 1e-6], n)
    p["delta"] = p["delta"] * scale[:, None, None]
    open_box = rng.uniform(size=(n, 6)) < 0.3
    p["step_lo"] = np.where(open_box, -np.inf, p["step_lo"])
    p["step_hi"] = np.where(open_box, np.inf, p["step_hi"])
    return p


def _unbounded(rng, n):
    """No step box at all: only the cumulative constraints."""
    p = _realistic(rng, n)
    p["step_lo"] = np.full((n, 6), -np.inf)
    p["step_hi"] = np.full((n, 6), np.inf)
    p["safety_on"] = np.ones(n)
    p["rot_on"] = np.ones((n, 3))
    return p


def _infeasible(rng, n):
    """Unreachable safety heights or rotation windows that outrun the step box."""
    p = _realistic(rng, n)
    margin = rng.uniform(1e-3, 0.05, n)
    j = rng.integers(0, TA, n)
    kind = rng.integers(0, 3, n)  # 0: safety, 1: rotation, 2: both
    reach = p["z0"] + (j + 1) * p["step_hi"][:, 2]
    z_safe = p["z_safe"].copy()
    z_safe[np.arange(n), j] = reach + margin
    use_z = kind != 1
    p["z_safe"] = np.where(use_z[:, None], z_safe, p["z_safe"])
    p["safety_on"] = np.where(use_z, 1.0, p["safety_on"])
    axis = rng.integers(0, 3, n)
    target = p["theta_target"].copy()
    bound = (j + 1) * p["step_hi"][np.arange(n), 3 + axis]
    target[np.arange(n), j, axis] = bound + p["eps_task"] + margin
    use_rot = kind != 0
    p["theta_target"] = np.where(use_rot[:, None, None], target, p["theta_target"])
    rot_on = p["rot_on"].copy()
    rot_on[np.arange(n), axis] = np.where(use_rot, 1.0, rot_on[np.arange(n), axis])
    p["rot_on"] = rot_on
    return p


def _already_feasible(rng, n):
    """delta meets every constraint with slack: the projection must return it unchanged."""
    p = _realistic(rng, n)
    p["delta"] = np.clip(p["delta"], p["step_lo"][:, None] * 0.9, p["step_hi"][:, None] * 0.9)
    cum = np.cumsum(p["delta"], axis=1)
    p["z_safe"] = p["z0"][:, None] + cum[:, :, 2] - rng.uniform(0.001, 0.05, (n, TA))
    p["theta_target"] = (
        cum[:, :, 3:] + rng.uniform(-0.5, 0.5, (n, TA, 3)) * p["eps_task"][:, None, None]
    )
    return p


GENERATORS = (
    _realistic,
    _through_point,
    _zero_length,
    _extreme_scale,
    _unbounded,
    _infeasible,
    _already_feasible,
)


def make_batch(seed: int) -> tuple[dict, np.ndarray]:
    """BATCH problems mixing every generator; returns (numpy float32 arrays, generator id)."""
    rng = np.random.default_rng(seed)
    share = BATCH // len(GENERATORS)
    counts = [share] * (len(GENERATORS) - 1) + [BATCH - share * (len(GENERATORS) - 1)]
    parts = [gen(rng, c) for gen, c in zip(GENERATORS, counts, strict=True)]
    batch = {k: np.concatenate([q[k] for q in parts]).astype(np.float32) for k in parts[0]}
    kind = np.concatenate([np.full(c, i) for i, c in enumerate(counts)])
    return batch, kind


def to_problem(batch: dict) -> proj.ProjectionProblem:
    return proj.ProjectionProblem(**{k: jnp.asarray(v) for k, v in batch.items()})


# ---------------------------------------------------------------------------------------------
# Shared compiled program.

TRACES = {"count": 0}


@functools.cache
def batched_projector():
    settings = proj.default_settings()

    def solve(problem):
        TRACES["count"] += 1
        return proj.project_chunk(problem, settings)

    return jax.jit(jax.vmap(solve))


def check_batch(seed: int) -> dict:
    """Runs one mixed batch and checks every problem against the references."""
    batch, kind = make_batch(seed)
    result = batched_projector()(to_problem(batch))
    actions = np.asarray(result.actions, np.float64)
    stats = jax.tree.map(np.asarray, result.stats)
    p = {k: v.astype(np.float64) for k, v in batch.items()}
    cd = np.array(proj.COUPLED_DIMS)

    lower = np.empty((BATCH, 4, TA))
    upper = np.empty((BATCH, 4, TA))
    for i in range(BATCH):
        lower[i], upper[i] = np_bounds(p, i)
    a, b = p["step_lo"][:, cd], p["step_hi"][:, cd]
    lo, hi, gap = np_windows(lower, upper, a, b)
    free_gap = np.max(p["step_lo"][:, :2] - p["step_hi"][:, :2], axis=-1)
    gap_any = np.maximum(np.max(gap, axis=-1), free_gap)
    clear = np.abs(gap_any) > BORDERLINE_GAP
    feasible = gap_any <= 0

    # Flags agree with the exact interval test (away from the borderline).
    np.testing.assert_array_equal(stats.infeasible[clear], ~feasible[clear])

    # x, y: the closed-form clamp.
    free = np.clip(p["delta"][:, :, :2], p["step_lo"][:, None, :2], p["step_hi"][:, None, :2])
    np.testing.assert_allclose(actions[:, :, :2], free, atol=0, rtol=1e-6)

    # Violation of the returned chunks (independent numpy evaluation).
    cum = np.cumsum(actions[:, :, cd], axis=1).transpose(0, 2, 1)  # [B, 4, Ta]
    with np.errstate(invalid="ignore"):
        viol = np.maximum(np.maximum(lower - cum, cum - upper), 0.0).max(axis=(1, 2))
    box = np.maximum(
        np.maximum(p["step_lo"][:, None] - actions, actions - p["step_hi"][:, None]), 0
    )
    viol = np.maximum(viol, box.max(axis=(1, 2)))
    ok = feasible & clear
    assert viol[ok].max() <= MAX_VIOLATION, viol[ok].max()
    # Borderline problems (feasible to within BORDERLINE_GAP, e.g. a zero-length range whose
    # fixed trajectory touches z_safe exactly) must still come back within MAX_VIOLATION.
    assert viol[~clear].max(initial=0.0) <= MAX_VIOLATION
    np.testing.assert_allclose(stats.max_violation[ok], viol[ok], atol=1e-6)

    # Objective vs the exact LDP reference, per coupled dimension, on feasible problems.
    rel_err = []
    for i in np.flatnonzero(ok):
        for k, dim in enumerate(cd):
            d = p["delta"][i, :, dim]
            ref = ldp_project(d, lower[i, k], upper[i, k], a[i, k], b[i, k])
            assert ref is not None, (i, dim)  # the LDP verdict agrees with the interval test
            u_ref, lam, rows = ref
            nu_ref = u_ref - d
            if lam is not None:
                # The reference certifies itself (KKT): G nu >= h, lam >= 0, nu = G^T lam,
                # complementary slackness.
                g, hp = rows
                assert np.all(g @ nu_ref >= hp - REF_FEAS_TOL)
                assert np.all(lam >= 0)
                np.testing.assert_allclose(g.T @ lam, nu_ref, rtol=0, atol=REF_KKT_TOL)
                assert np.max(np.abs(lam * (g @ nu_ref - hp)), initial=0.0) < REF_KKT_TOL
            obj_ref = np.sum(nu_ref**2)
            obj = np.sum((actions[i, :, dim] - d) ** 2)
            rel_err.append(abs(obj - obj_ref) / max(obj_ref, OBJ_FLOOR))
    rel_err = np.array(rel_err)
    assert rel_err.max() <= OBJ_RTOL, rel_err.max()

    # Infeasible dimensions: the documented fallback (repair of delta), exactly.
    bad = ~feasible & clear
    dims_bad = (gap > BORDERLINE_GAP) & bad[:, None]
    d_all = p["delta"][:, :, cd].transpose(0, 2, 1)
    expected = np_repair(d_all, lo, hi, a, b)
    got = actions[:, :, cd].transpose(0, 2, 1)
    np.testing.assert_allclose(got[dims_bad], expected[dims_bad], atol=FALLBACK_ATOL)
    assert np.all(stats.fallback_used[np.any(dims_bad, axis=-1)])
    # Safety alone: each step's violation is the least any box-feasible chunk can have.
    z_bad = dims_bad[:, 0]
    z = p["z0"][:, None] + np.cumsum(actions[:, :, 2], axis=1)
    least = np.maximum(
        p["z_safe"] - p["z0"][:, None] - np.arange(1, TA + 1) * p["step_hi"][:, 2:3], 0
    )
    np.testing.assert_allclose(
        np.maximum(p["z_safe"] - z, 0)[z_bad], least[z_bad], atol=FALLBACK_ATOL
    )
    # Already-feasible chunks come back unchanged.
    same = kind == GENERATORS.index(_already_feasible)
    np.testing.assert_allclose(actions[same], p["delta"][same], atol=1e-6)
    return dict(
        n=BATCH,
        feasible=int(ok.sum()),
        infeasible=int(bad.sum()),
        borderline=int((~clear).sum()),
        max_rel_err=float(rel_err.max()),
        max_violation=float(viol[ok].max()),
        unconverged=int((~stats.converged).sum()),
        max_iter=int(stats.iterations.max()),
    )


# ---------------------------------------------------------------------------------------------
# Tests.


def test_settings_validation_names_the_field():
    with pytest.raises(ValueError, match="tol"):
        proj.ProjectionSettings(tol=0.0)
    with pytest.raises(ValueError, match="maxiter"):
        proj.ProjectionSettings(maxiter=0)
    with pytest.raises(ValueError, match="eps_safe"):
        proj.ProjectionSettings(eps_safe=-0.01)
    with pytest.raises(ValueError, match="linear_solve"):
        proj.ProjectionSettings(linear_solve="qr")
    assert proj.default_settings() == proj.ProjectionSettings()
    assert proj.default_settings().replace(k_proj=3).k_proj == 3


def test_ldp_reference_on_a_hand_solved_problem():
    # One step, safety needs +0.3, box caps at 0.2: infeasible. Without the cap: nu = 0.3 - 0.1.
    assert ldp_project(np.array([0.1]), np.array([0.3]), np.array([np.inf]), -0.2, 0.2) is None
    u, _, _ = ldp_project(np.array([0.1]), np.array([0.3]), np.array([np.inf]), -1.0, 1.0)
    np.testing.assert_allclose(u, [0.3])
    # Two steps, cumulative lower bound 1 at the end: the correction is split evenly.
    u, _, _ = ldp_project(np.zeros(2), np.array([-np.inf, 1.0]), np.full(2, np.inf), -5, 5)
    np.testing.assert_allclose(u, [0.5, 0.5])


@pytest.mark.parametrize("seed", range(NUM_BATCHES))
def test_matches_exact_reference_on_random_and_adversarial_problems(seed):
    summary = check_batch(seed)
    # Every class is well represented (guards against a generator silently degenerating).
    assert summary["feasible"] > 0.5 * BATCH
    assert summary["infeasible"] > 0.1 * BATCH
    assert summary["borderline"] > 0.02 * BATCH
    print(summary)


def test_batch_compiles_once_and_switching_constraints_does_not_retrace():
    solve = batched_projector()
    problems = proj.random_problems(jax.random.PRNGKey(7), BATCH, TA)
    first = solve(problems)
    toggled = problems.replace(safety_on=1.0 - problems.safety_on, rot_on=1.0 - problems.rot_on)
    second = solve(toggled)
    jax.block_until_ready(second)
    assert TRACES["count"] == 1
    for problem, out in ((problems, first), (toggled, second)):
        assert out.actions.shape == (BATCH, TA, 6)
        ok = ~np.asarray(out.stats.infeasible)
        assert ok.mean() > 0.5
        assert float(jnp.max(out.stats.max_violation[ok])) <= MAX_VIOLATION
        independent = jax.vmap(proj.constraint_violation)(problem, out.actions)
        np.testing.assert_allclose(independent, out.stats.max_violation, atol=1e-7)


def test_single_step_equals_closed_form_clamp():
    rng = np.random.default_rng(11)
    n = 512
    delta = rng.uniform(-0.05, 0.05, (n, 1, 6))
    lo = -rng.uniform(0.0, 0.04, (n, 6))
    hi = rng.uniform(0.0, 0.04, (n, 6))
    z0 = rng.uniform(0.0, 0.05, n)
    z_safe = z0[:, None] + rng.uniform(-0.03, 0.03, (n, 1))
    target = rng.uniform(-0.05, 0.05, (n, 1, 3))
    eps = rng.uniform(0.0, 0.03, n)
    problem = proj.ProjectionProblem(
        delta=jnp.asarray(delta, jnp.float32),
        z0=jnp.asarray(z0, jnp.float32),
        z_safe=jnp.asarray(z_safe, jnp.float32),
        safety_on=jnp.ones(n),
        theta_target=jnp.asarray(target, jnp.float32),
        rot_on=jnp.ones((n, 3)),
        eps_task=jnp.asarray(eps, jnp.float32),
        step_lo=jnp.asarray(lo, jnp.float32),
        step_hi=jnp.asarray(hi, jnp.float32),
    )
    out = jax.jit(jax.vmap(proj.project_chunk))(problem)
    # Closed form: clamp into the constraint interval, then into the box (which wins).
    want = np.clip(delta[:, 0], lo, hi)
    want[:, 2] = np.clip(np.maximum(delta[:, 0, 2], z_safe[:, 0] - z0), lo[:, 2], hi[:, 2])
    rot = np.clip(delta[:, 0, 3:], target[:, 0] - eps[:, None], target[:, 0] + eps[:, None])
    want[:, 3:] = np.clip(rot, lo[:, 3:], hi[:, 3:])
    np.testing.assert_allclose(np.asarray(out.actions[:, 0]), want, atol=CLAMP_ATOL)


# Central differences in float64 on a piecewise-affine map: exact within an active-set region,
# so the step only has to stay inside it; the residual mismatch is OSQP's tol / step.
FD_STEP = 1e-5
GRAD_ATOL = 1e-5
GRAD_TOL_OSQP = 1e-11


def _gradient_problem():
    """A chunk with active safety, rotation and box constraints, strictly complementary."""
    rng = np.random.default_rng(3)
    delta = rng.uniform(-0.02, 0.02, (TA, 6))
    delta[:, 2] = -0.03  # descends into the surface: safety binds over the last steps
    delta[2, 0] = 0.2  # box binds on x at step 2
    theta = 0.04 * np.arange(1, TA + 1)  # roll target ramps faster than delta's roll
    target = np.stack([theta, np.zeros(TA), np.zeros(TA)], axis=-1)
    return delta, target


@pytest.mark.parametrize("path", ["polish", "osqp_implicit"])
def test_gradients_match_central_differences(path):
    # "polish": derivatives of the accepted active-set solve; "osqp_implicit": polish off, so
    # they come from jaxopt's implicit differentiation of OSQP's KKT conditions.
    polish_tol = proj.default_settings().polish_tol if path == "polish" else 0.0
    settings = proj.default_settings().replace(
        tol=GRAD_TOL_OSQP, maxiter=200_000, polish_tol=polish_tol
    )
    delta0, target = _gradient_problem()
    with jax.enable_x64(True):
        weights = jnp.asarray(np.random.default_rng(4).normal(size=(TA, 6)))

        def loss(delta, eps_safe, z_safe_shift):
            problem = proj.make_problem(
                delta,
                z0=0.1,
                surface_z=jnp.zeros(TA) + z_safe_shift,
                eps_safe=eps_safe,
                theta_target=jnp.asarray(target),
                rot_on=jnp.array([1.0, 0.0, 0.0]),
                eps_task=0.01,
                step_lo=jnp.full(6, -0.1),
                step_hi=jnp.full(6, 0.1),
            )
            out = proj.project_chunk(problem, settings)
            return jnp.sum(weights * out.actions), out.stats

        delta = jnp.asarray(delta0)
        eps_safe = jnp.asarray(0.01)
        shift = jnp.asarray(np.linspace(0.0, 0.004, TA))
        value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))
        (_, stats), (g_delta, g_eps, g_shift) = value_and_grad(delta, eps_safe, shift)
        assert bool(stats.converged) and not bool(stats.fallback_used)
        assert int(stats.num_polished_dims) == (4 if path == "polish" else 0)
        assert int(stats.num_active) >= 4  # safety, rotation and box rows bind

        f = jax.jit(lambda dl, e, s: loss(dl, e, s)[0])

        def central(arg, index):
            args = [delta, eps_safe, shift]
            plus = list(args)
            minus = list(args)
            plus[arg] = args[arg].at[index].add(FD_STEP)
            minus[arg] = args[arg].at[index].add(-FD_STEP)
            return (f(*plus) - f(*minus)) / (2 * FD_STEP)

        fd_delta = np.array([[central(0, (j, k)) for k in range(6)] for j in range(TA)]).reshape(
            TA, 6
        )
        np.testing.assert_allclose(g_delta, fd_delta, atol=GRAD_ATOL)
        np.testing.assert_allclose(g_eps, central(1, ()), atol=GRAD_ATOL)
        fd_shift = np.array([central(2, j) for j in range(TA)])
        np.testing.assert_allclose(g_shift, fd_shift, atol=GRAD_ATOL)
        # Not trivially zero: the active safety rows pass eps_safe through.
        assert abs(float(g_eps)) > 1e-3


def test_constraint_penalty_is_a_squared_hinge_with_its_gradient():
    problem = proj.make_problem(
        jnp.zeros((TA, 6)),
        z0=0.055,  # no step sits exactly on a hinge kink (finite differences below)
        surface_z=jnp.linspace(0.0, 0.07, TA),
        eps_safe=0.01,
        theta_target=jnp.full((TA, 3), 0.1),
        rot_on=jnp.array([1.0, 0.0, 0.0]),
        eps_task=0.05,
        step_lo=jnp.full(6, -0.01),
        step_hi=jnp.full(6, 0.01),
    )
    actions = jnp.zeros((TA, 6)).at[0, 1].set(0.03)
    z_gap = np.maximum(np.linspace(0.0, 0.07, TA) + 0.01 - 0.055, 0.0)
    expected = np.sum(z_gap**2) + TA * 0.05**2 + 0.02**2
    value, grad = jax.value_and_grad(proj.constraint_penalty, argnums=1)(problem, actions)
    np.testing.assert_allclose(value, expected, rtol=1e-5)
    fd = (
        proj.constraint_penalty(problem, actions.at[0, 2].add(1e-3))
        - proj.constraint_penalty(problem, actions.at[0, 2].add(-1e-3))
    ) / 2e-3
    np.testing.assert_allclose(grad[0, 2], fd, rtol=1e-3)
    assert float(proj.constraint_penalty(problem, problem.delta.at[:, 3].set(0.1 / TA))) > 0


def test_eig_and_cg_inner_solves_agree():
    problems = proj.random_problems(jax.random.PRNGKey(5), 64, TA)
    results = [
        jax.jit(jax.vmap(lambda p, s=s: proj.project_chunk(p, s)))(problems)
        for s in (proj.default_settings(), proj.default_settings().replace(linear_solve="cg"))
    ]
    np.testing.assert_allclose(results[0].actions, results[1].actions, atol=2e-5)


def test_warm_start_from_own_solution_reproduces_it():
    problems = proj.random_problems(jax.random.PRNGKey(6), 64, TA)
    cold = jax.jit(jax.vmap(proj.project_chunk))(problems)
    warm = jax.jit(jax.vmap(lambda p, w: proj.project_chunk(p, proj.default_settings(), w)))(
        problems, cold.warm_start
    )
    np.testing.assert_allclose(warm.actions, cold.actions, atol=CLAMP_ATOL)
    assert int(jnp.max(warm.stats.iterations)) <= int(jnp.max(cold.stats.iterations))


def test_unconverged_solves_fall_back_to_a_feasible_repair():
    # Two OSQP iterations and no polish: nothing converges, every result is the repair pass
    # of OSQP's iterate, which is feasible (if not optimal).
    settings = proj.default_settings().replace(maxiter=2, polish_tol=0.0)
    problems = proj.random_problems(jax.random.PRNGKey(8), 256, TA)
    out = jax.jit(jax.vmap(lambda p: proj.project_chunk(p, settings)))(problems)
    stuck = ~np.asarray(out.stats.converged)
    assert stuck.mean() > 0.5
    assert np.all(np.asarray(out.stats.fallback_used)[stuck])
    ok = ~np.asarray(out.stats.infeasible)
    assert float(jnp.max(out.stats.max_violation[ok])) <= MAX_VIOLATION


def test_gradients_stay_finite_on_degenerate_problems():
    # Exactly active bounds and zero-length ranges: no derivative exists at some of these
    # points (active-set changes), but a batch's gradient must not turn into nan.
    batch, kind = make_batch(5)
    degenerate = (GENERATORS.index(_through_point), GENERATORS.index(_zero_length))
    pick = np.concatenate([np.flatnonzero(kind == k)[:48] for k in degenerate])
    problems = to_problem({k: v[pick] for k, v in batch.items()})
    weights = jnp.asarray(np.random.default_rng(9).normal(size=(TA, 6)), jnp.float32)

    def loss(problem):
        return jnp.sum(weights * proj.project_chunk(problem).actions)

    # One problem per call: the vmapped version of this gradient intermittently deadlocked
    # XLA's CPU runtime here (jax 0.10.2; the computation never returned, at 0% CPU).
    grad = jax.jit(jax.grad(loss))
    for i in range(len(pick)):
        g = grad(jax.tree.map(lambda x, i=i: x[i], problems))
        for leaf in jax.tree.leaves(g):
            assert np.all(np.isfinite(np.asarray(leaf)))
