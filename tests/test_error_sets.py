"""The error sets of Section III-A are valid (never exceeded) and tight (attained within 1 %).

Tightness and validity are checked against the bench, an exact simulation of the true cascade (4),
not against the formula: the error's impulse response is measured by simulating a single command
step, the worst-case sign sequence is built from it, and the simulated error of that sequence is
compared with the declared bound. With a declared dc gain K_a the errors are those of the
controller's model with B_p K_a, and w_u is measured in the command's unit.

The blocked sums of error_sets._l1_impulse_sums are compared with the per-step loop they replaced
(kept below as the slow reference), and the too-slow refusal with the prediction that makes it
immediate.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest
from helpers import ACTUATOR, CASE, ROOT, random_actuator, random_plant

import actuator_node.core.error_sets as es
from actuator_node.core.error_sets import (
    ActuatorTooSlow,
    error_gains,
    error_sets,
    sampled_channels,
)
from actuator_node.core.errors import ModelError, RequestError
from actuator_node.core.model import ActuatorModel
from actuator_node.files import load_actuator
from actuator_node.sim.bench import Bench, PlantTruth, zoh
from controller_node.design.case import load_case
from protocol.config import ConfigError


def _errors(act, A_p, B_p, ts, dus: np.ndarray):
    """Simulate the cascade for the step sequence dus (T x m) from rest; return the per-step
    prediction errors w_x(k) = x_p(k+1) - A_m x_p(k) - B_m K_a u(k) and, in the command's unit,
    w_u(k) = (u_p(kT_s) - K_a u(k-1)) / |k| (K_a = diag(k) the declared dc gain, I if none: the
    controller's model uses B_p K_a)."""
    n_p, m = A_p.shape[0], B_p.shape[1]
    plant = PlantTruth(A_p, B_p, np.eye(n_p), np.zeros((n_p, m)))
    bench = Bench(plant, act, ts, substeps=1)
    k = act.gain_diagonal
    A_m, B_m = zoh(A_p, B_p * k, ts)   # B_p K_a
    u = np.zeros(m)
    wx, wu = [], []
    scale = 0.0
    for du in dus:
        v = u.copy()
        u = v + du
        x = bench.x_p
        wu.append((bench.u_p(u) - k * v) / np.abs(k))
        bench.apply(u)
        wx.append(bench.x_p - A_m @ x - B_m @ u)
        scale = max(scale, np.abs(x).max(), np.abs(u).max())
    # w_x is a difference of simulated states: its round-off grows with |x_p| (unstable plants)
    _errors.roundoff = 1e-13 * scale
    return np.array(wx), np.array(wu)


def _check_tight_and_valid(act, A_p, B_p, ts, du_max, rng, T=None):
    e = error_sets(act, A_p, B_p, ts, du_max)
    n_p, m = A_p.shape[0], B_p.shape[1]
    T = T or e.horizon + 5
    # impulse responses of w_x, w_u to a unit step of input j at k = 0 (measured by simulation)
    Hx = np.zeros((T, n_p, m))
    Hu = np.zeros((T, m, m))
    for j in range(m):
        d = np.zeros((T, m))
        d[0, j] = 1.0
        wx, wu = _errors(act, A_p, B_p, ts, d)
        Hx[:, :, j], Hu[:, :, j] = wx, wu
    # worst-case sign sequence for each component: du(T-1-t) = du_max * sign(H_t)
    for H, W, name in ((Hx, e.W_x, "W_x"), (Hu, e.W_u, "W_u")):
        for i in range(H.shape[1]):
            seq = (np.sign(H[:, i, :]) * du_max)[::-1]
            wx, wu = _errors(act, A_p, B_p, ts, seq)
            w = (wx if name == "W_x" else wu)[-1, i]
            assert abs(w) <= W[i] * (1 + 1e-9) + _errors.roundoff, f"{name}[{i}] exceeded: {abs(w)} > {W[i]}"
            assert abs(w) >= 0.99 * W[i], f"{name}[{i}] not tight: attained {abs(w)} of {W[i]}"
    # random admissible sequences never exceed the bound
    seq = rng.uniform(-1, 1, size=(3 * T, m)) * du_max
    wx, wu = _errors(act, A_p, B_p, ts, seq)
    assert np.all(np.abs(wx) <= e.W_x * (1 + 1e-9) + _errors.roundoff)
    assert np.all(np.abs(wu) <= e.W_u * (1 + 1e-9) + _errors.roundoff)
    return e


def test_case_study_matches_reference_numbers():
    act = load_actuator(ACTUATOR)
    case = load_case(CASE)
    e = error_sets(act, case.plant.A, case.plant.B, 0.3, [np.deg2rad(0.3)])
    # case-study.md: W_x = (0.0178 m/s, 0.0240 rad/s), W_u = 0.0041 rad at 0.3 degree
    np.testing.assert_allclose(e.W_x, [0.0178, 0.0240], rtol=0.01)
    np.testing.assert_allclose(e.W_u, [0.0041], rtol=0.01)
    assert e.tail_bound < 1e-9 * e.W_x.min()


def test_case_study_tight_and_valid():
    act = load_actuator(ACTUATOR)
    case = load_case(CASE)
    _check_tight_and_valid(act, case.plant.A, case.plant.B, 0.3, np.array([np.deg2rad(0.3)]),
                           np.random.default_rng(0))


@pytest.mark.parametrize("seed", range(6))
def test_random_siso_tight_and_valid(seed):
    rng = np.random.default_rng(seed)
    act = random_actuator(rng, int(rng.integers(1, 4)), 1)
    A_p, B_p = random_plant(rng, int(rng.integers(1, 4)), 1)
    _check_tight_and_valid(act, A_p, B_p, float(rng.uniform(0.05, 0.5)), rng.uniform(0.01, 0.1, 1), rng)


@pytest.mark.parametrize("seed", range(4))
def test_random_mimo_tight_and_valid(seed):
    rng = np.random.default_rng(100 + seed)
    m = int(rng.integers(2, 4))
    act = random_actuator(rng, int(rng.integers(m, m + 3)), m, with_D=(seed % 2 == 1))
    A_p, B_p = random_plant(rng, int(rng.integers(2, 4)), m)
    _check_tight_and_valid(act, A_p, B_p, float(rng.uniform(0.05, 0.4)), rng.uniform(0.01, 0.1, m), rng)


@pytest.mark.parametrize("seed", range(10))
def test_exact_bound_never_larger_than_paper(seed):
    rng = np.random.default_rng(200 + seed)
    m = int(rng.integers(1, 3))
    act = random_actuator(rng, int(rng.integers(m, m + 3)), m)
    A_p, B_p = random_plant(rng, int(rng.integers(1, 4)), m)
    e = error_sets(act, A_p, B_p, float(rng.uniform(0.05, 0.5)), rng.uniform(0.01, 0.1, m))
    assert np.all(e.W_x <= e.W_x_paper * (1 + 1e-9))
    assert np.all(e.W_u <= e.W_u_paper * (1 + 1e-9))


def test_case_study_paper_bound_is_strictly_looser():
    act = load_actuator(ACTUATOR)
    case = load_case(CASE)
    e = error_sets(act, case.plant.A, case.plant.B, 0.3, [0.005])
    assert e.W_x_paper[1] > 1.2 * e.W_x[1]


def test_linear_in_du_max():
    act = load_actuator(ACTUATOR)
    case = load_case(CASE)
    a = error_sets(act, case.plant.A, case.plant.B, 0.3, [0.002])
    b = error_sets(act, case.plant.A, case.plant.B, 0.3, [0.006])
    np.testing.assert_allclose(b.W_x, 3 * a.W_x, rtol=1e-9)
    np.testing.assert_allclose(b.W_u, 3 * a.W_u, rtol=1e-9)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(ts=0.0), "ts"),
        (dict(ts=-0.3), "ts"),
        (dict(ts=float("nan")), "ts"),
        (dict(du_max=[0.0]), "du_max"),
        (dict(du_max=[-1e-3]), "du_max"),
        (dict(du_max=[float("inf")]), "du_max"),
        (dict(du_max=[0.1, 0.1]), "du_max"),
        (dict(B_p=[[1.0, 2.0], [3.0, 4.0]]), "B_p"),
        (dict(A_p=[[1.0, 2.0]]), "A_p"),
        (dict(A_p=[[float("nan"), 0.0], [0.0, 1.0]]), "A_p"),
    ],
)
def test_bad_arguments_name_the_field(kwargs, field):
    act = load_actuator(ACTUATOR)
    case = load_case(CASE)
    args = dict(A_p=case.plant.A, B_p=case.plant.B, ts=0.3, du_max=[0.005])
    args.update(kwargs)
    with pytest.raises(RequestError, match=field):
        error_sets(act, args["A_p"], args["B_p"], args["ts"], args["du_max"])


# ------------------------------------------------------------------ blocked sums (issue 7)

def _reference_l1_sums(Ls, Abar, R):
    """The per-step loop that _l1_impulse_sums replaced (verbatim but for the refusal messages):
    the slow reference for the blocked sums."""
    n = Abar.shape[0]
    rho = float(np.max(np.abs(np.linalg.eigvals(Abar))))
    if not rho < es.MAX_SPECTRAL_RADIUS:
        raise RequestError("too slow")
    P = np.eye(n)
    S_b = 0.0
    for _ in range(es.MAX_HORIZON):
        S_b += np.sqrt(np.sum(P * P))
        P = P @ Abar
        q = np.sqrt(np.sum(P * P))
        if q <= 0.5:
            break
    else:
        raise RequestError("too slow")
    K = S_b / (1.0 - q)
    Lall = np.vstack(Ls)
    scale = np.linalg.norm(Lall, axis=1)[:, None] * np.linalg.norm(R, axis=0)[None, :] * K
    total = np.zeros((Lall.shape[0], R.shape[1]))
    X = R.copy()
    Ap = np.eye(n)
    for T in range(1, es.MAX_HORIZON + 1):
        total += np.abs(Lall @ X)
        X = Abar @ X
        Ap = Ap @ Abar
        tail = scale * np.sqrt(np.sum(Ap * Ap))
        if np.all(tail <= np.maximum(es.TAIL_REL_TOL * total, es.TAIL_ABS_TOL)):
            break
    else:
        raise RequestError("too slow")
    cuts = np.cumsum([0] + [L.shape[0] for L in Ls])
    sums = [(total + tail)[i:j] for i, j in zip(cuts[:-1], cuts[1:])]
    tails = [tail[i:j] for i, j in zip(cuts[:-1], cuts[1:])]
    return sums, T, tails


def _sum_operands(act, A_p, B_p, ts):
    ch = sampled_channels(act, A_p, B_p, ts)
    return [ch.Phi_c, act.C, np.eye(act.n)], ch.Abar_a, ch.Abar_a @ ch.G


def _first_order(tau: float, k: float = 1.0) -> ActuatorModel:
    """u_p = k / (tau s + 1) u."""
    return ActuatorModel.from_matrices([[-1.0 / tau]], [[1.0 / tau]], [[k]], None, [-1.0], [1.0],
                                       dc_gain=None if k == 1.0 else [k])


def _resonant_slow(lam: float, coupling: float) -> ActuatorModel:
    """Two states, a double pole at -lam with a large coupling: |Abar^t| first grows by the coupling
    times t, so the horizon is far above the spectral-radius prediction (which stays a lower bound)."""
    A = np.array([[-lam, coupling], [0.0, -lam]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[0.0, 1.0]])
    C = C / (C @ -np.linalg.solve(A, B))
    return ActuatorModel.from_matrices(A, B, C, None, [-1.0], [1.0])


def _assert_same_sums(act, A_p, B_p, ts):
    Ls, Abar, R = _sum_operands(act, A_p, B_p, ts)
    want, T_want, tail_want = _reference_l1_sums(Ls, Abar, R)
    got, T_got, tail_got = es._l1_impulse_sums(Ls, Abar, R, ts)
    assert T_got == T_want
    for a, b in zip(got + tail_got, want + tail_want):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300)
    return T_got


def _cases():
    case = load_case(CASE)
    yield "vehicle", load_actuator(ACTUATOR), case.plant.A, case.plant.B, 0.3
    for seed in range(12):
        rng = np.random.default_rng(300 + seed)
        m = int(rng.integers(1, 4))
        act = random_actuator(rng, int(rng.integers(m, m + 4)), m, with_D=bool(seed % 2))
        A_p, B_p = random_plant(rng, int(rng.integers(1, 5)), m)
        yield f"random-{seed}", act, A_p, B_p, float(rng.uniform(0.01, 0.5))
    yield "first-order-slow", _first_order(40.0), case.plant.A, case.plant.B, 0.3
    yield "resonant-slow", _resonant_slow(0.02, 50.0), np.array([[-1.0]]), np.array([[1.0]]), 1.0


@pytest.mark.parametrize("name, act, A_p, B_p, ts", list(_cases()), ids=lambda v: v if isinstance(v, str) else "")
def test_blocked_sums_equal_the_per_step_loop(name, act, A_p, B_p, ts):
    T = _assert_same_sums(act, A_p, B_p, ts)
    if name == "vehicle":
        assert T == 42


def test_blocked_sums_over_many_small_blocks(monkeypatch):
    """Memory cap forcing blocks of 16 terms (the base block then doubles): same result."""
    case = load_case(CASE)
    monkeypatch.setattr(es, "BLOCK_ELEMS", 1)
    for act, A_p, B_p, ts in ((load_actuator(ACTUATOR), case.plant.A, case.plant.B, 0.3),
                              (_first_order(5.0), case.plant.A, case.plant.B, 0.3),
                              (_resonant_slow(0.05, 20.0), np.array([[-1.0]]), np.array([[1.0]]), 1.0)):
        _assert_same_sums(act, A_p, B_p, ts)


def test_powers_by_repeated_squaring():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(3, 3)) * 0.4
    for B in (1, 2, 3, 7, 8, 33):
        P = es._powers(A, B)
        for t in range(B):
            np.testing.assert_allclose(P[t], np.linalg.matrix_power(A, t), rtol=1e-13, atol=1e-15)
    blocks = es._power_blocks(A, 5, 16)
    for _ in range(5):
        t0, P = next(blocks)
        for s in range(len(P)):
            np.testing.assert_allclose(P[s], np.linalg.matrix_power(A, t0 + s), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("rel_tol", [es.TAIL_REL_TOL, 1e-3])
def test_tail_bound_is_rigorous(monkeypatch, rel_tol):
    """Truncated sum + tail bound >= the sum over ten times as many terms (with a loose tolerance
    the tail is large, so this tests the bound itself, not round-off)."""
    monkeypatch.setattr(es, "TAIL_REL_TOL", rel_tol)
    case = load_case(CASE)
    for act, A_p, B_p, ts in ((load_actuator(ACTUATOR), case.plant.A, case.plant.B, 0.3),
                              (_first_order(3.0), case.plant.A, case.plant.B, 0.3),
                              (_resonant_slow(0.3, 10.0), np.array([[-1.0]]), np.array([[1.0]]), 1.0),
                              *((random_actuator(np.random.default_rng(s), 3, 2, with_D=True),
                                 *random_plant(np.random.default_rng(s + 50), 3, 2), 0.2) for s in range(3))):
        Ls, Abar, R = _sum_operands(act, A_p, B_p, ts)
        sums, T, tails = es._l1_impulse_sums(Ls, Abar, R, ts)
        Lall = np.vstack(Ls)
        long = np.zeros((Lall.shape[0], R.shape[1]))
        X = R.copy()
        for _ in range(10 * T + 100):
            long += np.abs(Lall @ X)
            X = Abar @ X
        got, tail = np.vstack(sums), np.vstack(tails)
        assert np.all(got >= long * (1 - 1e-14)), "declared sums below a longer truncated sum"
        assert np.all(got - tail <= long * (1 + 1e-14)), "the truncated part exceeds the true sum"
        if rel_tol > 1e-6:
            assert np.max(long - (got - tail)) > 0, "the tail is not exercised"


def test_predicted_horizon_is_a_lower_bound():
    for _, act, A_p, B_p, ts in _cases():
        Ls, Abar, R = _sum_operands(act, A_p, B_p, ts)
        Lall = np.vstack(Ls)
        lr = np.linalg.norm(Lall, axis=1)[:, None] * np.linalg.norm(R, axis=0)[None, :]
        rho = float(np.max(np.abs(np.linalg.eigvals(Abar))))
        _, T_min = es.predicted_horizons(rho, lr, Abar.shape[0])
        _, T, _ = es._l1_impulse_sums(Ls, Abar, R, ts)
        assert 1 <= T_min <= T
    # for a first-order actuator the prediction is the horizon (to a step)
    case = load_case(CASE)
    act = _first_order(40.0)
    Ls, Abar, R = _sum_operands(act, case.plant.A, case.plant.B, 0.3)
    lr = np.linalg.norm(np.vstack(Ls), axis=1)[:, None] * np.linalg.norm(R, axis=0)[None, :]
    _, T_min = es.predicted_horizons(float(Abar[0, 0]), lr, 1)
    assert error_gains(act, case.plant.A, case.plant.B, 0.3).horizon - T_min in (0, 1)


def _no_loop(*args, **kwargs):
    raise AssertionError("the blocked sums ran: a too-slow actuator must be refused before them")


@pytest.mark.parametrize("tau", [1e3, 1e4, 1e6, 1e8])
def test_too_slow_refused_before_any_loop(monkeypatch, tau):
    """rho >= MAX_SPECTRAL_RADIUS (tau = 1e6, 1e8 at ts = 0.3 s) or a predicted horizon above
    MAX_HORIZON (tau = 1e3, 1e4): refused from the spectral radius alone, no sums computed."""
    monkeypatch.setattr(es, "_power_blocks", _no_loop)
    case = load_case(CASE)
    act = _first_order(tau)
    rho = math.exp(-0.3 / tau)
    with pytest.raises(ActuatorTooSlow) as info:
        error_sets(act, case.plant.A, case.plant.B, 0.3, [0.01])
    msg = str(info.value)
    assert msg.startswith("ts: ") and isinstance(info.value, RequestError)
    assert "too slow for this sampling period; use a longer T_s" in msg
    assert f"{es.MAX_HORIZON} sampling periods" in msg and "6000 s at ts = 0.3 s" in msg
    # nothing about the private dynamics: no spectral radius, no time constant
    assert "spectral" not in msg and "radius" not in msg
    for digits in (f"{rho:.6f}", f"{rho:.4f}", f"{tau:g}", f"{1 / tau:g}"):
        assert digits not in msg


def test_too_slow_beyond_the_prediction_refused_at_the_cap():
    """The prediction is a lower bound: a resonant actuator passes it and is refused when the
    blocked sums reach MAX_HORIZON, with the same message."""
    act = _resonant_slow(0.003, 1e3)
    A_p, B_p = np.array([[-1.0]]), np.array([[1.0]])
    Ls, Abar, R = _sum_operands(act, A_p, B_p, 1.0)
    lr = np.linalg.norm(np.vstack(Ls), axis=1)[:, None] * np.linalg.norm(R, axis=0)[None, :]
    rho = float(np.max(np.abs(np.linalg.eigvals(Abar))))
    assert max(es.predicted_horizons(rho, lr, 2)) <= es.MAX_HORIZON
    with pytest.raises(ActuatorTooSlow, match=r"^ts: the actuator is too slow for this sampling period; "
                                              r"use a longer T_s \(.*20000 sampling periods, 20000 s at ts = 1 s\)$"):
        error_gains(act, A_p, B_p, 1.0)
    with pytest.raises(RequestError, match="too slow"):
        _reference_l1_sums(Ls, Abar, R)   # the per-step loop refuses it too


def test_slow_but_accepted_horizon_near_the_benchmark():
    """The benchmark's slow actuator (tau = 151.3 s at ts = 0.3 s): T = 11,613 terms, accepted."""
    case = load_case(CASE)
    g = error_gains(_first_order(151.3), case.plant.A, case.plant.B, 0.3)
    assert 11_000 < g.horizon < es.MAX_HORIZON


# ------------------------------------------------------------------ declared dc gain (issue 7)

PUMP = """\
[actuator]
description = "pump: command in volts, output in litres per second"
source = "supplier data sheet, first-order fit"
A = [[-4.0]]
B = [[4.0]]
C = [[{c}]]
u_min = [0.0]
u_max = [10.0]
{extra}
"""


def _pump_file(tmp_path, c=2.5, extra="dc_gain = [2.5]"):
    p = tmp_path / "pump.toml"
    text = PUMP.format(c=c, extra=extra)
    if extra.startswith("source ="):   # replaces the template's source line
        text = text.replace('source = "supplier data sheet, first-order fit"\n', "")
    p.write_text(text)
    return p


def _with_gain(act: ActuatorModel, k) -> ActuatorModel:
    """The same dynamics with dc gain diag(k): C and D scaled row-wise, k declared."""
    k = np.asarray(k, float)
    return ActuatorModel.from_matrices(act.A, act.B, k[:, None] * act.C, k[:, None] * act.D, act.u_min, act.u_max,
                                       dc_gain=k)


def test_pump_with_declared_gain_loads_and_scales_w_u(tmp_path):
    pump = load_actuator(_pump_file(tmp_path))
    np.testing.assert_array_equal(pump.dc_gain, [2.5])
    unit = load_actuator(_pump_file(tmp_path, c=1.0, extra=""))
    assert unit.dc_gain is None
    case = load_case(CASE)
    A_p, B_p, ts, du = case.plant.A, case.plant.B, 0.3, [0.01]
    e = error_sets(pump, A_p, B_p, ts, du)
    # W_u in the command's unit: the plant-input error (2.5 times the unit pump's) over |k| = 2.5
    a = math.exp(-4.0 * ts)
    np.testing.assert_allclose(e.W_u, [0.01 * a / (1 - a)], rtol=1e-9)
    np.testing.assert_allclose(e.W_u, error_sets(unit, A_p, B_p, ts, du).W_u, rtol=1e-12)
    # W_x: the unit pump on the plant channel B_p K_a, the model the controller uses
    np.testing.assert_allclose(e.W_x, error_sets(unit, A_p, B_p * 2.5, ts, du).W_x, rtol=1e-12)
    np.testing.assert_allclose(e.W_x, 2.5 * error_sets(unit, A_p, B_p, ts, du).W_x, rtol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_declared_gain_scales_exactly(seed):
    rng = np.random.default_rng(400 + seed)
    m = int(rng.integers(1, 4))
    act = random_actuator(rng, int(rng.integers(m, m + 3)), m, with_D=bool(seed % 2))
    k = rng.uniform(0.2, 5.0, m) * rng.choice([-1.0, 1.0], m)
    A_p, B_p = random_plant(rng, int(rng.integers(1, 4)), m)
    du = rng.uniform(0.01, 0.1, m)
    e_k = error_sets(_with_gain(act, k), A_p, B_p, 0.2, du)
    e_1 = error_sets(act, A_p, B_p * k, 0.2, du)
    for name in ("W_x", "W_u", "W_x_paper", "W_u_paper"):
        np.testing.assert_allclose(getattr(e_k, name), getattr(e_1, name), rtol=1e-11, err_msg=name)
    assert e_k.horizon == e_1.horizon


def test_wrong_declared_gain_names_the_field(tmp_path):
    with pytest.raises(ConfigError, match=r"actuator\.dc_gain: declared \[2\.4\] but the model's dc gain "
                                          r"C\(-A\^-1\)B \+ D is \[\[2\.5\]\]"):
        load_actuator(_pump_file(tmp_path, extra="dc_gain = [2.4]"))


def test_undeclared_non_unit_gain_mentions_dc_gain(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_actuator(_pump_file(tmp_path, extra=""))
    msg = str(info.value)
    assert "is not the identity" in msg and "the paper requires unit dc gain" in msg
    assert "dc_gain = [2.5]" in msg and "\n" not in msg
    # a gain that is not diagonal cannot be declared; the hint says what can
    with pytest.raises(ModelError, match=r"dc_gain = \[k_1, \.\.\., k_m\]"):
        ActuatorModel.from_matrices(-np.eye(2), np.eye(2), [[1.0, 0.5], [0.0, 1.0]], None, [-1, -1], [1, 1])


@pytest.mark.parametrize(
    "extra, match",
    [
        ("dc_gain = [0.0]", r"actuator\.dc_gain: every entry must be nonzero"),
        ("dc_gain = [nan]", r"actuator\.dc_gain: contains NaN or infinity"),
        ("dc_gain = [inf]", r"actuator\.dc_gain: contains NaN or infinity"),
        ("dc_gain = [2.5, 2.5]", r"actuator\.dc_gain: expected 1 value\(s\), got 2"),
        ('dc_gain = ["2.5"]', r"actuator\.dc_gain: entries must be numbers"),
        ("dc_gain = [true]", r"actuator\.dc_gain: entries must be numbers"),
        ("dc_gains = [2.5]", r"unknown field actuator\.dc_gains \(known: A, B, C, D, dc_gain, description, "
                             r"source, u_max, u_min\)"),
        ("source = 3", r"actuator\.source: expected a string"),
    ],
)
def test_bad_actuator_file_fields(tmp_path, extra, match):
    with pytest.raises(ConfigError, match=match):
        load_actuator(_pump_file(tmp_path, extra=extra))


def test_declared_gain_within_tolerance_relative_to_its_size(tmp_path):
    # 1e-6 relative to the gain's size: a 400x gain rounded in the 7th digit is still accepted
    p = tmp_path / "big.toml"
    p.write_text(PUMP.format(c=400.0002, extra="dc_gain = [400.0]"))
    assert load_actuator(p).dc_gain.tolist() == [400.0]
    p.write_text(PUMP.format(c=400.01, extra="dc_gain = [400.0]"))
    with pytest.raises(ConfigError, match=r"actuator\.dc_gain"):
        load_actuator(p)


def test_non_unit_gain_simulation_tight_and_valid():
    """The first-order pump of gain 2.5 on the vehicle's channel, driven through the bench (the
    controller's model uses B_p K_a): W_x, W_u never exceeded by random steps in Delta U, and
    attained by the worst-case sign sequences."""
    case = load_case(CASE)
    pump = _first_order(0.25, 2.5)
    e = _check_tight_and_valid(pump, case.plant.A, case.plant.B, 0.3, np.array([0.01]), np.random.default_rng(7))
    np.testing.assert_allclose(e.W_u, error_sets(_first_order(0.25), case.plant.A, case.plant.B, 0.3, [0.01]).W_u,
                               rtol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_random_non_unit_gain_mimo_tight_and_valid(seed):
    rng = np.random.default_rng(500 + seed)
    m = int(rng.integers(1, 4))
    act = random_actuator(rng, int(rng.integers(m, m + 3)), m, with_D=(seed % 2 == 1))
    act = _with_gain(act, rng.uniform(0.3, 4.0, m) * rng.choice([-1.0, 1.0], m))
    A_p, B_p = random_plant(rng, int(rng.integers(1, 4)), m)
    _check_tight_and_valid(act, A_p, B_p, float(rng.uniform(0.05, 0.4)), rng.uniform(0.01, 0.1, m), rng)


# ------------------------------------------------------------------ the command line (issues 7.2, 7.5)

def _cli(procs, *args):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return procs.run([sys.executable, "-m", "actuator_node", *map(str, args)], cwd=ROOT, env=env,
                     capture_output=True, text=True, timeout=120)


def test_cli_prints_horizon_and_declared_gain(procs, tmp_path):
    r = _cli(procs, "error-sets", "--actuator", _pump_file(tmp_path), "--plant", CASE, "--ts", 0.3, "--du-max", 0.01)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["dc_gain"] == [2.5] and doc["horizon"] >= 1
    r = _cli(procs, "error-sets", "--actuator", ACTUATOR, "--plant", CASE, "--ts", 0.3, "--du-max", 0.005236)
    doc = json.loads(r.stdout)
    assert doc["horizon"] == 42 and "dc_gain" not in doc


def test_run_command_pins_blas_to_one_thread(procs):
    """Both command lines start through protocol.cli.run_command, which limits numpy's and scipy's
    OpenBLAS to one thread (checked in a fresh process: the limit is process-wide)."""
    code = ("import json; from threadpoolctl import threadpool_info; from protocol.cli import run_command; "
            "run_command('t', lambda: print(json.dumps([(i['internal_api'], i['num_threads']) "
            "for i in threadpool_info()])) or 0)")
    r = procs.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                  capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    pools = json.loads(r.stdout)
    assert pools and all(n == 1 for _, n in pools), pools   # here: numpy's and scipy's OpenBLAS
    help_text = _cli(procs, "--help").stdout
    assert "BLAS" in help_text and "one thread" in help_text
