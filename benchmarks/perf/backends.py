"""The scripted expert under both physics backends, side by side: outcomes, trajectories, time.

    python -m benchmarks.perf.backends --task pour --robot kuka --grippers G5,G6 --episodes 4 \
        [--option servo=cubic ...] [--seed 0] [--repeats 1] --out results/perf/backends_cpu.json

Runs the same episodes (keys, grippers, task config) through one `make_scripted_rollout`
program per backend (`envs.physics`: ``jax`` and ``warp``) and records, per backend, the
outcome counts, the first call's time (compile included) and the steady time of
``--repeats`` more calls, and, between the two, how many episodes end alike and how far the
observations drift apart (the largest difference in the flange and object positions, over the
whole episode and over its first ``--early`` steps). ``--out`` gains one entry per scene
(task, robot, grippers, options); an existing entry of the same scene is replaced, the others
are kept. Bad input exits with code 2 and one line before anything is compiled.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from benchmarks.common import (
    MAX_EPISODES,
    MAX_SEED,
    OneLineParser,
    check_output_file,
    check_scene,
    fail,
    parse_task_options,
)

PROG = "benchmarks.perf.backends"
BACKENDS = ("jax", "warp")


def _parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pick_place")
    p.add_argument("--robot", default="franka")
    p.add_argument("--grippers", default="G0,G1")
    p.add_argument("--episodes", type=int, default=4, help="episodes in all (grippers cycled)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1, help="steady calls after the first")
    p.add_argument("--early", type=int, default=24, help="steps of the early comparison")
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="task config field"
    )
    p.add_argument("--out", required=True, help="JSON path")
    return p


def validate(args) -> dict:
    from benchmarks.common import check_backend_flag
    from envs.checks import check_range
    from envs.tasks import make_config

    grippers = [g.strip() for g in args.grippers.split(",") if g.strip()]
    if not grippers:
        raise ValueError("--grippers is empty")
    for g in grippers:
        check_scene(args.task, args.robot, g)
    check_range("--episodes", args.episodes, 1, MAX_EPISODES, integer=True)
    check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
    check_range("--repeats", args.repeats, 0, 100, integer=True)
    options = parse_task_options("--option", args.option)
    config = make_config(args.task, **options)
    check_range("--early", args.early, 1, config.max_steps, integer=True)
    check_backend_flag("warp")
    out = Path(args.out)
    if out.suffix != ".json":
        raise ValueError(f"--out {args.out!r}: expected a path ending in .json")
    check_output_file("--out", out)
    record = {"scenes": []}
    if out.exists():
        import json

        try:
            record = json.loads(out.read_text())
            assert isinstance(record["scenes"], list)
        except (ValueError, KeyError, TypeError, AssertionError):
            raise ValueError(f"--out {args.out!r} is not a {PROG} record") from None
    return {"grippers": grippers, "options": options, "out": out, "record": record}


def run_backend(task, robot, grippers, options, backend, episodes, seed, repeats) -> dict:
    """One backend's expert episodes: outcomes, timings and the trace the comparison reads."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import envs
    from envs.tasks import OUTCOMES
    from envs.tasks.base import ACTION_SIZE
    from envs.unroll import episode_keys, make_scripted_rollout

    env = envs.load(task, robot, grippers, backend=backend, **options)
    run = make_scripted_rollout(env)
    rngs = episode_keys(seed, 0, episodes)
    configs = jnp.arange(episodes, dtype=jnp.int32) % len(grippers)
    args = (rngs, configs, jnp.zeros((episodes, env.max_steps, ACTION_SIZE)))
    args = (*args, jnp.zeros(episodes, bool))
    print(f"{backend}: compiling and running {episodes} episodes", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(*args))
    first = time.perf_counter() - t0
    steady = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(*args))
        steady.append(time.perf_counter() - t0)
    outcome = np.asarray(out.outcome)
    steps = episodes * env.max_steps
    result = {
        "outcomes": {name: int((outcome == i).sum()) for i, name in enumerate(OUTCOMES)},
        "first_call_s": round(first, 2),
        "steady_s": round(float(np.median(steady)), 3) if steady else None,
        "env_steps_per_s": round(steps / float(np.median(steady)), 1) if steady else None,
    }
    print(f"{backend}: {result}", file=sys.stderr, flush=True)
    trace = {
        "outcome": outcome,
        "length": np.asarray(out.length),
        "obs": np.asarray(out.trace["obs_before"]),
    }
    return result, trace


def compare(a: dict, b: dict, early: int) -> dict:
    """How far backend b's episodes are from backend a's."""
    import numpy as np

    from envs.tasks.base import OBS_FLANGE_POS, OBS_OBJECT_POS

    def drift(t: slice) -> dict:
        return {
            name: round(float(np.abs(b["obs"][:, t, part] - a["obs"][:, t, part]).max()), 5)
            for name, part in (("flange_pos_m", OBS_FLANGE_POS), ("object_pos_m", OBS_OBJECT_POS))
        }

    return {
        "same_outcome": int((a["outcome"] == b["outcome"]).sum()),
        "episodes": int(a["outcome"].size),
        "max_length_difference": int(np.abs(a["length"] - b["length"]).max()),
        "max_drift": drift(slice(None)),
        f"max_drift_first_{early}_steps": drift(slice(0, early)),
    }


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        found = validate(args)
    except ValueError as err:
        fail(f"{PROG}: error: {err}")
    import json

    import jax

    from dpadapt_jax.files import write_json

    grippers, options, out = found["grippers"], found["options"], found["out"]
    results, traces = {}, {}
    for backend in BACKENDS:
        results[backend], traces[backend] = run_backend(
            args.task,
            args.robot,
            grippers,
            options,
            backend,
            args.episodes,
            args.seed,
            args.repeats,
        )
    entry = {
        "task": args.task,
        "robot": args.robot,
        "grippers": grippers,
        "options": options,
        "episodes": args.episodes,
        "seed": args.seed,
        **results,
        "warp_vs_jax": compare(traces["jax"], traces["warp"], args.early),
        "device": str(jax.devices()[0].device_kind),
        "jax_version": jax.__version__,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    record = found["record"]
    key = (args.task, args.robot, grippers, options)
    record["scenes"] = [
        s for s in record["scenes"] if (s["task"], s["robot"], s["grippers"], s["options"]) != key
    ] + [entry]
    write_json(out, record, indent=1)
    print(json.dumps(entry["warp_vs_jax"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
