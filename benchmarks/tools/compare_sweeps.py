"""Which cells moved: two sweep CSVs of the same cells side by side, with a test per cell.

    python -m benchmarks.tools.compare_sweeps results/sweeps/case3.csv \
        results/sweeps/case3_cubic_cpu.csv --out results/sweeps/case3_cubic_vs_hold.md
    python -m benchmarks.tools.compare_sweeps BEFORE.csv AFTER.csv --check   # exit 1 if any moved

For every cell in both files (keyed as the CSV keys them: scene, gripper, grid lengths,
method): the two success rates with their Wilson 95% intervals, the change in points with
Newcombe's hybrid score interval (from the two Wilson intervals), the two-sided p-value of
Fisher's exact test on the 2x2 table of successes and failures, and the dominant failure of
each. A cell *moved* when p < ``--alpha`` (0.05). The test treats the two sweeps as
independent samples; a sweep of this benchmark gives episode e of every cell the same
initial state and noise (common random numbers), so two sweeps of one seed are paired, and
an unpaired test is the conservative one. With many cells, about alpha x cells of them show
p < alpha by chance alone: the footer says how many that is.

Cells in only one file are listed, not compared. Bad input (a missing or malformed CSV, no
cell in common, an ``--out`` that is not a .md path, alpha outside (0, 1)) prints one line and
exits with code 2 before anything is written.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from benchmarks.common import OneLineParser, fail

PROG = "benchmarks.tools.compare_sweeps"
SCENE_FIELDS = ("task", "robot", "object", "platform_h")


def newcombe(s1: int, n1: int, s2: int, n2: int) -> tuple[float, float, float]:
    """The difference of proportions s2/n2 - s1/n1 and its 95% interval (Newcombe's hybrid
    score method, from the two Wilson intervals)."""
    from benchmarks.report import wilson

    p1, p2 = s1 / n1, s2 / n2
    l1, u1 = wilson(s1, n1)
    l2, u2 = wilson(s2, n2)
    d = p2 - p1
    return d, d - math.hypot(p2 - l2, u1 - p1), d + math.hypot(u2 - p2, p1 - l1)


def fisher_p(s1: int, n1: int, s2: int, n2: int) -> float:
    """Two-sided p-value of Fisher's exact test: successes and failures of the two cells."""
    from scipy.stats import fisher_exact

    return float(fisher_exact([[s1, n1 - s1], [s2, n2 - s2]]).pvalue)


def compare(before: list[dict], after: list[dict], alpha: float = 0.05) -> dict:
    """The cells of both (in ``after``'s order) with their comparison, and those in one."""
    from benchmarks.report import row_key

    old = {row_key(r): r for r in before}
    new = {row_key(r): r for r in after}
    cells = []
    for key, b in new.items():
        a = old.get(key)
        if a is None:
            continue
        s1, n1 = int(a["successes"]), int(a["episodes"])
        s2, n2 = int(b["successes"]), int(b["episodes"])
        d, lo, hi = newcombe(s1, n1, s2, n2)
        p = fisher_p(s1, n1, s2, n2)
        cells.append(
            dict(key=key, before=a, after=b, change=d, low=lo, high=hi, p=p, moved=p < alpha)
        )
    return dict(
        cells=cells,
        only_before=[k for k in old if k not in new],
        only_after=[k for k in new if k not in old],
        alpha=alpha,
    )


def _label(row: dict, show_scene: bool) -> str:
    scene = " ".join(row[f] for f in SCENE_FIELDS if row[f]) + ", " if show_scene else ""
    return f"{scene}{row['gripper']}, `{row['method']}`"


def _points(fraction: float) -> str:
    """A signed change in percentage points, rounded (no "-0")."""
    return f"{int(round(100 * fraction)):+d}"


def _by_method(keys: list[tuple]) -> str:
    """Cell keys as "`method` on gripper, gripper; ..." in their order."""
    from benchmarks.report import KEY_FIELDS

    gripper, method = KEY_FIELDS.index("gripper"), KEY_FIELDS.index("method")
    grouped: dict[str, list[str]] = {}
    for k in keys:
        grouped.setdefault(k[method], []).append(k[gripper])
    return "; ".join(f"`{m}` on {', '.join(g)}" for m, g in grouped.items())


def _source(path: Path, rows: list[dict]) -> str:
    def one(field):
        values = sorted({r[field] for r in rows})
        return values[0] if len(values) == 1 else "/".join(values)

    return f"`{path.name}` (git {one('git_sha')}, {one('device')}, jax {one('jax_version')})"


def markdown(result: dict, paths: tuple[Path, Path], rows: tuple[list, list]) -> str:
    """The comparison as Markdown: a header naming both files, one table row per cell, the
    count of moved cells against chance, and the cells in one file only."""
    from benchmarks.report import dominant_failure, entry

    cells, alpha = result["cells"], result["alpha"]
    scenes = {tuple(c["after"][f] for f in SCENE_FIELDS) for c in cells}
    show_scene = len(scenes) > 1
    lines = [
        f"Before: {_source(paths[0], rows[0])}; after: {_source(paths[1], rows[1])}.",
        "",
        "| cell | before % | after % | change, points [95%] | p (Fisher) | moved | "
        "dominant failure before -> after |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        a, b = c["before"], c["after"]
        change = f"{_points(c['change'])} [{_points(c['low'])}, {_points(c['high'])}]"
        lines.append(
            f"| {_label(b, show_scene)} | {entry(a)} | {entry(b)} | {change} | {c['p']:.3g} | "
            f"{'**yes**' if c['moved'] else 'no'} | {dominant_failure(a) or '-'} -> "
            f"{dominant_failure(b) or '-'} |"
        )
    moved = sum(c["moved"] for c in cells)
    lines += [
        "",
        f"{len(cells)} cells in both; {moved} moved (p < {alpha:g}); about "
        f"{alpha * len(cells):.1f} would by chance alone if nothing had. Fisher's test treats "
        "the sweeps as independent; episodes of one seed are paired (common random numbers), "
        "so it is the conservative test.",
    ]
    for name, keys in (("before", result["only_before"]), ("after", result["only_after"])):
        if keys:
            lines.append(f"Only {name}: {_by_method(keys)}.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from benchmarks.report import read_rows

    p = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("before", help="the reference sweep's CSV")
    p.add_argument("after", help="the sweep to compare with it")
    p.add_argument("--out", help="write the Markdown here (default: print it)")
    p.add_argument("--alpha", type=float, default=0.05, help="significance level (default 0.05)")
    p.add_argument("--check", action="store_true", help="exit with 1 if any cell moved")
    args = p.parse_args(argv)
    if not 0.0 < args.alpha < 1.0:
        fail(f"{PROG}: error: --alpha {args.alpha}: allowed 0 < alpha < 1")
    if args.out is not None and Path(args.out).suffix != ".md":
        fail(f"{PROG}: error: --out {args.out!r}: expected a .md path")
    paths = (Path(args.before), Path(args.after))
    rows = []
    for name, path in zip(("before", "after"), paths, strict=True):
        if not path.is_file():
            fail(f"{PROG}: error: {name} {str(path)!r} is not a file")
        try:
            rows.append(read_rows(path))
        except ValueError as err:
            fail(f"{PROG}: error: {name} {str(path)!r}: {err}")
    result = compare(rows[0], rows[1], args.alpha)
    if not result["cells"]:
        fail(f"{PROG}: error: {paths[0].name} and {paths[1].name} have no cell in common")
    text = markdown(result, paths, (rows[0], rows[1]))
    if args.out is None:
        print(text, end="")
    else:
        from dpadapt_jax.files import write_atomic

        write_atomic(Path(args.out), text)
    return 1 if args.check and any(c["moved"] for c in result["cells"]) else 0


if __name__ == "__main__":
    sys.exit(main())
