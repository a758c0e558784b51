"""Closed-loop policy rollouts: whole episodes of a diffusion policy in one compiled program.

`make_policy_rollout(env, policy_config, normalizer, n_chunks=..., layout=...)` returns a
jitted ``run(params, rngs, configs, switches, contexts=None) -> PolicyRollout``. Per episode
(batched over [B] with `envs.batching.batched`): reset on gripper ``configs[b]``, keep a
To-step observation history (initialised by repeating the reset observation), then a
``lax.scan`` over ``n_chunks`` chunks: `dpadapt_jax.methods.constrained_predict` with the
episode's `MethodSwitch` and `InferenceContext`, its Ta executed actions (steps To - 1 ..
To - 2 + Ta of the chunk) through ``env.step`` in an inner ``lax.scan``, and the history
updated with the last To observations. Decided episodes stay frozen (``env.step``), and
their later chunks add nothing to the statistics.

Method switches and contexts are traced data: one compiled program serves every diffusion
method, gripper and calibration of one (env signature, policy config, n_chunks, layout,
settings, record_z). A BC policy (``policy_config.kind == "bc"``) runs in the same loop with
``method_switch("bc")``. `make_mixed_rollout` puts several policies (a diffusion policy and a
BC policy) and the task's scripted expert in one program, each episode acting with its own
source (``sources``): a sweep's every method compiles once. Programs are cached like
`envs.tasks.rollout`'s; the normalizers and the per-gripper context table are arguments of
the program, not constants baked into it.

Contexts: without ``contexts`` each episode's is gathered by ``configs`` from a table [G]
precomputed in Python (`gripper_contexts`): `adaptation.adaptation_params(base, env.grippers[g])`
with both grasp widths equal to the object's width, the fingertip offset of gripper g, the
task's surface (table at z = 0 and its platform, if any) and ``safety_on = 1``.

Grasped flag (documented choice): each chunk sets ``context.grasped`` from the latest state:
``metrics.lifted`` (latched: held `LIFT_MIN` above its start), or the measured jaw opening
inside ``[MISS_RATIO * w, w + RELEASE_MARGIN]`` for object width w (the jaws closed on the
object but not yet lifted). It only matters where ``platform_shift`` is non-zero.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dpadapt_jax import adaptation as ad
from dpadapt_jax import methods as me
from dpadapt_jax import normalizer as nz
from dpadapt_jax import projection as proj
from dpadapt_jax.config import PolicyConfig
from envs.batching import batched
from envs.grippers import BASE_GRIPPER, GripperSpec, get_gripper
from envs.tasks import outcomes as oc
from envs.tasks.base import OBS_FLANGE_Z, OBS_WIDTH, Task

_PROGRAMS: dict[tuple, Callable] = {}
_MAX_PROGRAMS = 8
DEFAULT_MARGIN = 0.02  # m: the fingers' lateral reach around the platform footprint


@struct.dataclass
class PolicyRollout:
    """A batch of policy episodes.

    outcome: [B] final outcome codes (undecided -> timeout); length: [B] control steps up to
    and including the deciding one (T = n_chunks * Ta if undecided); stats: `InferenceStats`
    [B] accumulated over the chunks run while the episode was undecided (counts summed,
    violations and penalty maxed); chunks: [B] chunks predicted while undecided;
    flange_z: [B, T] flange height after each step, or None (``record_z=False``);
    obs: [B, T, Do] observation and qpos: [B, T, nq] MuJoCo positions after each step,
    actions: [B, T, Da] the executed actions and target: [B, T, 3] the controller's flange
    target after each step, or None (``record_full=True`` records them, for trajectory
    figures, videos and `benchmarks.diagnose`).
    """

    outcome: jax.Array
    length: jax.Array
    stats: me.InferenceStats
    chunks: jax.Array
    flange_z: jax.Array | None
    obs: jax.Array | None = None
    qpos: jax.Array | None = None
    actions: jax.Array | None = None
    target: jax.Array | None = None


_MAXED = ("qp_max_violation", "final_violation", "final_safety_violation", "final_penalty")


def episode_keys_split(rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(reset key, policy key) of an episode key: how every policy episode uses its key.

    Scripted episodes that should start where the policies' do (the oracle row, figures,
    the CPU references) reset with the first half.
    """
    k_reset, k_policy = jax.random.split(rng)
    return k_reset, k_policy


def accumulate_stats(total: me.InferenceStats, new: me.InferenceStats, on) -> me.InferenceStats:
    """``total`` plus one chunk's ``new`` stats where ``on``: counts add, the rest max."""
    out = {}
    for name in total.__dataclass_fields__:
        a, b = getattr(total, name), getattr(new, name)
        merged = jnp.maximum(a, b) if name in _MAXED else a + b
        out[name] = jnp.where(on, merged, a)
    return me.InferenceStats(**out)


def _zero_stats() -> me.InferenceStats:
    i, f = jnp.int32(0), jnp.float32(0.0)
    return me.InferenceStats(i, i, i, i, f, i, i, i, i, f, f, f)


def object_width(env: Task) -> float:
    """Width across the jaws of what the task grasps (m): the object, or pour's grip post."""
    from envs.tasks.pick_place import OBJECT_FACTS
    from envs.tasks.pour import POST_WIDTH

    if env.name == "pour":
        return POST_WIDTH
    obj = getattr(env.config, "object", None)
    if env.name in ("pick_place", "push") and obj in OBJECT_FACTS:
        return float(OBJECT_FACTS[obj][2])
    raise ValueError(
        f"no default grasp width for task {env.name!r}: pass grasp_width= to make_policy_rollout"
    )


def task_surface(env: Task, margin: float = DEFAULT_MARGIN) -> me.Surface:
    """The table (z = 0) and the task's platform (if its config has ``platform_h``)."""
    from envs.props import PLATFORM_HALF

    cfg = env.config
    height = getattr(cfg, "platform_h", None)
    if height is None:
        return me.make_surface()
    center = getattr(cfg, "platform_xy", None) or cfg.object_xy  # pour: under the teapot
    return me.make_surface(
        platform_top=height, platform_center=center, platform_half=PLATFORM_HALF, margin=margin
    )


def task_platform_shift(env: Task) -> float:
    """The task-requirement shift h of DESIGN section 7 (paper case 3): how much higher the
    pick_place platform of ``env`` is than the demonstrations' (the task's default config,
    which `benchmarks.collect` records). 0 for push and pour."""
    if env.name != "pick_place":
        return 0.0
    return float(env.config.platform_h - type(env.config)().platform_h)


def gripper_contexts(
    env: Task,
    *,
    base: str | GripperSpec = BASE_GRIPPER,
    grasp_width: float | None = None,
    platform_shift: float | None = None,
    surface: me.Surface | None = None,
    rotation_on: float | None = None,
    eps_safe: float = proj.ProjectionSettings.eps_safe,
) -> me.InferenceContext:
    """One `InferenceContext` per gripper of ``env`` (leaves [G]), for `make_policy_rollout`.

    ``platform_shift`` defaults to `task_platform_shift(env)`: a 0.22 m platform is 0.13 m above
    the demonstrations' 0.09 m, which the adapting methods subtract after the grasp.
    """
    base = get_gripper(base)
    shift = task_platform_shift(env) if platform_shift is None else platform_shift
    width = object_width(env) if grasp_width is None else float(grasp_width)
    surface = task_surface(env) if surface is None else surface
    rotation = float(env.has_cup) if rotation_on is None else rotation_on
    contexts = [
        me.make_context(
            ad.adaptation_params(
                base,
                g,
                grasp_width_base=width,
                grasp_width_new=width,
                platform_shift=shift,
            ),
            fingertip_offset=g.fingertip_offset,
            surface=surface,
            rotation_on=rotation,
            eps_safe=eps_safe,
        )
        for g in env.grippers
    ]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *contexts)


def make_policy_rollout(
    env: Task,
    policy_config: PolicyConfig,
    normalizer: nz.PolicyNormalizer,
    *,
    n_chunks: int,
    layout: me.ObsLayout,
    settings: proj.ProjectionSettings | None = None,
    table: me.InferenceContext | None = None,
    grasp_width: float | None = None,
    record_z: bool = True,
    record_full: bool = False,
) -> Callable[..., PolicyRollout]:
    """A jitted ``run(params, rngs [B, 2], configs [B], switches [B], contexts=None)``.

    Args:
      env: the task (its G grippers; ``configs`` index them).
      policy_config: the policy's config (diffusion, or bc: one forward pass per chunk, run
        with the ``bc`` switch, i.e. no adaptation and no steps); normalizer: its normalizer.
      n_chunks: chunks per episode (T = n_chunks * Ta control steps).
      layout: `ObsLayout` of ``env``'s observations.
      settings: `ProjectionSettings` (default: the defaults).
      table: per-gripper contexts [G] (default `gripper_contexts(env, grasp_width=...)`),
        gathered by ``configs`` when ``run`` gets no ``contexts``.
      grasp_width: object width for the default table and the grasped flag (default: the
        task object's, `object_width`).
      record_z: also return the flange z trajectory [B, T].
      record_full: also return the observations [B, T, Do], qpos [B, T, nq], actions
        [B, T, Da] and controller targets [B, T, 3] of every step (memory grows with B x T;
        meant for a few episodes).

    ``run`` returns a `PolicyRollout`; ``run.traces()`` counts how often the program was
    traced (a retrace means a recompile). Method switches / contexts are data: swapping
    them does not retrace.
    """
    mixed = make_mixed_rollout(
        env,
        [(policy_config, normalizer)],
        n_chunks=n_chunks,
        layout=layout,
        settings=settings,
        table=table,
        grasp_width=grasp_width,
        record_z=record_z,
        record_full=record_full,
    )

    def run(params, rngs, configs, switches, contexts=None) -> PolicyRollout:
        return mixed((params,), rngs, configs, switches, contexts=contexts)

    run.traces = mixed.traces
    run.n_steps = mixed.n_steps
    return run


MATCHED_FIELDS = ("n_obs_steps", "n_action_steps", "horizon", "num_inference_steps", "obs_dim")


def make_mixed_rollout(
    env: Task,
    policies: Sequence[tuple[PolicyConfig, nz.PolicyNormalizer]],
    *,
    oracle: bool = False,
    n_chunks: int,
    layout: me.ObsLayout,
    settings: proj.ProjectionSettings | None = None,
    table: me.InferenceContext | None = None,
    grasp_width: float | None = None,
    record_z: bool = True,
    record_full: bool = False,
) -> Callable[..., PolicyRollout]:
    """`make_policy_rollout` for several policies, and the scripted expert, in one program.

    A jitted ``run(params, rngs, configs, switches, sources=None, contexts=None)``: ``params``
    is a tuple of the ``policies``' parameters, in order; episode b acts with policy
    ``sources[b]`` ([B] int32), or, with ``oracle``, where ``sources[b] == len(policies)``,
    with the task's scripted expert (``env.expert`` at every step, from the same reset as the
    policies', as `envs.tasks.rollout.make_scripted_rollout` runs it; its episodes report zero
    inference stats). Every episode evaluates every policy and the expert and keeps its own
    (under ``vmap`` a per-episode choice is a select), so one compiled program serves a whole
    sweep: a diffusion policy's methods (``switches``), a BC policy (``method_switch("bc")``)
    and the oracle. The policies must agree on `MATCHED_FIELDS`. With one policy and no
    oracle, ``sources`` is None and the program is `make_policy_rollout`'s;
    ``run.selecting`` says whether ``run`` takes ``sources``.
    """
    if not (isinstance(n_chunks, int) and n_chunks >= 1):
        raise ValueError(f"n_chunks={n_chunks!r}: allowed integers >= 1")
    policies = tuple(policies)
    if not policies:
        raise ValueError("policies is empty: a rollout needs at least one policy")
    first = policies[0][0]
    for config, _ in policies:
        if layout.obs_dim != env.observation_size or config.obs_dim != env.observation_size:
            raise ValueError(
                f"obs dims disagree: env {env.observation_size}, layout {layout.obs_dim}, "
                f"policy {config.obs_dim}"
            )
        for name in MATCHED_FIELDS:
            if getattr(config, name) != getattr(first, name):
                raise ValueError(
                    f"policies disagree on {name}: {getattr(first, name)} and "
                    f"{getattr(config, name)}; one program runs policies with equal {name}"
                )
    oracle = bool(oracle)
    selecting = oracle or len(policies) > 1
    settings = proj.ProjectionSettings() if settings is None else settings
    width = object_width(env) if grasp_width is None else float(grasp_width)
    if table is None:
        table = gripper_contexts(env, grasp_width=width, eps_safe=settings.eps_safe)
    n_grippers = len(env.grippers)
    if jax.tree_util.tree_leaves(table)[0].shape[:1] != (n_grippers,):
        raise ValueError(f"table must have a leading axis of G = {n_grippers} grippers")
    configs_t = tuple(config for config, _ in policies)
    normalizers = tuple(normalizer for _, normalizer in policies)
    core = _program(env, configs_t, oracle, n_chunks, layout, settings, record_z, record_full)

    def inputs(params, rngs, configs, switches, sources, contexts):
        if not (isinstance(params, tuple) and len(params) == len(policies)):
            raise ValueError(f"params must be a tuple of {len(policies)} policies' parameters")
        configs = jnp.asarray(configs, jnp.int32)
        batch = configs.shape[0]
        if rngs.shape[0] != batch or switches.adapt.shape != (batch,):
            raise ValueError(
                f"rngs {rngs.shape}, configs {configs.shape} and switches.adapt "
                f"{switches.adapt.shape} must share the batch size"
            )
        if selecting:
            if sources is None or jnp.shape(sources) != (batch,):
                raise ValueError(f"sources must have shape ({batch},): one per episode")
            sources = jnp.asarray(sources, jnp.int32)
        elif sources is not None:
            raise ValueError("sources: one policy without the oracle takes none")
        return (
            params,
            normalizers,
            table,
            jnp.float32(width),
            rngs,
            configs,
            switches,
            contexts,
            sources,
        )

    def run(params, rngs, configs, switches, sources=None, contexts=None) -> PolicyRollout:
        return core(*inputs(params, rngs, configs, switches, sources, contexts))

    run.traces = core.traces
    run.n_steps = n_chunks * first.n_action_steps
    run.selecting = selecting  # whether run takes sources
    run.oracle_source = len(policies) if oracle else None
    return run


def _program(env, configs, oracle, n_chunks, layout, settings, record_z, record_full):
    key = (env.signature, configs, oracle, n_chunks, layout, settings, record_z, record_full)
    if key in _PROGRAMS:
        return _PROGRAMS[key]
    to, ta = configs[0].n_obs_steps, configs[0].n_action_steps
    n_steps = n_chunks * ta
    n_policies = len(configs)
    selecting = oracle or n_policies > 1
    count = [0]

    def episode(params, normalizers, width, rng, config_index, switch, context, source):
        k_reset, k_policy = episode_keys_split(rng)
        state = env.reset(k_reset, config_index)
        history = jnp.repeat(state.obs[None], to, axis=0)
        scripted = (source == n_policies) if oracle else None

        def chunk_body(carry, i):
            state, history, total, n_run = carry
            opening = state.obs[OBS_WIDTH]
            closed_on = (opening >= oc.MISS_RATIO * width) & (opening <= width + oc.RELEASE_MARGIN)
            grasped = (state.metrics.lifted | closed_on).astype(jnp.float32)
            ctx = context.replace(
                grasped=grasped, command_dz=state.ctrl.pos[2] - state.obs[OBS_FLANGE_Z]
            )
            key = jax.random.fold_in(k_policy, i)
            predictions = [
                me.constrained_predict(
                    config, p, nrm, history, key, switch, ctx, layout=layout, settings=settings
                )
                for config, p, nrm in zip(configs, params, normalizers, strict=True)
            ]
            if selecting:  # each episode keeps its own policy's chunk and stats
                pick = jnp.minimum(source, n_policies - 1)
                chunk, stats = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs)[pick], *predictions)
                if oracle:
                    stats = jax.tree_util.tree_map(
                        lambda x, zero: jnp.where(scripted, zero, x), stats, _zero_stats()
                    )
            else:
                (chunk, stats) = predictions[0]
            live = ~state.done
            total = accumulate_stats(total, stats, live)
            actions = chunk[to - 1 : to - 1 + ta]

            def step_body(s, a):
                if oracle:
                    a = jnp.where(scripted, env.expert(s), a)
                s = env.step(s, a)
                full = (s.data.qpos, a, s.ctrl.pos) if record_full else None
                return s, (s.obs, s.obs[OBS_FLANGE_Z], full)

            state, (obs, z, full) = jax.lax.scan(step_body, state, actions)
            history = jnp.concatenate([history, obs])[-to:]
            kept = (z, obs, full) if record_full else (z, None, None)
            return (state, history, total, n_run + live.astype(jnp.int32)), kept

        init = (state, history, _zero_stats(), jnp.int32(0))
        (final, _, total, n_run), (z, obs, full) = jax.lax.scan(
            chunk_body, init, jnp.arange(n_chunks)
        )
        done = final.metrics.done_step

        qpos, executed, target = full if record_full else (None, None, None)

        def steps(x):  # [n_chunks, Ta, ...] -> [T, ...]
            return x.reshape(n_steps, *x.shape[2:]) if record_full else None

        return PolicyRollout(
            outcome=oc.classify(final.metrics.outcome),
            length=jnp.where(done >= 0, done + 1, n_steps).astype(jnp.int32),
            stats=total,
            chunks=n_run,
            flange_z=z.reshape(n_steps) if record_z else None,
            obs=steps(obs),
            qpos=steps(qpos),
            actions=steps(executed),
            target=steps(target),
        )

    def policy_rollout(
        params, normalizers, table, width, rngs, configs, switches, contexts, sources
    ):
        count[0] += 1
        if contexts is None:
            contexts = jax.tree_util.tree_map(lambda x: x[configs], table)
        source_axis = 0 if selecting else None
        return batched(episode, in_axes=(None, None, None, 0, 0, 0, 0, source_axis))(
            params, normalizers, width, rngs, configs, switches, contexts, sources
        )

    jitted = jax.jit(policy_rollout)  # the name XLA's compile logs and events carry

    def core(*args):
        return jitted(*args)

    core.traces = lambda: count[0]
    if len(_PROGRAMS) >= _MAX_PROGRAMS:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    _PROGRAMS[key] = core
    return core


def mixed_batch(methods: Sequence[str], num_inference_steps: int, **kwargs: Any) -> me.MethodSwitch:
    """[B] switches of the named diffusion methods (one per episode)."""
    return me.stack_switches([me.method_switch(m, num_inference_steps, **kwargs) for m in methods])


def timed(run: Callable, *args) -> tuple[PolicyRollout, float]:
    """(result, wall seconds) of ``run(*args)``, blocking until the outcome is ready."""
    t0 = time.perf_counter()
    out = run(*args)
    jax.block_until_ready(out.outcome)
    return out, time.perf_counter() - t0
