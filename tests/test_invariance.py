"""The maximal RCI set C: robustly invariant for the declared W, inside the constraints, maximal
enough (it is the fixed point), empty when the contract cannot be met; Theorem 1 in simulation.
Random SISO and MIMO cascades checked by the test's own LPs; the raised outcomes (not converged,
not certified, budget exceeded, unbounded) and a C bounded only through the dynamics."""

from __future__ import annotations

import itertools
import logging

import numpy as np
import pytest
from helpers import ACTUATOR, CASE, random_cascade
from scipy.optimize import linprog

import controller_node.core.rci.exact as exact
import controller_node.core.rci.steps as inv
from actuator_node.core.error_sets import error_sets
from actuator_node.files import load_actuator
from actuator_node.sim.bench import Bench, load_plant_truth
from controller_node.core.constraints import Limits, build_constraints, constraint_set
from controller_node.core.model import Plant
from controller_node.core.mpc.terminal import terminal_ingredients
from controller_node.core.rci.certificate import certify_rci
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.result import (
    CERT_TOL,
    BudgetExceeded,
    NotCertified,
    NotConverged,
    RCIBudget,
    RCIError,
    Unbounded,
)
from controller_node.core.rci.steps import admissible_inputs, input_interval
from controller_node.core.sets.base import PolytopeError
from controller_node.core.sets.hull import max_min_scalar
from controller_node.core.sets.polytope import Box, Polytope, eliminate
from controller_node.design.case import load_case

case = load_case(CASE)
act = load_actuator(ACTUATOR)
model = case.plant.sampled(case.ts).incremental()


def design(du_deg: float, robust: bool = True):
    du = np.array([np.deg2rad(du_deg)])
    e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
    wx, wu = (e.W_x, e.W_u) if robust else (None, None)
    cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du, wx, wu)
    return cs, maximal_rci(cs, progress=False)


def sample_points(C: Polytope, rng, k: int = 200) -> np.ndarray:
    V = C.vertices()
    lam = rng.dirichlet(np.ones(V.shape[0]) * 0.3, size=k)
    return np.vstack([V, lam @ V])


def robust_step_exists(cs, C, x) -> bool:
    """LP: exists du with (x, du) in K and A x + B du + B_w w in C for every VERTEX w of W_x
    (independent of the support-function shortcut used in the library)."""
    mdl = cs.model
    n = mdl.n
    Kx, Ku = cs.K.A[:, :n], cs.K.A[:, n:]
    rows, rhs = [Ku], [cs.K.b - Kx @ x]
    for signs in itertools.product((-1.0, 1.0), repeat=cs.W_x.dim):
        w = np.array(signs) * cs.W_x.half
        rows.append(C.A @ mdl.B)
        rhs.append(C.b - C.A @ (mdl.A @ x + mdl.B_w @ w))
    res = linprog(np.zeros(mdl.m), A_ub=np.vstack(rows), b_ub=np.concatenate(rhs) + 1e-10,
                  bounds=[(None, None)] * mdl.m, method="highs")
    return res.status == 0


@pytest.mark.parametrize("du_deg", [0.1, 0.3, 0.5])
def test_rci_is_robustly_invariant(du_deg):
    cs, res = design(du_deg)
    assert not res.empty and res.converged and res.certified
    rng = np.random.default_rng(1)
    pts = sample_points(res.C, rng)
    assert all(robust_step_exists(cs, res.C, x) for x in pts)


def test_rci_inside_constraints():
    cs, res = design(0.3)
    V = res.C.vertices()
    n_p = case.plant.n
    sp = case.plant
    y = V[:, :n_p] @ sp.C.T + V[:, n_p:] @ sp.D.T       # C_p x_m + D_p v
    tight = case.y_max - np.abs(sp.D) @ cs.W_u.half
    assert np.all(np.abs(y) <= tight + 1e-9)
    assert np.all(np.abs(V[:, n_p:]) <= case.u_max - cs.W_u.half + 1e-9)


def test_rci_is_a_fixed_point_and_maximal():
    """One more backward step changes nothing, and points just outside C have no robust step."""
    cs, res = design(0.3)
    C = res.C
    rng = np.random.default_rng(2)
    c, _ = C.chebyshev()
    outside = 0
    for _ in range(40):
        d = rng.normal(size=C.dim)
        d /= np.linalg.norm(d)
        # walk from the centre along d to just beyond the boundary
        lo, hi = 0.0, 10.0
        for _ in range(60):
            mid = (lo + hi) / 2
            (lo, hi) = (mid, hi) if C.contains(c + mid * d, tol=0) else (lo, mid)
        x_out = c + hi * d * (1 + 1e-3) + d * 1e-6
        outside += not robust_step_exists(cs, C, x_out) or not _in_K_projection(cs, x_out)
    assert outside == 40


def _in_K_projection(cs, x) -> bool:
    n = cs.model.n
    res = linprog(np.zeros(cs.model.m), A_ub=cs.K.A[:, n:], b_ub=cs.K.b - cs.K.A[:, :n] @ x,
                  bounds=[(None, None)] * cs.model.m, method="highs")
    return res.status == 0


def test_certificate_detects_a_non_invariant_set():
    cs, res = design(0.3)
    bigger = Polytope(res.C.A, res.C.b + 0.05)
    assert certify_rci(cs, bigger) < 0


def test_empty_when_error_sets_too_large():
    du = np.array([np.deg2rad(0.3)])
    cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du, [0.3, 0.3], [0.001])
    res = maximal_rci(cs, progress=False)
    assert res.empty and not res.certified


def test_unbounded_constraints_rejected():
    # without output constraints on the yaw rate and v_y nothing bounds x_m
    du = np.array([0.01])
    sp = case.plant
    free = Plant.from_matrices(sp.A, sp.B, [[0.0, 0.0]], [[1.0]])  # only the steering angle
    m2 = free.sampled(case.ts).incremental()
    cs = build_constraints(m2, [1.0], [-0.5], [0.5], du)
    with pytest.raises(PolytopeError, match="bound") as exc:
        maximal_rci(cs, progress=False)
    assert isinstance(exc.value, Unbounded) and exc.value.code == "UNBOUNDED"
    assert "x_m[0]" in str(exc.value) and "x_m[1]" in str(exc.value) and "v[0]" not in str(exc.value)


def test_equilibria_shrink_as_du_max_grows():
    e = model.equilibrium(case.ref_index, 1.0)
    eq = [design(d)[1].C.max_along(e) for d in (0.1, 0.2, 0.3, 0.4, 0.5)]
    assert all(a > b for a, b in zip(eq, eq[1:]))
    nominal = (design(0.3, robust=False)[1].C).max_along(e)
    assert nominal > eq[0]
    # case-study.md: about 0.275 (0.1 deg) ... 0.245 (0.5 deg), 0.285 without error sets
    assert eq[0] == pytest.approx(0.275, rel=0.02)
    assert eq[-1] == pytest.approx(0.245, rel=0.02)
    assert nominal == pytest.approx(0.285, rel=0.02)


def test_admissible_interval_matches_lifted_set():
    cs, res = design(0.3)
    L = admissible_inputs(cs, res.C)
    rng = np.random.default_rng(3)
    for x in sample_points(res.C, rng, 50):
        lo, hi = input_interval(L, x, model.n)
        assert lo <= hi + 1e-12
        assert robust_step_exists(cs, res.C, x)
        for du in (lo, hi, 0.5 * (lo + hi)):
            assert L.contains(np.r_[x, du], tol=1e-9)
        assert not L.contains(np.r_[x, hi + 1e-6], tol=0) and not L.contains(np.r_[x, lo - 1e-6], tol=0)


def test_theorem1_random_admissible_inputs_never_violate():
    """Any Delta u in C_Delta_u(x) at every step keeps the TRUE cascade inside its constraints."""
    cs, res = design(0.5)
    L = admissible_inputs(cs, res.C)
    rng = np.random.default_rng(4)
    plant = load_plant_truth(CASE)
    for trial in range(3):
        bench = Bench(plant, act, case.ts, substeps=1)
        v = np.zeros(1)
        for k in range(150):
            x = np.r_[bench.x_p, v]
            assert res.C.contains(x, tol=1e-9), f"left C at step {k}"
            lo, hi = input_interval(L, x, model.n)
            # extremes most of the time: the worst case for the actuator's error
            du = rng.choice([lo, hi]) if rng.random() < 0.8 else rng.uniform(lo, hi)
            u = v + du
            out = bench.apply(u)
            assert np.all(np.abs(out["y_p"]) <= case.y_max * (1 + 1e-9))
            assert np.all(np.abs(out["u_p"]) <= case.u_max * (1 + 1e-9))
            v = u


def test_terminal_ingredients_remark1():
    cs, res = design(0.3)
    ti = terminal_ingredients(cs, res.C, case.Q, case.R)
    mdl = cs.model
    A_cl = mdl.A - mdl.B @ ti.K
    V = ti.X_N.vertices()
    # item 2: X_N positively invariant under the terminal controller
    assert np.all(ti.X_N.margin(V @ A_cl.T) >= -1e-9)
    # item 1: the terminal controller is admissible on X_N
    L = admissible_inputs(cs, res.C)
    for x in V:
        assert L.contains(np.r_[x, -ti.K @ x], tol=1e-9)
    # item 3: Lyapunov decrease with equality for the LQR pair
    Q = np.diag(case.Q)
    R = np.diag(case.R)
    for x in V:
        du = -ti.K @ x
        xn = A_cl @ x
        assert x @ ti.P @ x - xn @ ti.P @ xn >= x @ Q @ x + du @ R @ du - 1e-9
    assert ti.X_N <= res.C
    assert ti.N_required is None or ti.N_required >= 1


# --- random cascades, checked by the test's own LPs ---------------------------------------------

def lp_margin(cs, C, x) -> float:
    """max over Delta u of the smallest slack of (x, Delta u) in K and A x + B Delta u + B_w w in C
    for every VERTEX w of W_x: one LP (the certificate's quantity, computed independently)."""
    mdl = cs.model
    n = mdl.n
    rows, rhs = [cs.K.A[:, n:]], [cs.K.b - cs.K.A[:, :n] @ x]
    for signs in itertools.product((-1.0, 1.0), repeat=cs.W_x.dim):
        w = np.array(signs) * cs.W_x.half
        rows.append(C.A @ mdl.B)
        rhs.append(C.b - C.A @ (mdl.A @ x + mdl.B_w @ w))
    G = np.vstack(rows)
    res = linprog(np.r_[np.zeros(mdl.m), -1.0], A_ub=np.hstack([G, np.ones((G.shape[0], 1))]),
                  b_ub=np.concatenate(rhs), bounds=[(None, None)] * (mdl.m + 1), method="highs")
    assert res.status == 0, res.message
    return float(res.x[-1])


# (n_p, m, unstable, seed): each certifies in well under a second (seeds picked for small sets)
RANDOM_CASES = [(2, 1, False, 0), (3, 1, False, 0), (4, 1, False, 2), (2, 1, True, 0), (3, 1, True, 3),
                (2, 2, False, 1), (3, 2, False, 2), (2, 2, True, 3)]


@pytest.mark.parametrize("n_p, m, unstable, seed", RANDOM_CASES)
def test_random_cascades_are_certified_robustly_invariant_and_maximal(n_p, m, unstable, seed):
    cs = random_cascade(seed, n_p, m, unstable)
    res = maximal_rci(cs, progress=False)
    assert res.certified and res.method == "exact" and res.margin >= -CERT_TOL
    C = res.C
    V = C.vertices()
    # robust invariance at every vertex, for every vertex of W_x (convexity covers the rest)
    assert all(robust_step_exists(cs, C, x) for x in V)
    # the certificate's margin is the independent LP's, here and on a set that is not invariant
    assert res.margin == pytest.approx(min(lp_margin(cs, C, x) for x in V), abs=1e-8)
    bigger = Polytope(C.A, C.b + 0.02)
    Vb = bigger.vertices()
    lp_big = min(lp_margin(cs, bigger, x) for x in Vb)
    assert lp_big < 0 and certify_rci(cs, bigger) == pytest.approx(lp_big, abs=1e-8)
    # maximal: points just outside C have no robust step (or leave proj K)
    rng = np.random.default_rng(seed)
    c, _ = C.chebyshev()
    for d in rng.normal(size=(8, C.dim)):
        d /= np.linalg.norm(d)
        s = float(np.min((C.b - C.A @ c)[C.A @ d > 0] / (C.A @ d)[C.A @ d > 0]))  # to the boundary
        x_out = c + d * s * (1 + 1e-3)
        assert not robust_step_exists(cs, C, x_out) or not _in_K_projection(cs, x_out)


def test_not_converged_raises():
    cs, _ = design(0.3)
    with pytest.raises(NotConverged, match="did not converge in 1 iterations") as exc:
        maximal_rci(cs, max_iter=1, progress=False)
    assert exc.value.code == "NOT_CONVERGED" and isinstance(exc.value, RCIError)


def test_not_certified_raises_instead_of_returning(monkeypatch):
    cs, _ = design(0.3)
    monkeypatch.setattr(exact, "certify_rci", lambda cs, C, limits=None: -1e-3)
    with pytest.raises(NotCertified, match="margin -0.001") as exc:
        maximal_rci(cs, progress=False)
    assert exc.value.code == "NOT_CERTIFIED"


def test_not_certified_when_the_iteration_saw_a_smaller_w(monkeypatch):
    """The real certificate catches a set computed for half the declared W_x."""
    cs, _ = design(0.3)
    monkeypatch.setattr(exact, "_inflated", lambda box: Box(box.center, 0.5 * box.half))
    with pytest.raises(NotCertified):
        maximal_rci(cs, progress=False)


@pytest.mark.parametrize("budget, limit", [
    (RCIBudget(max_facets=5), "max_facets"),
    (RCIBudget(max_rows=20), "max_rows"),
    (RCIBudget(max_seconds=0.0), "max_seconds"),
    (RCIBudget(max_bytes=256), "max_bytes"),
])
def test_budget_exceeded_names_the_limit_and_the_numbers(budget, limit):
    cs, _ = design(0.3)
    with pytest.raises(BudgetExceeded, match=limit) as exc:
        maximal_rci(cs, progress=False, budget=budget)
    e = exc.value
    assert e.code == "BUDGET_EXCEEDED" and e.limit == limit and e.value > e.bound
    assert f"{getattr(budget, limit):,}" in str(e) or limit == "max_seconds"


def test_progress_lines_and_method(caplog):
    cs, _ = design(0.3)
    with caplog.at_level(logging.DEBUG, logger="controller_node.core.rci.exact"):
        res = maximal_rci(cs, progress=True)
    msgs = [r.getMessage() for r in caplog.records]
    assert sum(m.startswith("RCI iteration") for m in msgs) == res.iterations
    assert sum(m.startswith("RCI set:") for m in msgs) == 1
    assert res.method == "exact" and res.lps <= 2  # the interior point is carried, not re-solved


def _integrator_case():
    """position' = velocity, velocity' = -0.5 velocity + u; only the velocity is bounded."""
    A = np.array([[0.0, 1.0], [0.0, -0.5]])
    mdl = Plant.from_matrices(A, [[0.0], [1.0]], [[0.0, 1.0]], [[0.0]],
                              state_names=("position", "velocity")).sampled(0.2).incremental()
    lim = Limits.from_bounds(1, 2, 1, y_min=[-1.0], y_max=[1.0], u_min=[-1.0], u_max=[1.0])
    return constraint_set(mdl, lim, [0.2], W_x=[0.01, 0.01])


def test_unbounded_direction_is_named():
    with pytest.raises(Unbounded, match=r"\+x_m\[0\] \(position\), -x_m\[0\] \(position\)") as exc:
        maximal_rci(_integrator_case(), progress=False)
    assert "velocity" not in str(exc.value) and "x_min" in str(exc.value)


def test_bounded_only_through_the_dynamics():
    """y = x_1 only; x_2 drives x_1, so C is bounded in x_2 although C_0 = proj K is not."""
    A = np.array([[-1.0, 1.0], [0.0, -2.0]])
    def cs_for(x_bound):
        mdl = Plant.from_matrices(A, [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]]).sampled(0.2).incremental()
        lim = Limits.from_bounds(1, 2, 1, y_min=[-1.0], y_max=[1.0], u_min=[-1.0], u_max=[1.0],
                                 x_min=None if x_bound is None else [-x_bound] * 2,
                                 x_max=None if x_bound is None else [x_bound] * 2)
        return constraint_set(mdl, lim, [0.2], W_x=[0.01, 0.01])
    cs = cs_for(None)
    assert not eliminate(cs.K, 3).is_bounded()              # C_0 is unbounded
    res = maximal_rci(cs, progress=False)
    assert res.certified and res.C.is_bounded()
    V = res.C.vertices()
    assert np.abs(V[:, 1]).max() < 20.0                     # far inside the artificial box
    assert all(robust_step_exists(cs, res.C, x) for x in V)
    # the same set as with a generous explicit bound on the states
    ref = maximal_rci(cs_for(100.0), progress=False).C
    assert res.C <= Polytope(ref.A, ref.b + 1e-9) and ref <= Polytope(res.C.A, res.C.b + 1e-9)


def test_scalar_max_min_matches_an_lp():
    """The certificate's 1-D max-min (exact bracket search) against one LP per row of lines."""
    rng = np.random.default_rng(5)
    for trial in range(20):
        R = int(rng.integers(4, 40))
        alpha = rng.normal(size=R)
        alpha[rng.random(R) < 0.2] = 0.0                      # constant rows
        alpha[:2] = [1.0, -1.0]                                # a Delta U box: the max is finite
        alpha[2:4] = alpha[4:6] if R > 6 else alpha[2:4]       # repeated slopes
        beta = rng.normal(size=(7, R))
        t, d = max_min_scalar(beta, alpha)
        for v in range(beta.shape[0]):
            res = linprog([0.0, -1.0], A_ub=np.c_[alpha, np.ones(R)], b_ub=beta[v],
                          bounds=[(None, None)] * 2, method="highs")
            assert t[v] == pytest.approx(-res.fun, abs=1e-9)
            assert np.min(beta[v] - alpha * d[v]) == pytest.approx(t[v], abs=1e-12)  # d is a witness


def test_certificate_memory_is_chunked():
    """~1,000 facets and 165 vertices: the old (vertices, rows, rows) array alone was 310 MB (625 MB
    peak with its temporaries); the chunked certificate stays below 64 MB."""
    import tracemalloc

    from scipy.spatial import ConvexHull

    cs = random_cascade(0, 3, 1, False)
    pts = np.random.default_rng(1).normal(size=(165, 4))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    hull = ConvexHull(pts * np.array([0.3, 0.3, 0.3, 0.5]))
    C = Polytope.from_halfspaces(hull.equations[:, :-1], -hull.equations[:, -1]).reduce()
    assert C.n_rows > 900
    A_l, _ = inv.lift(cs, C, cs.W_x)
    a = A_l[:, cs.model.n]
    assert 8 * C.vertices().shape[0] * np.sum(a > 0) * np.sum(a < 0) > 300e6   # what the old one built
    tracemalloc.start()
    try:
        margin = certify_rci(cs, C)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64e6
    assert margin == pytest.approx(min(lp_margin(cs, C, x) for x in C.vertices()), abs=1e-8)
