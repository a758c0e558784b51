"""Files on disk: atomic writes (`write_atomic`, `write_json`), log lines (`append_json_line`),
`portable_path`, and the JSON round trip of frozen configs (`json_lists`, `tuple_fields`).

An atomic write goes to a new file beside the target and is renamed over it, so a reader (or
a crash) sees either the previous file or the whole new one, never part of one. The new file
is created with mode 0o666 less the process umask, as ``open(path, "w")`` would create it.
Standard library only: entry points import this before anything heavy.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any


def _create_beside(path: Path) -> tuple[int, Path]:
    """An open descriptor and the name of a new, empty file in ``path``'s folder."""
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            # 0o666 and the umask, as open() creates files (mkstemp would give 0o600).
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Write ``data`` (str as UTF-8) to ``path`` through a temporary file and a rename.

    The folder is created if missing. The temporary file is written with ``os.write`` (no
    buffer in between: an error such as a full disk, ENOSPC, is raised by the write that
    meets it), flushed to disk before the rename and removed on any error, leaving a previous
    ``path`` as it was.
    """
    if isinstance(data, str):
        data = data.encode()
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"write_atomic takes str or bytes, not {type(data).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_beside(path)
    try:
        try:
            view = memoryview(data).cast("B")
            while view:  # os.write may write less than asked; a full disk raises ENOSPC
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2, **dumps) -> None:
    """``obj`` as JSON text with a final newline, written with `write_atomic`.

    It is serialised before anything is created, so an object JSON cannot hold leaves no file.
    ``dumps`` passes on to ``json.dumps`` (e.g. ``sort_keys=True``).
    """
    write_atomic(path, json.dumps(obj, indent=indent, **dumps) + "\n")


def append_json_line(path: str | os.PathLike, record: Any) -> None:
    """Append ``record`` as one JSON line to ``path`` (created if missing) with one write() on
    an O_APPEND descriptor: concurrent readers never see half a line."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (json.dumps(record) + "\n").encode())
    finally:
        os.close(fd)


def json_lists(value: Any) -> Any:
    """``value`` with every tuple, at any depth, a list (a frozen config's ``asdict`` made
    JSON-ready)."""
    if isinstance(value, dict):
        return {k: json_lists(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [json_lists(v) for v in value]
    return value


def tuple_fields(data: Any) -> dict[str, Any]:
    """The fields of a JSON object with each list value a tuple (one level: nested configs
    are rebuilt by their own ``from_dict``)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}


def portable_path(path: str | os.PathLike) -> str:
    """``path`` relative to the working directory when inside it, else its last two parts.

    Checkpoints record where their dataset came from without naming the machine's folders.
    """
    path = Path(path).absolute()
    try:
        return path.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return Path(*path.parts[-2:]).as_posix()


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 (hex) of a file's bytes, read in 1 MiB blocks."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
