"""Zenoh figures for `make bench`, each beside its baseline, measured in one run.

* error-set query round trip (actuator computes W_x, W_u) vs a raw get() of the same payload on the
  actuator's ping queryable, same two processes (target: at most 1.5 times);
* control loop: bench publishes x_p(k) -> command u(k) received, measured by the bench
  (target: median at most 1 ms);
* the whole 5-contract negotiation end to end, Algorithm 1 + C + contract acceptance
  (target: at most 0.5 s).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from casestudy.processes import free_port, start_actuator, stop  # noqa: E402
from controller_node.core.loop import ControlLoop, drive  # noqa: E402
from controller_node.core.mpc.mpc import MPC  # noqa: E402
from controller_node.core.mpc.target import TargetCalculator
from controller_node.core.negotiation import negotiate  # noqa: E402
from controller_node.design.case import load_case  # noqa: E402
from controller_node.node.bench import ZenohBench
from controller_node.node.remote import ZenohActuatorPort  # noqa: E402
from protocol.codec import encode
from protocol.keys import Keys
from protocol.messages import ErrorSetRequest  # noqa: E402
from protocol.session import make_config, open_session, wait_for_liveliness  # noqa: E402


def _pct(ts, q):
    return float(np.percentile(ts, q))


def main(n: int = 2000) -> int:
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    keys = Keys()
    port = free_port()
    act = start_actuator(port, ROOT / "cases" / "steering_actuator.toml", ROOT / "cases" / "vehicle_steering.toml")
    session = open_session(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
    try:
        assert wait_for_liveliness(session, keys.liveliness, 10)
        port_ = ZenohActuatorPort(session, keys, timeout=5)
        du = case.du_max_list[2]
        req = ErrorSetRequest(request_id="b" * 32, du_max=du.tolist(), ts=case.ts, A_p=case.plant.A.tolist(),
                              B_p=case.plant.B.tolist())
        req_bytes = encode(req)
        t0 = time.perf_counter()
        port_.error_sets(du, case.ts, case.plant.A, case.plant.B)
        cold = time.perf_counter() - t0
        raw, es = [], []
        for i in range(n):          # interleaved, so both see the same machine state
            t = time.perf_counter()
            replies = list(session.get(keys.ping, payload=req_bytes, timeout=5))
            raw.append(time.perf_counter() - t)
            assert replies and replies[0].ok is not None
            t = time.perf_counter()
            port_.error_sets(du, case.ts, case.plant.A, case.plant.B)
            es.append(time.perf_counter() - t)
        rep_size = len(encode(port_.replies[(tuple(du.tolist()), case.ts)]))
        print(f"Error-set query round trip over Zenoh ({n} each, interleaved; request {len(req_bytes)} B, "
              f"reply {rep_size} B; target <= 1.5x raw)")
        print(f"  {'':26} {'median':>9} {'p90':>9} {'p99':>9}")
        print(f"  {'raw get() on ping (base)':26} {statistics.median(raw) * 1e6:7.0f}us {_pct(raw, 90) * 1e6:7.0f}us "
              f"{_pct(raw, 99) * 1e6:7.0f}us")
        print(f"  {'error-set query (ours)':26} {statistics.median(es) * 1e6:7.0f}us {_pct(es, 90) * 1e6:7.0f}us "
              f"{_pct(es, 99) * 1e6:7.0f}us")
        print(f"  ratio of medians: {statistics.median(es) / statistics.median(raw):.2f}x   "
              f"(first query of a new plant channel, gains not yet cached: {cold * 1e3:.1f} ms)")

        # whole negotiation: 5 contracts, each Algorithm 1 + C + acceptance
        model = case.plant.sampled(case.ts).incremental()
        runs = []
        for _ in range(5):
            p = ZenohActuatorPort(session, keys, timeout=5)
            t = time.perf_counter()
            negs = []
            for d in case.du_max_list:
                neg = negotiate(p, model, case.y_max, case.u_max, d)
                p.accept(neg.contract)
                negs.append(neg)
            runs.append(time.perf_counter() - t)
        rci = sum(n_.rci.seconds for n_ in negs)
        print(f"\nWhole 5-contract negotiation end to end (median of 5; target <= 0.5 s): "
              f"{statistics.median(runs) * 1e3:.0f} ms, of which building C {rci * 1e3:.0f} ms")

        # control loop latency, measured by the bench
        neg = negs[2]
        p.accept(neg.contract)                 # this contract's session owns the loops below
        mpc = MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon)
        bench = ZenohBench(session, keys, timeout=5)
        bench.bind(p.controller_id, p.session_key)
        lat = []
        for r in range(10):
            target = TargetCalculator(model, mpc.C, case.references)
            loop = ControlLoop(mpc, model, case.reference, target, neg.contract.u_lo, neg.contract.u_hi,
                               case.ts)
            loop_id = f"bench-{r}"
            drive(loop, bench, loop_id, 34)
            rep = bench.report(loop_id)
            lat.append(rep.latency_median)
        bench.close()
        print(f"\nControl loop, state published -> command received, lockstep (10 loops x 34 steps; "
              f"target median <= 1 ms): median {statistics.median(lat) * 1e6:.0f} us "
              f"(includes the MPC solve and both Zenoh hops)")
    finally:
        session.close()
        stop(act)
    return 0


if __name__ == "__main__":
    sys.exit(main())
