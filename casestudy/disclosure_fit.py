"""The fit attack on the actuator's replies: how precisely omega_n and zeta can still be recovered.

The actuator keeps (A_a, B_a, C_a, D_a) private, but announces the structure of its model (second
order, unit dc gain, C_a = [1, 0]). A receiver of error-set replies (T_s, Delta u_max, W_x, W_u)
who knows the plant channel (A_p, B_p) (its own) can then fit the two free parameters:

* :func:`fit_second_order`: least squares on the relative mismatch between the replies and
  :func:`actuator_node.core.error_sets.error_gains` of a candidate (omega_n, zeta), multi-started from a
  coarse grid (omega_n 0.5 .. 50 rad/s, zeta 0.1 .. 2, both logarithmic), so that no initial guess
  is needed. With exact replies one reply of the demo contract gives both to about 1e-15.
* :func:`consistent_set`: the set-valued answer under outward rounding. A candidate is consistent
  when rounding its exact W with the same :meth:`Disclosure.bounds` reproduces every reply
  exactly; for ``round_up`` to d digits that is lo_i < W_i <= hi_i entrywise (hi_i the reply, lo_i
  the next d-digit number below it). The range of (omega_n, zeta) over that set is found by
  sequential linear programming in (log omega_n, log zeta): find a consistent point (the fit, or a
  local search on the slab violations from the fit, its other local solutions and rings of points
  around them: the fit to the middle of the intervals need not be consistent), linearize there,
  solve the LP for the extreme of one coordinate, and keep the farthest point of the step that is
  still consistent (checked exactly, by bisection when the linearization overshoots). Every
  reported end point is a verified consistent candidate, so the widths are lower bounds on the
  true extent (of the part connected to the start point: with 1 digit and 5 or 10 replies the set
  has several parts, and the truth may lie in another one). Its relative width in each parameter
  is "how precisely one can still fit".
* :func:`replies_for`: what the actuator sends for a list of (T_s, Delta u) requests under a
  :class:`~actuator_node.core.disclosure.Disclosure` (off-menu requests are refused).

``benchmarks/bench_disclosure.py`` prints the figures per disclosure setting; ``tests/test_disclosure.py``
checks them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares, linprog

from actuator_node.core.disclosure import Disclosure, round_down
from actuator_node.core.error_sets import error_gains
from actuator_node.core.errors import ModelError, RequestError
from actuator_node.core.model import ActuatorModel

__all__ = ["FitResult", "ConsistentSet", "second_order", "replies_for", "predict", "fit_second_order",
           "consistent_set", "is_consistent", "slabs"]

#: A reply as the receiver sees it: (ts, du_max, W_x, W_u), lists of floats.
Reply = tuple[float, list[float], list[float], list[float]]

#: The multi-start grid (the announced structure says nothing about the values).
OMEGA_GRID = np.geomspace(0.5, 50.0, 25)
ZETA_GRID = np.geomspace(0.1, 2.0, 12)
#: Search bounds (log omega_n, log zeta) of the least squares: far outside the grid.
LOG_LO = np.log([0.05, 0.01])
LOG_HI = np.log([500.0, 20.0])
#: Residual of a candidate whose error sets do not exist (too slow for T_s, overflow).
BAD = 1e3
#: Radii (log units) of the rings of start points around a local solution that does not reproduce
#: the replies (the fit's hops) or from which no consistent point is found (consistent_set), and
#: the number of points per ring.
HOP_RADII = (0.005, 0.015, 0.045)
RING_RADII = (0.005, 0.015, 0.045, 0.135)
RING_POINTS = 8
#: An exact reply counts as reproduced by a fit within this relative mismatch.
EXACT_TOL = 1e-12


def second_order(omega_n: float, zeta: float) -> ActuatorModel:
    """The announced structure: A_a = [[0, 1], [-w^2, -2 zeta w]], B_a = [[0], [w^2]], C_a = [1, 0],
    D_a = 0 (unit dc gain). U_a does not enter W, so it is [-1, 1]."""
    w2 = omega_n * omega_n
    return ActuatorModel.from_matrices([[0.0, 1.0], [-w2, -2.0 * zeta * omega_n]], [[0.0], [w2]],
                                       [[1.0, 0.0]], [[0.0]], [-1.0], [1.0])


def predict(act: ActuatorModel, A_p, B_p, requests) -> list[np.ndarray]:
    """The exact (unrounded) [W_x, W_u] of ``act`` for each (ts, du) request, one array each;
    the gains are computed once per distinct ts."""
    cache: dict[float, object] = {}
    out = []
    for ts, du in requests:
        ts = float(ts)
        g = cache.get(ts)
        if g is None:
            g = cache[ts] = error_gains(act, A_p, B_p, ts)
        du = np.asarray(du, dtype=float)
        out.append(np.concatenate([g.Hx @ du, g.Hu @ du]))
    return out


def replies_for(act: ActuatorModel, A_p, B_p, requests, disclosure: Disclosure = Disclosure()) -> list[Reply]:
    """What the actuator sends for each (ts, du) request: W = disclosure.bounds(list(H du)).

    Raises RequestError for a request off the menu (the service refuses it with BAD_VALUE)."""
    A_p, B_p = np.asarray(A_p, float), np.asarray(B_p, float)
    n_p = A_p.shape[0]
    out = []
    for ts, du in requests:
        du = [float(v) for v in du]
        if not disclosure.match(float(ts), du):
            raise RequestError(f"(ts, du_max) = ({ts!r}, {du!r}): not on the menu")
        (W,) = predict(act, A_p, B_p, [(ts, du)])
        out.append((float(ts), du, disclosure.bounds([float(v) for v in W[:n_p]]),
                    disclosure.bounds([float(v) for v in W[n_p:]])))
    return out


def _requests(replies) -> list[tuple[float, list[float]]]:
    return [(float(r[0]), list(r[1])) for r in replies]


def _values(replies) -> np.ndarray:
    return np.concatenate([np.concatenate([np.asarray(r[2], float), np.asarray(r[3], float)]) for r in replies])


class _Model:
    """W(log omega_n, log zeta) for the replies' requests, counting evaluations."""

    def __init__(self, replies, A_p, B_p):
        self.requests = _requests(replies)
        self.A_p, self.B_p = np.asarray(A_p, float), np.asarray(B_p, float)
        self.n_p = self.A_p.shape[0]
        self.evals = 0

    def W(self, p) -> np.ndarray | None:
        self.evals += 1
        try:
            act = second_order(math.exp(p[0]), math.exp(p[1]))
            return np.concatenate(predict(act, self.A_p, self.B_p, self.requests))
        except (RequestError, ModelError, np.linalg.LinAlgError, OverflowError):
            return None

    def rounded(self, W: np.ndarray, disclosure: Disclosure) -> list[float]:
        return disclosure.bounds([float(v) for v in W])


@dataclass(frozen=True)
class FitResult:
    """The least-squares fit: the parameters, the max relative mismatch to the targets (the replies,
    or the middle of their rounding intervals), whether the fit reproduces the replies exactly under
    the disclosure's rounding, the number of candidate evaluations, and the distinct local solutions
    (omega_n, zeta, cost) of the multi-start with a cost within 10x of the best (more than one:
    the replies do not pin the parameters down to one branch), and all distinct local solutions on
    all replies, best first (``candidates``, the start points of :func:`consistent_set`)."""

    omega_n: float
    zeta: float
    residual: float
    consistent: bool
    evals: int
    solutions: tuple[tuple[float, float, float], ...] = field(default=())
    candidates: tuple[tuple[float, float, float], ...] = field(default=())


def slabs(replies, disclosure: Disclosure) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) with: a candidate's exact W is rounded to the replies iff lo < W <= hi (entrywise).
    Exact replies: lo = hi = the reply."""
    hi = _values(replies)
    d = disclosure.round_digits
    if d is None:
        return hi.copy(), hi
    lo = np.array([round_down(float(np.nextafter(v, -np.inf)), d) if v > 0 else -np.inf for v in hi])
    return lo, hi


def _subset(replies, k: int = 3) -> list:
    """Up to k replies at distinct T_s spread over their range (smallest, middle, largest): the
    multi-start runs on these, the polish on all replies."""
    by_ts: dict[float, object] = {}
    for r in replies:
        by_ts.setdefault(float(r[0]), r)
    ts = sorted(by_ts)
    if len(ts) <= k:
        return [by_ts[t] for t in ts]
    idx = sorted({round(i * (len(ts) - 1) / (k - 1)) for i in range(k)})
    return [by_ts[ts[i]] for i in idx]


def _lsq(res, p0, max_nfev: int = 200):
    r = least_squares(res, p0, bounds=(LOG_LO, LOG_HI), method="trf", x_scale=1.0,
                      xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=max_nfev)
    return r.x, float(np.sum(r.fun ** 2))


def fit_second_order(replies, A_p, B_p, disclosure: Disclosure = Disclosure(), starts: int = 12,
                     polish: int = 3, full_starts: int = 2, rescore: int = 24, hops: int = 5,
                     hop_tries: int = 2, hop_nfev: int = 6) -> FitResult:
    """Fit (omega_n, zeta) of the announced structure to ``replies`` (see the module docstring).

    The targets are the replies themselves when exact, else the middle of each rounding interval
    (lo, hi] (:func:`slabs`: the receiver reads the number of digits off the replies).

    The mismatch has many local minima (W is a sum of |H_t|, which has a kink wherever one H_t
    crosses zero, and the sampled responses alias), and the true basin is narrow: from the vehicle
    reply only 2 of the 12 best points of a 25 x 12 grid reach it. So: the grid OMEGA_GRID x
    ZETA_GRID is scored on a subset of up to 3 replies (distinct T_s), least squares (``trf``, log
    parameters) runs from its ``starts`` best points on that subset, and the distinct solutions
    within 100x of the best subset cost (at most ``polish`` of them, best first) are polished on all
    replies. A subset's minimum need not lie in the basin of the minimum on all replies (20
    replies at T_s = 0.02 .. 1 s, 3 digits: the 3-reply fit is 0.8 % off and its polish stops in a
    local minimum 0.4 % off), so least squares on all replies also runs from the ``full_starts``
    best of the subset's ``rescore`` best grid points, scored again on all replies. While the best
    local solution does not reproduce the replies (below), it hops (at most ``hops`` times): least
    squares from the ``hop_tries`` best of RING_POINTS points on each ring of HOP_RADII around it,
    moving to the first solution of lower cost (5 to 15 replies, 4 digits: from 0.7 % off to the
    true basin; a consistent point, like the truth, has a cost of at most the sum of the squared
    relative half-widths, so a fit that does not reproduce the replies may be in a wrong basin).
    The best of all local solutions is returned. ``consistent``: the fit reproduces the replies
    (rounded replies: exactly, after the same rounding; exact replies: to 1e-12 relative, since a
    fit cannot be expected to hit the last bit). ``candidates``: every distinct local solution on all
    replies, best first (:func:`consistent_set` starts from them when the fit is not consistent)."""
    A_p, B_p = np.asarray(A_p, float), np.asarray(B_p, float)
    lo, hi = slabs(replies, disclosure)
    target = hi if disclosure.round_digits is None else 0.5 * (lo + hi)
    sub = _subset(replies)
    sub_lo, sub_hi = slabs(sub, disclosure)
    sub_target = sub_hi if disclosure.round_digits is None else 0.5 * (sub_lo + sub_hi)
    full, part = _Model(replies, A_p, B_p), _Model(sub, A_p, B_p)

    def residual(model, tgt):
        def res(p):
            W = model.W(p)
            return np.full(tgt.size, BAD) if W is None else W / tgt - 1.0
        return res

    res_sub, res_full = residual(part, sub_target), residual(full, target)
    grid = [(float(np.sum(res_sub(p) ** 2)), tuple(p))
            for p in (np.log([w, z]) for w in OMEGA_GRID for z in ZETA_GRID)]
    grid.sort()
    local = sorted((_lsq(res_sub, np.array(p0)) for _, p0 in grid[:starts]), key=lambda t: t[1])
    best_sub = local[0][1]
    seeds: list[np.ndarray] = []
    for p, c in local:
        if c <= 100 * best_sub + 1e-20 and all(np.max(np.abs(p - q)) > 1e-6 for q in seeds):
            seeds.append(p)
    seeds = seeds[:polish]
    if len(sub) == len(replies):
        polished = [(p, float(np.sum(res_full(p) ** 2))) for p in seeds]
    else:
        rescored = sorted((float(np.sum(res_full(np.array(p0)) ** 2)), p0) for _, p0 in grid[:rescore])
        polished = [_lsq(res_full, p, 60) for p in seeds + [np.array(p0) for _, p0 in rescored[:full_starts]]]
    polished.sort(key=lambda t: t[1])
    best, cost = polished[0]
    want = [float(v) for v in hi]

    def verdict(p) -> tuple[float, bool]:
        W = full.W(p)
        if W is None:
            return math.inf, False
        r = float(np.max(np.abs(W / target - 1.0)))
        return r, (r <= EXACT_TOL if disclosure.round_digits is None else full.rounded(W, disclosure) == want)

    residual, consistent = verdict(best)
    for _ in range(hops):
        if consistent:
            break
        found = None
        for radius in HOP_RADII:
            ring = [np.clip(best + radius * np.array([math.cos(a), math.sin(a)]), LOG_LO, LOG_HI)
                    for a in np.arange(RING_POINTS) * (2 * math.pi / RING_POINTS)]
            scored = sorted((float(np.sum(res_full(q) ** 2)), i) for i, q in enumerate(ring))
            for _, i in scored[:hop_tries]:
                # a few steps tell whether it leaves the current basin; only then the full polish
                x, c = _lsq(res_full, ring[i], hop_nfev)
                if c < cost * (1 - 1e-6):
                    polished.append(_lsq(res_full, x, 60))
                    found = polished[-1]
                    break
            if found is not None:
                break
        if found is None:
            break
        best, cost = found
        residual, consistent = verdict(best)
    polished.sort(key=lambda t: t[1])
    distinct: list[tuple[float, float, float]] = []
    for p, c in polished:
        if all(abs(math.log(w) - p[0]) + abs(math.log(z) - p[1]) > 1e-6 for w, z, _ in distinct):
            distinct.append((math.exp(p[0]), math.exp(p[1]), c))
    return FitResult(omega_n=math.exp(best[0]), zeta=math.exp(best[1]), residual=residual,
                     consistent=consistent, evals=full.evals + part.evals,
                     solutions=tuple(d for d in distinct if d[2] <= 10 * cost + 1e-24),
                     candidates=tuple(distinct))


def is_consistent(omega_n: float, zeta: float, replies, A_p, B_p, disclosure: Disclosure) -> bool:
    """Whether the candidate's exact W, rounded by ``disclosure.bounds``, equals every reply."""
    model = _Model(replies, A_p, B_p)
    W = model.W(np.log([omega_n, zeta]))
    return W is not None and model.rounded(W, disclosure) == [float(v) for v in _values(replies)]


@dataclass(frozen=True)
class ConsistentSet:
    """The range of consistent (omega_n, zeta), each end a verified consistent candidate.

    ``center``: the consistent start point; ``ends``: the (omega_n, zeta) candidates attaining the
    min and max of omega_n, then of zeta (each consistent).

    ``rel_width_*`` = ln(hi / lo): the full relative width of what a receiver can still conclude
    ((hi - lo) / middle for a narrow range; it does not saturate for a wide one). ``evals``: candidate evaluations (each one error_gains call per distinct T_s)."""

    omega_n: tuple[float, float]
    zeta: tuple[float, float]
    center: tuple[float, float]
    ends: tuple[tuple[float, float], ...]
    evals: int

    @property
    def rel_width_omega(self) -> float:
        return math.log(self.omega_n[1] / self.omega_n[0])

    @property
    def rel_width_zeta(self) -> float:
        return math.log(self.zeta[1] / self.zeta[0])

    def contains(self, omega_n: float, zeta: float) -> bool:
        return self.omega_n[0] <= omega_n <= self.omega_n[1] and self.zeta[0] <= zeta <= self.zeta[1]


class _Slabs:
    """The slabs of some rounded replies in relative form, g = W / hi: consistent iff l < g <= 1
    (checked exactly by :meth:`ok`, through the disclosure's own rounding)."""

    def __init__(self, replies, A_p, B_p, disclosure: Disclosure):
        self.model = _Model(replies, A_p, B_p)
        self.disclosure = disclosure
        lo, hi = slabs(replies, disclosure)
        self.hi, self.want = hi, [float(v) for v in hi]
        self.l = lo / hi
        self.width = 1.0 - self.l

    def g(self, p) -> np.ndarray | None:
        W = self.model.W(p)
        return None if W is None else W / self.hi

    def ok(self, p, gp=None) -> bool:
        W = self.model.W(p) if gp is None else gp * self.hi
        return W is not None and self.model.rounded(W, self.disclosure) == self.want

    def jac(self, p, gp) -> np.ndarray:
        h = 1e-7
        cols = []
        for k in range(2):
            q = np.array(p, float)
            q[k] += h
            gq = self.g(q)
            if gq is None:
                q[k] -= 2 * h
                gq = self.g(q)
                cols.append((gp - gq) / h)
            else:
                cols.append((gq - gp) / h)
        return np.column_stack(cols)

    def violation(self, gp) -> float:
        """The largest slab violation in widths (<= 0 inside every slab)."""
        return math.inf if gp is None else float(np.max(np.maximum(gp - 1.0, self.l - gp) / self.width))

    def phase1(self, p, iterations: int = 30) -> np.ndarray | None:
        """A consistent point from ``p`` by SLP on the largest violation of the linearized slabs
        (each step halved until the true largest violation decreases); None when it stalls."""
        p = np.asarray(p, float)
        l, width = self.l, self.width
        margin = 1e-3 * width
        ones = np.ones((len(l), 1))
        gp = self.g(p)
        v = self.violation(gp)
        for _ in range(iterations):
            if gp is None:
                return None
            if self.ok(p, gp):
                return p
            Jw = self.jac(p, gp) / width[:, None]
            # variables (dp1, dp2, t): min t, l + margin - t <= gp + J dp <= 1 - margin + t, |dp| <= 0.1
            A_ub = np.vstack([np.hstack([Jw, -ones]), np.hstack([-Jw, -ones])])
            b_ub = np.concatenate([(1 - margin - gp) / width, (gp - l - margin) / width])
            r = linprog([0.0, 0.0, 1.0], A_ub=A_ub, b_ub=b_ub, bounds=[(-0.1, 0.1), (-0.1, 0.1), (0, None)],
                        method="highs")
            if not r.success:
                return None
            step = r.x[:2]
            for _ in range(6):
                q = np.clip(p + step, LOG_LO, LOG_HI)
                gq = self.g(q)
                vq = self.violation(gq)
                if vq < v or (gq is not None and self.ok(q, gq)):
                    break
                step = 0.5 * step
            else:
                return None          # no step decreases the violation: a local minimum of it
            p, gp, v = q, gq, vq
        return p if gp is not None and self.ok(p, gp) else None

    def hinge(self, p, max_nfev: int = 60) -> np.ndarray | None:
        """A consistent point from ``p`` by least squares on the violations of the slabs (shrunk
        by 1e-3 of their widths), in widths; None if the minimum found is not consistent."""
        margin = 1e-3 * self.width

        def res(q):
            gq = self.g(q)
            if gq is None:
                return np.full(len(self.l), BAD)
            return (np.maximum(0.0, gq - (1.0 - margin)) + np.maximum(0.0, self.l + margin - gq)) / self.width

        r = least_squares(res, np.clip(np.asarray(p, float), LOG_LO, LOG_HI), bounds=(LOG_LO, LOG_HI),
                          method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_nfev)
        return r.x if self.ok(r.x) else None

    def local(self, p) -> np.ndarray | None:
        q = self.phase1(p)
        return q if q is not None else self.hinge(p)


def _consistent_point(F: _Slabs, starts, tries: int = 3) -> np.ndarray | None:
    """A consistent (log omega_n, log zeta) for the slabs ``F``, from the starts (omega_n, zeta),
    best first; None if none is found.

    From each start: phase 1 (:meth:`_Slabs.phase1`), then least squares on the slab violations
    (:meth:`_Slabs.hinge`); the two merits stall at different places. Both are local, and the
    largest violation has walls (a kink of one W_i) between a fit and the consistent set (1 digit,
    40 replies at T_s = 0.02 .. 1 s: the fit is 0.7 % off, behind one), so when every start fails,
    the same search runs from the ``tries`` points of least violation on rings of RING_RADII
    around each start in turn."""
    starts = [np.log([w, z]) for w, z in starts]
    for c in starts:
        p = F.local(c)
        if p is not None:
            return p
    for c in starts:
        for radius in RING_RADII:
            ring = [np.clip(c + radius * np.array([math.cos(a), math.sin(a)]), LOG_LO, LOG_HI)
                    for a in np.arange(RING_POINTS) * (2 * math.pi / RING_POINTS)]
            scored = sorted(((F.violation(F.g(q)), i) for i, q in enumerate(ring)))
            for v, i in scored[:tries]:
                if math.isfinite(v):
                    p = F.local(ring[i])
                    if p is not None:
                        return p
    return None


def consistent_set(replies, A_p, B_p, disclosure: Disclosure, fit: FitResult | None = None,
                   iterations: int = 12, bisections: int = 14) -> ConsistentSet:
    """The range of (omega_n, zeta) consistent with rounded replies (module docstring).

    A consistent start point is needed: the fit (:func:`fit_second_order`) if it is consistent,
    else one found by a local search (phase-1 SLP on the largest violation of the linearized
    slabs, then least squares on the violations) from the fit and its other local solutions within
    100x of its cost, then from rings of points around them (:func:`_consistent_point`; the truth
    is never used). Raises ValueError for exact replies (the consistent set is then a point, as
    precise as the fit) and RuntimeError if no consistent point is found."""
    if disclosure.round_digits is None:
        raise ValueError("exact replies: the consistent set is a point (use fit_second_order)")
    F = _Slabs(replies, A_p, B_p, disclosure)
    model, g, ok, jac, l, width = F.model, F.g, F.ok, F.jac, F.l, F.width

    if fit is None:
        fit = fit_second_order(replies, A_p, B_p, disclosure)
    starts = [(fit.omega_n, fit.zeta)]
    best = min((c[2] for c in fit.candidates), default=math.inf)
    for c in fit.candidates:
        if c[2] <= 100 * best + 1e-24 and len(starts) < 4 and all(
                abs(math.log(c[0] / w)) + abs(math.log(c[1] / z)) > 1e-9 for w, z in starts):
            starts.append(c[:2])
    p = _consistent_point(F, starts)
    if p is None:
        raise RuntimeError("no consistent candidate found near the fit and its other local solutions")
    gp = g(p)
    center = p.copy()
    edge = 1e-4 * width   # the LP aims just inside the linearized slabs (then at them)
    ends = {}
    for k in range(2):
        for sign in (-1.0, 1.0):
            q, gq = center.copy(), gp.copy()
            radius, stall = 0.5, 0
            for _ in range(iterations):
                J = jac(q, gq)
                c = np.zeros(2)
                c[k] = -sign
                box = [(max(-radius, LOG_LO[j] - q[j]), min(radius, LOG_HI[j] - q[j])) for j in range(2)]
                A_ub = np.vstack([J, -J]) / np.concatenate([width, width])[:, None]
                for e in (edge, 0.0 * edge):
                    # l + e <= gq + J dp <= 1 - e, |dp| <= radius
                    b_ub = np.concatenate([(1 - e - gq), -(l + e - gq)]) / np.concatenate([width, width])
                    r = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=box, method="highs")
                    if r.success:
                        break
                if not r.success:
                    break
                step = r.x
                if abs(step[k]) <= 1e-12 * max(1.0, abs(q[k])):
                    break
                cand = q + step
                gc = g(cand)
                if gc is not None and ok(cand, gc):
                    t_good = 1.0
                    radius = min(0.5, 2 * radius)
                else:
                    # bisection on the segment q -> cand for the farthest consistent point
                    a, b = 0.0, 1.0
                    for _ in range(bisections):
                        mid = 0.5 * (a + b)
                        if ok(q + mid * step):
                            a = mid
                        else:
                            b = mid
                    t_good = a
                    radius = max(1e-12, 2 * t_good * float(np.max(np.abs(step))), 0.1 * radius)
                    if t_good == 0.0:
                        stall += 1
                        if stall >= 3:
                            break
                        continue
                    cand = q + t_good * step
                    gc = g(cand)
                gain = abs(cand[k] - q[k])
                q, gq = cand, gc
                stall = stall + 1 if gain <= 1e-4 * abs(q[k] - center[k]) else 0
                if stall >= 2:
                    break
            ends[(k, sign)] = q.copy()
    om = (math.exp(ends[(0, -1.0)][0]), math.exp(ends[(0, 1.0)][0]))
    ze = (math.exp(ends[(1, -1.0)][1]), math.exp(ends[(1, 1.0)][1]))
    pts = tuple((math.exp(v[0]), math.exp(v[1])) for v in ends.values())
    return ConsistentSet(omega_n=om, zeta=ze, center=(math.exp(center[0]), math.exp(center[1])), ends=pts,
                         evals=model.evals)
