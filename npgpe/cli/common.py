"""What every subcommand shares: exit statuses, the one-line usage error and argument types.

Bad input is one line on stderr and exit status 2, before anything in a run directory is touched;
a run whose parameters diverge or whose physics turns invalid exits 3; a failed write (a full disk,
a lost permission, a removed directory) is one line naming the file and exit 74 (EX_IOERR of
sysexits.h); a killed worker 75 (EX_TEMPFAIL); SIGINT and SIGTERM 130 / 143.
"""

from __future__ import annotations

import argparse
from typing import Any

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_WRITE_FAILED = 74  # EX_IOERR, sysexits.h: an error while doing I/O on a file
EXIT_WORKER_DIED = 75  # EX_TEMPFAIL, sysexits.h: a worker process was killed; --resume continues the run


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        raise UsageError(f"{self.prog}: {message}")


def integer_at_least(low: int, what: str):
    """An argparse type: an integer ≥ ``low``, else a one-line error naming ``what`` was expected."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < low:
            raise argparse.ArgumentTypeError(f"expected a {what} integer, got {text!r}")
        return value
    return parse


def write_out_json(path, payload: dict[str, Any]) -> int:
    """A tool's ``--out-json``: the payload written atomically, 0; or, where the path cannot be written, the
    one-line error and status 2 (nothing written before is touched)."""
    import sys

    from npgpe.training.rundir import write_json

    try:
        write_json(path, payload)
    except OSError as error:
        print(f"error: cannot write {path}: {error.strerror or error}", file=sys.stderr)
        return 2
    return 0


positive_int = integer_at_least(1, "positive")
non_negative_int = integer_at_least(0, "non-negative")


def trial_list(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated trial indices, got {text!r}") from None
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected comma-separated trial indices ≥ 0, got {text!r}")
    return values


def setting(text: str) -> tuple[str, Any]:
    from npgpe.experiments.sweep import parse_value

    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, parse_value(raw, key)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None

