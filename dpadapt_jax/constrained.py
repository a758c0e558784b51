"""The paper's constrained DDIM (Algorithm 1): one observation history -> one action chunk.

`constrained_predict` runs, for one episode and one `MethodSwitch`:

1. the observation map (`dpadapt_jax.adaptation.adapt_observation`, every row of the
   history, with `effective_params`: the identity where the method does not adapt);
2. the normalizer and the DDIM sampler (`dpadapt_jax.policy.sample_normalized_chunk`) with
   one stateful hook (`_constraint_hook`): at the steps of ``project_mask`` the executed part
   of the chunk is projected by the safety QP (`dpadapt_jax.safety.safety_problem`,
   `dpadapt_jax.projection.project_chunk`), at the steps of ``guide_mask`` it takes one
   `dpadapt_jax.safety.guidance_step`; the rest of the chunk and the width are kept;
3. the map back to the new robot (`dpadapt_jax.adaptation.unadapt_chunk`).

The QP carries no rotation rows: the chunk stays in the policy's frame during DDIM and the
adapted tilt is produced exactly by the map back (docs/design.md section 8). `InferenceStats`
reports the clamps, the solver's statistics and the returned chunk's constraint violation;
the hook's state is an `InferenceStats` too, so the counters are defined once.

Shapes: K DDIM steps, H horizon, To / Ta observation / executed steps, Do / Da observation /
action dims (Da = 7).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpadapt_jax import adaptation as ad
from dpadapt_jax import interface, safety
from dpadapt_jax import normalizer as nz
from dpadapt_jax import projection as proj
from dpadapt_jax.config import PolicyConfig
from dpadapt_jax.diffusion import DDIMStep
from dpadapt_jax.interface import Policy
from dpadapt_jax.methods import MethodSwitch
from dpadapt_jax.policy import (
    FlaxBC,
    as_policy,
    checked_chunk,
    condition_of,
    executed_actions,
    sample_normalized_chunk,
)
from dpadapt_jax.safety import DISPLACEMENT_DIMS
from envs.grippers import BASE_GRIPPER, get_gripper
from envs.tasks.layout import ObsLayout


@struct.dataclass
class InferenceContext:
    """What `constrained_predict` knows of the episode besides the observations (traced).

    Attributes:
      adaptation: `AdaptationParams` of (base, new) gripper: the offline calibration.
      fingertip_offset: [] flange -> fingertip distance of the new gripper (m), its true
        geometry (used by the projection whether or not the method adapts).
      surface: `Surface`.
      grasped: [] 0/1, after the grasp (the platform shift applies; the caller decides).
      safety_on: [] 0/1, enforce the safety rows.
      rotation_on: [] 0/1, map the tool tilt (pour).
      eps_safe: [] safety margin above the surface (m).
      command_dz: [] the controller's target flange height minus the measured one (m): the
        actions are increments of the target, so the QP's paths start there (0 when the
        caller does not know the target; the rollout sets it every chunk).
    """

    adaptation: ad.AdaptationParams
    fingertip_offset: jax.Array
    surface: safety.Surface
    grasped: jax.Array
    safety_on: jax.Array
    rotation_on: jax.Array
    eps_safe: jax.Array
    command_dz: jax.Array

    def safety_problem(
        self,
        executed: jax.Array,
        obs_now: jax.Array,
        normalizer: nz.PolicyNormalizer,
        layout: ObsLayout = ObsLayout(),  # noqa: B008 (frozen, hashable)
    ) -> proj.ProjectionProblem:
        """`dpadapt_jax.safety.safety_problem` of ``executed`` [Ta, Da] in this context."""
        return safety.safety_problem(
            executed,
            obs_now,
            normalizer,
            surface=self.surface,
            fingertip_offset=self.fingertip_offset,
            eps_safe=self.eps_safe,
            safety_on=self.safety_on,
            command_dz=self.command_dz,
            layout=layout,
        )


def make_context(
    adaptation: ad.AdaptationParams,
    *,
    fingertip_offset: float | jax.Array,
    surface: safety.Surface,
    grasped: float | jax.Array = 0.0,
    safety_on: float | jax.Array = 1.0,
    rotation_on: float | jax.Array = 0.0,
    eps_safe: float | jax.Array = proj.ProjectionSettings.eps_safe,
    command_dz: float | jax.Array = 0.0,
) -> InferenceContext:
    """An `InferenceContext` with float32 leaves."""

    def f32(x):
        return jnp.asarray(x, jnp.float32)

    return InferenceContext(
        adaptation=adaptation,
        fingertip_offset=f32(fingertip_offset),
        surface=surface,
        grasped=f32(grasped),
        safety_on=f32(safety_on),
        rotation_on=f32(rotation_on),
        eps_safe=f32(eps_safe),
        command_dz=f32(command_dz),
    )


# Fields of `InferenceStats` that `merge` maxes (the others are counts and add).
_MAXED = ("qp_max_violation", "final_violation", "final_safety_violation", "final_penalty")


@struct.dataclass
class InferenceStats:
    """Diagnostics of one `constrained_predict` call (all [] arrays; [B] under vmap).

    Attributes:
      obs_clamps: arcsin clamps of the observation tilt map, over the history (int32).
      action_clamps: arcsin clamps of the action tilt procedure (int32).
      num_projections: DDIM steps that projected (int32).
      qp_iterations: OSQP iterations summed over them (int32).
      qp_max_violation: largest `ProjectionStats.max_violation` of them (m / rad).
      qp_infeasible: projections whose problem was infeasible (int32).
      qp_fallbacks: projections that used the documented fallback (int32).
      qp_not_converged: projections where OSQP stopped at ``maxiter`` (int32).
      num_guidance_steps: DDIM steps that took a guidance step (int32).
      final_violation: largest constraint violation (safety rows and action box) of the
        returned chunk's executed steps, measured for every method (m / rad).
      final_safety_violation: the safety rows' share of it (m).
      final_penalty: `constraint_penalty` of the returned executed steps.
    """

    obs_clamps: jax.Array
    action_clamps: jax.Array
    num_projections: jax.Array
    qp_iterations: jax.Array
    qp_max_violation: jax.Array
    qp_infeasible: jax.Array
    qp_fallbacks: jax.Array
    qp_not_converged: jax.Array
    num_guidance_steps: jax.Array
    final_violation: jax.Array
    final_safety_violation: jax.Array
    final_penalty: jax.Array

    @classmethod
    def zeros(cls) -> InferenceStats:
        """All counts 0 (int32) and all violations / penalties 0.0 (float32)."""
        i, f = jnp.int32(0), jnp.float32(0.0)
        return cls(i, i, i, i, f, i, i, i, i, f, f, f)

    def merge(self, new: InferenceStats, on) -> InferenceStats:
        """``self`` plus another call's ``new`` stats where ``on``: counts add, the rest max."""
        out = {}
        for name in self.__dataclass_fields__:
            a, b = getattr(self, name), getattr(new, name)
            merged = jnp.maximum(a, b) if name in _MAXED else a + b
            out[name] = jnp.where(on, merged, a)
        return InferenceStats(**out)

    def add_projection(self, s: proj.ProjectionStats) -> InferenceStats:
        """One more projection with solver statistics ``s``."""

        def count(flag):
            return flag.astype(jnp.int32)

        return self.replace(
            num_projections=self.num_projections + 1,
            qp_iterations=self.qp_iterations + s.iterations,
            qp_max_violation=jnp.maximum(self.qp_max_violation, s.max_violation),
            qp_infeasible=self.qp_infeasible + count(s.infeasible),
            qp_fallbacks=self.qp_fallbacks + count(s.fallback_used),
            qp_not_converged=self.qp_not_converged + count(~s.converged),
        )


def _write_executed(config: PolicyConfig, x: jax.Array, executed_norm: jax.Array) -> jax.Array:
    """x [H, Da] with the displacement dims of its executed steps replaced."""
    start = config.n_obs_steps - 1
    rows = slice(start, start + config.n_action_steps)
    return x.at[rows, :DISPLACEMENT_DIMS].set(executed_norm[:, :DISPLACEMENT_DIMS])


def _constraint_hook(config, normalizer, obs_now, context, switch, layout, settings):
    """The stateful DDIM hook: projection and/or guidance of the executed steps.

    Its state is an `InferenceStats`; it updates the projection and guidance counters only.
    """

    def problem_at(x):
        executed = executed_actions(config, nz.unnormalize(normalizer.action, x))
        return executed, context.safety_problem(executed, obs_now, normalizer, layout)

    def project(operand):
        x, state = operand
        executed, problem = problem_at(x)
        result = proj.project_chunk(problem, settings)
        executed = executed.at[:, :DISPLACEMENT_DIMS].set(result.actions)
        x = _write_executed(config, x, nz.normalize(normalizer.action, executed))
        return x, state.add_projection(result.stats)

    def guide(operand):
        x, state = operand
        executed, problem = problem_at(x)
        delta, _ = safety.guidance_step(
            problem, executed[:, :DISPLACEMENT_DIMS], switch.guide_scale
        )
        executed = executed.at[:, :DISPLACEMENT_DIMS].set(delta)
        x = _write_executed(config, x, nz.normalize(normalizer.action, executed))
        return x, state.replace(num_guidance_steps=state.num_guidance_steps + 1)

    def hook(i, x, _context, _step: DDIMStep, state):
        def keep(operand):
            return operand

        operand = jax.lax.cond(switch.project_mask[i], project, keep, (x, state))
        return jax.lax.cond(switch.guide_mask[i], guide, keep, operand)

    return hook


def _project_once(config, chunk, normalizer, obs_now, context, switch, layout, settings):
    """A level-1 policy's chunk (data units) with its executed steps projected where the
    switch's final step projects; (chunk, `InferenceStats`)."""

    def project(chunk):
        executed = executed_actions(config, chunk)
        problem = context.safety_problem(executed, obs_now, normalizer, layout)
        result = proj.project_chunk(problem, settings)
        start = config.n_obs_steps - 1
        rows = slice(start, start + config.n_action_steps)
        chunk = chunk.at[rows, :DISPLACEMENT_DIMS].set(result.actions)
        return chunk, InferenceStats.zeros().add_projection(result.stats)

    def keep(chunk):
        return chunk, InferenceStats.zeros()

    return jax.lax.cond(switch.project_mask[-1], project, keep, chunk)


def constrained_predict(
    config: PolicyConfig | Policy,
    params: Any,
    normalizer: nz.PolicyNormalizer,
    obs_history: jax.Array,
    key: jax.Array,
    switch: MethodSwitch,
    context: InferenceContext,
    *,
    layout: ObsLayout = ObsLayout(),  # noqa: B008 (frozen, hashable)
    settings: proj.ProjectionSettings = proj.ProjectionSettings(),  # noqa: B008
    clouds: jax.Array | None = None,
    cloud_ok: jax.Array | None = None,
) -> tuple[jax.Array, InferenceStats]:
    """Algorithm 1: adapted observations -> constrained DDIM -> actions for the new robot.

    Pure and traceable; jit with ``config``, ``layout`` and ``settings`` static, e.g.
    ``jax.jit(constrained_predict, static_argnums=0, static_argnames=("layout",
    "settings"))``; vmap over (obs_history, key, switch, context) with ``in_axes=(None, None,
    None, 0, 0, 0, 0)``. A batched switch lets every element run its own method in one
    program; then, as ``lax.cond`` under vmap becomes a select, the QP and the guidance are
    evaluated at every step for every element (the cost of ``dp_ap_all``) and kept where
    masked. An unbatched switch (``in_axes`` None) skips them at unmasked steps, and another
    switch value still reuses the compiled program.

    Args:
      config: the policy: a shipped `PolicyConfig` (``kind`` "diffusion" or "bc") or any
        `dpadapt_jax.interface.Policy`. A level-2 policy (a denoiser) runs every switch; a
        level-1 one (an actor) is called once on the adapted history, and its executed steps
        are projected once, as the final DDIM step is, where ``project_mask[-1]`` is set
        (``dp_ap_posthoc``); its guide mask is ignored. The shipped BC is never projected
        (its rows have no projection; a batched switch would evaluate the QP regardless).
      params: the network's parameters; normalizer: the policy's.
      obs_history: [To, Do] *measured* observations of the new robot, oldest first.
      key: PRNG key of the DDIM noise.
      switch: `MethodSwitch` [K masks].
      context: `InferenceContext`.
      layout: `ObsLayout` of the observations; settings: `ProjectionSettings`.
      clouds, cloud_ok: a point-cloud policy's frames [To, N, C] and [To, N] (the robot
        state it reads is adapted as the state policies' is; the picture is not).

    Returns:
      (actions [H, Da] in data units for the new robot, `InferenceStats`).
    """
    config = policy = as_policy(config)
    expected = (config.n_obs_steps, config.obs_dim)
    if obs_history.shape != expected:
        raise ValueError(f"obs_history has shape {obs_history.shape}, expected {expected}")
    if layout.obs_dim != config.obs_dim:
        raise ValueError(f"layout.obs_dim={layout.obs_dim} but config.obs_dim={config.obs_dim}")
    if config.action_dim != ad.ACTION_DIM:
        raise ValueError(f"config.action_dim={config.action_dim}: expected {ad.ACTION_DIM}")
    steps = config.num_inference_steps
    for name in ("project_mask", "guide_mask"):
        shape = getattr(switch, name).shape
        if shape != (steps,):
            raise ValueError(f"switch.{name} has shape {shape}, expected ({steps},)")

    params_eff = ad.effective_params(context.adaptation, switch.adapt)
    obs_in, obs_clamps = jax.vmap(ad.adapt_observation, in_axes=(0, None, None, None, None))(
        obs_history, params_eff, context.grasped, context.rotation_on, layout
    )
    obs_now = obs_history[-1]

    if policy.level == "act":
        context_in = context.replace(adaptation=params_eff)
        chunk = checked_chunk(policy, policy.chunk(params, normalizer, obs_in, key, context_in))
        if isinstance(policy, FlaxBC):  # the shipped BC: no projection (its rows have none)
            state = InferenceStats.zeros()
        else:
            chunk, state = _project_once(
                config, chunk, normalizer, obs_now, context, switch, layout, settings
            )
    else:
        obs_norm = nz.normalize(normalizer.obs, obs_in)
        obs_cond = condition_of(policy, params, obs_norm, clouds, cloud_ok)
        hook = _constraint_hook(config, normalizer, obs_now, context, switch, layout, settings)
        chunk_n, state = sample_normalized_chunk(
            policy,
            params,
            obs_cond,
            key,
            hook=hook,
            hook_mask=switch.project_mask | switch.guide_mask,
            hook_state=InferenceStats.zeros(),
        )
        chunk = nz.unnormalize(normalizer.action, checked_chunk(policy, chunk_n))

    executed = executed_actions(config, chunk)[:, :DISPLACEMENT_DIMS]
    final = context.safety_problem(executed_actions(config, chunk), obs_now, normalizer, layout)
    slacks = proj.constraint_slacks(final, executed)

    actions, action_clamps = ad.unadapt_chunk(
        config, chunk, ad.observation_tilt(obs_now, layout), params_eff, context.rotation_on
    )
    stats = state.replace(
        obs_clamps=jnp.sum(obs_clamps).astype(jnp.int32),
        action_clamps=action_clamps,
        final_violation=slacks.max_violation(),
        final_safety_violation=jnp.max(
            jnp.where(slacks.safety_on, jax.nn.relu(-slacks.safety), 0.0), initial=0.0
        ),
        final_penalty=slacks.penalty(),
    )
    return actions, stats


def check_bundle(bundle: Any, *, obs_dim: int, what: str = "policy") -> interface.PolicyBundle:
    """ValueError naming ``what`` unless ``bundle`` is a `PolicyBundle` whose policy fits a
    task of ``obs_dim`` observations and, traced with ``jax.eval_shape`` through
    `constrained_predict` (nothing is compiled or run), returns a
    float32 chunk [H, Da]. Returns the bundle."""
    if not isinstance(bundle, interface.PolicyBundle):
        raise ValueError(
            f"{what}: the factory returned {type(bundle).__name__}, not a PolicyBundle"
        )
    policy = bundle.policy
    if not isinstance(policy, Policy) or getattr(policy, "level", None) not in interface.LEVELS:
        raise ValueError(
            f"{what}: bundle.policy is {type(policy).__name__}: allowed an ActPolicy, a "
            "DenoisingPolicy or another Policy of level 'act' or 'denoise'"
        )
    if policy.obs_dim != obs_dim:
        raise ValueError(
            f"{what}: spec.obs_dim={policy.obs_dim} is out of range: the task's observations "
            f"have {obs_dim} dims"
        )
    if policy.action_dim != ad.ACTION_DIM:
        raise ValueError(
            f"{what}: spec.action_dim={policy.action_dim} is out of range: allowed "
            f"{ad.ACTION_DIM} (flange displacement, tilt increments, opening)"
        )
    norm = bundle.normalizer
    if not isinstance(norm, nz.PolicyNormalizer):
        raise ValueError(
            f"{what}: bundle.normalizer is {type(norm).__name__}, not a PolicyNormalizer"
        )
    for part, dim in (("obs", obs_dim), ("action", ad.ACTION_DIM)):
        for end in ("low", "high"):
            shape = np.shape(getattr(getattr(norm, part), end))
            if shape != (dim,):
                raise ValueError(
                    f"{what}: normalizer.{part}.{end} has shape {shape}, expected ({dim},)"
                )
    steps = policy.num_inference_steps
    switch = MethodSwitch(
        adapt=jnp.float32(1.0),
        project_mask=jnp.zeros((steps,), bool).at[-1].set(True),
        guide_mask=jnp.zeros((steps,), bool),
        guide_scale=jnp.float32(1.0),
    )
    base = get_gripper(BASE_GRIPPER)
    context = make_context(
        ad.adaptation_params(
            base, base, grasp_width_base=base.max_opening / 2, grasp_width_new=base.max_opening / 2
        ),
        fingertip_offset=base.fingertip_offset,
        surface=safety.make_surface(table_z=0.0),
    )
    obs = jnp.zeros((policy.n_obs_steps, obs_dim), jnp.float32)
    scene = {}
    if policy.vision is not None:
        v = policy.vision
        scene = {
            "clouds": jnp.zeros((policy.n_obs_steps, v.cloud.n_points, v.point_dim), jnp.float32),
            "cloud_ok": jnp.ones((policy.n_obs_steps, v.cloud.n_points), bool),
        }

    def predict(params, normalizer):
        return constrained_predict(
            policy, params, normalizer, obs, jax.random.key(0), switch, context, **scene
        )

    try:
        jax.eval_shape(predict, bundle.params, norm)
    except Exception as e:  # the user's code: name it and what it raised, in one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise ValueError(
            f"{what}: tracing one prediction failed: {type(e).__name__}: {first}"
        ) from e
    return bundle
