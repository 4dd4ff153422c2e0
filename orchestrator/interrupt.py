"""Ctrl-C and SIGTERM as requests: a run stops at the next exchange, says "interrupted" and
exits with status 130 (143 for SIGTERM), leaving no half-written result and no FMU folder.

The first signal only sets a flag, so that it never lands inside an FMU's Python code (where
pythonfmu would turn it into fmi2Fatal); the coupling loop's progress callback checks it after
every exchange. A second Ctrl-C interrupts at once.
"""

from __future__ import annotations

import signal
import sys


class Interrupted(KeyboardInterrupt):
    """Raised where a requested interrupt is noticed."""

    def __init__(self, status: int = 130):
        super().__init__()
        self.status = status


_requested: list[int] = []


def _handler(signum, frame):
    if _requested:                         # the second request: at once
        raise Interrupted(128 + signum)
    _requested.append(128 + signum)


def install() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)


def check() -> None:
    """Raise Interrupted if a signal has been requested."""
    if _requested:
        raise Interrupted(_requested[0])


def main(command) -> int:
    """``command()`` (the ``memwing`` command, orchestrator.cli.main) under these signal
    handlers; its exit status."""
    install()
    try:
        check()
        return command()
    except KeyboardInterrupt as exc:
        print("\nmemwing: interrupted", file=sys.stderr)
        return getattr(exc, "status", 130)
