"""Ctrl-C and SIGTERM as requests, and FMU calls that do not return.

A first signal only sets a flag, so that it never lands inside an FMU's Python code (where
pythonfmu would turn it into fmi2Fatal); the coupling loop's progress callback checks it
after every exchange, and the run stops there: "interrupted", exit status 130 (143 for
SIGTERM), no half-written result. A second signal, a first one while an FMU call has not
returned for :data:`GRACE` seconds, or an FMU call that has run longer than its time limit
abandon the process at once: the folders it was writing are removed (:func:`on_abandon`),
one line says why, and it exits (``os._exit``: a blocked FMU cannot be unwound).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time


class Interrupted(KeyboardInterrupt):
    """Raised where a requested interrupt is noticed."""

    def __init__(self, status: int = 130):
        super().__init__()
        self.status = status


GRACE = 2.0                     # s an FMU call may go on after a first signal
_requested: list[tuple[int, float]] = []    # (exit status, when)
_abandon: dict[int, object] = {}            # id -> what to do when the process is abandoned
_call: list = [None]                        # the FMU call under way: (what, start, limit)
_watching: list = []


def _handler(signum, frame):
    if _requested:                         # the second request: at once
        abandon("interrupted", 128 + signum)
    _requested.append((128 + signum, time.monotonic()))


def install() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)


def check() -> None:
    """Raise Interrupted if a signal has been requested."""
    if _requested:
        raise Interrupted(_requested[0][0])


def on_abandon(action) -> int:
    """Call ``action()`` if the process is abandoned; returns a key for :func:`forget`."""
    key = id(action)
    _abandon[key] = action
    return key


def forget(key: int) -> None:
    _abandon.pop(key, None)


def abandon(reason: str, status: int) -> None:
    """Run the abandon actions, say ``memwing: REASON`` and exit with ``status`` at once."""
    for action in list(_abandon.values()):
        try:
            action()
        except Exception:  # pragma: no cover - a clean-up that fails must not keep the process
            pass
    try:
        sys.stderr.write(f"\nmemwing: {reason}\n")
        sys.stderr.flush()
    finally:
        os._exit(status)


class fmu_call:
    """Marks an FMU call under way, for the watchdog: ``what`` (e.g. "VortexLattice's
    fmi2DoStep") and its time ``limit`` in seconds (None: none)."""

    def __init__(self, what: str, limit: float | None):
        self.what, self.limit = what, limit

    def __enter__(self):
        if not _watching:
            _start_watchdog()
        _call[0] = (self.what, time.monotonic(), self.limit)

    def __exit__(self, *exc):
        _call[0] = None


def _start_watchdog() -> None:
    def watch():
        while True:
            time.sleep(0.25)
            call = _call[0]
            if call is None:
                continue
            what, start, limit = call
            now = time.monotonic()
            if limit is not None and now - start > limit:
                abandon(f"{what} has not returned in {limit:g} s (the fmu_time_limit option): stopped", 1)
            if _requested and now - max(start, _requested[0][1]) > GRACE:
                abandon(f"interrupted ({what} did not return)", _requested[0][0])

    _watching.append(threading.Thread(target=watch, name="memwing-fmu-watchdog", daemon=True))
    _watching[0].start()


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
