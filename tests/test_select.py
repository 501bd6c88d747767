"""Selection among several suppliers (controller-node select) on real processes over Zenoh: three
actuator-node processes of different quality, and misbehaving peers in this process (a token that
never answers, a wrong number of inputs, a lying id, one that dies after its declaration, two under
one id)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from helpers import ACTUATOR, CASE, ROOT, ask, wait_alive, zenoh_session

from casestudy.processes import free_port, node_env
from controller_node.core.sets.polytope import Polytope
from controller_node.design.case import load_case
from controller_node.design.metrics import c_volume
from controller_node.node.selection import (
    DEFAULT_WEIGHTS,
    Candidate,
    match_declaration,
    rank,
)
from protocol.codec import decode, encode
from protocol.config import ConfigError
from protocol.keys import Keys
from protocol.messages import ActuatorDeclaration, ContractAck, ContractQuery

FAST = ROOT / "cases" / "suppliers" / "steering_fast.toml"
SLOW = ROOT / "cases" / "suppliers" / "steering_slow.toml"


def select(procs, out, ports, *extra, timeout=60):
    cmd = [sys.executable, "-m", "controller_node", "select", "--plant", str(CASE), "--out", str(out),
           "--listen", "tcp/127.0.0.1:0", *extra]
    for p in ports:
        cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
    return procs.run(cmd, env=node_env(), capture_output=True, text=True, timeout=timeout)


# --- pure functions -----------------------------------------------------------------------------

def test_match_declaration_names_what_does_not_fit():
    case = load_case(CASE)

    def decl(**kw):
        d = {"actuator_id": "a", "n_inputs": 1, "u_min": [-0.5], "u_max": [0.5]}
        d.update(kw)
        return ActuatorDeclaration(**d)

    assert match_declaration(case, "a", decl()) is None
    assert "under the key of 'b'" in match_declaration(case, "b", decl())
    assert "2 input(s)" in match_declaration(case, "a", decl(n_inputs=2, u_min=[-1, -1], u_max=[1, 1]))
    assert "protocol version 2" in match_declaration(case, "a", decl(protocol_version=2))
    assert "rest command 0" in match_declaration(case, "a", decl(u_min=[0.1], u_max=[0.5]))
    assert match_declaration(case, "a", decl(dc_gain=[2.0])) is None            # any gain by default
    assert "requires [1.0]" in match_declaration(case, "a", decl(dc_gain=[2.0]), dc_gain=[1.0])
    assert match_declaration(case, "a", decl(), dc_gain=[1.0]) is None          # absent = unit gain
    with pytest.raises(TypeError):
        match_declaration(case, "a", {"n_inputs": 1})


def test_discovery_key_matches_every_actuator_token():
    assert Keys("lab/rig").any_actuator_liveliness == "lab/rig/actuator/*/alive"
    assert Keys("lab/rig", "pump-2").liveliness.startswith("lab/rig/actuator/")


def test_volume_exact_and_monte_carlo():
    v, how = c_volume(Polytope.from_box(-np.ones(3), np.ones(3)))
    assert how == "exact" and v == pytest.approx(8.0)
    v, how = c_volume(Polytope.from_box(-np.ones(7), np.array([1, 1, 1, 1, 1, 1, 2.0])))
    assert how.startswith("monte-carlo") and v == pytest.approx(2 ** 6 * 3)


def test_rank_normalises_to_the_best_and_drops_a_missing_criterion():
    def cand(aid, lo, hi, vol, t):
        c = Candidate(aid, status="ranked")
        c.metrics = {"reachable_setpoints": {"r": {"min": lo, "max": hi}}, "volume": vol, "dimension": 2,
                     "response_time": t}
        return c

    a, b, c = cand("a", -1, 1, 4.0, 2.0), cand("b", -0.5, 0.5, 1.0, 1.0), cand("c", -1, 1, 4.0, None)
    skipped = Candidate("d", status="skipped")
    notes = rank([a, b, c, skipped], (0.5, 0.25, 0.25))
    assert notes == []
    assert a.score == pytest.approx(0.5 + 0.25 + 0.25 * 0.5)
    assert b.score == pytest.approx(0.5 * 0.5 + 0.25 * 0.5 + 0.25)
    assert c.score == pytest.approx(0.75)            # never reached its step: response 0
    assert [x.rank for x in (a, c, b)] == [1, 2, 3] and skipped.rank is None
    a.metrics["volume"] = None                        # e.g. an implicit C
    notes = rank([a, b], (1, 1, 0))
    assert "volume" in notes[0] and a.score == 1.0 and b.score == 0.5
    a.metrics["holdable_setpoints"] = {"r": {"min": -0.2, "max": 0.2}}   # the loop holds less than C reaches
    b.metrics["holdable_setpoints"] = {"r": {"min": -0.4, "max": 0.4}}
    rank([a, b], (1, 0, 0), setpoints="holdable")
    assert (a.rank, b.rank) == (2, 1) and a.score == pytest.approx(0.5)
    with pytest.raises(ConfigError, match="--setpoints"):
        rank([a, b], (1, 0, 0), setpoints="in_C")
    x, y = cand("x", -1, 1, 1.0, None), cand("y", -1, 1, 1.0, None)     # nobody reached the step
    notes = rank([x, y], DEFAULT_WEIGHTS)
    assert "'response' dropped" in notes[0] and x.score == y.score == 1.0 and (x.rank, y.rank) == (1, 2)
    with pytest.raises(ConfigError, match="--weights"):
        rank([a], (0, 0, 0))
    with pytest.raises(ConfigError, match="--weights"):
        rank([a], (1, float("nan"), 0))


# --- real processes -----------------------------------------------------------------------------

class Peers:
    """Misbehaving actuators in this process, on a Zenoh session that listens on ``port``."""

    def __init__(self):
        import zenoh

        from protocol.session import make_config

        self.port = free_port()
        self.s = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{self.port}"], None))
        self.ents = []

    def declaration(self, aid: str, **decl):
        def on(q):
            with q:
                q.reply(q.key_expr, encode(ActuatorDeclaration(**decl)))

        k = Keys("cascade", aid)
        self.ents.append(self.s.declare_queryable(k.declaration, on))

    def token(self, aid: str):
        self.ents.append(self.s.liveliness().declare_token(Keys("cascade", aid).liveliness))

    def close(self):
        for e in self.ents:
            e.undeclare()
        self.s.close()


@pytest.fixture(scope="module")
def three(module_procs):
    """Three actuator-node processes with different models and ids."""
    nodes, ports = [], []
    for aid, model in (("steering", ACTUATOR), ("steering-fast", FAST), ("steering-slow", SLOW)):
        port = free_port()
        nodes.append(module_procs.start_actuator(port, model, CASE, extra=["--id", aid]))
        ports.append(port)
    yield ports
    for p in nodes:
        assert module_procs.stop(p) == 0


def test_select_ranks_three_suppliers_skips_bad_peers_and_agrees_the_best(procs, three, tmp_path):
    peers = Peers()
    try:
        peers.token("ghost")                                             # a token, nobody answers
        peers.token("twoinput")
        peers.declaration("twoinput", actuator_id="twoinput", n_inputs=2, u_min=[-1, -1], u_max=[1, 1])
        peers.token("liar")
        peers.declaration("liar", actuator_id="steering", n_inputs=1, u_min=[-0.5], u_max=[0.5])
        peers.token("dies")                                              # declares, then never answers
        peers.declaration("dies", actuator_id="dies", n_inputs=1, u_min=[-0.5], u_max=[0.5])
        peers.token("twin")                                              # two answer under one id
        peers.declaration("twin", actuator_id="twin", n_inputs=1, u_min=[-0.5], u_max=[0.5])
        peers.declaration("twin", actuator_id="twin", n_inputs=1, u_min=[-0.4], u_max=[0.4])
        ids = ["steering", "steering-fast", "steering-slow", "ghost", "twoinput", "liar", "dies", "twin"]
        r = select(procs, tmp_path / "out", [*three, peers.port], "--expect", *ids, "--timeout", "0.5", "--retries", "0",
                   "--contract-deg", "2", "--require-setpoint", "0.2", "--controller-id", "oem",
                   "--state-dir", str(tmp_path / "state"))
    finally:
        peers.close()
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    doc = json.loads((tmp_path / "out" / "selection.json").read_text())
    assert doc["schema"] == "cascade-contract/selection/1" and doc["chosen"] == "steering-fast"
    by = {c["actuator_id"]: c for c in doc["candidates"]}
    assert set(by) == set(ids) and sorted(doc["discovered"]) == sorted(ids) and doc["missing"] == []
    ranked = [c["actuator_id"] for c in doc["candidates"] if c["status"] == "ranked"]
    assert ranked == ["steering-fast", "steering", "steering-slow"]
    assert [by[a]["rank"] for a in ranked] == [1, 2, 3]
    assert by["steering-fast"]["score"] > by["steering"]["score"] > by["steering-slow"]["score"]
    # the better actuator gets the larger Delta U (and so the faster response) for the same requirement
    du = {a: by[a]["contract"]["du_max"][0] for a in ranked}
    assert du["steering-fast"] > du["steering"] > du["steering-slow"]
    t = {a: by[a]["metrics"]["response_time"] for a in ranked}
    assert t["steering-fast"] < t["steering-slow"]
    for a in ranked:
        m = by[a]["metrics"]
        assert m["reachable_setpoints"]["yaw_rate"]["max"] >= 0.2 and m["volume_method"] == "exact"
        assert m["volume"] > 0 and m["certified"]
    assert "nobody answers" in by["ghost"]["reason"] or "no declaration" in by["ghost"]["reason"]
    assert "2 input(s)" in by["twoinput"]["reason"]
    assert "'steering' under the key of 'liar'" in by["liar"]["reason"]
    assert "stopped answering during the negotiation" in by["dies"]["reason"]
    assert "2 processes answer under the id 'twin'" in by["twin"]["reason"]
    for a in ("ghost", "twoinput", "liar", "dies", "twin"):
        assert by[a]["status"] == "skipped" and by[a]["rank"] is None
        assert f"{a}" in r.stdout and "skipped" in r.stdout
    assert by["steering-fast"]["accepted"] is True
    assert "1 steering-fast" in r.stdout and "CHOSEN" in r.stdout
    # the chosen actuator holds the contract for this controller; the state dir keeps it
    s = zenoh_session(three[1])
    try:
        k = Keys("cascade", "steering-fast")
        wait_alive(s, k.liveliness)
        kind, data = ask(s, k.contract_current, encode(ContractQuery(controller_id="oem")))
        assert kind == "ok" and decode(data, ContractAck).contract_id == by["steering-fast"]["contract"]["contract_id"]
    finally:
        s.close()
    stored = json.loads((tmp_path / "state" / "contract.json").read_text())
    assert stored["contract_id"] == by["steering-fast"]["contract"]["contract_id"]
    # ... so that controller-node run on the chosen actuator resumes it, no renegotiation
    r = procs.controller(three[1], tmp_path / "run", "--id", "steering-fast", "--controller-id", "oem",
                         "--designs", "robust", "--contract-deg", "2", "--state-dir", str(tmp_path / "state"))
    _, err = r.communicate(timeout=120)
    assert r.returncode == 0, err
    run = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert any("resumed contract" in e for e in run["events"]) and run["runs"][0]["violations"] == 0


def test_select_finds_nothing_and_says_so(procs, tmp_path):
    r = select(procs, tmp_path, [free_port()], "--wait", "1")
    assert r.returncode == 3 and "no actuator found under cascade/actuator/*" in r.stderr
    assert "Traceback" not in r.stderr
    doc = json.loads((tmp_path / "selection.json").read_text())
    assert doc["candidates"] == [] and doc["chosen"] is None


def test_select_a_typo_in_an_expected_id_is_named(procs, three, tmp_path):
    r = select(procs, tmp_path, three, "--expect", "steerng", "--only", "steering", "steering-fsat", "--wait", "1.5",
               "--no-accept")
    assert r.returncode == 0, r.stderr
    assert "expected actuator 'steerng' not found (did you mean 'steering'?)" in r.stderr
    assert "--only 'steering-fsat': no such actuator on the network (did you mean 'steering-fast'?)" in r.stderr
    doc = json.loads((tmp_path / "selection.json").read_text())
    assert doc["missing"] == ["steerng"] and doc["chosen"] == "steering"
    assert doc["candidates"][0]["accepted"] is None                       # --no-accept: nothing agreed


def test_select_bad_input_is_one_line(procs, tmp_path):
    for extra, what in ((["--weights", "0", "0", "0"], "--weights"), (["--contract", "1", "2"], "--contract"),
                        (["--controller-id", "a/b"], "controller_id"), (["--expect", "x*"], "--expect")):
        r = select(procs, tmp_path, [free_port()], "--wait", "0.5", *extra)
        assert r.returncode == 2 and what in r.stderr and "Traceback" not in r.stderr, (extra, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
