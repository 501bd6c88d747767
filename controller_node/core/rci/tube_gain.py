"""The tube's policy: which stabilising gain F absorbs the disturbance (issue 19).

The tube of :mod:`.tube` certifies {x : nominal constraints tightened by sigma_j}, and it is empty
as soon as the disturbance response under F needs more than the constraints allow at every
equilibrium,

    sigma_inf,r = sum_{i >= 0} |M_r Phi^i B_w| w_bar  >  g_r - G_r xbar     for some row r of K,

with M = G + H F and Phi = A + B F. The LQR gain of the MPC weights is often aggressive: its
response to W_x uses more Delta u than Delta U allows. Because the actuator's W_x scales with
Delta U, the ratio sigma_inf,r / (g_r - G_r xbar) of a Delta u row is the same at every scale, so
shrinking Delta U (Algorithm 1, step 7) cannot cure it; another gain can (sets-notes.md, "When one
fixed tube gain is not enough": 1.17x the room with the MPC weights, 0.90x with a detuned gain).

:func:`search_gain` keeps the MPC gain when its tube has room (so every case that certified
before keeps its set, bit for bit) and otherwise searches a family of LQR gains, each scored by
the *relative room* of its tube, one LP:

    rho(F) = max_{xbar, t} t   s.t.  G xbar + sigma_inf(F) + t s <= g,   A xbar = xbar,

s_r = |g_r| (the row's own scale, so that an output bound of 2 and a Delta u bound of 0.05 count
alike; rows with g_r ~ 0 get 1e-3 of the largest). rho > 0 means the tube of F is non-empty; the
gain with the largest rho is taken. The family is the LQR gains of (Q, R * 10^k) for the MPC
weights and for Bryson's rule (Q_ii = 1 / x_max_i^2 from K's bounds on x, R_jj = 1 / du_max_j^2),
k = 0, 0.5, .., 6: from the MPC's tuning to a gain that barely moves Delta u (as k grows the LQR
gain tends to the minimum-energy stabiliser, which leaves the stable modes alone: "K = 0 for a
stable plant" in the incremental model, where F = 0 itself is not stabilising). The choice is a
heuristic; the set built with it is certified as every tube set is (:mod:`.tube_certificate`).

When no gain of the family has room, the best one's blocking row is reported
(:class:`Blocking`): which row, what it needs, what it has. That is "no certificate found", not
"C is empty": the maximal C may still exist (only the exact method, or a proof, says empty).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import null_space

from ..constraints import ConstraintSet
from ..model import lqr
from ..sets.base import EMPTY_TOL, PolytopeError
from ..sets.lp import LPCount
from ..sets.polytope import Box
from .result import W_INFLATION, RCIError, Unbounded
from .tube_sets import sigma_series

__all__ = ["Blocking", "GainChoice", "search_gain", "sigma_inf", "relative_room", "describe_row", "blocking_row", "scaling_rows", "scaling_room", "DETUNE_EXPONENTS",
           "SIGMA_MAX_TERMS", "SCORE_TOL", "PATIENCE"]

#: R is scaled by 10^k for these k (both weight families)
DETUNE_EXPONENTS = tuple(0.5 * i for i in range(13))
#: the scores' series stop when a term is below this fraction of the sum
SCORE_TOL = 1e-6
#: the search along one family stops after this many scores in a row below its best (the relative
#: room rises and then falls as R grows: more room on the Delta u rows, less on the others)
PATIENCE = 2
#: at most this many terms of sigma_inf's series (a closed loop that slow is not a useful tube)
SIGMA_MAX_TERMS = 20_000


@dataclass(frozen=True)
class Blocking:
    """Why a tube is empty: row ``row`` of K (``what``) needs ``need`` = sigma_inf,r but the best
    equilibrium leaves it only ``room`` = g_r - G_r xbar."""

    row: int
    what: str
    need: float
    room: float
    #: the row of K itself (unit norm), so that two rounds can tell whether the same row blocked
    normal: np.ndarray | None = None
    #: the best relative room the method found for the rows of K whose bound scales with Delta U
    #: (the |Delta u_j| <= du_j rows) alone: what any smaller Delta U can at most give when W
    #: scales with Delta U; <= 0 means shrinking cannot cure the failure (nan: not computed)
    limit: float = float("nan")

    @property
    def ratio(self) -> float:
        """need / room: above 1 the tube is empty; for a Delta u row it does not change with the scale
        of Delta U (W scales with it)."""
        return self.need / self.room if self.room > 0 else np.inf

    def text(self) -> str:
        return (f"row {self.row} of K ({self.what}) needs sigma_inf = {self.need:.4g} but the best equilibrium "
                f"leaves only {self.room:.4g} ({self.ratio:.3g}x its room)")


@dataclass(frozen=True, eq=False)
class GainChoice:
    """The gain the tube uses and how it was chosen."""

    F: np.ndarray
    label: str              # "the MPC weights' LQR gain" or the family member
    rel_room: float         # rho(F) (> 0: the tube is non-empty)
    tried: int              # gains scored
    blocking: Blocking | None   # the best gain's blocking row when none has room
    seconds: float
    searched: bool          # False: the MPC gain had room, no search
    F_mpc: np.ndarray | None = None     # the MPC weights' gain (the response LP starts from it)
    #: sigma_inf of F as the construction sums it (when F is the MPC gain: computed once, reused)
    sigma: np.ndarray | None = None


def describe_row(cs: ConstraintSet, r: int) -> str:
    """What row r of K bounds, in the case's names: a Delta u bound, an input bound, the command
    u + Delta u, or a row of the outputs/states."""
    mdl = cs.model
    n, m = mdl.n, mdl.m
    n_p = n - m
    a = cs.K.A[r]
    tol = 1e-9 * max(1.0, float(np.max(np.abs(a))))
    nz_x, nz_v, nz_du = (np.flatnonzero(np.abs(a[sl]) > tol) for sl in (slice(0, n_p), slice(n_p, n), slice(n, n + m)))
    sign = "<=" if np.sum(a) >= 0 else ">="
    inputs = mdl.sampled.plant.input_names

    def inp(j: int) -> str:
        return inputs[j] if j < len(inputs) else f"u[{j}]"
    if not nz_x.size and not nz_v.size and nz_du.size == 1:
        return f"Delta u of {inp(int(nz_du[0]))} {sign} bound"
    if not nz_x.size and nz_v.size == 1 and not nz_du.size:
        return f"input {inp(int(nz_v[0]))} {sign} bound (previous command)"
    if not nz_x.size and nz_v.size == 1 and nz_du.size == 1 and nz_v[0] == nz_du[0]:
        return f"command {inp(int(nz_v[0]))} (previous + Delta u) {sign} bound"
    lim = cs.limits
    if lim is not None and not nz_du.size and lim.H_y.shape[0]:
        plant = mdl.sampled.plant
        rows = np.hstack([lim.H_y @ plant.C, lim.H_y @ plant.D])
        rows = rows / np.maximum(np.linalg.norm(rows, axis=1), 1e-300)[:, None]
        unit = a[:n] / max(float(np.linalg.norm(a[:n])), 1e-300)
        hit = np.flatnonzero(np.abs(rows @ unit - 1.0) <= 1e-9)
        if hit.size:
            i = int(hit[0])
            nzy = np.flatnonzero(np.abs(lim.H_y[i]) > 1e-12)
            if nzy.size == 1:
                names = plant.output_names
                j = int(nzy[0])
                name = names[j] if j < len(names) else f"y[{j}]"
                return f"output {name} {'upper' if lim.H_y[i, j] > 0 else 'lower'} bound"
            return f"output constraint row {i}"
    return "an output or state constraint"


def sigma_inf(cs: ConstraintSet, F: np.ndarray, deadline: float = np.inf, exact: bool = False) -> np.ndarray | None:
    """sum_{i>=0} |M Phi^i B_w| w_bar for every row of K (W_x enlarged by W_INFLATION, as the
    construction sees it), by :func:`.tube_sets.sigma_series`: summed until a term is below
    SCORE_TOL of the sum (a score, not a bound), or with ``exact`` as the construction sums it
    (then the array is the construction's own and is handed to it). None if Phi is not Schur or
    the series does not settle within SIGMA_MAX_TERMS terms or before ``deadline`` (perf_counter)."""
    mdl = cs.model
    n = mdl.n
    Phi = mdl.A + mdl.B @ F
    if float(np.max(np.abs(np.linalg.eigvals(Phi)))) >= 1.0:
        return None
    W = Box(cs.W_x.center, cs.W_x.half * (1.0 + W_INFLATION))
    M = cs.K.A[:, :n] + cs.K.A[:, n:] @ F
    if exact:
        return sigma_series(M, Phi, W, mdl.B_w)[0]
    s, settled = sigma_series(M, Phi, W, mdl.B_w, rel_tol=SCORE_TOL, floor=1e-300, max_terms=SIGMA_MAX_TERMS,
                              deadline=deadline)
    return s if settled else None


def scaling_rows(cs: ConstraintSet) -> np.ndarray:
    """The rows of K whose bound scales with Delta U: |Delta u_j| <= du_j (only Delta u entries)."""
    n = cs.model.n
    A = cs.K.A
    tol = 1e-12 * max(1.0, float(np.max(np.abs(A))))
    return np.flatnonzero(np.all(np.abs(A[:, :n]) <= tol, axis=1) & np.any(np.abs(A[:, n:]) > tol, axis=1))


def scaling_room(cs: ConstraintSet, sig: np.ndarray) -> float:
    """The relative room of the scaling rows alone, min_r (g_r - sigma_r) / |g_r| (no equilibrium
    enters: these rows have no x part)."""
    rows = scaling_rows(cs)
    if not rows.size:
        return np.inf
    g = cs.K.b[rows]
    return float(np.min((g - sig[rows]) / np.maximum(np.abs(g), 1e-300)))


def relative_room(cs: ConstraintSet, sig: np.ndarray, count: LPCount) -> tuple[float, Blocking]:
    """rho (module docstring) for the tightening ``sig`` and the blocking row at its optimum."""
    mdl = cs.model
    n = mdl.n
    G, g = cs.K.A[:, :n], cs.K.b
    s = np.maximum(np.abs(g), 1e-3 * float(np.max(np.abs(g))))
    E = null_space(mdl.A - np.eye(n))
    q = E.shape[1]
    if q:
        A_lp = np.hstack([G @ E, s[:, None]])
        st, v, y, _ = count.solve(A_lp, g - sig, np.r_[np.zeros(q), 1.0])
        if st == 3:
            raise Unbounded("the constraints do not bound the equilibria of (17a)")
        x_bar = E @ y[:q] if st == 0 else np.zeros(n)
        rho = v if st == 0 else -np.inf
    else:
        x_bar = np.zeros(n)
        rho = float(np.min((g - sig) / s))
    slack = (g - G @ x_bar - sig) / s
    r = int(np.argmin(slack))
    if not np.isfinite(rho):
        rho = float(slack[r])
    return float(rho), blocking_row(cs, r, sig, x_bar)


def blocking_row(cs: ConstraintSet, r: int, sig: np.ndarray, x_bar: np.ndarray) -> Blocking:
    """Row r of K as the :class:`Blocking` of a tube with tightening ``sig`` at equilibrium ``x_bar``."""
    n = cs.model.n
    a = cs.K.A[r]
    return Blocking(r, describe_row(cs, r), float(sig[r]), float(cs.K.b[r] - a[:n] @ x_bar), a.copy())


def _bryson(cs: ConstraintSet) -> tuple[np.ndarray, np.ndarray] | None:
    """Q_ii = 1 / x_max_i^2 (x_max from K's bounding box on x, by LPs), R_jj = 1 / du_max_j^2."""
    mdl = cs.model
    n, m = mdl.n, mdl.m
    try:
        lo, hi = cs.K.bounding_box()
    except PolytopeError:    # qhull and the LPs could not bound K: no Bryson scale
        return None
    half = (hi - lo) / 2
    if not np.all(np.isfinite(half)) or np.any(half <= 0):
        return None
    return np.diag(1.0 / half[:n] ** 2), np.diag(1.0 / half[n:n + m] ** 2)


def search_gain(cs: ConstraintSet, Q: np.ndarray, R: np.ndarray, deadline: float, count: LPCount,
                search: bool = True) -> GainChoice:
    """The tube's gain (module docstring): the MPC weights' LQR gain if its tube has room, else the
    member of the detuned family with the largest relative room (or, when none has room, the
    best one with its :class:`Blocking`). Stops scoring at ``deadline`` (perf_counter) with the
    best so far."""
    t0 = time.perf_counter()
    _, K0 = lqr(cs.model, Q, R)
    F0 = -K0
    spec = float(np.max(np.abs(np.linalg.eigvals(cs.model.A + cs.model.B @ F0))))
    if spec >= 1.0:
        raise RCIError(f"the LQR gain does not stabilise the incremental model (spectral radius "
                       f"{spec:.6g}); check Q >= 0, R > 0 and stabilisability of (A_m, B_m)")
    sig0 = sigma_inf(cs, F0, exact=True)       # the construction's own sum: make_tube reuses it
    rho0, blk0 = relative_room(cs, sig0, count) if sig0 is not None else (-np.inf, None)
    if rho0 > EMPTY_TOL or not search:
        return GainChoice(F0, "the MPC weights' LQR gain", rho0, 1, None if rho0 > EMPTY_TOL else blk0,
                          time.perf_counter() - t0, False, F0, sig0)
    best = (rho0, F0, "the MPC weights' LQR gain", blk0)
    limit = scaling_room(cs, sig0) if sig0 is not None else -np.inf
    families = [("MPC", Q, R)]
    bry = _bryson(cs)
    if bry is not None:
        families.append(("Bryson", *bry))
    tried = 1
    for name, Qf, Rf in families:
        fam_best, worse = -np.inf, 0
        for k in DETUNE_EXPONENTS:
            if worse >= PATIENCE and fam_best > EMPTY_TOL:
                break
            if name == "MPC" and k == 0:
                continue
            if time.perf_counter() > deadline:
                break
            try:
                _, Kk = lqr(cs.model, Qf, Rf * 10.0 ** k)
            except (np.linalg.LinAlgError, ValueError):
                continue
            sig = sigma_inf(cs, -Kk, deadline)
            tried += 1
            if sig is None:
                continue
            rho, blk = relative_room(cs, sig, count)
            limit = max(limit, scaling_room(cs, sig))
            worse = worse + 1 if rho <= fam_best else 0
            fam_best = max(fam_best, rho)
            if rho > best[0]:
                best = (rho, -Kk, f"LQR gain of the {name} weights with R x 10^{k:g}", blk)
    rho, F, label, blk = best
    if blk is not None:
        blk = replace(blk, limit=limit)
    return GainChoice(F, label, rho, tried, None if rho > EMPTY_TOL else blk, time.perf_counter() - t0, True, F0,
                      sig0 if F is F0 else None)
