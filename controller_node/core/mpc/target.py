"""The target calculator: the admissible equilibrium closest to the requested references.

The MPC (18) tracks an equilibrium x_e = (x_me, u_e) of the incremental model (17) with
Delta u_e = 0, i.e. an equilibrium of the sampled plant (5),

    (A_m - I) x_me + B_m u_e = 0,       x_e = (x_me, u_e) = N theta,

with N a basis of the kernel of [A_m - I, B_m] (dimension d: d = m when A_m - I is invertible,
larger with integrators). The references name states or outputs; at an equilibrium the signal
i has the value c_i' x_e (a state: a unit row; an output: [C_p, D_p] row, since u = v there).
Inside C (the requested x_e must lie in the robust control invariant set, or the MPC cannot
reach it robustly) the target solves the small QP

    min_theta  sum_i w_i (c_i' N theta - r_i)^2 + sum_j rho_j (u_e,j)^2
    s.t.       N theta in C_delta  (C shrunk by the relative margin ``margin`` about an interior point)

Default weights (``docs/cases.md``): w_i = 1 / width_i^2 with width_i the width of signal i's
constraint box (1 if unbounded), so errors in different units are compared relative to their
ranges; rho_j = 1e-6 / width_j^2 on the inputs picks, among equally good equilibria, the one
with the smallest inputs. ``[reference.weights]`` overrides both by name.

For one reference and d = 1 (a single input and no integrator) the QP has a closed form: the
equilibria are s e with e scaled so that the signal equals s, and the target is r clipped to
C's range of s, shrunk by ``margin`` towards 0 (``C.max_along``).

C is any set of the common interface (:class:`controller_node.core.sets.base.ConvexSet`): an
explicit polytope or a lifted set C = {x : exists z, A_x x + A_z z <= b}; both enter the QP as
(A_x, A_z, b) (``C.lifted()``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import null_space
from scipy.optimize import linprog

from ..model import IncrementalModel, SignalRef
from ..sets.base import ConvexSet

__all__ = ["TargetCalculator", "Target", "TargetError", "signal_rows", "holdable_form", "DEFAULT_MARGIN"]


class TargetError(ValueError):
    """A referenced signal cannot be moved by any equilibrium of the plant."""

#: equilibria are kept this far inside C (relative), as the landed loop did (eq_margin)
DEFAULT_MARGIN = 1e-3
#: a request counts as reached when the target is within this (relative to max(1, |r|))
REACH_TOL = 1e-6


def signal_rows(model: IncrementalModel, signals: "list[SignalRef]") -> np.ndarray:
    """Rows c_i over x = (x_m, v) giving each referenced signal at an equilibrium (u = v)."""
    sp = model.sampled.plant
    n_p, m = sp.n, sp.m
    rows = []
    for s in signals:
        c = np.zeros(n_p + m)
        if s.kind == "state":
            c[s.index] = 1.0
        else:
            c[:n_p], c[n_p:] = sp.C[s.index], sp.D[s.index]
        rows.append(c)
    return np.array(rows).reshape(len(rows), n_p + m)


def holdable_form(cs, A_x, A_z, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows of the robustly holdable equilibria: C ~ B_w o W_x (for a lifted C the same tightening
    of its rows, which is sufficient) and (x, 0) in K."""
    n = cs.model.n
    tight = b - cs.W_x.linear_image_support(A_x, cs.model.B_w)
    Kx = cs.K.A[:, :n]
    return (np.vstack([A_x, Kx]), np.vstack([A_z, np.zeros((Kx.shape[0], A_z.shape[1]))]),
            np.concatenate([tight, cs.K.b]))


def _ray(A: np.ndarray, b: np.ndarray, e: np.ndarray) -> float:
    """Largest s >= 0 with A (s e) <= b, b >= 0 (the closed form of ``Polytope.max_along``)."""
    a = A @ e
    pos = a > 1e-14
    return float(np.min(b[pos] / a[pos])) if np.any(pos) else np.inf


@dataclass(frozen=True)
class Target:
    """One target: x_e for the MPC, the values it gives the referenced signals, and whether the
    request was reached (False: outside C, ``values`` is the nearest reachable)."""

    x_e: np.ndarray
    requested: np.ndarray
    values: np.ndarray
    reachable: bool
    inside_C: bool = True


class TargetCalculator:
    """Targets for the referenced ``signals`` (each a :class:`~..model.SignalRef`: a state or an
    output by index, as the case file names them) inside C."""

    def __init__(self, model: IncrementalModel, C: ConvexSet, signals, weights: dict | None = None,
                 widths: dict | None = None, margin: float = DEFAULT_MARGIN, hold=None):
        """``hold``: a ConstraintSet; then only *robustly holdable* equilibria are targets: x_e with
        (x_e, 0) in K and x_e in C ~ B_w o W_x, so that Delta u = 0 keeps the state in C whatever the
        actuator's error (at an equilibrium A x_e = x_e). Without it, every equilibrium in C."""
        self.model, self.C, self.signals = model, C, tuple(signals)
        sp = model.sampled.plant
        n_p, m = sp.n, sp.m
        self.n = n_p + m
        M = np.hstack([model.sampled.A_m - np.eye(n_p), model.sampled.B_m])
        self.N = null_space(M)                       # (n_p + m) x d
        self.d = self.N.shape[1]
        self.Cs = signal_rows(model, self.signals)   # k x n
        for s, g in zip(self.signals, self.Cs @ self.N):
            if np.linalg.norm(g) <= 1e-12 * max(1.0, np.linalg.norm(self.Cs)):
                raise TargetError(f"reference {s.name}: no equilibrium of the plant moves this signal "
                                  "(it is 0 at every equilibrium); check plant.A and plant.B")
        weights, widths = dict(weights or {}), dict(widths or {})
        self.w = np.array([weights.get(s.name, 1.0 / widths.get(s.name, 1.0) ** 2) for s in self.signals])
        names = sp.input_names or tuple(f"u{j}" for j in range(m))
        self.rho = np.array([weights.get(u, 1e-6 / widths.get(u, 1.0) ** 2) for u in names])
        self.margin = float(margin)
        self.A_x, self.A_z, self.b = C.lifted()
        self.hold = hold is not None
        if hold is not None:
            self.A_x, self.A_z, self.b = holdable_form(hold, self.A_x, self.A_z, self.b)
        self._cache: dict[tuple, Target] = {}
        self._line = None
        if len(self.signals) == 1 and self.d == 1:
            g = float(self.Cs[0] @ self.N[:, 0])
            if abs(g) > 1e-12:
                e = self.N[:, 0] / g                 # the equilibrium whose signal equals 1
                lo, hi = self.line_range(e)
                self._line = (e, lo, hi)

    # ranges ---------------------------------------------------------------------------------
    def line_range(self, e: np.ndarray) -> tuple[float, float]:
        """[s_lo, s_hi] with s e in C (explicit C containing the origin: the closed form)."""
        if self.A_z.shape[1] == 0 and np.all(self.b >= 0) and not self.hold:
            return -_ray(self.A_x, self.b, -e), _ray(self.A_x, self.b, e)   # max_equilibrium's closed form
        return self._lp_range(e)

    def _lp_range(self, e) -> tuple[float, float]:
        A = np.hstack([(self.A_x @ e)[:, None], self.A_z])
        out = []
        for sgn in (1.0, -1.0):
            c = np.zeros(A.shape[1])
            c[0] = -sgn
            res = linprog(c, A_ub=A, b_ub=self.b, bounds=[(None, None)] * A.shape[1], method="highs")
            out.append(sgn * -res.fun if res.status == 0 else (sgn * np.inf if res.status == 3 else np.nan))
        return out[1], out[0]     # (s_min, s_max)

    def reachable_ranges(self) -> list[tuple[float, float]]:
        """For each referenced signal, [min, max] of its value over the equilibria in C (LPs);
        (nan, nan) when C holds no equilibrium."""
        if self._line is not None:
            e, lo, hi = self._line
            return [(lo, hi)]
        A = np.hstack([self.A_x @ self.N, self.A_z])
        out = []
        for c_i in self.Cs:
            obj = np.concatenate([c_i @ self.N, np.zeros(self.A_z.shape[1])])
            vals = []
            for sgn in (-1.0, 1.0):
                res = linprog(-sgn * obj, A_ub=A, b_ub=self.b, bounds=[(None, None)] * A.shape[1], method="highs")
                vals.append(sgn * -res.fun if res.status == 0 else (sgn * np.inf if res.status == 3 else np.nan))
            out.append((vals[0], vals[1]))
        return out

    def unit_direction(self) -> np.ndarray | None:
        """An equilibrium direction along which the first referenced signal grows by 1 (None if
        no equilibrium moves it)."""
        if self._line is not None:
            return self._line[0]
        g = self.Cs[0] @ self.N
        if np.linalg.norm(g) < 1e-12:
            return None
        return self.N @ (g / (g @ g))

    # targets ---------------------------------------------------------------------------------
    def __call__(self, r) -> Target:
        r = np.asarray(r, float).reshape(len(self.signals))
        key = tuple(r.tolist())
        t = self._cache.get(key)
        if t is None:
            t = self._line_target(r) if self._line is not None else self._qp_target(r)
            self._cache[key] = t
        return t

    def _line_target(self, r: np.ndarray) -> Target:
        e, lo, hi = self._line
        if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
            return Target(np.zeros(self.n), r, np.zeros(1), False, False)
        if lo <= 0.0 <= hi:
            s_lo, s_hi = lo * (1 - self.margin), hi * (1 - self.margin)
        else:
            mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1 - self.margin)
            s_lo, s_hi = mid - half, mid + half
        s = float(np.clip(r[0], s_lo, s_hi))
        return Target(s * e, r, np.array([s]), _reached(s, r[0]))

    def _qp_target(self, r: np.ndarray) -> Target:
        import piqp

        N, Cs, w = self.N, self.Cs, self.w
        d, q = self.d, self.A_z.shape[1]
        S_u = np.hstack([np.zeros((self.rho.size, self.n - self.rho.size)), np.eye(self.rho.size)])
        Hth = N.T @ (Cs.T @ (w[:, None] * Cs) + S_u.T @ (self.rho[:, None] * S_u)) @ N
        P = np.zeros((d + q, d + q))
        P[:d, :d] = 2 * Hth
        P[d:, d:] = 2e-9 * np.eye(q)                     # z is free; a tiny weight keeps it bounded
        c = np.concatenate([-2 * N.T @ (Cs.T @ (w * r)), np.zeros(q)])
        G = np.hstack([self.A_x @ N, self.A_z])
        h = self._shrunk_b()
        z = None
        if h is not None:
            s = piqp.DenseSolver()
            s.settings.verbose = False
            s.setup(P + 1e-12 * np.eye(d + q), c, G=G, h_u=h)
            if s.solve() == piqp.PIQP_SOLVED:
                z = np.array(s.result.x)
        inside = z is not None
        if z is None:   # C holds no equilibrium: the nearest equilibrium, unconstrained
            th = np.linalg.lstsq(P[:d, :d] + 1e-12 * np.eye(d), -c[:d], rcond=None)[0]
        else:
            th = z[:d]
        x_e = N @ th
        vals = Cs @ x_e
        ok = inside and all(_reached(v, ri) for v, ri in zip(vals, r))
        return Target(x_e, r, vals, ok, inside)

    def _shrunk_b(self) -> np.ndarray | None:
        """b of C shrunk by ``margin`` about an interior point (the origin if it is inside)."""
        A_x, A_z, b = self.A_x, self.A_z, self.b
        if A_z.shape[1] == 0 and np.all(b > 0):
            return b * (1 - self.margin)
        A = np.hstack([A_x, A_z])
        nrm = np.linalg.norm(A, axis=1)
        res = linprog(np.r_[np.zeros(A.shape[1]), -1.0], A_ub=np.hstack([A, nrm[:, None]]), b_ub=b,
                      bounds=[(None, None)] * A.shape[1] + [(None, 1e6)], method="highs")
        if res.status != 0 or res.x[-1] <= 0:
            return None
        c = res.x[:-1]
        return b - self.margin * (b - A @ c)


def _reached(value: float, request: float) -> bool:
    return abs(value - request) <= REACH_TOL * max(1.0, abs(request))
