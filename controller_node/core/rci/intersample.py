"""Constraints at every time t, not only at the sampling instants (issue 9, item 3).

The paper's (17b)-(17c) hold at t = k T_s. For tau in [0, T_s] the command u(k) = v(k) + Delta u(k)
is held and, with the actuator's inter-sample bounds (declared per cell of the period),

    x_p(k T_s + tau) = x_nom(tau) + w_x(k, tau),   x_nom(tau) = e^{A_p tau} x_p(k) + Gamma(tau) u(k),
    u_p(k T_s + tau) = v(k) + diag(lam) Delta u(k) + e_u(k, tau)  for some lam in [0, 1]^m,
    |w_x| <= W_x^inter,  |e_u| <= W_u^inter,

in the model's (command) units (B = B_p K_a, D = D_p K_a). A constrained row r'(C_p x_p + D_p u_p)
<= b (outputs, and the state rows with C = H_x, D = 0) then holds for every tau if, for every
corner lam of [0, 1]^m (the row is affine in lam, so the corners bound it),

    g_r(tau) := r'(C_p x_nom(tau) + D_p (v + diag(lam) Delta u)) <= b - |r'C_p| W_x^inter - |r'D_p| W_u^inter.

g_r is affine in (x_p, v, Delta u) for each tau, so it is imposed at tau_j = j h, j = 0 .. N,
h = T_s / N. Between grid points, the linear interpolation error of a C^2 function is at most
h^2/8 max |g_r''| (g - its chord vanishes at both ends; the standard bound), and
g_r''(tau) = r'C_p A_p e^{A_p tau} (A_p x_p + B u(k)), bounded by Lambda_r zeta with
Lambda_r >= sup_tau |r'C_p A_p e^{A_p tau}| (a fine grid times e^{|A_p| h_f}, entrywise) and zeta
the largest |A_p x_p + B u| over a box containing the states of C and U (the D_p term is constant
in tau for a fixed lam). So the rows at the grid points are tightened by mu_r = h^2/8 Lambda_r zeta
as well. The plant input u_p(t) in U needs v(k) and u(k) in U ~ W_u^inter (then every
v + diag(lam) Delta u is; the command box, conservative when U_a is inside U_p).

The box of x_p must contain C, which is not known before C is: it is taken from K (the
sampled-instant constraints) when K bounds x_p, else from the C of the sampled design (a superset
of the C of the tighter constraints for the exact maximal RCI set); the C finally obtained is
checked to lie in the box used (else the design is repeated with the larger box), so the
guarantee does not depend on the monotonicity of the RCI method.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import expm

from ..constraints import ConstraintSet, Limits, NoRoomError, constraint_set
from ..model import IncrementalModel
from ..sets.polytope import Polytope
from .exact import maximal_rci
from .result import BudgetExceeded, RCIBudget, RCIError, RCIMethod
from .steps import admissible_inputs

__all__ = ["IntersampleSpec", "intersample_rows", "intersample_constraints", "intersample_design", "DEFAULT_GRID"]

#: Grid intervals N per sampling period at which the controller imposes the constraints (the
#: cells it asks the actuator for; :func:`_choose_grid` merges them where fewer suffice).
DEFAULT_GRID = 40
#: The fewest grid intervals the controller uses, and the largest interpolation margin mu it
#: accepts before taking more, as a share of each limit.
MIN_GRID, MU_SHARE = 10, 0.01
#: Fine grid for Lambda_r (sup of |r'C_p A_p e^{A_p tau}|).
_FINE = 1024
#: Exact budget for C with the inter-sample rows in K (else they are certified instead).
ROWS_MAX_FACETS, ROWS_MAX_SECONDS = 1500, 3.0
#: Rounds of tightening the sampled rows until the inter-sample rows are certified (exact C).
MAX_TIGHTEN = 8
#: An inter-sample row counts as certified when its LP maximum is below its bound by this much
#: (relative to max(1, |bound|)): LP and vertex round-off stay far below it.
CERT_SLACK = 1e-7
#: Relative and absolute inflation of the box of C (qhull's vertices are exact to round-off only).
_BOX_REL, _BOX_ABS = 1e-6, 1e-9


@dataclass(frozen=True, eq=False)
class IntersampleSpec:
    """What the inter-sample rows of K were built from: the declared bounds, the grid and the
    interpolation margin mu per constrained row (outputs, then states), and the box of x_p."""

    W_x_inter: np.ndarray
    W_u_inter: np.ndarray
    grid: int
    margin: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray


class IntersampleNotCertified(RCIError):
    """The inter-sample constraints could not be certified for this contract (the round fails)."""

    code = "INTERSAMPLE_NOT_CERTIFIED"


def _rows(model: IncrementalModel, limits: Limits):
    """Constrained rows (Rc x_p + Rd u_p <= b): outputs H_y (C_p, D_p), then states H_x (I, 0)."""
    sp = model.sampled.plant
    m = sp.m
    Rc = np.vstack([limits.H_y @ sp.C, limits.H_x])
    Rd = np.vstack([limits.H_y @ sp.D, np.zeros((limits.H_x.shape[0], m))])
    return Rc, Rd, np.concatenate([limits.h_y, limits.h_x])


def _command_box(limits: Limits, x_lo, x_hi, du_max, n_p: int):
    """A box of u(k) = v + Delta u: the box of v widened by du_max, and in U."""
    return np.maximum(limits.u_lo, x_lo[n_p:] - du_max), np.minimum(limits.u_hi, x_hi[n_p:] + du_max)


def _margins(A: np.ndarray, B: np.ndarray, Rc: np.ndarray, ts: float, grid: int, x_lo, x_hi, u_lo, u_hi):
    """mu_r = h^2/8 Lambda_r zeta (module docstring), for every row."""
    n = A.shape[0]
    hf = ts / _FINE
    with np.errstate(all="ignore"):
        E1 = expm(A * hf)
        growth = expm(np.abs(A) * hf)
    L, Ek = np.zeros_like(Rc), np.eye(n)
    RA = Rc @ A
    for _ in range(_FINE):
        L = np.maximum(L, np.abs(RA @ Ek))
        Ek = Ek @ E1
    Lam = L @ growth
    cx, rx = 0.5 * (x_lo + x_hi), 0.5 * (x_hi - x_lo)
    cu, ru = 0.5 * (u_lo + u_hi), 0.5 * (u_hi - u_lo)
    zeta = np.abs(A @ cx + B @ cu) + np.abs(A) @ rx + np.abs(B) @ ru
    h = ts / grid
    return h * h / 8.0 * (Lam @ zeta)


def intersample_rows(cs: ConstraintSet, W_x_inter, W_u_inter, x_lo, x_hi, grid: int = DEFAULT_GRID,
                     limits: Limits | None = None):
    """The inter-sample rows over (x, Delta u) = (x_p, v, Delta u) for the constraints ``limits``
    (default ``cs.limits``): returns (H_y, h_y, owner, H_u, h_u, spec), the output and state rows
    at the grid points and corners (``owner``: the constrained row each comes from, outputs then
    states) and the plant-input rows.

    ``W_x_inter``, ``W_u_inter``: the actuator's declared half-widths (plant-state and command
    units), one row per cell; ``x_lo``, ``x_hi``: a box of x = (x_p, v) containing the RCI set
    (for the margin mu).
    Raises :class:`NoRoomError` when the tightening leaves no room in a box of the limits."""
    model = cs.model
    limits = cs.limits if limits is None else limits
    sp = model.sampled.plant
    n_p, m = sp.n, sp.m
    A, B, ts = sp.A, sp.B, model.sampled.ts
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or not 1 <= grid <= 1000:
        raise ValueError(f"intersample grid: must be an integer in 1 .. 1000, got {grid!r}")
    grid = int(grid)
    wx = np.asarray(W_x_inter, float).reshape(grid, n_p)
    wu = np.asarray(W_u_inter, float).reshape(grid, m)
    if not (np.all(np.isfinite(wx)) and np.all(np.isfinite(wu))) or np.any(wx < 0) or np.any(wu < 0):
        raise ValueError("intersample bounds: half-widths must be finite and >= 0")
    Rc, Rd, b = _rows(model, limits)
    x_lo, x_hi = np.asarray(x_lo, float).reshape(n_p + m), np.asarray(x_hi, float).reshape(n_p + m)
    c_lo, c_hi = _command_box(limits, x_lo, x_hi, cs.du_max, n_p)
    mu = _margins(A, B, Rc, ts, grid, x_lo[:n_p], x_hi[:n_p], c_lo, c_hi)
    # cell c = [tau_c, tau_{c+1}]: its rows hold at both ends with the cell's bounds; grid point j
    # belongs to cells j-1 and j, so it takes the larger tightening of the two
    t_cell = np.abs(Rc) @ wx.T + np.abs(Rd) @ wu.T                 # (rows, cells)
    t_pt = np.maximum(np.hstack([t_cell[:, :1], t_cell]), np.hstack([t_cell, t_cell[:, -1:]]))
    bt_pt = b[:, None] - t_pt - mu[:, None]                        # (rows, grid + 1)
    for up, dn in limits.y_pairs:
        if np.any(bt_pt[up] + bt_pt[dn] <= 0):
            raise NoRoomError("the inter-sample error bounds leave no room in the output constraints")
    H_u, h_u = _input_rows(limits, n_p, wu.max(axis=0))    # NoRoomError if W_u^inter leaves no room in U
    # [e^{A tau_j}, Gamma(tau_j)] from one augmented exponential per grid step, powered up
    M = np.zeros((n_p + m, n_p + m))
    M[:n_p, :n_p], M[:n_p, n_p:] = A, B
    F = expm(M * (ts / grid))
    P = np.eye(n_p + m)
    H, h, owner = [], [], []
    # u_p(tau) in v + diag(lam) Delta u + W_u^inter for some lam in [0, 1]^m: the corners suffice
    corners = [np.array(c, float) for c in np.ndindex(*(2,) * m)] if np.any(Rd != 0) else [np.ones(m)]
    for j in range(grid + 1):
        E, Gam = P[:n_p, :n_p], P[:n_p, n_p:]
        for lam in corners:
            H.append(np.hstack([Rc @ E, Rc @ Gam + Rd, Rc @ Gam + Rd * lam[None, :]]))
            h.append(bt_pt[:, j])
            owner.append(np.arange(len(b)))
        P = F @ P
    spec = IntersampleSpec(wx, wu, grid, mu, x_lo, x_hi)
    return np.vstack(H), np.concatenate(h), np.concatenate(owner), H_u, h_u, spec


def _input_rows(limits: Limits, n_p: int, wu_max: np.ndarray):
    """v(k) and u(k) = v + Delta u in U ~ W_u^inter: then u_p(t) in U at every t."""
    m = wu_max.size
    Zm, I, Z = np.zeros((m, n_p)), np.eye(m), np.zeros((m, m))
    H_u = np.vstack([np.hstack([Zm, I, I]), np.hstack([Zm, -I, -I]), np.hstack([Zm, I, Z]), np.hstack([Zm, -I, Z])])
    lo, hi = limits.u_lo + wu_max, limits.u_hi - wu_max
    if np.any(lo >= hi):
        raise NoRoomError("the inter-sample error bound W_u^inter leaves no room in the input range")
    return H_u, np.concatenate([hi, -lo, hi, -lo])


def intersample_constraints(cs: ConstraintSet, W_x_inter, W_u_inter, x_lo, x_hi,
                            grid: int = DEFAULT_GRID) -> ConstraintSet:
    """K of ``cs`` (the sampled-instant constraints) intersected with all the inter-sample rows
    (:func:`intersample_rows`)."""
    H, h, _, H_u, h_u, spec = intersample_rows(cs, W_x_inter, W_u_inter, x_lo, x_hi, grid)
    K = Polytope.from_halfspaces(np.vstack([cs.K.A, H, H_u]), np.concatenate([cs.K.b, h, h_u])).reduce()
    return replace(cs, K=K, intersample=spec)


def _box(S, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box of a set's x = (x_p, v) coordinates (support functions; inf when unbounded)."""
    lo, hi = S.bounding_box()
    return np.asarray(lo, float)[:n], np.asarray(hi, float)[:n]


def _padded(lo, hi):
    with np.errstate(invalid="ignore"):
        pad = _BOX_REL * np.maximum(np.abs(lo), np.abs(hi)) + _BOX_ABS
    return lo - pad, hi + pad


def _choose_grid(cs: ConstraintSet, W_x_inter, W_u_inter, x_lo, x_hi):
    """The controller's grid: the fewest cells (a divisor of the actuator's, from 10 on) whose
    interpolation margin mu is at most MU_SHARE of every limit (else the actuator's cells). Cells
    are merged by the max over the actuator's cells they hold. Returns (grid, W_x_inter, W_u_inter)."""
    wx, wu = np.asarray(W_x_inter, float), np.asarray(W_u_inter, float)
    N_a = wx.shape[0]
    model, limits = cs.model, cs.limits
    sp = model.sampled.plant
    n_p = sp.n
    Rc, _, b = _rows(model, limits)
    x_lo, x_hi = np.asarray(x_lo, float), np.asarray(x_hi, float)
    c_lo, c_hi = _command_box(limits, x_lo, x_hi, cs.du_max, n_p)
    mu1 = _margins(sp.A, sp.B, Rc, model.sampled.ts, 1, x_lo[:n_p], x_hi[:n_p], c_lo, c_hi)   # mu ~ 1/grid^2
    need = np.sqrt(np.max(mu1 / np.maximum(np.abs(b), 1e-300) / MU_SHARE)) if b.size else 1.0
    grids = [g for g in range(1, N_a + 1) if N_a % g == 0 and g >= min(MIN_GRID, N_a)]
    grid = next((g for g in grids if g >= need), N_a)
    k = N_a // grid
    return grid, wx.reshape(grid, k, -1).max(axis=1), wu.reshape(grid, k, -1).max(axis=1)


def _with_rows(cs: ConstraintSet, H, h) -> ConstraintSet:
    K = Polytope.from_halfspaces(np.vstack([cs.K.A, H]), np.concatenate([cs.K.b, h])).reduce()
    return replace(cs, K=K)


def intersample_design(model: IncrementalModel, limits: Limits, du, W_x, W_u, W_x_inter, W_u_inter,
                       build_rci, grid: int | None = None):
    """The robust design with the constraints at every t: returns (ConstraintSet, RCIResult).

    ``build_rci`` computes C from a constraint set (the negotiation's). ``W_x_inter``,
    ``W_u_inter``: the actuator's bounds, one row per cell; the grid is chosen from the cells
    (:func:`_choose_grid`), ``grid`` only keeps the implicit path's (None: choose there too).

    * Exact C (a polytope): the inter-sample rows are *certified* rather than added to K, which
      would multiply the facets of C. The sampled-instant output and state rows are tightened by
      theta until every inter-sample row holds on the whole admissible set C_Delta_u (the MPC's
      (18d) keeps (x(k), Delta u(k)) in it): theta_r grows by the largest excess of row r's
      inter-sample rows, an LP support of C_Delta_u each (at most MAX_TIGHTEN rounds).
    * Implicit C: the inter-sample rows are added to K (the tube's rows are tightened per step,
      so they cost LPs, not facets).

    The box of x for the margin mu is the C just computed (then the rows are checked over it, so
    the certificate is for that C); for the implicit method K's box, or the sampled design's C
    when K does not bound x, and the final C is checked to lie in it."""
    n = model.n       # the box is over x = (x_p, v)
    H_u, h_u = _input_rows(limits, model.sampled.plant.n, np.asarray(W_u_inter, float).max(axis=0))
    cs0 = _with_rows(constraint_set(model, limits, du, W_x, W_u), H_u, h_u)
    r0 = build_rci(cs0)
    if r0.empty:
        return cs0, r0
    if r0.method is RCIMethod.EXACT:
        # the rows in K, when that C stays within a small exact budget (the least conservative)
        lo, hi = _padded(*_box(r0.C, n))
        grid, W_x_inter, W_u_inter = _choose_grid(cs0, W_x_inter, W_u_inter, lo, hi)
        try:
            cs = intersample_constraints(cs0, W_x_inter, W_u_inter, lo, hi, grid)
            rci = maximal_rci(cs, progress=False, budget=RCIBudget(max_facets=ROWS_MAX_FACETS,
                                                                   max_seconds=ROWS_MAX_SECONDS))
            clo, chi = _box(rci.C, n) if not rci.empty else (lo, hi)
            if rci.empty or (rci.certified and np.all(clo >= lo) and np.all(chi <= hi)):
                return cs, rci
        except (BudgetExceeded, RCIError):
            pass
        ny = limits.H_y.shape[0]
        theta = np.zeros(ny + limits.H_x.shape[0])
        cs, r = cs0, r0
        for _ in range(MAX_TIGHTEN):
            lo, hi = _padded(*_box(r.C, n))
            H, h, owner, _, _, spec = intersample_rows(cs0, W_x_inter, W_u_inter, lo, hi, grid, limits)
            cs = replace(cs, intersample=spec)
            L = admissible_inputs(cs, r.C)
            excess = L.support(H) - h
            scale = np.maximum(1.0, np.abs(h))
            worst = np.full(len(theta), -np.inf)
            np.maximum.at(worst, owner, excess / scale)
            if np.all(worst <= -CERT_SLACK):
                return cs, r
            # tighten the sampled rows of the rows that stick out, and recompute C
            grow = np.zeros(len(theta))
            np.maximum.at(grow, owner, np.maximum(excess, 0.0))
            theta = theta + grow * 1.02 + (worst > -CERT_SLACK) * CERT_SLACK * 2 * np.maximum(
                1.0, np.abs(np.concatenate([limits.h_y, limits.h_x])))
            lim = Limits(limits.H_y, limits.h_y - theta[:ny], limits.H_x, limits.h_x - theta[ny:],
                         limits.u_lo, limits.u_hi, limits.y_pairs)
            cs = _with_rows(constraint_set(model, lim, du, W_x, W_u), H_u, h_u)
            r = build_rci(cs)
            if r.empty:
                return replace(cs, intersample=spec), r
            if r.method is not RCIMethod.EXACT:
                break
        else:
            raise IntersampleNotCertified(f"the inter-sample constraints are not certified after {MAX_TIGHTEN} "
                                          "tightenings of the sampled ones")
    # implicit C: all the rows in K
    lo, hi = _padded(*_box(cs0.K, n))
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        lo, hi = _padded(*_box(r0.C, n))
    if np.asarray(W_x_inter).shape[0] != grid:
        grid, W_x_inter, W_u_inter = _choose_grid(cs0, W_x_inter, W_u_inter, lo, hi)
    for _ in range(3):
        cs = intersample_constraints(cs0, W_x_inter, W_u_inter, lo, hi, grid)
        rci = build_rci(cs)
        if rci.empty:
            return cs, rci
        clo, chi = _box(rci.C, n)
        if np.all(clo >= lo) and np.all(chi <= hi):
            return cs, rci
        lo, hi = _padded(np.minimum(lo, clo), np.maximum(hi, chi))
    raise IntersampleNotCertified("the RCI set does not settle inside the box used for the inter-sample margin")
