"""The controller's run-time loop: what moved off the latency path (ControlLoop.prepare and
_Stepper.after) changes nothing the loop computes or books."""

from __future__ import annotations

import numpy as np
from helpers import ACTUATOR, CASE

from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from casestudy.reproduce import LocalBench
from controller_node.core.loop import ControlLoop, _Stepper, drive
from controller_node.core.monitor import ContractMonitor
from controller_node.core.mpc.mpc import MPC
from controller_node.core.mpc.target import TargetCalculator
from controller_node.core.negotiation import negotiate
from controller_node.design.case import load_case


def _design(du_index: int = 2):
    case = load_case(CASE)
    model = case.plant.sampled(case.ts).incremental()
    neg = negotiate(LocalActuatorPort(load_actuator(ACTUATOR)), model, case.y_max, case.u_max,
                    case.du_max_list[du_index])
    mpc = MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon)

    def loop():
        target = TargetCalculator(model, neg.rci.C, case.references)
        return ControlLoop(mpc, model, case.reference, target, neg.contract.u_lo, neg.contract.u_hi, case.ts)

    return case, model, neg, loop


def _step_by_step(loop, bench, steps, monitor):
    """The loop as it ran before after() existed: check, record, step, in one call."""
    obs, xs, prev = bench.reset("ref"), [], None
    while obs.k < steps:
        if prev is not None:
            monitor.update(prev[0].k, prev[0].x_p, obs.u_held, obs.x_p)
        xs.append(obs.x_p)
        u = loop.step(obs.k, obs.x_p, obs.u_held)
        prev = (obs, u)
        obs = bench.apply("ref", obs.k, u)
    monitor.update(prev[0].k, prev[0].x_p, obs.u_held, obs.x_p)
    return np.array(xs)


def test_drive_with_after_books_what_the_plain_loop_books():
    """drive (whose stepper books each step in after(), and prepares the next target there) gives
    the same commands, states, records and monitor verdicts as the plain loop, also across a
    change of the request (the vehicle case's reference steps at 5 s)."""
    case, model, neg, make_loop = _design()
    steps = int(round(8.0 / case.ts))
    actuator = load_actuator(ACTUATOR)
    runs = []
    for use_drive in (True, False):
        loop, bench = make_loop(), LocalBench(case, actuator, 10)
        mon = ContractMonitor(model.sampled.A_m, model.sampled.B_m, neg.contract.W_x)
        if use_drive:
            xs = drive(loop, bench, "drv", steps, monitor=mon).x_p
        else:
            xs = _step_by_step(loop, bench, steps, mon)
        runs.append((xs, np.array([r.u for r in loop.records]), [r.target.tolist() for r in loop.records],
                     mon.checks, mon.breaches, mon.worst_ratio, list(loop.unreachable)))
    a, b = runs
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert a[3] == b[3] == steps and a[4] == b[4] and a[5] == b[5]
    assert len({tuple(t) for t in a[2]}) >= 2                 # the request did change on the way
    assert [(t, r.tolist()) for t, r, _ in a[6]] == [(t, r.tolist()) for t, r, _ in b[6]]


def test_prepare_is_used_only_for_its_own_instant():
    """prepare(k) computes step k's target ahead; a step at another instant ignores it, and the
    commands are the same with or without it."""
    case, model, neg, make_loop = _design()
    x = np.array([0.05, -0.02])
    k_jump = int(round(6.0 / case.ts))           # after the reference's step
    plain, ahead, wrong = make_loop(), make_loop(), make_loop()
    ahead.prepare(k_jump)
    wrong.prepare(0)                             # for instant 0, not k_jump
    u = [lp.step(k_jump, x) for lp in (plain, ahead, wrong)]
    assert np.array_equal(u[0], u[1]) and np.array_equal(u[0], u[2])
    assert plain.records[0].target.tolist() == wrong.records[0].target.tolist() == ahead.records[0].target.tolist()


def test_stepper_books_a_step_once_even_without_after():
    """A plant port that never calls after() still gets every step booked (the next call does it),
    and calling after() twice books nothing twice."""
    case, model, neg, make_loop = _design()
    st = _Stepper(make_loop(), 3)
    bench = LocalBench(case, load_actuator(ACTUATOR), 5)
    obs = bench.reset("s")
    u = st(obs)
    st.after()
    st.after()
    while u is not None:
        obs = bench.apply("s", obs.k, u)
        u = st(obs)
    assert st.ks == [0, 1, 2] and len(st.xs) == 3 and len(st.loop.records) == 3


def test_the_wires_lists_step_the_loop_as_arrays_do():
    """ControlLoop.step on the plant state's own lists (what the Zenoh lockstep loop passes) gives
    the same commands, records and counters, bit for bit, as on arrays: with held commands that
    match ours, that differ (counted as not applied), and with ints among the numbers."""
    import math

    import pytest

    case, model, neg, make_loop = _design()
    A, B = model.sampled.A_m, model.sampled.B_m
    a, b = make_loop(), make_loop()
    x = np.zeros(2)
    for k in range(40):
        held = a.v.copy()
        if k in (7, 8):
            held = held + 2e-3                     # the bench held another command
        if k == 9:
            held = held + 1e-13                    # within atol: applied
        xs, hs = x.tolist(), held.tolist()
        if k == 12:
            hs = [int(h) if h == int(h) else h for h in hs]
        ua, ub = a.step(k, x.copy(), held.copy()), b.step(k, xs, hs)
        assert ua.tobytes() == ub.tobytes(), k
        x = A @ x + B @ ua
    for ra, rb in zip(a.records, b.records):
        for fa, fb in zip(ra, rb):
            assert np.array_equal(fa, fb), (ra, rb)
    assert (a.commands_not_applied, a.infeasible_steps, a.left_C_steps) == \
           (b.commands_not_applied, b.infeasible_steps, b.left_C_steps)
    assert a.commands_not_applied == 2
    for bad, msg in (([math.nan, 0.0], "plant state must be 2 finite numbers"),
                     ([0.0, math.inf], "plant state must be 2 finite numbers")):
        with pytest.raises(ValueError, match=msg):
            make_loop().step(0, bad, [0.0])
    with pytest.raises(ValueError, match="NaN or infinity"):
        make_loop().step(0, [0.0, 0.0], [math.nan])
    with pytest.raises(ValueError):
        make_loop().step(0, ["a", 0.0], [0.0])
    with pytest.raises(ValueError):
        make_loop().step(0, [0.0, 0.0, 0.0], None)


def test_clip_gives_numpys_floats():
    """loop._clip, on Python floats, gives what np.minimum(np.maximum(...)) gives, NaN and signed
    zeros included."""
    from controller_node.core.loop import _clip

    rng = np.random.default_rng(3)
    special = [0.0, -0.0, np.nan, np.inf, -np.inf, 1e-300, 0.5, -0.5, 2.0, -2.0]
    for _ in range(3000):
        m = int(rng.integers(1, 4))
        pick = lambda: [float(rng.choice(special)) if rng.random() < 0.4 else float(rng.normal()) for _ in range(m)]
        du, v = pick(), pick()
        du_max = [abs(x) if not np.isnan(x) else 1.0 for x in pick()]
        lo = pick()
        hi = [max(a, b) if not (np.isnan(a) or np.isnan(b)) else b for a, b in zip(lo, pick())]
        with np.errstate(invalid="ignore"):        # inf - inf: NaN, as in the loop
            d = np.minimum(np.maximum(np.array(du), -np.array(du_max)), np.array(du_max))
            u = np.minimum(np.maximum(np.array(v) + d, np.array(lo)), np.array(hi))
            want_du = u - np.array(v)
        got_du, got_u = _clip(du, v, du_max, lo, hi)
        assert np.array(got_u).tobytes() == u.tobytes(), (du, v, du_max, lo, hi)
        assert np.array(got_du).tobytes() == want_du.tobytes()
