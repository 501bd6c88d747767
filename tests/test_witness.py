"""The benchmark's existence check (benchmarks/witness.py) where the answer is known: the vehicle
case's first contract has a robust control invariant set (t > 0), a W_x wider than the output box
has none (t <= 0), and for a witness-positive system the set it claims is invariant in simulation:
the plan set at xbar, shifted after each disturbance (random, vertex and worst-case ones), stays
feasible step after step, FIR and with the LQR tail."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _load(name: str):
    # benchmarks/*.py as modules, without putting benchmarks/ on sys.path
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod                     # (dataclasses look their module up there)
    spec.loader.exec_module(mod)
    return mod


wit = _load("witness")


@pytest.fixture(scope="module")
def vehicle():
    from actuator_node.core.port import LocalActuatorPort
    from actuator_node.files import load_actuator
    from controller_node.design.build import model_for
    from controller_node.design.case import load_case

    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    port = LocalActuatorPort(load_actuator(ROOT / "cases" / "steering_actuator.toml"))
    model = model_for(case, port.declare())
    lim = case.limits(port.declare().dc_gain)
    return port, model, lim, case.du_max_list[0]


@pytest.fixture(scope="module")
def unstable3():
    """A random open-loop unstable cascade (n_p = 3, m = 1) of bench_pipeline, first Delta U."""
    from actuator_node.core.model import ActuatorModel
    from actuator_node.core.port import LocalActuatorPort
    from controller_node.core.constraints import Limits
    from controller_node.core.model import Plant

    r = _load("bench_pipeline").random_cascade(3, 1, True, 410)
    act = ActuatorModel.from_matrices(r["Aa"], r["Ba"], r["Ca"], None, -r["u"] * 2, r["u"] * 2)
    model = Plant.from_matrices(r["A"], r["B"], r["C"]).sampled(r["ts"]).incremental()
    lim = Limits.from_bounds(3, 3, 1, y_min=-r["y"], y_max=r["y"], u_min=-r["u"], u_max=r["u"])
    return wit.witness_constraints(LocalActuatorPort(act), model, lim, r["du"])


def test_vehicle_first_contract_has_a_set(vehicle):
    cs = wit.witness_constraints(*vehicle)
    fir = wit.tube_witness(cs, tail=False)
    assert fir.exists and fir.t > 1e-4, fir.text()
    assert fir.L >= wit.controllability_index(fir.data.A, fir.data.B)
    assert fir.fir_residual < 1e-12
    origin = wit.tube_witness(cs, xbar="origin", L=fir.L)
    assert origin.exists and origin.t <= fir.t + 1e-9           # xbar free contains xbar = 0
    tail = wit.tube_witness(cs, tail=True, L=fir.L)
    assert tail.exists and tail.t >= fir.t - 1e-7               # the tail LP contains P_L = 0


def test_error_set_wider_than_the_output_box_has_none(vehicle):
    from controller_node.core.constraints import constraint_set

    port, model, lim, du = vehicle
    decl = port.declare()
    ok = wit.witness_constraints(port, model, lim, du)
    # |v_y| <= 1 m/s, and one disturbance step may move v_y by 5 m/s: no tube fits
    cs = constraint_set(model, lim.with_input_range(decl.u_min, decl.u_max), du, np.array([5.0, 0.01]),
                        ok.W_u.half)
    for tail in (False, True):
        w = wit.tube_witness(cs, tail=tail)
        assert not w.exists and w.t < 0, w.text()


def _simulate(w, responses, steps: int, seed: int, tol: float = 1e-9) -> float:
    """Start at xbar with the plan v = 0 (N = len(responses) steps), then at each step: check the
    plan's tightened rows G s_j + H v_j + sigma_j <= g (j < N) and its terminal row (s_N an
    equilibrium, G s_N + sigma_N <= g), apply du = v_0 (check (x, du) in K), draw a disturbance
    (uniform, a vertex, or the worst case for the tightest row of the next plan), shift the plan
    v'_j = v_{j+1} + Q_j e with s'_j = s_{j+1} + P_j e and check that s'_0 is the new state and
    s'_{j+1} = A s'_j + B v'_j. ``responses``: (P_j, Q_j), j < N
    (zero beyond). Returns the smallest slack of K met."""
    d, E = w.data, w.E
    m = d.B.shape[1]
    N = len(responses)
    M = np.hstack([d.G, d.H])
    sig = np.zeros((N + 1, M.shape[0]))
    for j, (P, Q) in enumerate(responses):
        sig[j + 1] = sig[j] + np.abs(M @ np.vstack([P, Q])).sum(axis=1)
    assert np.all(sig[-1] <= w.sigma[-1] + 1e-12)              # the LP's sigma_L bounds the whole response
    Pst, Qst = np.array([P for P, _ in responses]), np.array([Q for _, Q in responses])

    rng = np.random.default_rng(seed)
    x, v = w.xbar.copy(), np.zeros((N, m))
    s = np.repeat(x[None, :], N + 1, axis=0)                   # the plan v = 0 at the equilibrium xbar
    nw = E.shape[1]
    worst_slack = np.inf
    for k in range(steps):
        rows = s[:-1] @ d.G.T + v @ d.H.T + sig[:N] - d.g[None, :]
        assert float(np.max(rows)) <= tol, f"step {k}: the plan violates its tightened rows by {np.max(rows):.3g}"
        assert float(np.max(d.G @ s[-1] + sig[N] - d.g)) <= tol, f"step {k}: the plan's terminal row fails"
        assert np.linalg.norm(d.A @ s[-1] - s[-1]) <= 1e-8, f"step {k}: the plan does not end at an equilibrium"
        du = v[0]
        worst_slack = min(worst_slack, float(np.min(d.g - d.G @ x - d.H @ du)))
        assert worst_slack >= -tol, f"step {k}: (x, du) leaves K"
        kind = k % 3
        if kind == 0:
            e = rng.uniform(-1, 1, nw)
        elif kind == 1:
            e = rng.choice([-1.0, 1.0], nw)
        else:   # the worst case for the tightest row of the shifted plan: it reaches sigma_{j+1}
            nxt = s[1:N] @ d.G.T + v[1:] @ d.H.T + sig[1:N] - d.g[None, :]
            j, r = np.unravel_index(np.argmax(nxt), nxt.shape)
            e = np.sign(M[r] @ np.vstack([Pst[j], Qst[j]])) + 0.0
            e[e == 0] = 1.0
        x = d.A @ x + d.B @ du + E @ e
        v = np.vstack([v[1:], np.zeros((1, m))]) + Qst @ e
        # the proof's shifted nominal (kept as it is: a long open-loop rollout of an unstable plant
        # would only amplify round-off); checked step by step against the dynamics instead
        s = np.vstack([s[1:], s[-1:]]) + np.vstack([Pst @ e, np.zeros((1, x.size))])
        assert np.allclose(s[0], x, atol=1e-12), f"step {k}: the shifted plan does not start at the new state"
        dyn = s[1:] - s[:-1] @ d.A.T - v @ d.B.T
        assert float(np.max(np.abs(dyn))) <= 1e-9, f"step {k}: the shifted plan breaks x+ = A x + B du"
        if kind == 2:   # the worst case is met with equality in row r at step j of the new plan
            got = d.G[r] @ s[j] + d.H[r] @ v[j] + sig[j, r] - d.g[r]
            assert abs(got - nxt[j, r]) <= 1e-9
    return worst_slack


def test_vehicle_plan_set_is_invariant(vehicle):
    w = wit.tube_witness(wit.witness_constraints(*vehicle), tail=False)
    assert w.exists
    resp = list(zip(w.P[:-1], w.Q)) + [(np.zeros_like(w.P[0]), np.zeros_like(w.Q[0]))] * 5     # N = L + 5
    _simulate(w, resp, 60, 1)


def test_unstable_plan_set_is_invariant_with_tail(unstable3):
    w = wit.tube_witness(unstable3, tail=True, L=10)
    fir = wit.tube_witness(unstable3, tail=False, L=10)
    assert w.exists and not fir.exists                           # the tail is what makes L = 10 enough here
    d = w.data
    resp = list(zip(w.P[:-1], w.Q))
    P = w.P[-1]
    AK = d.A - d.B @ w.K_f
    while np.max(np.abs(P)) > 1e-15 and len(resp) < 3000:      # the tail, until it has died out
        resp.append((P, -w.K_f @ P))
        P = AK @ P
    assert np.max(np.abs(P)) <= 1e-15
    _simulate(w, resp, 60, 2)
