"""Expert demonstrations: the scripted expert's episodes in the dataset layout.

`collect_demonstrations` runs the task's expert through `envs.unroll.make_scripted_rollout`
in batches and keeps the (observation, action) pairs of the episodes it succeeds in (all of
them with ``keep_failures``), each trimmed to its deciding step or a ``tail`` past it.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.checks import check_range
from envs.tasks import outcomes as oc
from envs.tasks.base import ACTION_SIZE, Task
from envs.unroll import episode_keys, make_scripted_rollout

# Collection field -> the rollout trace it comes from (every step before its action).
_STEP_FIELDS = {
    "obs": "obs_before",
    "action": "action",
    "qpos": "qpos_before",
    "qvel": "qvel_before",
}


@dataclasses.dataclass(frozen=True)
class Collection:
    """Expert demonstrations in the dataset layout.

    obs [N, Do] float32, action [N, 7] float32, episode_ends [E] int64 (kept episodes);
    qpos [N, nq], qvel [N, nv] float32: the MuJoCo state each observation was made from;
    outcomes [episodes] codes of all episodes; lengths [episodes]; kept [episodes] bool;
    counts: outcome name -> count over all episodes; compile_s, run_s: wall times (s).
    """

    obs: np.ndarray
    action: np.ndarray
    episode_ends: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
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

    check_range("episodes", episodes, 1, None, integer=True)
    check_range("tail", tail, 0, env.max_steps, integer=True)
    batch = max(1, min(batch_size, episodes))
    run = make_scripted_rollout(env, run_on=tail > 0)
    replay = jnp.zeros((batch, env.max_steps, ACTION_SIZE), dtype=jnp.float32)
    use_replay = jnp.zeros((batch,), dtype=bool)
    configs = jnp.full((batch,), config, dtype=jnp.int32)
    steps = {name: [] for name in _STEP_FIELDS}
    outcomes, lengths = [], []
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
        for name, field in _STEP_FIELDS.items():
            steps[name].append(np.asarray(out.trace[field][:n]))
        outcomes.append(np.asarray(out.outcome[:n]))
        lengths.append(np.asarray(out.length[:n]))
        bar.update(n)
    bar.close()
    outcomes_all, lengths_all = np.concatenate(outcomes), np.concatenate(lengths)
    kept = np.ones_like(outcomes_all, dtype=bool) if keep_failures else outcomes_all == oc.SUCCESS
    keep_to = np.minimum(lengths_all + tail, env.max_steps)
    kept_idx = np.flatnonzero(kept)
    arrays = {}
    for name, parts in steps.items():
        every = np.concatenate(parts)  # [episodes, T, ...]
        pieces = [every[i, : keep_to[i]] for i in kept_idx]
        empty = np.zeros((0, *every.shape[2:]), np.float32)
        arrays[name] = np.concatenate(pieces).astype(np.float32) if pieces else empty
    ends = np.cumsum(keep_to[kept_idx]).astype(np.int64)
    return Collection(
        **arrays,
        episode_ends=ends,
        outcomes=outcomes_all,
        lengths=lengths_all,
        kept=kept,
        counts=oc.count(outcomes_all),
        compile_s=compile_s,
        run_s=run_s,
    )
