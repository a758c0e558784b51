"""Contacts and constraint rows per world, allocated and active, phase by phase.

    python -m benchmarks.perf.contacts --task pick_place --robot franka \
        --grippers G0,G1,G2,G3,G4,G5 --episodes 4 --out results/perf/contacts_cpu.json

MJX's JAX backend allocates one contact slot per possible contact point of every explicit
contact pair of the scene (`envs.props`: no geom collides by contype/conaffinity) and the
constraint rows that go with them, whether or not they touch; MJX-Warp sizes its buffers from
``naconmax`` (contacts over all worlds) and ``njmax`` (rows per world). This tool runs the
scripted expert's episodes and, at every physics substep, counts the contacts within their
margin and the constraint rows with a non-zero Jacobian (the rows the solver works on), then
reports both per phase of the expert's path against what is allocated, with the sizes that
would cover the measured maxima with a margin (`HEADROOM`).

The substeps are the task's own (`Task.substeps`, servos and all), counted after each; the
next control step starts from `Task.step`'s result. Counts match C MuJoCo's ``ncon`` and
``nefc`` on the same state (tests/test_contacts.py). ``--backend warp`` counts what MJX-Warp
uses (the contacts holding constraint rows, and ``nefc``) with its capacities as shipped
(`envs.physics.WarpSizes`); ``--option KEY=VALUE`` sets a task config field (e.g.
``servo=cubic``).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from benchmarks.common import OneLineParser, check_output_file, fail

HEADROOM = 1.5  # suggested buffer / measured maximum
# The scripted pick-and-place path's segments (`envs.tasks.experts.pick_place`), in steps.
PICK_PLACE_PHASES = (
    ("approach", 16),
    ("descend", 10),
    ("close", 5),
    ("lift", 8),
    ("carry", 12),
    ("lower", 8),
    ("open", 4),
    ("retreat", 6),
)


def phase_of(task: str, t: int) -> str:
    """The expert's phase at control step ``t`` (pick_place), else "all"."""
    if task != "pick_place":
        return "all"
    begin = 0
    for name, steps in PICK_PLACE_PHASES:
        if t < begin + steps:
            return name
        begin += steps
    return "after"


def counting_program(env, n_steps: int):
    """jit(vmap) of one episode: [T, n_substeps] active contacts and rows
    (`envs.physics.active_counts` of every substep of `Task.substeps`)."""
    import jax

    from envs.batching import batched
    from envs.physics import active_counts

    def episode(rng, config):
        state = env.reset(rng, config)

        def control_step(state, _):
            action = env.expert(state)
            counts = env.substeps(state, action, probe=active_counts)[-1]
            return env.step(state, action), (counts, state.done)

        _, (counts, done) = jax.lax.scan(control_step, state, None, length=n_steps)
        return counts[0], counts[1], done

    return jax.jit(batched(episode))


def summarize(task, contacts, rows, done) -> dict:
    """Per phase: max and mean active contacts and rows over live substeps."""
    import numpy as np

    live = ~np.asarray(done)  # [B, T]
    out = {}
    for t in range(live.shape[1]):
        name = phase_of(task, t)
        sel = live[:, t]
        if not sel.any():
            continue
        c, r = np.asarray(contacts)[sel, t], np.asarray(rows)[sel, t]
        entry = out.setdefault(name, {"substeps": 0, "contacts": [], "rows": []})
        entry["substeps"] += int(c.size)
        entry["contacts"].append(c.reshape(-1))
        entry["rows"].append(r.reshape(-1))
    summary = {}
    for name, e in out.items():
        c, r = np.concatenate(e["contacts"]), np.concatenate(e["rows"])
        summary[name] = {
            "substeps": e["substeps"],
            "contacts_max": int(c.max()),
            "contacts_mean": round(float(c.mean()), 2),
            "rows_max": int(r.max()),
            "rows_mean": round(float(r.mean()), 2),
        }
    return summary


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="benchmarks.perf.contacts", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pick_place")
    p.add_argument("--robot", default="franka")
    p.add_argument("--grippers", default="G0,G1,G2,G3,G4,G5")
    p.add_argument("--episodes", type=int, default=4, help="episodes per gripper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="jax", help="jax (default) or warp")
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="task config field"
    )
    p.add_argument("--out", required=True, help="JSON path")
    args = p.parse_args(argv)
    try:
        from benchmarks.common import check_backend_flag, check_scene, parse_task_options
        from envs.checks import check_range
        from envs.tasks import make_config

        grippers = [g.strip() for g in args.grippers.split(",") if g.strip()]
        if not grippers:
            raise ValueError("--grippers is empty")
        for g in grippers:
            check_scene(args.task, args.robot, g)
        check_range("--episodes", args.episodes, 1, 4096, integer=True)
        check_backend_flag(args.backend)
        options = parse_task_options("--option", args.option)
        make_config(args.task, **options)  # bad fields now, not after a compile
        out = Path(args.out)
        if out.suffix != ".json":
            raise ValueError(f"--out {args.out!r}: expected a path ending in .json")
        check_output_file("--out", out)
    except ValueError as err:
        fail(f"benchmarks.perf.contacts: error: {err}")
    import jax
    import numpy as np

    import envs
    from dpadapt_jax.files import write_json
    from envs.unroll import episode_keys

    env = envs.load(args.task, args.robot, grippers, backend=args.backend, **options)
    n = len(grippers) * args.episodes
    configs = np.repeat(np.arange(len(grippers), dtype=np.int32), args.episodes)
    keys = episode_keys(args.seed, 0, args.episodes)
    keys = np.tile(np.asarray(keys), (len(grippers), 1))
    print(f"compiling {n} episodes of {env.max_steps} control steps", file=sys.stderr)
    t0 = time.perf_counter()
    contacts, rows, done = counting_program(env, env.max_steps)(keys, configs)
    jax.block_until_ready(contacts)
    wall = time.perf_counter() - t0
    if args.backend == "warp":
        allocated = {"contacts": env.warp_sizes.contacts, "rows": env.warp_sizes.rows}
    else:
        allocated = {
            "contacts": int(env.init_data._impl.contact.dist.shape[-1]),
            "rows": int(env.init_data._impl.efc_J.shape[-2]),
        }
    per_gripper = {}
    for i, g in enumerate(grippers):
        sel = configs == i
        per_gripper[g] = summarize(args.task, contacts[sel], rows[sel], done[sel])
    overall = summarize(args.task, contacts, rows, done)
    c_max = max(v["contacts_max"] for v in overall.values())
    r_max = max(v["rows_max"] for v in overall.values())
    result = {
        "task": args.task,
        "robot": args.robot,
        "backend": args.backend,
        "options": options,
        "grippers": grippers,
        "episodes_per_gripper": args.episodes,
        "allocated_per_world": allocated,
        "active_per_world_max": {"contacts": c_max, "rows": r_max},
        "suggested": {
            "njmax": math.ceil(HEADROOM * r_max),
            "naconmax_per_world": math.ceil(HEADROOM * c_max),
            "headroom": HEADROOM,
        },
        "phases": overall,
        "per_gripper": per_gripper,
        "device": str(jax.devices()[0].device_kind),
        "jax_version": jax.__version__,
        "wall_s": round(wall, 1),
    }
    write_json(out, result, indent=1)
    print(
        f"allocated {allocated['contacts']} contacts / {allocated['rows']} rows per world; "
        f"active at most {c_max} / {r_max}; wrote {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
