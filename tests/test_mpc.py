"""The MPC (18)-(19): set up once, status checked, pruned rows equivalent to the full problem,
DAQP and PIQP giving the same Delta u_0, offline pruning with a budget."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ACTUATOR, CASE, random_stable
from scipy.optimize import minimize

import controller_node.core.mpc.prune as mpc_mod
from actuator_node.core.error_sets import error_sets
from actuator_node.files import load_actuator
from controller_node.core.constraints import Limits, build_constraints, constraint_set
from controller_node.core.model import Plant
from controller_node.core.mpc.mpc import MPC
from controller_node.core.mpc.prune import prune_rows
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.steps import admissible_inputs, input_interval
from controller_node.core.sets.polytope import Polytope
from controller_node.core.solvers import QPSolver
from controller_node.design.case import load_case

case = load_case(CASE)
act = load_actuator(ACTUATOR)
model = case.plant.sampled(case.ts).incremental()
du = np.array([np.deg2rad(0.3)])
e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du, e.W_x, e.W_u)
C = maximal_rci(cs, progress=False).C


def points_in(P: Polytope, count: int, seed: int) -> list[np.ndarray]:
    """Random convex combinations of P's vertices (spread over P, some near its boundary)."""
    rng = np.random.default_rng(seed)
    V = P.vertices()
    return [rng.dirichlet(np.ones(len(V)) * 0.5) @ V for _ in range(count)]


@pytest.fixture(scope="module")
def mpcs():
    """(pruned, unpruned) per solver."""
    return {s: (MPC(cs, C, case.Q, case.R, case.horizon, solver=s),
                MPC(cs, C, case.Q, case.R, case.horizon, prune=False, solver=s)) for s in QPSolver}


def test_daqp_is_the_default_and_bad_options_are_rejected(mpcs):
    assert MPC.__init__.__kwdefaults__["solver"] == "daqp"
    assert mpcs["daqp"][0].solver == "daqp" and mpcs["piqp"][0].solver == "piqp"
    with pytest.raises(ValueError, match="solver must be one of"):
        MPC(cs, C, case.Q, case.R, case.horizon, solver="osqp")
    with pytest.raises(ValueError, match="prune must be"):
        MPC(cs, C, case.Q, case.R, case.horizon, prune="yes")
    with pytest.raises(ValueError, match="prune_budget_s"):
        MPC(cs, C, case.Q, case.R, case.horizon, prune_budget_s=0)


@pytest.mark.parametrize("solver", QPSolver)
def test_pruning_removes_rows_and_keeps_solutions(mpcs, solver):
    pruned, full = mpcs[solver]
    assert pruned.rows < full.rows == full.rows_full == pruned.rows_full
    assert pruned.prune_complete and pruned.rows_examined == pruned.rows_full
    assert not full.prune_complete and full.rows_examined == 0
    rng = np.random.default_rng(0)
    for x in points_in(C, 30, 0):
        xe = model.equilibrium(1, rng.uniform(-0.25, 0.25))
        a, b = pruned.solve(x, xe), full.solve(x, xe)
        assert a.solved and b.solved and a.in_C and b.in_C
        np.testing.assert_allclose(a.plan, b.plan, atol=2e-6)


def test_daqp_and_piqp_agree_on_the_first_move(mpcs):
    """Same Delta u_0 within 1e-6 on a few hundred states of C (pruned problems, as in use)."""
    d, p = mpcs["daqp"][0], mpcs["piqp"][0]
    rng = np.random.default_rng(1)
    for x in points_in(C, 300, 1):
        xe = model.equilibrium(1, rng.uniform(-0.25, 0.25))
        a, b = d.solve(x, xe), p.solve(x, xe)
        assert a.solved and b.solved
        assert a.status == "DAQP_EXIT_OPTIMAL" and b.status == "PIQP_SOLVED"
        np.testing.assert_allclose(a.du, b.du, atol=1e-6)


@pytest.mark.parametrize("solver", QPSolver)
def test_first_move_is_admissible_and_plan_respects_18d(mpcs, solver):
    mpc = mpcs[solver][0]
    L = admissible_inputs(cs, C)
    x = C.vertices()[0] * 0.9
    res = mpc.solve(x, model.equilibrium(1, 0.2))
    assert res.solved and res.in_C
    xh = x
    for h in range(case.horizon):
        lo, hi = input_interval(L, xh, model.n)
        assert lo - 1e-7 <= res.plan[h, 0] <= hi + 1e-7
        xh = model.A @ xh + model.B @ res.plan[h]


@pytest.mark.parametrize("solver", QPSolver)
def test_solution_is_optimal_against_an_independent_solver(mpcs, solver):
    """Compare with SLSQP on the same (unpruned) condensed problem."""
    mpc = mpcs[solver][1]
    x = C.vertices()[3] * 0.5
    xe = model.equilibrium(1, 0.15)
    res = mpc.solve(x, xe)
    H, c = mpc._H, mpc._F0 @ x + mpc._Fe @ xe
    G, h = mpc._Mf, mpc._gf - mpc._Sf @ x
    f = lambda z: 0.5 * z @ H @ z + c @ z
    ref = minimize(f, np.zeros(H.shape[0]), jac=lambda z: H @ z + c, method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda z: h - G @ z, "jac": lambda z: -G}],
                   bounds=list(zip(mpc.z_lo, mpc.z_hi)), options={"ftol": 1e-14, "maxiter": 500})
    assert ref.success
    assert f(res.plan.ravel()) <= f(ref.x) + 1e-9 * max(1.0, abs(f(ref.x)))


@pytest.mark.parametrize("solver", QPSolver)
def test_outside_C_uses_full_problem_and_reports_infeasible(mpcs, solver):
    mpc = mpcs[solver][0]
    far = np.array([0.0, 2.0, 0.0])     # a yaw rate no admissible step can hold
    res = mpc.solve(far, np.zeros(3))
    assert not res.in_C
    assert not res.solved and res.status not in ("DAQP_EXIT_OPTIMAL", "PIQP_SOLVED")
    assert np.all(np.isnan(res.du)) and np.all(np.isnan(res.plan))


@pytest.mark.parametrize("solver", QPSolver)
def test_a_failed_solve_does_not_spoil_the_next(solver):
    """The workspace is reused: after an infeasible solve the next one is still right."""
    used = MPC(cs, C, case.Q, case.R, case.horizon, prune=False, solver=solver)
    assert not used.solve(np.array([0.0, 2.0, 0.0]), np.zeros(3)).solved
    x, xe = C.vertices()[1] * 0.7, model.equilibrium(1, 0.1)
    a = used.solve(x, xe)
    b = MPC(cs, C, case.Q, case.R, case.horizon, prune=False, solver=solver).solve(x, xe)
    assert a.solved and b.solved
    np.testing.assert_allclose(a.plan, b.plan, atol=1e-7)


def test_bad_vectors_rejected(mpcs):
    mpc = mpcs["daqp"][0]
    with pytest.raises(ValueError, match="shape"):
        mpc.solve(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        mpc.solve(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="NaN"):
        mpc.solve(np.array([np.nan, 0, 0]), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        mpc.solve(np.zeros(3), np.array([0, np.inf, -np.inf]))


def test_results_do_not_share_memory(mpcs):
    mpc = mpcs["daqp"][0]
    x, xe = C.vertices()[2] * 0.5, model.equilibrium(1, 0.1)
    a = mpc.solve(x, xe)
    keep = a.plan.copy()
    mpc.solve(C.vertices()[0] * 0.5, xe)
    np.testing.assert_array_equal(a.plan, keep)


def test_the_loops_unchecked_solve_gives_solve_and_an_equilibrium_changed_in_place_is_seen(mpcs):
    """MPC.solve_raw (ControlLoop.step's way in, which writes x_e only when it is another array)
    gives solve's plan bit for bit; solve itself always takes x_e as it is now, also after
    solve_raw saw the same array with other numbers, and solve_raw after it takes a new x_e."""
    mpc = mpcs["daqp"][0]
    x = C.vertices()[2] * 0.5
    xe = model.equilibrium(1, 0.1)
    ref = mpc.solve(x, xe.copy())
    z, status, in_C = mpc.solve_raw(x, xe)
    assert z.tobytes() == ref.plan.ravel().tobytes() and status == ref.status and in_C == ref.in_C
    xe[:] = model.equilibrium(1, -0.1)               # the same array, other numbers
    want = mpc.solve(x, xe.copy()).plan
    assert mpc.solve(x, xe).plan.tobytes() == want.tobytes()
    assert mpc.solve_raw(x, xe)[0].tobytes() == want.ravel().tobytes()
    with pytest.raises(ValueError, match="shape"):
        mpc.solve_raw(x, np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        mpc.solve_raw(x, np.full(3, np.nan))


# budget -------------------------------------------------------------------------------------
def test_budget_keeps_the_rows_it_did_not_examine(mpcs):
    full_prune = mpcs["daqp"][0]
    tight = MPC(cs, C, case.Q, case.R, case.horizon, prune="auto", prune_budget_s=1e-9)
    assert not tight.prune_complete
    assert tight.rows_examined < tight.rows_full
    assert tight.rows >= full_prune.rows
    assert set(full_prune.kept_rows) <= set(tight.kept_rows)   # only rows proved implied are gone
    rng = np.random.default_rng(2)
    for x in points_in(C, 20, 2):
        xe = model.equilibrium(1, rng.uniform(-0.25, 0.25))
        a, b = tight.solve(x, xe), full_prune.solve(x, xe)
        assert a.solved and b.solved
        np.testing.assert_allclose(a.du, b.du, atol=1e-7)


def _toy():
    """z in [-2, 2]^2, x in [-1, 1]: r0, r1 are facets; r2 is implied by r0 + r1 (needs an LP);
    r3 by the box and C alone; r4 duplicates r0; r5 is parallel to r0 with a larger bound."""
    M = np.array([[1.0, 1], [1, -1], [1, 0], [1, 0], [2, 2], [1, 1]])
    S = np.array([[0.0], [0], [0], [1], [0], [0]])
    g = np.array([1.0, 1, 1.2, 5, 2, 1.5])
    return M, S, g, Polytope.from_box(np.array([-1.0]), np.array([1.0])), -2 * np.ones(2), 2 * np.ones(2)


def test_prune_rows_on_a_small_example():
    res = prune_rows(*_toy(), budget_s=None)
    assert res.keep.tolist() == [True, True, False, False, False, False]
    assert res.complete and res.examined == 6


def test_prune_rows_zero_budget_keeps_the_rows_needing_lps():
    res = prune_rows(*_toy(), budget_s=1e-12)
    assert res.keep.tolist() == [True, True, True, False, False, False]
    assert not res.complete and res.examined == 3


def test_prune_rows_fallbacks_agree(monkeypatch):
    """linprog instead of the HiGHS bindings, and the sequential test without an interior point."""
    ref = prune_rows(*_toy(), budget_s=None).keep
    monkeypatch.setattr(mpc_mod._HighsLP, "create", classmethod(lambda cls, lo, hi: None))
    assert prune_rows(*_toy(), budget_s=None).keep.tolist() == ref.tolist()
    monkeypatch.setattr(mpc_mod._RowLP, "_interior", lambda self: None)
    assert prune_rows(*_toy(), budget_s=None).keep.tolist() == ref.tolist()
    monkeypatch.undo()
    monkeypatch.setattr(mpc_mod._RowLP, "_interior", lambda self: None)
    assert prune_rows(*_toy(), budget_s=None).keep.tolist() == ref.tolist()


# several inputs ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_inputs():
    """A random stable 2-state, 2-input, 3-output plant with boxes on y, u and Delta u."""
    rng = np.random.default_rng(0)
    n_p, m, p = 2, 2, 3
    A = random_stable(rng, n_p, 0.5, 3.0)
    B = rng.normal(size=(n_p, m))
    Cp = rng.normal(size=(p, n_p))
    mdl = Plant.from_matrices(A, B, Cp, np.zeros((p, m))).sampled(0.3).incremental()
    lim = Limits.from_bounds(p, n_p, m, y_min=-np.ones(p), y_max=np.ones(p), u_min=-np.ones(m), u_max=np.ones(m))
    cs2 = constraint_set(mdl, lim, np.full(m, 0.1))
    C2 = maximal_rci(cs2, progress=False).C
    assert not C2.is_empty()
    Q, R = np.ones(mdl.n), np.array([1.0, 2.0])
    return mdl, cs2, C2, {(s, p): MPC(cs2, C2, Q, R, 8, prune=p, solver=s) for s in QPSolver for p in (True, False)}


def test_two_inputs_solvers_and_pruning_agree(two_inputs):
    mdl, cs2, C2, mpcs2 = two_inputs
    assert all(mp.m == 2 for mp in mpcs2.values())
    assert mpcs2["daqp", True].rows < mpcs2["daqp", True].rows_full
    L = admissible_inputs(cs2, C2)
    rng = np.random.default_rng(3)
    for x in points_in(C2, 200, 3):
        x_e = mdl.equilibrium(0, rng.uniform(-0.3, 0.3))
        out = {k: mp.solve(x, x_e) for k, mp in mpcs2.items()}
        assert all(r.solved and r.in_C and r.du.shape == (2,) and r.plan.shape == (8, 2) for r in out.values())
        ref = out["daqp", False].du
        for r in out.values():
            np.testing.assert_allclose(r.du, ref, atol=1e-6)
        # the first move is admissible: (x, Delta u_0) in the lifted C_Delta_u
        assert np.all(L.A @ np.r_[x, ref] <= L.b + 1e-7)
