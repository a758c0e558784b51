"""What the entry points share: one-line errors on stderr and exit code 2 for bad input."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

EXIT_BAD_INPUT = 2


def fail(message: str, code: int = EXIT_BAD_INPUT):
    """Prints ``message`` as one line on stderr and exits with ``code``."""
    print(" ".join(str(message).split()), file=sys.stderr)
    raise SystemExit(code)


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line and exit with code 2."""

    def error(self, message: str):
        fail(f"{self.prog}: error: {message}")


def can_write_dir(directory: Path) -> bool:
    """Whether a file can be created in ``directory``: a probe that leaves no trace.

    ``os.access`` alone says yes to root on read-only or virtual file systems.
    """
    try:
        with tempfile.TemporaryFile(dir=directory):
            return True
    except OSError:
        return False


def nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists (what creating ``path`` writes into)."""
    while not path.exists():
        path = path.parent
    return path


def check_output_file(flag: str, path: Path) -> None:
    """ValueError (naming ``flag``) unless the file ``path`` can be written; creates nothing."""
    if path.exists() and (path.is_dir() or not os.access(path, os.W_OK)):
        raise ValueError(f"{flag} {str(path)!r} exists and is not a writable file")
    parent = nearest_existing(path.parent)
    if not parent.is_dir() or not can_write_dir(parent):
        raise ValueError(f"{flag} {str(path)!r} cannot be written: {str(parent)!r} is not writable")
