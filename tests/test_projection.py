"""The pruned projection of the exact RCI set (issue 19) against plain Fourier-Motzkin.

Fourier-Motzkin elimination that combines only the pairs of facets meeting in a ridge
(controller_node/core/sets/hull.py ``adjacent_pairs``; the adjacency found at the vertices of the
set, or for the RCI step at the vertices of C ~ B_w o W_x) must give the same set as combining every
pair: compared as sets, by support functions along both row sets and random directions, on random
polytopes (general position and degenerate ones) and on RCI problems. A pruned step that misses a
pair must be caught by its check and redone. The certificate's DAQP path must agree with the HiGHS
one, and a qhull call forecast to overrun the time budget must be refused before it runs.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from helpers import random_cascade, random_cs
from scipy.spatial import ConvexHull

import controller_node.core.rci.certificate as certificate
import controller_node.core.rci.exact as exact
import controller_node.core.sets.hull as hull
import controller_node.core.sets.polytope as polytope
from controller_node.core.rci.certificate import certify_rci
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.result import CERT_TOL, BudgetExceeded, RCIBudget
from controller_node.core.rci.steps import lift, step_set, step_set_tagged, successor_pairs
from controller_node.core.sets.base import LimitExceeded, WorkLimits
from controller_node.core.sets.polytope import Polytope, eliminate

#: two ways of computing one set agree to this (support functions, unit rows)
SAME_TOL = 1e-9


def support_gap(P: Polytope, Q: Polytope, rng: np.random.Generator) -> float:
    """max |h_P(d) - h_Q(d)| over the rows of both and 50 random unit directions."""
    D = rng.normal(size=(50, P.dim))
    D = np.vstack([P.A, Q.A, D / np.linalg.norm(D, axis=1, keepdims=True)])
    return float(np.max(np.abs(P.support(D) - Q.support(D))))


def random_polytope(rng: np.random.Generator, d: int, kind: str) -> Polytope:
    """A reduced full-dimensional polytope in R^d: the hull of random points (general position),
    a box cut by a few halfspaces through its corners (degenerate vertices), or the hull of
    points of a small integer lattice (many coplanar points, degenerate facets)."""
    if kind == "points":
        pts = rng.normal(size=(rng.integers(d + 3, 40), d)) * rng.uniform(0.2, 3.0, d)
    elif kind == "lattice":
        grid = np.array(list(itertools.product(range(3), repeat=d)), float)
        pts = grid[rng.random(grid.shape[0]) < 0.6]
        pts = np.vstack([pts, np.eye(d) * 2, np.zeros((1, d))])
    else:  # a box whose corners are cut by halfspaces through other corners
        half = rng.uniform(0.5, 2.0, d)
        N = rng.choice([-1.0, 0.0, 1.0], size=(4, d))
        N[np.all(N == 0, axis=1), 0] = 1.0
        A = np.vstack([np.eye(d), -np.eye(d), N])
        b = np.concatenate([half, half, np.abs(N) @ half - half.min()])
        return Polytope.from_halfspaces(A, b).reduce()
    h = ConvexHull(pts)
    return Polytope.from_halfspaces(h.equations[:, :-1], -h.equations[:, -1]).reduce()


# elimination -----------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["points", "lattice", "cut-box"])
@pytest.mark.parametrize("seed", range(6))
def test_adjacent_pairs_give_the_fourier_motzkin_projection(monkeypatch, kind, seed):
    """Every step pruned by the vertex adjacency (adjacency_rows=0) against every pair."""
    rng = np.random.default_rng(seed)
    d = int(rng.integers(3, 6))
    k = int(rng.integers(1, d))
    P = random_polytope(rng, d, kind)
    z = P.interior_point()[0]
    plain = eliminate(P, k, interior_hint=z)
    steps = []
    pairs_of = hull.adjacent_pairs

    def spy(A, j, T, need, free=None, limits=WorkLimits()):
        out = pairs_of(A, j, T, need, free, limits)
        steps.append((out[0].size, hull.fm_rows(A, j) - int(np.sum(np.abs(A[:, j]) <= 1e-12))))
        return out

    monkeypatch.setattr(hull, "adjacent_pairs", spy)
    pruned = eliminate(P, k, interior_hint=z, adjacency_rows=0)
    assert support_gap(plain, pruned, rng) <= SAME_TOL * max(1.0, float(np.max(np.abs(P.vertices()))))
    assert pruned.n_rows <= plain.n_rows    # the plain one may keep weakly redundant rows
    assert len(steps) == d - k              # every step was pruned (each set's vertices known)
    kept, full = np.sum(steps, axis=0)
    assert kept <= full


def test_adjacent_pairs_prune_most_pairs_of_a_large_set():
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(400, 5))
    h = ConvexHull(pts / np.linalg.norm(pts, axis=1, keepdims=True))
    P = Polytope.from_halfspaces(h.equations[:, :-1], -h.equations[:, -1]).reduce()
    p, q = hull.adjacent_pairs(P.A, 4, hull.incidence(P.A, P.b, P.vertices()), 4)
    full = hull.fm_rows(P.A, 4)
    assert P.n_rows > 1000 and p.size < 0.05 * full
    # the pairs are in the order of the full elimination
    assert np.all(np.diff(p * P.n_rows + q) > 0)


def test_a_pruned_step_that_misses_pairs_is_caught_and_redone(caplog):
    rng = np.random.default_rng(3)
    P = random_polytope(rng, 4, "points")
    z = P.interior_point()[0]
    p, q = hull.adjacent_pairs(P.A, 3, hull.incidence(P.A, P.b, P.vertices()), 3)
    bad = (p[::3], q[::3])                                   # two thirds of the ridges dropped
    wrong = polytope._fm_step(P, 3, bad, z, None, None, WorkLimits())
    plain = eliminate(P, 3, interior_hint=z)
    assert support_gap(wrong, plain, rng) > 1e-3           # the dropped pairs were facets
    assert not polytope._is_projection(wrong, P, P.vertices(), WorkLimits())
    assert not polytope._is_projection(wrong, P, None, WorkLimits())   # the check without V too
    with caplog.at_level("INFO", logger="controller_node.core.sets.polytope"):
        redone = eliminate(P, 3, interior_hint=z, first_pairs=bad)
    assert "failed its check" in caplog.text
    assert support_gap(redone, plain, rng) <= SAME_TOL


def test_max_min_scalar_with_a_target_decides_each_row():
    rng = np.random.default_rng(0)
    alpha = rng.normal(size=40)
    beta = rng.normal(size=(300, 40)) + 1.5
    exact_t, _ = hull.max_min_scalar(beta, alpha)
    for target in (-0.5, 0.0, 0.3):
        t, d = hull.max_min_scalar(beta, alpha, target=target)
        assert np.array_equal(t >= target, exact_t >= target)
        assert np.all(t <= exact_t + 1e-12)
        # t is the slack at the witness d (a lower bound wherever the row stopped early)
        assert np.allclose(np.min(beta - alpha[None, :] * d[:, None], axis=1), t, atol=1e-12)


# the RCI step ----------------------------------------------------------------------------------

#: (n_p, m, unstable, seed) of tests/helpers.py random_cs; the last two have sets of ~300 facets
RCI_CASES = [(2, 1, True, 0), (3, 1, False, 1), (2, 2, True, 0), (2, 2, True, 3), (2, 2, True, 4),
             (3, 2, True, 7)]


def test_step_set_tagged_is_step_set_with_the_successor_rows_named():
    cs = random_cs(4, 2, 2, True)[0]
    C = maximal_rci(cs, progress=False).C
    W = cs.W_x
    L, tags = step_set_tagged(cs, C, W)
    L0 = step_set(cs, C, W)
    assert np.array_equal(L.A, L0.A) and np.array_equal(L.b, L0.b)
    A_l, _ = lift(cs, C, W)
    succ = A_l[cs.K.n_rows:]
    succ = succ / np.linalg.norm(succ, axis=1, keepdims=True)
    named = np.flatnonzero(tags >= 0)
    assert named.size > 0.9 * C.n_rows
    assert np.allclose(L.A[named], succ[tags[named]], atol=1e-9)


@pytest.mark.parametrize("n_p, m, unstable, seed", RCI_CASES)
def test_successor_pairs_give_the_projection_of_the_rci_step(n_p, m, unstable, seed):
    """C_{i+1} = proj_x L_i with the first step pruned by the adjacency of C_i ~ B_w o W_x (and,
    for two inputs, the second by the vertices of the intermediate set): the same set as plain
    Fourier-Motzkin, from fewer pairs."""
    cs = random_cs(seed, n_p, m, unstable)[0]
    C = maximal_rci(cs, progress=False).C
    rng = np.random.default_rng(seed)
    for S in (C, Polytope(C.A, C.b * 1.05).reduce()):   # the fixed point, and a set that is not one
        L, tags = step_set_tagged(cs, S, cs.W_x)
        z, _ = L.chebyshev()
        pairs = successor_pairs(cs, S, cs.W_x, L, tags, z)
        assert pairs is not None
        assert pairs[0].size < hull.fm_rows(L.A, L.dim - 1)
        plain = eliminate(L, cs.model.n, interior_hint=z)
        pruned = eliminate(L, cs.model.n, interior_hint=z, first_pairs=pairs, adjacency_rows=0)
        assert support_gap(plain, pruned, rng) <= SAME_TOL


@pytest.mark.parametrize("n_p, m, unstable, seed", RCI_CASES)
def test_maximal_rci_with_pruned_projections_is_the_same_set(monkeypatch, n_p, m, unstable, seed):
    cs = random_cs(seed, n_p, m, unstable)[0]
    monkeypatch.setattr(exact, "ADJACENCY_ROWS", None)
    plain = maximal_rci(cs, progress=False)
    monkeypatch.setattr(exact, "ADJACENCY_ROWS", (0, 0))    # every step pruned
    pruned = maximal_rci(cs, progress=False)
    assert pruned.certified and pruned.margin >= -CERT_TOL
    assert pruned.iterations == plain.iterations and pruned.C.n_rows == plain.C.n_rows
    assert support_gap(plain.C, pruned.C, np.random.default_rng(seed)) <= SAME_TOL


def test_pruning_finishes_where_fourier_motzkin_exceeds_its_row_budget(monkeypatch):
    """random_cs(4, 2, 2): Fourier-Motzkin builds up to 22,503 rows a step; within 5,000 rows only
    the pruned projection gets through, to the set that plain Fourier-Motzkin finds without that
    limit."""
    cs = random_cs(4, 2, 2, True)[0]
    small = RCIBudget(max_rows=5_000)
    monkeypatch.setattr(exact, "ADJACENCY_ROWS", None)
    reference = maximal_rci(cs, progress=False)
    with pytest.raises(BudgetExceeded) as exc:
        maximal_rci(cs, progress=False, budget=small)
    assert exc.value.limit == "max_rows"
    monkeypatch.setattr(exact, "ADJACENCY_ROWS", (2_000, 2_000))
    res = maximal_rci(cs, progress=False, budget=small)
    assert res.certified and res.C.n_rows == reference.C.n_rows == 298
    assert support_gap(reference.C, res.C, np.random.default_rng(0)) <= SAME_TOL


# the certificate -------------------------------------------------------------------------------

@pytest.mark.parametrize("seed, n_p", [(4, 2), (7, 3)])
def test_certificate_daqp_agrees_with_highs(monkeypatch, seed, n_p):
    """Two inputs: the DAQP path (HiGHS only where its witness is weak) against HiGHS alone, on
    the maximal set and on a set 0.02 larger that is not invariant."""
    cs = random_cs(seed, n_p, 2, True)[0]
    C = maximal_rci(cs, progress=False).C
    bigger = Polytope(C.A, C.b + 0.02)
    highs_lp = certificate._max_min_lp
    lp_vertices = []

    def counted(beta, Gu):
        lp_vertices.append(beta.shape[0])
        return highs_lp(beta, Gu)

    monkeypatch.setattr(certificate, "_max_min_lp", counted)
    daqp_margin = certify_rci(cs, C)
    assert sum(lp_vertices) < 0.2 * C.vertices().shape[0]   # HiGHS for a few weak vertices at most
    daqp_big = certify_rci(cs, bigger)
    monkeypatch.setattr(certificate, "_max_min_daqp", lambda beta, Gu: np.full(beta.shape[0], -np.inf))
    highs_margin, highs_big = certify_rci(cs, C), certify_rci(cs, bigger)
    assert daqp_margin >= -CERT_TOL and highs_margin >= -CERT_TOL
    assert abs(daqp_margin - highs_margin) <= 1e-10
    assert daqp_big < -1e-3 and abs(daqp_big - highs_big) <= 1e-8


# time budget -----------------------------------------------------------------------------------

def test_a_qhull_call_forecast_to_overrun_is_refused_before_it_runs():
    rng = np.random.default_rng(1)
    P = random_polytope(rng, 5, "points")
    A, b = P.A, P.b
    c = P.interior_point()
    limits = WorkLimits(max_seconds=1.0, start=time.perf_counter())
    hull._QHULL_RATES[limits] = {5: 10.0}              # as if a call had taken 10 s per row^1.5
    with pytest.raises(LimitExceeded, match="forecast") as exc:
        hull.qhull_reduce(A, b, c, limits)
    assert exc.value.limit == "max_seconds"     # refused by the forecast, before any qhull call
    assert hull.qhull_reduce(A, b, c, WorkLimits()) is not None     # no time limit: no forecast
    other = WorkLimits(max_seconds=1.0, start=time.perf_counter() + 1e-6)
    assert hull.qhull_reduce(A, b, c, other) is not None            # another computation's rates


def test_a_hard_cascade_stops_on_its_time_budget():
    """random_cs(1, 2, 2): the exact set needs about 15 s here; a 2 s budget ends in BudgetExceeded
    naming the time limit (how close to the budget it stops is measured in make bench, witness
    section, not asserted here: no timing bound in a test)."""
    cs = random_cs(1, 2, 2, True)[0]
    with pytest.raises(BudgetExceeded) as exc:
        maximal_rci(cs, progress=False, budget=RCIBudget(max_seconds=2.0))
    assert exc.value.limit in ("max_seconds", "max_facets", "max_rows")


def test_random_cascade_helper_still_certifies_with_pruning():
    """tests/helpers.py random_cascade (the other generator) through the default thresholds."""
    cs = random_cascade(2, 2, 2, True)
    res = maximal_rci(cs, progress=False)
    assert res.certified and res.margin >= -CERT_TOL
