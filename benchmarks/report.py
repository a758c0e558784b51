"""Sweep results: the CSV schema, Wilson intervals, Markdown tables and plots.

``python -m benchmarks.report RESULTS.csv`` regenerates the Markdown table and the PNG
beside a sweep CSV (what `benchmarks.sweep` writes after every batch).

The CSV has one row per cell (task, robot, object, platform, gripper, method), with the
columns of `FIELDS` in that order (docs/design.md section 10):

- ``platform_h``, ``tcp_offset``, ``max_opening`` in metres; ``platform_h`` is empty for a
  task without a platform (push);
- ``successes`` and the six failure counts add up to ``episodes``; ``success_rate`` is their
  ratio and [``ci_low``, ``ci_high``] its Wilson 95% interval (`wilson`);
- ``qp_max_violation``: the largest constraint violation left by any QP of the cell (m),
  empty for methods that solve none;
- ``checkpoint``: the policy (path@step) or ``expert`` for the oracle; ``wall_s``: the cell's
  share of the wall time of the compiled calls that ran it (first calls include compiling).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from dpadapt_jax.files import write_atomic

ORACLE_VALID = 0.5  # an oracle success rate below this marks a gripper column as invalid
OUTCOME_FIELDS = ("missed_grasp", "collision", "drop", "spill", "timeout", "sim_error")
KEY_FIELDS = (
    "task",
    "robot",
    "object",
    "platform_h",
    "gripper",
    "tcp_offset",
    "max_opening",
    "method",
)
FIELDS = (
    *KEY_FIELDS,
    "episodes",
    "successes",
    "success_rate",
    "ci_low",
    "ci_high",
    *OUTCOME_FIELDS,
    "qp_max_violation",
    "seed",
    "checkpoint",
    "git_sha",
    "jax_version",
    "device",
    "wall_s",
)
INT_FIELDS = ("episodes", "successes", *OUTCOME_FIELDS, "seed")
FLOAT_FIELDS = ("success_rate", "ci_low", "ci_high", "wall_s", "tcp_offset", "max_opening")
OPTIONAL_FLOAT_FIELDS = ("platform_h", "qp_max_violation")


def wilson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (scipy's ``binomtest``)."""
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


def length(value: float | None) -> str:
    """A length (m) as written in the key columns: 4 decimals, empty for None."""
    return "" if value is None else f"{float(value):.4f}"


def row_key(row: dict) -> tuple[str, ...]:
    return tuple(str(row[f]) for f in KEY_FIELDS)


def validate_row(row: dict) -> None:
    """ValueError naming the first field of ``row`` that breaks the schema."""
    if tuple(row) != FIELDS:
        raise ValueError(f"columns {list(row)} differ from the schema {list(FIELDS)}")
    for f in INT_FIELDS:
        if not str(row[f]).lstrip("-").isdigit():
            raise ValueError(f"{f}={row[f]!r}: expected an integer")
    for f in FLOAT_FIELDS:
        if not math.isfinite(float(row[f])):
            raise ValueError(f"{f}={row[f]!r}: expected a finite number")
    for f in OPTIONAL_FLOAT_FIELDS:
        if row[f] != "" and not math.isfinite(float(row[f])):
            raise ValueError(f"{f}={row[f]!r}: expected a finite number or empty")
    n, k = int(row["episodes"]), int(row["successes"])
    if n < 1 or sum(int(row[f]) for f in OUTCOME_FIELDS) + k != n:
        raise ValueError(f"outcome counts do not add up to episodes={n}")
    low, rate, high = float(row["ci_low"]), float(row["success_rate"]), float(row["ci_high"])
    if abs(rate - k / n) > 1e-4 or not (0.0 <= low <= rate <= high <= 1.0):
        raise ValueError(f"success_rate {rate} or its interval [{low}, {high}] is inconsistent")


# What names a cell: a sweep CSV holds one row per value of these.
CELL_FIELDS = ("task", "robot", "object", "platform_h", "gripper", "method")


def read_rows(path: str | os.PathLike) -> list[dict]:
    """The rows of a sweep CSV (validated, one per cell), or [] if it does not exist."""
    path = Path(path)
    if not path.exists():
        return []
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not a sweep CSV")
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != FIELDS:
                raise ValueError(f"{path} is not a sweep CSV of this version (its header differs)")
            rows = list(reader)
    except (csv.Error, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not a readable CSV: {err}") from None
    seen: dict[tuple, int] = {}
    for i, row in enumerate(rows):
        try:
            validate_row(row)
        except ValueError as err:
            raise ValueError(f"{path}, row {i + 2}: {err}") from None
        cell = tuple(row[name] for name in CELL_FIELDS)
        if cell in seen:
            named = ", ".join(f"{n}={v}" for n, v in zip(CELL_FIELDS, cell, strict=True))
            raise ValueError(f"{path}, rows {seen[cell]} and {i + 2} are the same cell ({named})")
        seen[cell] = i + 2
    return rows


def csv_text(rows: Iterable[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=FIELDS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return buf.getvalue()


def _ordered(values: Iterable[str]) -> list[str]:
    out: list[str] = []
    for v in values:
        if v not in out:
            out.append(v)
    return out


def _groups(rows: Sequence[dict]) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        key = (row["task"], row["robot"], row["object"], row["platform_h"])
        groups.setdefault(key, []).append(row)
    return groups


def entry(r: dict | None, n_format: str = " (n={})") -> str:
    """A cell's success rate (%) with its Wilson interval and episode count; "" for None."""
    if r is None:
        return ""
    rate, low, high = (100 * float(r[f]) for f in ("success_rate", "ci_low", "ci_high"))
    return f"{rate:.0f} [{low:.0f}, {high:.0f}]" + n_format.format(r["episodes"])


def dominant_failure(r: dict) -> str:
    """A cell's most frequent failure as "name count" (the first of `OUTCOME_FIELDS` on a
    tie), or "" where every episode succeeded."""
    counts = {f: int(r[f]) for f in OUTCOME_FIELDS if int(r[f])}
    if not counts:
        return ""
    top = max(counts, key=counts.get)
    return f"{top} {counts[top]}"


def _cm_labels(lengths: Sequence[float], decimals: int) -> list[str]:
    """Lengths (m) in cm with ``decimals`` decimals, or more where a fine grid needs them to
    tell its values apart (0.1 mm at most: the CSV's precision)."""
    for places in range(decimals, 3):
        labels = [f"{v * 100:.{places}f}" for v in lengths]
        if len(set(labels)) == len(labels):
            break
    return labels


def _grid_tables(group: Sequence[dict], methods: list[str]) -> list[str]:
    """Per method a matrix: max_opening rows (widest first) x tcp_offset columns."""
    ds = sorted({float(r["tcp_offset"]) for r in group})
    ws = sorted({float(r["max_opening"]) for r in group}, reverse=True)
    cells = {(r["method"], float(r["tcp_offset"]), float(r["max_opening"])): r for r in group}
    out = []
    for m in methods:
        out.append(f"#### {m}: rows max_opening (cm), columns tcp_offset d (cm)\n")
        out.append("| w \\ d | " + " | ".join(_cm_labels(ds, 0)) + " |")
        out.append("|---|" + "---|" * len(ds))
        for w, label in zip(ws, _cm_labels(ws, 1), strict=True):
            entries = [entry(cells.get((m, d, w)), " n={}") for d in ds]
            out.append(f"| {label} | " + " | ".join(entries) + " |")
        out.append("")
    return out


def changed_options(csv_path: str | os.PathLike) -> dict:
    """The fields of the task config beside a sweep CSV (its settings JSON) that differ from
    the task's defaults, other than those the tables name (object, platform); {} without
    a readable settings file. A field the file predates held its default then
    (`envs.tasks.recorded_fields`: an old file's servos were ``hold``)."""
    path = Path(csv_path).with_suffix(".json")
    try:
        settings = json.loads(path.read_text())
        task = settings["task"]
        from envs.tasks import make_config, recorded_fields

        held = json.loads(json.dumps(recorded_fields(task, settings["task_config"])))
        default = json.loads(json.dumps(dataclasses.asdict(make_config(task))))
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    skip = {"object", "platform_h"}
    return {k: v for k, v in sorted(held.items()) if k not in skip and default.get(k) != v}


def markdown(rows: Sequence[dict], options: dict | None = None) -> str:
    """Success rates (%) with Wilson intervals: one table per scene, methods x grippers (a
    gripper grid: one tcp_offset x max_opening matrix per method); ``options`` (task config
    fields not at their defaults, `changed_options`) are named under each table."""
    out = []
    for (task, robot, obj, platform), group in _groups(rows).items():
        grippers = _ordered(r["gripper"] for r in group)
        methods = _ordered(r["method"] for r in group)
        cells = {(r["method"], r["gripper"]): r for r in group}
        where = f", platform {float(platform):.2f} m" if platform else ""
        out.append(f"### {task}, {robot}, {obj}{where}\n")
        if _is_grid(group):
            out.extend(_grid_tables(group, methods))
        else:
            out.append("| method | " + " | ".join(grippers) + " |")
            out.append("|---|" + "---|" * len(grippers))
            for m in methods:
                entries = [entry(cells.get((m, g))) for g in grippers]
                out.append(f"| {m} | " + " | ".join(entries) + " |")
        episodes = sum(int(r["episodes"]) for r in group)
        device = _ordered(r["device"] for r in group)
        shas = _ordered(r["git_sha"] for r in group)
        out.append(
            f"\nSuccess % [Wilson 95%]; {episodes} episodes; seed {group[0]['seed']}; "
            f"device {', '.join(device)}; git {', '.join(shas)}.\n"
        )
        if options:
            named = ", ".join(f"{k}={v!r}" for k, v in options.items())
            out.append(f"Task options other than the defaults: {named}.\n")
        failures = []
        for m in methods:
            for g in grippers:
                r = cells.get((m, g))
                if r is None:
                    continue
                top = dominant_failure(r)
                if top:
                    failures.append(f"{m}/{g}: {top}")
        if failures:
            out.append("Dominant failure per cell: " + "; ".join(failures) + ".\n")
        broken = [
            g
            for g in grippers
            if (r := cells.get(("oracle", g))) is not None
            and float(r["success_rate"]) < ORACLE_VALID
        ]
        if broken:
            out.append(
                f"**The scripted expert (oracle) succeeds in under {ORACLE_VALID:.0%} of "
                f"episodes on {', '.join(broken)}: there the scene itself fails, and those "
                "columns do not measure the methods.**\n"
            )
    return "\n".join(out)


def _is_grid(group: Sequence[dict]) -> bool:
    from envs.grippers import GRIPPERS

    return not all(r["gripper"] in GRIPPERS for r in group)


def plot(rows: Sequence[dict], path: str | os.PathLike) -> None:
    """PNG: grouped bars with Wilson error bars (catalogue), or heatmaps per method (grids)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = list(_groups(rows).items())
    grid_groups = [g for g in groups if _is_grid(g[1])]
    if grid_groups:
        (task, robot, obj, _), group = grid_groups[0]
        methods = _ordered(r["method"] for r in group)
        ds = sorted({float(r["tcp_offset"]) for r in group})
        ws = sorted({float(r["max_opening"]) for r in group})
        fig, axes = plt.subplots(  # constrained: the shared colour bar gets its own room
            1,
            len(methods),
            figsize=(3.2 * len(methods) + 1, 3.6),
            squeeze=False,
            layout="constrained",
        )
        for ax, m in zip(axes[0], methods, strict=True):
            img = np.full((len(ws), len(ds)), np.nan)
            for r in group:
                if r["method"] == m:
                    i, j = ws.index(float(r["max_opening"])), ds.index(float(r["tcp_offset"]))
                    img[i, j] = 100 * float(r["success_rate"])
            shown = ax.imshow(img, origin="lower", aspect="auto", vmin=0, vmax=100, cmap="viridis")
            ax.set_xticks(range(len(ds)), _cm_labels(ds, 0), fontsize=7)
            ax.set_yticks(range(len(ws)), _cm_labels(ws, 1), fontsize=7)
            ax.set_xlabel("tcp offset d (cm)")
            ax.set_title(m)
        axes[0][0].set_ylabel("max opening (cm)")
        fig.colorbar(shown, ax=axes[0].tolist(), label="success %")
        fig.suptitle(f"{task}, {robot}, {obj}")
    else:
        fig, axes = plt.subplots(
            len(groups), 1, figsize=(9, 3.4 * max(1, len(groups))), squeeze=False
        )
        for ax, ((task, robot, obj, platform), group) in zip(axes[:, 0], groups, strict=True):
            grippers = _ordered(r["gripper"] for r in group)
            methods = _ordered(r["method"] for r in group)
            width = 0.8 / len(methods)
            for k, m in enumerate(methods):
                xs, ys, lo, hi = [], [], [], []
                for i, g in enumerate(grippers):
                    r = next((r for r in group if r["method"] == m and r["gripper"] == g), None)
                    if r is None:
                        continue
                    rate = 100 * float(r["success_rate"])
                    xs.append(i - 0.4 + width * (k + 0.5))
                    ys.append(rate)
                    lo.append(rate - 100 * float(r["ci_low"]))
                    hi.append(100 * float(r["ci_high"]) - rate)
                ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=m)
            ax.set_xticks(range(len(grippers)), grippers)
            ax.set_ylim(0, 105)
            ax.set_ylabel("success %")
            where = f", platform {float(platform):.2f} m" if platform else ""
            ax.set_title(f"{task}, {robot}, {obj}{where}")
            ax.legend(fontsize=7, ncol=min(len(methods), 5), loc="upper right")
        fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    write_atomic(path, buf.getvalue())


def side_paths(csv_path: str | os.PathLike) -> tuple[Path, Path]:
    """The Markdown and PNG paths written beside a sweep CSV."""
    csv_path = Path(csv_path)
    return csv_path.with_suffix(".md"), csv_path.with_suffix(".png")


def write_all(csv_path: str | os.PathLike, rows: Sequence[dict]) -> None:
    """CSV, Markdown and PNG of ``rows``, each written atomically."""
    md_path, png_path = side_paths(csv_path)
    write_atomic(csv_path, csv_text(rows))
    write_atomic(md_path, markdown(rows, changed_options(csv_path)))
    plot(rows, png_path)


def main(argv: list[str] | None = None) -> int:
    from benchmarks.common import OneLineParser, check_output_file, fail

    parser = OneLineParser(prog="benchmarks.report", description=__doc__.splitlines()[0])
    parser.add_argument("csv", help="a sweep CSV")
    args = parser.parse_args(argv)
    md_path, png_path = side_paths(args.csv)
    try:
        rows = read_rows(args.csv)
        if not rows:
            raise ValueError(f"{args.csv} does not exist or has no rows")
        for side in (md_path, png_path):
            check_output_file("the report's output", Path(side))
    except ValueError as err:
        fail(f"benchmarks.report: error: {err}")
    text = markdown(rows, changed_options(args.csv))
    write_atomic(md_path, text)
    plot(rows, png_path)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
