"""Table I side by side: the paper's success rates beside this benchmark's, per case and row.

    python -m benchmarks.tools.table1 --case1 results/sweeps/case1_vision.csv \
        --case2 results/sweeps/case2_vision.csv --case3 results/sweeps/case3_vision.csv \
        --out results/sweeps/table1.md

Each cell reads ``paper / ours``: the paper's rate (5 real-robot trials a cell) and the
sweep's (its episodes a cell, with the Wilson interval). A row or gripper the paper did not
run is "-"; a cell the sweep did not run is blank. The paper's values are Table I of
"Adaptation-projection for diffusion policies across manipulators" (Case 1: Franka, seen
block, 9 cm platform; case 2: Franka, unseen banana; case 3: Kuka, block, 22 cm platform).
"""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.common import OneLineParser, fail

GRIPPERS = ("G0", "G1", "G2", "G3", "G4", "G5", "G6")
# (paper row name, this benchmark's method)
ROWS = (
    ("Diffusion Policy", "dp"),
    ("Diffusion Policy 3D", "dp3"),
    ("DP + AP", "dp_ap"),
    ("DP 3D + AP", "dp3_ap"),
    ("BC-z", "bc"),
    ("Ours w/o AP", "ours_wo_ap"),
    ("Ours w/o G*prob", "dp3_ap"),
    ("Ours", "ours"),
    ("scripted expert (not in the paper)", "oracle"),
)
NA = None  # a cell the paper did not run
# The paper's Table I (percent).
PAPER = {
    "case1": {
        "dp": (20, 0, 60, 40, 0, 40, NA),
        "dp3": (20, 0, 60, 60, 0, 0, NA),
        "dp_ap": (100, NA, NA, NA, NA, NA, NA),
        "dp3_ap": (80, NA, NA, NA, NA, NA, NA),
        "bc": (20, 0, 20, 20, 0, 0, NA),
        "ours_wo_ap": (100, 0, 60, 40, 0, 0, NA),
        "ours_wo_gprob": (80, 20, 40, 80, 100, 0, NA),
        "ours": (100, 80, 100, 80, 100, 100, NA),
    },
    "case2": {
        "dp": (20, 0, 40, 60, 40, 20, NA),
        "dp3": (20, 0, 40, 40, 20, 0, NA),
        "ours_wo_ap": (80, 0, 40, 40, 0, 20, NA),
        "ours_wo_gprob": (60, 0, 40, 60, 40, 0, NA),
        "ours": (80, 60, 100, 60, 60, 60, NA),
    },
    "case3": {
        "dp": (NA, NA, NA, NA, NA, 0, 0),
        "dp3": (NA, NA, NA, NA, NA, 0, 0),
        "ours": (NA, NA, NA, NA, NA, 80, 80),
    },
}


def _paper_key(name: str, method: str) -> str:
    return "ours_wo_gprob" if name == "Ours w/o G*prob" else method


def table(case: str, rows: list[dict]) -> list[str]:
    """Markdown lines of one case: the paper's rate / the sweep's (interval)."""
    ours = {(r["method"], r["gripper"]): r for r in rows}
    grippers = [g for g in GRIPPERS if any((m, g) in ours for NA, m in ROWS)]
    lines = [
        "| row (method) | " + " | ".join(grippers) + " |",
        "|---|" + "---|" * len(grippers),
    ]
    for name, method in ROWS:
        paper = PAPER[case].get(_paper_key(name, method))
        cells = []
        for g in grippers:
            p = paper[GRIPPERS.index(g)] if paper else None
            r = ours.get((method, g))
            left = "-" if p is None else f"{p:g}"
            if r is None:
                right = ""
            else:
                rate = 100 * float(r["success_rate"])
                lo, hi = 100 * float(r["ci_low"]), 100 * float(r["ci_high"])
                right = f"{rate:.0f} [{lo:.0f}, {hi:.0f}]"
            cells.append(f"{left} / {right}" if right else left)
        if paper is None and not any((method, g) in ours for g in grippers):
            continue  # neither the paper nor the sweep ran this row
        lines.append(f"| {name} (`{method}`) | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    from benchmarks.report import read_rows

    p = OneLineParser(prog="benchmarks.tools.table1", description=__doc__.splitlines()[0])
    for case in PAPER:
        p.add_argument(f"--{case}", help=f"the {case} sweep's CSV")
    p.add_argument("--out", help="write the Markdown here (default: print it)")
    args = p.parse_args(argv)
    given = {c: getattr(args, c) for c in PAPER if getattr(args, c)}
    if not given:
        fail("benchmarks.tools.table1: error: give at least one of --case1, --case2, --case3")
    for case, path in given.items():
        if not Path(path).is_file():
            fail(f"benchmarks.tools.table1: error: --{case} {path!r} is not a file")
    if args.out is not None and Path(args.out).suffix != ".md":
        fail(f"benchmarks.tools.table1: error: --out {args.out!r}: expected a .md path")
    out = [
        "Table I: the paper's success rate (5 trials) / this benchmark's (Wilson 95% interval), %.",
        "",
    ]
    titles = {
        "case1": "Case 1: Franka, block (seen), 9 cm platform",
        "case2": "Case 2: Franka, banana (unseen), 9 cm platform",
        "case3": "Case 3: Kuka (unseen), block, 22 cm platform",
    }
    for case, path in given.items():
        try:
            rows = read_rows(Path(path))
        except ValueError as err:
            fail(f"benchmarks.tools.table1: error: --{case} {path!r}: {err}")
        out += [f"**{titles[case]}** (`{Path(path).name}`)", "", *table(case, rows), ""]
    text = "\n".join(out)
    if args.out is None:
        print(text)
    else:
        from dpadapt_jax.files import write_atomic

        write_atomic(Path(args.out), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
