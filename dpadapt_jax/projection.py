"""Projection of an action chunk onto the safety and task constraints (DESIGN.md section 8).

The QP, on one chunk of Ta denormalized flange displacements ``delta`` [Ta, 6] (dx, dy, dz,
droll, dpitch, dyaw; m / rad), in its *cumulative* form:

    min_nu  ||nu||^2                                        nu in R^{Ta x 6}
    s.t.    z0 + sum_{r<=j} (delta + nu)_{r,z}  >=  z_safe_j                    (safety, all j)
            | sum_{r<=j} (delta + nu)_{r,a} - theta_target_{j,a} |  <=  eps_task  (axis a on)
            step_lo  <=  delta_j + nu_j  <=  step_hi                              (all j)

Relation to the paper: its eq. (5)-(6) print constraint j with the single correction
``nu_{t+j}`` added to the cumulative sum, yet Algorithm 1 then adds *every* ``nu_{t+r}`` to
its action, so the position reached after step j is moved by ``sum_{r<=j} nu_{t+r}``, not by
``nu_{t+j}``: the printed constraints would double count. The form above constrains what
Algorithm 1 actually executes.

Pipeline (the problem separates by dimension):

1. x and y only have box bounds: their solution is the clamp of ``delta`` into the box.
2. z, roll, pitch, yaw each have a coupled cumulative problem. An exact interval recursion
   (`_tighten`, below) first decides per dimension whether it is feasible.
3. The four are solved together by one `jaxopt.BoxOSQP` run (variables [4, Ta]; rows
   [4, 2 Ta]: Ta cumulative rows, then Ta step rows), jitted, vmappable, with implicit
   differentiation (BoxOSQP's default; its linear system is solved densely, `_dense_solve`).
   Its inner x-update uses the fixed eigenvectors of the rows (`_CumulativeEigSolve`).
   Constraints switched off are open rows (+-``_BIG``) of the same program, so the on/off
   flags are traced data and switching them never recompiles. The default start is the
   box-only solution with its exact duals, which is already optimal when no cumulative
   constraint binds; `WarmStart` carries an iterate from one solve to the next.
4. Polish (`_polish`, as OSQP's own polish step): the rows OSQP found active are solved as
   equalities; the result is kept only if it passes a KKT test (rows met, multipliers of the
   right sign). It makes the answer exact up to float rounding on most problems.
5. Repair / fallback (`_repair`), on every coupled dimension:

    backward: R_j = [lo_j, hi_j] = [L_j, U_j] intersected with R_{j+1} - [a, b]
              (L, U the cumulative bounds, [a, b] the step box, R_{Ta} = R: the values of
              the cumulative sum after step j from which the later constraints can be met)
    forward:  c_{-1} = 0;  w_j = c_{j-1} + p_j for a proposal p;
              t_j = clip(w_j, lo_j, hi_j), or the midpoint of R_j where R_j is empty;
              u_j = clip(t_j - c_{j-1}, a, b);  c_j = c_{j-1} + u_j.

   ``u`` always satisfies the step box exactly; if the problem is feasible, ``u`` satisfies
   every cumulative constraint, and ``u = p`` whenever ``p`` is feasible. On the solver's
   answer (p = delta + nu) it is a clean-up of the residual violation (~tol, or float
   rounding after the polish). The **fallback** applies it to another proposal:

   - infeasible dimension (some R_j empty, or 0 not in R_0 - [a, b]): p = delta, the
     policy's own chunk, made as feasible as the box allows. For the safety rows this is
     "rise at the box's full rate until z_safe is reachable", so each step's violation is
     the least that any box-feasible chunk can have: max(0, z_safe_j - z0 - (j+1) step_hi_z).
     Rotation windows that are out of reach are approached the same way; where a window
     R_j is empty the target is its midpoint. (OSQP gets the dimension with its cumulative
     rows opened, so that it does not spin to ``maxiter`` and hold up its batch.)
   - non-finite OSQP output: p = delta as well.
   - OSQP not converged within ``maxiter`` and the polish rejected, on a feasible problem:
     p = delta + nu (OSQP's last iterate), so the result is feasible, if not optimal.

   ``ProjectionStats.fallback_used`` / ``num_fallback_dims`` count all three cases.

Derivatives follow the value used: through the polish's active-set solve where it is
accepted (the implicit-function derivative of the active-set KKT system, exact there), through
jaxopt's implicit differentiation of OSQP's KKT conditions elsewhere, and through the clamps
of the repair pass. They are those of a piecewise-affine map: undefined where the active set
changes.

Shapes: Ta action steps; vmap over a leading B for batches.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.flatten_util import ravel_pytree

with warnings.catch_warnings():
    # "JAXopt is no longer maintained": known and accepted (DESIGN.md section 11).
    warnings.simplefilter("ignore", DeprecationWarning)
    from jaxopt import BoxOSQP
    from jaxopt.base import KKTSolution

NUM_DIMS = 6
Z_DIM = 2
ROT_DIMS = (3, 4, 5)  # roll, pitch, yaw
COUPLED_DIMS = (2, 3, 4, 5)  # z + the rotation axes: cumulative constraints, solved by OSQP
FREE_DIMS = (0, 1)  # x, y: box bounds only, closed form
NUM_COUPLED = len(COUPLED_DIMS)
LINEAR_SOLVES = ("eig", "cg")

# Stand-in for an infinite bound inside OSQP (m / rad): its clip and residuals stay finite, and
# the KKT system of the implicit differentiation keeps a non-zero row for an inactive bound.
# Far above any displacement a chunk can hold.
_BIG = 1e4
# Polish: Tikhonov term for dependent active rows (relative to diag(A A^T) >= 1), and the number
# of refinement solves that remove its bias.
_POLISH_REG = 1e-6
_POLISH_REFINE = 3
# Ridge of the implicit-differentiation solve where its KKT matrix is singular (relative to
# its largest entry); used only at degenerate points, where no derivative exists.
_IMPLICIT_RIDGE = 1e-6


def _check(name: str, value: float, low: float, high: float, *, low_open: bool = False):
    ok_low = value > low if low_open else value >= low
    if not (math.isfinite(value) and ok_low and value <= high):
        bracket = "(" if low_open else "["
        raise ValueError(f"{name}={value!r} is out of range: allowed {bracket}{low}, {high}]")


def _check_int(name: str, value: int, low: int, high: int):
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ValueError(f"{name}={value!r} is out of range: allowed integers [{low}, {high}]")


@dataclasses.dataclass(frozen=True)
class ProjectionSettings:
    """Static settings of the projection (hashable: pass as a static argument).

    Attributes:
      tol: OSQP's absolute tolerance on the primal and dual residuals (inf-norm). 1e-5 leaves
        ~1e-5 m of violation before the repair pass (DESIGN.md section 11).
      maxiter: OSQP iteration cap. Under vmap the loop runs until the slowest problem of the
        batch converges, so this bounds the cost of every batch.
      eps_safe: safety margin above the surface (m), for callers that build ``z_safe``.
      eps_task: default rotation task margin (rad) of `make_problem`.
      k_proj: the sampler projects in its last ``k_proj`` DDIM steps.
      active_tol: a constraint with slack <= this (m / rad) counts as active in the stats.
      infeasibility_tol: a problem whose empty cumulative window is narrower than this
        (m / rad) is still treated as feasible (float rounding of degenerate problems).
      rho_start: OSQP's initial ADMM step size.
      check_every: OSQP checks its termination criterion every this many iterations.
      linear_solve: OSQP's inner linear solve: "eig" (exact, from the fixed eigenvectors of
        the cumulative rows; ~2x faster on CPU) or "cg" (jaxopt's conjugate gradient).
      polish_tol: relative tolerance (to 1 + the largest bound / multiplier) of the KKT test
        that accepts the polished active-set solution; 0 disables the polish.
    """

    tol: float = 1e-5
    maxiter: int = 1000
    eps_safe: float = 0.01
    eps_task: float = 0.05
    k_proj: int = 5
    active_tol: float = 1e-4
    infeasibility_tol: float = 1e-6
    rho_start: float = 0.1
    check_every: int = 5
    linear_solve: str = "eig"
    polish_tol: float = 1e-6

    def __post_init__(self):
        _check("tol", self.tol, 0.0, 1e-2, low_open=True)
        _check_int("maxiter", self.maxiter, 1, 1_000_000)
        _check("eps_safe", self.eps_safe, 0.0, 0.1)
        _check("eps_task", self.eps_task, 0.0, math.pi / 2)
        _check_int("k_proj", self.k_proj, 0, 1000)
        _check("active_tol", self.active_tol, 0.0, 1e-2)
        _check("infeasibility_tol", self.infeasibility_tol, 0.0, 1e-3)
        _check("rho_start", self.rho_start, 0.0, 1e6, low_open=True)
        _check_int("check_every", self.check_every, 1, 1000)
        _check("polish_tol", self.polish_tol, 0.0, 1e-2)
        if self.linear_solve not in LINEAR_SOLVES:
            raise ValueError(
                f"linear_solve={self.linear_solve!r} is unknown: allowed {LINEAR_SOLVES}"
            )

    def replace(self, **changes) -> ProjectionSettings:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def default_settings() -> ProjectionSettings:
    """A fresh default `ProjectionSettings`."""
    return ProjectionSettings()


@struct.dataclass
class ProjectionProblem:
    """One chunk's QP data; every leaf is a traced array (batch with a leading B under vmap).

    Attributes:
      delta: [Ta, 6] denormalized flange displacements per step (m, rad).
      z0: [] current fingertip height of the gripper in use (m, world z).
      z_safe: [Ta] lower bound on the fingertip height after step j (m).
      safety_on: [] 1.0 to enforce the safety rows, 0.0 to drop them.
      theta_target: [Ta, 3] target cumulative angle after step j per axis (roll, pitch, yaw).
      rot_on: [3] 1.0 per axis whose rotation rows are enforced.
      eps_task: [] rotation margin (rad), >= 0.
      step_lo: [6] lower bound of each step's corrected displacement (may be -inf).
      step_hi: [6] upper bound (may be +inf); step_lo <= step_hi is expected, and a box with
        step_lo > step_hi is reported infeasible.
    """

    delta: jax.Array
    z0: jax.Array
    z_safe: jax.Array
    safety_on: jax.Array
    theta_target: jax.Array
    rot_on: jax.Array
    eps_task: jax.Array
    step_lo: jax.Array
    step_hi: jax.Array


@struct.dataclass
class WarmStart:
    """OSQP iterate of the coupled dimensions, to start the next solve from.

    Attributes:
      nu: [4, Ta] corrections of z, roll, pitch, yaw.
      dual: [4, 2 Ta] OSQP dual of the rows (cumulative rows first, then step rows).
    """

    nu: jax.Array
    dual: jax.Array


@struct.dataclass
class ProjectionStats:
    """Diagnostics of one projection (all [] arrays; batched under vmap).

    Attributes:
      iterations: OSQP iterations run (int32).
      primal_residual: inf-norm of OSQP's primal residual at exit (m / rad).
      dual_residual: inf-norm of OSQP's dual residual at exit.
      converged: OSQP reached ``tol`` within ``maxiter``.
      max_violation: largest violation of any constraint by the returned chunk (m / rad).
      safety_violation: largest violation of the safety rows (m).
      rotation_violation: largest violation of the rotation rows (rad).
      num_active: number of enforced constraints with slack <= ``active_tol`` (int32).
      infeasible: some dimension has no solution (exact interval test).
      fallback_used: the result of some coupled dimension comes from the fallback.
      num_fallback_dims: how many of the 4 coupled dimensions used it (int32).
      num_polished_dims: how many of the 4 took the polished active-set solution (int32).
    """

    iterations: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    converged: jax.Array
    max_violation: jax.Array
    safety_violation: jax.Array
    rotation_violation: jax.Array
    num_active: jax.Array
    infeasible: jax.Array
    fallback_used: jax.Array
    num_fallback_dims: jax.Array
    num_polished_dims: jax.Array


@struct.dataclass
class ProjectionResult:
    """Output of `project_chunk`.

    Attributes:
      actions: [Ta, 6] corrected displacements ``delta + nu`` (m, rad).
      stats: `ProjectionStats`.
      warm_start: `WarmStart` to pass to the next solve of a similar chunk.
    """

    actions: jax.Array
    stats: ProjectionStats
    warm_start: WarmStart


def make_problem(
    delta: jax.Array,
    *,
    z0: jax.Array | float,
    surface_z: jax.Array | float,
    eps_safe: jax.Array | float = ProjectionSettings.eps_safe,
    safety_on: jax.Array | float = 1.0,
    theta_target: jax.Array | None = None,
    rot_on: jax.Array | None = None,
    eps_task: jax.Array | float = ProjectionSettings.eps_task,
    step_lo: jax.Array | None = None,
    step_hi: jax.Array | None = None,
) -> ProjectionProblem:
    """Builds a `ProjectionProblem` with ``z_safe = surface_z + eps_safe``.

    Args:
      delta: [Ta, 6] denormalized displacements.
      z0: [] fingertip height now (m).
      surface_z: [Ta] or [] surface height under the TCP at each step (m).
      eps_safe: [] safety margin (m); traced, so differentiable.
      safety_on: [] 0/1.
      theta_target: [Ta, 3] cumulative angle targets; zeros if None.
      rot_on: [3] 0/1 per axis; all off if None.
      eps_task: [] rotation margin (rad).
      step_lo, step_hi: [6] step box; unbounded if None.
    """
    delta = jnp.asarray(delta)
    dtype = delta.dtype if jnp.issubdtype(delta.dtype, jnp.floating) else jnp.float32
    delta = delta.astype(dtype)
    ta = delta.shape[0]
    if delta.shape != (ta, NUM_DIMS):
        raise ValueError(f"delta has shape {delta.shape}: expected [Ta, {NUM_DIMS}]")

    def arr(x, shape):
        return jnp.broadcast_to(jnp.asarray(x, dtype), shape)

    if theta_target is None:
        theta_target = jnp.zeros((ta, 3), dtype)
    if rot_on is None:
        rot_on = jnp.zeros((3,), dtype)
    if step_lo is None:
        step_lo = jnp.full((NUM_DIMS,), -jnp.inf, dtype)
    if step_hi is None:
        step_hi = jnp.full((NUM_DIMS,), jnp.inf, dtype)
    return ProjectionProblem(
        delta=delta,
        z0=arr(z0, ()),
        z_safe=arr(surface_z, (ta,)) + arr(eps_safe, ()),
        safety_on=arr(safety_on, ()),
        theta_target=arr(theta_target, (ta, 3)),
        rot_on=arr(rot_on, (3,)),
        eps_task=arr(eps_task, ()),
        step_lo=arr(step_lo, (NUM_DIMS,)),
        step_hi=arr(step_hi, (NUM_DIMS,)),
    )


def cumulative_bounds(problem: ProjectionProblem) -> tuple[jax.Array, jax.Array]:
    """Bounds on the cumulative corrected displacement of z, roll, pitch, yaw.

    Returns:
      (lower, upper), each [4, Ta]: ``lower <= cumsum(delta + nu) <= upper`` along the steps;
      +-inf where a constraint is off.
    """
    inf = jnp.asarray(jnp.inf, problem.delta.dtype)
    safety = problem.safety_on > 0.5
    lower_z = jnp.where(safety, problem.z_safe - problem.z0, -inf)
    upper_z = jnp.full_like(lower_z, inf)
    rot = problem.rot_on[None, :] > 0.5
    lower_rot = jnp.where(rot, problem.theta_target - problem.eps_task, -inf)
    upper_rot = jnp.where(rot, problem.theta_target + problem.eps_task, inf)
    lower = jnp.concatenate([lower_z[None], lower_rot.T], axis=0)
    upper = jnp.concatenate([upper_z[None], upper_rot.T], axis=0)
    return lower, upper


def _tighten(lower, upper, a, b):
    """Exact reachable windows of one dimension's cumulative sum.

    Args:
      lower, upper: [Ta] cumulative bounds; a, b: [] step box.
    Returns:
      lo, hi: [Ta] the windows R_j (see the module docstring); gap: [] > 0 iff infeasible
      (the amount by which the tightest window is empty).
    """

    def body(carry, bounds):
        lo_next, hi_next = carry
        low, up = bounds
        lo = jnp.maximum(low, lo_next - b)
        hi = jnp.minimum(up, hi_next - a)
        return (lo, hi), (lo, hi)

    inf = jnp.asarray(jnp.inf, lower.dtype)
    (lo0, hi0), (lo, hi) = jax.lax.scan(body, (-inf, inf), (lower, upper), reverse=True)
    gap = jnp.max(lo - hi)
    gap = jnp.maximum(gap, jnp.maximum(lo0 - b, a - hi0))  # is 0 (the start) reachable?
    gap = jnp.maximum(gap, a - b)
    return lo, hi, gap


def _repair(proposal, lo, hi, a, b):
    """The forward clamp pass of the module docstring on one dimension.

    Args:
      proposal: [Ta] proposed step displacements; lo, hi: [Ta] windows from `_tighten`;
      a, b: [] step box.
    Returns:
      [Ta] displacements inside the box whose cumulative sums meet the windows where possible.
    """

    def body(cum, xs):
        p, low, high = xs
        want = cum + p
        mid = 0.5 * (low + high)
        target = jnp.where(
            low <= high, jnp.clip(want, low, high), jnp.where(jnp.isfinite(mid), mid, want)
        )
        step = jnp.clip(target - cum, a, b)
        return cum + step, step

    _, steps = jax.lax.scan(body, jnp.zeros((), proposal.dtype), (proposal, lo, hi))
    return steps


def _rows(x: jax.Array) -> jax.Array:
    """OSQP's constraint matrix on [4, Ta] corrections: [cumulative sums, steps], [4, 2 Ta]."""
    return jnp.concatenate([jnp.cumsum(x, axis=-1), x], axis=-1)


def _identity(_, x):
    return x


def _cumulative_matvec(_, x):
    return _rows(x)


class _CumulativeEigSolve:
    """Exact solve of OSQP's inner linear system for the cumulative rows.

    With Q = I and A = [S; I] (S the lower-triangular ones matrix of cumulative sums) the
    system ((1 + sigma) I + rho (S^T S + I)) x = b has the fixed eigenvectors V of
    S^T S + I = V diag(w) V^T, so x = V diag(1 / (1 + sigma + rho w)) V^T b: two small
    matmuls per ADMM iteration instead of a conjugate-gradient loop (which under vmap runs
    to the slowest problem). Same interface as jaxopt's internal OSQP linear solvers.
    """

    def __init__(self, sigma: float):
        self.sigma = sigma

    def init_state(self, init_params, params_Q, params_A, sigma, rho_bar):
        x = init_params  # jaxopt passes the primal x here
        ta = x.shape[-1]
        s = np.tril(np.ones((ta, ta)))
        w, v = np.linalg.eigh(s.T @ s + np.eye(ta))
        return jnp.asarray(rho_bar, x.dtype), jnp.asarray(w, x.dtype), jnp.asarray(v, x.dtype)

    def update_stepsize(self, solver_state, rho_bar):
        _, w, v = solver_state
        return jnp.asarray(rho_bar, w.dtype), w, v

    def run(self, b, osqp_state):
        rho, w, v = osqp_state.solver_state
        coef = 1.0 / (1.0 + self.sigma + rho * w)
        x = (coef * (b @ v)) @ v.T
        return x, osqp_state.solver_state


@dataclasses.dataclass(eq=False)
class _CumulativeBoxOSQP(BoxOSQP):
    """`jaxopt.BoxOSQP` with `_CumulativeEigSolve` as its inner linear solver.

    Only the x-update's linear solve differs; the ADMM iterations, step-size adaptation,
    termination and implicit differentiation are BoxOSQP's own (jaxopt 0.8.5 stores the
    inner solver in ``_eq_qp_solve_impl``; jaxopt is frozen, so this hook stays put).
    """

    def __post_init__(self):
        super().__post_init__()
        self._eq_qp_solve_impl = _CumulativeEigSolve(self.sigma)


def _polish(nu, z, y, row_lo, row_hi, settings: ProjectionSettings):
    """Exact solution on the active set that OSQP identified (as OSQP's own "polish" step).

    Rows at a bound of OSQP's ``z`` with a dual of the matching sign are taken as equalities
    ``A_act nu = t``; then ``nu = A_act^T lam`` with ``(A_act A_act^T) lam = t`` (regularized
    for dependent rows, plus refinement steps). The result is accepted only if it is a KKT
    point: every row met to ``polish_tol`` and every multiplier of the right sign.

    Args:
      nu: [4, Ta] OSQP's primal; z, y: [4, 2 Ta] its row values and duals; row_lo, row_hi:
      [4, 2 Ta] row bounds.
    Returns:
      (nu_polish [4, Ta], accepted [4] bool).
    """
    ta = nu.shape[-1]
    s = np.tril(np.ones((ta, ta)))
    a_np = np.concatenate([s, np.eye(ta)])  # [2 Ta, Ta]
    a_mat = jnp.asarray(a_np, nu.dtype)
    gram = jnp.asarray(a_np @ a_np.T, nu.dtype)
    at_lower = (z <= row_lo) & (y < 0)
    at_upper = (z >= row_hi) & (y > 0)
    mask = (at_lower | at_upper).astype(nu.dtype)
    target = jnp.where(at_lower, row_lo, row_hi) * mask
    eye = jnp.eye(2 * ta, dtype=nu.dtype)
    system = mask[..., :, None] * gram * mask[..., None, :]
    system = system + eye * (1.0 - mask[..., None, :]) + eye * (_POLISH_REG * mask[..., None, :])
    lam = jnp.zeros_like(target)
    for _ in range(_POLISH_REFINE):
        residual = target - mask * ((lam * mask) @ gram)
        lam = lam + jnp.linalg.solve(system, residual[..., None])[..., 0]
    nu_p = (lam * mask) @ a_mat
    rows = _rows(nu_p)
    scale = 1.0 + jnp.max(jnp.abs(target), axis=-1)
    violation = jnp.max(jnp.maximum(row_lo - rows, rows - row_hi), axis=-1)
    signed = jnp.where(at_lower, lam, -lam)
    equality = row_lo >= row_hi  # a zero-length range: either sign of multiplier is fine
    wrong_sign = jnp.max(jnp.where((mask > 0) & ~equality, -signed, 0.0), axis=-1)
    lam_scale = 1.0 + jnp.max(jnp.abs(lam), axis=-1)
    accepted = (violation <= settings.polish_tol * scale) & (
        wrong_sign <= settings.polish_tol * lam_scale
    )
    accepted = accepted & jnp.all(jnp.isfinite(nu_p), axis=-1) & (settings.polish_tol > 0)
    return nu_p, accepted


def _dense_solve(matvec, b):
    """Solves the implicit-differentiation system densely (LU of the materialized matrix).

    One dimension's OSQP KKT system has 9 Ta unknowns (72 for Ta = 8). jaxopt's default
    normal-equation CG (tol 1e-5) was measured 2.5e-2 off central differences on a problem
    with four active rows; this solve matches them to ~1e-9 (float64).
    """
    flat, unravel = ravel_pytree(b)

    def flat_matvec(v):
        return ravel_pytree(matvec(unravel(v)))[0]

    matrix = jax.jacfwd(flat_matvec)(jnp.zeros_like(flat))
    solution = jnp.linalg.solve(matrix, flat)
    # A degenerate active set (a bound met with a zero multiplier) makes the matrix singular
    # and LU returns nan; the derivative does not exist there, so take the ridge-regularized
    # solution instead. A zero right-hand side (this branch's cotangent when the polish was
    # used) gets the zero solution.
    ridge = _IMPLICIT_RIDGE * (1.0 + jnp.max(jnp.abs(matrix)))
    eye = jnp.eye(flat.shape[0], dtype=flat.dtype)
    regularized = jnp.linalg.solve(matrix + ridge * eye, flat)
    solution = jnp.where(jnp.all(jnp.isfinite(solution)), solution, regularized)
    return unravel(jnp.where(jnp.any(flat != 0), solution, 0.0))


def _osqp_solver(settings: ProjectionSettings) -> BoxOSQP:
    # BoxOSQP differentiates implicitly by default (implicit_diff=True); infeasibility checks
    # are off under jit, which is why `_tighten` decides feasibility exactly instead.
    cls = _CumulativeBoxOSQP if settings.linear_solve == "eig" else BoxOSQP
    return cls(
        implicit_diff_solve=_dense_solve,
        matvec_Q=_identity,
        matvec_A=_cumulative_matvec,
        tol=settings.tol,
        maxiter=settings.maxiter,
        rho_start=settings.rho_start,
        termination_check_frequency=settings.check_every,
    )


def project_chunk(
    problem: ProjectionProblem,
    settings: ProjectionSettings = ProjectionSettings(),  # noqa: B008 (frozen, hashable)
    warm_start: WarmStart | None = None,
) -> ProjectionResult:
    """Projects one chunk onto its constraints (the cumulative QP of the module docstring).

    Pure and traceable: jit with ``settings`` static, vmap over a leading B of ``problem``
    (and ``warm_start``). Differentiable w.r.t. every leaf of ``problem`` (implicit
    differentiation through OSQP, plain autodiff through the clamps and the repair pass).

    Args:
      problem: `ProjectionProblem` with delta [Ta, 6].
      settings: `ProjectionSettings`.
      warm_start: OSQP start for the coupled dimensions; if None, the box-only solution
        (the clamp of delta into the step box, with its exact duals), which is already optimal
        when no cumulative constraint binds.
    Returns:
      `ProjectionResult` with actions [Ta, 6].
    """
    delta = problem.delta
    d = delta[:, COUPLED_DIMS].T  # [4, Ta]
    a = problem.step_lo[jnp.array(COUPLED_DIMS)]
    b = problem.step_hi[jnp.array(COUPLED_DIMS)]
    lower, upper = cumulative_bounds(problem)
    lo, hi, gap = jax.vmap(_tighten)(lower, upper, a, b)
    infeasible_dim = gap > settings.infeasibility_tol  # [4]

    # OSQP rows (bounds on nu); an infeasible dimension gets its cumulative rows opened.
    cum_d = jnp.cumsum(d, axis=-1)
    open_rows = infeasible_dim[:, None]
    row_lo = jnp.concatenate(
        [jnp.where(open_rows, -_BIG, lower - cum_d), jnp.broadcast_to(a[:, None], d.shape) - d],
        axis=-1,
    )
    row_hi = jnp.concatenate(
        [jnp.where(open_rows, _BIG, upper - cum_d), jnp.broadcast_to(b[:, None], d.shape) - d],
        axis=-1,
    )
    row_lo = jnp.clip(row_lo, -_BIG, _BIG)
    row_hi = jnp.clip(row_hi, -_BIG, _BIG)

    if warm_start is None:
        nu0 = jnp.clip(d, a[:, None], b[:, None]) - d
        dual0 = jnp.concatenate([jnp.zeros_like(d), -nu0], axis=-1)
    else:
        nu0, dual0 = warm_start.nu, warm_start.dual
    nu0 = jax.lax.stop_gradient(nu0)
    dual0 = jax.lax.stop_gradient(dual0)
    init = KKTSolution(
        primal=(nu0, jnp.clip(_rows(nu0), row_lo, row_hi)),
        dual_eq=dual0,
        dual_ineq=(jax.nn.relu(dual0), jax.nn.relu(-dual0)),
    )
    solver = _osqp_solver(settings)

    sol, state = solver.run(
        init, params_obj=(None, jnp.zeros_like(d)), params_eq=None, params_ineq=(row_lo, row_hi)
    )
    nu_osqp = sol.primal[0]
    converged = jnp.broadcast_to(state.status == BoxOSQP.SOLVED, (NUM_COUPLED,))
    nu_polish, polished = _polish(nu_osqp, sol.primal[1], sol.dual_eq, row_lo, row_hi, settings)
    # Derivatives follow the value used: the active-set solve's where the polish is accepted
    # (exact there), OSQP's implicit differentiation elsewhere.
    nu = jnp.where(polished[:, None], nu_polish, nu_osqp)
    finite_dim = jnp.all(jnp.isfinite(nu), axis=-1)
    nu = jnp.where(finite_dim[:, None], nu, 0.0)

    from_delta = infeasible_dim | ~finite_dim
    proposal = jnp.where(from_delta[:, None], d, d + nu)
    coupled = jax.vmap(_repair)(proposal, lo, hi, a, b)  # [4, Ta]
    fallback_dim = from_delta | (~converged & ~polished)

    actions = jnp.clip(delta, problem.step_lo, problem.step_hi)  # x, y: closed form
    actions = actions.at[:, COUPLED_DIMS].set(coupled.T)

    free = jnp.array(FREE_DIMS)
    free_infeasible = jnp.any(problem.step_lo[free] > problem.step_hi[free])
    slack = constraint_slacks(problem, actions)
    stats = ProjectionStats(
        iterations=jnp.max(state.iter_num).astype(jnp.int32),
        primal_residual=jnp.max(jnp.abs(state.primal_residuals)),
        dual_residual=jnp.max(jnp.abs(state.dual_residuals)),
        converged=jnp.all(converged),
        max_violation=slack.max_violation(),
        safety_violation=_violation(slack.safety, slack.safety_on),
        rotation_violation=_violation(slack.rotation, slack.rotation_on),
        num_active=slack.num_active(settings.active_tol),
        infeasible=jnp.any(infeasible_dim) | free_infeasible,
        fallback_used=jnp.any(fallback_dim),
        num_fallback_dims=jnp.sum(fallback_dim).astype(jnp.int32),
        num_polished_dims=jnp.sum(polished & ~from_delta).astype(jnp.int32),
    )
    warm = WarmStart(nu=jax.lax.stop_gradient(nu), dual=jax.lax.stop_gradient(sol.dual_eq))
    return ProjectionResult(actions=actions, stats=stats, warm_start=warm)


@struct.dataclass
class ConstraintSlacks:
    """Slack of every constraint of a chunk (>= 0 where met), with its on-mask.

    Attributes:
      safety: [Ta] fingertip height minus z_safe (m); safety_on: [Ta] bool.
      rotation: [Ta, 3, 2] distance inside the (lower, upper) rotation bounds (rad);
        rotation_on: [Ta, 3, 2] bool.
      box: [Ta, 6, 2] distance inside (step_lo, step_hi); box_on: [Ta, 6, 2] bool (finite).
    """

    safety: jax.Array
    safety_on: jax.Array
    rotation: jax.Array
    rotation_on: jax.Array
    box: jax.Array
    box_on: jax.Array

    def max_violation(self) -> jax.Array:
        """[] largest violation over all enforced constraints (m / rad)."""
        return jnp.maximum(
            jnp.maximum(
                _violation(self.safety, self.safety_on), _violation(self.rotation, self.rotation_on)
            ),
            _violation(self.box, self.box_on),
        )

    def num_active(self, active_tol: float) -> jax.Array:
        """[] int32 number of enforced constraints with slack <= active_tol."""
        count = 0
        for s, on in (
            (self.safety, self.safety_on),
            (self.rotation, self.rotation_on),
            (self.box, self.box_on),
        ):
            count = count + jnp.sum(on & (s <= active_tol))
        return jnp.asarray(count, jnp.int32)

    def penalty(self) -> jax.Array:
        """[] sum of squared hinges of the enforced constraints."""
        total = 0.0
        for s, on in (
            (self.safety, self.safety_on),
            (self.rotation, self.rotation_on),
            (self.box, self.box_on),
        ):
            total = total + jnp.sum(jnp.where(on, jax.nn.relu(-s) ** 2, 0.0))
        return total


def _violation(slack, on):
    return jnp.max(jnp.where(on, jax.nn.relu(-slack), 0.0), initial=0.0)


def constraint_slacks(problem: ProjectionProblem, actions: jax.Array) -> ConstraintSlacks:
    """Slacks of ``problem``'s constraints at a candidate chunk ``actions`` [Ta, 6]."""
    ta = actions.shape[0]
    cum = jnp.cumsum(actions, axis=0)  # [Ta, 6]
    inf = jnp.asarray(jnp.inf, actions.dtype)  # slack of a constraint that is off
    safety_on = jnp.broadcast_to(problem.safety_on > 0.5, (ta,))
    safety = jnp.where(safety_on, problem.z0 + cum[:, Z_DIM] - problem.z_safe, inf)
    rot_on = jnp.broadcast_to((problem.rot_on > 0.5)[None, :, None], (ta, 3, 2))
    err = cum[:, jnp.array(ROT_DIMS)] - problem.theta_target  # [Ta, 3]
    rotation = jnp.stack([problem.eps_task + err, problem.eps_task - err], axis=-1)
    rotation = jnp.where(rot_on, rotation, inf)
    box_on = jnp.stack(
        [
            jnp.broadcast_to(jnp.isfinite(problem.step_lo), (ta, NUM_DIMS)),
            jnp.broadcast_to(jnp.isfinite(problem.step_hi), (ta, NUM_DIMS)),
        ],
        axis=-1,
    )
    box = jnp.stack([actions - problem.step_lo, problem.step_hi - actions], axis=-1)
    box = jnp.where(box_on, box, inf)
    return ConstraintSlacks(
        safety=safety,
        safety_on=safety_on,
        rotation=rotation,
        rotation_on=rot_on,
        box=box,
        box_on=box_on,
    )


def constraint_violation(problem: ProjectionProblem, actions: jax.Array) -> jax.Array:
    """[] largest violation of ``problem``'s constraints by ``actions`` [Ta, 6] (m / rad)."""
    return constraint_slacks(problem, actions).max_violation()


def constraint_penalty(problem: ProjectionProblem, actions: jax.Array) -> jax.Array:
    """[] smooth penalty of the same constraints, for gradient guidance (``dp_guided``).

    The sum over the enforced constraints of ``relu(-slack)^2`` (a squared hinge: zero and
    flat where a constraint holds, continuously differentiable everywhere). Units mix m^2
    and rad^2, as the QP's objective does. ``problem.delta`` is not used: the penalty is
    evaluated at ``actions`` [Ta, 6].
    """
    return constraint_slacks(problem, actions).penalty()


def random_problems(key: jax.Array, batch: int, ta: int = 8) -> ProjectionProblem:
    """A batch [B] of plausible chunks near a surface, for benchmarks and smoke tests.

    Fingertip 0-8 cm above z_safe, per-step displacements up to 3 cm / 0.08 rad with a box of
    2.5 cm / 0.06 rad, rotation targets a random ramp, each constraint on with probability 1/2.
    """
    keys = jax.random.split(key, 8)
    delta = jax.random.uniform(keys[0], (batch, ta, NUM_DIMS), minval=-1.0, maxval=1.0)
    delta = delta * jnp.array([0.03, 0.03, 0.03, 0.08, 0.08, 0.08])
    surface = jax.random.uniform(keys[1], (batch, 1), maxval=0.1) * jnp.ones((1, ta))
    z0 = surface[:, 0] + 0.01 + jax.random.uniform(keys[2], (batch,), maxval=0.08)
    rate = jax.random.uniform(keys[3], (batch, 1, 3), minval=-0.05, maxval=0.05)
    theta_target = rate * jnp.arange(1, ta + 1, dtype=jnp.float32)[None, :, None]
    step = jnp.array([0.025, 0.025, 0.025, 0.06, 0.06, 0.06])
    return jax.vmap(
        lambda dl, s, z, tt, so, ro: make_problem(
            dl,
            z0=z,
            surface_z=s,
            safety_on=so,
            theta_target=tt,
            rot_on=ro,
            step_lo=-step,
            step_hi=step,
        )
    )(
        delta,
        surface,
        z0,
        theta_target,
        jax.random.bernoulli(keys[4], 0.5, (batch,)).astype(jnp.float32),
        jax.random.bernoulli(keys[5], 0.5, (batch, 3)).astype(jnp.float32),
    )
