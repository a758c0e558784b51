"""Carry a wheel larger than one device call's limit to the device machine, in parts.

A device call carries the working tree and the carried paths, 64 MiB in all; warp-lang's
wheel (149 MB) does not fit. A warm machine keeps what earlier calls wrote outside the
tree (under /tmp) for as long as calls follow each other within its idle time. So:

    # here: the parts, each small enough to travel beside the tree (a manifest with sha256s)
    python -m benchmarks.perf.wheel_parts split .whl-big/warp_lang-1.18.0-...whl --out .wheelparts
    # one device call per part, back to back (carry .wheelparts/part-K and the manifest):
    python -m benchmarks.perf.wheel_parts gather .wheelparts /tmp/wheelparts
    # in the call that measures, once every part is there:
    python -m benchmarks.perf.wheel_parts join /tmp/wheelparts --out /tmp/wheels

``split`` sizes the parts from the limit minus what the tree already takes (``git ls-files``,
plus the paths given with ``--beside``, less the tracked folders given with ``--aside``: a
tree larger than one call, e.g. with the shipped policies, travels with them moved out of it,
and they travel as parts too) and a margin; ``gather`` copies the parts it is given
and checks each one's sha256, then says which are still missing; ``join`` checks that all are
there, joins them, checks the whole wheel's sha256 and writes it under its own name. Every
step exits 2 with one line on bad input or a checksum that does not match. Keep the parts'
folder out of git (``.git/info/exclude``).

It runs on the device before the wheels it carries are installed, so it imports the standard
library and ``benchmarks.common`` only: ``dpadapt_jax`` imports ``envs``, which needs mujoco.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

from benchmarks.common import OneLineParser, fail

MANIFEST = "manifest.json"
LIMIT_MIB = 64  # a device call's working tree, carried paths included
MARGIN_MIB = 2


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write(path: Path, data: bytes) -> None:
    """``data`` to ``path`` through a temporary file beside it and a rename."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def tree_bytes(repo: Path, beside: list[Path], aside: tuple[str, ...] = ()) -> int:
    """What travels anyway: the tracked files (and ``beside``, e.g. a wheels folder), less
    those under the folders of ``aside`` (paths relative to the repository), which are moved
    out of the working tree for the carrying calls."""
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=repo, capture_output=True, check=True
    ).stdout.decode()
    prefixes = tuple(a.strip("/") + "/" for a in aside)
    names = [n for n in out.split("\0") if n and not n.startswith(prefixes)]
    files = [repo / name for name in names]
    total = sum(f.stat().st_size for f in files if f.is_file())
    for path in beside:
        items = path.rglob("*") if path.is_dir() else [path]
        total += sum(f.stat().st_size for f in items if f.is_file())
    return total


def split(wheel: Path, out: Path, part_bytes: int) -> dict:
    """Parts of ``part_bytes`` and the manifest, in ``out`` (which must be empty or new)."""
    out.mkdir(parents=True, exist_ok=True)
    size = wheel.stat().st_size
    n = math.ceil(size / part_bytes)
    parts = []
    with open(wheel, "rb") as f:
        for k in range(n):
            name = f"part-{k:02d}"
            data = f.read(part_bytes)
            _write(out / name, data)
            parts.append(
                {"name": name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            )
    manifest = {"wheel": wheel.name, "bytes": size, "sha256": sha256(wheel), "parts": parts}
    _write(out / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())
    return manifest


def read_manifest(folder: Path) -> dict:
    path = folder / MANIFEST
    if not path.is_file():
        raise ValueError(f"{str(folder)!r} has no {MANIFEST}")
    try:
        manifest = json.loads(path.read_text())
        parts = manifest["parts"]
        _ = manifest["wheel"], manifest["sha256"], [(p["name"], p["sha256"]) for p in parts]
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path} is not a parts manifest ({err})") from None
    return manifest


def gather(src: Path, dest: Path) -> tuple[list[str], list[str]]:
    """Copies the parts present in ``src`` (checked) and the manifest to ``dest``; returns
    (parts now in dest, parts still missing)."""
    manifest = read_manifest(src)
    dest.mkdir(parents=True, exist_ok=True)
    if (dest / MANIFEST).is_file() and read_manifest(dest)["sha256"] != manifest["sha256"]:
        raise ValueError(f"{str(dest)!r} gathers the parts of another wheel: empty it first")
    shutil.copyfile(src / MANIFEST, dest / MANIFEST)
    for part in manifest["parts"]:
        path = src / part["name"]
        if path.is_file():
            if sha256(path) != part["sha256"]:
                raise ValueError(f"{path} does not match its sha256 in the manifest")
            shutil.copyfile(path, dest / part["name"])
    have, missing = [], []
    for part in manifest["parts"]:
        path = dest / part["name"]
        ok = path.is_file() and sha256(path) == part["sha256"]
        (have if ok else missing).append(part["name"])
    return have, missing


def join(folder: Path, out: Path) -> Path:
    """The wheel from its parts in ``folder``, checked, written as ``out/<wheel name>``."""
    manifest = read_manifest(folder)
    missing = [p["name"] for p in manifest["parts"] if not (folder / p["name"]).is_file()]
    if missing:
        raise ValueError(f"{str(folder)!r} lacks {', '.join(missing)}: gather them first")
    out.mkdir(parents=True, exist_ok=True)
    target = out / manifest["wheel"]
    tmp = target.with_name(target.name + ".tmp")
    digest = hashlib.sha256()
    with open(tmp, "wb") as f:
        for part in manifest["parts"]:
            data = (folder / part["name"]).read_bytes()
            if hashlib.sha256(data).hexdigest() != part["sha256"]:
                tmp.unlink()
                raise ValueError(f"{folder / part['name']} does not match its sha256")
            digest.update(data)
            f.write(data)
    if digest.hexdigest() != manifest["sha256"]:
        tmp.unlink()
        raise ValueError(f"the joined {manifest['wheel']} does not match its sha256")
    tmp.replace(target)
    return target


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="benchmarks.perf.wheel_parts", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="verb", required=True)
    s = sub.add_parser("split", help="split a wheel into parts (here)")
    s.add_argument("wheel")
    s.add_argument("--out", required=True, help="folder for the parts (ignored by git)")
    s.add_argument("--limit-mib", type=float, default=LIMIT_MIB, help="a call's carry limit")
    s.add_argument("--beside", action="append", default=[], help="a path carried beside a part")
    s.add_argument(
        "--aside",
        action="append",
        default=[],
        help="a tracked folder moved out of the tree for the carrying calls (not counted)",
    )
    g = sub.add_parser("gather", help="collect the carried parts (on the device)")
    g.add_argument("src")
    g.add_argument("dest")
    j = sub.add_parser("join", help="join and check the wheel (on the device)")
    j.add_argument("folder")
    j.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        if args.verb == "split":
            wheel, out = Path(args.wheel), Path(args.out)
            if not wheel.is_file():
                raise ValueError(f"wheel {args.wheel!r} is not a file")
            if out.exists() and any(out.iterdir()):
                raise ValueError(f"--out {args.out!r} exists and is not empty")
            repo = Path(__file__).resolve().parents[2]
            for folder in args.aside:
                if Path(folder).is_absolute() or ".." in Path(folder).parts:
                    raise ValueError(f"--aside {folder!r}: give a folder inside the repository")
            beside = [Path(b) for b in args.beside]
            room = args.limit_mib * 2**20 - tree_bytes(repo, beside, tuple(args.aside))
            part = int(room - MARGIN_MIB * 2**20)
            if part < 2**20:
                raise ValueError(
                    f"--limit-mib {args.limit_mib}: the tree leaves {room / 2**20:.1f} MiB, "
                    f"too little for a part beside a {MARGIN_MIB} MiB margin"
                )
            manifest = split(wheel, out, part)
            n = len(manifest["parts"])
            print(f"{wheel.name}: {n} parts of up to {part / 2**20:.1f} MiB in {out}")
            for k, item in enumerate(manifest["parts"]):
                print(f"  call {k + 1}/{n}: carry {out / item['name']} and {out / MANIFEST}")
        elif args.verb == "gather":
            have, missing = gather(Path(args.src), Path(args.dest))
            state = "all there" if not missing else f"missing {', '.join(missing)}"
            print(f"{args.dest}: {len(have)} of {len(have) + len(missing)} parts; {state}")
        else:
            print(f"joined and checked {join(Path(args.folder), Path(args.out))}")
    except (ValueError, OSError) as err:
        fail(f"benchmarks.perf.wheel_parts: error: {err}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
