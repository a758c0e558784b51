"""Closed-loop evaluation: the benchmark's policies as actors of the one unroll core.

`make_rollout(env, policies, oracle=...)` returns a jitted ``run(params, rngs, configs,
switches, sources=None, contexts=None) -> PolicyRollout`` built on
`envs.unroll.compile_rollout`. At each chunk boundary every policy predicts a chunk with
`dpadapt_jax.constrained.constrained_predict` (its method is the episode's traced
`MethodSwitch`; BC runs with ``method_switch("bc")``), the episode keeps the chunk of its own
source (``sources``) and executes steps To - 1 .. To - 2 + Ta of it; with ``oracle`` the
task's scripted expert overrides every step of its episodes. Under ``vmap`` a per-episode
choice is a select, so one compiled program serves a sweep's every method; the policies must
agree on `MATCHED_FIELDS`. Decided episodes stay frozen and their later chunks add nothing
to the statistics. Parameters, normalizers and the per-gripper context table are arguments
of the program, not constants in it.

Contexts: without ``contexts`` each episode's is gathered by ``configs`` from a table [G]
(`gripper_contexts`) that the task's own facts fill: its grasp width, surfaces, platform
shift and whether it tilts the tool. The grasped flag is set every chunk from the state:
``metrics.lifted``, or the jaws closed on the object (opening inside ``[MISS_RATIO * w, w +
RELEASE_MARGIN]``); it matters only where the platform shift is non-zero.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from dpadapt_jax import adaptation as ad
from dpadapt_jax import constrained, safety
from dpadapt_jax import normalizer as nz
from dpadapt_jax import projection as proj
from dpadapt_jax.config import PolicyConfig
from dpadapt_jax.policy import grasp_params
from dpadapt_jax.vision import frames_from_qpos
from envs.grippers import BASE_GRIPPER, GripperSpec, get_gripper
from envs.tasks import outcomes as oc
from envs.tasks.base import Task
from envs.unroll import Actor, compile_rollout

DEFAULT_MARGIN = 0.02  # m: the fingers' lateral reach around the platform footprint
MATCHED_FIELDS = ("n_obs_steps", "n_action_steps", "horizon", "num_inference_steps", "obs_dim")
# What `make_rollout` can record per step (all of it: trajectory figures, diagnosis).
RECORDS = ("flange_z", "obs", "qpos", "action", "target")


@struct.dataclass
class PolicyRollout:
    """A batch of policy episodes.

    outcome: [B] final outcome codes (undecided -> timeout); length: [B] control steps up to
    and including the deciding one (T = n_chunks * Ta if undecided); stats: `InferenceStats`
    [B] accumulated over the chunks run while the episode was undecided (counts summed,
    violations and penalty maxed); chunks: [B] chunks predicted while undecided;
    flange_z: [B, T] flange height after each step; obs: [B, T, Do] observation and qpos:
    [B, T, nq] MuJoCo positions after each step; actions: [B, T, Da] the executed actions;
    target: [B, T, 3] the controller's flange target after each step: each None unless
    recorded (`make_rollout`'s ``record``; all of them for trajectory figures, videos and
    `benchmarks.tools.diagnose`).
    """

    outcome: jax.Array
    length: jax.Array
    stats: constrained.InferenceStats
    chunks: jax.Array
    flange_z: jax.Array | None
    obs: jax.Array | None = None
    qpos: jax.Array | None = None
    actions: jax.Array | None = None
    target: jax.Array | None = None


def task_surface(env: Task, margin: float = DEFAULT_MARGIN) -> safety.Surface:
    """The task's surfaces (`Task.surface_model`) as traced data, the platform's footprint
    widened by ``margin`` (the open table takes no margin)."""
    model = env.surface_model()
    if model.platform_top is None:
        return safety.make_surface(table_z=model.table_z)
    return safety.make_surface(**dataclasses.asdict(model), margin=margin)


def gripper_contexts(
    env: Task,
    *,
    base: str | GripperSpec = BASE_GRIPPER,
    grasp_width: float | None = None,
    platform_shift: float | None = None,
    surface: safety.Surface | None = None,
    rotation_on: float | None = None,
    eps_safe: float = proj.ProjectionSettings.eps_safe,
) -> constrained.InferenceContext:
    """One `InferenceContext` per gripper of ``env`` (leaves [G]), for `make_rollout`.

    Defaults come from the task: ``env.grasp_width`` (both grasp widths of the width map),
    ``env.platform_shift`` (a 0.22 m pick_place platform is 0.13 m above the demonstrations'
    0.09 m, which the adapting methods subtract after the grasp), `task_surface` and
    ``env.adapts_rotation``.
    """
    base = get_gripper(base)
    shift = env.platform_shift if platform_shift is None else platform_shift
    width = env.grasp_width if grasp_width is None else float(grasp_width)
    surface = task_surface(env) if surface is None else surface
    rotation = float(env.adapts_rotation) if rotation_on is None else rotation_on
    contexts = [
        constrained.make_context(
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


def _check_policies(env: Task, configs: Sequence[PolicyConfig]) -> None:
    first = configs[0]
    for config in configs:
        if config.obs_dim != env.observation_size:
            raise ValueError(
                f"obs dims disagree: env {env.observation_size}, policy {config.obs_dim}"
            )
        for name in MATCHED_FIELDS:
            if getattr(config, name) != getattr(first, name):
                raise ValueError(
                    f"policies disagree on {name}: {getattr(first, name)} and "
                    f"{getattr(config, name)}; one program runs policies with equal {name}"
                )


def policy_actor(
    env: Task,
    configs: Sequence[PolicyConfig],
    *,
    oracle: bool,
    settings: proj.ProjectionSettings,
) -> Actor:
    """The actor of `make_rollout`: the policies of ``configs`` and, with ``oracle``, the
    scripted expert as source ``len(configs)``.

    ``shared`` = (params tuple, normalizers tuple, table [G], grasp width []); ``inputs`` =
    {"switch", "context" (None until `Actor.prepare` gathers it from the table), "source"};
    the carry is (policy key, accumulated `InferenceStats`, chunks run while undecided).
    Without policies (the oracle alone) it plans nothing and acts with the expert.
    """
    configs = tuple(configs)
    n_policies = len(configs)
    selecting = oracle or n_policies > 1
    layout = env.obs_layout
    to, ta = (configs[0].n_obs_steps, configs[0].n_action_steps) if configs else (1, 1)

    # The cameras the policies read (each rendered once a decision, for every policy that
    # reads it); with any, the history keeps each step's MuJoCo positions beside its
    # observation, and a decision renders its To frames from them. A policy with a grasp map
    # has frames of its own (they depend on its GG-CNN's weights): `_frame_key`.
    views = {
        _frame_key(c.vision, j): (j, c.vision)
        for j, c in enumerate(configs)
        if c.vision is not None
    }
    visions = tuple(views)

    def observe(state):
        return state.obs, state.data.qpos

    def render(state, qpos_history, key, params):
        m = env.model_at(state.config)
        frames = {}
        for i, (name, (j, vision)) in enumerate(views.items()):
            k = jax.random.fold_in(key, i)
            grasp = grasp_params(configs[j], params[j])
            frames[name] = frames_from_qpos(vision, m, env.view_data(state), qpos_history, k, grasp)
        return frames

    def prepare(shared, configs_b, inputs):
        if inputs["context"] is not None:
            return inputs
        table = shared[2]
        return {**inputs, "context": jax.tree_util.tree_map(lambda x: x[configs_b], table)}

    def init(shared, inputs, state, key):
        return key, constrained.InferenceStats.zeros(), jnp.int32(0)

    def plan(shared, inputs, state, history, i, carry):
        if not configs:
            return jnp.zeros((ta, env.action_size), jnp.float32), carry
        params, normalizers, _, width = shared
        k_policy, total, n_run = carry
        frames = {}
        if visions:
            history, qpos_history = history
            key_render = jax.random.fold_in(k_policy, _RENDER_STREAM + i)
            frames = render(state, qpos_history, key_render, params)
        source = inputs["source"]
        opening = state.obs[layout.width]
        closed_on = (opening >= oc.MISS_RATIO * width) & (opening <= width + oc.RELEASE_MARGIN)
        grasped = (state.metrics.lifted | closed_on).astype(jnp.float32)
        ctx = inputs["context"].replace(
            grasped=grasped, command_dz=state.ctrl.pos[2] - state.obs[layout.flange_z]
        )
        key = jax.random.fold_in(k_policy, i)
        predictions = [
            constrained.constrained_predict(
                config,
                p,
                nrm,
                history,
                key,
                inputs["switch"],
                ctx,
                layout=layout,
                settings=settings,
                **_scene_inputs(frames, config.vision, j),
            )
            for j, (config, p, nrm) in enumerate(zip(configs, params, normalizers, strict=True))
        ]
        if selecting:  # each episode keeps its own policy's chunk and stats
            pick = jnp.minimum(source, n_policies - 1)
            chunk, stats = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs)[pick], *predictions)
            if oracle:
                zeros = constrained.InferenceStats.zeros()
                scripted = source == n_policies
                stats = jax.tree_util.tree_map(
                    lambda x, zero: jnp.where(scripted, zero, x), stats, zeros
                )
        else:
            (chunk, stats) = predictions[0]
        live = ~state.done
        total = total.merge(stats, live)
        return chunk[to - 1 : to - 1 + ta], (k_policy, total, n_run + live.astype(jnp.int32))

    def act(shared, inputs, state, action):
        if not configs:
            return env.expert(state)
        return jnp.where(inputs["source"] == n_policies, env.expert(state), action)

    return Actor(
        key=("policies", configs, bool(oracle), settings),
        chunk=ta,
        history=to,
        init=init,
        plan=plan,
        act=act if oracle else None,
        split_key=True,
        prepare=prepare,
        observe=observe if visions else None,
    )


# Render keys of decision i come from fold_in(policy key, _RENDER_STREAM + i), a stream apart
# from the DDIM noise keys fold_in(policy key, i) (episodes are far shorter than this).
_RENDER_STREAM = 1 << 20


def _frame_key(vision, j: int):
    """Which rendered frames policy ``j`` reads: those of its vision config, shared by every
    policy with that config, or, with a grasp map, its own."""
    return vision if vision.grasp_map is None else (vision, j)


def _scene_inputs(frames: dict, vision, j: int) -> dict:
    if vision is None:
        return {}
    clouds, ok = frames[_frame_key(vision, j)]
    return {"clouds": clouds, "cloud_ok": ok}


def make_rollout(
    env: Task,
    policies: Sequence[tuple[PolicyConfig, nz.PolicyNormalizer]],
    *,
    oracle: bool = False,
    n_chunks: int | None = None,
    settings: proj.ProjectionSettings | None = None,
    table: constrained.InferenceContext | None = None,
    grasp_width: float | None = None,
    record: Sequence[str] = ("flange_z",),
) -> Callable[..., PolicyRollout]:
    """A jitted ``run(params, rngs [B, 2], configs [B], switches [B], sources=None,
    contexts=None) -> PolicyRollout`` of ``policies`` (and the expert) on ``env``.

    Args:
      env: the task (its G grippers; ``configs`` index them).
      policies: (config, normalizer) pairs; ``params`` of ``run`` is the tuple of their
        parameters, in order. Episode b acts with policy ``sources[b]`` ([B] int32), or, with
        ``oracle``, where ``sources[b] == len(policies)``, with the task's scripted expert
        (from the same reset as the policies'; zero inference stats). With one policy and no
        oracle ``run`` takes no ``sources`` (``run.selecting`` says which). With no policies
        and ``oracle``, every episode is the expert's.
      n_chunks: chunks per episode (default: enough for ``env.max_steps``).
      settings: `ProjectionSettings` (default: the defaults).
      table: per-gripper contexts [G] (default `gripper_contexts(env, grasp_width=...)`),
        gathered by ``configs`` when ``run`` gets no ``contexts``.
      grasp_width: width for the default table and the grasped flag (default the task's).
      record: which per-step fields of `PolicyRollout` to record, from `RECORDS` (the
        flange height by default; all of `RECORDS` for everything: memory grows with B x T).

    ``run.traces()`` counts the program's traces (a retrace is a recompile); method switches
    and contexts are data: swapping them does not retrace.
    """
    policies = tuple(policies)
    oracle = bool(oracle)
    if not policies and not oracle:
        raise ValueError("policies is empty: a rollout needs a policy or the oracle")
    configs_t = tuple(config for config, _ in policies)
    if configs_t:
        _check_policies(env, configs_t)
    selecting = oracle or len(policies) > 1
    settings = proj.ProjectionSettings() if settings is None else settings
    actor = policy_actor(env, configs_t, oracle=oracle, settings=settings)
    n_chunks = math.ceil(env.max_steps / actor.chunk) if n_chunks is None else n_chunks
    width = env.grasp_width if grasp_width is None else float(grasp_width)
    if table is None:
        table = gripper_contexts(env, grasp_width=width, eps_safe=settings.eps_safe)
    n_grippers = len(env.grippers)
    if jax.tree_util.tree_leaves(table)[0].shape[:1] != (n_grippers,):
        raise ValueError(f"table must have a leading axis of G = {n_grippers} grippers")
    normalizers = tuple(normalizer for _, normalizer in policies)
    unknown = sorted(set(record) - set(RECORDS))
    if unknown:
        raise ValueError(f"record={unknown} is unknown: allowed {RECORDS}")
    record = tuple(name for name in RECORDS if name in record)  # one order: one program
    core = compile_rollout(env, actor, n_chunks, record=record, name="policy_rollout")

    def run(params, rngs, configs, switches, sources=None, contexts=None) -> PolicyRollout:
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
        shared = (params, normalizers, table, jnp.float32(width))
        inputs = {"switch": switches, "context": contexts, "source": sources}
        out = core(shared, rngs, configs, inputs)
        _, stats, n_run = out.carry
        trace = out.trace
        return PolicyRollout(
            outcome=out.outcome,
            length=out.length,
            stats=stats,
            chunks=n_run,
            flange_z=trace.get("flange_z"),
            obs=trace.get("obs"),
            qpos=trace.get("qpos"),
            actions=trace.get("action"),
            target=trace.get("target"),
        )

    run.traces = core.traces
    run.n_steps = core.n_steps
    run.selecting = selecting  # whether run takes sources
    run.oracle_source = len(policies) if oracle else None
    return run


def timed(run: Callable, *args) -> tuple[PolicyRollout, float]:
    """(result, wall seconds) of ``run(*args)``, blocking until the outcome is ready."""
    t0 = time.perf_counter()
    out = run(*args)
    jax.block_until_ready(out.outcome)
    return out, time.perf_counter() - t0
