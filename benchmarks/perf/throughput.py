"""Throughput of the benchmark: MJX physics, the compiled policy loop, and CPU peers.

    python -m benchmarks.perf.throughput [--task pick_place] [--batch 256,1024,4096,16384]
        [--policy DIR] [--steps N] [--parts physics,loop,replay,sequential,threaded,sweep]
        [--sequential-episodes 2] [--threaded-batch 256] [--threads N] [--repeats 2]
        [--pad-contact box|edge] [--no-exhaustive-solver] [--replay-iterations N]
        [--replay-ls-iterations L] [--backend jax|warp]
        [--out results/perf/<device>.json] [--merge]

Every argument (and the policy) is checked before anything is compiled; bad input prints
one line on stderr, exits with code 2 and writes nothing. Each compiled program is timed
on its first call (compile + one run; ``*_compile_s`` is that minus the steady time) and
then ``--repeats`` times (``*_steady_s``: the median), with ``jax.block_until_ready``.

Parts:

1. ``physics``: per batch size B, the task scene with the Franka and G0, B episodes of
   ``--steps`` control steps (default the task's ``max_steps``) of ``env.step`` driven by
   the scripted expert, in one compiled `envs.unroll.make_scripted_rollout` program
   (a ``lax.scan`` over control steps of the batched step; it also resets and records the
   observations and actions). ``physics_env_steps_per_s`` = steps x B / s, and
   ``physics_steps_per_s`` = that x N_SUBSTEPS (20). Once, at the largest batch <= 4096,
   the same over 8 gripper configurations in one batched model (G0..G5 and two grid
   grippers: G0 with tcp_offset 0.15 and 0.20 m): ``physics_8grippers_env_steps_per_s``.
2. ``loop``: `dpadapt_jax.rollout.make_rollout` over the 6 catalogue grippers G0..G5
   (configs cycled over the batch), method ``dp_ap`` in every episode (K = 10 DDIM steps,
   projection in the last 5), ``ceil(max_steps / Ta)`` chunks (T = chunks x Ta control
   steps computed per episode): ``loop_env_steps_per_s`` = T x B / s and
   ``loop_episodes_per_s``. Breakdown: a jitted, batched `constrained_predict` at the same
   B (one chunk per episode, on start-of-episode observations from C MuJoCo resets of the
   6 grippers) with the ``dp`` switch (denoiser alone) and the ``dp_ap`` switch (denoiser +
   projection; the same executable), scaled by the number of chunks, and the physics time
   of part 1 scaled to T steps: ``breakdown`` {denoiser_s, projection_s, physics_s} per
   batch of episodes and their fractions of the estimated total.
3. ``replay``: physics on the loop's own trajectories. Per batch size, the loop of part 2
   (which records its executed actions) once more (``replay_record_first_call_s``), then
   the first S = min(``--steps``, T) of its executed actions [B, T, 7] (``replay_steps``)
   replayed through the physics program of part 1 on its 8-gripper model, episodes on
   G0..G5 with the loop's resets (decided episodes frozen, as in the loop), timed against
   the expert in that same program: ``replay_physics_env_steps_per_s``,
   ``expert6_physics_env_steps_per_s``, their time ratio ``replay_over_expert6`` and,
   where S = T, the share of replayed episodes that end as in the loop
   (``replay_outcome_agreement``; the two programs round differently and contacts amplify
   it). Both again with the solver's early exit off (`exhaustive_solver`: every substep
   runs all ``opt.iterations``; ``*_all_iterations_*``; ``--no-exhaustive-solver`` skips
   them), the bound that a batch reaches when some episode is always in a hard contact;
   and with ``--replay-iterations N`` solver iterations and/or ``--replay-ls-iterations L``
   line-search iterations (``*_iterN_*``, ``*_lsL_*``, ``*_iterN_lsL_*``; shipped: 5 and 8). Each
   records both outcome counts (``replay*_outcomes``, ``expert6*_outcomes``): fewer
   iterations are only a lever if the expert still succeeds with them. The loop's
   breakdown then takes its physics from the replay, scaled from S to T steps
   (``breakdown.physics_source``).
4. ``sequential``: one episode at a time in C MuJoCo (``mujoco.mj_step`` on the G0 scene of
   `envs.scene.make_model`), the numpy controller and observation of
   `benchmarks.perf.cpu_reference`, and the policy as one jitted single-observation
   `constrained_predict` (``dp_ap``) per chunk on the default JAX device:
   ``sequential_episodes_per_s``.
5. ``threaded``: the multi-threaded C MuJoCo peer: ``--threaded-batch`` episodes (grippers
   G0..G5 cycled) advanced together by a persistent ``mujoco.rollout.Rollout`` thread pool
   (``--threads``, default all host cores), one call per control step (N_SUBSTEPS physics
   steps), the policy batched on the JAX device every Ta steps and the numpy controller
   computing every episode's controls between calls: ``threaded_peer_episodes_per_s``.
6. ``sweep``: wall time of `benchmarks.sweep.main` for Table I case 1 (pick_place, Franka,
   block, platform 0.09 m, G0..G5, all methods, 100 episodes) and the number of episodes
   its CSV reports (``case1_sweep_wall_s``, ``case1_sweep_episodes``; null, with
   ``case1_sweep_error``, if it is not available or fails).

``--pad-contact edge`` builds every scene of every part (MJX and C MuJoCo alike, and the
case-1 sweep) with the edge-capsule pad contacts of `envs.scene.SceneOptions`; the record
says which (``pad_contact``), and ``--merge`` refuses to mix the two in one file.
``--backend warp`` steps the MJX parts (physics, loop, replay, the case-1 sweep) with
MJX-Warp (`envs.physics`; the replay's solver variants are the JAX backend's and are
skipped); the record says which (``backend``), and ``--merge`` keeps the two apart likewise.

Episodes of the CPU peers run min(max_steps, T) control steps with no outcome checks (see
`benchmarks.perf.cpu_reference` for what they simplify). Skipped parts are null in the JSON;
``--merge`` instead updates an existing ``--out`` file, keeping what this run did not
measure (to split a long benchmark over several runs). ``python -m
benchmarks.perf.plot_throughput`` draws env-steps/s against the batch size.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import math
import os
import re
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import (
    OneLineParser,
    check_backend_flag,
    check_output_file,
    fail,
    git_sha,
    shipped_policy,
)
from benchmarks.perf.timing import time_compiled
from dpadapt_jax.files import write_json

PROG = "benchmarks.perf.throughput"
REPO = Path(__file__).resolve().parents[2]
PARTS = ("physics", "loop", "replay", "sequential", "threaded", "sweep")
POLICY_PARTS = ("loop", "replay", "sequential", "threaded")
DEFAULT_BATCHES = "256,1024,4096,16384"
CATALOGUE = ("G0", "G1", "G2", "G3", "G4", "G5")
GRID_TCP_OFFSETS = (0.15, 0.20)  # m: the two grid grippers of the 8-configuration batch
MAX_8GRIPPER_BATCH = 4096
METHOD = "dp_ap"
NUM_INFERENCE_STEPS = 10
K_PROJ = 5
FALLBACK_PRESET = "small"
CASE1_ARGS = [
    "--task",
    "pick_place",
    "--robot",
    "franka",
    "--object",
    "block",
    "--platform-h",
    "0.09",
    "--grippers",
    "G0,G1,G2,G3,G4,G5",
    "--methods",
    "all",
    "--episodes",
    "100",
]
NOTES = [
    "physics: make_scripted_rollout with the expert (includes reset and recording obs/actions)",
    "compile_s = first call - steady median (compile plus any first-run overhead)",
    "loop env steps count every computed step (decided episodes stay frozen but are computed)",
    "breakdown: constrained_predict on start-of-episode observations; physics from the "
    "replay part when it ran, else from part 1 scaled to the loop's steps",
    "CPU peers: fixed episode length, no outcome checks, grasped flag from the jaw opening",
    "threaded peer: kinematics recomputed from the state after each rollout call (MJX and "
    "mj_step keep those of the last substep's start); no solver warm start across calls",
]


# --- arguments --------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pick_place", help="pick_place, push or pour")
    p.add_argument("--batch", default=DEFAULT_BATCHES, help="comma list of batch sizes")
    p.add_argument(
        "--policy",
        default=None,
        help="exported policy directory (default results/policies/<task>/diffusion; if "
        "absent, an untrained 'small' network with a normalizer fitted on "
        "results/datasets/<task>_g0)",
    )
    p.add_argument("--steps", type=int, default=None, help="control steps per physics episode")
    p.add_argument("--parts", default=",".join(PARTS), help="comma list of " + ",".join(PARTS))
    p.add_argument("--sequential-episodes", type=int, default=2)
    p.add_argument("--threaded-batch", type=int, default=256)
    p.add_argument("--threads", type=int, default=None, help="threaded peer threads (all cores)")
    p.add_argument("--repeats", type=int, default=2, help="steady-state calls per program")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--pad-contact",
        default="box",
        help="box (the pads meet the table and platform; default) or edge (a capsule along "
        "each pad's lower edge does: fewer contacts)",
    )
    p.add_argument(
        "--backend",
        default="jax",
        help="physics of the MJX parts: jax (default) or warp (MJX-Warp; the warp extra)",
    )
    p.add_argument(
        "--exhaustive-solver",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the replay part also runs every solver iteration (the batch's upper bound)",
    )
    p.add_argument(
        "--replay-iterations",
        type=int,
        default=None,
        help="the replay part also runs with this many solver iterations (shipped: 5)",
    )
    p.add_argument(
        "--replay-ls-iterations",
        type=int,
        default=None,
        help="the replay part also runs with this many line-search iterations (shipped: 8)",
    )
    p.add_argument("--out", default=None, help="JSON to write (default results/perf/<device>)")
    p.add_argument("--merge", action="store_true", help="update an existing --out file")
    # Test options: a shorter policy horizon, and the untrained fallback's preset.
    p.add_argument("--loop-chunks", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--fallback-preset", default=FALLBACK_PRESET, help=argparse.SUPPRESS)
    return p


def _int_list(text: str, name: str, high: int) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1 or max(values) > high:
        raise ValueError(f"--{name}={text!r}: allowed a comma list of integers in [1, {high}]")
    return sorted(set(values))


def _can_write(path: Path) -> None:
    if path.is_dir():
        raise ValueError(f"--out {str(path)!r} is a directory")
    check_output_file("--out", path)


@dataclasses.dataclass(frozen=True)
class Plan:
    """Validated arguments."""

    task: str
    batches: list[int]
    parts: tuple[str, ...]
    steps: int
    max_steps: int
    policy_dir: Path | None  # None: the untrained fallback
    dataset_dir: Path | None
    sequential_episodes: int
    threaded_batch: int
    threads: int
    repeats: int
    seed: int
    pad_contact: str
    servo: str  # the task's joint servos (its default config's), which the record names
    backend: str
    exhaustive_solver: bool
    replay_iterations: int | None
    replay_ls_iterations: int | None
    loop_chunks: int | None
    fallback_preset: str
    out: Path | None
    merge: bool


def validate(args: argparse.Namespace) -> Plan:
    """Checks the arguments (no JAX, nothing compiled); ValueError names the problem."""
    from dpadapt_jax import config as cfg
    from envs.checks import check_range
    from envs.scene import PAD_CONTACTS
    from envs.tasks import ALL_TASKS, make_config

    if args.task not in ALL_TASKS:
        raise ValueError(f"unknown --task {args.task!r}; known: {', '.join(sorted(ALL_TASKS))}")
    batches = _int_list(args.batch, "batch", 1 << 20)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if not parts or unknown:
        raise ValueError(f"--parts={args.parts!r}: allowed a comma list of {', '.join(PARTS)}")
    if args.pad_contact not in PAD_CONTACTS:
        raise ValueError(
            f"--pad-contact {args.pad_contact!r} is unknown; known: {', '.join(PAD_CONTACTS)}"
        )
    check_backend_flag(args.backend)
    task_config = make_config(args.task)
    max_steps = task_config.max_steps
    for flag, value, low, high in (
        ("--steps", args.steps, 1, 10_000),
        ("--sequential-episodes", args.sequential_episodes, 1, 10_000),
        ("--threaded-batch", args.threaded_batch, 1, 1 << 16),
        ("--threads", args.threads, 1, 4096),
        ("--repeats", args.repeats, 1, 1000),
        ("--seed", args.seed, 0, 2**31 - 1),
        ("--loop-chunks", args.loop_chunks, 1, 10_000),
        ("--replay-iterations", args.replay_iterations, 1, 100),
        ("--replay-ls-iterations", args.replay_ls_iterations, 1, 100),
    ):
        if value is not None:  # None: the option's default, derived later
            check_range(flag, value, low, high, integer=True)
    if args.fallback_preset not in cfg.PRESET_NAMES:
        raise ValueError(f"unknown --fallback-preset {args.fallback_preset!r}")
    policy_dir = dataset_dir = None
    if set(parts) & set(POLICY_PARTS):
        policy_dir, dataset_dir = _policy_source(args.task, args.policy)
    elif args.policy is not None:
        _policy_source(args.task, args.policy)
    out = None if args.out is None else Path(args.out)
    if out is not None:
        _can_write(out)
    if args.merge and out is not None and out.exists():
        _read_record(out)
    threads = args.threads or len(os.sched_getaffinity(0)) or os.cpu_count() or 1
    return Plan(
        task=args.task,
        batches=batches,
        parts=tuple(p for p in PARTS if p in parts),
        steps=args.steps or max_steps,
        max_steps=max_steps,
        policy_dir=policy_dir,
        dataset_dir=dataset_dir,
        sequential_episodes=args.sequential_episodes,
        threaded_batch=args.threaded_batch,
        threads=threads,
        repeats=args.repeats,
        seed=args.seed,
        pad_contact=args.pad_contact,
        servo=task_config.servo,
        backend=args.backend,
        exhaustive_solver=args.exhaustive_solver,
        replay_iterations=args.replay_iterations,
        replay_ls_iterations=args.replay_ls_iterations,
        loop_chunks=args.loop_chunks,
        fallback_preset=args.fallback_preset,
        out=out,
        merge=args.merge,
    )


def _policy_source(task: str, policy: str | None) -> tuple[Path | None, Path | None]:
    """(policy dir, None) or (None, dataset dir of the untrained fallback)."""
    from dpadapt_jax.checkpoint import latest_step, read_meta
    from dpadapt_jax.data import load_dataset
    from envs.tasks import ALL_TASKS

    if policy is not None:
        path = Path(policy)
        if latest_step(path) is None:
            raise ValueError(f"--policy {policy!r} holds no checkpoint")
        candidates = [path]
    else:
        candidates = [REPO / shipped_policy(task)]
    for path in candidates:
        if latest_step(path) is not None:
            stored = read_meta(path)["policy_config"]
            kind, obs_dim = stored.get("kind", "diffusion"), stored.get("obs_dim")
            if kind != "diffusion":
                raise ValueError(f"--policy {str(path)!r} is a {kind!r} policy: need diffusion")
            expected = 25 if ALL_TASKS[task][1].has_cup else 22
            if obs_dim != expected:
                raise ValueError(
                    f"--policy {str(path)!r} has obs_dim {obs_dim!r}: {task} needs {expected}"
                )
            return path, None
    dataset = REPO / "results" / "datasets" / f"{task}_g0"
    try:
        load_dataset(dataset)
    except (OSError, ValueError) as err:
        raise ValueError(
            f"no policy at {str(candidates[0])!r} and no dataset for the untrained fallback: {err}"
        ) from None
    return None, dataset


def _read_record(path: Path) -> dict:
    try:
        with open(path) as f:
            record = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"--merge: cannot read {str(path)!r}: {err}") from None
    if not isinstance(record, dict) or record.get("benchmark") != "throughput":
        raise ValueError(f"--merge: {str(path)!r} is not a throughput record")
    return record


def device_slug(kind: str) -> str:
    """File-name form of a device kind: 'NVIDIA H100 80GB HBM3' -> 'nvidia-h100-80gb-hbm3'."""
    return re.sub(r"[^a-z0-9]+", "-", kind.lower()).strip("-") or "device"


# --- shared state -----------------------------------------------------------------------------


class Bench:
    """Environments, the policy and compiled functions shared between the parts."""

    def __init__(self, plan: Plan):
        self.plan = plan
        self.save = None  # set by main: writes the record so far
        self._envs: dict[tuple, Any] = {}
        self._policy = None
        self._predict = None

    def env(self, grippers: tuple) -> Any:
        import envs

        if grippers not in self._envs:
            self._envs[grippers] = envs.load(
                self.plan.task,
                gripper=list(grippers),
                pad_contact=self.plan.pad_contact,
                backend=self.plan.backend,
            )
        return self._envs[grippers]

    @property
    def env_g0(self):
        return self.env(("G0",))

    @property
    def env6(self):
        return self.env(CATALOGUE)

    @property
    def env8(self):
        """G0..G5 (indices 0..5, as in `env6`) and the two grid grippers."""
        from envs.grippers import GRIPPERS

        grid = tuple(
            dataclasses.replace(GRIPPERS["G0"], name=f"G0_tcp{round(t * 1000)}", tcp_offset=t)
            for t in GRID_TCP_OFFSETS
        )
        return self.env(CATALOGUE + grid)

    def policy(self):
        """(config, params, normalizer, label) with K = NUM_INFERENCE_STEPS."""
        if self._policy is None:
            import jax

            from dpadapt_jax import normalizer as nz
            from dpadapt_jax.checkpoint import load_policy
            from dpadapt_jax.config import policy_config
            from dpadapt_jax.data import load_dataset
            from dpadapt_jax.policy import init_params

            plan = self.plan
            if plan.policy_dir is not None:
                config, params, normalizer = load_policy(plan.policy_dir)
                label = os.path.relpath(plan.policy_dir, REPO)
            else:
                data = load_dataset(plan.dataset_dir)
                config = policy_config(
                    plan.fallback_preset, obs_dim=data.obs_dim, action_dim=data.action_dim
                )
                params = init_params(config, jax.random.PRNGKey(plan.seed))
                normalizer = nz.fit_policy(data.obs, data.action)
                label = f"untrained {plan.fallback_preset}"
            config = config.replace(num_inference_steps=NUM_INFERENCE_STEPS)
            self._policy = (config, params, normalizer, label)
        return self._policy

    @property
    def n_chunks(self) -> int:
        config = self.policy()[0]
        if self.plan.loop_chunks is not None:
            return self.plan.loop_chunks
        return math.ceil(self.plan.max_steps / config.n_action_steps)

    @property
    def episode_steps(self) -> int:
        """Control steps of a CPU-peer episode: min(max_steps, the loop's T)."""
        return min(self.plan.max_steps, self.n_chunks * self.policy()[0].n_action_steps)

    def loop_program(self):
        """The compiled policy loop of part 2 over G0..G5; it records the executed actions
        (a [B, T, 7] write per batch, next to the physics), which the replay part replays
        with the same program."""
        from dpadapt_jax import rollout as ro

        config, _, normalizer, _ = self.policy()
        return ro.make_rollout(
            self.env6,
            [(config, normalizer)],
            n_chunks=self.n_chunks,
            record=("action",),
        )

    def loop_args(self, batch: int) -> tuple:
        """((params,), rngs, configs, switches) of B loop episodes: grippers G0..G5 cycled,
        `METHOD` in every episode."""
        import jax.numpy as jnp

        from dpadapt_jax import methods as me
        from envs.unroll import episode_keys

        params = self.policy()[1]
        configs = jnp.arange(batch, dtype=jnp.int32) % len(self.env6.grippers)
        rngs = episode_keys(self.plan.seed, 0, batch)
        switches = me.mixed_batch([METHOD] * batch, NUM_INFERENCE_STEPS, k_proj=K_PROJ)
        return (params,), rngs, configs, switches

    def switch(self, name: str):
        from dpadapt_jax import methods as me

        return me.method_switch(name, NUM_INFERENCE_STEPS, k_proj=K_PROJ)

    def predict(self):
        """(single, batched) jitted ``f(params, normalizer, history, k_policy, i, switch,
        contexts, grasped, command_dz) -> chunk`` (the key of chunk i is ``fold_in(k_policy,
        i)`` and ``command_dz`` the controller's target z minus the measured flange z, as in
        the compiled loop); batched maps history, k_policy, contexts, grasped and command_dz
        over [B] with the switch unbatched (``lax.cond`` skips the QP where it is off)."""
        if self._predict is None:
            import jax

            from dpadapt_jax.constrained import constrained_predict
            from envs.tasks import ALL_TASKS
            from envs.tasks.layout import ObsLayout

            config = self.policy()[0]
            layout = ObsLayout.for_task(ALL_TASKS[self.plan.task][1].has_cup)

            def one(params, normalizer, history, k_policy, i, switch, context, grasped, dz):
                chunk, _ = constrained_predict(
                    config,
                    params,
                    normalizer,
                    history,
                    jax.random.fold_in(k_policy, i),
                    switch,
                    context.replace(grasped=grasped, command_dz=dz),
                    layout=layout,
                )
                return chunk

            axes = (None, None, 0, 0, None, None, 0, 0, 0)
            self._predict = (jax.jit(one), jax.jit(jax.vmap(one, in_axes=axes)))
        return self._predict

    def contexts(self, configs):
        """Per-episode contexts [B] of the 6-gripper env, gathered by ``configs``."""
        import jax
        import jax.numpy as jnp

        from dpadapt_jax.rollout import gripper_contexts

        table = gripper_contexts(self.env6)
        index = jnp.asarray(configs)
        return jax.tree_util.tree_map(lambda x: x[index], table)

    def starts(self, env, first: int, count: int):
        """(object_pos [B, 3], object_yaw [B], k_policy [B, 2]) of episodes first.. as the
        compiled programs draw them (`episode_keys`; reset key, then policy key)."""
        import jax
        import numpy as np

        from envs.unroll import episode_keys, episode_keys_split

        def one(rng):
            k_reset, k_policy = episode_keys_split(rng)
            pos, yaw = env.sample_object(k_reset)
            return pos, yaw, k_policy

        pos, yaw, keys = jax.jit(jax.vmap(one))(episode_keys(self.plan.seed, first, count))
        return np.asarray(pos, np.float64), np.asarray(yaw, np.float64), keys


# --- parts ------------------------------------------------------------------------------------


def progress_printer(label: str):
    """A `time_compiled` progress callback: ``[HH:MM:SS] label: line`` on stderr, flushed."""

    def say(line: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {label}: {line}", file=sys.stderr, flush=True)

    return say


def _timing(fn, args, repeats: int, label: str = "") -> dict:
    timing, out = time_compiled(fn, args, repeats, progress_printer(label) if label else None)
    steady = timing["steady_median_s"]
    return dict(
        first_call_s=timing["first_call_s"],
        compile_s=max(timing["first_call_s"] - steady, 0.0),
        steady_s=steady,
        steady_min_s=timing["steady_min_s"],
    ), out


def _physics_run(bench: Bench, env, batch: int, steps: int) -> dict:
    import jax.numpy as jnp

    from envs.tasks.base import ACTION_SIZE
    from envs.unroll import episode_keys, make_scripted_rollout

    run = make_scripted_rollout(env, steps)
    g = len(env.grippers)
    args = (
        episode_keys(bench.plan.seed, 0, batch),
        jnp.arange(batch, dtype=jnp.int32) % g,
        jnp.zeros((batch, steps, ACTION_SIZE), jnp.float32),
        jnp.zeros((batch,), bool),
    )
    label = f"physics {len(env.grippers)} grippers B={batch}"
    timing, out = _timing(run, args, bench.plan.repeats, label)
    env_steps = batch * steps / timing["steady_s"]
    return dict(
        compile_s=timing["compile_s"],
        first_call_s=timing["first_call_s"],
        steady_s=timing["steady_s"],
        env_steps_per_s=env_steps,
        steps_per_s=env_steps * env.n_substeps,
        finite=bool(jnp.all(jnp.isfinite(out.final.data.qpos))),
    )


def part_physics(bench: Bench, record: dict) -> None:
    plan = bench.plan
    for batch in plan.batches:
        r = _physics_run(bench, bench.env_g0, batch, plan.steps)
        record["per_batch"].setdefault(str(batch), {}).update(
            {
                "physics_env_steps_per_s": r["env_steps_per_s"],
                "physics_steps_per_s": r["steps_per_s"],
                "physics_compile_s": r["compile_s"],
                "physics_first_call_s": r["first_call_s"],
                "physics_steady_s": r["steady_s"],
                "physics_steps": plan.steps,
                "physics_finite": r["finite"],
            }
        )
        print(
            f"physics B={batch}: {r['env_steps_per_s']:,.0f} env-steps/s "
            f"(compile {r['compile_s']:.1f} s)",
            flush=True,
        )
        if bench.save is not None:
            bench.save()
    small = [b for b in plan.batches if b <= MAX_8GRIPPER_BATCH]
    if not small:
        record["physics_8grippers"] = None
        record["physics_8grippers_env_steps_per_s"] = None
        return
    env8 = bench.env8
    batch = max(small)
    r = _physics_run(bench, env8, batch, plan.steps)
    record["physics_8grippers"] = dict(batch=batch, grippers=[g.name for g in env8.grippers], **r)
    record["physics_8grippers_env_steps_per_s"] = r["env_steps_per_s"]
    print(f"physics 8 grippers B={batch}: {r['env_steps_per_s']:,.0f} env-steps/s", flush=True)


def _start_histories(bench: Bench, batch: int):
    """[B, To, Do] start-of-episode observations (C resets of the 6 grippers, cycled)."""
    import mujoco
    import numpy as np

    from benchmarks.perf import cpu_reference as ref

    env = bench.env6
    config = bench.policy()[0]
    n = min(batch, 8 * len(env.grippers))
    pos, yaw, _ = bench.starts(env, 0, n)
    rows = []
    for i in range(n):
        g = i % len(env.grippers)
        scene = ref.Scene(env, env.mj_models[g], g)
        d = mujoco.MjData(scene.model)
        ref.reset(scene, d, pos[i], yaw[i])
        rows.append(ref.observe([scene], ref.arm_state([scene], [d]))[0])
    obs = np.stack(rows)[np.arange(batch) % n]
    return np.repeat(obs[:, None], config.n_obs_steps, axis=1)


def _breakdown(row: dict, n_chunks: int, physics_s: float | None, source: str) -> dict:
    """Denoiser / projection / physics seconds per batch of loop episodes and their fractions:
    the policy from the batched chunk timings of ``row``, the physics measured elsewhere
    (``source``: "expert", the physics part scaled to the loop's T steps, or "replay", the
    loop's own actions replayed through the physics program)."""
    denoiser = n_chunks * row["predict_dp_chunk_s"]
    projection = n_chunks * max(row["predict_dp_ap_chunk_s"] - row["predict_dp_chunk_s"], 0.0)
    parts = {"denoiser_s": denoiser, "projection_s": projection, "physics_s": physics_s}
    known = sum(v for v in parts.values() if v is not None)
    loop_s = row.get("loop_steady_s")
    return dict(
        **parts,
        **{
            k.replace("_s", "_fraction"): (None if v is None else v / known)
            for k, v in parts.items()
        },
        physics_source=source if physics_s is not None else None,
        estimate_over_loop=(known / loop_s) if physics_s is not None and loop_s else None,
    )


def part_loop(bench: Bench, record: dict) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    plan = bench.plan
    config, params, normalizer, _ = bench.policy()
    n_chunks = bench.n_chunks
    t_steps = n_chunks * config.n_action_steps
    run = bench.loop_program()
    _, batched = bench.predict()
    for batch in plan.batches:
        args = bench.loop_args(batch)
        configs = args[2]
        timing, out = _timing(run, args, plan.repeats, f"loop B={batch}")
        row = record["per_batch"].setdefault(str(batch), {})
        row.update(
            {
                "loop_env_steps_per_s": batch * t_steps / timing["steady_s"],
                "loop_episodes_per_s": batch / timing["steady_s"],
                "loop_compile_s": timing["compile_s"],
                "loop_first_call_s": timing["first_call_s"],
                "loop_steady_s": timing["steady_s"],
                "loop_finite_stats": bool(np.all(np.isfinite(np.asarray(out.stats.final_penalty)))),
            }
        )
        # Breakdown: one chunk per episode, dp (denoiser) and dp_ap (denoiser + projection).
        history = jnp.asarray(_start_histories(bench, batch))
        keys = jax.random.split(jax.random.PRNGKey(plan.seed + 1), batch)
        contexts = bench.contexts(np.asarray(configs))
        zeros = jnp.zeros((batch,), jnp.float32)  # not grasped; at rest (target = flange)
        per_chunk = {}
        compile_s = None
        for name in ("dp", METHOD):
            switch = bench.switch(name)
            args = (params, normalizer, history, keys, 0, switch, contexts, zeros, zeros)
            t, _ = _timing(batched, args, plan.repeats, f"chunk {name} B={batch}")
            compile_s = t["compile_s"] if compile_s is None else compile_s
            per_chunk[name] = t["steady_s"]
        row["predict_compile_s"] = compile_s
        row["predict_dp_chunk_s"] = per_chunk["dp"]
        row["predict_dp_ap_chunk_s"] = per_chunk[METHOD]
        physics = None
        if row.get("physics_steady_s") is not None and row.get("physics_steps"):
            physics = row["physics_steady_s"] * t_steps / row["physics_steps"]
        row["breakdown"] = _breakdown(row, n_chunks, physics, "expert")
        print(
            f"loop B={batch}: {row['loop_env_steps_per_s']:,.0f} env-steps/s, "
            f"{row['loop_episodes_per_s']:,.1f} episodes/s (compile {timing['compile_s']:.1f} s); "
            f"chunk dp {per_chunk['dp'] * 1e3:.1f} ms, dp_ap {per_chunk[METHOD] * 1e3:.1f} ms",
            flush=True,
        )
    record["loop"] = dict(
        grippers=list(CATALOGUE),
        method=METHOD,
        num_inference_steps=NUM_INFERENCE_STEPS,
        k_proj=K_PROJ,
        n_chunks=n_chunks,
        action_steps=config.n_action_steps,
        steps_per_episode=t_steps,
    )


def solver_variant(
    env,
    *,
    tolerance: float | None = None,
    iterations: int | None = None,
    ls_iterations: int | None = None,
):
    """A copy of ``env`` with the constraint solver's ``opt.tolerance``, ``opt.iterations``
    and/or ``opt.ls_iterations`` replaced, under its own signature (so its compiled programs
    are its own). Nothing else of the model changes."""
    import copy

    import jax.numpy as jnp

    if tolerance is None and iterations is None and ls_iterations is None:
        raise ValueError("solver_variant: give tolerance, iterations and/or ls_iterations")
    opt, name = {}, ""
    if tolerance is not None:
        opt["tolerance"] = jnp.float32(tolerance)
        name += f"Tol{tolerance:g}"
    if iterations is not None:
        opt["iterations"] = int(iterations)
        name += f"Iter{iterations}"
    if ls_iterations is not None:
        opt["ls_iterations"] = int(ls_iterations)
        name += f"Ls{ls_iterations}"
    from envs.batching import model_picker

    if env.backend != "jax":
        raise ValueError(f"solver_variant: the JAX backend's solver only, not {env.backend!r}")
    base = type(env)
    twin = copy.copy(env)
    twin.__class__ = type(base.__name__ + name, (base,), {"__module__": __name__})
    model = env.model.replace(opt=env.model.opt.replace(**opt))
    twin.model = model
    twin._models = {**env._models, "jax": model_picker(model, env.model_axes)}
    return twin


def exhaustive_solver(env):
    """``env`` whose solver runs all ``opt.iterations`` in every substep (``opt.tolerance =
    0``: no early exit). On a batch, MJX's solver loop runs until the slowest episode has
    converged; this is that loop's upper bound."""
    return solver_variant(env, tolerance=0.0)


def part_replay(bench: Bench, record: dict) -> None:
    """Physics on the loop's own trajectories: per batch, the loop (part 2's program) once,
    then the first min(--steps, T) of its executed actions replayed through the physics
    part's program (`make_scripted_rollout` on part 1's 8-gripper model, episodes on G0..G5
    with the loop's resets, decided episodes frozen as in the loop) against the expert in
    the same program, each with the solver as shipped
    and with every solver iteration run (`exhaustive_solver`), and with ``--replay-iterations``
    solver iterations if given; outcome counts of both for each solver."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs.tasks import outcomes as oc
    from envs.unroll import episode_keys_split, make_scripted_rollout

    plan = bench.plan
    config = bench.policy()[0]
    n_chunks = bench.n_chunks
    t_steps = n_chunks * config.n_action_steps
    recorder = bench.loop_program()
    # The 8-gripper model of part 1 (its indices 0..5 are the loop's G0..G5) over the physics
    # part's horizon: where part 1 ran at this batch, its compiled program is reused.
    env = bench.env8
    steps = min(plan.steps, t_steps)
    envs_by_solver = {"": env}
    if plan.exhaustive_solver and plan.backend == "jax":
        envs_by_solver["_all_iterations"] = exhaustive_solver(env)
    n, ls = plan.replay_iterations, plan.replay_ls_iterations
    if (n is not None or ls is not None) and plan.backend == "jax":
        suffix = (f"_iter{n}" if n is not None else "") + (f"_ls{ls}" if ls is not None else "")
        envs_by_solver[suffix] = solver_variant(env, iterations=n, ls_iterations=ls)
    for batch in plan.batches:
        params, rngs, configs, switches = bench.loop_args(batch)
        t0 = time.perf_counter()
        loop = recorder(params, rngs, configs, switches)
        actions = jax.block_until_ready(loop.actions[:, :steps])
        record_s = time.perf_counter() - t0
        # Through the host: the loop's output is committed to its device, and jit keys its
        # executables by the arguments' shardings, so a committed array would compile part
        # 1's program again (measured: 26 s of XLA compilation on CPU at batch 2).
        actions = jnp.asarray(np.asarray(actions))
        resets = jax.vmap(lambda k: episode_keys_split(k)[0])(rngs)
        row = record["per_batch"].setdefault(str(batch), {})
        row["replay_record_first_call_s"] = record_s
        for suffix, solver_env in envs_by_solver.items():
            run = make_scripted_rollout(solver_env, steps)
            for name, use in (("replay", True), ("expert6", False)):
                args = (resets, configs, actions, jnp.full((batch,), use))
                timing, out = _timing(run, args, plan.repeats, f"{name}{suffix} B={batch}")
                row[f"{name}_physics{suffix}_steady_s"] = timing["steady_s"]
                row[f"{name}_physics{suffix}_env_steps_per_s"] = batch * steps / timing["steady_s"]
                row[f"{name}{suffix}_outcomes"] = oc.count(np.asarray(out.outcome))
                if name == "replay":
                    row[f"replay{suffix}_compile_s"] = timing["compile_s"]
                    if steps == t_steps:
                        agree = np.asarray(out.outcome) == np.asarray(loop.outcome)
                        row[f"replay{suffix}_outcome_agreement"] = float(agree.mean())
        row["replay_steps"] = steps
        row["replay_over_expert6"] = (
            row["replay_physics_steady_s"] / row["expert6_physics_steady_s"]
        )
        if row.get("predict_dp_chunk_s") is not None:
            physics = row["replay_physics_steady_s"] * t_steps / steps
            row["breakdown"] = _breakdown(row, n_chunks, physics, "replay")
        bound = ""
        if "_all_iterations" in envs_by_solver:  # the JAX backend's solver only
            bound = (
                f" (every solver iteration: "
                f"{row['replay_physics_all_iterations_env_steps_per_s']:,.0f} / "
                f"{row['expert6_physics_all_iterations_env_steps_per_s']:,.0f})"
            )
        print(
            f"replay B={batch}: the loop's actions {row['replay_physics_env_steps_per_s']:,.0f}, "
            f"the expert's {row['expert6_physics_env_steps_per_s']:,.0f} env-steps/s{bound}; "
            f"{steps} of {t_steps} steps",
            flush=True,
        )
        if bench.save is not None:
            bench.save()


class EpisodePolicy:
    """The actions of one C MuJoCo episode from the jitted single-episode policy, drawn as the
    compiled loop draws them: a chunk every ``n_action_steps`` control steps from the last
    ``n_obs_steps`` observations (the first repeated at the start), the chunk's key
    ``fold_in(key, chunk)``, the ``grasped`` flag from the jaw opening and the controller's
    target height against the flange's. Call it once per control step with that step's
    observation and controller target; ``policy_s`` sums the time spent in the policy."""

    def __init__(self, bench: Bench, env, key, switch, context):
        config, self.params, self.normalizer, _ = bench.policy()
        self.single = bench.predict()[0]
        self.to, self.ta = config.n_obs_steps, config.n_action_steps
        self.width, self.width_index = env.grasp_width, env.obs_layout.width
        self.key, self.switch, self.context = key, switch, context
        self.history = self.actions = None
        self.policy_s = 0.0

    def __call__(self, t: int, obs, target):
        """The action [7] (float64) of control step ``t``."""
        import jax.numpy as jnp
        import numpy as np

        from envs.tasks import outcomes as oc
        from envs.tasks.base import OBS_FLANGE_Z

        if self.history is None:
            self.history = np.repeat(obs[None], self.to, 0)
        else:
            self.history = np.concatenate([self.history[1:], obs[None]])
        if t % self.ta == 0:
            opening = obs[self.width_index]
            width = self.width
            grasped = float(oc.MISS_RATIO * width <= opening <= width + oc.RELEASE_MARGIN)
            tp = time.perf_counter()
            chunk = self.single(
                self.params,
                self.normalizer,
                jnp.asarray(self.history),
                self.key,
                t // self.ta,
                self.switch,
                self.context,
                jnp.float32(grasped),
                jnp.float32(target.pos[0, 2] - obs[OBS_FLANGE_Z]),
            )
            self.actions = np.asarray(chunk)[self.to - 1 : self.to - 1 + self.ta]
            self.policy_s += time.perf_counter() - tp
        return self.actions[t % self.ta].astype(np.float64)


def part_sequential(bench: Bench, record: dict) -> None:
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from benchmarks.perf import cpu_reference as ref

    plan = bench.plan
    env = bench.env_g0
    config, params, normalizer, _ = bench.policy()
    single, _ = bench.predict()
    to = config.n_obs_steps
    scene = ref.Scene(env, env.mj_models[0], 0)
    switch = bench.switch(METHOD)
    context = _first(bench.contexts(np.zeros(1, np.int32)))
    steps = bench.episode_steps
    pos, yaw, keys = bench.starts(env, 0, plan.sequential_episodes)

    def episode(e: int) -> dict:
        t_physics = 0.0
        policy = EpisodePolicy(bench, env, keys[e], switch, context)
        t0 = time.perf_counter()
        d = mujoco.MjData(scene.model)
        target = ref.reset(scene, d, pos[e], yaw[e])
        for t in range(steps):
            arm = ref.arm_state([scene], [d])
            obs = ref.observe([scene], arm)[0]
            a = policy(t, obs, target)[None]
            ctrl, target = ref.control([scene], arm, target, a[:, :6], a[:, 6])
            ctrl = ctrl[0]
            if scene.config.servo == "cubic":  # one reference row per substep
                ctrl, target = ref.servo_controls(scene, target, ctrl)
            tp = time.perf_counter()
            ref.substeps(scene, d, ctrl)
            t_physics += time.perf_counter() - tp
        wall = time.perf_counter() - t0
        return dict(wall_s=wall, policy_s=policy.policy_s, physics_s=t_physics)

    # Compile the single-observation policy before timing.
    say = progress_printer("sequential")
    say("compiling the single-episode policy ...")
    tc = time.perf_counter()
    hist0 = jnp.zeros((to, config.obs_dim), jnp.float32)
    zero = jnp.float32(0)
    np.asarray(single(params, normalizer, hist0, keys[0], 0, switch, context, zero, zero))
    compile_s = time.perf_counter() - tc
    say(f"compiled in {compile_s:.1f} s")
    runs = []
    for e in range(plan.sequential_episodes):
        runs.append(episode(e))
        say(f"episode {e + 1}/{plan.sequential_episodes}: {runs[-1]['wall_s']:.1f} s")
    wall = sum(r["wall_s"] for r in runs)
    n = len(runs)
    record["sequential"] = dict(
        episodes=n,
        steps_per_episode=steps,
        gripper="G0",
        policy_compile_s=compile_s,
        episode_s=wall / n,
        policy_s_per_episode=sum(r["policy_s"] for r in runs) / n,
        physics_s_per_episode=sum(r["physics_s"] for r in runs) / n,
        mujoco_version=mujoco.__version__,
    )
    record["sequential_episodes_per_s"] = n / wall
    print(f"sequential: {n / wall:.3f} episodes/s ({wall / n:.2f} s each)", flush=True)


def _first(tree):
    import jax

    return jax.tree_util.tree_map(lambda x: x[0], tree)


def part_threaded(bench: Bench, record: dict) -> None:
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import rollout

    from benchmarks.perf import cpu_reference as ref
    from envs.tasks import outcomes as oc
    from envs.tasks.base import OBS_FLANGE_Z

    plan = bench.plan
    env = bench.env6
    config, params, normalizer, _ = bench.policy()
    _, batched = bench.predict()
    to, ta = config.n_obs_steps, config.n_action_steps
    batch, nthread = plan.threaded_batch, plan.threads
    g = len(env.grippers)
    configs = np.arange(batch) % g
    by_config = [ref.Scene(env, env.mj_models[i], i) for i in range(g)]
    scenes = [by_config[c] for c in configs]
    models = [s.model for s in scenes]
    scratch = [mujoco.MjData(s.model) for s in by_config]
    contexts = bench.contexts(configs)
    switch = bench.switch(METHOD)
    width = env.grasp_width
    steps = bench.episode_steps
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(models[0], spec)
    pos, yaw, keys = bench.starts(env, 0, batch)

    # Compile the batched policy at this batch before timing.
    tc = time.perf_counter()
    hist0 = jnp.zeros((batch, to, config.obs_dim), jnp.float32)
    zeros = jnp.zeros((batch,), jnp.float32)
    np.asarray(batched(params, normalizer, hist0, keys, 0, switch, contexts, zeros, zeros))
    compile_s = time.perf_counter() - tc

    datas = [mujoco.MjData(models[0]) for _ in range(nthread)]
    t_policy = t_physics = 0.0
    with rollout.Rollout(nthread=nthread) as pool:
        t0 = time.perf_counter()
        state = np.empty((batch, nstate))
        out = np.empty((batch, env.n_substeps, nstate))
        starts = []
        for b in range(batch):
            d = scratch[configs[b]]
            starts.append(ref.reset(scenes[b], d, pos[b], yaw[b]))
            mujoco.mj_getState(models[b], d, state[b], spec)
        target = ref.stack_targets(starts)
        history = actions = None
        for t in range(steps):
            rows = []
            for b in range(batch):
                s, d = scenes[b], scratch[configs[b]]
                mujoco.mj_setState(s.model, d, state[b], spec)
                ref.kinematics(s, d)
                rows.append(ref.gather(s, d))
            arm = ref.stack(rows)
            obs = ref.observe(scenes, arm)
            if history is None:
                history = np.repeat(obs[:, None], to, axis=1)
            else:
                history = np.concatenate([history[:, 1:], obs[:, None]], axis=1)
            if t % ta == 0:
                opening = arm.opening
                grasped = (opening >= oc.MISS_RATIO * width) & (
                    opening <= width + oc.RELEASE_MARGIN
                )
                tp = time.perf_counter()
                chunk = batched(
                    params,
                    normalizer,
                    jnp.asarray(history),
                    keys,
                    t // ta,
                    switch,
                    contexts,
                    jnp.asarray(grasped, jnp.float32),
                    jnp.asarray(target.pos[:, 2] - obs[:, OBS_FLANGE_Z], jnp.float32),
                )
                actions = np.asarray(chunk)[:, to - 1 : to - 1 + ta].astype(np.float64)
                t_policy += time.perf_counter() - tp
            a = actions[:, t % ta]
            ctrl, target = ref.control(scenes, arm, target, a[:, :6], a[:, 6])
            ctrl, target = ref.servo_batch(scenes, target, ctrl)
            tp = time.perf_counter()
            pool.rollout(models, datas, state, ctrl, nstep=env.n_substeps, state=out)
            t_physics += time.perf_counter() - tp
            state = np.ascontiguousarray(out[:, -1])
        wall = time.perf_counter() - t0
    record["threaded"] = dict(
        batch=batch,
        threads=nthread,
        grippers=list(CATALOGUE),
        steps_per_episode=steps,
        policy_compile_s=compile_s,
        wall_s=wall,
        policy_s=t_policy,
        rollout_s=t_physics,
        host_s=wall - t_policy - t_physics,
        finite=bool(np.all(np.isfinite(state))),
    )
    record["threaded_peer_episodes_per_s"] = batch / wall
    record["threaded_threads"] = nthread
    print(
        f"threaded peer ({nthread} threads, B={batch}): {batch / wall:.2f} episodes/s",
        flush=True,
    )


def case1_args(pad_contact: str, backend: str = "jax") -> list[str]:
    """The case-1 sweep's arguments (with ``--pad-contact`` and ``--backend`` where they
    are not the defaults)."""
    return (
        CASE1_ARGS
        + ([] if pad_contact == "box" else ["--pad-contact", pad_contact])
        + ([] if backend == "jax" else ["--backend", backend])
    )


def part_sweep(bench: Bench, record: dict) -> None:
    import importlib

    args = case1_args(bench.plan.pad_contact, bench.plan.backend)
    wall = episodes = error = None
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "case1.csv")
        t0 = time.perf_counter()
        try:
            sweep = importlib.import_module("benchmarks.sweep")
            rc = sweep.main([*args, "--out", path])
        except SystemExit as err:
            rc = err.code
        except Exception as err:  # the sweep is developed separately: record, go on
            rc, error = None, f"{type(err).__name__}: {err}"
        elapsed = time.perf_counter() - t0
        if error is None and rc not in (0, None):
            error = f"benchmarks.sweep.main exited with {rc!r}"
        if error is None:
            try:
                with open(path, newline="") as f:
                    episodes = sum(int(float(row["episodes"])) for row in csv.DictReader(f))
                wall = elapsed
            except (OSError, KeyError, ValueError, TypeError) as err:
                error = f"reading the sweep CSV: {type(err).__name__}: {err}"
    record["case1_sweep_wall_s"] = wall
    record["case1_sweep_episodes"] = episodes if error is None else None
    record["case1_sweep_error"] = error
    record["case1_sweep_command"] = "python -m benchmarks.sweep " + shlex.join(args)
    print(
        f"case 1 sweep: {wall:.1f} s, {episodes} episodes"
        if error is None
        else f"case 1 sweep: not measured ({error})",
        flush=True,
    )


# --- record -----------------------------------------------------------------------------------

PART_KEYS = {
    "physics": ("physics_8grippers", "physics_8grippers_env_steps_per_s"),
    "loop": ("loop",),
    "replay": (),
    "sequential": ("sequential", "sequential_episodes_per_s"),
    "threaded": ("threaded", "threaded_peer_episodes_per_s", "threaded_threads"),
    "sweep": (
        "case1_sweep_wall_s",
        "case1_sweep_episodes",
        "case1_sweep_error",
        "case1_sweep_command",
    ),
}


def _header(plan: Plan, argv: list[str]) -> dict:
    from importlib.metadata import version

    import jax
    import mujoco

    device = jax.devices()[0]
    return dict(
        benchmark="throughput",
        task=plan.task,
        device=str(device.device_kind),
        platform=device.platform,
        device_count=jax.device_count(),
        jax_version=jax.__version__,
        jaxlib_version=version("jaxlib"),
        mujoco_version=mujoco.__version__,
        mujoco_mjx_version=version("mujoco-mjx"),
        git_sha=git_sha(),
        command=f"python -m {PROG} " + shlex.join(argv),
        host_cpus=os.cpu_count(),
        host_cpus_usable=len(os.sched_getaffinity(0)),
        load_average_1min=os.getloadavg()[0],
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        time_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        max_steps=plan.max_steps,
        physics_steps=plan.steps,
        repeats=plan.repeats,
        seed=plan.seed,
        pad_contact=plan.pad_contact,
        servo=plan.servo,
        backend=plan.backend,
        parts=list(plan.parts),
        notes=NOTES,
    )


def _merge(old: dict, new: dict, parts: tuple[str, ...]) -> dict:
    merged = dict(old)
    per_batch = {k: dict(v) for k, v in (old.get("per_batch") or {}).items()}
    for batch, row in new["per_batch"].items():
        per_batch.setdefault(batch, {}).update(row)
    for key, value in new.items():
        skipped = [p for p in PARTS if p not in parts and key in PART_KEYS[p]]
        if key in ("policy", "policy_config") and value is None:
            skipped = ["no policy part"]
        if key != "per_batch" and not skipped:
            merged[key] = value
    merged["parts"] = sorted(set(old.get("parts", [])) | set(parts), key=PARTS.index)
    merged["per_batch"] = dict(sorted(per_batch.items(), key=lambda kv: int(kv[0])))
    return merged


def _fmt(value, spec: str = ",.0f") -> str:
    return "-" if value is None else format(value, spec)


def table(record: dict) -> str:
    lines = [
        f"device {record['device']}, task {record['task']}, policy {record.get('policy')}",
        f"{'batch':>7} {'phys env-st/s':>14} {'phys steps/s':>14} {'loop env-st/s':>14} "
        f"{'loop ep/s':>10} {'compile phys/loop s':>20}",
    ]
    for batch, row in (record.get("per_batch") or {}).items():
        compile_s = (
            f"{_fmt(row.get('physics_compile_s'), '.1f')}/{_fmt(row.get('loop_compile_s'), '.1f')}"
        )
        lines.append(
            f"{batch:>7} {_fmt(row.get('physics_env_steps_per_s')):>14} "
            f"{_fmt(row.get('physics_steps_per_s')):>14} "
            f"{_fmt(row.get('loop_env_steps_per_s')):>14} "
            f"{_fmt(row.get('loop_episodes_per_s'), ',.1f'):>10} {compile_s:>20}"
        )
    p8 = record.get("physics_8grippers") or {}
    lines.append(
        f"physics, 8 grippers (B={p8.get('batch', '-')}): "
        f"{_fmt(record.get('physics_8grippers_env_steps_per_s'))} env-steps/s"
    )
    lines.append(
        f"sequential C MuJoCo: {_fmt(record.get('sequential_episodes_per_s'), '.3f')} ep/s"
    )
    threaded = record.get("threaded") or {}
    lines.append(
        f"threaded peer ({threaded.get('threads', '-')} threads, B={threaded.get('batch', '-')}): "
        f"{_fmt(record.get('threaded_peer_episodes_per_s'), '.2f')} ep/s"
    )
    if record.get("case1_sweep_error"):
        lines.append(f"case 1 sweep: not measured ({record['case1_sweep_error']})")
    elif record.get("case1_sweep_wall_s") is None:
        lines.append("case 1 sweep: skipped")
    else:
        lines.append(
            f"case 1 sweep: {record['case1_sweep_wall_s']:.1f} s for "
            f"{record['case1_sweep_episodes']} episodes"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    try:
        plan = validate(args)
    except ValueError as err:
        fail(f"{PROG}: error: {err}")

    # `validate` imported `envs`, which sets the XLA CPU flags before JAX makes its backend.
    import jax

    from envs.tasks.base import N_SUBSTEPS

    kind = str(jax.devices()[0].device_kind)
    out = plan.out or REPO / "results" / "perf" / f"{device_slug(kind)}.json"
    try:
        _can_write(out)
        old = _read_record(out) if plan.merge and out.exists() else None
        if old is not None and (old.get("device"), old.get("task")) != (kind, plan.task):
            raise ValueError(
                f"--merge: {str(out)!r} holds {old.get('task')!r} on {old.get('device')!r}, "
                f"this run is {plan.task!r} on {kind!r}"
            )
        if old is not None and old.get("backend", "jax") != plan.backend:
            raise ValueError(
                f"--merge: {str(out)!r} was measured with --backend "
                f"{old.get('backend', 'jax')}, this run uses {plan.backend}: "
                "write it to another --out"
            )
        if old is not None and old.get("pad_contact", "box") != plan.pad_contact:
            raise ValueError(
                f"--merge: {str(out)!r} was measured with --pad-contact "
                f"{old.get('pad_contact', 'box')}, this run uses {plan.pad_contact}: "
                "write it to another --out"
            )
        # a record from before the servo field ran the servos of the time (hold)
        if old is not None and old.get("servo", "hold") != plan.servo:
            raise ValueError(
                f"--merge: {str(out)!r} was measured with the {old.get('servo', 'hold')!r} "
                f"joint servos, this run uses {plan.servo!r}: write it to another --out"
            )
    except ValueError as err:
        fail(f"{PROG}: error: {err}")

    bench = Bench(plan)
    record = _header(plan, argv)
    record["n_substeps"] = N_SUBSTEPS
    record["policy"] = record["policy_config"] = None
    # Merging: earlier rows seed this run's (the breakdown may use an earlier physics time).
    record["per_batch"] = {k: dict(v) for k, v in ((old or {}).get("per_batch") or {}).items()}
    if {"physics", "loop"} & set(plan.parts):
        for b in plan.batches:
            record["per_batch"].setdefault(str(b), {})
    for part in PARTS:
        for key in PART_KEYS[part]:
            record[key] = None
    if set(plan.parts) & set(POLICY_PARTS):
        try:
            config, _, _, label = bench.policy()
        except (OSError, ValueError, KeyError) as err:
            fail(f"{PROG}: error: loading the policy: {err}")
        record["policy"] = label
        record["policy_config"] = config.to_dict()
    runners = {
        "physics": part_physics,
        "loop": part_loop,
        "replay": part_replay,
        "sequential": part_sequential,
        "threaded": part_threaded,
        "sweep": part_sweep,
    }

    def save() -> dict:  # after every part and every physics batch: a kill keeps the rest
        full = _merge(old, record, plan.parts) if old is not None else record
        for row in full["per_batch"].values():
            row["compile_s"] = {
                k: row.get(f"{k}_compile_s") for k in ("physics", "loop", "predict")
            }
        write_json(out, full)
        return full

    bench.save = save
    for part in plan.parts:
        runners[part](bench, record)
        save()
    record = save()
    print(table(record))
    with contextlib.suppress(ValueError):
        out = out.relative_to(Path.cwd())
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
