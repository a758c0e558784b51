"""Compiled scripted rollouts (expert / oracle / open-loop replay) and demonstration collection.

`make_scripted_rollout(env, n_steps)` compiles one program that runs a batch of episodes,
each either with the task's expert on its own gripper (the oracle) or replaying a given
action sequence open loop: the switch is traced data, so experts, oracles, replays and
constructed test cases share one compiled program per task and model structure.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.batching import batched
from envs.tasks import outcomes as oc
from envs.tasks.base import ACTION_SIZE, State, Task

# Compiled rollouts by (env signature, n_steps): environments built from equal inputs
# share one program (each `jax.jit` would otherwise compile it again, 30-60 s on CPU).
_PROGRAMS: dict[tuple, Callable] = {}
_MAX_PROGRAMS = 8


@struct.dataclass
class Rollout:
    """A batch of scripted episodes.

    obs: [B, T, Do] observation before each action; action: [B, T, 7]; outcome: [B] final
    outcome codes; length: [B] steps up to and including the deciding one (T if undecided);
    final: the batched final `State`.
    """

    obs: jax.Array
    action: jax.Array
    outcome: jax.Array
    length: jax.Array
    final: State


def make_scripted_rollout(
    env: Task, n_steps: int | None = None, run_on: bool = False
) -> Callable[[jax.Array, jax.Array, jax.Array, jax.Array], Rollout]:
    """A jitted ``run(rngs [B, 2], configs [B], replay [B, T, 7], use_replay [B]) -> Rollout``.

    Episode b resets with key ``rngs[b]`` on gripper ``configs[b]`` and acts with
    ``replay[b, t]`` where ``use_replay[b]``, else with ``env.expert``. T = ``n_steps``
    (default ``env.max_steps``). With ``run_on`` the physics of a decided episode keeps
    running (`Task.step` with ``freeze=False``; outcomes stay latched). Environments with
    equal `Task.signature` share the compiled program (a bounded cache of the last
    `_MAX_PROGRAMS`).
    """
    n_steps = env.max_steps if n_steps is None else int(n_steps)
    run_on = bool(run_on)
    key = (env.signature, n_steps, run_on)
    if key in _PROGRAMS:
        return _PROGRAMS[key]

    def episode(rng, config, replay, use_replay):
        state = env.reset(rng, config)

        def body(s, replayed):
            action = jnp.where(use_replay, replayed, env.expert(s))
            return env.step(s, action, freeze=not run_on), (s.obs, action)

        final, (obs, action) = jax.lax.scan(body, state, replay)
        done = final.metrics.done_step
        length = jnp.where(done >= 0, done + 1, n_steps)
        return Rollout(obs, action, oc.classify(final.metrics.outcome), length, final)

    def scripted_rollout(rngs, configs, replay, use_replay):  # the name compile logs carry
        return batched(episode)(rngs, configs, replay, use_replay)

    run = jax.jit(scripted_rollout)

    def checked(rngs, configs, replay, use_replay):
        if replay.shape[1:] != (n_steps, ACTION_SIZE):
            raise ValueError(f"replay has shape {replay.shape}, expected [B, {n_steps}, 7]")
        return run(rngs, configs, replay, use_replay)

    if len(_PROGRAMS) >= _MAX_PROGRAMS:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    _PROGRAMS[key] = checked
    return checked


def episode_keys(seed: int, first: int, count: int) -> jax.Array:
    """[count, 2] keys of episodes first .. first + count - 1 of a run with ``seed``.

    Episode i's key depends only on (seed, i), so results do not depend on batching.
    """
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(first, first + count))


@dataclasses.dataclass(frozen=True)
class Collection:
    """Expert demonstrations in the dataset layout.

    obs [N, Do] float32, action [N, 7] float32, episode_ends [E] int64 (kept episodes);
    outcomes [episodes] codes of all episodes; lengths [episodes]; kept [episodes] bool;
    counts: outcome name -> count over all episodes; compile_s, run_s: wall times (s).
    """

    obs: np.ndarray
    action: np.ndarray
    episode_ends: np.ndarray
    outcomes: np.ndarray
    lengths: np.ndarray
    kept: np.ndarray
    counts: dict[str, int]
    compile_s: float
    run_s: float

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.outcomes == oc.SUCCESS))


def collect_demonstrations(
    env: Task,
    episodes: int,
    seed: int = 0,
    batch_size: int = 32,
    keep_failures: bool = False,
    progress: bool = True,
    config: int = 0,
    tail: int = 0,
) -> Collection:
    """Runs ``episodes`` expert episodes of gripper ``config`` in batches of ``batch_size``.

    Keeps the successful episodes (all, with ``keep_failures``), each trimmed to its
    deciding step, or with ``tail`` > 0 to ``tail`` steps past it (at most ``max_steps``;
    the physics runs on after the decision, and the expert holds its path's last pose).
    ``lengths`` stay the deciding lengths. The last batch is filled up with extra episodes
    (their own keys) and those are discarded, so one program serves every batch and every
    requested episode is counted once.
    """
    from tqdm import tqdm

    if episodes < 1:
        raise ValueError(f"episodes={episodes!r} is out of range: allowed >= 1")
    if not 0 <= tail <= env.max_steps:
        raise ValueError(f"tail={tail!r} is out of range: allowed [0, {env.max_steps}]")
    batch = max(1, min(batch_size, episodes))
    run = make_scripted_rollout(env, run_on=tail > 0)
    replay = jnp.zeros((batch, env.max_steps, ACTION_SIZE), dtype=jnp.float32)
    use_replay = jnp.zeros((batch,), dtype=bool)
    configs = jnp.full((batch,), config, dtype=jnp.int32)
    obs, act, outcomes, lengths = [], [], [], []
    compile_s = run_s = 0.0
    bar = tqdm(total=episodes, desc=f"collect {env.name}", unit="ep", disable=not progress)
    for first in range(0, episodes, batch):
        t0 = time.perf_counter()
        out = run(episode_keys(seed, first, batch), configs, replay, use_replay)
        jax.block_until_ready(out.outcome)
        elapsed = time.perf_counter() - t0
        if first == 0:
            compile_s = elapsed  # first call: compile + one batch
        else:
            run_s += elapsed
        n = min(batch, episodes - first)
        obs.append(np.asarray(out.obs[:n]))
        act.append(np.asarray(out.action[:n]))
        outcomes.append(np.asarray(out.outcome[:n]))
        lengths.append(np.asarray(out.length[:n]))
        bar.update(n)
    bar.close()
    obs_all, act_all = np.concatenate(obs), np.concatenate(act)
    outcomes_all, lengths_all = np.concatenate(outcomes), np.concatenate(lengths)
    kept = np.ones_like(outcomes_all, dtype=bool) if keep_failures else outcomes_all == oc.SUCCESS
    keep_to = np.minimum(lengths_all + tail, env.max_steps)
    obs_k = [obs_all[i, : keep_to[i]] for i in np.flatnonzero(kept)]
    act_k = [act_all[i, : keep_to[i]] for i in np.flatnonzero(kept)]
    ends = np.cumsum([len(o) for o in obs_k]).astype(np.int64)
    do = env.observation_size
    return Collection(
        obs=np.concatenate(obs_k).astype(np.float32) if obs_k else np.zeros((0, do), np.float32),
        action=np.concatenate(act_k).astype(np.float32)
        if act_k
        else np.zeros((0, ACTION_SIZE), np.float32),
        episode_ends=ends,
        outcomes=outcomes_all,
        lengths=lengths_all,
        kept=kept,
        counts=oc.count(outcomes_all),
        compile_s=compile_s,
        run_s=run_s,
    )
