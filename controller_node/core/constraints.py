"""The constraints (2), (5c), (6c) and (17c) as one polytope K over (x, Delta u), x = (x_m, v).

The controller enforces, in the model's units (inputs in the *command's* unit, see below):

* outputs    H_y y_p <= h_y     (boxes y_min <= y_p <= y_max and optional general rows H y <= h),
* states     H_x x_p <= h_x     (boxes x_min <= x_p <= x_max; optional),
* inputs     u_lo <= u <= u_hi  (U = U_p n U_a, a box),
* steps      |Delta u| <= du_max (Delta U, the contract's box).

Written for the true system at sampling instants (case-study.md, item 5). At t = k T_s the plant
input is the actuator output, which still lags the new command: u_p(k T_s) = v(k) + w_u(k),
w_u in W_u (see ``actuator_node.core.error_sets``). Hence

    H_y (C_p x_m + D_p v) <= h_y - h_{D_p o W_u}(H_y)     (Ybar = Y ~ D_p o W_u)
    v in Ubar = U ~ W_u,  u(k) = v + Delta u in U,  Delta u in Delta U,  H_x x_m <= h_x.

This differs from (17b)-(17c), which apply the new command instantly (y = C x + D Delta u +
D w_u, v + Delta u in Ubar): at the sampling instant the true plant still sees v + w_u, not
v + Delta u. The nominal design uses the same rows with W_u = {0}. States need no tightening:
x_m(k) is the measured x_p(k).

Units. With an actuator of dc gain K_a = diag(k) (declared; the paper assumes K_a = I) the model
is written in command units: the plant seen by the controller is (A_p, B_p K_a, C_p, D_p K_a)
(:meth:`controller_node.core.model.Plant.commanded`), U_p is mapped to {u : K_a u in U_p}, and the
actuator declares W_u in command units. With K_a = I nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import IncrementalModel
from .sets.base import PolytopeError
from .sets.polytope import Box, Polytope

__all__ = ["Limits", "ConstraintSet", "NoRoomError", "build_constraints", "constraint_set"]


class NoRoomError(PolytopeError):
    """The error set W_u leaves no room in an output or input constraint (the contract is too loose)."""

    code = "NO_ROOM"


def _rows_from_bounds(lo, hi, size: int, what: str) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Rows of lo <= z <= hi (infinite entries give no row); pairs of (upper row, lower row)."""
    lo = np.full(size, -np.inf) if lo is None else np.asarray(lo, float).reshape(size)
    hi = np.full(size, np.inf) if hi is None else np.asarray(hi, float).reshape(size)
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise ValueError(f"{what}: bounds must not be NaN")
    if np.any(lo >= hi):
        j = int(np.flatnonzero(lo >= hi)[0])
        raise ValueError(f"{what}: lower bound {lo[j]:g} must be < upper bound {hi[j]:g} (entry {j})")
    # all upper rows first, then all lower rows: [I; -I] for a full box, as (17c) stacks them
    I = np.eye(size)
    up_idx, dn_idx = np.flatnonzero(np.isfinite(hi)), np.flatnonzero(np.isfinite(lo))
    H = np.vstack([I[up_idx], -I[dn_idx]]).reshape(-1, size)
    rhs = np.concatenate([hi[up_idx], -lo[dn_idx]])
    pos_up = {int(j): i for i, j in enumerate(up_idx)}
    pos_dn = {int(j): len(up_idx) + i for i, j in enumerate(dn_idx)}
    pairs = [(pos_up[j], pos_dn[j]) for j in range(size) if j in pos_up and j in pos_dn]
    return H, rhs, pairs


@dataclass(frozen=True, eq=False)
class Limits:
    """The constraints the controller enforces, in the model's units (inputs in command units).

    ``H_y y <= h_y`` on the constrained outputs, ``H_x x_p <= h_x`` on the plant states (may have
    no rows), ``u_lo <= u <= u_hi`` on the command (U). ``y_pairs`` lists (upper, lower) row pairs
    of output boxes, used to report a W_u that leaves no room between them.
    """

    H_y: np.ndarray
    h_y: np.ndarray
    H_x: np.ndarray
    h_x: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    y_pairs: tuple[tuple[int, int], ...] = ()

    @classmethod
    def from_bounds(cls, p: int, n_p: int, m: int, *, y_min=None, y_max=None, u_min=None, u_max=None,
                    x_min=None, x_max=None, H_y=None, h_y=None) -> "Limits":
        """Boxes (infinite entries mean "no bound"), plus optional general output rows H_y y <= h_y."""
        Hy, hy, pairs = _rows_from_bounds(y_min, y_max, p, "output bounds")
        if H_y is not None:
            H_y = np.atleast_2d(np.asarray(H_y, float))
            h_y = np.asarray(h_y, float).ravel()
            if H_y.shape[1] != p or H_y.shape[0] != h_y.shape[0]:
                raise ValueError(f"H_y must be r x {p} with h_y of length r, got {H_y.shape} and {h_y.shape}")
            Hy, hy = np.vstack([Hy, H_y]), np.concatenate([hy, h_y])
        Hx, hx, _ = _rows_from_bounds(x_min, x_max, n_p, "state bounds")
        u_lo = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(m)
        u_hi = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(m)
        if np.any(u_lo >= u_hi):
            raise ValueError("input bounds: u_min must be < u_max in every entry")
        return cls(Hy, hy, Hx, hx, u_lo, u_hi, tuple(pairs))

    @classmethod
    def symmetric(cls, y_max, u_lo, u_hi, n_p: int) -> "Limits":
        """Symmetric output boxes |y| <= y_max and u_lo <= u <= u_hi."""
        y_max = np.asarray(y_max, float).ravel()
        u_lo = np.asarray(u_lo, float).ravel()
        return cls.from_bounds(y_max.size, n_p, u_lo.size, y_min=-y_max, y_max=y_max, u_min=u_lo, u_max=u_hi)

    def with_input_range(self, lo, hi) -> "Limits":
        """U n [lo, hi] (e.g. the actuator's declared range U_a)."""
        lo = np.maximum(self.u_lo, np.asarray(lo, float).ravel())
        hi = np.minimum(self.u_hi, np.asarray(hi, float).ravel())
        return Limits(self.H_y, self.h_y, self.H_x, self.h_x, lo, hi, self.y_pairs)


@dataclass(frozen=True, eq=False)
class ConstraintSet:
    """K = {(x, Delta u) : H [x; Delta u] <= h} with the model and the disturbance it was built for."""

    model: IncrementalModel
    K: Polytope
    W_x: Box
    W_u: Box
    du_max: np.ndarray
    limits: Limits | None = None
    #: the inter-sample rows' data (:class:`controller_node.core.rci.intersample.IntersampleSpec`);
    #: None: the paper's constraints at the sampling instants only
    intersample: object | None = None


def constraint_set(model: IncrementalModel, limits: Limits, du_max, W_x=None, W_u=None) -> ConstraintSet:
    """K for (17) with the constraints ``limits`` and Delta U = {|Delta u| <= du_max}.

    ``W_x``, ``W_u`` are the declared error boxes: arrays of half-widths or symmetric
    :class:`Box` es (None: zeros, the nominal design). Raises :class:`NoRoomError` when W_u leaves no room in an output box or the input range, and
    ``ValueError`` for a U with an infinite bound (the command must be bounded: U_a is).
    """
    sp = model.sampled.plant
    n_p, m = sp.n, sp.m
    C_p, D_p = sp.C, sp.D
    du = np.asarray(du_max, float).reshape(m)
    wx = _half_widths(W_x, n_p, "W_x")
    wu = _half_widths(W_u, m, "W_u")
    if np.any(du <= 0) or not np.all(np.isfinite(du)):
        raise ValueError(f"du_max: every bound must be finite and > 0, got {du.tolist()}")
    u_lo, u_hi = limits.u_lo, limits.u_hi
    if not (np.all(np.isfinite(u_lo)) and np.all(np.isfinite(u_hi))):
        raise ValueError("the input range U must be bounded (intersect U_p with the actuator's U_a)")
    H_y, h_y = limits.H_y, limits.h_y
    y_bar = h_y - np.abs(H_y @ D_p) @ wu          # Ybar = Y ~ D_p o W_u
    u_bar_lo, u_bar_hi = u_lo + wu, u_hi - wu     # Ubar = U ~ W_u
    for up, dn in limits.y_pairs:
        if y_bar[up] + y_bar[dn] <= 0:
            raise NoRoomError("the error set W_u leaves no room in the output or input constraints")
    if np.any(u_bar_lo >= u_bar_hi):
        raise NoRoomError("the error set W_u leaves no room in the output or input constraints")
    Zm = np.zeros((m, n_p))
    I, Z = np.eye(m), np.zeros((m, m))
    HC, HD = H_y @ C_p, H_y @ D_p
    Y = np.hstack([HC, HD, np.zeros((H_y.shape[0], m))])       # H_y (C_p x_m + D_p v): (17b) at k T_s
    Ux = np.hstack([Zm, I, Z])                                 # v in Ubar: (17c) at k T_s
    X = np.hstack([limits.H_x, np.zeros((limits.H_x.shape[0], 2 * m))])
    Ucmd = np.hstack([Zm, I, I])                               # the command u = v + Delta u in U
    Du = np.hstack([Zm, Z, I])
    H = np.vstack([Y, X, Ux, -Ux, Ucmd, -Ucmd, Du, -Du])
    h = np.concatenate([y_bar, limits.h_x, u_bar_hi, -u_bar_lo, u_hi, -u_lo, du, du])
    K = Polytope.from_halfspaces(H, h).reduce()
    return ConstraintSet(model, K, Box.symmetric(wx), Box.symmetric(wu), du, limits)


def _half_widths(W, size: int, name: str) -> np.ndarray:
    """Half-widths of a symmetric error box given as an array, a :class:`Box` or None (zeros)."""
    if W is None:
        return np.zeros(size)
    if isinstance(W, Box):
        if np.any(W.center != 0):
            raise ValueError(f"{name}: the error sets are symmetric boxes; this Box is centred at "
                             f"{W.center.tolist()}")
        W = W.half
    w = np.asarray(W, float).ravel()
    if w.shape != (size,):
        raise ValueError(f"{name}: expected {size} half-width(s), got {w.size}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"{name}: half-widths must be finite and >= 0, got {w.tolist()}")
    return w


def build_constraints(model: IncrementalModel, y_max, u_lo, u_hi, du_max, W_x=None, W_u=None) -> ConstraintSet:
    """K for symmetric output boxes |y| <= y_max and U = [u_lo, u_hi]; see :func:`constraint_set`
    for general limits."""
    sp = model.sampled.plant
    y_max = np.asarray(y_max, float).reshape(sp.p)
    if np.any(y_max <= 0):
        raise ValueError("y_max: every bound must be > 0")
    lim = Limits.symmetric(y_max, u_lo, u_hi, sp.n)
    return constraint_set(model, lim, du_max, W_x, W_u)
