"""The two nodes as real processes on 127.0.0.1: bad input gets typed errors, the node keeps
serving; a controller without an actuator waits and exits clearly. No mocks of Zenoh."""

from __future__ import annotations

import json
import sys

import msgpack
import numpy as np
import pytest
from helpers import ACTUATOR, CASE, ask, wait_alive, zenoh_session

from casestudy.processes import free_port, node_env
from protocol.codec import MAX_PAYLOAD_BYTES, decode, encode
from protocol.keys import Keys
from protocol.messages import (
    Command,
    ContractAcceptance,
    ErrorSetReply,
    ErrorSetRequest,
    LoopStart,
    PlantState,
)

KEYS = Keys()


@pytest.fixture(scope="module")
def node(module_procs):
    port = free_port()
    proc = module_procs.start_actuator(port, ACTUATOR, CASE)
    s = zenoh_session(port)
    wait_alive(s, KEYS.liveliness)
    yield proc, s, port
    s.close()
    assert module_procs.stop(proc) == 0, "actuator-node did not stop cleanly on SIGTERM"


def good_request(**over) -> dict:
    import tomllib

    p = tomllib.loads(CASE.read_text())["plant"]
    d = {"schema_version": 1, "kind": "error_set_request", "request_id": "r1", "du_max": [0.005236],
         "ts": 0.3, "A_p": p["A"], "B_p": p["B"]}
    d.update(over)
    return d


def pack(d) -> bytes:
    return msgpack.packb(d)


BAD = [
    ("malformed msgpack", b"\xc1\xff\x00garbage", "BAD_ENCODING"),
    ("not a map", msgpack.packb([1, 2, 3]), "BAD_ENCODING"),
    ("wrong schema version", pack(good_request(schema_version=99)), "BAD_SCHEMA_VERSION"),
    ("unknown kind", pack(good_request(kind="launch_missiles")), "UNKNOWN_KIND"),
    ("wrong kind", pack({**good_request(), "kind": "command"}), "UNKNOWN_KIND"),
    ("missing field", pack({k: v for k, v in good_request().items() if k != "ts"}), "BAD_FIELDS"),
    ("extra field", pack(good_request(secret=1)), "BAD_FIELDS"),
    ("A_p not square", pack(good_request(A_p=[[1.0, 2.0]])), "BAD_DIMENSIONS"),
    ("B_p wrong width", pack(good_request(B_p=[[1.0, 2.0], [3.0, 4.0]])), "BAD_DIMENSIONS"),
    ("two du for one input", pack(good_request(du_max=[0.01, 0.01], B_p=[[1.0, 1.0], [1.0, 1.0]])), "BAD_DIMENSIONS"),
    ("NaN in A_p", pack(good_request(A_p=[[float("nan"), 0.0], [0.0, -1.0]])), "NOT_FINITE"),
    ("infinite ts", pack(good_request(ts=float("inf"))), "NOT_FINITE"),
    ("zero du", pack(good_request(du_max=[0.0])), "BAD_VALUE"),
    ("negative du", pack(good_request(du_max=[-0.01])), "BAD_VALUE"),
    ("zero ts", pack(good_request(ts=0.0)), "BAD_VALUE"),
    ("oversize", b"\x00" * (MAX_PAYLOAD_BYTES + 1), "TOO_LARGE"),
    ("empty", b"", "BAD_ENCODING"),
]


@pytest.mark.parametrize("name, payload, code", BAD, ids=[b[0] for b in BAD])
def test_bad_error_set_requests_get_typed_errors(node, name, payload, code):
    _, s, _ = node
    kind, err = ask(s, KEYS.error_sets, payload)
    assert kind == "err", f"{name}: expected an error reply"
    assert err.code == code, f"{name}: {err.code} {err.message}"
    assert err.message
    # and the node still answers a valid request correctly
    kind, data = ask(s, KEYS.error_sets, encode(ErrorSetRequest(**{k: v for k, v in good_request().items()
                                                                     if k not in ("schema_version", "kind")})))
    assert kind == "ok"
    rep = decode(data, ErrorSetReply)
    np.testing.assert_allclose(rep.W_x, [0.0178, 0.0240], rtol=0.01)


def test_bad_payloads_on_every_queryable(node):
    proc, s, _ = node
    for key in (KEYS.contract, KEYS.bench_reset, KEYS.bench_report):
        for payload in (b"\x93\x01", pack({"kind": "loop_start"}), b""):
            kind, err = ask(s, key, payload)
            assert kind == "err" and err.code in ("BAD_ENCODING", "BAD_FIELDS", "UNKNOWN_KIND", "BAD_SCHEMA_VERSION"), (key, err)
    kind, err = ask(s, KEYS.contract, encode(ContractAcceptance(
        contract_id="f" * 64, du_max=[0.005], ts=0.3, W_x=[0.1, 0.1], W_u=[0.1], accepted=True)))
    assert kind == "err" and err.code == "UNKNOWN_CONTRACT" and "unknown contract" in err.message
    assert proc.poll() is None


def test_bad_commands_are_dropped_and_bench_keeps_stepping(node):
    from helpers import ControllerSession

    proc, s, _ = node
    kind, err = ask(s, KEYS.bench_reset, encode(LoopStart(loop_id="fuzz")))
    assert kind == "err" and err.code == "FORBIDDEN"          # no session, no loop
    cs = ControllerSession(s, KEYS)
    kind, data = ask(s, KEYS.bench_reset, encode(cs.loop_start("fuzz")))
    assert kind == "ok" and decode(data, PlantState).k == 0
    states = []
    sub = s.declare_subscriber(KEYS.plant_state, lambda smp: states.append(decode(smp.payload.to_bytes())))
    pub = s.declare_publisher(KEYS.command)
    for junk in (b"\xc1", pack({"kind": "command"}), encode(Command(loop_id="other", seq=0, k=0, u=[0.0])),
                 encode(cs.command("fuzz", 0, 7, [0.0])), encode(Command(loop_id="fuzz", seq=5, k=0, u=[0.01])),
                 encode(cs.command("fuzz", 0, 0, [0.0, 1.0])), b"\x00" * (MAX_PAYLOAD_BYTES + 10)):
        pub.put(junk)
    pub.put(encode(cs.command("fuzz", 1, 0, [0.01])))
    import time

    deadline = time.monotonic() + 5
    while not states and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.undeclare()
    pub.undeclare()
    assert [(st.loop_id, st.k) for st in states] == [("fuzz", 1)] and cs.genuine(states[0])
    kind, err = ask(s, KEYS.bench_report, encode(LoopStart(loop_id="fuzz")))
    assert kind == "err" and err.code == "FORBIDDEN"          # only the owner gets the report
    kind, data = ask(s, KEYS.bench_report, encode(cs.loop_start("fuzz", "report")))
    assert kind == "ok"
    rep = decode(data)
    assert rep.steps == 1 and rep.stale_commands >= 2 and rep.foreign_commands == 1
    assert proc.poll() is None


def test_controller_without_actuator_waits_then_exits_clearly(procs, tmp_path):
    port = free_port()
    r = procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(CASE),
                   "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
                   "--wait", "1.5", "--out", str(tmp_path)],
                  env=node_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 3
    err = r.stderr.strip().splitlines()
    # a progress line says what it waits for; the last line is the one error line
    assert "waiting up to 1.5 s" in err[0] and "no actuator node answered" in err[-1]
    assert sum("error:" in line for line in err) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "summary.json").exists()


def test_controller_run_over_zenoh_nominal(procs, node, tmp_path):
    """controller-node run against the live node: same numbers as the in-process reproduction."""
    proc, _, port = node
    r = procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(CASE),
                   "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
                   "--designs", "nominal", "--out", str(tmp_path)],
                  env=node_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["transport"] == "zenoh"
    (run,) = doc["runs"]
    assert run["design"] == "nominal" and run["violations"] >= 1
    assert run["max_equilibrium_yaw_rate"] == pytest.approx(0.2852, rel=1e-3)
    for f in ("fig2_states.png", "fig3_steering.png", "fig4_slip.png", "fig5_rai_section.png"):
        assert (tmp_path / f).exists()


def test_realtime_bench_runs_a_full_loop_on_the_wall_clock(procs, tmp_path):
    """--realtime: the bench advances every T_s on its own clock; the loop still meets the contract."""
    import time

    port = free_port()
    act = procs.start_actuator(port, ACTUATOR, CASE, extra=["--realtime"])
    try:
        t0 = time.monotonic()
        r = procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(CASE),
                       "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
                       "--designs", "robust", "--contract-deg", "0.5", "--out", str(tmp_path)],
                      env=node_env(), capture_output=True, text=True, timeout=120)
        wall = time.monotonic() - t0
    finally:
        assert procs.stop(act) == 0
    assert r.returncode == 0, r.stderr
    (run,) = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert run["violations"] == 0 and run["contract_monitor"]["breaches"] == 0
    assert run["bench_missing_commands"] == 0 and run["commands_not_applied"] == 0
    assert wall >= 33 * 0.3       # 34 instants of 0.3 s really took wall-clock time
