"""A fair, bounded actuator: another client's error-set round trips while one client floods.

    python benchmarks/bench_sessions.py [--quick] [--threads N]

An `actuator-node serve` (vehicle case, lockstep bench) on 127.0.0.1; an honest client in this
process sends the demo's error-set request every 20 ms; a third peer (`python -m casestudy.attack
flood`, its own process) floods from N threads (default 12) with each kind in turn:

* refusals  a new too-short T_s per request (the issue's attack; before: p99 0.3-7 s)
* distinct  valid requests for ever new plant channels (a real computation each)
* same      one valid request over and over
* ping      60 KiB pings and 100 KiB pings (refused as too large)

Printed per kind: the honest client's median and p99 beside its own figures with no flood (same
run, same process), the flood's answers by kind, and the actuator's RSS growth over the flood
(target: p99 <= 50 ms; RSS growth < 20 MB over 20 s).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from casestudy.attack import KINDS, measure, rss_mb  # noqa: E402
from casestudy.processes import free_port, node_env, start_actuator, stop  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.session import make_config, open_session, wait_for_liveliness  # noqa: E402

CASE = ROOT / "cases" / "vehicle_steering.toml"
ACTUATOR = ROOT / "cases" / "steering_actuator.toml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 s per flood instead of 20")
    ap.add_argument("--threads", type=int, default=12, help="flooding threads (default 12)")
    args = ap.parse_args(argv)
    seconds = 8.0 if args.quick else 20.0
    keys = Keys()
    port = free_port()
    act = start_actuator(port, ACTUATOR, CASE)
    s = open_session(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
    rows = []
    try:
        if not wait_for_liveliness(s, keys.liveliness, 10):
            raise RuntimeError("actuator did not come up")
        measure(s, keys, 1.0)
        base = measure(s, keys, min(seconds, 10.0))
        for kind in KINDS:
            rss0 = rss_mb(act.pid)
            fl = subprocess.Popen([sys.executable, "-m", "casestudy.attack", "flood", "--connect",
                                   f"tcp/127.0.0.1:{port}", "--kind", kind, "--threads", str(args.threads),
                                   "--seconds", str(seconds)], stdout=subprocess.PIPE, text=True, env=node_env(),
                                  cwd=str(ROOT))
            fl.stdout.readline()
            time.sleep(0.5)
            lat = measure(s, keys, seconds - 1.5)
            out = fl.communicate(timeout=seconds + 60)[0].strip()
            rows.append((kind, lat, out, rss_mb(act.pid) - rss0))
    finally:
        s.close()
        stop(act)
    b50, b99 = np.median(base) * 1e3, np.percentile(base, 99) * 1e3
    print(f"Another client's error-set round trip while one client floods from {args.threads} threads "
          f"({seconds:g} s each; target p99 <= 50 ms; RSS growth < 20 MB)")
    print(f"  {'flood':<10} {'median':>8} {'p99':>8} {'p99 / no flood':>15} {'RSS growth':>11}   flood answers")
    print(f"  {'none':<10} {b50:6.2f}ms {b99:6.2f}ms {1.0:14.1f}x {'':>11}")
    for kind, lat, out, drss in rows:
        unanswered = int(np.sum(~np.isfinite(lat)))
        fin = lat[np.isfinite(lat)]
        p50, p99 = np.median(fin) * 1e3, np.percentile(lat, 99) * 1e3 if not unanswered else float("inf")
        print(f"  {kind:<10} {p50:6.2f}ms {p99:6.2f}ms {p99 / b99:14.1f}x {drss:8.1f} MB   {out}"
              + (f"  ({unanswered} unanswered)" if unanswered else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
