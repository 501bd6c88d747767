"""The maximal robust control invariant set C of (17), exact (Section III-B).

The maximal RCI set is the backward fixed point of Section III-B [Blanchini-Miani]:

    C_0 = proj_x K,   C_{i+1} = C_i n Pre(C_i) = proj_x L_i,
    L_i = {(x, Delta u) in K : x in C_i, A x + B Delta u in C_i ~ B_w o W_x}.

Each step eliminates Delta u from the lifted set L_i by Fourier-Motzkin, drops rows that cannot be
facets because L_i lies in C_i x Delta U (C_i's vertices are known), and keeps the facets with
qhull from a strictly interior point z of L_i. That point is carried through the iteration and
re-centred by one Chebyshev LP only when its slack falls below ``RECENTRE`` times the radius it
had; qhull's vertices stay with each C_i, so the convergence test and the certificate need no LP.

Where Fourier-Motzkin would build more than ``ADJACENCY_ROWS`` rows (issue 19: 459 x 459 pairs,
of which a few hundred matter), a step combines only pairs of facets that meet in a ridge, the
only ones whose combination can be a facet of the projection. For the first input eliminated,
L_i's successor rows are the facets of S_i = C_i ~ B_w o W_x pulled back by the surjective map
(x, Delta u) -> A x + B Delta u, so they are adjacent in L_i only if they are in S_i: one qhull
call in R^n gives S_i's vertices (:func:`.steps.successor_pairs`). For later inputs the vertices
of the intermediate projection are known from its reduction. Each pruned step is checked (every
vertex of its result has a witness in the set projected, an exact scalar max-min) and redone with
every pair if the check fails; below the thresholds the plain elimination runs, so small problems
(the vehicle case) give the same rows, bit for bit, as before.

Floating point never reaches the exact fixed point (sets-notes.md, pitfall 1). The iteration runs
with W_x enlarged by ``W_INFLATION`` (relative, :mod:`.result`) and stops when C_i lies within
``CONV_TOL`` of C_{i+1} (support functions along the rows of C_{i+1}); the returned set is then
*certified* against the declared, un-enlarged W: at every vertex of C an admissible Delta u must
keep the successor in C for all w in W (by convexity the vertices suffice). The worst slack over
vertices and rows is reported as ``margin``; a set whose margin is below ``-CERT_TOL`` is never
returned (:class:`NotCertified`), nor is a set of an iteration that did not converge
(:class:`NotConverged`).

Unbounded constraints. Users bound outputs, not every state, so C_0 = proj_x K may be unbounded
while C is bounded through the dynamics. Then every iterate is intersected with an artificial box
|x_j| <= ``ARTIFICIAL_BOX`` * s, s the largest |b_i| of K's unit rows (the largest distance from
the origin to a constraint hyperplane, so the box is scaled to the problem). At the fixed point, a
vertex of C reaching ``ARTIFICIAL_REACH`` of that box means C is unbounded (or larger than the
bound) along that state: :class:`Unbounded` names the directions. Safety never depends on this
box: the certificate checks invariance of the returned set itself.

Work is bounded by :class:`RCIBudget` (facets of any iterate, rows of an elimination before
reduction, wall time, size of a work array): exceeding it raises :class:`BudgetExceeded`. A
single qhull call cannot be interrupted, so the time limit is kept by forecasts: an iteration is
refused when the last one times its growth would not fit (:func:`_check_forecast`), a qhull call
when the rate seen in this computation times its rows would not (``hull.QHULL_EXPONENT``).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ..constraints import ConstraintSet
from ..sets.base import EMPTY_TOL, LimitExceeded, PolytopeError
from ..sets.hull import fm_rows, max_min_scalar
from ..sets.polytope import Box, Polytope, eliminate
from .certificate import certify_rci
from .result import (
    CERT_TOL, CONV_TOL, W_INFLATION, BudgetExceeded, NotCertified, NotConverged, RCIBudget, RCIMethod, RCIResult,
    Unbounded,
)
from .steps import step_set_tagged, successor_pairs

__all__ = ["maximal_rci", "MAX_ITER", "ARTIFICIAL_BOX"]

log = logging.getLogger(__name__)

#: Fourier-Motzkin steps that would build more rows than this combine only the pairs of facets
#: that meet in a ridge (:func:`..sets.polytope.eliminate`); below it, plain Fourier-Motzkin is
#: cheaper. The first step (L_i's last input; adjacency from the vertices of C_i ~ B_w o W_x) and
#: the later ones (m >= 2; adjacency from the vertices of the intermediate projection) have their
#: own thresholds; None: never (the exact method as it was, for comparison)
ADJACENCY_ROWS: tuple[int, int] | None = (20_000, 10_000)
#: Default iteration limit.
MAX_ITER = 500
#: Re-centre the carried interior point (one Chebyshev LP) when its slack in L_i falls below this
#: fraction of its radius when it was computed.
RECENTRE = 0.05
#: Half-width of the artificial box for unbounded C_0, relative to the largest |b_i| of K.
ARTIFICIAL_BOX = 1e3
#: C is reported unbounded when a vertex reaches this fraction of the artificial box.
ARTIFICIAL_REACH = 0.5


def _inflated(box: Box) -> Box:
    return Box(box.center, box.half * (1.0 + W_INFLATION))


def maximal_rci(
    cs: ConstraintSet,
    max_iter: int = MAX_ITER,
    conv_tol: float = CONV_TOL,
    progress: bool = True,
    budget: RCIBudget | None = None,
) -> RCIResult:
    """The maximal RCI set C of (17) for the constraints and error sets in ``cs`` (Section III-B).

    Parameters
    ----------
    cs : the constraint set K of (17) with the model and the declared W_x, W_u.
    max_iter, conv_tol : iteration limit and the convergence tolerance on support functions.
    progress : log one info line per finished set and a debug line per iteration.
    budget : work limits (default ``RCIBudget()``).

    Returns
    -------
    RCIResult with ``method=RCIMethod.EXACT``: a certified set (``certified`` is True), or ``empty=True``
    when no full-dimensional RCI set exists (the contract is not acceptable; a normal outcome).

    Raises
    ------
    NotConverged : no fixed point within ``max_iter`` iterations.
    NotCertified : the converged set's robust invariance margin is below ``-CERT_TOL``.
    Unbounded : C is unbounded (or larger than the artificial bound) along some state direction.
    BudgetExceeded : a limit of ``budget`` would be exceeded (which one and the numbers are in the
        message and in ``limit``, ``value``, ``bound``).
    """
    budget = RCIBudget() if budget is None else budget
    t0 = time.perf_counter()
    try:
        return _fixed_point(cs, max_iter, conv_tol, progress, budget, t0)
    except LimitExceeded as exc:
        raise BudgetExceeded(
            f"maximal RCI set: {exc}. The exact set is too complex for this budget: raise "
            f"RCIBudget.{exc.limit}, or offer a simpler contract (smaller Delta u_max, fewer "
            f"constraints), or use an inner approximation", exc.limit, exc.value, exc.bound) from exc


def _fixed_point(cs: ConstraintSet, max_iter: int, conv_tol: float, progress: bool,
                 budget: RCIBudget, t0: float) -> RCIResult:
    """The iteration of the module docstring; :func:`maximal_rci` documents the outcomes."""
    limits = budget.limits(t0)
    n = cs.model.n
    W_it = _inflated(cs.W_x)  # the certificate below uses the declared W_x
    du_box = _input_box(cs.K, n)
    history: list[int] = []
    lps = 1

    def empty(it: int) -> RCIResult:
        if progress:
            log.info("RCI iteration %d: empty, no RCI set exists for this contract", it)
        return RCIResult(Polytope.empty(n), True, it, True, -np.inf, time.perf_counter() - t0,
                         tuple(history), method=RCIMethod.EXACT, lps=lps)

    K = cs.K
    z, r_ref = K.interior_point()   # the Chebyshev centre of K: the one LP of the usual case
    if r_ref <= EMPTY_TOL:
        return empty(0)
    C = eliminate(K, n, interior_hint=z, limits=limits)
    art = None
    if not C.is_empty() and not C.is_bounded():
        art = _artificial_box(K, n)
        K = Polytope.from_halfspaces(
            np.vstack([K.A, np.hstack([np.vstack([np.eye(n), -np.eye(n)]), np.zeros((2 * n, cs.model.m))])]),
            np.concatenate([K.b, art.half, art.half]))
        z, r_ref = K.interior_point()
        lps += 1
        C = eliminate(K, n, interior_hint=z, limits=limits)
        if progress:
            log.info("RCI: C_0 = proj K is unbounded; iterating inside the artificial box |x_j| <= %.3g",
                     art.half[0])
    history.append(C.n_rows)
    if C.is_empty():
        return empty(0)
    _check_facets(C, 0, budget)
    converged, gap, it = False, np.inf, 0
    durations: list[float] = []
    for it in range(1, max_iter + 1):
        limits.check_time(f"RCI iteration {it} ({C.n_rows} facets)")
        _check_forecast(durations, it, budget, t0)
        t_it = time.perf_counter()
        L, tags = step_set_tagged(cs, C, W_it)  # C_i's rows carry the artificial box where it still matters
        if r_ref <= EMPTY_TOL or L.margin(z)[0] < RECENTRE * r_ref:
            z_new = _recentre_cheaply(L, z, C, n)
            if z_new is not None and r_ref > EMPTY_TOL and L.margin(z_new)[0] >= RECENTRE * r_ref:
                z = z_new
            else:
                z, r_ref = L.chebyshev()
                lps += 1
        if r_ref > EMPTY_TOL:
            # L_i lies in C_i x Delta U: rows that cannot be facets are dropped before qhull
            V = _vertices_or_none(C)
            outer = {} if V is None or du_box is None else dict(
                outer_box=(np.r_[V.min(axis=0), du_box[0]], np.r_[V.max(axis=0), du_box[1]]), outer_vertices=V)
            first = None
            if ADJACENCY_ROWS is not None and fm_rows(L.A, L.dim - 1) > ADJACENCY_ROWS[0]:
                first = successor_pairs(cs, C, W_it, L, tags, z, limits)
            Cn = eliminate(L, n, interior_hint=z, limits=limits, first_pairs=first,
                           adjacency_rows=None if ADJACENCY_ROWS is None else ADJACENCY_ROWS[1], **outer)
        else:  # L_i has no interior (or is empty): decide on the projection, as a set in R^n
            Cn = eliminate(L, n, limits=limits) if r_ref > -np.inf else Polytope.empty(n)
        durations.append(time.perf_counter() - t_it)
        if Cn.is_empty():
            return empty(it)
        _check_facets(Cn, it, budget)
        # C_{i+1} is a subset of C_i; the change is how far C_i sticks out of it.
        gap = float(np.max(C.support(Cn.A) - Cn.b))
        history.append(Cn.n_rows)
        if progress:
            log.debug("RCI iteration %d: %d facets, change %.3g, %.1f ms", it, Cn.n_rows, gap,
                      1e3 * (time.perf_counter() - t0))
        C = Cn
        if gap <= conv_tol:
            converged = True
            break
    if not converged:
        reach = "" if art is None else _artificial_reach(cs, C, art)
        raise NotConverged(
            f"RCI iteration did not converge in {max_iter} iterations (last change {gap:.3g} > "
            f"conv_tol {conv_tol:g}, {C.n_rows} facets); raise max_iter"
            + (f". The iterate still reaches the artificial bound along {reach}: C may be unbounded "
               f"there, add a constraint on it" if reach else ""))
    if art is not None:
        reach = _artificial_reach(cs, C, art)
        if reach:
            raise Unbounded(
                f"C is unbounded, or larger than the artificial bound |x_j| <= {art.half[0]:.3g} it was "
                f"computed in, along {reach}: the constraints bound these directions neither directly "
                f"nor through the dynamics. Add a state bound (Limits.from_bounds(x_min=..., x_max=...)) "
                f"or an output constraint on them")
    try:
        margin = certify_rci(cs, C, limits=limits)
    except LimitExceeded:
        raise
    except PolytopeError as exc:  # qhull could not enumerate C's vertices
        raise NotCertified(f"the converged set ({C.n_rows} facets) could not be certified: {exc}") from exc
    if margin < -CERT_TOL:
        raise NotCertified(
            f"the converged set ({C.n_rows} facets, {it} iterations) is not robustly invariant for the "
            f"declared W_x: certified margin {margin:.3g} < -{CERT_TOL:g}. Try a smaller conv_tol; if "
            f"that does not help, this is a bug, please report it with the contract")
    res = RCIResult(C, False, it, True, margin, time.perf_counter() - t0, tuple(history),
                    method=RCIMethod.EXACT, lps=lps)
    if progress:
        log.info("RCI set: %d facets after %d iterations, certified margin %.3g, %.1f ms",
                 C.n_rows, it, margin, 1e3 * res.seconds)
    return res


def _recentre_cheaply(L: Polytope, z: np.ndarray, C: Polytope, n: int) -> np.ndarray | None:
    """For scalar Delta u, a better interior point of L without an LP: at the candidates x = z_x,
    the mean of C's vertices and their midpoint, the Delta u of largest slack is exact (a 1-D
    max-min); the best (x, Delta u) is returned. None for several inputs."""
    V = _vertices_or_none(C)
    if L.dim != n + 1 or V is None:
        return None
    xs = np.vstack([z[:n], V.mean(axis=0), 0.5 * (z[:n] + V.mean(axis=0))])
    t, d = max_min_scalar(L.b[None, :] - xs @ L.A[:, :n].T, L.A[:, n])
    k = int(np.argmax(t))
    return np.r_[xs[k], d[k]]


def _input_box(K: Polytope, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The box Delta U as K states it: rows +-e_j on the input coordinates (None if K has none)."""
    m = K.dim - n
    lo, hi = np.full(m, -np.inf), np.full(m, np.inf)
    on_inputs = np.all(K.A[:, :n] == 0, axis=1)
    for j in range(m):
        e = np.eye(m)[j]
        up = on_inputs & np.all(np.abs(K.A[:, n:] - e) < 1e-12, axis=1)
        dn = on_inputs & np.all(np.abs(K.A[:, n:] + e) < 1e-12, axis=1)
        if np.any(up):
            hi[j] = K.b[up].min()
        if np.any(dn):
            lo[j] = -K.b[dn].min()
    return (lo, hi) if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) else None


def _vertices_or_none(C: Polytope) -> np.ndarray | None:
    """C's vertices, or None where qhull could not give them (then the pre-filter is skipped)."""
    try:
        return C.vertices()
    except PolytopeError:
        return None


#: iterations shorter than this are not extrapolated, nor used as the base of a growth ratio
#: (timer and scheduler noise). Small on purpose: an iteration of 0.18 s was followed by one of
#: 2.75 s (15 times; a random two-input cascade), so a 0.5 s floor let single iterations overrun.
_FORECAST_MIN_S = 0.01


def _check_forecast(durations: list[float], it: int, budget: RCIBudget, t0: float) -> None:
    """Raise BudgetExceeded before an iteration that is forecast to overrun max_seconds: a single
    qhull call cannot be interrupted, and its cost grows geometrically with the facet count, so
    the next step is forecast as the last one times the last growth ratio (at least 1)."""
    if len(durations) < 2 or durations[-1] < _FORECAST_MIN_S or budget.max_seconds is None:
        return
    growth = max(1.0, durations[-1] / max(durations[-2], _FORECAST_MIN_S))
    forecast = durations[-1] * growth
    left = budget.max_seconds - (time.perf_counter() - t0)
    if forecast > left:
        raise BudgetExceeded(
            f"maximal RCI set: iteration {it} is forecast to take about {forecast:.3g} s (the last "
            f"took {durations[-1]:.3g} s, {growth:.2g} times the one before), more than the "
            f"{max(left, 0.0):.3g} s left of max_seconds = {budget.max_seconds:g} s. Raise "
            f"RCIBudget.max_seconds, offer a simpler contract, or use an inner approximation",
            "max_seconds", time.perf_counter() - t0 + forecast, budget.max_seconds)


def _check_facets(C: Polytope, it: int, budget: RCIBudget) -> None:
    if C.n_rows > budget.max_facets:
        raise BudgetExceeded(
            f"maximal RCI set: iterate C_{it} has {C.n_rows:,} facets, which exceeds max_facets = "
            f"{budget.max_facets:,}. Raise RCIBudget.max_facets, offer a simpler contract, or use an "
            f"inner approximation", "max_facets", C.n_rows, budget.max_facets)


def _artificial_box(K: Polytope, n: int) -> Box:
    """The artificial box |x_j| <= ARTIFICIAL_BOX * s (module docstring) for an unbounded C_0."""
    s = float(np.max(np.abs(K.b)))
    return Box.symmetric(np.full(n, ARTIFICIAL_BOX * max(s, 1e-12)))


def _artificial_reach(cs: ConstraintSet, C: Polytope, art: Box) -> str:
    """The state directions ('+x_m[1] (...)') along which a vertex of C reaches ARTIFICIAL_REACH of
    the artificial box; '' if none."""
    V = _vertices_or_none(C)
    if V is None:
        return ""  # the certificate, which needs the vertices too, then reports the failure
    rel = (V - art.center) / art.half
    out = []
    for j in range(C.dim):
        if rel[:, j].max() >= ARTIFICIAL_REACH:
            out.append("+" + cs.model.coordinate_name(j))
        if rel[:, j].min() <= -ARTIFICIAL_REACH:
            out.append("-" + cs.model.coordinate_name(j))
    return ", ".join(out)
