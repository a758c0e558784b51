"""`python -m benchmarks.sweep`: success-rate sweeps over methods x gripper grids.

The compiled evaluation loop and the CSV/Markdown/PNG outputs are built on top of the tasks,
the policy and the projection (tracked in the project's issues). Until then this entry point
lists what the benchmark can already build: robots, the gripper catalogue and the tasks.
"""

from __future__ import annotations

import argparse
import sys


def catalogue_table() -> str:
    from envs import GRIPPERS, ROBOTS, TASKS

    lines = [
        "robots: "
        + ", ".join(
            f"{r.name} (payload {r.payload} kg, max tool {r.max_tool_mass} kg)"
            for r in ROBOTS.values()
        ),
        "tasks: " + ", ".join(TASKS),
        "",
        f"{'id':<4}{'tcp_offset':>11}{'max_opening':>12}{'mass':>7}  robots",
    ]
    for g in GRIPPERS.values():
        robots = [r.name for r in ROBOTS.values() if g.mass <= r.max_tool_mass]
        lines.append(
            f"{g.name:<4}{g.tcp_offset:>11.4f}{g.max_opening:>12.3f}{g.mass:>7.2f}  "
            + ",".join(robots)
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sweep", description=__doc__)
    parser.parse_args(argv)
    print(catalogue_table())
    print("\nevaluation sweeps: not available yet in this version (see README, Status)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
