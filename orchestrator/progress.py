"""The progress line of a run: one status line on stderr, redrawn after every exchange."""

from __future__ import annotations

import sys
import time

from . import interrupt


class Progress:
    """One status line on stderr, redrawn after every exchange."""

    def __init__(self, label: str, V_final: float, stream=sys.stderr):
        self.label, self.V_final, self.stream = label, V_final, stream
        self.t0 = time.perf_counter()
        self.interactive = stream.isatty()
        self._last = 0.0

    def __call__(self, row):
        interrupt.check()
        now = time.perf_counter()
        final = row["phase"] == "implicit" and row["R_U"] < 1e-9
        if not self.interactive and now - self._last < 2.0 and not final and not row["event"]:
            return
        self._last = now
        if row["phase"] == "explicit":
            done = (row["V_inf"] / self.V_final) ** 2     # the load's fraction: the steps are equal in V^2
            bar = "#" * int(30 * done)
            where = f"explicit [{bar:<30}] step {row['step']}"
        else:
            where = f"implicit iteration {row['iteration']:>3}"
        cl = f" CL={row['CL']:.5f}" if "CL" in row else ""
        rollbacks = f" rollbacks={row['rollbacks']}" if row["rollbacks"] else ""
        mesh = f" {row['mesh']}" if row.get("mesh") else ""    # the lattice (a level of a mesh sequence)
        line = (f"{self.label}{mesh}: {where} V={row['V_inf']:.3g} m/s R_U={row['R_U']:.2e}{cl}{rollbacks} "
                f"({now - self.t0:.1f} s)")
        self.stream.write(("\r" + line + "\x1b[K") if self.interactive else line + "\n")
        self.stream.flush()

    def close(self):
        if self.interactive:
            self.stream.write("\n")
