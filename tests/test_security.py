"""Zenoh over TLS with mutual authentication, and access control on the actuator's keys.

Real processes and sessions on 127.0.0.1 (docs/security.md). Certificates are made for the
run in a temporary folder by ``deploy/tls/make-certs.sh`` (openssl CLI): a CA with the
identities ``actuator``, ``controller`` and ``intruder``, and a second, unrelated CA.

The actuator node runs as ``docker-compose.tls.yml`` runs it (``deploy/tls/actuator.json5``,
certificates where the compose file mounts them), listening on ``tls/127.0.0.1:<free port>``.
Then:

- the controller's identity (CN=controller) gets the declaration and error sets, and a whole
  ``controller-node run`` (negotiation, contract, closed loop on the bench) succeeds over TLS;
- an authenticated but unlisted identity (CN=intruder, same CA) connects but gets no reply on
  any of the actuator's keys, no liveliness token, and none of the plant states the bench
  publishes during that run;
- a peer without a client certificate, with a certificate of another CA, or speaking plain TCP
  to the TLS port gets no session at all;
- the controller refuses an impostor actuator whose certificate comes from another CA;
- a control experiment: the same intruder against the same config with access control switched
  off does get an answer, so it is the access control that stops it above.

Every test that needs certificates is skipped, with the reason, when the openssl CLI is
missing; the checks of the files run anyway.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import tls_helpers as th

zenoh = pytest.importorskip("zenoh")

from helpers import CASE, ROOT, wait_alive  # noqa: E402

from casestudy.processes import free_port  # noqa: E402
from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import (
    ActuatorDeclaration,
    ContractAcceptance,
    ErrorSetReply,
    ErrorSetRequest,
    LoopStart,
)
from protocol.session import make_config  # noqa: E402

KEYS = Keys()
#: How long a query that should get nothing is given.
QUIET = 1.0


def error_set_request() -> ErrorSetRequest:
    from controller_node.design.case import load_case

    case = load_case(CASE)
    return ErrorSetRequest(request_id=uuid.uuid4().hex, du_max=[float(np.deg2rad(0.3))], ts=case.ts,
                           A_p=case.plant.A.tolist(), B_p=case.plant.B.tolist())


def every_query() -> dict[str, bytes | None]:
    """A well-formed query for each of the actuator's queryables, plus one on everything."""
    req = error_set_request()
    acc = ContractAcceptance(contract_id="0" * 16, du_max=req.du_max, ts=req.ts, W_x=[0.0, 0.0], W_u=[0.0],
                             accepted=True)
    start = encode(LoopStart(loop_id="intruder-loop"))
    return {KEYS.declaration: None, KEYS.error_sets: encode(req), KEYS.contract: encode(acc),
            f"{KEYS.contract}/current": None, KEYS.bench_reset: start, KEYS.bench_report: start,
            KEYS.ping: b"ping", KEYS.all: None}


# ------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def pki(module_procs, tmp_path_factory):
    """``ca/``: the deployment's CA and identities; ``other-ca/``: an unrelated CA."""
    if th.OPENSSL_MISSING:
        pytest.skip(th.OPENSSL_MISSING)
    base = tmp_path_factory.mktemp("pki")
    th.make_certs(module_procs, base / "ca", "actuator", "controller", "intruder")
    th.make_certs(module_procs, base / "other-ca", "actuator", "controller")
    return base


@pytest.fixture(scope="module")
def compose():
    return th.load_compose_tls()


@pytest.fixture(scope="module")
def actuator(module_procs, pki, compose, tmp_path_factory):
    """``actuator-node serve`` as the TLS compose file runs it, on tls/127.0.0.1:<free port>."""
    work = tmp_path_factory.mktemp("actuator")
    port = free_port()
    cmd = th.rehearse("actuator", compose["services"]["actuator"], pki / "ca", work)
    cmd += ["--listen", f"tls/127.0.0.1:{port}"]
    err = open(work / "stderr.txt", "w")
    proc = module_procs.popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True, env=_env())
    ready = threading.Event()
    threading.Thread(target=lambda: [ready.set() for line in proc.stdout if "serving" in line], daemon=True).start()
    if not ready.wait(30):
        proc.kill()
        proc.wait(5)
        pytest.fail(f"actuator-node did not serve within 30 s: {(work / 'stderr.txt').read_text()[-800:]}")
    yield type("Actuator", (), {"proc": proc, "port": port, "connect": f"tls/localhost:{port}",
                                "config": work / "actuator.json5"})
    proc.send_signal(signal.SIGTERM)
    try:
        status = proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        status = None
    err.close()
    assert status == 0, f"actuator-node did not stop cleanly on SIGTERM: {status}"


@pytest.fixture(scope="module")
def controller_config(pki, compose, tmp_path_factory):
    """deploy/tls/controller.json5 with the certificates the compose file mounts for the controller."""
    work = tmp_path_factory.mktemp("controller")
    th.rehearse("controller", compose["services"]["controller"], pki / "ca", work)
    return work / "controller.json5"


def _env():
    from casestudy.processes import node_env as demo_env

    return demo_env()


def open_as(config: Path, connect: str, **tls):
    return zenoh.open(th.tls_config(config, connect, **tls))


def peers(session) -> list:
    return list(session.info.peers_zid())


def assert_serves_the_controller(actuator, controller_config):
    """The actuator process is alive and answers the controller's identity."""
    assert actuator.proc.poll() is None, "actuator-node exited"
    with open_as(controller_config, actuator.connect) as s:
        replies = th.get_all(s, {KEYS.declaration: None}, timeout=5.0)[KEYS.declaration]
        assert len(replies) == 1 and replies[0].ok is not None
        assert decode(replies[0].ok.payload.to_bytes(), ActuatorDeclaration).actuator_id == KEYS.actuator_id


def assert_gets_nothing(session):
    got = th.get_all(session, every_query(), timeout=QUIET)
    assert {k: len(v) for k, v in got.items()} == {k: 0 for k in got}, "replies to an unauthorized peer"
    assert list(session.liveliness().get(KEYS.all, timeout=QUIET)) == [], "liveliness token visible"


# ------------------------------------------------------------------------------------- the controller


def test_controller_identity_gets_the_declaration_and_error_sets(actuator, controller_config):
    with open_as(controller_config, actuator.connect) as s:
        assert len(peers(s)) == 1
        wait_alive(s, KEYS.liveliness, 10)
        got = th.get_all(s, {KEYS.declaration: None}, timeout=5.0)[KEYS.declaration]
        assert len(got) == 1 and got[0].ok is not None
        decl = decode(got[0].ok.payload.to_bytes(), ActuatorDeclaration)
        assert decl.actuator_id == "steering" and decl.n_inputs == 1

        req = error_set_request()
        got = th.get_all(s, {KEYS.error_sets: encode(req)}, timeout=5.0)[KEYS.error_sets]
        assert len(got) == 1 and got[0].ok is not None, "no error-set reply over TLS"
        rep = decode(got[0].ok.payload.to_bytes(), ErrorSetReply)
        assert rep.answers(req)
        # 0.3 degree: W_x = (0.0178 m/s, 0.0240 rad/s), W_u = 0.0041 rad (README)
        np.testing.assert_allclose(rep.W_x, [0.0178, 0.0240], rtol=0.02)
        np.testing.assert_allclose(rep.W_u, [0.0041], rtol=0.03)


def test_controller_node_runs_over_tls_and_an_intruder_sees_none_of_it(procs, pki, actuator, controller_config, compose,
                                                                       tmp_path):
    """A whole ``controller-node run`` (compose command, nominal design only), while a peer with
    CN=intruder subscribes to everything and a second controller-identity session to the states."""
    seen = {"intruder": 0, "intruder-liveliness": 0, "controller": 0}

    def count(who):
        def cb(_sample):
            seen[who] += 1
        return cb

    cmd = th.rehearse("controller", compose["services"]["controller"], pki / "ca", tmp_path)
    cmd += ["--connect", actuator.connect, "--designs", "nominal", "--wait", "10"]
    out = Path(cmd[cmd.index("--out") + 1])
    with open_as(controller_config, actuator.connect, connect_certificate=str(pki / "ca" / "intruder.pem"),
                 connect_private_key=str(pki / "ca" / "intruder.key")) as intruder, \
            open_as(controller_config, actuator.connect) as watcher:
        assert len(peers(intruder)) == 1, "the intruder's certificate is valid: TLS must accept it"
        subs = [intruder.declare_subscriber(KEYS.all, count("intruder")),
                intruder.liveliness().declare_subscriber(KEYS.all, count("intruder-liveliness")),
                watcher.declare_subscriber(KEYS.plant_state, count("controller"))]
        time.sleep(0.3)   # let the declarations reach the actuator
        done = procs.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, env=_env())
        time.sleep(0.3)
        for sub in subs:
            sub.undeclare()
    assert done.returncode == 0, done.stderr[-1500:]
    doc = json.loads((out / "summary.json").read_text())
    assert doc["transport"] == "zenoh" and [r["design"] for r in doc["runs"]] == ["nominal"]
    assert seen["controller"] > 30, "the controller's identity should see the bench's plant states"
    assert seen["intruder"] == 0 and seen["intruder-liveliness"] == 0, seen


# ------------------------------------------------------------------------------------- other peers


def test_unlisted_identity_gets_nothing(pki, actuator, controller_config):
    """CN=intruder, signed by the deployment's CA: the TLS session opens, the access control
    answers nothing on any key, while the controller's identity still gets its answers."""
    with open_as(controller_config, actuator.connect, connect_certificate=str(pki / "ca" / "intruder.pem"),
                 connect_private_key=str(pki / "ca" / "intruder.key")) as s:
        assert len(peers(s)) == 1, "the intruder's certificate is valid: TLS must accept it"
        assert_gets_nothing(s)
    assert_serves_the_controller(actuator, controller_config)


@pytest.mark.parametrize("attacker", ["no client certificate", "client certificate of another CA",
                                      "plain TCP to the TLS port"])
def test_unauthenticated_peer_gets_no_session(attacker, pki, actuator, controller_config):
    if attacker == "no client certificate":
        cfg = th.tls_config(controller_config, actuator.connect, enable_mtls=False)
    elif attacker == "client certificate of another CA":   # CN=controller, but not signed by our CA
        cfg = th.tls_config(controller_config, actuator.connect,
                            connect_certificate=str(pki / "other-ca" / "controller.pem"),
                            connect_private_key=str(pki / "other-ca" / "controller.key"))
    else:
        cfg = make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{actuator.port}"])
        cfg.insert_json5("connect/timeout_ms", "0")
    with zenoh.open(cfg) as s:
        assert peers(s) == [], f"{attacker}: a session was opened"
        assert_gets_nothing(s)
    assert_serves_the_controller(actuator, controller_config)


def test_controller_refuses_an_impostor_actuator(pki, actuator, controller_config):
    """An actuator whose certificate (CN=actuator, SAN localhost) comes from another CA."""
    port = free_port()
    cfg = make_config(str(actuator.config), [f"tls/127.0.0.1:{port}"], None)
    for key, name in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "actuator.pem"),
                      ("listen_private_key", "actuator.key")):
        cfg.insert_json5(f"transport/link/tls/{key}", json.dumps(str(pki / "other-ca" / name)))
    cfg.insert_json5("access_control/enabled", "false")
    with zenoh.open(cfg) as impostor:
        q = impostor.declare_queryable(KEYS.declaration, lambda query: query.reply(query.key_expr, b"forged"))
        with open_as(controller_config, f"tls/localhost:{port}") as s:
            assert peers(s) == []
            assert th.get_all(s, {KEYS.declaration: None}, timeout=QUIET)[KEYS.declaration] == []
        q.undeclare()


def test_access_control_is_what_stops_the_intruder(pki, actuator, controller_config):
    """Control experiment, in this process: the actuator's config on another port, with a
    queryable on the declaration key, and the intruder (CN=intruder) asking for it:

    - "on": the config as deployed: nothing;
    - "queryable visible": one more rule lets every peer see that the queryable exists
      (``declare_queryable``, egress), so the intruder's query is sent, and the actuator's
      ``query`` ingress check, which only the controller passes, still drops it: nothing;
    - "off": access control disabled: the intruder gets the answer.
    """
    intruder = {"connect_certificate": str(pki / "ca" / "intruder.pem"),
                "connect_private_key": str(pki / "ca" / "intruder.key")}
    answers = {}
    for variant in ("on", "queryable visible", "off"):
        port = free_port()
        cfg = make_config(str(actuator.config), [f"tls/127.0.0.1:{port}"], None)
        acl = json.loads(cfg.get_json("access_control"))
        if variant == "off":
            acl["enabled"] = False
        elif variant == "queryable visible":
            acl["rules"].append({"id": "visible", "messages": ["declare_queryable"], "flows": ["egress"],
                                 "permission": "allow", "key_exprs": [KEYS.all]})
            acl["subjects"].append({"id": "anyone"})   # a subject with no property matches every peer
            acl["policies"].append({"rules": ["visible"], "subjects": ["anyone"]})
        cfg.insert_json5("access_control", json.dumps(acl))
        with zenoh.open(cfg) as node:
            q = node.declare_queryable(KEYS.declaration, lambda query: query.reply(query.key_expr, b"declared"))
            with open_as(controller_config, f"tls/localhost:{port}", **intruder) as s:
                assert len(peers(s)) == 1
                time.sleep(0.2)
                got = th.get_all(s, {KEYS.declaration: None}, timeout=QUIET if variant != "off" else 5.0)
                answers[variant] = [r.ok.payload.to_bytes() if r.ok is not None else "error reply"
                                    for r in got[KEYS.declaration]]
            q.undeclare()
    assert answers == {"on": [], "queryable visible": [], "off": [b"declared"]}


def test_intruder_cannot_command_the_bench(pki, actuator, controller_config):
    """Puts on the bench's command key from CN=intruder never reach a subscriber of the actuator's
    config (in this process, on another port); with access control off they do (control)."""
    intruder = {"connect_certificate": str(pki / "ca" / "intruder.pem"),
                "connect_private_key": str(pki / "ca" / "intruder.key")}
    received = {}
    for acl in (True, False):
        port = free_port()
        cfg = make_config(str(actuator.config), [f"tls/127.0.0.1:{port}"], None)
        cfg.insert_json5("access_control/enabled", json.dumps(acl))
        got = []
        with zenoh.open(cfg) as node:
            sub = node.declare_subscriber(KEYS.command, lambda sample: got.append(sample.payload.to_bytes()))
            with open_as(controller_config, f"tls/localhost:{port}", **intruder) as s:
                assert len(peers(s)) == 1
                time.sleep(0.3)
                for k in range(3):
                    s.put(KEYS.command, f"forged {k}".encode())
                deadline = time.monotonic() + (QUIET if acl else 5.0)
                while time.monotonic() < deadline and len(got) < 3:
                    time.sleep(0.05)
            sub.undeclare()
        received[acl] = len(got)
    assert received == {True: 0, False: 3}


# ------------------------------------------------------------------------------------- the files


def _tls(cfg) -> dict:
    return json.loads(cfg.get_json("transport/link/tls"))


def test_access_control_config_allows_only_the_controller_on_every_actuator_key():
    cfg = zenoh.Config.from_file(str(ROOT / "deploy" / "tls" / "actuator.json5"))
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    # one subject: the certificate common name "controller", nothing else that could widen it
    (subject,) = acl["subjects"]
    assert subject["id"] == "controller" and subject["cert_common_names"] == ["controller"]
    assert all(v is None for k, v in subject.items() if k not in ("id", "cert_common_names")), subject
    assert all(p["subjects"] == ["controller"] for p in acl["policies"])
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    allowed = [(set(rules[rid]["messages"]), zenoh.KeyExpr(k)) for p in acl["policies"] for rid in p["rules"]
               for k in rules[rid]["key_exprs"]]

    def covered(key: str, messages: set[str]) -> bool:
        return all(any(m in msgs and ke.includes(zenoh.KeyExpr(key)) for msgs, ke in allowed) for m in messages)

    # every key of protocol.keys.Keys, found by introspection, so that a new key is not forgotten
    names = [n for n, v in vars(Keys).items() if isinstance(v, property) and n not in ("all", "actuator")]
    assert {"declaration", "error_sets", "contract", "bench_reset", "bench_report", "ping"} <= set(names)
    queryables = {"declaration", "error_sets", "switch_bounds", "contract", "contract_current", "bench_reset",
                  "bench_report", "ping"}
    for name in names:
        key = getattr(KEYS, name)
        if name in queryables:
            need = {"declare_queryable", "query", "reply"}
        elif "alive" in key:
            need = {"liveliness_token", "liveliness_query", "declare_liveliness_subscriber"}
        else:
            need = {"declare_subscriber", "put"}
        assert covered(key, need), f"the controller may not use {name} ({key}): {sorted(need)}"
    assert covered(KEYS.controller_liveliness("controller"), {"liveliness_token"})


def test_compose_tls_file_matches_the_configs_and_the_command_lines(compose):
    from actuator_node.cli import build_parser as actuator_parser
    from controller_node.cli.main import build_parser as controller_parser

    services = compose["services"]
    assert set(services) == {"actuator", "controller"}
    assert services["controller"]["depends_on"] == {"actuator": {"condition": "service_started"}}
    assert "results" in compose["volumes"]
    parsers = {"actuator": (("actuator-node", "serve"), actuator_parser),
               "controller": (("controller-node", "run"), controller_parser)}
    configs = {}
    for name, svc in services.items():
        cmd = svc["command"]
        (exe, sub), parser = parsers[name]
        assert cmd[:2] == [exe, sub]
        parser().parse_args(cmd[1:])
        for path in cmd:
            if path.startswith("cases/"):
                assert (ROOT / path).is_file(), path
        table = th.mounts(svc, {"CASCADE_TLS_DIR": "/host/tls"})
        config = cmd[cmd.index("--zenoh-config") + 1]
        assert table[config] == (f"./deploy/tls/{name}.json5", "ro")
        cfg = zenoh.Config.from_file(str(ROOT / "deploy" / "tls" / f"{name}.json5"))
        configs[name] = cfg
        tls = _tls(cfg)
        files = {v for k, v in tls.items() if isinstance(v, str)}
        # every certificate path in the config is mounted, read-only, from $CASCADE_TLS_DIR; the
        # service gets its own key and no other, and never the CA's key
        mounted = {t: s for t, (s, mode) in table.items() if t.startswith("/etc/cascade/tls/")}
        assert files == set(mounted), (files, mounted)
        assert all(table[t][1] == "ro" for t in mounted)
        assert sorted(Path(s).name for s in mounted.values()) == sorted(["ca.pem", f"{name}.pem", f"{name}.key"])
        assert all(s.startswith("/host/tls/") for s in mounted.values())
        assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
        assert tls["enable_mtls"] is True
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    act, ctl = configs["actuator"], configs["controller"]
    assert _tls(act)["listen_certificate"].endswith("/actuator.pem")
    assert _tls(ctl)["connect_certificate"].endswith("/controller.pem") and _tls(ctl)["verify_name_on_connect"]
    assert json.loads(act.get_json("access_control/enabled")) is True
    (listen,) = json.loads(act.get_json("listen/endpoints"))
    (connect,) = json.loads(ctl.get_json("connect/endpoints"))
    port = listen.rsplit(":", 1)[1]
    assert listen.startswith("tls/") and connect == f"tls/actuator:{port}"
    assert json.loads(ctl.get_json("listen/endpoints")) == []
    assert services["actuator"]["ports"] == [f"127.0.0.1:{port}:{port}"]


def test_make_certs_gives_the_identities_the_configs_expect(procs, pki):
    for name in ("actuator", "controller", "intruder"):
        subject, san = th.cert_subject_and_san(procs, pki / "ca" / f"{name}.pem")
        assert subject == f"CN = {name}"
        # "actuator" is the compose service name the controller connects to
        assert f"DNS:{name}" in san and "DNS:localhost" in san and "IP Address:127.0.0.1" in san
        assert (pki / "ca" / f"{name}.key").stat().st_mode & 0o077 == 0, "private key readable by others"
    ok = procs.run(["openssl", "verify", "-CAfile", str(pki / "ca" / "ca.pem"), str(pki / "other-ca" / "controller.pem")],
                   capture_output=True, text=True, timeout=60)
    assert ok.returncode != 0, "the second CA must be unrelated"


def test_no_private_key_is_in_the_repository(procs):
    """Keys are made per test run; none is tracked (or, without git, lies outside ignored certs/)."""
    listed = procs.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, timeout=60) \
        if shutil.which("git") and (ROOT / ".git").exists() else None
    if listed is not None and listed.returncode == 0:
        files = [ROOT / f for f in listed.stdout.decode().split("\0") if f]
    else:
        files = [p for p in ROOT.rglob("*") if not ({".git", ".venv", "certs", "node_modules"} & set(p.parts))]
    # a PEM private key: the header line followed by base64 (this file names the header, without a key)
    pem = re.compile(rb"-----BEGIN [A-Z ]*PRIVATE KEY-----\s*\n[A-Za-z0-9+/=]{40,}")
    hits = [str(f.relative_to(ROOT)) for f in files
            if f.is_file() and f.stat().st_size < 1_000_000 and pem.search(f.read_bytes())]
    assert hits == []


def test_a_second_allowed_controller_cannot_swap_the_running_contract(procs, pki, actuator, controller_config, compose,
                                                                      tmp_path):
    """Issue 8 under TLS: while ``controller-node run`` drives a robust 0.5 degree loop, a second
    session with a valid CN=controller certificate keeps accepting 0.1 degree contracts under its own
    controller id (before contract sessions, such an acceptance made the bench reject 32 of 34 of
    the first controller's commands). Now each controller holds its own contract: the loop finishes
    with no breach, no rejected command and no violation."""
    from helpers import ControllerSession

    from controller_node.node.errors import RemoteError

    cmd = th.rehearse("controller", compose["services"]["controller"], pki / "ca", tmp_path)
    cmd += ["--connect", actuator.connect, "--designs", "robust", "--contract-deg", "0.5", "--wait", "10"]
    out = Path(cmd[cmd.index("--out") + 1])
    stop = threading.Event()
    accepted, refused = [0], [0]
    with open_as(controller_config, actuator.connect) as second:
        wait_alive(second, KEYS.liveliness, 10)

        def swap():
            while not stop.is_set():
                try:
                    ControllerSession(second, KEYS, "controller-2", du_max=[float(np.deg2rad(0.1))])
                    accepted[0] += 1
                except RemoteError:
                    refused[0] += 1
                time.sleep(0.005)

        t = threading.Thread(target=swap, daemon=True)
        t.start()
        done = procs.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, env=_env())
        stop.set()
        t.join(10)
    assert done.returncode == 0, done.stderr[-1500:]
    (run,) = json.loads((out / "summary.json").read_text())["runs"]
    assert accepted[0] >= 5, (accepted, refused)          # the second controller's contracts were agreed
    assert run["violations"] == 0 and run["bench_contract_breaches"] == 0
    assert run["commands_not_applied"] == 0 and run["contract_monitor"]["breaches"] == 0
    assert abs(float(np.rad2deg(np.ravel(run["du_max"])[0])) - 0.5) < 1e-9
