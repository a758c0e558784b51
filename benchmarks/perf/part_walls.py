"""The perf suite's caps from what each part took last time on that card.

    python -m benchmarks.perf.part_walls cap CARD PART DEFAULT [--walls FILE]
    python -m benchmarks.perf.part_walls record FILE CARD PART WALL_S
    python -m benchmarks.perf.part_walls merge SRC [--walls FILE]

``benchmarks/perf/perf_suite.sh`` asks ``cap`` for each part's time limit: 1.5 times the
part's last wall time on that card plus 60 s (compiles vary), or DEFAULT where the card or the
part has no record. After each part it ``record``s the wall time into the stage's
``r/walls.json``; ``merge`` folds such a file into the repository's record
(`WALLS`, ``results/perf/part_walls.json``), keyed by the card's name as
`benchmarks.perf.throughput.device_slug` writes it. A part stopped by its cap records nothing
(its time is unknown), so its next cap is the last known one or the default.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from dpadapt_jax.files import write_json

WALLS = Path("results") / "perf" / "part_walls.json"
FACTOR, SLACK = 1.5, 60.0


def slug(card: str) -> str:
    from benchmarks.perf.throughput import device_slug

    return device_slug(card or "cpu")


def read(path: Path) -> dict:
    """{card slug: {part: wall seconds}}; {} for a missing file."""
    if not path.exists():
        return {}
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise ValueError(f"{path} is not a part-walls record: expected {{card: {{part: s}}}}")
    return data


def cap(walls: dict, card: str, part: str, default: int) -> int:
    """Seconds to allow ``part`` on ``card``: 1.5 x its last wall + 60 s, else ``default``."""
    last = walls.get(slug(card), {}).get(part)
    if last is None:
        return int(default)
    return int(math.ceil(FACTOR * float(last) + SLACK))


def record(path: Path, card: str, part: str, wall: float) -> None:
    walls = read(path)
    walls.setdefault(slug(card), {})[part] = round(float(wall), 1)
    write_json(path, walls, indent=1, sort_keys=True)


def merge(src: Path, dst: Path) -> dict:
    """Folds ``src`` into ``dst`` (newer walls replace older ones); returns the result."""
    walls = read(dst)
    for card, parts in read(src).items():
        walls.setdefault(card, {}).update(parts)
    write_json(dst, walls, indent=1, sort_keys=True)
    return walls


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="benchmarks.perf.part_walls", description=__doc__.split("\n")[0]
    )
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("cap")
    c.add_argument("card")
    c.add_argument("part")
    c.add_argument("default", type=int)
    c.add_argument("--walls", default=str(WALLS))
    r = sub.add_parser("record")
    r.add_argument("file")
    r.add_argument("card")
    r.add_argument("part")
    r.add_argument("wall", type=float)
    m = sub.add_parser("merge")
    m.add_argument("src")
    m.add_argument("--walls", default=str(WALLS))
    args = p.parse_args(argv)
    try:
        if args.command == "cap":
            print(cap(read(Path(args.walls)), args.card, args.part, args.default))
        elif args.command == "record":
            record(Path(args.file), args.card, args.part, args.wall)
        else:
            merge(Path(args.src), Path(args.walls))
    except (OSError, ValueError) as err:
        print(f"benchmarks.perf.part_walls: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
