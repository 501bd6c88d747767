"""The lifted set C = {x : exists z, A_x x + A_z z <= b}: a robust control invariant set kept as the
projection onto x of a polytope in (x, z) that is never projected (the implicit sets of
:mod:`controller_node.core.rci.tube`). It answers the questions of
:class:`~.base.ConvexSet` by LPs in (x, z) (:mod:`.lp`); the explicit
:class:`~.polytope.Polytope` answers the same ones from its rows and vertices.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .base import ABS_TOL, EMPTY_TOL, ConvexSet, PolytopeError, UnboundedError
from .lp import normalise_rows, solve_lp

__all__ = ["LiftedSet", "TubePolicy", "as_lifted"]


@dataclass(frozen=True, eq=False)
class TubePolicy:
    """The control policy behind a tube set: Delta u = gain x + c_0 with z = (c_0, .., c_{N_t-1})
    and the tail c_j = c_tail for j >= N_t (so z' = (c_1, .., c_{N_t-1}, c_tail) after a step).

    ``x_bar`` is the terminal equilibrium, ``terminal_blocks`` the t*+1 blocks of S, ``rows_unpruned``
    the lifted rows before redundancy removal. ``w_gain`` (N_t m x n_w; None: zero) corrects the
    shifted offsets by the disturbance of the step, z' = (c_1, .., c_{N_t-1}, c_tail) + w_gain w
    (the responses of :mod:`controller_node.core.rci.tube_response`; w = x+ - A x - B Delta u is
    known after the step, but only the certificate needs it: the MPC re-optimises z)."""

    gain: np.ndarray
    horizon: int
    c_tail: np.ndarray
    x_bar: np.ndarray
    terminal_blocks: int
    rows_unpruned: int
    w_gain: np.ndarray | None = None

    @property
    def m(self) -> int:
        return self.gain.shape[0]


@dataclass(frozen=True, eq=False)
class LiftedSet:
    """C = {x : exists z, A_x x + A_z z <= b}, rows of [A_x, A_z] unit norm (the tolerance policy of
    :mod:`.base`).

    Build with :meth:`from_rows`. ``policy`` is set for sets from the tube construction (the
    certificate and :class:`TubeMPC` need it). Every query is an LP in (x, z) (DAQP, HiGHS as
    fallback); nothing is ever projected.
    """

    A_x: np.ndarray
    A_z: np.ndarray
    b: np.ndarray
    policy: TubePolicy | None = None

    @classmethod
    def from_rows(cls, A_x, A_z, b, policy: TubePolicy | None = None) -> "LiftedSet":
        A_x = np.atleast_2d(np.asarray(A_x, float))
        b = np.asarray(b, float).ravel()
        A_z = np.asarray(A_z, float).reshape(A_x.shape[0], -1)
        if A_x.shape[0] != b.shape[0]:
            raise PolytopeError(f"A_x has {A_x.shape[0]} rows but b has {b.shape[0]} entries")
        if not (np.all(np.isfinite(A_x)) and np.all(np.isfinite(A_z)) and np.all(np.isfinite(b))):
            raise PolytopeError("A_x, A_z and b must be finite")
        nx = A_x.shape[1]
        A = np.hstack([A_x, A_z])
        An, bn, nr = normalise_rows(A, b)
        const = nr < 1e-12
        if np.any(b[const] < -ABS_TOL):
            return cls.empty(nx, A_z.shape[1])
        An, bn = An[~const], bn[~const]
        for arr in (An, bn):
            arr.setflags(write=False)
        return cls(An[:, :nx], An[:, nx:], bn, policy)

    @classmethod
    def empty(cls, n: int, n_lifted: int = 0) -> "LiftedSet":
        A_x = np.zeros((2, n))
        A_x[0, 0], A_x[1, 0] = 1.0, -1.0
        return cls(A_x, np.zeros((2, n_lifted)), np.array([-1.0, -1.0]))

    # sizes -----------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return self.A_x.shape[1]

    @property
    def n_lifted(self) -> int:
        return self.A_z.shape[1]

    @property
    def n_rows(self) -> int:
        return self.A_x.shape[0]

    #: the set carries lifted variables z (ConvexSet)
    is_lifted = True

    def lifted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_x, A_z, b) of C = {x : exists z, A_x x + A_z z <= b}."""
        return self.A_x, self.A_z, self.b

    @cached_property
    def _A(self) -> np.ndarray:
        return np.ascontiguousarray(np.hstack([self.A_x, self.A_z]))

    @cached_property
    def _x_rows(self) -> np.ndarray:
        return ~np.any(self.A_z != 0.0, axis=1)

    # emptiness and an interior point ---------------------------------------------------------
    @cached_property
    def _cheb(self) -> tuple[np.ndarray, float]:
        """Chebyshev centre in (x, z): max r s.t. A y + r <= b (rows unit norm), r <= 1e9."""
        d = self.dim + self.n_lifted
        A = np.vstack([np.hstack([self._A, np.ones((self.n_rows, 1))]), np.r_[np.zeros(d), 1.0]])
        b = np.r_[self.b, 1e9]
        st, v, y, _ = solve_lp(A, b, np.r_[np.zeros(d), 1.0])
        if st != 0:
            return np.zeros(d), -np.inf
        return y[:d], v

    def is_empty(self) -> bool:
        """True when no (x, z) has slack > EMPTY_TOL on every lifted row. For the tube sets of
        the tube construction the lifted polytope is full-dimensional whenever C is non-empty (the
        equilibrium xbar has slack on every row), so this is "C has no interior"."""
        return self._cheb[1] <= EMPTY_TOL

    def interior_point(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, z) with the largest common slack (the lifted Chebyshev centre); PolytopeError if empty."""
        if self.is_empty():
            raise PolytopeError("the lifted set is empty: no interior point")
        y, _ = self._cheb
        return y[: self.dim].copy(), y[self.dim:].copy()

    # membership ------------------------------------------------------------------------------
    def slack(self, x) -> tuple[float, np.ndarray | None]:
        """max over z of min_i (b - A_x x - A_z z)_i (capped at 1) and its z: >= 0 iff x in C."""
        x = np.asarray(x, float).reshape(self.dim)
        r = self.b - self.A_x @ x
        if self.n_lifted == 0:
            return float(min(np.min(r), 1.0)), np.zeros(0)
        nz = self.n_lifted
        A = np.vstack([np.hstack([self.A_z, np.ones((self.n_rows, 1))]), np.r_[np.zeros(nz), 1.0]])
        st, v, y, _ = solve_lp(A, np.r_[r, 1.0], np.r_[np.zeros(nz), 1.0])
        if st == 3:
            raise UnboundedError("membership LP unbounded: the lifted set has an unbounded z-direction")
        if st != 0:
            return -np.inf, None
        return v, y[:nz]

    def contains(self, x, tol: float = ABS_TOL, z=None) -> bool:
        """x in C up to ``tol``: the rows without z first, then the caller's ``z`` (if any), then
        the LP :meth:`slack`."""
        x = np.asarray(x, float).reshape(self.dim)
        r = self.b - self.A_x @ x
        if np.any(r[self._x_rows] < -tol):
            return False
        if z is not None and np.all(r - self.A_z @ np.asarray(z, float).reshape(self.n_lifted) >= -tol):
            return True
        return self.slack(x)[0] >= -tol

    def lift(self, x) -> np.ndarray | None:
        """A z with A_x x + A_z z <= b (the most central one), or None when x is not in C."""
        s, z = self.slack(x)
        return z if s >= -ABS_TOL else None

    # linear functionals ----------------------------------------------------------------------
    def maximizer(self, c) -> tuple[float, np.ndarray, np.ndarray]:
        """(max c'x over C, x, z) by one LP in (x, z); PolytopeError if C is empty."""
        c = np.asarray(c, float).reshape(self.dim)
        st, v, y, _ = solve_lp(self._A, self.b, np.r_[c, np.zeros(self.n_lifted)])
        if st == 2:
            raise PolytopeError("max over an empty set")
        if st == 3:
            return np.inf, np.full(self.dim, np.nan), np.full(self.n_lifted, np.nan)
        return v, y[: self.dim], y[self.dim:]

    def max_linear(self, c) -> float:
        """max c'x over C (the support function of C at c)."""
        return self.maximizer(c)[0]

    def min_linear(self, c) -> float:
        """min c'x over C."""
        return -self.maximizer(-np.asarray(c, float))[0]

    def support(self, d) -> np.ndarray:
        """h_C(d) = max c'x over C for every row of d (one LP each; -inf where C is empty)."""
        D = np.atleast_2d(np.asarray(d, float))
        if self.is_empty():
            return np.full(D.shape[0], -np.inf)
        return np.array([self.max_linear(di) for di in D])

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        I = np.eye(self.dim)
        return (np.array([self.min_linear(e) for e in I]), np.array([self.max_linear(e) for e in I]))

    def max_along(self, direction, x0=None) -> float:
        """Largest s >= 0 with x0 + s * direction in C (x0 default 0); 0 if x0 is not in C."""
        d = np.asarray(direction, float).reshape(self.dim)
        x0 = np.zeros(self.dim) if x0 is None else np.asarray(x0, float).reshape(self.dim)
        if not self.contains(x0):
            return 0.0
        A = np.hstack([(self.A_x @ d)[:, None], self.A_z])
        st, v, _, _ = solve_lp(A, self.b - self.A_x @ x0, np.r_[1.0, np.zeros(self.n_lifted)])
        return float(v) if st in (0, 3) else 0.0

    # figures ---------------------------------------------------------------------------------
    def section(self, x0, d1, d2, tol: float = 1e-9, max_vertices: int = 1000) -> np.ndarray:
        """Vertices (counter-clockwise) of {(s, t) : x0 + s d1 + t d2 in C}.

        The section is the projection onto (s, t) of a polytope in (s, t, z); it is computed by
        the 2-D support-function refinement of Lassez and Lassez (1992): start from the maximisers
        in four directions, then for every edge ask for the support along its outer normal; a
        support beyond the edge adds a vertex, otherwise the edge is a facet. Each LP either adds a
        vertex or closes an edge (about 2 LPs per vertex). Returns shape (k, 2); k = 0 if empty,
        1 or 2 for a point or a segment.
        """
        x0 = np.asarray(x0, float).reshape(self.dim)
        d1 = np.asarray(d1, float).reshape(self.dim)
        d2 = np.asarray(d2, float).reshape(self.dim)
        A = np.ascontiguousarray(np.hstack([(self.A_x @ d1)[:, None], (self.A_x @ d2)[:, None], self.A_z]))
        b = self.b - self.A_x @ x0
        nz = self.n_lifted

        def supp(th):
            st, v, y, _ = solve_lp(A, b, np.r_[th, np.zeros(nz)])
            if st == 2:
                return None
            if st == 3:
                raise PolytopeError("the section is unbounded")
            return y[:2]

        pts = []
        for th in ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)):
            p = supp(np.array(th))
            if p is None:
                return np.zeros((0, 2))
            pts.append(p)
        scale = max(1.0, float(np.max(np.abs(pts))))
        verts = _unique_ccw(np.array(pts), tol * scale)
        if len(verts) == 1:
            return verts
        closed = [False] * len(verts)
        while not all(closed) and len(verts) < max_vertices:
            i = closed.index(False)
            p, q = verts[i], verts[(i + 1) % len(verts)]
            e = q - p
            nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)   # outer normal of a CCW edge
            y = supp(nrm)
            if nrm @ y > nrm @ p + tol * scale and np.min(np.linalg.norm(verts - y, axis=1)) > tol * scale:
                verts = np.insert(verts, i + 1, y, axis=0)
                closed.insert(i + 1, False)
            else:
                closed[i] = True
            if len(verts) == 2 and all(closed):
                break
        return verts


def _unique_ccw(P: np.ndarray, tol: float) -> np.ndarray:
    """Distinct points sorted counter-clockwise about their mean (collinear: the two extremes)."""
    keep = []
    for p in P:
        if all(np.linalg.norm(p - q) > tol for q in keep):
            keep.append(p)
    P = np.array(keep)
    if len(P) <= 2:
        return P
    c = P.mean(axis=0)
    ang = np.arctan2(P[:, 1] - c[1], P[:, 0] - c[0])
    P = P[np.argsort(ang)]
    # drop points on an edge of the others (collinear triples)
    out = []
    k = len(P)
    for i in range(k):
        a, p, q = P[i - 1], P[i], P[(i + 1) % k]
        cross = (p[0] - a[0]) * (q[1] - a[1]) - (p[1] - a[1]) * (q[0] - a[0])
        if abs(cross) > tol * max(1.0, np.linalg.norm(q - a)):
            out.append(p)
    if len(out) < 2:
        d = P - c
        i, j = np.argmin(d @ d[0]), np.argmax(d @ d[0])
        return P[[i, j]]
    return np.array(out)


def as_lifted(C: ConvexSet) -> LiftedSet:
    """Any set of the interface as a LiftedSet (an explicit polytope gets no lifted variables)."""
    if not isinstance(C, ConvexSet):
        raise TypeError(f"expected a Polytope or a LiftedSet, got {type(C).__name__}")
    return C if C.is_lifted else LiftedSet(*C.lifted())
