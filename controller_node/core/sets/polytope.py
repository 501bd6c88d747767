"""H-polytopes {x : A x <= b} with the set operations the paper writes.

=====================  =======================================  ==========================
paper                  here                                     how
=====================  =======================================  ==========================
X n Y                  ``P & Q``                                stack rows, reduce
A o X (image)          ``M @ P``                                inverse map / projection
{x : M x in X}         ``P.preimage(M)``                        rows A M
X ~ W (Pontryagin)     ``P - Box``                              b - A c - |A| h
X (+) W (Minkowski)    ``P + Box``                              lift, project (FM)
projection             ``P.project(keep)``                      Fourier-Motzkin + reduce
X subset Y             ``P <= Q``                               support function at rows
=====================  =======================================  ==========================

The tolerance policy, the errors and the work limits are in :mod:`.base`; the numerical kernels
(qhull's reduction and its fallbacks, Fourier-Motzkin, the LPs) in :mod:`.hull`, on arrays. A
reduced polytope keeps what qhull computed (its vertices and a strictly interior point), so that
its support function, ``is_empty`` and ``vertices`` need no further LP or qhull call.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import hull
from .base import ABS_TOL, EMPTY_TOL, HINT_MIN_SLACK, NO_LIMITS, ZERO_TOL, PolytopeError, WorkLimits

__all__ = ["Polytope", "Box", "eliminate", "VERTEX_MATCH_TOL"]

log = logging.getLogger(__name__)

#: a vertex of a projection this close (relative to the size of the set) to a projected vertex is
#: that vertex's image (the check of a pruned elimination step, :func:`_is_projection`)
VERTEX_MATCH_TOL = 1e-10


@dataclass(frozen=True, eq=False)
class Box:
    """An axis-aligned box {x : |x - center| <= half}, e.g. the error sets W_x, W_u."""

    center: np.ndarray
    half: np.ndarray

    @classmethod
    def symmetric(cls, half) -> "Box":
        h = np.asarray(half, dtype=float).ravel()
        if np.any(h < 0) or not np.all(np.isfinite(h)):
            raise PolytopeError(f"box half-widths must be finite and >= 0, got {h.tolist()}")
        return cls(np.zeros_like(h), h)

    @classmethod
    def from_bounds(cls, lo, hi) -> "Box":
        lo, hi = np.asarray(lo, float).ravel(), np.asarray(hi, float).ravel()
        if lo.shape != hi.shape or np.any(lo > hi):
            raise PolytopeError("box bounds need lo <= hi with equal lengths")
        return cls((lo + hi) / 2, (hi - lo) / 2)

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    def support(self, A: np.ndarray) -> np.ndarray:
        """h_W(a_i) = a_i' c + |a_i|' h for every row a_i of A."""
        return A @ self.center + np.abs(A) @ self.half

    def linear_image_support(self, A: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Support of M o W along rows of A: h(a_i) = a_i' M c + |a_i' M| h."""
        AM = A @ M
        return AM @ self.center + np.abs(AM) @ self.half

    def as_polytope(self) -> "Polytope":
        n = self.dim
        return Polytope.from_halfspaces(
            np.vstack([np.eye(n), -np.eye(n)]),
            np.concatenate([self.center + self.half, -(self.center - self.half)]),
        )


@dataclass(frozen=True, eq=False)
class Polytope:
    """{x : A x <= b} with unit-norm rows. Build with :meth:`from_halfspaces` or :meth:`from_box`."""

    A: np.ndarray
    b: np.ndarray

    #: let ``M @ P`` reach :meth:`__rmatmul__` instead of numpy's matmul.
    __array_ufunc__ = None

    # construction -----------------------------------------------------------------------------
    @classmethod
    def from_halfspaces(cls, A, b) -> "Polytope":
        """Normalise rows, drop constant and duplicate rows (see the tolerance policy)."""
        return cls._normalised(A, b)[0]

    @classmethod
    def from_halfspaces_tracked(cls, A, b) -> tuple["Polytope", np.ndarray]:
        """:meth:`from_halfspaces` and, for every given row, the index of the row it became (rows
        merged as duplicates share one; -1 for a dropped constant row, and for every row when the
        set is empty)."""
        return cls._normalised(A, b)

    @classmethod
    def _normalised(cls, A, b) -> tuple["Polytope", np.ndarray]:
        A = np.atleast_2d(np.asarray(A, dtype=float))
        b = np.asarray(b, dtype=float).ravel()
        if A.ndim != 2 or A.shape[0] != b.shape[0]:
            raise PolytopeError(f"A has {A.shape[0]} rows but b has {b.shape[0]} entries")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            raise PolytopeError("A and b must be finite")
        norms = np.linalg.norm(A, axis=1)
        const = norms < ZERO_TOL
        src = np.full(A.shape[0], -1)
        if np.any(b[const] < -ABS_TOL):
            return cls.empty(A.shape[1]), src
        A, b, norms = A[~const], b[~const], norms[~const]
        A = A / norms[:, None]
        b = b / norms
        A, b, src[~const] = hull.dedupe(A, b, where=True)
        A.setflags(write=False)
        b.setflags(write=False)
        return cls(A, b), src

    @classmethod
    def from_box(cls, lo, hi) -> "Polytope":
        return Box.from_bounds(lo, hi).as_polytope()

    @classmethod
    def empty(cls, n: int) -> "Polytope":
        """A canonical empty set in R^n (x_1 <= -1 and -x_1 <= -1)."""
        A = np.zeros((2, n))
        A[0, 0], A[1, 0] = 1.0, -1.0
        return cls(A, np.array([-1.0, -1.0]))

    @property
    def dim(self) -> int:
        return self.A.shape[1]

    @property
    def n_rows(self) -> int:
        return self.A.shape[0]

    @classmethod
    def _reduced(cls, red: hull.Reduced) -> "Polytope":
        """A reduced polytope that keeps what qhull computed: its vertices, boundedness and a strictly
        interior point (rows must already be unit-norm facets; the arrays are frozen here)."""
        A, b = red.A, red.b
        A.setflags(write=False)
        b.setflags(write=False)
        P = cls(A, b)
        slack = float(np.min(b - A @ red.point)) if A.shape[0] else np.inf
        # cached_property reads the instance dict first: these act as precomputed caches
        P.__dict__["_inner"] = (np.asarray(red.point, float), slack)
        P.__dict__["_hs"] = (P, red.V, red.bounded)
        return P

    @classmethod
    def _from_qhull(cls, red: hull.Reduced | None):
        """(reduced polytope, vertices, bounded) from a reduction, or None where qhull could not run."""
        if red is None:
            return None
        P = cls._reduced(red)
        return P, red.V, red.bounded

    # basic queries ----------------------------------------------------------------------------
    @cached_property
    def _cheb(self) -> tuple[np.ndarray, float]:
        return hull.chebyshev(self.A, self.b)

    @cached_property
    def _inner(self) -> tuple[np.ndarray, float]:
        """A strictly interior point and its slack: kept from a reduction, else the Chebyshev centre."""
        return self._cheb

    def chebyshev(self) -> tuple[np.ndarray, float]:
        """Centre and radius of the largest ball inside P (radius -inf if infeasible)."""
        c, r = self._cheb
        return c.copy(), r

    def interior_point(self) -> tuple[np.ndarray, float]:
        """A point of P and the radius of a ball around it inside P (the Chebyshev centre unless a
        reduction already gave a strictly interior point; then no LP is solved)."""
        c, r = self._inner
        return c.copy(), r

    def is_empty(self) -> bool:
        """True when P has no interior (Chebyshev radius <= EMPTY_TOL)."""
        if self._inner[1] > EMPTY_TOL:  # a known ball of that radius: no LP needed
            return False
        return self._cheb[1] <= EMPTY_TOL

    def contains(self, x, tol: float = ABS_TOL) -> bool:
        x = np.asarray(x, float).reshape(self.dim)
        return bool(np.all(self.A @ x <= self.b + tol))

    def margin(self, X) -> np.ndarray:
        """Smallest slack b - A x for each point (row) of X: > 0 inside, < 0 outside."""
        X = np.atleast_2d(np.asarray(X, float))
        return np.min(self.b[None, :] - X @ self.A.T, axis=1)

    def _qhull(self, limits: WorkLimits = NO_LIMITS):
        """(reduced polytope, vertices, bounded) from qhull, computed once (or kept from the
        reduction that made P); None if qhull cannot run."""
        if "_hs" not in self.__dict__:
            c, r = self._inner if self._inner[1] > EMPTY_TOL else self._cheb
            self.__dict__["_hs"] = self._from_qhull(hull.qhull_reduce(self.A, self.b, (c, r), limits))
        return self.__dict__["_hs"]

    def is_bounded(self) -> bool:
        if self.is_empty():
            return True
        hs = self._qhull()
        if hs is not None:
            return hs[2]
        return all(np.isfinite(hull.lp_max(self.A, self.b, d)) for d in np.vstack([np.eye(self.dim), -np.eye(self.dim)]))

    def vertices(self) -> np.ndarray:
        """Vertices (for plotting and support functions); needs a bounded, non-empty P."""
        if self.is_empty():
            return np.zeros((0, self.dim))
        hs = self._qhull()
        if hs is None:
            if not self.is_bounded():  # e.g. at most n rows in R^n: qhull is not even tried
                raise PolytopeError("vertices of an unbounded polyhedron are not defined; add bounds")
            raise PolytopeError("vertices need a full-dimensional polytope in >= 1 dimension")
        if not hs[2]:
            raise PolytopeError("vertices of an unbounded polyhedron are not defined; add bounds")
        return hs[1]

    def support(self, d) -> np.ndarray:
        """h_P(d) = max_{x in P} d'x for each row of d (via vertices if bounded, else LP)."""
        D = np.atleast_2d(np.asarray(d, float))
        if self.is_empty():
            return np.full(D.shape[0], -np.inf)
        hs = self._qhull()
        if hs is not None and hs[2]:
            return np.max(D @ hs[1].T, axis=1)
        return np.array([hull.lp_max(self.A, self.b, di) for di in D])  # unbounded, or qhull failed

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        I = np.eye(self.dim)
        return -self.support(-I), self.support(I)

    # the interface the lifted set shares (ConvexSet) ------------------------------------------
    #: an explicit polytope carries no lifted variables
    is_lifted = False

    def lifted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_x, A_z, b) with no z columns: P as a lifted set."""
        return self.A, np.zeros((self.n_rows, 0)), self.b

    def max_along(self, direction, x0=None) -> float:
        """Largest s >= 0 with x0 + s * direction in P (x0 default 0; 0 if x0 is not in P): the
        range of equilibria along a direction, in closed form (no LP)."""
        a = self.A @ np.asarray(direction, float).reshape(self.dim)
        b = self.b if x0 is None else self.b - self.A @ np.asarray(x0, float).reshape(self.dim)
        if np.any(b < 0):
            return 0.0
        pos = a > 1e-14
        return float(np.min(b[pos] / a[pos])) if np.any(pos) else np.inf

    def reduce(self, interior_hint: np.ndarray | None = None, limits: WorkLimits = NO_LIMITS) -> "Polytope":
        """Minimal H-representation: only facet rows are kept (empty sets become canonical).

        ``interior_hint``: a point believed strictly inside; used (no Chebyshev LP) when its slack
        exceeds ``HINT_MIN_SLACK``. The result keeps qhull's vertices and the interior point."""
        if interior_hint is not None:
            hint = np.asarray(interior_hint, float)
            slack = float(np.min(self.b - self.A @ hint)) if self.n_rows else np.inf
            if slack > HINT_MIN_SLACK:
                res = hull.qhull_reduce(self.A, self.b, (hint, slack), limits)
                if res is not None:
                    return Polytope._reduced(res)
        if self.is_empty():
            return Polytope.empty(self.dim)
        hs = self._qhull(limits)
        if hs is not None:
            return hs[0]
        A, b = hull.lp_reduce(self.A, self.b, limits)
        return Polytope(A, b)

    # set algebra ----------------------------------------------------------------------------
    def __and__(self, other: "Polytope") -> "Polytope":
        _same_dim(self, other)
        return Polytope.from_halfspaces(np.vstack([self.A, other.A]), np.concatenate([self.b, other.b])).reduce()

    def preimage(self, M) -> "Polytope":
        """{x : M x in P} (rows A M)."""
        M = np.atleast_2d(np.asarray(M, float))
        if M.shape[0] != self.dim:
            raise PolytopeError(f"preimage: map has {M.shape[0]} rows, set lives in R^{self.dim}")
        return Polytope.from_halfspaces(self.A @ M, self.b)

    def __rmatmul__(self, M) -> "Polytope":
        """Image M o P = {M x : x in P} for M with full row rank."""
        M = np.atleast_2d(np.asarray(M, float))
        k, n = M.shape
        if n != self.dim:
            raise PolytopeError(f"image: map has {n} columns, set lives in R^{self.dim}")
        if np.linalg.matrix_rank(M) < k:
            raise PolytopeError("image: the map must have full row rank (the image of a "
                                "rank-deficient map is not full-dimensional)")
        if k == n:
            return Polytope.from_halfspaces(self.A @ np.linalg.inv(M), self.b)
        # x = M^+ y + Z z with Z a basis of ker M; eliminate z by projection.
        Mp = np.linalg.pinv(M)
        _, _, Vt = np.linalg.svd(M)
        Z = Vt[k:].T
        lifted = Polytope.from_halfspaces(np.hstack([self.A @ Mp, self.A @ Z]), self.b)
        return lifted.project(list(range(k)))

    def __sub__(self, W: Box) -> "Polytope":
        """Pontryagin difference P ~ W = {x : x + w in P for all w in W} for a box W."""
        if not isinstance(W, Box):
            return NotImplemented
        if W.dim != self.dim:
            raise PolytopeError(f"Pontryagin difference: box in R^{W.dim}, set in R^{self.dim}")
        return Polytope(self.A, self.b - W.support(self.A))

    def __add__(self, W: Box) -> "Polytope":
        """Minkowski sum P (+) W for a box W: project {(x, s) : A(x - c - H s) <= b, |s| <= 1}.

        The box is lifted as w = c + H s, H = diag(half), over the unit cube, so that the lifted
        set is full-dimensional even when some half-widths are zero or tiny (lifting w itself
        gives a flat set that the intermediate reductions would call empty)."""
        if not isinstance(W, Box):
            return NotImplemented
        n = self.dim
        if W.dim != n:
            raise PolytopeError(f"Minkowski sum: box in R^{W.dim}, set in R^{n}")
        if np.all(W.half == 0):
            return Polytope(self.A, self.b + self.A @ W.center)
        I = np.eye(n)
        lifted = Polytope.from_halfspaces(
            np.vstack([np.hstack([self.A, -self.A * W.half[None, :]]),
                       np.hstack([np.zeros((2 * n, n)), np.vstack([I, -I])])]),
            np.concatenate([self.b + self.A @ W.center, np.ones(2 * n)]),
        )
        return lifted.project(list(range(n)))

    def __le__(self, other: "Polytope") -> bool:
        """P subset of Q, up to ABS_TOL."""
        _same_dim(self, other)
        if self.is_empty():
            return True
        return bool(np.all(self.support(other.A) <= other.b + ABS_TOL))

    def project(self, keep, limits: WorkLimits = NO_LIMITS) -> "Polytope":
        """Projection onto the coordinates ``keep`` (in that order), by Fourier-Motzkin elimination
        of the others, one at a time, with redundancy removal after each elimination (one
        Chebyshev LP for the whole chain: the projections of an interior point stay interior)."""
        keep = list(keep)
        if len(set(keep)) != len(keep) or not all(0 <= i < self.dim for i in keep):
            raise PolytopeError(f"project: bad coordinate list {keep} for R^{self.dim}")
        order = keep + [i for i in range(self.dim) if i not in keep]
        if self.dim == len(keep):
            return Polytope(self.A[:, order], self.b)
        # a flat P (no interior) may still have a full-dimensional shadow: no hint then
        hint = None if self.is_empty() else self._inner[0][order]
        return eliminate(Polytope(self.A[:, order], self.b), len(keep), interior_hint=hint, limits=limits)


def eliminate(P: Polytope, k: int, *, interior_hint: np.ndarray | None = None,
              outer_box: tuple[np.ndarray, np.ndarray] | None = None,
              outer_vertices: np.ndarray | None = None,
              limits: WorkLimits = NO_LIMITS,
              first_pairs: tuple[np.ndarray, np.ndarray] | None = None,
              adjacency_rows: int | None = None) -> Polytope:
    """Projection of P onto its first k coordinates: Fourier-Motzkin on the last coordinate, one at
    a time, each followed by a cheap pre-filter and the geometric reduction.

    ``interior_hint``: a point strictly inside P (its leading coordinates stay strictly inside every
    projection, with at least the same slack), so no Chebyshev LP is needed.
    ``outer_box`` (lo, hi over all P.dim coordinates) and ``outer_vertices`` (points in R^k whose
    hull, times the box of the other coordinates, contains P): rows whose halfspace contains that
    outer set by more than ABS_TOL cannot be facets of the projection and are dropped before qhull.
    The caller guarantees the containment (e.g. C_i x Delta U for the lifted set of C_{i+1}).

    Pruned steps. Only pairs of facets that meet in a ridge can give a facet of the projection
    (:func:`hull.adjacent_pairs`); a pruned step combines only those:
    ``first_pairs`` (row indices into P, from the caller, who knows P's structure) for the first
    step; ``adjacency_rows``: a later step that would build more rows than this combines only the
    pairs adjacent at the vertices of the set it projects (known from that set's reduction). A
    pruned step's result is checked (:func:`_is_projection`) and the step redone with every pair
    where the check fails. None (the default): every pair, plain Fourier-Motzkin.
    """
    hint = None if interior_hint is None else np.asarray(interior_hint, float)
    Q = P
    pairs = first_pairs
    while Q.dim > k:
        limits.check_time(f"projection R^{Q.dim} -> R^{Q.dim - 1}")
        j = Q.dim - 1
        V = _known_vertices(Q)
        if pairs is None and adjacency_rows is not None and V is not None \
                and hull.fm_rows(Q.A, j) > adjacency_rows:
            pairs = hull.adjacent_pairs(Q.A, j, hull.incidence(Q.A, Q.b, V, limits), Q.dim - 1, limits=limits)
        Qn = _fm_step(Q, k, pairs, hint, outer_box, outer_vertices, limits)
        if pairs is not None and not Qn.is_empty() and not _is_projection(Qn, Q, V, limits):
            log.info("pruned Fourier-Motzkin step R^%d -> R^%d failed its check; redone with every pair",
                     Q.dim, Q.dim - 1)
            Qn = _fm_step(Q, k, None, hint, outer_box, outer_vertices, limits)
        if Qn.is_empty():
            return Polytope.empty(k)
        Q, pairs = Qn, None
    return Q


def _fm_step(Q: Polytope, k: int, pairs, hint, outer_box, outer_vertices, limits: WorkLimits) -> Polytope:
    """One step of :func:`eliminate`: Fourier-Motzkin on Q's last coordinate (every pair, or only
    ``pairs``), the pre-filter and the reduction. The result may be empty."""
    A, b = hull.fourier_motzkin(Q.A, Q.b, Q.dim - 1, limits, pairs=pairs)
    d = Q.dim - 1
    if outer_box is not None and A.shape[0] > 2 * d:
        A, b = hull.prefilter(A, b, k, outer_box[0][:d], outer_box[1][:d], outer_vertices, limits)
    Qn = Polytope.from_halfspaces(A, b)
    if Qn.dim > 0 and Qn.n_rows:
        limits.check_time(f"redundancy removal of {Qn.n_rows} rows in R^{d}")
        Qn = Qn.reduce(interior_hint=None if hint is None else hint[:d], limits=limits)
    return Qn


def _known_vertices(P: Polytope) -> np.ndarray | None:
    """P's vertices where the reduction that made P computed them (no qhull call here), else None."""
    hs = P.__dict__.get("_hs")
    return hs[1] if hs is not None and hs[2] and hs[1].shape[0] else None


def _is_projection(R: Polytope, Q: Polytope, V: np.ndarray | None, limits: WorkLimits) -> bool:
    """Whether R (rows that are nonnegative combinations of Q's, so R contains the projection of Q
    along Q's last coordinate) also lies inside that projection: for every vertex w of R some s
    puts (w, s) in Q up to ABS_TOL. A vertex that is the image of one of Q's vertices ``V`` (within
    ``VERTEX_MATCH_TOL``, relative) has one; for the others s is the exact maximiser of the
    smallest slack (one scalar: :func:`hull.max_min_scalar`). False where R's vertices are unknown."""
    W = _known_vertices(R)
    if W is None:
        return False
    d = R.dim
    if V is not None:
        from scipy.spatial import cKDTree

        scale = max(1.0, float(np.max(np.abs(V[:, :d]))))
        dist, _ = cKDTree(V[:, :d]).query(W)
        W = W[dist > VERTEX_MATCH_TOL * scale]
    step = limits.chunk(8 * 4 * Q.n_rows)
    for s0 in range(0, W.shape[0], step):
        limits.check_time(f"checking a pruned projection at {W.shape[0]} vertices")
        beta = Q.b[None, :] - W[s0:s0 + step] @ Q.A[:, :d].T
        t, _ = hull.max_min_scalar(beta, Q.A[:, d], target=-ABS_TOL / 2)
        if np.min(t) < -ABS_TOL:
            return False
    return True


# helpers ------------------------------------------------------------------------------------

def _same_dim(P: Polytope, Q: Polytope) -> None:
    if P.dim != Q.dim:
        raise PolytopeError(f"sets live in different spaces: R^{P.dim} and R^{Q.dim}")
