"""Switching between two agreed contracts during a loop (issue 9; controller_node.design.switching).

* Without the transition bounds a switch can violate a true constraint: from a state of C_S (the
  far-reaching contract's own set) after a history of the fast contract's steps, steps that C_S
  admits break the slip limit on the true cascade. The same state is outside T_0, so the
  switching design never switches there.
* With them, random reference sequences run on the true cascade with zero violations, through
  every switch, and every transition step stays in its T_s.
* The switching run reaches a setpoint only the small contract reaches, faster than it alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import ACTUATOR, CASE

from actuator_node.core.error_sets import error_sets
from actuator_node.core.port import LocalActuatorPort
from actuator_node.core.switching import switch_bounds
from actuator_node.files import load_actuator
from actuator_node.sim.bench import Bench, TruthMonitor, load_bench_case
from casestudy.reproduce import LocalBench
from controller_node.core.constraints import constraint_set
from controller_node.core.loop import drive
from controller_node.core.negotiation import NegotiationError
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.steps import admissible_inputs, input_interval
from controller_node.core.rci.transition import transition_sets
from controller_node.design.case import load_case
from controller_node.design.switching import (
    SwitchingLoop,
    build_switching,
    run_switching,
    switching_case,
)

BIG, SMALL = np.deg2rad([0.5]), np.deg2rad([0.1])


@pytest.fixture(scope="module")
def vehicle():
    return load_case(CASE), load_actuator(ACTUATOR)


def _histories(du: float, n: int) -> dict[str, np.ndarray]:
    """Step sequences of the fast contract (every step +-du): ramps and two alternations."""
    t = np.arange(n)
    return {"up": np.full(n, du), "down": np.full(n, -du), "alternating": du * (-1.0) ** t,
            "pairs": du * (-1.0) ** (t // 2)}


def test_switching_without_the_transition_bound_can_violate(vehicle):
    case, act = vehicle
    model = case.plant.sampled(case.ts).incremental()
    lim = case.limits(None, (act.u_min, act.u_max))
    es = error_sets(act, case.plant.A, case.plant.B, case.ts, SMALL)
    cs = constraint_set(model, lim, SMALL, es.W_x, es.W_u)
    C_S = maximal_rci(cs, progress=False).C
    L = admissible_inputs(cs, C_S)             # the steps C_S admits (what a naive switch relies on)
    sb = switch_bounds(act, case.plant.A, case.plant.B, case.ts, BIG, SMALL, 60)
    D = sb.dwell(0.02)
    C_D = maximal_rci(constraint_set(model, lim, SMALL, sb.W_x[D:].max(axis=0), sb.W_u[D:].max(axis=0)),
                      progress=False).C
    T0 = transition_sets(model, lim, SMALL, sb.W_x[:D], sb.W_u[:D], C_D)[0]
    bc = load_bench_case(CASE)
    n_p = case.plant.n
    found = []
    for i, x_star in enumerate(C_S.vertices()):
        for name, steps in _histories(BIG[0], 40).items():
            # commands ending at the vertex's v, every step of the fast contract
            v = x_star[n_p:]
            us = v - np.concatenate([np.cumsum(steps[::-1])[::-1][1:], [0.0]])[:, None]
            bench = Bench(bc.plant, act, bc.ts, substeps=10, u0=us[0] - steps[0])
            for u in us:
                bench.apply(u)
            # the plant at the vertex, the actuator where the fast steps left it (any pair is a state
            # of the cascade); the naive rule "x in C_S" says switch
            bench.x_s[:n_p] = x_star[:n_p]
            mon = TruthMonitor(bc.check)
            u, x = us[-1].copy(), x_star.copy()
            for s in range(15):
                lo, hi = input_interval(L, x, model.n)
                if lo > hi + 1e-12:
                    break
                u = u + hi                          # the largest step C_S admits
                mon.update(bench.apply(u))
                x = np.concatenate([bench.x_p, u])
            if mon.violations:
                found.append((i, name, mon.max_ratio.max(), T0.contains(x_star)))
    assert found, "no naive switch violated a constraint: the transition bound would not be shown to matter"
    print(f"\n{len(found)} naive switches violated a true constraint; worst ratio {max(f[2] for f in found):.4f}")
    # every one of them starts outside T_0: the switching design would not have switched there
    assert not any(f[3] for f in found), f"a violating switch started inside T_0: {found}"


def _random_reference(case, rng, n: int):
    t = np.concatenate([[0.0], np.sort(rng.uniform(0.3, 24.0, n - 1))])
    t = np.unique(np.round(t / case.ts) * case.ts)
    # alternately a request the fast contract reaches (|r| < 0.2) and one only the small one
    # reaches or nobody does (0.25 .. 0.3 rad/s, either sign)
    far = rng.uniform(0.25, 0.3, t.size) * rng.choice([-1.0, 1.0], t.size)
    vals = np.where(np.arange(t.size) % 2 == 1, far, rng.uniform(-0.2, 0.2, t.size))
    vals[0] = 0.0
    sig = dataclasses.replace(case.references[0], values=vals)
    return dataclasses.replace(case, ref_t=t, t_end=float(t[-1] + 8.0), references=(sig,))


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_random_reference_sequences_switch_with_zero_violations(vehicle, seed):
    case, act = vehicle
    c = _random_reference(case, np.random.default_rng(seed), 6)
    from controller_node.core.monitor import ContractMonitor

    sd = build_switching(c, LocalActuatorPort(act), BIG, SMALL, progress=False)
    mdl = sd.fast.model.sampled
    mon = ContractMonitor(mdl.A_m, mdl.B_m, sd.fast.negotiation.contract.W_x)
    loop = SwitchingLoop(sd, c.ts, monitor=mon)
    bench = LocalBench(c, act, 20)
    drive(loop, bench, f"random-{seed}", c.steps, monitor=mon)
    truth = bench.truth()
    # every true one-step error within the bound of its step (W_F, W^(s) in a transition, W^(>=D))
    assert mon.breaches == 0 and mon.checks == c.steps, mon.summary()
    assert truth.violations == 0 and truth.max_constraint_ratio <= 1 + 1e-9, truth
    assert loop.infeasible_steps == 0
    assert loop.left_C_steps == 0, "a transition step found the true state outside its T_s (or C)"
    assert len(loop.modes) == c.steps
    # switches alternate and every transition to the slow contract ran its D steps or was left for F
    assert all(a["to"] != b["to"] for a, b in zip(loop.switches, loop.switches[1:]))
    print(f"\nseed {seed}: {len(loop.switches)} switches, {loop.transition_steps} transition steps, "
          f"max ratio {truth.max_constraint_ratio:.4f}, worst error / its bound {mon.worst_ratio:.3f}")


def test_random_sequences_exercise_both_directions(vehicle):
    """The four sequences above, together, switch both ways (else they would prove little)."""
    case, act = vehicle
    dirs = set()
    for seed in (1, 2, 3, 4):
        c = _random_reference(case, np.random.default_rng(seed), 6)
        loop = SwitchingLoop(build_switching(c, LocalActuatorPort(act), BIG, SMALL, progress=False), c.ts)
        drive(loop, LocalBench(c, act, 2), "x", c.steps)
        dirs |= {(s["from"], s["to"]) for s in loop.switches}
    assert dirs == {("fast", "slow"), ("slow", "fast")}


def test_switching_reaches_what_only_the_small_contract_reaches_and_faster(vehicle):
    case, act = vehicle
    bench = LocalBench(case, act, 20)
    rec, compared = run_switching(case, LocalActuatorPort(act), bench, lambda _: bench.truth(), "t", progress=False)
    rec = rec.to_json()
    assert rec["design"] == "switching" and rec["violations"] == 0 and rec["infeasible_steps"] == 0
    assert [s["to"] for s in rec["switches"]][:2] == ["slow", "fast"]
    fast, slow = compared
    r = switching_case(case).references[0].values[1]
    # the fast contract alone never gets within the band of 0.275 rad/s; the slow one does, later
    assert fast["response"][0]["response_time"] is None
    t_slow, t_sw = slow["response"][0]["response_time"], rec["response"][0]["response_time"]
    assert t_slow is not None and t_sw is not None and t_sw < t_slow, (t_sw, t_slow)
    assert rec["response"][0]["value_before_next"] > fast["response"][0]["value_before_next"] + 0.02
    assert abs(rec["response"][0]["value_before_next"] - r) < 0.01
    assert fast["violations"] == 0 and slow["violations"] == 0
    assert rec["contracts_used"] == ["fast", "slow"]


class _LyingPort(LocalActuatorPort):
    """Declares transition bounds below its own W_S: inconsistent, must be refused."""

    def switch_bounds(self, *a, **kw):
        sb = super().switch_bounds(*a, **kw)
        return dataclasses.replace(sb, W_x=sb.W_x * 0.5)


class _ShortPort(LocalActuatorPort):
    """Answers fewer rows than asked."""

    def switch_bounds(self, *a, **kw):
        sb = super().switch_bounds(*a, **kw)
        return dataclasses.replace(sb, W_x=sb.W_x[:3], W_u=sb.W_u[:3])


@pytest.mark.parametrize("port_cls, text", [(_LyingPort, "below its own"), (_ShortPort, "shapes")])
def test_switching_refuses_bad_transition_bounds(vehicle, port_cls, text):
    case, act = vehicle
    with pytest.raises(NegotiationError, match=text):
        build_switching(case, port_cls(act), BIG, SMALL, progress=False)


# ------------------------------------------------------------------ over Zenoh, real processes
from helpers import actuator, ask, wait_alive, zenoh_session  # noqa: E402,F401  (fixture)


def test_switch_bounds_over_zenoh_match_the_model_and_refuse_bad_requests(actuator, vehicle, tmp_path):
    from controller_node.node.errors import RemoteError
    from controller_node.node.remote import ZenohActuatorPort
    from protocol.codec import encode
    from protocol.keys import Keys
    from protocol.messages import MAX_SWITCH_STEPS, ErrorCode, SwitchBoundsRequest

    case, act = vehicle
    menu = tmp_path / "menu.toml"
    menu.write_text(f"[[offer]]\nts = {case.ts}\ndu_max = [{float(BIG[0])!r}]\n[[offer]]\nts = {case.ts}\n"
                    f"du_max = [{float(SMALL[0])!r}]\n")
    _, port = actuator()
    _, port_menu = actuator("--menu", str(menu), "--round-digits", "3", "--id", "menu")
    s, s2 = zenoh_session(port), zenoh_session(port_menu)
    try:
        keys = Keys()
        wait_alive(s, keys.liveliness)
        p = ZenohActuatorPort(s, keys, 5.0)
        rep = p.switch_bounds(BIG, SMALL, case.ts, case.plant.A, case.plant.B, 30)
        local = switch_bounds(act, case.plant.A, case.plant.B, case.ts, BIG, SMALL, 30)
        assert np.allclose(rep.W_x, local.W_x, rtol=1e-12) and np.allclose(rep.W_u, local.W_u, rtol=1e-12)
        assert np.allclose(rep.W_x_to, local.W_x_to, rtol=1e-12)
        base = dict(request_id="sw-1", du_from=[float(BIG[0])], du_to=[float(SMALL[0])], ts=case.ts,
                    A_p=case.plant.A.tolist(), B_p=case.plant.B.tolist(), steps=5)
        bad = [
            (dict(base, du_to=[0.1, 0.1], du_from=[0.1, 0.1], B_p=[[1.0, 0.0], [0.0, 1.0]]), ErrorCode.BAD_DIMENSIONS),
            (dict(base, A_p=[[1e300, 0.0], [0.0, 1e300]]), ErrorCode.BAD_VALUE),
        ]
        for fields, code in bad:
            kind, err = ask(s, keys.switch_bounds, encode(SwitchBoundsRequest.model_construct(**fields),
                                                          revalidate=False))
            assert kind == "err" and err.code is code, (fields, err)
        for raw in (b"", b"\x81", encode(SwitchBoundsRequest.model_construct(**dict(base, steps=MAX_SWITCH_STEPS + 1)),
                                         revalidate=False)):
            kind, err = ask(s, keys.switch_bounds, raw)
            assert kind == "err" and err.code is not ErrorCode.INTERNAL, err
        # under disclosure control: only menu pairs, every bound rounded up (never below the truth)
        mk = Keys(actuator_id="menu")
        wait_alive(s2, mk.liveliness)
        pm = ZenohActuatorPort(s2, mk, 5.0)
        rm = pm.switch_bounds(BIG, SMALL, case.ts, case.plant.A, case.plant.B, 30)
        assert np.all(np.array(rm.W_x) >= local.W_x) and np.all(np.array(rm.W_u) >= local.W_u)
        with pytest.raises(RemoteError, match="menu"):
            pm.switch_bounds(BIG, SMALL * 2, case.ts, case.plant.A, case.plant.B, 30)
        # the node still serves; a switch up is within the larger contract's W at once
        up = p.switch_bounds(SMALL, BIG, case.ts, case.plant.A, case.plant.B, 3)
        assert np.all(np.array(up.W_x) <= np.array(up.W_x_to) * (1 + 1e-12))
    finally:
        s.close()
        s2.close()


def test_switching_design_over_zenoh_two_processes(procs, actuator, tmp_path):
    """``controller-node run --designs switching`` against a real actuator process: the record that
    make demo shows, with the bench's verdict (true cascade, every command checked against the
    accepted fast contract) and fig6_switching.png."""
    import json

    _, port = actuator()
    out = tmp_path / "out"
    proc = procs.controller(port, out, "--designs", "switching")
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-3000:]
    doc = json.loads((out / "summary.json").read_text())
    (rec,) = doc["runs"]
    assert rec["design"] == "switching" and doc["transport"] == "zenoh" and doc["complete"]
    assert rec["violations"] == 0 and rec["infeasible_steps"] == 0 and rec["max_constraint_ratio"] <= 1
    assert rec["contracts_used"] == ["fast", "slow"] and [s["to"] for s in rec["switches"]] == ["slow", "fast"]
    assert [c["du_max"][0] for c in rec["contracts"]] == pytest.approx([BIG[0], SMALL[0]])
    assert rec["contract_monitor"]["breaches"] == 0
    assert all(c["violations"] == 0 for c in rec["compared"])
    assert rec["response"][0]["response_time"] < rec["compared"][1]["response"][0]["response_time"]
    assert any("switch fast -> slow" in e for e in doc["events"])
    assert (out / "fig6_switching.png").stat().st_size > 10_000


def test_switching_on_a_case_it_was_not_tuned_on(tmp_path):
    """The servo (a third-order plant, Delta U in N m per step) with a [switching] table of its own:
    the design builds, switches both ways, keeps every true constraint, and reaches the request that
    the fast contract alone cannot hold (its holdable maximum is 0.930 rad/s)."""
    from casestudy.cases import resolve_case

    case_path, act_path = resolve_case("servo", None)
    text = case_path.read_text() + ("\n[switching]\ndu_max = [[20.0], [5.0]]\nt = [0.0, 0.5, 8.0]\n"
                                    "omega_L = [0.0, 1.0, -0.5]\nt_end = 14.0\n")
    p = tmp_path / "servo_switching.toml"
    p.write_text(text)
    case, act = load_case(p), load_actuator(act_path)
    bench = LocalBench(case, act, 10)
    rec, compared = run_switching(case, LocalActuatorPort(act), bench, lambda _: bench.truth(), "servo", progress=False)
    rec = rec.to_json()
    assert rec["violations"] == 0 and rec["infeasible_steps"] == 0 and rec["steps_outside_C"] == 0
    assert [s["to"] for s in rec["switches"]] == ["slow", "fast"]
    fast, slow = compared
    assert fast["response"][0]["response_time"] is None and rec["response"][0]["response_time"] is not None
    assert abs(rec["response"][0]["value_before_next"] - 1.0) < 0.01
