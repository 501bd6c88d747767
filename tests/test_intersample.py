"""Constraints between samples (issue 9, item 3): the actuator's inter-sample bounds and the
robust-intersample design, checked against the truth's fine grid on every shipped case."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from helpers import ROOT
from scipy.linalg import expm

from actuator_node.core.error_sets import error_sets
from actuator_node.core.errors import RequestError
from actuator_node.core.intersample import intersample_bounds, intersample_gains
from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from actuator_node.sim.bench import Bench, PlantTruth, zoh
from controller_node.core.negotiation import ErrorSetAnswer, NegotiationError, negotiate
from controller_node.design.case import load_case

CASES = {"vehicle_steering": "steering_actuator", "servo": "servo_actuator",
         "quadruple_tank": "quadruple_tank_actuator", "maglev": "maglev_actuator"}
CELLS = 10


def _load(name):
    return load_case(ROOT / "cases" / f"{name}.toml"), load_actuator(ROOT / "cases" / f"{CASES[name]}.toml")


def _oracle(act, A_p, B_p, ts, du, cells, per_cell=40, T=400):
    """Per cell, the largest worst case over a fine grid of tau, by plain expm and matrix powers
    (no blocked sums, no gap margin): what the declared bounds must cover and come close to."""
    n_p, n_a, m = A_p.shape[0], act.n, act.m
    A_e = np.zeros((n_p + n_a, n_p + n_a))
    A_e[:n_p, :n_p], A_e[:n_p, n_p:], A_e[n_p:, n_p:] = A_p, B_p @ act.C, act.A
    Abar = expm(act.A * ts)
    P = np.stack([np.linalg.matrix_power(Abar, t) @ act.G for t in range(T)])     # (T, n_a, m)
    K_a = np.diag(act.gain_diagonal)
    bx, bu = np.zeros((cells, n_p)), np.zeros((cells, m))
    for c in range(cells):
        for tau in np.linspace(c * ts / cells, (c + 1) * ts / cells, per_cell):
            X = expm(A_e * tau)[:, n_p:]
            # sum over t of |X P_t| (and of |C X P_t| from t = 1), every t's matrix product at once
            bx[c] = np.maximum(bx[c], np.abs(X[:n_p] @ P).sum(axis=0) @ du)
            S = K_a - act.C @ X[n_p:] @ act.G
            lam = np.clip(np.diag(S) / act.gain_diagonal, 0.0, 1.0)
            su = np.abs(S - K_a @ np.diag(lam)) + np.abs(act.C @ X[n_p:] @ P[1:]).sum(axis=0)
            bu[c] = np.maximum(bu[c], su @ du / np.abs(act.gain_diagonal))
    return bx, bu


@pytest.mark.parametrize("name", sorted(CASES))
def test_declared_intersample_bounds_are_valid_and_tight(name):
    case, act = _load(name)
    du = case.du_max_list[0]
    wx, wu = intersample_bounds(intersample_gains(act, case.plant.A, case.plant.B, case.ts, CELLS), du)
    bx, bu = _oracle(act, case.plant.A, case.plant.B, case.ts, du, CELLS)
    assert wx.shape == (CELLS, case.plant.n) and wu.shape == (CELLS, case.plant.m)
    assert np.all(wx >= bx) and np.all(wu >= bu)
    # tight: the gap margin adds a few percent at most where the bound is not negligible
    big_x, big_u = bx > 1e-3 * bx.max(axis=0), bu > 1e-3 * bu.max(axis=0)
    assert np.all(wx[big_x] <= 1.2 * bx[big_x]) and np.all(wu[big_u] <= 1.2 * bu[big_u])
    # the last cell ends at the sampling instant: it covers the sampled W_x
    e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
    assert np.all(wx[-1] >= e.W_x * (1 - 1e-12))


@pytest.mark.parametrize("name", ["vehicle_steering", "quadruple_tank"])
def test_declared_bounds_cover_simulated_steps_between_samples(name):
    """Random and bang-bang Delta u sequences through the true cascade (the bench's exact
    zero-order hold on a fine grid): every w_x(k, tau) and the plant input's distance from the
    segment K_a [v(k), u(k)] stay inside the cell's declared bound."""
    case, act = _load(name)
    du, ts, sub = case.du_max_list[0], case.ts, 8 * CELLS
    A_p, B_p = case.plant.A, case.plant.B
    wx, wu = intersample_bounds(intersample_gains(act, A_p, B_p, ts, CELLS), du)
    plant = PlantTruth(A_p, B_p, case.plant.C, case.plant.D)
    rng = np.random.default_rng(3)
    k_a = act.gain_diagonal
    E = [zoh(A_p, B_p, ts * i / sub) for i in range(1, sub + 1)]
    seen_x, seen_u = np.zeros_like(wx), np.zeros_like(wu)
    for seq in ("random", "sign"):
        b = Bench(plant, act, ts, substeps=sub)
        u = np.zeros(act.m)
        for k in range(200):
            step = rng.uniform(-1, 1, act.m) if seq == "random" else rng.choice([-1.0, 1.0], act.m)
            v, u = u, u + step * du
            x_k = b.x_p
            out = b.apply(u)
            for i in range(sub):
                c = i * CELLS // sub
                w = out["x_p_fine"][i] - E[i][0] @ x_k - E[i][1] @ (k_a * u)
                lo, hi = np.minimum(k_a * v, k_a * u), np.maximum(k_a * v, k_a * u)
                d = np.maximum(0.0, np.maximum(lo - out["u_p_fine"][i], out["u_p_fine"][i] - hi)) / np.abs(k_a)
                seen_x[c], seen_u[c] = np.maximum(seen_x[c], np.abs(w)), np.maximum(seen_u[c], d)
    assert np.all(seen_x <= wx * (1 + 1e-9) + 1e-12) and np.all(seen_u <= wu * (1 + 1e-9) + 1e-12)
    assert seen_x.max() > 0.3 * wx.max()     # the simulation did exercise the bound


def test_bad_cells_are_refused_with_a_config_error():
    case, act = _load("vehicle_steering")
    for bad in (0, -1, 10_000, 2.5, True):
        with pytest.raises(RequestError, match="intersample"):
            intersample_gains(act, case.plant.A, case.plant.B, case.ts, bad)


# ------------------------------------------------------------------ the design, against the truth
# one contract per case where a case is slow (maglev, quadruple tank: ~8 s a contract); every
# contract of the servo; every contract of the vehicle too, in tests/test_case_study.py (its
# reproduction runs the five robust-intersample designs on this 40-point grid: not twice)
PLAN = [("servo", i) for i in range(3)] + [("maglev", 2), ("quadruple_tank", 2)]


@pytest.mark.parametrize("name,i", PLAN)
def test_intersample_design_holds_the_constraints_on_the_fine_grid(name, i):
    from casestudy.reproduce import run_design

    case, act = _load(name)
    rec = run_design(case, act, case.du_max_list[i], "robust-intersample", substeps=40).to_json()
    assert rec["intersample_guarantee"] is True and rec["design"] == "robust-intersample"
    assert rec["certified"] and rec["violations"] == 0 and rec["infeasible_steps"] == 0
    assert rec["intersample_max_ratio"] <= 1.0, rec["intersample_max_ratio_by_quantity"]
    grid = rec["intersample_grid"]
    assert 40 % grid == 0 and np.asarray(rec["W_x_inter"]).shape == (grid, case.plant.n)


def test_paper_design_records_say_no_intersample_guarantee():
    from casestudy.reproduce import run_design

    case, act = _load("vehicle_steering")
    rec = run_design(case, act, case.du_max_list[0], "robust", substeps=10).to_json()
    assert rec["intersample_guarantee"] is False and "W_x_inter" not in rec


# ------------------------------------------------------------------ lying or incomplete answers
class _Port(LocalActuatorPort):
    """The vehicle's true actuator, with its inter-sample answer changed by ``edit``."""

    def __init__(self, act, edit):
        super().__init__(act)
        self.edit = edit

    def error_sets(self, du_max, ts, A_p, B_p, intersample=None):
        e = super().error_sets(du_max, ts, A_p, B_p, intersample)
        return self.edit(e)


@pytest.mark.parametrize("edit,match", [
    (lambda e: ErrorSetAnswer(e.W_x, e.W_u), "did not declare inter-sample"),
    (lambda e: ErrorSetAnswer(e.W_x, e.W_u, None, e.W_x_inter[:3], e.W_u_inter), "shape"),
    (lambda e: ErrorSetAnswer(e.W_x, e.W_u, None, -e.W_x_inter, e.W_u_inter), "negative"),
    (lambda e: ErrorSetAnswer(e.W_x, e.W_u, None, e.W_x_inter * 0.5, e.W_u_inter), "below its W_x"),
])
def test_incomplete_or_lying_inter_sample_answers_are_refused(edit, match):
    case, act = _load("vehicle_steering")
    from controller_node.design.build import model_for

    port = _Port(act, edit)
    decl = port.declare()
    model = model_for(case, decl)
    with pytest.raises(NegotiationError, match=match):
        negotiate(port, model, du_bar=case.du_max_list[0], limits=case.limits(), declaration=decl,
                  intersample=CELLS)


# ------------------------------------------------------------------ over Zenoh, a real actuator process
from helpers import actuator, ask, wait_alive, zenoh_session  # noqa: E402,F401  (fixture)


def test_intersample_bounds_over_zenoh_match_the_model_and_refuse_bad_requests(actuator):
    from controller_node.node.remote import ZenohActuatorPort
    from protocol.codec import decode, encode
    from protocol.keys import Keys
    from protocol.messages import ErrorCode, ErrorSetReply, ErrorSetRequest

    case, act = _load("vehicle_steering")
    du = case.du_max_list[2]
    _, port = actuator()
    _, port_r = actuator("--round-digits", "3", "--id", "rounded")
    s, s2 = zenoh_session(port), zenoh_session(port_r)
    try:
        keys = Keys()
        wait_alive(s, keys.liveliness)
        p = ZenohActuatorPort(s, keys, 5.0)
        ans = p.error_sets(du, case.ts, case.plant.A, case.plant.B, intersample=CELLS)
        local = LocalActuatorPort(act).error_sets(du, case.ts, case.plant.A, case.plant.B, CELLS)
        assert np.allclose(ans.W_x_inter, local.W_x_inter, rtol=1e-12)
        assert np.allclose(ans.W_u_inter, local.W_u_inter, rtol=1e-12)
        plain = p.error_sets(du, case.ts, case.plant.A, case.plant.B)
        assert plain.W_x_inter is None and np.allclose(plain.W_x, ans.W_x)
        base = dict(request_id="is-1", du_max=[float(du[0])], ts=case.ts, A_p=case.plant.A.tolist(),
                    B_p=case.plant.B.tolist())
        # the paper's request keeps its bytes: no intersample key on the wire
        assert b"intersample" not in encode(ErrorSetRequest(**base))
        good = msgpack.unpackb(encode(ErrorSetRequest(**base)))
        for bad in (0, 65, -3, 2.5, True, "10", [4]):
            kind, err = ask(s, keys.error_sets, msgpack.packb(dict(good, intersample=bad)))
            assert kind == "err" and err.code in (ErrorCode.BAD_VALUE, ErrorCode.BAD_FIELDS), (bad, err)
            assert "intersample" in err.message
        kind, err = ask(s, keys.error_sets, encode(ErrorSetRequest.model_construct(
            **dict(base, A_p=[[1e300, 0.0], [0.0, 1e300]], intersample=4)), revalidate=False))
        assert kind == "err" and err.code is ErrorCode.BAD_VALUE
        # the node still serves, and a valid request answers with one row per cell
        kind, data = ask(s, keys.error_sets, encode(ErrorSetRequest(**dict(base, intersample=4))))
        rep = decode(data, ErrorSetReply)
        assert kind == "ok" and len(rep.W_x_inter) == 4 and len(rep.W_u_inter) == 4
        # under disclosure control every bound is rounded up, never below the truth
        rk = Keys(actuator_id="rounded")
        wait_alive(s2, rk.liveliness)
        rounded = ZenohActuatorPort(s2, rk, 5.0).error_sets(du, case.ts, case.plant.A, case.plant.B, CELLS)
        assert np.all(rounded.W_x_inter >= local.W_x_inter) and np.all(rounded.W_u_inter >= local.W_u_inter)
        assert not np.allclose(rounded.W_x_inter, local.W_x_inter, rtol=1e-9)
    finally:
        s.close()
        s2.close()


def test_intersample_design_over_zenoh_two_processes(procs, tmp_path):
    """``controller-node run --designs robust-intersample`` against a real actuator process: the
    bounds cross the wire, the contract is accepted with the reply's issuer tag, and the truth
    (the actuator's bench) stays within every limit between samples."""
    import json
    import sys

    from casestudy.processes import free_port, node_env

    case, act = ROOT / "cases" / "servo.toml", ROOT / "cases" / "servo_actuator.toml"
    port = free_port()
    proc = procs.start_actuator(port, act, case, extra=["--id", "servo"])
    try:
        r = procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(case), "--connect",
                       f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0", "--out", str(tmp_path),
                       "--id", "servo", "--designs", "robust-intersample", "--contract", "10"],
                      env=node_env(), capture_output=True, text=True, timeout=240)
    finally:
        assert procs.stop(proc) == 0
    assert r.returncode == 0, r.stderr
    (run,) = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert run["design"] == "robust-intersample" and run["intersample_guarantee"] is True
    assert run["violations"] == 0 and run["intersample_max_ratio"] <= 1.0
