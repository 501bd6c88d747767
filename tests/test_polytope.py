"""Property tests of the H-polytope algebra (controller_node/core/sets/polytope.py).

Random bounded, full-dimensional polytopes in R^2..R^4 come in two kinds: a box cut by a few
random halfspaces that keep its centre strictly inside, and the convex hull of random points
(scipy's ConvexHull equations). Each comes with an independent description: its vertices (by
brute-force enumeration of row subsets, or the hull's vertices) and its defining rows. The
checks compare the class against these with LPs, sampling and support functions, so none of them
trusts the code under test to judge itself.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, QhullError

import controller_node.core.sets.hull as pm  # the qhull and LP fallbacks
from controller_node.core.sets.base import (
    ABS_TOL,
    LimitExceeded,
    PolytopeError,
    WorkLimits,
)
from controller_node.core.sets.hull import fourier_motzkin
from controller_node.core.sets.polytope import Box, Polytope, eliminate

PROPS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: agreement of support functions computed two different ways (vertices vs LP, qhull vs hull)
SUPPORT_TOL = 1e-7
#: sampled points closer than this to a boundary are not used for membership comparisons
BOUNDARY_GAP = 1e-6


# independent oracles ---------------------------------------------------------------------------

def lp_support(A, b, d) -> float:
    """max d'x s.t. A x <= b by one LP (inf if unbounded)."""
    res = linprog(-np.asarray(d, float), A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method="highs")
    if res.status == 3:
        return np.inf
    assert res.status == 0, res.message
    return -res.fun


def brute_vertices(A, b, tol=1e-9) -> np.ndarray:
    """All feasible points where n linearly independent rows are tight (fine for <= 12 rows)."""
    m, n = A.shape
    pts = []
    for rows in itertools.combinations(range(m), n):
        M = A[list(rows)]
        if abs(np.linalg.det(M)) < 1e-10:
            continue
        x = np.linalg.solve(M, b[list(rows)])
        if np.all(A @ x <= b + tol):
            pts.append(x)
    return unique_points(np.array(pts))


def unique_points(X, tol=1e-7) -> np.ndarray:
    X = np.asarray(X, float)
    out = []
    for x in X:
        if not any(np.linalg.norm(x - y) <= tol for y in out):
            out.append(x)
    return np.array(out)


def same_point_sets(X, Y, tol=1e-6) -> bool:
    X, Y = unique_points(X), unique_points(Y)
    if X.shape != Y.shape:
        return False
    return all(np.min(np.linalg.norm(Y - x, axis=1)) <= tol for x in X)


def box_corners(W: Box) -> np.ndarray:
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=W.dim)))
    return W.center + signs * W.half


def raw_margin(A, b, X) -> np.ndarray:
    """min_i (b_i - a_i'x)/|a_i| for raw (unnormalised) rows: a signed distance-like slack."""
    nrm = np.linalg.norm(A, axis=1)
    return np.min((b[None, :] - X @ A.T) / nrm[None, :], axis=1)


def directions(rng, n, k=12) -> np.ndarray:
    D = rng.normal(size=(k, n))
    return np.vstack([np.eye(n), -np.eye(n), D / np.linalg.norm(D, axis=1, keepdims=True)])


# random polytopes ------------------------------------------------------------------------------

@dataclass
class Case:
    """A random polytope with its raw rows, its vertices (independently) and a rng for sampling."""

    P: Polytope
    A: np.ndarray
    b: np.ndarray
    V: np.ndarray
    rng: np.random.Generator

    @property
    def n(self) -> int:
        return self.A.shape[1]

    def samples(self, k=300, grow=0.3) -> np.ndarray:
        """Uniform points in the vertex bounding box enlarged by ``grow``, away from the boundary."""
        lo, hi = self.V.min(axis=0), self.V.max(axis=0)
        pad = grow * (hi - lo)
        X = self.rng.uniform(lo - pad, hi + pad, size=(k, self.n))
        return X[np.abs(raw_margin(self.A, self.b, X)) > BOUNDARY_GAP]

    def inside(self, X) -> np.ndarray:
        return raw_margin(self.A, self.b, X) >= 0


@st.composite
def cases(draw, dims=st.integers(2, 4)) -> Case:
    n = draw(dims)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if draw(st.booleans()):
        # a box cut by k halfspaces at distance >= 0.15 * (smallest half-width) from its centre
        center = np.array(draw(st.lists(st.floats(-2, 2), min_size=n, max_size=n)))
        half = np.array(draw(st.lists(st.floats(0.2, 2), min_size=n, max_size=n)))
        k = draw(st.integers(0, 4))
        N = rng.normal(size=(k, n))
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        dist = rng.uniform(0.15, 1.5, size=k) * half.min()
        A = np.vstack([np.eye(n), -np.eye(n), 3.0 * N])  # scaled rows: construction must normalise
        b = np.concatenate([center + half, half - center, 3.0 * (N @ center + dist)])
        V = brute_vertices(A / np.linalg.norm(A, axis=1, keepdims=True), b / np.linalg.norm(A, axis=1))
    else:
        scale = draw(st.floats(0.3, 3))
        pts = rng.uniform(-scale, scale, size=(n + 2 + draw(st.integers(0, 6)), n))
        hull = ConvexHull(pts)
        assume(hull.volume > 1e-3 * scale**n)
        A, b = hull.equations[:, :-1], -hull.equations[:, -1]
        V = pts[hull.vertices]
    return Case(Polytope.from_halfspaces(A, b), A, b, V, rng)


def boxes_for(case: Case, frac, flat=False) -> Box:
    """A box with random centre and half-widths up to ``frac`` times the polytope's extent
    (with ``flat``, some half-widths are zero: a W that does not act on every coordinate)."""
    ext = case.V.max(axis=0) - case.V.min(axis=0)
    half = case.rng.uniform(0.0, frac, size=case.n) * ext
    if flat:
        half[case.rng.random(case.n) < 0.5] = 0.0
    center = case.rng.uniform(-0.5, 0.5, size=case.n) * half
    return Box(center, half)


# construction and basic queries ----------------------------------------------------------------

@PROPS
@given(cases())
def test_rows_are_unit_norm_and_describe_the_same_set(case):
    P = case.P
    assert np.allclose(np.linalg.norm(P.A, axis=1), 1.0)
    X = case.samples()
    assert np.array_equal(P.margin(X) > 0, case.inside(X))
    assert all(P.contains(x) == inside for x, inside in zip(X, case.inside(X)))


@PROPS
@given(cases())
def test_vertices_and_support(case):
    P = case.P
    V = P.vertices()
    assert same_point_sets(V, case.V)
    D = directions(case.rng, case.n)
    assert np.allclose(P.support(D), [np.max(case.V @ d) for d in D], atol=SUPPORT_TOL)
    assert np.allclose(P.support(D), [lp_support(case.A, case.b, d) for d in D], atol=SUPPORT_TOL)


@PROPS
@given(cases())
def test_bounding_box_and_chebyshev_ball(case):
    P = case.P
    lo, hi = P.bounding_box()
    assert np.allclose(lo, case.V.min(axis=0), atol=SUPPORT_TOL)
    assert np.allclose(hi, case.V.max(axis=0), atol=SUPPORT_TOL)
    c, r = P.chebyshev()
    assert r > 0 and not P.is_empty()
    assert P.margin(c)[0] >= r - 1e-9  # unit rows: the ball of radius r around c is inside
    # and r is the largest such radius: an independent LP on the raw (unnormalised) rows
    nrm = np.linalg.norm(case.A, axis=1)
    res = linprog(np.r_[np.zeros(case.n), -1.0], A_ub=np.hstack([case.A, nrm[:, None]]), b_ub=case.b,
                  bounds=[(None, None)] * case.n + [(0, None)], method="highs")
    assert r == pytest.approx(-res.fun, abs=1e-8)


@given(st.lists(st.floats(0.01, 5), min_size=1, max_size=4))
@settings(max_examples=30, deadline=None)
def test_symmetric_box_radius_and_bounding_box(half):
    a = np.array(half)
    P = Box.symmetric(a).as_polytope()
    c, r = P.chebyshev()
    assert r == pytest.approx(a.min(), rel=1e-9)
    assert P.contains(c)
    lo, hi = P.bounding_box()
    assert np.allclose(lo, -a, rtol=0, atol=1e-12) and np.allclose(hi, a, rtol=0, atol=1e-12)
    lo2, hi2 = Polytope.from_box(-a, 2 * a).bounding_box()
    assert np.allclose(lo2, -a, atol=1e-12) and np.allclose(hi2, 2 * a, atol=1e-12)


# reduce ----------------------------------------------------------------------------------------

def facet_excess(A, b, i) -> float:
    """max a_i'x over the other rows (capped at b_i + 1) minus b_i: > 0 iff row i is needed."""
    others = np.delete(np.arange(A.shape[0]), i)
    Ai = np.vstack([A[others], A[i]])
    bi = np.concatenate([b[others], [b[i] + 1.0]])
    return lp_support(Ai, bi, A[i]) - b[i]


@PROPS
@given(cases(), st.integers(1, 6))
def test_reduce_keeps_the_set_and_drops_redundant_rows(case, k):
    P, rng = case.P, case.rng
    base = P.reduce()
    # redundant rows: loosened copies, scaled duplicates, and random far halfspaces
    D = rng.normal(size=(k, case.n))
    slack = rng.uniform(1e-3, 1.0, size=k)
    far = np.array([np.max(case.V @ d) for d in D]) + slack * np.linalg.norm(D, axis=1)
    A = np.vstack([case.A, case.A, 2.5 * case.A, D])
    b = np.concatenate([case.b, case.b + 1.0, 2.5 * case.b, far])
    R = Polytope.from_halfspaces(A, b).reduce()
    assert R.n_rows == base.n_rows
    # the raw constructor skips the duplicate merging: reduce alone must drop the copies
    Dn = D / np.linalg.norm(D, axis=1, keepdims=True)
    raw = Polytope(np.vstack([P.A, P.A, Dn]), np.concatenate([P.b, P.b + 1.0, far / np.linalg.norm(D, axis=1)]))
    assert raw.reduce().n_rows == base.n_rows
    assert same_point_sets(raw.reduce().vertices(), case.V)
    # every kept row is a row of the original (no random far row survives) and a true facet
    for a_i, b_i in zip(R.A, R.b):
        j = np.argmin(np.linalg.norm(base.A - a_i, axis=1))
        assert np.allclose(base.A[j], a_i, atol=1e-9) and b_i == pytest.approx(base.b[j], abs=1e-9)
    for i in range(R.n_rows):
        assert facet_excess(R.A, R.b, i) > ABS_TOL
    # every row dropped from the original is redundant there
    for i in range(P.n_rows):
        if np.min(np.linalg.norm(R.A - P.A[i], axis=1)) > 1e-9:
            assert facet_excess(P.A, P.b, i) <= ABS_TOL
    X = case.samples()
    assert np.array_equal(R.margin(X) > 0, case.inside(X))
    assert same_point_sets(R.vertices(), case.V)


@PROPS
@given(cases())
def test_reduce_with_interior_hint(case):
    c, _ = case.P.chebyshev()
    R = case.P.reduce(interior_hint=c)
    assert same_point_sets(R.vertices(), case.V)
    # a hint outside the set is not trusted
    outside = case.V.max(axis=0) + 1.0
    assert same_point_sets(case.P.reduce(interior_hint=outside).vertices(), case.V)


# Pontryagin difference and Minkowski sum -------------------------------------------------------

@PROPS
@given(cases(), st.floats(0.0, 0.3), st.booleans())
def test_pontryagin_difference(case, frac, flat):
    P, W = case.P, boxes_for(case, frac, flat)
    Dif = P - W
    corners = box_corners(W)
    # x is in P ~ W exactly when x + w is in P for every corner w of W
    X = case.samples()
    in_all = np.all([case.inside(X + w) for w in corners], axis=0)
    m = Dif.margin(X)
    sure = np.abs(m) > BOUNDARY_GAP
    assert np.array_equal((m > 0)[sure], in_all[sure])
    if Dif.is_empty():
        return
    for x in Dif.vertices():
        assert all(P.contains(x + w, tol=1e-8) for w in corners)
    assert (Dif + W) <= P
    D = directions(case.rng, case.n)
    assert np.all(Dif.support(D) + W.support(D) <= P.support(D) + 1e-8)


@PROPS
@given(cases(), st.floats(0.0, 0.5), st.booleans())
def test_minkowski_sum(case, frac, flat):
    P, W = case.P, boxes_for(case, frac, flat)
    S = P + W
    assert P <= S  # 0 is in W
    sums = (case.V[:, None, :] + box_corners(W)[None, :, :]).reshape(-1, case.n)
    assert all(S.contains(s, tol=1e-8) for s in sums)
    D = directions(case.rng, case.n)
    # h_{P+W} = h_P + h_W, and S is the convex hull of all vertex sums
    assert np.allclose(S.support(D), P.support(D) + W.support(D), atol=SUPPORT_TOL)
    assert np.allclose(S.support(D), [np.max(sums @ d) for d in D], atol=SUPPORT_TOL)
    if np.all(W.half > 1e-3):
        hull = ConvexHull(sums)
        H = Polytope.from_halfspaces(hull.equations[:, :-1], -hull.equations[:, -1])
        assert S <= H and H <= S
    # every point of S is within W of a point of P. LP: the smallest t such that some y in P has
    # x - y - c in [-h - t, h + t]; t <= 1e-9 means x is in P + W. (Asked as a feasibility LP
    # with t = 1e-9, HiGHS' presolve wrongly declared an example with half-widths of 4e-8
    # infeasible, although t = -3.6e-8 was attainable.)
    n = case.n
    A_t = np.vstack([np.hstack([P.A, np.zeros((P.n_rows, 1))]),
                     np.hstack([np.eye(n), -np.ones((n, 1))]), np.hstack([-np.eye(n), -np.ones((n, 1))])])
    for x in S.vertices()[:8]:
        res = linprog(np.r_[np.zeros(n), 1.0], A_ub=A_t,
                      b_ub=np.concatenate([P.b, W.half - W.center + x, W.half + W.center - x]),
                      bounds=[(None, None)] * n + [(-1.0, None)], method="highs")
        assert res.status == 0 and res.x[-1] <= 1e-9, (res.status, res.x)
    # (P + W) ~ W = P for convex P
    back = S - W
    assert back <= P and P <= back


@pytest.mark.parametrize("half", [[0.0, 0.1], [0.1, 0.0], [1e-12, 1e-12], [1e-300, 0.0]])
def test_minkowski_with_flat_or_tiny_boxes(half):
    """Regression: lifting w itself made the lifted set flat, and the sum came out empty."""
    S = Polytope.from_box([-1, -1], [1, 1]) + Box(np.array([0.5, 0.0]), np.array(half))
    assert not S.is_empty()
    lo, hi = S.bounding_box()
    assert np.allclose(lo, [-0.5 - half[0], -1 - half[1]], atol=1e-11)
    assert np.allclose(hi, [1.5 + half[0], 1 + half[1]], atol=1e-11)


@PROPS
@given(cases())
def test_minkowski_with_a_point_is_a_translation(case):
    t = case.rng.normal(size=case.n)
    S = case.P + Box(t, np.zeros(case.n))
    assert same_point_sets(S.vertices(), case.V + t)


# linear maps and projection --------------------------------------------------------------------

@PROPS
@given(cases())
def test_image_under_invertible_map(case):
    n, rng = case.n, case.rng
    M = rng.normal(size=(n, n))
    assume(np.linalg.cond(M) < 1e3)
    Q = M @ case.P
    assert isinstance(Q, Polytope) and Q.dim == n
    assert same_point_sets(Q.vertices(), case.V @ M.T, tol=1e-6 * max(1.0, np.abs(case.V @ M.T).max()))
    D = directions(rng, n)
    assert np.allclose(Q.support(D), case.P.support(D @ M), atol=SUPPORT_TOL * np.linalg.norm(M, 2))


@PROPS
@given(cases(), st.integers(1, 2))
def test_image_under_wide_map_is_the_shadow_of_the_vertices(case, k):
    n, rng = case.n, case.rng
    assume(k < n)
    M = rng.normal(size=(k, n))
    assume(np.linalg.svd(M, compute_uv=False).min() > 0.1)
    Q = M @ case.P
    assert Q.dim == k
    shadow = case.V @ M.T
    D = directions(rng, k)
    assert np.allclose(Q.support(D), [np.max(shadow @ d) for d in D], atol=1e-6)
    if k == 1:
        lo, hi = Q.bounding_box()
        assert lo[0] == pytest.approx(shadow.min(), abs=1e-6) and hi[0] == pytest.approx(shadow.max(), abs=1e-6)


@PROPS
@given(cases(), st.data())
def test_projection_is_the_hull_of_projected_vertices(case, data):
    n = case.n
    keep = data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=n - 1, unique=True))
    Q = case.P.project(keep)
    assert Q.dim == len(keep)
    shadow = case.V[:, keep]  # in the order of ``keep``
    D = directions(case.rng, len(keep))
    assert np.allclose(Q.support(D), [np.max(shadow @ d) for d in D], atol=1e-7)


@PROPS
@given(cases())
def test_fourier_motzkin_eliminates_one_variable(case):
    j = int(case.rng.integers(case.n))
    A, b = fourier_motzkin(case.P.A, case.P.b, j)
    assert A.shape[1] == case.n - 1
    shadow = np.delete(case.V, j, axis=1)
    for d in directions(case.rng, case.n - 1):
        assert lp_support(A, b, d) == pytest.approx(np.max(shadow @ d), abs=1e-7)


@PROPS
@given(cases(), st.integers(-1, 1))
def test_preimage_membership(case, extra):
    n, rng = case.n, case.rng
    n_in = max(1, n + extra)  # maps from R^{n-1}, R^n, R^{n+1} into R^n
    M = rng.normal(size=(n, n_in))
    Pre = case.P.preimage(M)
    assert Pre.dim == n_in
    Y = rng.normal(size=(400, n_in)) * np.abs(case.V).max()
    img = Y @ M.T
    ok = np.abs(raw_margin(case.A, case.b, img)) > BOUNDARY_GAP * max(1.0, np.linalg.norm(M, 2))
    assert np.array_equal(Pre.margin(Y[ok]) > 0, case.inside(img[ok]))


# intersection and containment ------------------------------------------------------------------

@PROPS
@given(cases(dims=st.just(3)), cases(dims=st.just(3)))
def test_intersection_is_the_and(c1, c2):
    I = c1.P & c2.P
    X = np.vstack([c1.samples(), c2.samples()])
    X = X[(np.abs(raw_margin(c1.A, c1.b, X)) > BOUNDARY_GAP) & (np.abs(raw_margin(c2.A, c2.b, X)) > BOUNDARY_GAP)]
    both = c1.inside(X) & c2.inside(X)
    if I.is_empty():
        assert not np.any(both)
        return
    assert np.array_equal(I.margin(X) > 0, both)
    assert I <= c1.P and I <= c2.P
    assert I.n_rows <= c1.P.n_rows + c2.P.n_rows


@PROPS
@given(cases())
def test_self_intersection_and_containment(case):
    P = case.P
    assert same_point_sets((P & P).vertices(), case.V)
    assert P <= P
    small = P - Box.symmetric(np.full(case.n, 0.1 * P.chebyshev()[1]))
    assert small <= P
    assert not (P <= small)
    lo, hi = P.bounding_box()
    assert P <= Polytope.from_box(lo - 1e-9, hi + 1e-9)
    big = P + Box.symmetric(np.full(case.n, 1.0))
    assert P <= big and not (big <= P)


@PROPS
@given(cases(dims=st.just(2)), cases(dims=st.just(2)), st.floats(0, 4))
def test_containment_agrees_with_vertices(c1, c2, grow):
    Q = c2.P + Box.symmetric([grow, grow])  # from "rarely contains P" to "often contains P"
    by_vertices = all(np.all(Q.A @ v <= Q.b + 1e-7) for v in c1.V)
    if by_vertices and not all(np.all(Q.A @ v <= Q.b - 1e-7) for v in c1.V):
        return  # touching within round-off: either answer is correct
    assert (c1.P <= Q) == by_vertices


# emptiness ------------------------------------------------------------------------------------

@given(st.integers(1, 4), st.floats(-3, 3), st.floats(1e-6, 2))
@settings(max_examples=30, deadline=None)
def test_contradictory_halfspaces_are_empty(n, a, gap):
    A = np.zeros((2, n))
    A[0, 0], A[1, 0] = 1.0, -1.0
    box = Polytope.from_box(-np.full(n, 5.0), np.full(n, 5.0))
    P = Polytope.from_halfspaces(np.vstack([A, box.A]), np.concatenate([[a, -(a + gap)], box.b]))
    assert P.is_empty()
    assert P.chebyshev()[1] < 0
    assert P.vertices().shape == (0, n)
    assert P <= box  # the empty set is in everything
    assert (box & P).is_empty()
    assert not box.is_empty()


def test_flat_and_disjoint_sets_are_empty():
    flat = Polytope.from_box([0.0, -1.0], [0.0, 1.0])  # a segment: not full-dimensional
    assert flat.is_empty()
    left, right = Polytope.from_box([0, 0], [1, 1]), Polytope.from_box([2, 0], [3, 1])
    assert (left & right).is_empty()
    assert (left - Box.symmetric([0.6, 0.1])).is_empty()
    assert Polytope.empty(3).is_empty()
    const = Polytope.from_halfspaces([[0.0, 0.0]], [-1.0])  # 0 <= -1
    assert const.is_empty()


def test_known_example():
    """A worked example: the unit square, its sum with a box, its image and its projection."""
    sq = Polytope.from_box([0, 0], [1, 1])
    S = sq + Box.symmetric([0.5, 0.25])
    assert same_point_sets(S.vertices(), [[-0.5, -0.25], [1.5, -0.25], [1.5, 1.25], [-0.5, 1.25]])
    R = np.array([[0.0, -1.0], [1.0, 0.0]])  # rotation by 90 degrees
    assert same_point_sets((R @ sq).vertices(), [[0, 0], [0, 1], [-1, 0], [-1, 1]])
    assert np.allclose((np.array([[1.0, 1.0]]) @ sq).bounding_box(), ([0.0], [2.0]))
    tri = Polytope.from_halfspaces([[-1, 0], [0, -1], [1, 1]], [0, 0, 1])
    assert np.allclose(tri.project([1]).bounding_box(), ([0.0], [1.0]))
    assert tri.support([1.0, 2.0])[0] == pytest.approx(2.0)


# error cases -----------------------------------------------------------------------------------

SQUARE = Polytope.from_box([-1, -1], [1, 1])
CUBE = Polytope.from_box([-1, -1, -1], [1, 1, 1])


@pytest.mark.parametrize("op, match", [
    (lambda: SQUARE & CUBE, r"R\^2 and R\^3"),
    (lambda: SQUARE <= CUBE, r"R\^2 and R\^3"),
    (lambda: SQUARE - Box.symmetric([0.1, 0.1, 0.1]), r"Pontryagin.*box in R\^3, set in R\^2"),
    (lambda: SQUARE + Box.symmetric([0.1]), r"Minkowski.*box in R\^1, set in R\^2"),
    (lambda: np.array([[1.0, 2.0], [2.0, 4.0]]) @ SQUARE, r"full row rank"),
    (lambda: np.array([[1.0, 2.0, 3.0]]) @ SQUARE, r"3 columns.*R\^2"),
    (lambda: SQUARE.preimage(np.eye(3)), r"3 rows.*R\^2"),
    (lambda: SQUARE.project([0, 0]), r"bad coordinate list"),
    (lambda: SQUARE.project([2]), r"bad coordinate list"),
    (lambda: Box.symmetric([1.0, -0.1]), r"half-widths"),
    (lambda: Box.symmetric([1.0, np.inf]), r"half-widths"),
    (lambda: Box.from_bounds([0.0, 1.0], [1.0, 0.0]), r"lo <= hi"),
    (lambda: Polytope.from_halfspaces(np.eye(2), [1.0]), r"2 rows but b has 1"),
    (lambda: Polytope.from_halfspaces(np.eye(2), [1.0, np.nan]), r"finite"),
])
def test_errors_are_polytope_errors_with_a_clear_message(op, match):
    with pytest.raises(PolytopeError, match=match):
        op()


@pytest.mark.parametrize("A, b, ray", [
    ([[1.0, 0.0]], [1.0], [-1.0, 0.0]),                                  # one halfspace
    ([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], [1.0, 1.0, 1.0], [0.0, -1.0]),  # a half-strip
    ([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, -1, 0]], [1, 1, 1, 1], [0, 0, -1]),  # an infinite prism
])
def test_vertices_of_an_unbounded_set(A, b, ray):
    P = Polytope.from_halfspaces(A, b)
    assert not P.is_empty() and not P.is_bounded()
    with pytest.raises(PolytopeError, match="unbounded"):
        P.vertices()
    # the support function is still defined: +inf along a recession direction, finite elsewhere
    assert P.support(ray)[0] == np.inf
    assert P.support(A[0])[0] == pytest.approx(b[0] / np.linalg.norm(A[0]))


def test_pontryagin_and_minkowski_reject_polytopes():
    with pytest.raises(TypeError):
        SQUARE - SQUARE
    with pytest.raises(TypeError):
        SQUARE + SQUARE


# stored qhull results, work limits and the reduction fallbacks ---------------------------------

def with_redundant_rows(case: Case, k: int = 12) -> Polytope:
    """The case's set with k redundant rows added (random halfspaces pushed out past the set)."""
    D = case.rng.normal(size=(k, case.n))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    far = np.array([np.max(case.V @ d) for d in D]) + case.rng.uniform(0.01, 1.0, size=k)
    return Polytope.from_halfspaces(np.vstack([case.A, D]), np.concatenate([case.b, far]))


def same_set(P: Polytope, Q: Polytope, tol=1e-7) -> bool:
    return bool(P <= Polytope(Q.A, Q.b + tol) and Q <= Polytope(P.A, P.b + tol))


@PROPS
@given(cases())
def test_reduced_polytope_answers_without_new_lps_or_qhull(case):
    """reduce() keeps qhull's vertices and the interior point: vertices, support, is_empty and a
    second reduce need neither a Chebyshev LP nor another qhull call."""
    R = with_redundant_rows(case).reduce()
    D = directions(case.rng, case.n)
    with pytest.MonkeyPatch.context() as mp:
        def boom(*a, **k):
            raise AssertionError("no LP or qhull call expected")
        mp.setattr(pm, "chebyshev", boom)
        mp.setattr(pm, "HalfspaceIntersection", boom)
        mp.setattr(pm, "linprog", boom)
        assert not R.is_empty() and R.is_bounded()
        assert same_point_sets(R.vertices(), case.V)
        assert R.reduce() is R
        sup = R.support(D)
        c, r = R.interior_point()
        assert r > 0 and R.margin(c)[0] == pytest.approx(r)
    assert np.allclose(sup, [lp_support(case.A, case.b, d) for d in D], atol=SUPPORT_TOL)


@PROPS
@given(cases())
def test_vertices_do_not_depend_on_how_the_set_was_computed(case):
    P = with_redundant_rows(case)
    perm = case.rng.permutation(P.n_rows)
    Q = Polytope.from_halfspaces(P.A[perm], P.b[perm])
    V1, V2 = P.reduce().vertices(), Q.reduce(interior_hint=case.V.mean(axis=0)).vertices()
    assert V1.shape == V2.shape == unique_points(case.V).shape  # no repeated vertices
    assert np.allclose(V1, V2, atol=1e-9)                       # and in the same order


def test_fourier_motzkin_checks_rows_and_bytes_before_building():
    A = np.vstack([np.c_[np.ones(30), np.eye(30)[:, :2]], np.c_[-np.ones(40), np.eye(40)[:, :2]], [[0, 1, 0]]])
    b = np.ones(A.shape[0])
    with pytest.raises(LimitExceeded, match=r"30 x 40 row pairs \+ 1 rows.*1,201 exceeds max_rows = 1,200") as exc:
        fourier_motzkin(A, b, 0, WorkLimits(max_rows=1200))
    assert exc.value.limit == "max_rows" and exc.value.value == 1201 and exc.value.bound == 1200
    with pytest.raises(LimitExceeded, match="max_bytes = 1,000 bytes"):
        fourier_motzkin(A, b, 0, WorkLimits(max_bytes=1000))
    assert fourier_motzkin(A, b, 0, WorkLimits(max_rows=1201))[0].shape == (1201, 2)


def test_time_limit_is_checked_between_steps():
    P = Polytope.from_box(-np.ones(4), np.ones(4))
    late = WorkLimits(max_seconds=0.5, start=time.perf_counter() - 1.0)
    with pytest.raises(LimitExceeded, match="max_seconds = 0.5 s") as exc:
        P.project([0, 1], limits=late)
    assert exc.value.limit == "max_seconds" and isinstance(exc.value, PolytopeError)


@PROPS
@given(cases(), st.sampled_from(["joggled", "chunked", "lp"]))
def test_reduction_fallbacks_give_the_same_set(case, path):
    """qhull failing on large row sets ("wide merge"): joggled input, chunks, then bounded LPs."""
    P = with_redundant_rows(case, 16)
    ref = P.reduce()
    real = pm._qhull_facets
    # joggled: the plain options fail on the large input only; chunked: every option fails on it
    fail_above = {"joggled": ref.n_rows, "chunked": P.n_rows - 1, "lp": -1}[path]

    def flaky(A, b, c, options):
        if A.shape[0] > fail_above and (path != "joggled" or options != "QJ"):
            raise QhullError("QH6271 qhull topology error (simulated)")
        return real(A, b, c, options)

    used = []
    fallback = {"joggled": "_facets_joggled", "chunked": "_facets_chunked", "lp": "lp_reduce"}[path]
    spied = getattr(pm, fallback)

    def spy(*args, **kw):
        out = spied(*args, **kw)
        used.append(out is not None)
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pm, "_qhull_facets", flaky)
        mp.setattr(pm, fallback, spy)
        mp.setattr(pm, "QHULL_CHUNK", max(case.n + 2, P.n_rows // 3))
        R = Polytope.from_halfspaces(P.A, P.b).reduce()
        assert used and used[-1]  # that fallback ran and gave the answer
        assert R.n_rows == ref.n_rows and same_set(R, ref)
        if path == "lp":
            with pytest.raises(LimitExceeded, match="max_lp_rows"):
                Polytope.from_halfspaces(P.A, P.b).reduce(limits=WorkLimits(max_lp_rows=ref.n_rows - 1))
        else:
            assert same_point_sets(R.vertices(), case.V)


@PROPS
@given(cases(dims=st.integers(3, 4)), st.integers(1, 2))
def test_eliminate_with_outer_bounds_is_the_projection(case, k):
    """The pre-filter with a valid outer set (bounding box, hull of the projected vertices) only
    drops rows that cannot be facets: the same projection as without it."""
    P = with_redundant_rows(case)
    keep = case.n - k
    shadow = case.V[:, :keep]
    lo, hi = case.V.min(axis=0), case.V.max(axis=0)
    Q1 = eliminate(P, keep, outer_box=(lo - 0.1, hi + 0.1), outer_vertices=shadow)
    Q2 = P.project(list(range(keep)))
    D = directions(case.rng, keep)
    assert np.allclose(Q1.support(D), [np.max(shadow @ d) for d in D], atol=1e-7)
    assert same_set(Q1, Q2)
