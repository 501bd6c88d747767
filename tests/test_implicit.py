"""The implicit (lifted) RCI inner approximation: certified, inside the exact C, robustly invariant
by an LP of the test's own, safe in closed loop with TubeMPC, budget and emptiness reported."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from helpers import ACTUATOR, CASE, random_cs
from scipy.optimize import linprog

from actuator_node.core.error_sets import error_sets
from actuator_node.files import load_actuator
from controller_node.core.constraints import build_constraints
from controller_node.core.model import Plant
from controller_node.core.mpc.tube_mpc import TubeMPC
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.result import (
    CERT_TOL,
    BudgetExceeded,
    NotCertified,
    RCIBudget,
    RCIError,
    Unbounded,
)
from controller_node.core.rci.tube import implicit_rci
from controller_node.core.rci.tube_certificate import Certificate, certify_implicit
from controller_node.core.sets.lifted import LiftedSet, as_lifted
from controller_node.core.sets.lp import box_one_lp, box_pairs
from controller_node.core.sets.polytope import Polytope
from controller_node.design.case import load_case

case = load_case(CASE)
act = load_actuator(ACTUATOR)
model = case.plant.sampled(case.ts).incremental()
E_DIR = model.equilibrium(case.ref_index, 1.0)


@functools.lru_cache(maxsize=None)
def vehicle(du_deg: float):
    du = np.array([np.deg2rad(du_deg)])
    e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
    cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du, e.W_x, e.W_u)
    return cs, implicit_rci(cs, case.Q, case.R, progress=False)


@functools.lru_cache(maxsize=None)
def vehicle_exact(du_deg: float):
    return maximal_rci(vehicle(du_deg)[0], progress=False).C


# (seed, n_p, m, unstable): the exact C is computable for these in well under a second
EXACT_CASES = [(0, 2, 1, False), (0, 2, 1, True), (1, 3, 1, False), (0, 2, 2, False),
               (2, 2, 1, True), (0, 4, 1, False), (2, 1, 2, True), (1, 2, 3, False)]
# only the implicit set: unstable n = 6, 3 inputs, n_p = 5
IMPLICIT_CASES = [(0, 5, 1, True), (0, 4, 3, True), (0, 5, 2, False)]


@functools.lru_cache(maxsize=None)
def rand(seed, n_p, m, unstable):
    cs, Q, R, _ = random_cs(seed, n_p, m, unstable)
    return cs, Q, R, implicit_rci(cs, Q, R, progress=False)


def boundary_points(C: LiftedSet, k: int, seed: int) -> np.ndarray:
    """Maximisers of k random directions (points on the boundary of C)."""
    rng = np.random.default_rng(seed)
    D = rng.normal(size=(k, C.dim))
    return np.array([C.maximizer(d)[1] for d in D])


def sample_points(C: LiftedSet, k: int, seed: int) -> np.ndarray:
    """Boundary points and points between them and the interior point."""
    rng = np.random.default_rng(seed + 1)
    V = boundary_points(C, k, seed)
    xc, _ = C.interior_point()
    lam = rng.uniform(0.0, 1.0, size=(k, 1))
    return np.vstack([V, xc + lam * (V - xc)])


def robust_step_exists(cs, C: LiftedSet, x) -> bool:
    """The test's own LP: exists Delta u with (x, Delta u) in K and, for EVERY vertex w of W_x, a
    z_w with A_x (A x + B du + B_w w) + A_z z_w <= b (one z per vertex; no support functions)."""
    mdl = cs.model
    n, m = mdl.n, mdl.m
    Ax, Az, b = C.lifted()
    nz = Az.shape[1]
    verts = [np.array(s) * cs.W_x.half for s in itertools.product((-1.0, 1.0), repeat=cs.W_x.dim)]
    nv = len(verts)
    blocks = [sp.hstack([sp.csr_matrix(cs.K.A[:, n:]), sp.csr_matrix((cs.K.n_rows, nv * nz))])]
    rhs = [cs.K.b - cs.K.A[:, :n] @ x]
    for i, w in enumerate(verts):
        left = sp.csr_matrix(Ax @ mdl.B)
        zpart = sp.hstack([sp.csr_matrix((Ax.shape[0], i * nz)), sp.csr_matrix(Az),
                           sp.csr_matrix((Ax.shape[0], (nv - 1 - i) * nz))])
        blocks.append(sp.hstack([left, zpart]))
        rhs.append(b - Ax @ (mdl.A @ x + mdl.B_w @ w))
    res = linprog(np.zeros(m + nv * nz), A_ub=sp.vstack(blocks).tocsr(), b_ub=np.concatenate(rhs) + 1e-9,
                  bounds=[(None, None)] * (m + nv * nz), method="highs")
    return res.status == 0


# --- certified, inside the exact set ------------------------------------------------------------

@pytest.mark.parametrize("du_deg", [0.1, 0.3, 0.5])
def test_vehicle_certified_and_inside_exact(du_deg):
    cs, res = vehicle(du_deg)
    assert res.method == "implicit" and isinstance(res.C, LiftedSet)
    assert res.certified and res.margin >= -CERT_TOL
    assert res.iterations == res.C.policy.horizon and res.C.n_lifted == res.iterations * model.m
    # history: the lifted rows of each horizon tried by the search, the chosen one among them
    assert getattr(res, "lps", 1) > 0 and res.C.policy.rows_unpruned in res.history
    C_ex = vehicle_exact(du_deg)
    for x in boundary_points(res.C, 40, seed=int(du_deg * 10)):
        assert C_ex.contains(x, tol=1e-7)
    # the reachable yaw-rate equilibria: never more than the exact set, and here within 1 %
    eq_im, eq_ex = res.C.max_along(E_DIR), C_ex.max_along(E_DIR)
    assert eq_im <= eq_ex + 1e-9
    assert eq_im >= 0.99 * eq_ex


@pytest.mark.parametrize("seed,n_p,m,unstable", EXACT_CASES)
def test_random_inside_exact(seed, n_p, m, unstable):
    cs, _, _, res = rand(seed, n_p, m, unstable)
    assert res.certified, res.note
    try:
        C_ex = maximal_rci(cs, progress=False).C
    except RCIError as exc:   # the exact method's own limits are not under test here
        pytest.skip(f"exact method: {type(exc).__name__}: {exc}")
    for x in boundary_points(res.C, 30, seed):
        assert C_ex.contains(x, tol=1e-7)


@pytest.mark.parametrize("seed,n_p,m,unstable", IMPLICIT_CASES)
def test_random_larger_certified(seed, n_p, m, unstable):
    cs, _, _, res = rand(seed, n_p, m, unstable)
    assert res.certified and not res.empty, res.note
    cert = certify_implicit(cs, res.C)
    assert cert.margin >= -CERT_TOL and cert.rows == cs.K.n_rows + res.C.n_rows


# --- robust invariance by an independent LP -----------------------------------------------------

@pytest.mark.parametrize("which", ["vehicle", (1, 2, 2, True), (0, 3, 1, False), (0, 2, 1, True)])
def test_robust_step_exists_at_sampled_points(which):
    if which == "vehicle":
        cs, res = vehicle(0.3)
    else:
        if which == (0, 3, 1, False):
            cs, Q, R, _ = random_cs(0, 3, 1, False)
            res = implicit_rci(cs, Q, R, progress=False)
        else:
            cs, _, _, res = rand(*which)
    pts = sample_points(res.C, 12, seed=3)
    assert all(robust_step_exists(cs, res.C, x) for x in pts)


def test_certificate_detects_a_non_invariant_set():
    cs, res = vehicle(0.3)
    C = res.C
    bigger = LiftedSet(C.A_x, C.A_z, C.b + 0.02, C.policy)
    assert certify_implicit(cs, bigger).margin < -CERT_TOL
    # a different policy gain does not keep the set invariant either
    pol = C.policy
    from dataclasses import replace

    wrong = LiftedSet(C.A_x, C.A_z, C.b, replace(pol, gain=0.5 * pol.gain))
    assert certify_implicit(cs, wrong).margin < -CERT_TOL


def test_not_certified_is_raised_when_the_certificate_fails(monkeypatch):
    import controller_node.core.rci.tube as tube

    cs, _ = vehicle(0.3)
    bad = Certificate(-1e-3, "forced", 0, 0, 0, 0.0)
    monkeypatch.setattr(tube, "certify_implicit", lambda *a, **k: bad)
    with pytest.raises(NotCertified, match="margin"):
        tube.implicit_rci(cs, case.Q, case.R, horizon=4, progress=False)


# --- closed loop --------------------------------------------------------------------------------

def _closed_loop(cs, res, Q, R, steps, seed, N=None, ref=None):
    mdl = cs.model
    mpc = TubeMPC(cs, res, Q, R, N=N)
    rng = np.random.default_rng(seed)
    C = res.C
    x = boundary_points(C, 1, seed)[0]           # start on the boundary: the hardest place
    half = cs.W_x.half
    for k in range(steps):
        x_e = np.zeros(mdl.n) if ref is None else ref(k)
        st = mpc.solve(x, x_e)
        assert st.solved and st.in_C, f"step {k}: {st.status}"
        assert np.all(np.abs(st.du) <= cs.du_max)
        assert cs.K.contains(np.r_[x, st.du], tol=1e-7), f"step {k}: (x, du) not in K"
        # worst-case-ish: a vertex of W_x most of the time, uniform otherwise
        w = rng.choice([-1.0, 1.0], size=half.shape) * half if rng.random() < 0.8 else rng.uniform(-half, half)
        x = mdl.A @ x + mdl.B @ st.du + mdl.B_w @ w
        assert C.contains(x, tol=1e-7), f"left C at step {k}"


def test_closed_loop_vehicle_tracks_and_stays_in_C():
    cs, res = vehicle(0.5)
    r_max = res.C.max_along(E_DIR)
    refs = [0.0, 0.5 * r_max, 0.99 * r_max, -0.7 * r_max]
    _closed_loop(cs, res, case.Q, case.R, 80, seed=5, N=case.horizon,
                 ref=lambda k: refs[(k // 20) % 4] * E_DIR)


@pytest.mark.parametrize("which", [(1, 2, 2, True), (0, 4, 3, True)])
def test_closed_loop_random_mimo_unstable(which):
    cs, Q, R, res = rand(*which)
    _closed_loop(cs, res, Q, R, 60, seed=7)


def test_policy_alone_keeps_the_state_in_C():
    """Without the MPC: Delta u = F x + c_0 with c from the LP lift of x, worst-case w."""
    cs, _, _, res = rand(0, 2, 1, True)
    mdl, C, pol = cs.model, res.C, res.C.policy
    rng = np.random.default_rng(11)
    x = boundary_points(C, 1, 2)[0]
    for k in range(100):
        z = C.lift(x)
        assert z is not None, f"left C at step {k}"
        du = pol.gain @ x + z[: mdl.m]
        assert cs.K.contains(np.r_[x, du], tol=1e-8)
        w = rng.choice([-1.0, 1.0], size=cs.W_x.dim) * cs.W_x.half
        x = mdl.A @ x + mdl.B @ du + mdl.B_w @ w


# --- TubeMPC ------------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=["daqp", "piqp"])
def tube_mpc(request):
    cs, res = vehicle(0.3)
    return cs, res, TubeMPC(cs, res, case.Q, case.R, N=case.horizon, solver=request.param)


def test_tube_mpc_interface(tube_mpc):
    cs, res, mpc = tube_mpc
    assert (mpc.n, mpc.m) == (model.n, model.m)
    assert mpc.N == max(case.horizon, res.iterations)
    assert mpc.C is res.C and mpc.rows == res.C.n_rows and mpc.rows_full >= mpc.rows
    np.testing.assert_array_equal(mpc.du_max, cs.du_max)
    xc, _ = res.C.interior_point()
    st = mpc.solve(xc, 0.1 * E_DIR)
    assert st.solved and st.in_C
    assert st.status == {"daqp": "DAQP_EXIT_OPTIMAL", "piqp": "PIQP_SOLVED"}[mpc.solver]
    assert st.plan.shape == (mpc.N, model.m) and st.du.shape == (model.m,)
    with pytest.raises(ValueError, match="shape"):
        mpc.solve(xc[:2], E_DIR)
    with pytest.raises(ValueError, match="NaN"):
        mpc.solve(np.full(3, np.nan), E_DIR)
    with pytest.raises(ValueError, match="N must"):
        TubeMPC(cs, res, case.Q, case.R, N=0)
    with pytest.raises(ValueError, match="solver"):
        TubeMPC(cs, res, case.Q, case.R, solver="osqp")
    assert TubeMPC(cs, res, case.Q, case.R).solver == "daqp"


@pytest.mark.parametrize("which", ["vehicle", (1, 2, 2, True), (0, 4, 3, True)])
def test_tube_mpc_solvers_agree(which):
    """DAQP and PIQP give the same Delta u_0 (the optimum is unique: H > 0) inside C, and the same
    verdict outside it."""
    if which == "vehicle":
        cs, res = vehicle(0.3)
        Q, R, x_e, N = case.Q, case.R, 0.2 * E_DIR, case.horizon
    else:
        cs, Q, R, res = rand(*which)
        x_e, N = np.zeros(cs.model.n), None
    a, b = (TubeMPC(cs, res, Q, R, N=N, solver=s) for s in ("daqp", "piqp"))
    for x in sample_points(res.C, 10, seed=21):
        sa, sb = a.solve(x, x_e), b.solve(x, x_e)
        assert sa.solved and sb.solved and sa.in_C and sb.in_C
        np.testing.assert_allclose(sa.du, sb.du, atol=1e-7)
    xc, _ = res.C.interior_point()
    far = xc + 50.0 * (boundary_points(res.C, 1, 3)[0] - xc)
    assert not res.C.contains(far)
    sa, sb = a.solve(far, x_e), b.solve(far, x_e)
    assert not sa.solved and not sb.solved and not sa.in_C and not sb.in_C
    assert np.all(np.abs(sa.du) <= cs.du_max) and np.all(np.abs(sb.du) <= cs.du_max)


def test_tube_mpc_solves_everywhere_inside_C(tube_mpc):
    cs, res, mpc = tube_mpc
    for x in sample_points(res.C, 15, seed=9):
        st = mpc.solve(x, 0.2 * E_DIR)
        assert st.solved and st.in_C
        assert cs.K.contains(np.r_[x, st.du], tol=1e-7)


def test_tube_mpc_outside_C_soft_and_in_contract(tube_mpc):
    cs, res, mpc = tube_mpc
    far = np.array([0.0, 2.0, 0.0])
    assert not res.C.contains(far)
    st = mpc.solve(far, np.zeros(3))
    assert not st.solved and not st.in_C
    assert np.all(np.isfinite(st.du)) and np.all(np.abs(st.du) <= cs.du_max)


def test_tube_mpc_is_optimal_against_an_independent_solver(tube_mpc):
    """The QP rebuilt here from the cost of the nominal prediction (exact for a quadratic, by
    polarisation) and solved by a cold DAQP call gives the same cost as TubeMPC's answer (an
    independent formulation for either back end, and a different solver for PIQP)."""
    import daqp

    cs, res, mpc = tube_mpc
    mdl, C, pol = cs.model, res.C, res.C.policy
    Qm, Rm = np.diag(case.Q), np.diag(case.R)
    x = 0.6 * boundary_points(C, 1, 4)[0] + 0.4 * C.interior_point()[0]
    x_e = 0.15 * E_DIR
    Ax, Az, b = C.lifted()
    Nt, m = pol.horizon, mdl.m
    nz = Nt * m

    def cost(z):
        s, J = x.copy(), 0.0
        for h in range(mpc.N):
            c = z[h * m:(h + 1) * m] if h < Nt else pol.c_tail
            du = pol.gain @ s + c
            J += (s - x_e) @ Qm @ (s - x_e) + du @ Rm @ du
            s = mdl.A @ s + mdl.B @ du
        return J + (s - x_e) @ mpc.P @ (s - x_e)

    I = np.eye(nz)
    J0 = cost(np.zeros(nz))
    Jp = np.array([cost(I[i]) for i in range(nz)])
    Jm = np.array([cost(-I[i]) for i in range(nz)])
    g = (Jp - Jm) / 2
    Hm = np.empty((nz, nz))
    for i in range(nz):
        for j in range(nz):
            Hm[i, j] = (cost(I[i] + I[j]) - Jp[i] - Jp[j] + J0) if i != j else (Jp[i] + Jm[i] - 2 * J0)
    Hm = (Hm + Hm.T) / 2
    h = b - Ax @ x
    z_ref, _, flag, _ = daqp.solve(Hm, g, np.ascontiguousarray(Az), h, np.full(h.size, -1e30), primal_tol=1e-10)
    assert flag == 1
    st = mpc.solve(x, x_e)
    assert st.solved
    # recover z from the plan: c_h = du_h - F s_h
    s, z_mpc = x.copy(), []
    for hh in range(Nt):
        z_mpc.append(st.plan[hh] - pol.gain @ s)
        s = mdl.A @ s + mdl.B @ st.plan[hh]
    z_mpc = np.concatenate(z_mpc)
    assert np.max(Az @ z_mpc - h) <= 1e-7
    assert cost(z_mpc) <= cost(z_ref) + 1e-8 * max(1.0, abs(cost(z_ref)))
    np.testing.assert_allclose(st.du, pol.gain @ x + z_ref[:m], atol=1e-7)


# --- budget, emptiness, bad input ---------------------------------------------------------------

def test_budget_exceeded_with_the_numbers():
    cs, _ = vehicle(0.3)
    with pytest.raises(BudgetExceeded, match="max_rows") as exc:
        implicit_rci(cs, case.Q, case.R, budget=RCIBudget(max_rows=20), progress=False)
    assert exc.value.limit == "max_rows" and exc.value.value > exc.value.bound == 20
    with pytest.raises(BudgetExceeded, match="max_seconds"):
        implicit_rci(cs, case.Q, case.R, budget=RCIBudget(max_seconds=1e-6), progress=False)
    with pytest.raises(BudgetExceeded, match="max_facets"):
        implicit_rci(cs, case.Q, case.R, budget=RCIBudget(max_facets=5), progress=False)
    with pytest.raises(BudgetExceeded, match="bytes"):
        implicit_rci(cs, case.Q, case.R, budget=RCIBudget(max_bytes=1000), progress=False)


def test_empty_when_error_sets_too_large():
    du = np.array([np.deg2rad(0.3)])
    cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du, [0.3, 0.3], [0.001])
    res = implicit_rci(cs, case.Q, case.R, progress=False)
    assert res.empty and not res.certified and res.method == "implicit"
    # an empty inner approximation is no proof: "no certificate found", with the blocking row
    assert not res.proven_empty and res.blocking is not None and res.blocking.ratio > 1
    assert "no certificate found" in res.note and "exact" in res.note and "needs sigma_inf" in res.note
    assert res.C.is_empty()
    with pytest.raises(ValueError, match="non-empty"):
        TubeMPC(cs, res, case.Q, case.R)


def test_unbounded_constraints_rejected():
    free = Plant.from_matrices(case.plant.A, case.plant.B, [[0.0, 0.0]], [[1.0]])
    m2 = free.sampled(case.ts).incremental()
    cs = build_constraints(m2, [1.0], [-0.5], [0.5], np.array([0.01]))
    with pytest.raises(Unbounded, match="bound"):
        implicit_rci(cs, case.Q, case.R, progress=False)


def test_fixed_horizon_and_monotone_growth():
    cs, auto = vehicle(0.3)
    fixed = implicit_rci(cs, case.Q, case.R, horizon=3, progress=False)
    assert fixed.iterations == 3 and fixed.C.n_lifted == 3 and fixed.certified
    assert auto.iterations > 3
    # F_3 is a subset of F_Nt: every support of the short one is at most the long one's
    rng = np.random.default_rng(0)
    for d in rng.normal(size=(10, 3)):
        assert fixed.C.max_linear(d) <= auto.C.max_linear(d) + 1e-9
    with pytest.raises(ValueError, match="horizon"):
        implicit_rci(cs, case.Q, case.R, horizon=0, progress=False)


@pytest.mark.parametrize("which", ["vehicle", (0, 2, 1, True), (1, 3, 1, False), (0, 4, 3, True)])
def test_chosen_horizon_is_as_large_as_a_longer_one(which):
    """The automatic N_t loses at most GROWTH_TOL of the width against N_t + 10 along random
    directions (not only the search's own test directions)."""
    from controller_node.core.rci.tube_horizon import GROWTH_TOL, MAX_HORIZON

    if which == "vehicle":
        cs, res = vehicle(0.3)
        Q, R = case.Q, case.R
    else:
        cs, Q, R, res = rand(*which)
    N = res.iterations
    longer = implicit_rci(cs, Q, R, horizon=min(N + 10, MAX_HORIZON), progress=False)
    rng = np.random.default_rng(4)
    for d in rng.normal(size=(40, cs.model.n)):
        hi, lo = longer.C.max_linear(d), longer.C.min_linear(d)
        assert res.C.max_linear(d) >= hi - GROWTH_TOL * (hi - lo) - 1e-9
        assert res.C.max_linear(d) <= hi + 1e-9


@pytest.mark.parametrize("which", ["vehicle", (1, 2, 2, True), (0, 5, 2, False)])
def test_pruning_keeps_the_set(which):
    """Pruning (any budget) removes only redundant rows: the same supports and the same lifted
    feasibility as with every row kept; prune_seconds=0 keeps every row."""
    if which == "vehicle":
        cs, _ = vehicle(0.3)
        Q, R = case.Q, case.R
    else:
        cs, Q, R, _ = random_cs(*which)
    full = implicit_rci(cs, Q, R, progress=False, prune_seconds=0.0)
    assert full.C.n_rows == full.C.policy.rows_unpruned and full.certified
    N = full.iterations
    for ps in (None, 30.0):
        res = implicit_rci(cs, Q, R, horizon=N, progress=False, prune_seconds=ps)
        assert res.certified and res.C.n_rows <= full.C.n_rows
        rng = np.random.default_rng(2)
        for d in rng.normal(size=(25, cs.model.n + res.C.n_lifted)):
            # supports in (x, z): the lifted polytopes themselves are equal
            A, b = res.C._A, res.C.b
            Af, bf = full.C._A, full.C.b
            v = linprog(-d, A_ub=A, b_ub=b, bounds=[(None, None)] * d.size, method="highs")
            vf = linprog(-d, A_ub=Af, b_ub=bf, bounds=[(None, None)] * d.size, method="highs")
            assert v.status == vf.status == 0
            assert -v.fun == pytest.approx(-vf.fun, abs=1e-7 * max(1.0, abs(vf.fun)))
    with pytest.raises(ValueError, match="prune_seconds"):
        implicit_rci(cs, Q, R, progress=False, prune_seconds=-1.0)


def test_certificate_box_bounds_are_bounds():
    """The bounds on |(x, z)| of the certificate (opposite rows without an LP; one LP) are at least
    the bounding box of the lifted polytope by LPs."""
    for C in (vehicle(0.3)[1].C, rand(0, 4, 3, True)[3].C, rand(1, 2, 2, True)[3].C):
        A, b = C._A, C.b
        box = np.zeros(A.shape[1])
        for k in range(A.shape[1]):
            for sgn in (1.0, -1.0):
                c = np.zeros(A.shape[1])
                c[k] = -sgn
                for method in ("highs", "highs-ds", "highs-ipm"):   # HiGHS' default fails on two
                    r = linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method=method)
                    if r.status == 0:
                        break
                assert r.status == 0
                box[k] = max(box[k], abs(r.x[k]))
        for ymax in (box_pairs(A, b), box_one_lp(A, b)):
            assert ymax is not None and np.all(ymax >= box - 1e-9)


# --- the LiftedSet queries ----------------------------------------------------------------------

def test_lifted_set_queries_agree_with_an_explicit_polytope():
    C_ex = vehicle_exact(0.3)
    L = as_lifted(C_ex)
    assert L.n_lifted == 0 and L.dim == 3 and L.n_rows == C_ex.n_rows
    rng = np.random.default_rng(1)
    for d in rng.normal(size=(10, 3)):
        assert L.max_linear(d) == pytest.approx(float(C_ex.support(d)[0]), abs=1e-9)
        assert L.min_linear(d) == pytest.approx(-float(C_ex.support(-d)[0]), abs=1e-9)
    assert L.max_along(E_DIR) == pytest.approx(C_ex.max_along(E_DIR), abs=1e-9)
    with pytest.raises(TypeError):
        as_lifted(np.eye(2))


def test_lifted_membership_lift_and_interior_point():
    cs, res = vehicle(0.3)
    C = res.C
    A_x, A_z, b = C.lifted()
    assert A_x.shape == (C.n_rows, C.dim) and A_z.shape == (C.n_rows, C.n_lifted) and b.shape == (C.n_rows,)
    x, z = C.interior_point()
    assert np.min(b - A_x @ x - A_z @ z) > 0
    assert C.contains(x) and C.contains(x, z=z) and not C.is_empty()
    p = boundary_points(C, 1, 0)[0]
    zp = C.lift(p)
    assert zp is not None and np.all(A_x @ p + A_z @ zp <= b + 1e-9)
    out = p + 1e-4 * (p - x)
    assert not C.contains(out, tol=0) and C.lift(out) is None
    assert LiftedSet.empty(3, 2).is_empty()
    assert LiftedSet.empty(3, 2).section(np.zeros(3), np.eye(3)[0], np.eye(3)[1]).shape == (0, 2)


def test_section_is_inside_the_exact_section_and_exact_for_a_polytope():
    cs, res = vehicle(0.3)
    C_ex = vehicle_exact(0.3)
    x0 = np.zeros(3)
    d1, d2 = E_DIR / np.linalg.norm(E_DIR), np.array([0.0, 0.0, 1.0])
    V_im = res.C.section(x0, d1, d2)
    V_ex = as_lifted(C_ex).section(x0, d1, d2)
    assert len(V_im) >= 3 and len(V_ex) >= 3
    # counter-clockwise
    area = 0.5 * np.sum(V_im[:, 0] * np.roll(V_im[:, 1], -1) - np.roll(V_im[:, 0], -1) * V_im[:, 1])
    assert area > 0
    for s, t in V_im:
        assert res.C.contains(x0 + s * d1 + t * d2, tol=1e-8)
        assert C_ex.contains(x0 + s * d1 + t * d2, tol=1e-7)
    # the explicit section from the polytope's own 2-D rows (qhull) has the same vertices
    A2 = np.column_stack([C_ex.A @ d1, C_ex.A @ d2])
    V_ref = Polytope.from_halfspaces(A2, C_ex.b - C_ex.A @ x0).vertices()
    for v in V_ref:
        assert np.min(np.linalg.norm(V_ex - v, axis=1)) < 1e-7
    assert len(V_ex) == len(V_ref)
