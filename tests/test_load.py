"""Load: one actuator node answers 20 controller sessions that negotiate at the same time.

The actuator runs as a real process (``actuator-node serve``). The 20 controller sessions are
spread over 4 OS processes with 5 Zenoh sessions each, one thread per session. Each session
opens its own peer session and waits for the actuator's liveliness token. The test then runs two
phases. It starts each phase with one line on stdin, sent to the 4 processes back to back, and
inside a process the 5 threads also wait at a barrier. So all 20 sessions really work at once:

1. ``negotiate``: U_a, then the whole 5-contract negotiation (Algorithm 1 + C + contract
   acceptance);
2. ``query``: 40 error-set requests with random Delta U. Phase 2 starts only after every session
   has its contracts, see ``test_accept_survives_other_sessions_queries`` for why.

The sessions do not all ask the same question, so the actuator's gain cache is not the only
code path that gets tested. Even-numbered sessions use the case's plant channel and T_s, each
with its own scaled Delta U sequence. These hit the cache after the first request. Odd-numbered
sessions each use their own channel: a slightly scaled A_p and one of several T_s values. For
these the actuator computes the gains cold, and it does so concurrently.

The test checks that every reply equals the in-process reference
``error_sets(load_actuator(...), A_p, B_p, ts, du)`` to 1e-12 relative. It also checks that
every contract was acknowledged, that nothing timed out, that the 20 sessions of each phase
really overlapped in time, that the actuator still serves afterwards and that it stops on
SIGTERM with status 0. There are no timing assertions here; the speed figures come from
``benchmarks/bench_load.py``.

``python tests/test_load.py --worker --port P --specs JSON`` is the worker process (internal).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CASE = ROOT / "cases" / "vehicle_steering.toml"
ACTUATOR = ROOT / "cases" / "steering_actuator.toml"

PROCESSES, SESSIONS_PER_PROCESS = 4, 5
EXTRA_QUERIES = 40
TIMEOUT = 20.0          # per query; generous, a timeout is a failure either way
TS_CHOICES = (0.3, 0.25, 0.35, 0.2)


def session_spec(i: int) -> dict:
    """Session i: even = case channel with its own Delta U scale, odd = its own channel."""
    if i % 2 == 0:
        return {"id": i, "a_scale": 1.0, "ts": None, "du_scale": 1.0 - 0.01 * i, "seed": i}
    return {"id": i, "a_scale": 1.0 + 0.0005 * (i + 1), "ts": TS_CHOICES[(i // 2) % len(TS_CHOICES)],
            "du_scale": 1.0, "seed": i}


def channel(case, spec):
    """The plant (A_p scaled), T_s and Delta U scale of one session, as its controller uses them."""
    from controller_node.core.model import Plant

    P = case.plant
    plant = Plant.from_matrices(P.A * spec["a_scale"], P.B, P.C, P.D)
    ts = case.ts if spec["ts"] is None else spec["ts"]
    return plant, ts


# --- worker process -------------------------------------------------------------------------

class _Controller:
    """One controller session of a worker: its own Zenoh session, plant channel and actuator port."""

    def __init__(self, session, spec: dict, case):
        from controller_node.node.remote import ZenohActuatorPort
        from protocol.keys import Keys

        self.spec, self.case = spec, case
        self.plant, self.ts = channel(case, spec)
        self.model = self.plant.sampled(self.ts).incremental()
        self.port = ZenohActuatorPort(session, Keys(), timeout=TIMEOUT)
        self.rng = np.random.default_rng(spec["seed"])

    def negotiate(self, out: dict) -> None:
        """Phase 1: U_a, then the 5 contracts, each Algorithm 1 + C + acceptance."""
        from controller_node.core.negotiation import negotiate

        case = self.case
        d = self.port.declare()
        out["decl"] = [d.u_min.tolist(), d.u_max.tolist()]
        for du in case.du_max_list:
            neg = negotiate(self.port, self.model, case.y_max, case.u_max, du * self.spec["du_scale"])
            for a in neg.attempts:
                out["answers"].append([a.du_max.tolist(), self.ts, a.W_x.tolist(), a.W_u.tolist()])
            ack = self.port.accept(neg.contract)
            out["acks"].append([neg.contract.du_max.tolist(), neg.contract.W_x.tolist(),
                                neg.contract.W_u.tolist(), ack.accepted])

    def query(self, out: dict) -> None:
        """Phase 2: error-set requests with random Delta U in [0.05, 0.6] degree."""
        for _ in range(EXTRA_QUERIES):
            du = np.deg2rad(self.rng.uniform(0.05, 0.6, size=self.plant.m))
            ans = self.port.error_sets(du, self.ts, self.plant.A, self.plant.B)
            out["answers"].append([du.tolist(), self.ts, ans.W_x.tolist(), ans.W_u.tolist()])


def _run_phase(ctl: _Controller, phase: str, barrier: threading.Barrier, out: dict) -> None:
    out.update(id=ctl.spec["id"], answers=[], acks=[], error=None)
    try:
        barrier.wait(30)
        out["t0"] = time.monotonic()      # CLOCK_MONOTONIC: comparable between processes
        getattr(ctl, phase)(out)
        out["t1"] = time.monotonic()
    except Exception as exc:   # reported to the parent, which fails the test with it
        out["error"] = f"{type(exc).__name__}: {exc}"


def worker_main(argv) -> int:
    """Open one session per spec, say ready, then run each phase the parent starts with a line."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--specs", required=True)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import zenoh

    from controller_node.design.case import load_case
    from protocol.keys import Keys
    from protocol.session import make_config, wait_for_liveliness

    specs = json.loads(args.specs)
    case = load_case(CASE)
    sessions = [zenoh.open(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{args.port}"]))
                for _ in specs]
    try:
        if not all(wait_for_liveliness(s, Keys().liveliness, 10) for s in sessions):
            print(json.dumps({"ready": False}), flush=True)
            return 1
        ctls = [_Controller(s, spec, case) for s, spec in zip(sessions, specs)]
        print(json.dumps({"ready": True}), flush=True)
        for line in sys.stdin:
            phase = line.strip()
            if phase not in ("negotiate", "query"):
                break
            barrier = threading.Barrier(len(ctls))
            outs = [{} for _ in ctls]
            threads = [threading.Thread(target=_run_phase, args=(c, phase, barrier, o)) for c, o in zip(ctls, outs)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            print(json.dumps({"results": outs}), flush=True)
    finally:
        for s in sessions:
            s.close()
    return 0


# --- the test -------------------------------------------------------------------------------

def _close_enough(got, want) -> bool:
    got, want = np.asarray(got, float), np.asarray(want, float)
    return got.shape == want.shape and bool(np.all(np.abs(got - want) <= 1e-12 * np.abs(want)))


def _phase(workers, phase: str) -> list[dict]:
    """Start ``phase`` in every worker, back to back, and collect the 20 sessions' results."""
    for w in workers:
        w.stdin.write(phase + "\n")
        w.stdin.flush()
    results = []
    for w in workers:
        line = _readline(w, 120)
        assert line, f"worker died or hung in phase {phase}: {_stderr(w)}"
        results += json.loads(line)["results"]
    return results


def _readline(w: subprocess.Popen, timeout: float) -> str:
    """One line of the worker's stdout, or "" if none came within ``timeout`` seconds."""
    got: list[str] = []
    t = threading.Thread(target=lambda: got.append(w.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    return got[0] if got else ""


def _stderr(w: subprocess.Popen) -> str:
    if w.poll() is None:
        w.kill()
    return w.stderr.read()[-2000:]


def test_twenty_sessions_negotiate_at_once(procs):
    from actuator_node.core.error_sets import error_sets
    from actuator_node.files import load_actuator
    from casestudy.processes import free_port, node_env
    from controller_node.design.case import load_case

    case = load_case(CASE)
    act = load_actuator(ACTUATOR)
    specs = [session_spec(i) for i in range(PROCESSES * SESSIONS_PER_PROCESS)]
    port = free_port()
    proc = procs.start_actuator(port, ACTUATOR, CASE)
    workers = []
    try:
        for p in range(PROCESSES):
            chunk = specs[p * SESSIONS_PER_PROCESS:(p + 1) * SESSIONS_PER_PROCESS]
            workers.append(procs.popen(
                [sys.executable, __file__, "--worker", "--port", str(port), "--specs", json.dumps(chunk)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=node_env()))
        for w in workers:
            line = _readline(w, 60)
            assert line and json.loads(line)["ready"], f"worker did not get ready: {_stderr(w)}"
        negotiated = _phase(workers, "negotiate")
        queried = _phase(workers, "query")      # only after every session has its 5 contracts
        for w in workers:
            w.stdin.close()
            assert w.wait(30) == 0, f"worker failed ({w.returncode}): {_stderr(w)}"

        for results in (negotiated, queried):
            assert sorted(r["id"] for r in results) == list(range(len(specs)))
            errors = [f"session {r['id']}: {r['error']}" for r in results if r["error"]]
            assert not errors, "\n".join(errors)
            # all 20 sessions were busy at one and the same instant
            assert max(r["t0"] for r in results) < min(r["t1"] for r in results), "the sessions did not overlap"
        merged = {r["id"]: dict(r) for r in negotiated}
        for r in queried:
            merged[r["id"]]["answers"] += r["answers"]

        checked = 0
        for r in merged.values():
            spec = specs[r["id"]]
            plant, ts = channel(case, spec)
            assert r["decl"] == [act.u_min.tolist(), act.u_max.tolist()]
            assert len(r["acks"]) == len(case.du_max_list)
            assert len(r["answers"]) >= len(case.du_max_list) + EXTRA_QUERIES
            for du, ts_, W_x, W_u in r["answers"]:
                assert ts_ == ts
                ref = error_sets(act, plant.A, plant.B, ts, np.array(du))
                assert _close_enough(W_x, ref.W_x) and _close_enough(W_u, ref.W_u), \
                    f"session {r['id']}: du {du}: got W_x {W_x}, W_u {W_u}, want {ref.W_x}, {ref.W_u}"
                checked += 1
            for k, (du, W_x, W_u, accepted) in enumerate(r["acks"]):
                assert accepted, f"session {r['id']}: contract {k} not acknowledged"
                assert np.allclose(du, case.du_max_list[k] * spec["du_scale"], rtol=1e-15, atol=0)
                ref = error_sets(act, plant.A, plant.B, ts, np.array(du))
                assert _close_enough(W_x, ref.W_x) and _close_enough(W_u, ref.W_u)
        assert checked >= len(specs) * (len(case.du_max_list) + EXTRA_QUERIES)

        # the actuator survived the load and still answers correctly
        assert proc.poll() is None, "actuator-node died under load"
        import zenoh

        from controller_node.node.remote import ZenohActuatorPort
        from protocol.keys import Keys
        from protocol.session import make_config, wait_for_liveliness

        s = zenoh.open(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
        try:
            assert wait_for_liveliness(s, Keys().liveliness, 10)
            du = case.du_max_list[2]
            ans = ZenohActuatorPort(s, Keys(), timeout=10).error_sets(du, case.ts, case.plant.A, case.plant.B)
            ref = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
            assert _close_enough(ans.W_x, ref.W_x) and _close_enough(ans.W_u, ref.W_u)
        finally:
            s.close()
    finally:
        for w in workers:
            if w.poll() is None:
                w.kill()
                w.wait(5)
        status = procs.stop(proc)
    assert status == 0, f"actuator-node did not stop cleanly on SIGTERM (status {status})"


def test_accept_survives_other_sessions_queries(procs):
    """A contract can still be accepted after another session made many requests meanwhile.

    Under load this happens when fast controllers have their contracts and go on querying while a
    slow one is still building its C. (The actuator once kept only the last 256 replies of all
    sessions in one FIFO and refused the slow one's acceptance; it now indexes replies by the
    answer an acceptance names.)
    """
    import zenoh

    from casestudy.processes import free_port
    from controller_node.core.negotiation import negotiate
    from controller_node.design.case import load_case
    from controller_node.node.remote import ZenohActuatorPort
    from protocol.keys import Keys
    from protocol.session import make_config, wait_for_liveliness

    case = load_case(CASE)
    model = case.plant.sampled(case.ts).incremental()
    port = free_port()
    proc = procs.start_actuator(port, ACTUATOR, CASE)
    sessions = []
    try:
        for _ in range(2):
            s = zenoh.open(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
            sessions.append(s)
            assert wait_for_liveliness(s, Keys().liveliness, 10)
        slow, chatty = (ZenohActuatorPort(s, Keys(), timeout=TIMEOUT) for s in sessions)
        neg = negotiate(slow, model, case.y_max, case.u_max, case.du_max_list[0])
        for k in range(600):          # more than the old limit of 256
            chatty.error_sets(case.du_max_list[1] * (1 + k * 1e-3), case.ts, case.plant.A, case.plant.B)
        assert slow.accept(neg.contract).accepted
    finally:
        for s in sessions:
            s.close()
        assert procs.stop(proc) == 0


if __name__ == "__main__" and "--worker" in sys.argv:
    sys.exit(worker_main(sys.argv[1:]))
