"""Contract sessions against a third peer, on real processes and real Zenoh sessions on 127.0.0.1.

Each attack of issue 8 is tried by a peer written from docs/protocol.md (this test process, or a
flood process), while a real `controller-node run` drives a real `actuator-node serve`:

* swap the contract during a loop (same controller id, or its own session), step beyond it;
* reset, command or ask the report of the running loop without its session;
* spoof plant states (k = 1e9) and liveliness tokens under the controller's id;
* stall the bench with a subscriber that stops reading (SIGSTOP);
* flood the error sets with refusals, and watch another client's p99 and the actuator's RSS;
* restart the actuator with another model over a stored contract; leftover temporary files.

Latency and memory figures here are bounds a broken service misses by orders of magnitude (the
issue measured p99 0.3-7 s and +9 MB/s before), not benchmarks; `make bench` has the figures.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from helpers import (  # noqa: F401
    CASE,
    ROOT,
    ControllerSession,
    actuator,
    ask,
    wait_alive,
    zenoh_session,
)

from casestudy.attack import rss_mb
from casestudy.processes import node_env
from protocol.auth import new_session_key, state_tag
from protocol.codec import content_hash, decode, encode
from protocol.keys import Keys
from protocol.messages import ContractAcceptance, LoopStart, PlantState

KEYS = Keys()
SLOW = ROOT / "tests" / "data" / "slow_actuator.toml"


# --- a third peer during a real loop ------------------------------------------------------------

def test_third_peer_cannot_swap_stall_or_trick_a_running_loop(procs, actuator, tmp_path):
    """The real-time bench (10 s of wall clock) runs a robust 0.1 degree loop of controller
    'controller'; meanwhile a third peer tries every attack of issue 8. The loop must finish with
    exit 0, zero violations, zero breaches and no 'controller lost', and every attack must be
    refused or counted."""
    proc, port = actuator("--realtime")
    s = zenoh_session(port)
    wait_alive(s, KEYS.liveliness)
    states: list[PlantState] = []
    sub = s.declare_subscriber(KEYS.plant_state, lambda smp: states.append(decode(smp.payload.to_bytes())))
    ctl = procs.controller(port, tmp_path, "--designs", "robust", "--contract-deg", "0.1")
    try:
        deadline = time.monotonic() + 60
        while not any(st.k >= 3 for st in states) and time.monotonic() < deadline:
            time.sleep(0.02)
        running = [st for st in states if st.k >= 3][-1]
        loop_id = running.loop_id

        # 1. swap the contract of the running loop: an acceptance under the controller's own id
        #    (du_max 0.3 rad, the attack) is refused while its loop runs
        with pytest.raises(Exception, match="CONFLICT"):
            ControllerSession(s, KEYS, "controller", du_max=[0.3])
        # 2. its own session is allowed (one contract per controller) but cannot take the bench
        me = ControllerSession(s, KEYS, "intruder", du_max=[0.3])
        kind, err = ask(s, KEYS.bench_reset, encode(me.loop_start("intruder-loop")))
        assert kind == "err" and err.code == "LOOP_RUNNING" and loop_id in err.message
        kind, err = ask(s, KEYS.bench_reset, encode(me.loop_start(loop_id)))   # the running loop's id
        assert kind == "err" and err.code == "CONFLICT"
        # 3. reset / report of the running loop claiming to be its controller, without its key
        for purpose, key in (("reset", KEYS.bench_reset), ("report", KEYS.bench_report)):
            kind, err = ask(s, key, encode(LoopStart(loop_id=loop_id)))
            assert kind == "err" and err.code == "FORBIDDEN"
            forged = me.loop_start(loop_id, purpose).model_copy(update={"controller_id": None})
            kind, err = ask(s, key, encode(forged))     # tagged with the intruder's key, claiming 'controller'
            assert kind == "err" and err.code == "FORBIDDEN"
        # 4. commands for the running loop: 0.2 rad steps, untagged and tagged with the wrong key,
        #    for the current instant and the next ones, with sequence numbers far ahead
        pub = s.declare_publisher(KEYS.command)
        for i in range(40):
            k = states[-1].k
            for kk in (k, k + 1):
                pub.put(encode(me.command(loop_id, 10**9 + i, kk, [0.2 * (-1) ** i])))
                pub.put(encode(me.command(loop_id, 10**9 + i, kk, [0.2]).model_copy(update={"auth": None})))
            time.sleep(0.01)
        # 5. spoofed plant states: k = 1e9 and the next k, untagged and tagged with the wrong key
        spub = s.declare_publisher(KEYS.plant_state)
        for k in (10**9, states[-1].k + 1):
            x, t = [0.5, 0.5], k * 0.3
            for auth in (None, state_tag(new_session_key(), loop_id, 10**9, k, t, x, [0.0])):
                spub.put(encode(PlantState(loop_id=loop_id, seq=10**9, k=k, t=t, x_p=x, u_held=[0.0], auth=auth)))
        # 6. a liveliness token under the controller's id that comes and goes
        tok = s.liveliness().declare_token(KEYS.controller_liveliness("controller"))
        time.sleep(0.3)
        tok.undeclare()
        out, err_text = ctl.communicate(timeout=120)
        pub.undeclare()
        spub.undeclare()
    finally:
        sub.undeclare()
        if ctl.poll() is None:
            ctl.kill()
    assert ctl.returncode == 0, err_text
    doc = json.loads((tmp_path / "summary.json").read_text())
    (run,) = doc["runs"]
    assert run["violations"] == 0 and run["max_constraint_ratio"] <= 1.0
    assert run["bench_contract_breaches"] == 0 and run["contract_monitor"]["breaches"] == 0
    assert run["bench_foreign_commands"] >= 80           # every intruder command counted, none applied
    assert run["forged_states_dropped"] >= 4
    assert not any("lost" in e for e in doc["events"]), doc["events"]
    assert not doc["aborted"]
    # the intruder's session works for the intruder, now that the bench is free
    kind, data = ask(s, KEYS.bench_reset, encode(me.loop_start("intruder-after")))
    assert kind == "ok" and me.genuine(decode(data, PlantState))
    s.close()
    assert proc.poll() is None


def test_only_the_owners_token_marks_controller_lost(actuator, tmp_path):
    """Another controller's token going away (and a same-id token of another session) leaves the
    loop alone; the owner's own session's token going away marks it lost."""
    proc, port = actuator("--realtime")
    s = zenoh_session(port)
    wait_alive(s, KEYS.liveliness)
    events: list[str] = []
    ev = s.declare_subscriber(KEYS.events, lambda smp: events.append(smp.payload.to_bytes().decode()))
    owner = ControllerSession(s, KEYS, "owner")
    tok = s.liveliness().declare_token(KEYS.controller_liveliness("owner"))
    kind, data = ask(s, KEYS.bench_reset, encode(owner.loop_start("L1")))
    assert kind == "ok"
    pub = s.declare_publisher(KEYS.command)
    pub.put(encode(owner.command("L1", 0, 0, [0.0])))
    time.sleep(0.8)                                    # a few periods: the loop has steps
    # someone else's controller comes and goes
    other = zenoh_session(port)
    t2 = other.liveliness().declare_token(KEYS.controller_liveliness("other"))
    time.sleep(0.3)
    t2.undeclare()
    # a second token under the owner's id, from another session, comes and goes
    t3 = other.liveliness().declare_token(KEYS.controller_liveliness("owner"))
    time.sleep(0.3)
    t3.undeclare()
    time.sleep(1.0)
    assert not any("lost during loop" in e for e in events), events
    # the owner's token goes: lost
    tok.undeclare()
    deadline = time.monotonic() + 10
    while not any("lost during loop L1" in e for e in events) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert any("owner lost during loop L1" in e for e in events), events
    kind, data = ask(s, KEYS.bench_report, encode(owner.loop_start("L1", "report")))
    assert kind == "ok" and decode(data).controller_lost
    pub.undeclare()
    ev.undeclare()
    other.close()
    s.close()


def test_a_stopped_subscriber_does_not_stall_the_realtime_bench(procs, actuator, tmp_path):
    """A peer subscribes to the plant states, the events and the commands, then is SIGSTOPped for
    the whole loop: the real-time loop keeps its period (no missed command, at most two periods
    late by more than 10 % of T_s) and the controller exits 0. Not serial: a late period is 30 ms
    here, and with both cores kept busy by two other processes it had none (2 runs)."""
    proc, port = actuator("--realtime")
    code = ("import sys, time, zenoh; sys.path.insert(0, %r)\n"
            "from protocol.session import make_config\n"
            "s = zenoh.open(make_config(None, ['tcp/127.0.0.1:0'], ['tcp/127.0.0.1:%d']))\n"
            "subs = [s.declare_subscriber(k, lambda smp: time.sleep(5)) for k in "
            "('cascade/actuator/steering/bench/state', 'cascade/actuator/steering/events', "
            "'cascade/actuator/steering/bench/command')]\n"
            "print('ready', flush=True)\n"
            "time.sleep(3600)\n") % (str(ROOT), port)
    peer = procs.popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=node_env())
    try:
        assert peer.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        os.kill(peer.pid, signal.SIGSTOP)
        ctl = procs.controller(port, tmp_path, "--designs", "robust", "--contract-deg", "0.5")
        out, err = ctl.communicate(timeout=120)
    finally:
        os.kill(peer.pid, signal.SIGCONT)
        peer.kill()
        peer.wait()
    assert ctl.returncode == 0, err
    (run,) = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert run["violations"] == 0 and run["bench_missing_commands"] == 0
    assert run["bench_deadline_misses"] <= 2, run["bench_deadline_misses"]
    assert proc.poll() is None


# --- fair, bounded service ----------------------------------------------------------------------

@pytest.mark.serial
def test_flood_of_refusals_leaves_another_client_fast_and_memory_flat(procs, actuator):
    """One client floods refusals (12 threads, a new too-short T_s each time) for 6 s; another
    client's error-set round trips keep their p99 under 50 ms, and the actuator's RSS grows by
    less than 20 MB. (Before: p99 0.3-7 s, RSS +9 MB/s.) Serial: the p99 is a timing bound."""
    from casestudy.attack import measure

    proc, port = actuator()
    s = zenoh_session(port)
    wait_alive(s, KEYS.liveliness)
    measure(s, KEYS, 1.0)                       # warm: the honest request's gains are cached
    rss0 = rss_mb(proc.pid)
    flood = procs.popen([sys.executable, "-m", "casestudy.attack", "flood", "--connect", f"tcp/127.0.0.1:{port}",
                         "--kind", "refusals", "--threads", "12", "--seconds", "6"],
                        stdout=subprocess.PIPE, text=True, env=node_env(), cwd=str(ROOT))
    try:
        assert flood.stdout.readline().strip() == "flooding"
        time.sleep(1.0)
        lat = measure(s, KEYS, 4.5)
        rss = [rss_mb(proc.pid)]
        out = flood.communicate(timeout=60)[0]
        rss.append(rss_mb(proc.pid))
    finally:
        if flood.poll() is None:
            flood.kill()
    counts = dict(kv.split("=") for kv in out.split())
    assert int(counts.get("BAD_VALUE", 0)) > 1000, counts      # it was a flood, and it was refused
    assert np.all(np.isfinite(lat)) and lat.size > 100
    p99 = float(np.percentile(lat, 99))
    assert p99 < 0.050, f"p99 {p99 * 1e3:.1f} ms under the flood"
    assert max(rss) - rss0 < 20, f"RSS {rss0:.0f} -> {rss} MB"
    s.close()


def test_busy_and_size_limits(actuator):
    """A requester with too many requests waiting gets BUSY at once; an oversized ping or request
    is refused TOO_LARGE without being echoed, and a huge one never reaches the node (before:
    six 50 MiB pings left +285 MB)."""
    proc, port = actuator()
    s = zenoh_session(port)
    wait_alive(s, KEYS.liveliness)
    # above 64 KiB: refused by the node before it is copied; above 256 KiB: Zenoh never
    # reassembles it (protocol.session.bound_messages), so nothing of it is allocated whole
    rss0 = rss_mb(proc.pid)
    for key in (KEYS.ping, KEYS.error_sets):
        kind, err = ask(s, key, b"\x00" * (100 << 10))
        assert kind == "err" and err.code == "TOO_LARGE"
    for _ in range(3):   # no answer from the node: only Zenoh's own "Timeout" error
        replies = list(s.get(KEYS.ping, payload=b"\x00" * (50 << 20), timeout=1.0))
        assert all(r.ok is None and r.err.payload.to_bytes() == b"Timeout" for r in replies), replies
    assert rss_mb(proc.pid) - rss0 < 5
    kind, data = ask(s, KEYS.ping, b"\x01" * 1000)
    assert kind == "ok" and data == b"\x01" * 1000
    # 64 concurrent distinct requests of one requester: at most 4 wait, the rest are BUSY at once
    from casestudy.attack import _vehicle_channel
    from protocol.messages import ErrorSetRequest

    A, B, ts = _vehicle_channel()
    results = []

    def one(i):
        a = (np.array(A) * (1 + 0.01 * i)).tolist()
        t0 = time.perf_counter()
        k, e = ask(s, KEYS.error_sets, encode(ErrorSetRequest(request_id=f"burst-{i}", du_max=[0.005], ts=ts,
                                                              A_p=a, B_p=B)))
        results.append((k, getattr(e, "code", None), time.perf_counter() - t0))

    th = [threading.Thread(target=one, args=(i,)) for i in range(64)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    busy = [r for r in results if r[1] == "BUSY"]
    assert len(results) == 64 and all(r[0] == "ok" or r[1] == "BUSY" for r in results)
    assert busy and all(r[2] < 1.0 for r in busy)
    s.close()


# --- persisted contracts ------------------------------------------------------------------------

def test_restart_with_another_model_does_not_resume_the_old_contract(procs, actuator, tmp_path):
    """The stored contract carries a fingerprint of the model and settings; the actuator restarted
    with a slower model sets it aside (loudly), declares the new model's W_x, and a controller
    that stored the old contract refuses to run on it (exit 4)."""
    a_dir, c_dir = tmp_path / "a", tmp_path / "c"
    proc, port = actuator("--state-dir", str(a_dir))
    args = ("--designs", "robust", "--contract-deg", "0.3", "--state-dir", str(c_dir))
    r = procs.controller(port, tmp_path / "r1", *args)
    assert r.wait(120) == 0, r.stderr.read()
    stored = json.loads((a_dir / "contract.json").read_text())
    assert len(stored["fingerprint"]) == 64 and len(json.loads((c_dir / "contract.json").read_text())["fingerprint"]) == 64
    (a_dir / ".contract.dead.tmp").write_text("{")            # a write interrupted by SIGKILL
    assert procs.stop(proc) == 0
    proc2 = procs.start_actuator(port, SLOW, CASE, extra=["--state-dir", str(a_dir), "--log-level", "WARNING"])
    try:
        s = zenoh_session(port)
        wait_alive(s, KEYS.liveliness)
        assert not (a_dir / ".contract.dead.tmp").exists()
        assert not (a_dir / "contract.json").exists() and (a_dir / "contract.json.stale").exists()
        kind, err = ask(s, f"{KEYS.contract}/current", b"")
        assert kind == "err" and "no contract" in err.message
        cs = ControllerSession(s, KEYS, "probe")
        assert cs.reply.W_x != stored["content"]["W_x"]         # the new model's W_x, not the old one
        s.close()
        r = procs.controller(port, tmp_path / "r2", *args)
        out, err = r.communicate(timeout=120)
        assert r.returncode == 4 and "holds none" in err
    finally:
        procs.stop(proc2)
    assert "moved to contract.json.stale" in proc2.stderr.read()


def test_controller_refuses_a_stored_contract_for_another_plant(tmp_path):
    """The controller's stored contract names the plant channel it was negotiated for."""
    from controller_node.design.case import load_case
    from controller_node.node.resume import channel_fingerprint, stored_contract
    from controller_node.node.substitution import ContractNotShared
    from protocol.contract_store import save_contract

    case = load_case(CASE)
    save_contract(tmp_path, "abc", {"x": 1}, "0" * 64)
    (tmp_path / ".contract.x.tmp").write_text("")

    class Port:
        def current_contract(self):
            return "abc"

    with pytest.raises(ContractNotShared) as exc:
        stored_contract(Port(), tmp_path, channel_fingerprint(case))
    assert "another model" in str(exc.value) and "remove it" in str(exc.value)
    assert not (tmp_path / ".contract.x.tmp").exists()
    save_contract(tmp_path, "abc", {"x": 1}, channel_fingerprint(case))
    assert stored_contract(Port(), tmp_path, channel_fingerprint(case)) == ("abc", {"x": 1})


def test_acceptance_of_an_unknown_or_altered_reply_is_refused(actuator):
    proc, port = actuator()
    s = zenoh_session(port)
    wait_alive(s, KEYS.liveliness)
    cs = ControllerSession(s, KEYS, "a")
    rep = cs.reply
    acc = ContractAcceptance(contract_id=content_hash(rep), du_max=rep.du_max, ts=rep.ts,
                             W_x=[w * 0.5 for w in rep.W_x], W_u=rep.W_u, accepted=True, controller_id="a")
    kind, err = ask(s, KEYS.contract, encode(acc))               # smaller W_x than declared
    assert kind == "err" and err.code == "UNKNOWN_CONTRACT" and "unknown contract id" in err.message
    s.close()


def test_no_refusal_quotes_a_number_derived_from_the_private_model(actuator):
    """Every refusal of an error-set request (too slow, overflowing, wrong sizes, off the menu)
    quotes the request and constants only: no number in its text is close to a property of the
    actuator's dynamics (omega_n, zeta, their products, the spectral radius of e^{A_a T_s})."""
    import math
    import re

    from casestudy.attack import _vehicle_channel
    from protocol.messages import ErrorSetRequest

    A, B, ts = _vehicle_channel()
    wn, zeta = 4.598, 0.4851
    free = [dict(ts=t, du_max=[0.005]) for t in (1e-8, 1e-6, 3e-4)]
    free += [dict(ts=1e4, du_max=[0.005], A_p=[[50.0, 0.0], [0.0, 50.0]])]      # e^{A_s T_s} overflows
    free += [dict(ts=ts, du_max=[0.005, 0.005], B_p=[[1.0, 2.0], [3.0, 4.0]])]
    menu = [dict(ts=0.1234, du_max=[0.005]), dict(ts=ts, du_max=[0.0071])]
    seen = 0
    for extra, requests in (((), free), (("--menu", str(ROOT / "tests" / "data" / "menu.toml")), menu)):
        proc, port = actuator(*extra)
        s = zenoh_session(port)
        wait_alive(s, KEYS.liveliness)
        for i, r in enumerate(requests):
            req = ErrorSetRequest(request_id=f"probe-{i}", **{"A_p": A, "B_p": B, **r})
            kind, err = ask(s, KEYS.error_sets, encode(req))
            assert kind == "err", r
            seen += 1
            derived = [wn, zeta, wn * wn, 2 * zeta * wn, zeta * wn, wn * math.sqrt(1 - zeta * zeta)]
            derived += [math.exp(-zeta * wn * req.ts), 1 - math.exp(-zeta * wn * req.ts)]
            for tok in re.findall(r"[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?", err.message):
                x = abs(float(tok))
                if x == 0 or tok in str(r) or f"{req.ts:g}" in tok:
                    continue
                assert all(abs(x / d - 1) > 0.01 for d in derived if d > 0), (err.message, tok)
        s.close()
    assert seen == len(free) + len(menu)


def test_two_controllers_share_one_bench_in_turn(procs, actuator, tmp_path):
    """Two `controller-node run` with different ids on one lockstep actuator at once: each holds
    its own contract; the one that finds the bench busy waits for the other's loop, then runs.
    Both finish with exit 0 and no violations, each loop checked against its own contract."""
    proc, port = actuator()
    a = procs.controller(port, tmp_path / "a", "--controller-id", "oem-a", "--designs", "robust",
                         "--contract-deg", "0.1")
    b = procs.controller(port, tmp_path / "b", "--controller-id", "oem-b", "--designs", "robust",
                         "--contract-deg", "0.5")
    outs = [p.communicate(timeout=180) for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, [o[1][-800:] for o in outs]
    for name, du in (("a", 0.1), ("b", 0.5)):
        (run,) = json.loads((tmp_path / name / "summary.json").read_text())["runs"]
        assert run["violations"] == 0 and run["bench_contract_breaches"] == 0 and run["bench_foreign_commands"] == 0
        assert abs(np.rad2deg(run["du_max"][0] if isinstance(run["du_max"], list) else run["du_max"]) - du) < 1e-9
