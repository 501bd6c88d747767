"""A third peer for integration tests: floods an actuator the way a careless or hostile client would.

    python -m casestudy.attack flood --connect tcp/127.0.0.1:7447 --kind refusals --threads 4 --seconds 20

Kinds of flood (each request is a real Zenoh get() on the actuator's keys, from this process):

* ``refusals``  error-set requests the actuator must refuse: T_s drawn in [1e-6, 3e-4] s, where the
                vehicle case's actuator is too slow (each T_s new, so no answer can be reused);
* ``distinct``  valid error-set requests for ever new plant channels (a real computation each);
* ``same``      one valid error-set request, over and over;
* ``ping``      pings of 60 KiB (accepted) and of 100 KiB (refused as too large by the node);
                larger ones are not even reassembled by Zenoh (protocol.session.bound_messages).

It prints one line at the end: requests sent, replies by kind. ``measure`` (below) is the honest
client's side: error-set round trips of a normal request while the flood runs.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import uuid

import numpy as np

from protocol.cli import actuator_id
from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import ErrorSetRequest

__all__ = ["measure", "flood", "rss_mb"]

KINDS = ("refusals", "distinct", "same", "ping")


def _vehicle_channel():
    from pathlib import Path

    from controller_node.design.case import load_case

    c = load_case(Path(__file__).resolve().parent.parent / "cases" / "vehicle_steering.toml")
    return c.plant.A.tolist(), c.plant.B.tolist(), float(c.ts)


def flood(session, keys: Keys, kind: str, threads: int, seconds: float) -> dict:
    """Send requests of ``kind`` from ``threads`` threads for ``seconds``; count the answers."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}")
    A, B, ts = _vehicle_channel()
    counts: dict[str, int] = {}
    lock = threading.Lock()
    stop = time.monotonic() + seconds

    def one(rng, prefix, i):   # one requester: the same request-id prefix from every thread
        if kind == "ping":
            size = 60 * 1024 if i % 2 else 100 * 1024     # the largest accepted; one refused
            return keys.ping, b"\x00" * size
        if kind == "refusals":
            t, a, b = float(10 ** rng.uniform(-6, np.log10(3e-4))), A, B
        elif kind == "distinct":
            a = (np.array(A) * (1 + 0.2 * rng.uniform(-1, 1, (2, 2)))).tolist()
            t, b = ts, B
        else:
            t, a, b = ts, A, B
        req = ErrorSetRequest(request_id=f"{prefix}-{i}", du_max=[0.005], ts=t, A_p=a, B_p=b)
        return keys.error_sets, encode(req)

    def run(seed):
        rng = np.random.default_rng(seed)
        i = seed << 32
        while time.monotonic() < stop:
            key, payload = one(rng, "flood", i)
            i += 1
            got = "none"
            for r in session.get(key, payload=payload, timeout=10):
                if r.ok is not None:
                    got = "ok"
                else:
                    try:
                        got = str(decode(r.err.payload.to_bytes()).code)
                    except Exception:
                        got = "zenoh-error"
            with lock:
                counts[got] = counts.get(got, 0) + 1

    ts_ = [threading.Thread(target=run, args=(s,), daemon=True) for s in range(threads)]
    for t in ts_:
        t.start()
    for t in ts_:
        t.join()
    return counts


def measure(session, keys: Keys, seconds: float, period: float = 0.02) -> np.ndarray:
    """An honest client: one normal error-set request (the demo's, a new request id each time)
    every ``period`` s for ``seconds``; returns the round trips in seconds (inf when unanswered)."""
    A, B, ts = _vehicle_channel()
    out = []
    prefix = uuid.uuid4().hex[:16]
    stop = time.monotonic() + seconds
    i = 0
    while time.monotonic() < stop:
        req = encode(ErrorSetRequest(request_id=f"{prefix}-{i}", du_max=[float(np.deg2rad(0.3))], ts=ts, A_p=A, B_p=B))
        i += 1
        t0 = time.perf_counter()
        ok = any(r.ok is not None for r in session.get(keys.error_sets, payload=req, timeout=10))
        out.append(time.perf_counter() - t0 if ok else float("inf"))
        time.sleep(period)
    return np.array(out)


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` in MB (Linux: VmRSS of /proc/PID/status)."""
    with open(f"/proc/{pid}/status") as fh:
        return int(fh.read().split("VmRSS:")[1].split()[0]) / 1024


def main(argv=None) -> int:
    from protocol.cli import pin_blas_threads
    from protocol.session import make_config, open_session, wait_for_liveliness

    ap = argparse.ArgumentParser(prog="casestudy.attack", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("flood", help="flood the actuator's queryables")
    f.add_argument("--connect", required=True)
    f.add_argument("--prefix", default="cascade")
    f.add_argument("--id", default="steering")
    f.add_argument("--kind", choices=KINDS, default="refusals")
    f.add_argument("--threads", type=int, default=4)
    f.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args(argv)
    pin_blas_threads()
    keys = Keys(args.prefix, actuator_id(args))
    s = open_session(make_config(None, ["tcp/127.0.0.1:0"], [args.connect]))
    try:
        if not wait_for_liveliness(s, keys.liveliness, 10):
            print("casestudy.attack: no actuator", file=sys.stderr)
            return 3
        print("flooding", flush=True)
        counts = flood(s, keys, args.kind, args.threads, args.seconds)
        print(" ".join(f"{k}={v}" for k, v in sorted(counts.items())), flush=True)
    finally:
        s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
