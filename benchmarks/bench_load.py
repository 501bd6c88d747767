"""Load figures for `make bench`: one actuator node, 20 controller sessions at once.

    python benchmarks/bench_load.py [--sessions 20] [--processes 4] [--queries 300]

The actuator runs as a real process (``actuator-node serve``). The controller sessions are spread
over worker processes with several Zenoh sessions each, one thread per session (default 4 x 5).
Every measured phase starts in all workers at once: one line on stdin to each, back to back, then
a barrier between the threads of a worker. The baseline runs in the same run and through the same
code: one session of the first worker, while the other sessions are idle.

* error-set queries: throughput (requests/s over the phase's wall time) and latency percentiles
  (p50, p90, p99, max) with 1 session and with 20 concurrent sessions, side by side with their
  ratio. Each session sends its next request when the last one is answered, with a random Delta U
  on its own plant channel. Half of the sessions use the case's channel and the other half use a
  slightly scaled A_p or another T_s. All gains are already cached, from the warm-up. The
  actuator's CPU time per request comes from /proc. It shows whether the actuator or the
  machine is the limit: 2 cores run the actuator and all the clients;
* the whole 5-contract negotiation (Algorithm 1 + C + contract acceptance): one session alone
  vs 20 sessions at once (wall time from the first start to the last end).

Every reply is checked against the in-process reference ``error_sets`` (1e-12 relative) before
the figures are printed. Timings are this machine's; nothing here is asserted in the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CASE = ROOT / "cases" / "vehicle_steering.toml"
ACTUATOR = ROOT / "cases" / "steering_actuator.toml"
TS_CHOICES = (0.3, 0.25, 0.35, 0.2)
TIMEOUT = 20.0


def session_spec(i: int) -> dict:
    """Session i: even = the case's channel, odd = its own channel (scaled A_p, another T_s)."""
    if i % 2 == 0:
        return {"id": i, "a_scale": 1.0, "ts": None, "du_scale": 1.0 - 0.01 * i, "seed": i}
    return {"id": i, "a_scale": 1.0 + 0.0005 * (i + 1), "ts": TS_CHOICES[(i // 2) % len(TS_CHOICES)],
            "du_scale": 1.0, "seed": i}


def channel(case, spec):
    from controller_node.core.model import Plant

    P = case.plant
    return (Plant.from_matrices(P.A * spec["a_scale"], P.B, P.C, P.D),
            case.ts if spec["ts"] is None else spec["ts"])


# --- worker process -------------------------------------------------------------------------

class _Controller:
    def __init__(self, session, spec, case):
        from controller_node.node.remote import ZenohActuatorPort
        from protocol.keys import Keys

        self.spec, self.case = spec, case
        self.plant, self.ts = channel(case, spec)
        self.model = self.plant.sampled(self.ts).incremental()
        self.port = ZenohActuatorPort(session, Keys(), timeout=TIMEOUT)
        self.rng = np.random.default_rng(spec["seed"])

    def queries(self, out, n):
        lat = out["latencies"]
        for _ in range(n):
            du = np.deg2rad(self.rng.uniform(0.05, 0.6, size=self.plant.m))
            t = time.perf_counter()
            ans = self.port.error_sets(du, self.ts, self.plant.A, self.plant.B)
            lat.append(time.perf_counter() - t)
            out["answers"].append([du.tolist(), ans.W_x.tolist(), ans.W_u.tolist()])

    def negotiate(self, out, n):
        from controller_node.core.negotiation import negotiate

        c = self.case
        self.port.round_trips.clear()
        for du in c.du_max_list:
            neg = negotiate(self.port, self.model, c.y_max, c.u_max, du * self.spec["du_scale"])
            if not self.port.accept(neg.contract).accepted:
                raise RuntimeError("contract not acknowledged")
            out["answers"] += [[a.du_max.tolist(), a.W_x.tolist(), a.W_u.tolist()] for a in neg.attempts]
        out["latencies"] = list(self.port.round_trips)


def _run(ctl, op, n, barrier, out):
    out.update(id=ctl.spec["id"], answers=[], latencies=[], error=None)
    try:
        barrier.wait(30)
        out["t0"] = time.monotonic()      # CLOCK_MONOTONIC: comparable between processes
        getattr(ctl, op)(out, n)
        out["t1"] = time.monotonic()
    except Exception as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"


def worker_main(argv) -> int:
    """Open one session per spec; then for each command line {"op", "n", "active"} run it."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--specs", required=True)
    args = ap.parse_args(argv)
    import zenoh

    from controller_node.design.case import load_case
    from protocol.keys import Keys
    from protocol.session import make_config, wait_for_liveliness

    case = load_case(CASE)
    specs = json.loads(args.specs)
    sessions = [zenoh.open(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{args.port}"]))
                for _ in specs]
    try:
        ok = all(wait_for_liveliness(s, Keys().liveliness, 10) for s in sessions)
        ctls = [_Controller(s, spec, case) for s, spec in zip(sessions, specs)]
        print(json.dumps({"ready": ok}), flush=True)
        for line in sys.stdin:
            cmd = json.loads(line)
            active = ctls[:cmd["active"]]
            outs = [{} for _ in active]
            if active:
                barrier = threading.Barrier(len(active))
                threads = [threading.Thread(target=_run, args=(c, cmd["op"], cmd["n"], barrier, o))
                           for c, o in zip(active, outs)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
            print(json.dumps({"results": outs}), flush=True)
    finally:
        for s in sessions:
            s.close()
    return 0


# --- the benchmark --------------------------------------------------------------------------

def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc); NaN elsewhere."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


class Load:
    """The worker processes and their sessions; :meth:`run` starts one phase in all of them."""

    def __init__(self, port: int, sessions: int, processes: int, actuator_pid: int):
        from casestudy.processes import node_env

        self.actuator_pid = actuator_pid
        self.specs = [session_spec(i) for i in range(sessions)]
        per = -(-sessions // processes)
        self.chunks = [self.specs[i:i + per] for i in range(0, sessions, per)]
        self.workers = [subprocess.Popen(
            [sys.executable, __file__, "--worker", "--port", str(port), "--specs", json.dumps(chunk)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=node_env()) for chunk in self.chunks]
        for w in self.workers:
            line = w.stdout.readline()
            if not line or not json.loads(line)["ready"]:
                raise RuntimeError("a load worker did not connect to the actuator")

    def run(self, op: str, n: int, sessions: int) -> dict:
        """``op`` on the first ``sessions`` sessions at once; raises if any reply failed."""
        cmds, left = [], sessions
        for chunk in self.chunks:
            k = min(left, len(chunk))
            cmds.append(json.dumps({"op": op, "n": n, "active": k}) + "\n")
            left -= k
        cpu0 = _cpu_seconds(self.actuator_pid)
        for w, c in zip(self.workers, cmds):
            w.stdin.write(c)
            w.stdin.flush()
        results = []
        for w in self.workers:
            line = w.stdout.readline()
            if not line:
                raise RuntimeError(f"a load worker died during {op}")
            results += json.loads(line)["results"]
        cpu = _cpu_seconds(self.actuator_pid) - cpu0
        errors = [f"session {r['id']}: {r['error']}" for r in results if r["error"]]
        if errors:
            raise RuntimeError(f"{op}: " + "; ".join(errors))
        lat = [x for r in results for x in r["latencies"]]
        wall = max(r["t1"] for r in results) - min(r["t0"] for r in results)
        return {"results": results, "latencies": lat, "wall": wall, "actuator_cpu": cpu,
                "requests": len(lat), "per_session": [r["t1"] - r["t0"] for r in results]}

    def close(self) -> None:
        for w in self.workers:
            try:
                w.stdin.close()
                w.wait(10)
            except Exception:
                w.kill()


def check(case, act, specs, phases) -> int:
    """Every reply against the in-process reference; returns how many were checked."""
    from actuator_node.core.error_sets import error_gains, error_sets

    gains, n = {}, 0
    for ph in phases:
        for r in ph["results"]:
            spec = specs[r["id"]]
            plant, ts = channel(case, spec)
            if r["id"] not in gains:
                gains[r["id"]] = error_gains(act, plant.A, plant.B, ts)
            for du, W_x, W_u in r["answers"]:
                ref = error_sets(act, plant.A, plant.B, ts, np.array(du), gains=gains[r["id"]])
                for got, want in ((W_x, ref.W_x), (W_u, ref.W_u)):
                    if not np.all(np.abs(np.asarray(got) - want) <= 1e-12 * np.abs(want)):
                        raise AssertionError(f"session {r['id']}: wrong error sets for du {du}: {got} vs {want}")
                n += 1
    return n


def _us(x: float) -> str:
    return f"{x * 1e6:8.0f}us" if x < 0.1 else f"{x * 1e3:8.1f}ms"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=20, help="concurrent controller sessions (default 20)")
    ap.add_argument("--processes", type=int, default=4, help="worker processes they are spread over (default 4)")
    ap.add_argument("--queries", type=int, default=300, help="error-set queries per session under load (default 300)")
    ap.add_argument("--baseline-queries", type=int, default=2000, help="queries of the 1-session baseline")
    ap.add_argument("--rounds", type=int, default=2, help="baseline/load alternations, pooled (default 2)")
    args = ap.parse_args(argv)

    from actuator_node.files import load_actuator
    from casestudy.processes import free_port, start_actuator, stop
    from controller_node.design.case import load_case

    case, act = load_case(CASE), load_actuator(ACTUATOR)
    S = args.sessions
    t_start = time.perf_counter()
    port = free_port()
    proc = start_actuator(port, ACTUATOR, CASE)
    load = None
    try:
        load = Load(port, S, args.processes, proc.pid)
        checked = []
        # warm-up, not measured: every session negotiates once (fills the actuator's gain cache)
        checked.append(load.run("negotiate", 0, S))
        base_q, load_q, base_neg, load_neg = [], [], [], []
        for _ in range(args.rounds):          # alternated, so both see the same machine state
            base_q.append(load.run("queries", args.baseline_queries, 1))
            load_q.append(load.run("queries", args.queries, S))
            base_neg.append(load.run("negotiate", 0, 1))
            load_neg.append(load.run("negotiate", 0, S))
        checked += base_q + load_q + base_neg + load_neg
        n_checked = check(case, act, load.specs, checked)
    finally:
        if load is not None:
            load.close()
        status = stop(proc)
    if status != 0:
        raise RuntimeError(f"actuator-node did not stop cleanly (status {status})")

    def pooled(phases):
        lat = [x for p in phases for x in p["latencies"]]
        req = sum(p["requests"] for p in phases)
        wall = sum(p["wall"] for p in phases)
        cpu = sum(p["actuator_cpu"] for p in phases)
        return {"lat": lat, "req": req, "thr": req / wall, "cpu": cpu / req}

    b, L = pooled(base_q), pooled(load_q)
    print(f"Load: one actuator node, error-set queries, 1 session (baseline) vs {S} concurrent sessions "
          f"in {len(load.chunks)} processes (same run, {args.rounds} alternations pooled; {os.cpu_count()} cores "
          "for the actuator and all clients)")
    print(f"  {'':22} {'1 session':>12} {f'{S} sessions':>12} {'ratio':>8}")
    print(f"  {'queries':22} {b['req']:12d} {L['req']:12d}")
    print(f"  {'throughput':22} {b['thr']:8.0f} r/s {L['thr']:8.0f} r/s {L['thr'] / b['thr']:7.2f}x")
    for name, q in (("latency p50", 50), ("latency p90", 90), ("latency p99", 99), ("latency max", 100)):
        x, y = float(np.percentile(b["lat"], q)), float(np.percentile(L["lat"], q))
        print(f"  {name:22} {_us(x):>12} {_us(y):>12} {y / x:7.2f}x")
    print(f"  {'actuator CPU / request':22} {_us(b['cpu']):>12} {_us(L['cpu']):>12} {L['cpu'] / b['cpu']:7.2f}x")

    one = statistics.median(p["wall"] for p in base_neg)
    many = statistics.median(p["wall"] for p in load_neg)
    per = statistics.median(x for p in load_neg for x in p["per_session"])
    rt_b = [x for p in base_neg for x in p["latencies"]]
    rt_l = [x for p in load_neg for x in p["latencies"]]
    print(f"\nWhole 5-contract negotiation (Algorithm 1 + C + acceptance), median of {args.rounds}:")
    print(f"  {'':22} {'1 session':>12} {f'{S} sessions':>12} {'ratio':>8}")
    print(f"  {'wall time':22} {_us(one):>12} {_us(many):>12} {many / one:7.2f}x")
    print(f"  {'negotiations / s':22} {1 / one:10.1f}/s {S / many:10.1f}/s {S * one / many:7.2f}x")
    print(f"  {'per session (median)':22} {_us(one):>12} {_us(per):>12} {per / one:7.2f}x")
    for name, q in (("round trip p50", 50), ("round trip p99", 99)):
        x, y = float(np.percentile(rt_b, q)), float(np.percentile(rt_l, q))
        print(f"  {'error-set ' + name:22} {_us(x):>12} {_us(y):>12} {y / x:7.2f}x")
    print(f"  all {n_checked} replies equal the in-process reference (1e-12 relative), no timeouts, "
          f"actuator stopped with status {status}; {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    if "--worker" in sys.argv:
        sys.exit(worker_main(sys.argv[1:]))
    sys.exit(main())
