"""What the entry points share: one-line errors on stderr and exit code 2 for bad input."""

from __future__ import annotations

import argparse
import sys

EXIT_BAD_INPUT = 2


def fail(message: str, code: int = EXIT_BAD_INPUT):
    """Prints ``message`` as one line on stderr and exits with ``code``."""
    print(" ".join(str(message).split()), file=sys.stderr)
    raise SystemExit(code)


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line and exit with code 2."""

    def error(self, message: str):
        fail(f"{self.prog}: error: {message}")
