"""The paper's experiments as sweeps: Table I cases 1-3, push, pour, the gripper heatmap.

    python -m benchmarks.reproduce --list               # the experiments and their commands
    python -m benchmarks.reproduce case1 case3          # run some (resumable sweeps)
    python -m benchmarks.reproduce all --episodes 100   # everything, into results/sweeps/

Each experiment is one `benchmarks.sweep` call with its own CSV under ``--out-dir`` (so a
rerun resumes it) plus, for push and pour, the refined-vs-unrefined trajectory figure of
`benchmarks.tools.plot_trajectory`. The commands are printed before they run, and each output
regenerates from that command alone. Table I's cases come twice: ``caseN`` with every state
row, and ``caseN_vision`` with the paper's rows (the point-cloud policies beside the state ones).
"""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.common import OneLineParser, fail

ALL = "dp,dp_adapt,dp_proj,dp_ap,dp_ap_posthoc,dp_ap_all,dp_guided,bc,oracle"
TABLE_I = "dp,dp_ap,dp3,dp3_ap,ours_wo_ap,ours,bc,oracle"  # the paper's rows, and the expert
EXPERIMENTS = {  # name -> (sweep arguments, trajectory figure arguments or None)
    "case1": (
        "--task pick_place --robot franka --object block --platform-h 0.09 "
        f"--grippers G0,G1,G2,G3,G4,G5 --methods {ALL}",
        None,
    ),
    "case1_joint": (  # case 1 from the robot's home joints (the TCP start moves with d)
        "--task pick_place --robot franka --object block --platform-h 0.09 --start-pose joint "
        f"--grippers G0,G1,G2,G3,G4,G5 --methods {ALL}",
        None,
    ),
    "case2": (
        "--task pick_place --robot franka --object banana --platform-h 0.09 "
        f"--grippers G0,G1,G2,G3,G4,G5 --methods {ALL}",
        None,
    ),
    "case3": (
        "--task pick_place --robot kuka --object block --platform-h 0.22 "
        f"--grippers G5,G6 --methods {ALL}",
        None,
    ),
    # Table I with every paper row: the state rows beside the point-cloud policy (DP3) and the
    # point-cloud policy with the grasp map G*prob (`ours`), all in one program
    "case1_vision": (
        "--task pick_place --robot franka --object block --platform-h 0.09 "
        f"--grippers G0,G1,G2,G3,G4,G5 --methods {TABLE_I}",
        None,
    ),
    "case2_vision": (
        "--task pick_place --robot franka --object banana --platform-h 0.09 "
        f"--grippers G0,G1,G2,G3,G4,G5 --methods {TABLE_I}",
        None,
    ),
    "case3_vision": (
        "--task pick_place --robot kuka --object block --platform-h 0.22 "
        f"--grippers G5,G6 --methods {TABLE_I}",
        None,
    ),
    "push_franka": (
        f"--task push --robot franka --grippers G0,G1,G5 --methods {ALL}",
        "--task push --robot franka --gripper G1 --methods dp,dp_ap",
    ),
    "push_kuka": (
        f"--task push --robot kuka --grippers G6 --methods {ALL}",
        "--task push --robot kuka --gripper G6 --methods dp,dp_ap",
    ),
    "pour_franka": (
        f"--task pour --robot franka --grippers G0,G2,G5 --methods {ALL}",
        "--task pour --robot franka --gripper G2 --methods dp,dp_ap",
    ),
    "pour_kuka": (
        f"--task pour --robot kuka --grippers G5,G6 --methods {ALL}",
        "--task pour --robot kuka --gripper G6 --methods dp,dp_ap",
    ),
    "heatmap": (
        "--task pick_place --robot franka --object block --platform-h 0.09 "
        "--grid tcp_offset=0.06:0.24:10,max_opening=0.06:0.12:4 "
        "--methods dp,dp_adapt,dp_proj,dp_ap",
        None,
    ),
}


# The experiments whose shipped record was run with earlier task defaults than today's: their
# commands add those defaults and the policies trained under them (sweep arguments, figure
# arguments), so that each still reproduces its shipped record. None today: every record runs
# the cubic servos (and pour's pot sideways) with the default policies
# (results/README.md, "The cubic default"); the earlier runs are kept as `<name>_hold.*`.
HOLD: dict[str, tuple[str, str]] = {}


def commands(name: str, episodes: int, seed: int, out_dir: Path) -> list[list[str]]:
    """The argument lists of ``name``: its sweep, then its figure (if any), with `HOLD`'s
    arguments where it names the experiment."""
    sweep, figure = EXPERIMENTS[name]
    if name in HOLD:
        sweep_pins, figure_pins = HOLD[name]
        sweep = f"{sweep} {sweep_pins}"
        figure = f"{figure} {figure_pins}" if figure else None
    out = [
        [
            "benchmarks.sweep",
            *sweep.split(),
            "--episodes",
            str(episodes),
            "--seed",
            str(seed),
            "--out",
            str(out_dir / f"{name}.csv"),
        ]
    ]
    if figure:
        png = out_dir / f"{name}_trajectory.png"
        out.append(["benchmarks.tools.plot_trajectory", *figure.split(), "--out", str(png)])
    return out


def main(argv: list[str] | None = None) -> int:
    import importlib

    parser = OneLineParser(prog="benchmarks.reproduce", description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help=f"experiments, or all: {', '.join(EXPERIMENTS)}")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per cell")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", default="results/sweeps")
    parser.add_argument("--list", action="store_true", help="print the commands, run nothing")
    args = parser.parse_args(argv)
    names = list(EXPERIMENTS) if args.names in ([], ["all"]) else args.names
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        fail(
            f"benchmarks.reproduce: error: unknown experiment {unknown[0]!r}; known: all, "
            + ", ".join(EXPERIMENTS)
        )
    from envs.checks import check_range

    try:
        check_range("--episodes", args.episodes, 1, None, integer=True)
    except ValueError as err:
        fail(f"benchmarks.reproduce: error: {err}")
    plan = [c for n in names for c in commands(n, args.episodes, args.seed, Path(args.out_dir))]
    for cmd in plan:
        print("python -m " + " ".join(cmd), flush=True)
    if args.list:
        return 0
    for module, *rest in plan:
        code = importlib.import_module(module).main(rest)
        if code:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(main())
