"""The one unroll core: episodes as a ``lax.scan`` of `Task.step` driven by an actor.

As Brax's ``generate_unroll``, with one level more for action chunks. An episode is
``n_chunks`` decisions; at each, ``actor.plan`` sees the state and the last To observations
and returns Ta actions (a diffusion policy's executed steps, BC's, a replayed slice), and an
inner scan runs them through ``actor.act`` (a per-step override from the state, such as the
scripted expert) and `Task.step`. Besides the state an actor reads ``shared`` (one pytree for
the whole batch: parameters, normalizers, tables) and its episode's ``inputs`` (a pytree
with a leading [B]); its carry holds what it accumulates (statistics). All of them are traced,
so swapping methods, grippers or weights never recompiles.

`compile_rollout` holds the project's one program cache: programs are keyed by the
environment's signature, the actor's static key and the unroll's sizes, so equal requests
share one compiled program. The scripted expert (the oracle row, demonstrations) and the
open-loop replay are the actor of `scripted_actor`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Hashable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.batching import batched
from envs.tasks import outcomes as oc
from envs.tasks.base import ACTION_SIZE, Task
from envs.tasks.state import State

# What a rollout can record at every control step (each [B, T, ...] in `Unroll.trace`):
# the observation before the action and after the step, the action executed, the flange
# height after the step, MuJoCo positions after the step, the controller's flange target,
# and MuJoCo positions and velocities before the action (the state the observation before
# it was made from: datasets keep it, so that any camera can be rendered from them later).
RECORDABLE = (
    "obs_before",
    "action",
    "obs",
    "flange_z",
    "qpos",
    "target",
    "qpos_before",
    "qvel_before",
)
_MAX_PROGRAMS = 8  # compiled programs kept (30-60 s each to compile on CPU)
_PROGRAMS: dict[tuple, Callable] = {}


@dataclasses.dataclass(frozen=True, eq=False)
class Actor:
    """How the episodes of one program act.

    Attributes:
      key: hashable identity of the actor's static structure (with the environment's
        signature and the unroll's sizes it names the compiled program).
      chunk: Ta, actions per decision; history: To, observations a decision sees (the reset
        observation repeated at the start).
      init: ``(shared, inputs, state, key) -> carry`` at the episode's start; ``key`` is the
        actor's own episode key (see ``split_key``).
      plan: ``(shared, inputs, state, history, i, carry) -> (actions [Ta, Da], carry)`` at
        decision ``i``; ``history`` holds the last To frames of ``observe`` (each leaf
        [To, ...]; the observations [To, Do] by default).
      act: ``(shared, inputs, state, action [Da]) -> action`` at every step, or None (the
        planned action as it is).
      split_key: reset with the first half of ``jax.random.split(rng)`` and give the actor
        the second (the policies' episodes); else reset with ``rng`` itself.
      prepare: ``(shared, configs [B], inputs) -> inputs`` once per batch inside the
        program, before the episodes are mapped (e.g. gather per-gripper tables), or None.
      observe: ``state -> frame`` (a pytree) kept for the history at every step, or None
        (``state.obs``): e.g. the MuJoCo positions too, from which a decision renders the
        camera frames it reads.
    """

    key: Hashable
    chunk: int
    history: int
    init: Callable
    plan: Callable
    act: Callable | None = None
    split_key: bool = False
    prepare: Callable | None = None
    observe: Callable | None = None


@struct.dataclass
class Unroll:
    """A batch of episodes.

    outcome: [B] final outcome codes (undecided -> timeout); length: [B] control steps up to
    and including the deciding one (T = n_chunks * Ta if undecided); final: the batched
    final `State` (None unless ``keep_final``); carry: the actor's final carry [B, ...];
    trace: name -> [B, T, ...] for each recorded `RECORDABLE`.
    """

    outcome: jax.Array
    length: jax.Array
    final: State | None
    carry: Any
    trace: dict[str, jax.Array]


def episode_keys_split(rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(reset key, actor key) of an episode key, as an actor with ``split_key`` uses it.

    Scripted episodes that should start where the policies' do (the oracle row, figures, the
    CPU references) reset with the first half.
    """
    k_reset, k_act = jax.random.split(rng)
    return k_reset, k_act


def episode_keys(seed: int, first: int, count: int) -> jax.Array:
    """[count, 2] keys of episodes first .. first + count - 1 of a run with ``seed``.

    Episode i's key depends only on (seed, i), so results do not depend on batching.
    """
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(first, first + count))


def compile_rollout(
    env: Task,
    actor: Actor,
    n_chunks: int,
    *,
    record: Sequence[str] = (),
    freeze: bool | None = True,
    keep_final: bool = False,
    name: str = "rollout",
) -> Callable[..., Unroll]:
    """A jitted ``run(shared, rngs [B, 2], configs [B], inputs) -> Unroll`` (cached).

    Episode b resets with ``rngs[b]`` (or its first half: ``actor.split_key``) on gripper
    ``configs[b]`` and runs ``n_chunks`` decisions of ``actor.chunk`` steps. With ``freeze``
    a decided episode's physics stops (`Task.step`); with ``freeze=False`` the physics runs
    on and the outcome stays latched; with None each episode's ``inputs["freeze"]`` (a
    traced bool) decides, so both kinds share one program. ``keep_final`` returns the final
    `State` (else ``final`` is None: the program need not write the batch's whole physics
    state out). ``name`` is the program's name in XLA's compile logs and events.
    ``run.traces()`` counts the traces of the program (a retrace is a recompile).
    """
    if not (isinstance(n_chunks, int) and n_chunks >= 1):
        raise ValueError(f"n_chunks={n_chunks!r}: allowed integers >= 1")
    record = tuple(record)
    unknown = sorted(set(record) - set(RECORDABLE))
    if unknown:
        raise ValueError(f"record={unknown} is unknown: allowed {RECORDABLE}")
    freeze = None if freeze is None else bool(freeze)
    key = (env.signature, actor.key, n_chunks, record, freeze, bool(keep_final), name)
    if key in _PROGRAMS:
        return _PROGRAMS[key]
    to, ta = actor.history, actor.chunk
    n_steps = n_chunks * ta
    flange_z = env.obs_layout.flange_z
    count = [0]
    observe = actor.observe or (lambda s: s.obs)

    def episode(shared, rng, config, inputs):
        k_reset, k_act = episode_keys_split(rng) if actor.split_key else (rng, rng)
        state = env.reset(k_reset, config)
        history = jax.tree_util.tree_map(lambda x: jnp.repeat(x[None], to, axis=0), observe(state))
        carry = actor.init(shared, inputs, state, k_act)
        stop = inputs["freeze"] if freeze is None else freeze

        def chunk_body(loop, i):
            state, history, carry = loop
            actions, carry = actor.plan(shared, inputs, state, history, i, carry)

            def step_body(s, a):
                if actor.act is not None:
                    a = actor.act(shared, inputs, s, a)
                new = env.step(s, a, freeze=stop)
                every = dict(
                    obs_before=s.obs,
                    action=a,
                    obs=new.obs,
                    flange_z=new.obs[flange_z],
                    qpos=new.data.qpos,
                    target=new.ctrl.pos,
                    qpos_before=s.data.qpos,
                    qvel_before=s.data.qvel,
                )
                return new, (observe(new), {field: every[field] for field in record})

            state, (frames, trace) = jax.lax.scan(step_body, state, actions)
            history = jax.tree_util.tree_map(
                lambda h, f: jnp.concatenate([h, f])[-to:], history, frames
            )
            return (state, history, carry), trace

        (final, _, carry), trace = jax.lax.scan(
            chunk_body, (state, history, carry), jnp.arange(n_chunks)
        )
        done = final.metrics.done_step
        return Unroll(
            outcome=oc.classify(final.metrics.outcome),
            length=jnp.where(done >= 0, done + 1, n_steps).astype(jnp.int32),
            final=final if keep_final else None,
            carry=carry,
            trace={k: v.reshape(n_steps, *v.shape[2:]) for k, v in trace.items()},
        )

    def program(shared, rngs, configs, inputs):
        count[0] += 1
        if actor.prepare is not None:
            inputs = actor.prepare(shared, configs, inputs)
        return batched(episode, in_axes=(None, 0, 0, 0))(shared, rngs, configs, inputs)

    program.__name__ = program.__qualname__ = name  # what compile logs and events carry
    jitted = jax.jit(program)

    def run(shared, rngs, configs, inputs) -> Unroll:
        return jitted(shared, rngs, configs, inputs)

    run.traces = lambda: count[0]
    run.n_steps = n_steps
    if len(_PROGRAMS) >= _MAX_PROGRAMS:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    _PROGRAMS[key] = run
    return run


def scripted_actor(env: Task, n_steps: int) -> Actor:
    """The task's scripted expert, or an open-loop replay, per episode (one decision).

    ``inputs`` is ``{"replay": [B, T, Da], "use_replay": [B] bool, "freeze": [B] bool}``:
    episode b acts with ``replay[b, t]`` where ``use_replay[b]``, else with ``env.expert`` on
    its true geometry, and its physics stops at the decision where ``freeze[b]``.
    """

    def init(shared, inputs, state, key):
        return ()

    def plan(shared, inputs, state, history, i, carry):
        return inputs["replay"], carry

    def act(shared, inputs, state, action):
        return jnp.where(inputs["use_replay"], action, env.expert(state))

    return Actor(key=("scripted", n_steps), chunk=n_steps, history=1, init=init, plan=plan, act=act)


def make_scripted_rollout(
    env: Task, n_steps: int | None = None, run_on: bool = False
) -> Callable[[jax.Array, jax.Array, jax.Array, jax.Array], Unroll]:
    """A jitted ``run(rngs [B, 2], configs [B], replay [B, T, 7], use_replay [B]) -> Unroll``.

    `scripted_actor` for T = ``n_steps`` (default ``env.max_steps``) steps, recording the
    observation before each action (``trace["obs_before"]``), the action
    (``trace["action"]``) and the MuJoCo state the observation was made from
    (``trace["qpos_before"]``, ``trace["qvel_before"]``): the dataset's steps. With
    ``run_on`` the physics of a decided episode keeps running (outcomes stay latched): a
    traced input, so both share one compiled program.
    """
    n_steps = env.max_steps if n_steps is None else int(n_steps)
    run = compile_rollout(
        env,
        scripted_actor(env, n_steps),
        1,
        record=("obs_before", "action", "qpos_before", "qvel_before"),
        freeze=None,
        keep_final=True,
        name="scripted_rollout",
    )

    def scripted(rngs, configs, replay, use_replay) -> Unroll:
        if replay.shape[1:] != (n_steps, ACTION_SIZE):
            raise ValueError(f"replay has shape {replay.shape}, expected [B, {n_steps}, 7]")
        freeze = jnp.full(jnp.shape(configs), not run_on)
        inputs = {"replay": replay, "use_replay": use_replay, "freeze": freeze}
        return run((), rngs, configs, inputs)

    return scripted
