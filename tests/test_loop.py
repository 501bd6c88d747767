"""The controller's run-time loop: what moved off the latency path (ControlLoop.prepare and
_Stepper.after) changes nothing the loop computes or books."""

from __future__ import annotations

import numpy as np

from actuator_node.model import load_actuator
from actuator_node.port import LocalActuatorPort
from casestudy.reproduce import LocalBench
from controller_node.loop import ControlLoop, _Stepper, drive
from controller_node.monitor import ContractMonitor
from controller_node.mpc import MPC
from controller_node.negotiation import negotiate
from controller_node.plant import load_case

from helpers import ACTUATOR, CASE


def _design(du_index: int = 2):
    case = load_case(CASE)
    model = case.plant.sampled(case.ts).incremental()
    neg = negotiate(LocalActuatorPort(load_actuator(ACTUATOR)), model, case.y_max, case.u_max,
                    case.du_max_list[du_index])
    mpc = MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon)

    def loop():
        return ControlLoop(mpc, model, case.reference, case.ref_index, neg.contract.u_lo, neg.contract.u_hi, case.ts)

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
            xs = drive(loop, bench, "drv", steps, monitor=mon)["x_p"]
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
