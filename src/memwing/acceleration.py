"""Acceleration of the fixed-point iteration on the exchanged interface data: constant
relaxation, Aitken, IQN-ILS.

Each accelerator turns the value the structure was last given (``current``, the panel
pressures) and the value the aerodynamics now proposes (``candidate``) into the value
the structure gets next. The fixed point is candidate = current; the interface residual
is r = candidate - current. ``reset`` starts a new sequence. Each accelerator owns its
trust radius (IQN-ILS's ``max_step``): :meth:`Constant.improved` after an iteration that
lowered the interface residual, :meth:`Constant.restarted` after a failed one.
"""

from __future__ import annotations

import numpy as np


class Constant:
    """x_next = x + omega r: plain iteration for omega = 1, under-relaxation below."""

    name = "constant"
    max_step = None      # no limit on |x_next - x| (IQN-ILS may have one)

    def __init__(self, omega: float = 1.0):
        if not np.isfinite(omega) or not 0.0 < omega <= 1.0:
            raise ValueError(f"relaxation factor omega must lie in (0, 1], got {omega!r}")
        self.omega = omega
        self.last_step = np.inf   # |x_next - x| of the last call

    def _next(self, current: np.ndarray, update: np.ndarray) -> np.ndarray:
        x_next = current + update
        self.last_step = float(np.linalg.norm(x_next - current))
        return x_next

    def improved(self) -> None:
        """The last update lowered the interface residual: a trust radius grows (doubles)."""
        if self.max_step is not None:
            self.max_step *= 2.0

    def restarted(self, overshoot: bool) -> "Constant":
        """A new accelerator of this kind after a failed iteration: half the first factor,
        and after an ``overshoot`` (the residual grew far over its best) a trust radius of
        half the last update, at most half the last radius."""
        radius = self.max_step
        if overshoot:
            radius = 0.5 * min(self.last_step, radius or np.inf)
        return make(self.name, 0.5 * self.omega, radius)

    def reset(self) -> None:
        pass

    def get_state(self) -> dict:
        """Everything the next updates depend on, as arrays and numbers (lists of columns as
        one array each)."""
        return {k: (np.array(v) if isinstance(v, list) else v) for k, v in vars(self).items()}

    def set_state(self, saved: dict) -> None:
        for k, v in saved.items():
            setattr(self, k, list(v) if k in ("_V", "_W") else v)

    @property
    def factor(self) -> float | None:
        """The relaxation factor of the last step (None for a quasi-Newton step)."""
        return self.omega

    def __call__(self, current: np.ndarray, candidate: np.ndarray) -> np.ndarray:
        return self._next(current, self.omega * (candidate - current))


class Aitken(Constant):
    """Aitken's dynamic relaxation (Irons–Tuck form, as in preCICE):
    omega_k = -omega_{k-1} r_{k-1}.(r_k - r_{k-1}) / |r_k - r_{k-1}|^2, starting at omega."""

    name = "aitken"

    def __init__(self, omega: float = 0.5):
        super().__init__(omega)
        self.reset()

    def reset(self) -> None:
        self._previous = None
        self._omega = self.omega

    def __call__(self, current, candidate):
        r = candidate - current
        if self._previous is not None:
            dr = r - self._previous
            denominator = float(dr @ dr)
            if denominator > 0.0:
                self._omega = -self._omega * float(self._previous @ dr) / denominator
        self._previous = r
        return self._next(current, self._omega * r)

    @property
    def factor(self) -> float:
        return self._omega


class IQNILS(Constant):
    """Interface quasi-Newton with an inverse Jacobian from least squares (IQN-ILS,
    Degroote et al. 2009, as in preCICE): columns of residual differences V and
    candidate differences W from this sequence; x_next = x + W a + r with V a ~ -r.
    The first iteration of a sequence relaxes with the constant omega. ``max_columns`` (100,
    preCICE's usual number of reused iterations) bounds the secant pairs kept: they must span
    the directions in which the Jacobian has eigenvalues outside the unit circle, whose number
    grows with the mesh (30 stalled the 48x48 sail at an interface residual of 3e-7).
    ``max_step`` (None: no limit) caps the norm of the quasi-Newton update |x_next - x|: a
    trust radius for restarts after a failed iteration, where secants of a few pairs
    overshoot (the update keeps its direction)."""

    name = "iqn-ils"

    def __init__(self, omega: float = 0.5, max_columns: int = 100, filter_tol: float = 1e-10,
                 max_step: float | None = None):
        super().__init__(omega)
        if max_step is not None and not (np.isfinite(max_step) and max_step > 0):
            raise ValueError(f"max_step must be positive and finite, got {max_step!r}")
        self.max_columns = max_columns
        self.filter_tol = filter_tol
        self.max_step = max_step
        self.reset()

    def reset(self) -> None:
        self._r, self._xt, self._V, self._W = None, None, [], []
        self._factor = self.omega

    @property
    def factor(self) -> float | None:
        """omega for a relaxed step, the scale of a limited quasi-Newton step, else None."""
        return self._factor

    def __call__(self, current, candidate):
        r = candidate - current
        if self._r is not None:
            self._V.insert(0, r - self._r)
            self._W.insert(0, candidate - self._xt)
            keep = min(self.max_columns, r.size)   # no more columns than the residual has rows
            del self._V[keep:], self._W[keep:]
        self._r, self._xt = r, candidate.copy()
        self._factor = None if self._V else self.omega
        if not self._V:
            return self._next(current, self.omega * r)
        V, W = np.array(self._V).T, np.array(self._W).T
        diag = np.abs(np.diag(np.linalg.qr(V, mode="r")))
        keep = diag > self.filter_tol * diag.max()   # QR filter: drop near-dependent columns
        self._V = [v for v, k in zip(self._V, keep) if k]
        self._W = [w for w, k in zip(self._W, keep) if k]
        a = np.linalg.lstsq(V[:, keep], -r, rcond=None)[0]
        update = W[:, keep] @ a + r
        if self.max_step is not None:
            size = np.linalg.norm(update)
            if size > self.max_step:
                self._factor = self.max_step / size
                update = update * self._factor
        return self._next(current, update)


METHODS = {m.name: m for m in (Constant, Aitken, IQNILS)}


def make(name: str, omega: float | None = None, max_step: float | None = None) -> Constant:
    """The accelerator ``name`` ('constant', 'aitken', 'iqn-ils') with factor omega; an
    IQN-ILS with ``max_step`` (the others' steps are at most |r| already)."""
    try:
        cls = METHODS[name]
    except KeyError:
        raise ValueError(f"unknown acceleration {name!r}; choose one of {sorted(METHODS)}") from None
    options = {} if omega is None else {"omega": omega}
    if cls is IQNILS and max_step is not None:
        options["max_step"] = max_step
    return cls(**options)
