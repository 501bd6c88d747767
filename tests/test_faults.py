"""Faults on real processes: absent, frozen and killed actuators, a killed controller, lost and
stale messages, restarts, and contract breaches both ways. No mocks of Zenoh.

Elapsed-time checks here are liveness bounds ("nothing hangs"), generous by a factor of several,
not performance assertions.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
import zenoh
from helpers import (  # noqa: F401
    ACTUATOR,
    CASE,
    ROOT,
    ControllerSession,
    actuator,
    genuine_state,
    wait_alive,
    zenoh_session,
)
from helpers import ask as ask_bytes

from casestudy.processes import free_port
from controller_node.core.monitor import ContractMonitor
from controller_node.core.mpc.target import TargetCalculator
from controller_node.core.negotiation import negotiate
from controller_node.design.case import load_case
from controller_node.node.bench import ZenohBench
from controller_node.node.errors import (
    ActuatorUnavailable,
    BenchProtocolError,
    RemoteError,
)
from controller_node.node.remote import ZenohActuatorPort
from protocol.auth import command_tag, new_session_key, request_tag, state_tag, tag_ok
from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import Command, ContractAck, LoopStart, PlantState
from protocol.session import make_config

KEYS = Keys()
SLOW = ROOT / "tests" / "data" / "slow_actuator.toml"
case = load_case(CASE)
model = case.plant.sampled(case.ts).incremental()
DU = np.array([np.deg2rad(0.3)])


def ask(session, key, msg, timeout=5.0):
    """helpers.ask with ``msg`` encoded: ("ok", decoded reply) or ("err", ErrorReply)."""
    kind, value = ask_bytes(session, key, encode(msg), timeout)
    return kind, decode(value) if kind == "ok" else value


def session_key_from_tap(path) -> str:
    """The session key the controller process received in its ContractAck (read from its wire tap)."""
    keys = []
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if rec["node"] == "controller" and rec["dir"] == "reply-in" and rec["key"] == str(KEYS.contract):
            ack = decode(bytes.fromhex(rec["payload"]), ContractAck)
            if ack.accepted and ack.session_key:
                keys.append(ack.session_key)
    assert len(keys) == 1, f"expected one accepted contract in the controller's tap, got {len(keys)}"
    return keys[0]


class Recorder:
    """Collect decoded samples on a key (plant states, events) in the test process."""

    def __init__(self, session, key, text=False):
        self.items, self.text = [], text
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s):
        data = s.payload.to_bytes()
        self.items.append(data.decode() if self.text else decode(data))

    def wait(self, pred, timeout=20.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred(self.items):
                return True
            time.sleep(0.02)
        return False

    def close(self):
        self.sub.undeclare()


# --- negotiation faults ------------------------------------------------------------------------

@pytest.mark.parametrize("how", [signal.SIGSTOP, signal.SIGKILL], ids=["frozen", "killed"])
def test_actuator_fault_during_negotiation_times_out_with_retries(actuator, how):
    proc, port = actuator()
    s = zenoh_session(port)
    try:
        wait_alive(s, KEYS.liveliness)
        p = ZenohActuatorPort(s, KEYS, timeout=0.3, retries=2)
        assert p.declare().u_max.tolist() == [0.5]
        os.kill(proc.pid, how)
        t0 = time.monotonic()
        with pytest.raises(ActuatorUnavailable, match="after 3 attempts"):
            p.error_sets(DU, case.ts, case.plant.A, case.plant.B)
        # 3 attempts of 0.3 s plus backoff 0.2 + 0.4 s: bounded, nothing hangs
        assert time.monotonic() - t0 < 6.0
        if how == signal.SIGSTOP:
            os.kill(proc.pid, signal.SIGCONT)       # thawed, it serves again
            p2 = ZenohActuatorPort(s, KEYS, timeout=5, retries=0)
            np.testing.assert_allclose(p2.error_sets(DU, case.ts, case.plant.A, case.plant.B).W_x,
                                       [0.0178, 0.0240], rtol=0.01)
    finally:
        s.close()


def test_controller_process_exits_clearly_when_actuator_freezes(procs, actuator, tmp_path):
    proc, port = actuator()
    obs = zenoh_session(port)
    seen = threading.Event()
    sub = obs.liveliness().declare_subscriber(KEYS.any_controller_liveliness, lambda s: seen.set())
    ctl = procs.controller(port, tmp_path, "--timeout", "0.4", "--retries", "1", "--wait", "5")
    try:
        assert seen.wait(20), "controller never declared its liveliness token"
        os.kill(proc.pid, signal.SIGSTOP)
        out, err = ctl.communicate(timeout=60)
    finally:
        sub.undeclare()
        obs.close()
        if ctl.poll() is None:
            ctl.kill()
    assert ctl.returncode == 3, err
    assert "Traceback" not in err and ("no reply" in err or "no plant state" in err or "no actuator" in err)


# --- closed-loop faults (real-time bench: a loop lasts 10 s of wall clock) ---------------------

def test_actuator_killed_during_closed_loop(procs, actuator, tmp_path):
    proc, port = actuator("--realtime")
    obs = zenoh_session(port)
    states = Recorder(obs, KEYS.plant_state)
    ctl = procs.controller(port, tmp_path, "--designs", "nominal", "--timeout", "2", "--retries", "0")
    try:
        assert states.wait(lambda it: any(isinstance(m, PlantState) and m.k >= 3 for m in it))
        proc.kill()
        out, err = ctl.communicate(timeout=30)
    finally:
        states.close()
        obs.close()
        if ctl.poll() is None:
            ctl.kill()
    assert ctl.returncode == 5, err
    assert "liveliness" in err and "stopped commanding" in err
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["aborted"] is True
    assert any("liveliness" in e for e in doc["events"])


def test_controller_killed_during_closed_loop(procs, actuator, tmp_path):
    proc, port = actuator("--realtime")
    obs = zenoh_session(port)
    states = Recorder(obs, KEYS.plant_state)
    events = Recorder(obs, KEYS.events, text=True)
    tap_file = tmp_path / "controller-tap.jsonl"
    ctl = procs.controller(port, tmp_path, "--designs", "nominal", env={"CASCADE_WIRE_TAP": str(tap_file)})
    try:
        assert states.wait(lambda it: any(m.k >= 3 for m in it))
        loop_id = states.items[-1].loop_id
        # while the controller lives its loop holds the bench and its contract: another session
        # cannot start a loop, nor can a peer accept a contract under the controller's id
        other = ControllerSession(obs, KEYS, controller_id="observer")
        kind, err = ask(obs, KEYS.bench_reset, other.loop_start("obs-1"))
        assert kind == "err" and err.code == "LOOP_RUNNING", err
        with pytest.raises(RemoteError) as exc:
            ControllerSession(obs, KEYS)
        assert exc.value.code == "CONFLICT"
        ctl.kill()
        ctl.wait(10)
        owner_key = session_key_from_tap(tap_file)   # what the dead controller held (test-only access)
        assert events.wait(lambda it: any(f"controller controller lost during loop {loop_id}" in e for e in it),
                           timeout=15)
        k_at_kill = states.items[-1].k
        time.sleep(1.0)   # the bench keeps time, holding the last command
        held = [m for m in states.items if m.k > k_at_kill + 1]
        assert held and all(m.u_held == held[0].u_held for m in held)
        assert all(m.loop_id == loop_id and genuine_state(owner_key, m) for m in states.items)
        # an observer cannot ask for the verdict of a loop it does not own: untagged, or tagged
        # under a key it made up, or with a session of its own
        for req in (LoopStart(loop_id=loop_id),
                    LoopStart(loop_id=loop_id, controller_id="controller",
                              auth=request_tag(new_session_key(), "report", loop_id))):
            kind, err = ask(obs, KEYS.bench_report, req)
            assert kind == "err" and err.code == "FORBIDDEN", err
        kind, err = ask(obs, KEYS.bench_report, other.loop_start(loop_id, "report"))
        assert kind == "err" and err.code == "BAD_VALUE" and "of this session" in err.message
        # ... and its refused requests did not end the loop: the bench still steps it
        n = len(states.items)
        assert states.wait(lambda it: len(it) >= n + 2, timeout=5)
        # the loop no longer holds the bench (controller_lost: it was neither reported nor idle
        # for 60 s): the other session starts its own loop now
        kind, st = ask(obs, KEYS.bench_reset, other.loop_start("obs-1"))
        assert kind == "ok" and st.loop_id == "obs-1" and st.k == 0 and other.genuine(st)
        assert not genuine_state(owner_key, st)
        # the owner's verdict (with the dead controller's key): lost, commands missing
        kind, rep = ask(obs, KEYS.bench_report, LoopStart(loop_id=loop_id, auth=request_tag(owner_key, "report",
                                                                                           loop_id)))
        assert kind == "ok", rep
        assert rep.controller_lost and rep.missing_commands >= 2 and rep.foreign_commands == 0
        assert rep.steps >= k_at_kill + 2
        # a controller restarted under the same id gets a new session (the lost loop blocks nothing)
        again = ControllerSession(obs, KEYS)
        assert again.ack.accepted and again.key not in (None, owner_key)
        # and the actuator keeps serving new negotiations
        neg = negotiate(ZenohActuatorPort(obs, KEYS, timeout=5), model, case.y_max, case.u_max, DU)
        assert not neg.rci.empty
        assert proc.poll() is None
    finally:
        states.close()
        events.close()
        obs.close()
        if ctl.poll() is None:
            ctl.kill()


def test_realtime_bench_counts_a_loops_periods_from_its_reset(actuator):
    """The real-time bench's first period lasts T_s on the wall clock wherever the reset falls in
    the schedule of the loop before: a command sent soon after the reset reply is applied."""
    proc, port = actuator("--realtime")
    s = zenoh_session(port)
    arrivals = []
    sub = s.declare_subscriber(KEYS.plant_state,
                               lambda smp: arrivals.append((time.monotonic(), decode(smp.payload.to_bytes()))))
    pub = s.declare_publisher(KEYS.command, express=True)
    ts = case.ts

    def wait_for(loop_id, k, timeout=5.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = [(t, m) for t, m in list(arrivals) if m.loop_id == loop_id and m.k == k]
            if got:
                return got[0]
            time.sleep(0.002)
        raise AssertionError(f"no state k={k} of loop {loop_id}")

    try:
        wait_alive(s, KEYS.liveliness)
        cs = ControllerSession(s, KEYS)
        assert ask(s, KEYS.bench_reset, cs.loop_start("probe"))[0] == "ok"
        tick, _ = wait_for("probe", 2)           # when the bench ticks (the schedule of this loop)
        assert ask(s, KEYS.bench_report, cs.loop_start("probe", "report"))[0] == "ok"
        for i, offset in enumerate((-0.02, 0.02)):   # reset just before, then just after, a tick of the old schedule
            nxt = tick + ts * (int((time.monotonic() - tick) / ts) + 2)
            time.sleep(max(0.0, nxt + offset - time.monotonic()))
            lid = f"R{i}"
            t0 = time.monotonic()
            kind, st0 = ask(s, KEYS.bench_reset, cs.loop_start(lid))
            assert kind == "ok" and st0.k == 0 and st0.realtime is True
            time.sleep(0.04)                      # the controller computes u(0): 40 ms of 300
            pub.put(encode(cs.command(lid, 0, 0, [0.005])))
            t1, st1 = wait_for(lid, 1)
            assert t1 - t0 >= 0.8 * ts, f"period 0 of {lid} lasted {t1 - t0:.3f} s on the wall clock"
            assert st1.u_held == [0.005] and cs.genuine(st1)
            kind, rep = ask(s, KEYS.bench_report, cs.loop_start(lid, "report"))
            # u(0) came in time (not stale); only the periods after it, never commanded, held
            assert kind == "ok" and rep.stale_commands == 0 and rep.missing_commands == rep.steps - 1, rep
            tick = t1
    finally:
        sub.undeclare()
        pub.undeclare()
        s.close()


# --- lost, duplicated, reordered and late messages ---------------------------------------------

def test_bench_drops_stale_duplicate_and_foreign_commands(actuator):
    proc, port = actuator()
    s = zenoh_session(port)
    states = Recorder(s, KEYS.plant_state)
    events = Recorder(s, KEYS.events, text=True)
    import zenoh

    pub = s.declare_publisher(KEYS.command, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        wait_alive(s, KEYS.liveliness)
        cs = ControllerSession(s, KEYS)
        intruder = ControllerSession(s, KEYS, controller_id="intruder")   # a session of its own, another key
        assert intruder.key != cs.key
        kind, err = ask(s, KEYS.bench_reset, LoopStart(loop_id="L"))
        assert kind == "err" and err.code == "FORBIDDEN"                  # no session, no loop
        kind, st0 = ask(s, KEYS.bench_reset, cs.loop_start("L"))
        assert kind == "ok" and st0.k == 0 and cs.genuine(st0)
        kind, err = ask(s, KEYS.bench_reset, intruder.loop_start("L2"))
        assert kind == "err" and err.code == "LOOP_RUNNING"               # the bench runs cs's loop

        def send(cmd):
            pub.put(encode(cmd))

        send(cs.command("L", 5, 0, [0.001]))
        assert states.wait(lambda it: len(it) == 1)
        assert states.items[0].k == 1 and states.items[0].u_held == [0.001] and cs.genuine(states.items[0])
        # stale: tagged by the owner, but not for this instant or not a new sequence number
        send(cs.command("L", 5, 0, [0.001]))                      # duplicate
        send(cs.command("L", 6, 0, [0.004]))                      # late: the bench is at k = 1
        send(cs.command("L", 4, 1, [0.004]))                      # reordered: older sequence number
        send(cs.command("other", 9, 1, [0.004]))                  # another loop
        # foreign: for this loop, this instant and a fresh seq, but without the owner's tag
        send(Command(loop_id="L", seq=100, k=1, u=[0.004]))       # untagged
        send(intruder.command("L", 101, 1, [0.004]))              # tagged with another session's key
        forged = cs.command("L", 102, 1, [0.001])
        send(forged.model_copy(update={"u": [0.004]}))            # the owner's tag on another u
        time.sleep(0.3)
        assert len(states.items) == 1
        # a seq above the owner's 5 but below the foreign 100..102: the foreign ones moved nothing
        send(cs.command("L", 7, 1, [0.002]))
        assert states.wait(lambda it: len(it) == 2)
        assert [m.k for m in states.items] == [1, 2]
        assert states.items[1].u_held == [0.002] and all(cs.genuine(m) for m in states.items)
        assert not any(intruder.genuine(m) for m in states.items)
        kind, err = ask(s, KEYS.bench_report, LoopStart(loop_id="L"))
        assert kind == "err" and err.code == "FORBIDDEN"                  # only the owner gets the report
        kind, err = ask(s, KEYS.bench_report, intruder.loop_start("L", "report"))
        assert kind == "err" and err.code == "BAD_VALUE"
        kind, rep = ask(s, KEYS.bench_report, cs.loop_start("L", "report"))
        assert kind == "ok", rep
        assert rep.steps == 2 and rep.stale_commands == 4 and rep.foreign_commands == 3
        assert rep.contract_breaches == 0
        assert events.wait(lambda it: sum("without its session's tag" in e for e in it) == 3)
        assert proc.poll() is None
    finally:
        states.close()
        events.close()
        pub.undeclare()
        s.close()


def test_controller_never_computes_on_a_stale_state():
    """ZenohBench against a fake bench in this process: only a fresh, genuine state of its loop is used."""
    port = free_port()
    import zenoh

    from protocol.session import make_config

    key = new_session_key()                       # the session the fake bench and the controller share
    fake = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"], None))
    ctl = zenoh_session(port)
    pub = fake.declare_publisher(KEYS.plant_state, congestion_control=zenoh.CongestionControl.BLOCK)
    mode = {"realtime": True, "tag": True, "seq": 10}
    starts = []

    def tagged(key_, **kw):
        m = {"loop_id": "L", "t": 0.0, "x_p": [0.0, 0.0], **kw}
        m["auth"] = state_tag(key_, m["loop_id"], m["seq"], m["k"], m["t"], m["x_p"], m.get("u_held"))
        return PlantState(**m)

    def on_reset(q):
        with q:
            start = decode(q.payload.to_bytes(), LoopStart)
            starts.append(tag_ok(request_tag(key, "reset", start.loop_id), start.auth))
            st = tagged(key, loop_id=start.loop_id, seq=mode["seq"], k=0, realtime=mode["realtime"])
            if not mode["tag"]:
                st = st.model_copy(update={"auth": None})
            q.reply(q.key_expr, encode(st))

    qbl = fake.declare_queryable(KEYS.bench_reset, on_reset)
    zb = zb2 = None
    try:
        zb = ZenohBench(ctl, KEYS, timeout=2)
        with pytest.raises(RemoteError, match="no contract session"):
            zb.reset("L")                           # not bound: nothing is sent
        assert starts == []
        zb.bind("controller", key)
        time.sleep(1.0)   # let the subscription and the queryable reach the other session
        mode["tag"] = False
        with pytest.raises(RemoteError, match="without the session's tag"):
            zb.reset("L")                           # an untagged reset reply is not the bench's
        mode["tag"] = True
        first = zb.reset("L")
        assert starts == [True, True] and first.k == 0 and zb.realtime is True
        assert zb.forged == 1

        def st(key_=key, **kw):
            pub.put(encode(tagged(key_, **kw)))

        def untagged(**kw):
            pub.put(encode(PlantState(**{"loop_id": "L", "t": 0.0, "x_p": [0.0, 0.0], **kw})))

        st(seq=11, k=0, x_p=[9.0, 9.0])            # old instant
        st(seq=12, k=1, loop_id="M")               # another loop
        st(seq=9, k=1, x_p=[8.0, 8.0])             # older sequence number (reordered)
        untagged(seq=20, k=5, x_p=[7.0, 7.0])      # untagged, newer than all: forged
        st(new_session_key(), seq=21, k=6, x_p=[6.0, 6.0])   # tagged under another key: forged
        st(seq=13, k=1, x_p=[0.1, 0.2])            # fresh
        st(seq=14, k=2, x_p=[0.3, 0.4])            # fresher still: the one to act on
        time.sleep(0.3)
        got = zb.apply("L", 0, [0.0])
        # the forged states (seq 20, 21) were never taken: seq 13 and 14 still count as new
        assert (got.k, got.x_p, got.seq) == (2, [0.3, 0.4], 14)
        assert zb.dropped == 4 and zb.forged == 3
        st(seq=14, k=3)                             # duplicate sequence number
        with pytest.raises(ActuatorUnavailable):
            zb.apply("L", 2, [0.0])
        assert zb.dropped == 5
        zb.close()

        # lockstep: the next state is for k + 1 exactly
        zb2 = ZenohBench(ctl, KEYS, timeout=2)
        zb2.bind("controller", key)
        mode.update(realtime=False, seq=30)
        time.sleep(1.0)
        assert zb2.reset("L").k == 0 and zb2.realtime is False
        untagged(seq=31, k=2, x_p=[7.0, 7.0])      # untagged with a larger k: dropped, never acted on
        st(seq=32, k=1, x_p=[0.5, 0.6])
        time.sleep(0.3)
        got = zb2.apply("L", 0, [0.0])
        assert (got.k, got.x_p) == (1, [0.5, 0.6]) and zb2.forged == 1 and zb2.dropped == 0
        st(seq=33, k=3, x_p=[0.7, 0.8])            # genuine, but k + 2: the bench broke the rules
        with pytest.raises(BenchProtocolError, match="k = 3"):
            zb2.apply("L", 1, [0.0])
    finally:
        for b in (zb, zb2):
            if b is not None:
                b.close()
        qbl.undeclare()
        pub.undeclare()
        ctl.close()
        fake.close()


# --- restart -------------------------------------------------------------------------------------

def test_restart_resumes_the_same_contract_or_refuses_loudly(procs, actuator, tmp_path):
    a_dir, c_dir = tmp_path / "actuator", tmp_path / "controller"
    proc, port = actuator("--state-dir", str(a_dir))
    args = ("--designs", "robust", "--contract-deg", "0.3", "--state-dir", str(c_dir))
    r = procs.controller(port, tmp_path / "r1", *args)
    out, err = r.communicate(timeout=120)
    assert r.returncode == 0, err
    stored_a = json.loads((a_dir / "contract.json").read_text())
    stored_c = json.loads((c_dir / "contract.json").read_text())
    assert stored_a["contract_id"] == stored_c["contract_id"]
    # the actuator restarts (same state dir): both sides resume the same contract
    assert procs.stop(proc) == 0
    proc2, port2 = actuator("--state-dir", str(a_dir))
    r = procs.controller(port2, tmp_path / "r2", *args)
    out, err = r.communicate(timeout=120)
    assert r.returncode == 0, err
    doc = json.loads((tmp_path / "r2" / "summary.json").read_text())
    assert any("resumed contract" in e for e in doc["events"])
    assert doc["runs"][0]["violations"] == 0 and doc["runs"][0]["negotiation_rounds"] == 1
    # an actuator that lost its state: the controller refuses, loudly
    assert procs.stop(proc2) == 0
    _, port3 = actuator("--state-dir", str(tmp_path / "fresh"))
    r = procs.controller(port3, tmp_path / "r3", *args)
    out, err = r.communicate(timeout=120)
    assert r.returncode == 4 and "holds none" in err and "contract.json" in err
    # an actuator that holds a different contract: refused as well
    other = tmp_path / "other"
    r = procs.controller(port3, tmp_path / "r4", "--designs", "robust", "--contract-deg", "0.2",
                         "--state-dir", str(other))
    assert r.wait(120) == 0
    r = procs.controller(port3, tmp_path / "r5", *args)
    out, err = r.communicate(timeout=120)
    assert r.returncode == 4 and "holds" in err and "refusing" in err


def test_damaged_contract_file_is_refused(tmp_path):
    from protocol.config import ConfigError
    from protocol.contract_store import load_contract, save_contract

    save_contract(tmp_path, "abc", {"x": 1})
    assert load_contract(tmp_path) == ("abc", {"x": 1})
    p = tmp_path / "contract.json"
    p.write_text(p.read_text().replace('"x": 1', '"x": 2'))
    with pytest.raises(ConfigError, match="hash"):
        load_contract(tmp_path)
    p.write_text("{not json")
    with pytest.raises(ConfigError, match="damaged"):
        load_contract(tmp_path)


# --- contract monitoring, both ways ------------------------------------------------------------

@pytest.mark.parametrize("mode", ["reject", "clamp"])
def test_actuator_rejects_or_clamps_commands_that_breach_the_contract(actuator, mode):
    proc, port = actuator("--on-breach", mode)
    s = zenoh_session(port)
    states = Recorder(s, KEYS.plant_state)
    events = Recorder(s, KEYS.events, text=True)
    pub = s.declare_publisher(KEYS.command)
    try:
        wait_alive(s, KEYS.liveliness)
        p = ZenohActuatorPort(s, KEYS, timeout=5)
        neg = negotiate(p, model, case.y_max, case.u_max, DU)
        assert p.accept(neg.contract).accepted and p.session_key
        key = p.session_key
        # another controller's session with a contract 40 times wider, opened after the loop owner's:
        # the check uses the contract of the loop's owner, not the newest or widest one
        wide = ControllerSession(s, KEYS, controller_id="wide", du_max=[40 * DU[0]])
        assert wide.reply.du_max == [40 * DU[0]]

        def start(loop_id, purpose="reset"):
            return LoopStart(loop_id=loop_id, auth=request_tag(key, purpose, loop_id))

        def command(seq, k, u):
            return Command(loop_id="B", seq=seq, k=k, u=u, auth=command_tag(key, "B", seq, k, u))

        kind, _ = ask(s, KEYS.bench_reset, start("B"))
        assert kind == "ok"
        pub.put(encode(command(0, 0, [0.1])))        # a step of 0.1 rad >> 0.3 deg (within the wide contract)
        assert states.wait(lambda it: len(it) == 1)
        held = states.items[0].u_held[0]
        assert held == (0.0 if mode == "reject" else pytest.approx(DU[0]))
        assert events.wait(lambda it: any("contract breach in loop B at k=0" in e for e in it))
        pub.put(encode(command(1, 1, [held + 0.5 * DU[0]])))   # within the contract
        assert states.wait(lambda it: len(it) == 2)
        assert states.items[1].u_held[0] == pytest.approx(held + 0.5 * DU[0])
        assert all(genuine_state(key, m) for m in states.items)
        kind, rep = ask(s, KEYS.bench_report, start("B", "report"))
        assert kind == "ok", rep
        assert rep.contract_breaches == 1 and rep.steps == 2
        # the wide session's own loop: the same step is within its contract, applied as sent
        kind, _ = ask(s, KEYS.bench_reset, wide.loop_start("W"))
        assert kind == "ok"
        pub.put(encode(wide.command("W", 0, 0, [0.1])))
        assert states.wait(lambda it: len(it) == 3)
        assert states.items[2].loop_id == "W" and states.items[2].u_held == [0.1] and wide.genuine(states.items[2])
        kind, rep_w = ask(s, KEYS.bench_report, wide.loop_start("W", "report"))
        assert kind == "ok" and rep_w.contract_breaches == 0 and rep_w.steps == 1
        assert sum("contract breach" in e for e in events.items) == 1
    finally:
        states.close()
        events.close()
        pub.undeclare()
        s.close()


def test_controller_flags_an_actuator_slower_than_declared(procs, tmp_path):
    """The bench simulates a slower actuator than the one the error sets were declared from."""
    port = free_port()
    proc = procs.start_actuator(port, ACTUATOR, CASE, extra=["--bench-actuator", str(SLOW)])
    try:
        r = procs.controller(port, tmp_path, "--designs", "robust", "--contract-deg", "0.3")
        out, err = r.communicate(timeout=120)
    finally:
        assert procs.stop(proc) == 0
    assert r.returncode == 0, err
    doc = json.loads((tmp_path / "summary.json").read_text())
    mon = doc["runs"][0]["contract_monitor"]
    assert mon["breaches"] > 0 and mon["worst_ratio"] > 1.0
    assert any("actuator breach" in e for e in doc["events"])
    assert "breached the contract" in err


def test_controller_monitor_is_quiet_when_the_contract_holds(procs, tmp_path):
    port = free_port()
    proc = procs.start_actuator(port, ACTUATOR, CASE)
    try:
        r = procs.controller(port, tmp_path, "--designs", "robust", "--contract-deg", "0.5")
        out, err = r.communicate(timeout=120)
    finally:
        assert procs.stop(proc) == 0
    assert r.returncode == 0, err
    mon = json.loads((tmp_path / "summary.json").read_text())["runs"][0]["contract_monitor"]
    assert mon["breaches"] == 0 and 0.5 < mon["worst_ratio"] <= 1.0


def test_contract_monitor_unit():
    mon = ContractMonitor(np.eye(2), np.zeros((2, 1)), np.array([0.1, 0.2]))
    assert not mon.update(0, np.zeros(2), np.zeros(1), np.array([0.1, -0.2]))
    assert mon.update(1, np.zeros(2), np.zeros(1), np.array([0.1001, 0.0]))
    assert mon.breaches == 1 and mon.first_breach_k == 1


class _FakeLockstepBench:
    """A stand-in lockstep bench on a real Zenoh session (127.0.0.1): ``bench/reset`` answers the
    tagged state at k = 0 of the loop it names, and each command (decoded) goes to
    ``on_command(self, cmd)``, which publishes states made by :meth:`state`. ``ctl`` is a
    controller-side session connected to it."""

    def __init__(self, key: str, on_command, realtime: bool = False):
        self.key, self.seq, self.realtime = key, 100, realtime
        port = free_port()
        self.fake = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"], None))
        self.ctl = zenoh_session(port)
        self.pub = self.fake.declare_publisher(KEYS.plant_state, congestion_control=zenoh.CongestionControl.BLOCK)
        # a command still in flight when the test ends runs on_command (which puts on self.pub) in
        # a Zenoh thread: close() waits for it, then no more run (undeclaring the publisher while
        # a put holds it failed with "RuntimeError: Already borrowed"); put() likewise, for states
        # sent later from another thread
        self._lock, self._closed = threading.RLock(), False

        def deliver(smp):
            with self._lock:
                if not self._closed:
                    on_command(self, decode(smp.payload.to_bytes(), Command))

        self._entities = [
            self.fake.declare_queryable(KEYS.bench_reset, self._on_reset),
            self.fake.declare_subscriber(KEYS.command, deliver),
        ]

    def put(self, data: bytes) -> None:
        """self.pub.put(data), unless closed."""
        with self._lock:
            if not self._closed:
                self.pub.put(data)

    def state(self, loop_id: str, k: int, key: str | None = None, seq: int | None = None) -> bytes:
        """The state at k (x_p = 0) of loop ``loop_id`` with the next sequence number (or ``seq``),
        tagged with ``key``."""
        self.seq += 1
        m = {"loop_id": loop_id, "seq": self.seq if seq is None else seq, "k": k, "t": 0.1 * k,
             "x_p": [0.0, 0.0], "u_held": [0.0]}
        m["auth"] = state_tag(key or self.key, m["loop_id"], m["seq"], k, m["t"], m["x_p"], m["u_held"])
        return encode(PlantState(**m))

    def _on_reset(self, q) -> None:
        with q:
            self.seq = 100
            lid = decode(q.payload.to_bytes(), LoopStart).loop_id
            q.reply(q.key_expr, encode(PlantState(loop_id=lid, seq=100, k=0, t=0.0, x_p=[0.0, 0.0],
                                                  realtime=self.realtime,
                                                  auth=state_tag(self.key, lid, 100, 0, 0.0, [0.0, 0.0], None))))

    def close(self) -> None:
        with self._lock:
            self._closed = True
        for e in [*self._entities, self.pub]:
            e.undeclare()
        self.ctl.close()
        self.fake.close()


@pytest.mark.parametrize("busy_poll", [0.005, 0.0], ids=["polled", "callback"])
def test_lockstep_loop_stepped_in_the_callback_keeps_every_rule(busy_poll):
    """ZenohBench.run_lockstep (what drive uses on a lockstep bench) computes each command as its
    state arrives, in the polling thread (busy_poll, the default) or in the state callback
    (busy_poll=0): against a fake bench, forged and replayed states are dropped and counted, a
    genuine state that skips an instant stops the run (BenchProtocolError), silence is
    ActuatorUnavailable, an error of the step (or of its after()) is raised to the caller, a full
    run gives one command per instant with strictly increasing sequence numbers, after() follows
    every command, and afterwards the bench takes states in its callback again (apply works)."""
    from controller_node.core.loop import Observation

    key = new_session_key()
    plan = {"mode": "ok"}
    commands = []

    def on_command(fb, cmd):
        assert tag_ok(command_tag(key, cmd.loop_id, cmd.seq, cmd.k, cmd.u), cmd.auth)
        commands.append((cmd.seq, cmd.k))
        mode = plan["mode"]
        if mode == "silent" and cmd.k >= 2:
            return
        if mode == "noise":                        # forged, another loop's and a replay first
            fb.pub.put(fb.state(cmd.loop_id, cmd.k + 1, new_session_key()))
            fb.pub.put(encode(PlantState(loop_id=cmd.loop_id, seq=999, k=cmd.k + 1, t=0.0, x_p=[9.0, 9.0])))
            fb.pub.put(fb.state(cmd.loop_id, cmd.k, seq=100))
        fb.pub.put(fb.state(cmd.loop_id, cmd.k + (2 if mode == "skip" and cmd.k == 3 else 1)))

    fb = _FakeLockstepBench(key, on_command)
    ctl = fb.ctl
    zb = ZenohBench(ctl, KEYS, timeout=1, busy_poll=busy_poll)
    zb.bind("controller", key)
    time.sleep(1.0)
    booked, runs = [], []

    def run(steps, fail_at=None, after_fails_at=None):
        seen = []

        class Handler:
            def __call__(self, obs: Observation):
                seen.append(obs.k)
                if obs.k == fail_at:
                    raise ValueError("plant state must be 2 finite numbers")
                return None if obs.k >= steps else np.array([0.0])

            def after(self):
                booked.append((seen[-1], len(commands)))
                if seen[-1] == after_fails_at:
                    raise RuntimeError("bookkeeping failed")

        # a new loop id each run, as the command line uses: a state still in flight from the run
        # before (its command left before the error) is another loop's, and dropped
        lid = f"L{len(runs)}"
        runs.append(lid)
        first = zb.reset(lid)
        booked.clear()
        zb.run_lockstep(lid, Observation(first.k, first.as_array(), None), Handler())
        return seen

    try:
        for mode in ("ok", "noise"):
            plan["mode"] = mode
            commands.clear()
            forged0 = zb.forged
            assert run(8) == list(range(9))
            time.sleep(0.1)
            assert [k for _, k in commands] == list(range(8))
            assert all(b[0] > a[0] for a, b in zip(commands, commands[1:]))
            assert [k for k, _ in booked] == list(range(8))      # after() once per command sent
            if mode == "noise":
                assert zb.forged - forged0 >= 16 and zb.dropped >= 8
        plan["mode"] = "skip"
        with pytest.raises(BenchProtocolError, match="k = 5"):
            run(8)
        plan["mode"] = "silent"
        t0 = time.monotonic()
        with pytest.raises(ActuatorUnavailable, match="after k = 2"):
            run(8)
        assert time.monotonic() - t0 < 5
        plan["mode"] = "ok"
        with pytest.raises(ValueError, match="finite"):
            run(8, fail_at=4)
        with pytest.raises(RuntimeError, match="bookkeeping"):
            run(8, after_fails_at=3)
        assert run(3) == [0, 1, 2, 3]                 # and the bench is usable again
        first = zb.reset("La")                        # the callback subscriber is back: apply works
        assert zb.apply("La", first.k, np.array([0.0])).k == 1
    finally:
        zb.close()
        fb.close()


def test_after_runs_once_per_command_and_before_the_next_step():
    """The race that a loaded machine makes (seen with two test workers): state k + 1 arrives and
    is stepped on another thread before the thread that sent command k has run its after(). The
    step then runs after() of k first, and the sender's late after() does nothing; every command
    gets exactly one after(), in order, and none before its command was put."""
    from controller_node.node.lockstep import Lockstep, LockstepRun

    events = []

    class Handler:
        def __call__(self, obs):
            events.append(f"step {obs.k}")
            return [0.0]

        def after(self):
            events.append("after")

    class Bench(Lockstep):
        def __init__(self):
            self._run_lock, self._last_state_seq = threading.Lock(), 0

        def _command(self, loop_id, k, u):
            return f"command {k}".encode()

        def _put(self, data):
            events.append(f"put {data.decode()}")

    b = Bench()
    run = LockstepRun("L", Handler(), 0)
    run.owed = 0                                          # command 0 has left, its after() not run yet
    data = b._step_locked(run, 1, 1, [0.0, 0.0], None)    # state 1, stepped on the other thread
    assert events == ["after", "step 1"] and run.owed == 1
    b._after(run, 0)                                      # the sender's late after() of command 0
    assert events == ["after", "step 1"]
    b._send(run, data, 1)
    assert events == ["after", "step 1", "put command 1", "after"] and run.owed is None
    b._after(run, 1)                                      # nothing is booked twice
    assert len(events) == 4


def test_busy_polling_changes_no_command(actuator):
    """Busy polling (``--busy-poll-ms``, both nodes) is only about when a thread looks for the next
    message: the same lockstep loop, polled on both sides, on one side or on none, gives the same
    commands bit for bit, the bench applies every one (no stale, no missing, no breach), and its
    latency is measured in every case. So does the polling thread on a CPU of its own
    (``loop_cpu``, where this process may run on two CPUs or more): it steps the loop on that CPU
    alone, and has its CPUs back afterwards."""
    from controller_node.core.loop import ControlLoop, drive
    from controller_node.core.mpc.mpc import MPC
    from protocol.session import wait_for_liveliness

    case = load_case(CASE)
    model = case.plant.sampled(case.ts).incremental()
    runs = {}
    for bench_ms in (5, 0):
        _, port = actuator("--busy-poll-ms", str(bench_ms))
        s = zenoh_session(port)
        try:
            assert wait_for_liveliness(s, KEYS.liveliness, 10)
            p = ZenohActuatorPort(s, KEYS, timeout=5)
            neg = negotiate(p, model, case.y_max, case.u_max, case.du_max_list[2])
            p.accept(neg.contract)
            mpc = MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon)
            cpus = sorted(os.sched_getaffinity(0))
            pinned = [(0.005, cpus[0])] if len(cpus) >= 2 and bench_ms else []
            for ctl_poll, cpu in [(0.005, None), (0.0, None), *pinned]:
                zb = ZenohBench(s, KEYS, timeout=5, busy_poll=ctl_poll, loop_cpu=cpu)
                zb.bind(p.controller_id, p.session_key)
                target = TargetCalculator(model, mpc.C, case.references)
                loop = ControlLoop(mpc, model, case.reference, target, neg.contract.u_lo, neg.contract.u_hi,
                                   case.ts)
                seen, step = [], loop.step

                def on_cpu(k, x_p, v, step=step, seen=seen):
                    seen.append(os.sched_getaffinity(0))
                    return step(k, x_p, v)

                loop.step = on_cpu
                lid = f"poll-{bench_ms}-{int(ctl_poll * 1000)}-{cpu}"
                trace = drive(loop, zb, lid, 40)
                rep = zb.report(lid)
                zb.close()
                assert rep.steps == 40 and rep.stale_commands == 0 and rep.missing_commands == 0
                assert rep.contract_breaches == 0 and rep.violations == 0 and rep.latency_median > 0
                if cpu is not None:     # the first step runs before the loop polls; every later one on the CPU
                    assert len(seen) == 40 and all(c == {cpu} for c in seen[1:]), seen
                    assert os.sched_getaffinity(0) == set(cpus)
                runs[(bench_ms, ctl_poll, cpu)] = trace.u
        finally:
            s.close()
    assert any(key[2] is not None for key in runs) == (len(os.sched_getaffinity(0)) >= 2)
    first = next(iter(runs.values()))
    assert first.shape == (40, 1) and np.ptp(first) > 0           # the loop did move the command
    for key, u in runs.items():
        assert np.array_equal(u, first), key


def test_bench_command_reader_ends_with_the_service():
    """The bench's command reader (a thread on a Zenoh FIFO channel) ends when the service is
    closed, and a command it cannot use (malformed, foreign) does not end it."""
    from actuator_node.files import load_actuator
    from actuator_node.node.service import ActuatorService
    from actuator_node.sim.bench import load_bench_case

    port = free_port()
    s = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"], None))
    peer = zenoh_session(port)
    svc = ActuatorService(s, KEYS, load_actuator(ACTUATOR), load_bench_case(CASE))
    try:
        reader = svc._command_reader
        assert reader.is_alive()
        time.sleep(0.5)
        for payload in (b"\xc1", b"", encode(Command(loop_id="x", seq=1, k=0, u=[0.0]))):
            peer.put(KEYS.command, payload)
        time.sleep(0.3)
        assert reader.is_alive() and svc.counters["errors"] >= 1
    finally:
        svc.close()
        peer.close()
        s.close()
    assert not reader.is_alive()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="loop_cpu needs two CPUs")
def test_loop_cpu_says_once_that_a_real_time_bench_does_not_use_it(caplog):
    """loop_cpu pins only a lockstep loop's polling thread: against a bench that runs in real time,
    the first reset says so in the log (once), and nothing is pinned."""
    key = new_session_key()
    fb = _FakeLockstepBench(key, lambda fb, cmd: None, realtime=True)
    cpus = sorted(os.sched_getaffinity(0))
    zb = ZenohBench(fb.ctl, KEYS, timeout=2, loop_cpu=cpus[0])
    zb.bind("controller", key)
    time.sleep(1.0)
    try:
        with caplog.at_level("WARNING", logger="controller_node"):
            for lid in ("R1", "R2"):
                assert zb.reset(lid).realtime is True and zb.realtime is True
        assert caplog.text.count("the bench runs in real time") == 1, caplog.text
        assert os.sched_getaffinity(0) == set(cpus)
    finally:
        zb.close()
        fb.close()


def test_polling_sleeps_once_the_bench_is_slow():
    """busy_poll bounds the spinning: against a bench that answers each command after 40 ms, a
    loop with busy_poll = 2 ms spends most of its wall time asleep (its thread's CPU time stays
    well below the wall time), and still runs every step."""
    from controller_node.core.loop import Observation

    key = new_session_key()
    fb = _FakeLockstepBench(key, lambda fb, cmd: threading.Timer(
        0.04, lambda: fb.put(fb.state(cmd.loop_id, cmd.k + 1))).start())
    ctl = fb.ctl
    zb = ZenohBench(ctl, KEYS, timeout=2, busy_poll=0.002)
    zb.bind("controller", key)
    time.sleep(1.0)
    try:
        seen = []

        def handler(obs):
            seen.append(obs.k)
            return None if obs.k >= 10 else np.array([0.0])

        first = zb.reset("S")
        wall, cpu = time.monotonic(), time.thread_time()
        zb.run_lockstep("S", Observation(first.k, first.as_array(), None), handler)
        wall, cpu = time.monotonic() - wall, time.thread_time() - cpu
        assert seen == list(range(11))
        assert wall > 0.3 and cpu < 0.5 * wall, (cpu, wall)
    finally:
        zb.close()
        fb.close()
