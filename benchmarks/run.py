"""`make bench`: speed figures, each printed beside the baseline it is measured against, in one run.

    python benchmarks/run.py [--quick] [--only SECTION ...] [--skip-zenoh] [--skip-load]

Sections (each is also a script of its own in benchmarks/):

* ``error_sets``  error-set gains, blocked sums vs the old per-step loop; refusal of a too-slow actuator
* ``rci``         the exact maximal C (vehicle case per contract; target <= 5 ms) vs the landed algorithm
                  and the LP-per-row fixed point; random systems n = 3..8 within the budget
* ``implicit``    the implicit inner approximation vs the exact C: conservatism (reachable setpoints,
                  volume ratio) and time on every case where both run
* ``mpc``         one MPC step (target <= 15 us median), DAQP vs PIQP, pruned vs unpruned; pruning budget
* ``pipeline``    negotiation + C + MPC setup per contract, every shipped case and random cascades
                  (target <= 10 s and 2 GB each)
* ``witness``     random cascades n_p = 3..20, m = 1..3, stable and unstable: the negotiation's outcome
                  beside an independent existence check (a disturbance-feedback tube LP,
                  benchmarks/witness.py): certified, proven empty, and "no contract although the
                  witness shows one" (target 0), with times and memory
* ``zenoh``, ``load``  round trips over Zenoh vs a raw get(), concurrent sessions
* ``latency``     the lockstep loop's state-to-command latency beside a raw pub/sub ping-pong between
                  two processes (the floor, same run; target median <= 2x), and a short real-time
                  loop's deadline misses
* ``sessions``    another client's error-set p99 while a third peer floods (target <= 50 ms), RSS growth
* ``disclosure``  how precisely omega_n and zeta of the vehicle's actuator can be fitted from its replies
                  (exact, rounded to 4..1 digits, with a menu), and what each setting costs in
                  reachable setpoints

Timings are wall-clock medians on this machine with BLAS pinned to one thread (as in the nodes);
nothing here is asserted in the tests.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

SECTIONS = ("error_sets", "rci", "implicit", "mpc", "pipeline", "witness", "zenoh", "latency", "load", "sessions",
            "disclosure")


def _run(module: str, argv: list[str]) -> None:
    import logging

    # each section prints its own table; the nodes' progress lines would only interleave with it
    logging.getLogger().setLevel(logging.WARNING)
    logging.getLogger("controller_node").setLevel(logging.WARNING)
    mod = importlib.import_module(module)
    t0 = time.perf_counter()
    mod.main(argv) if argv is not None else mod.main()
    print(f"[{module}: {time.perf_counter() - t0:.1f} s]", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller sample counts everywhere")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    ap.add_argument("--skip-zenoh", action="store_true", help="only the in-process figures")
    ap.add_argument("--skip-load", action="store_true", help="no load figures (20 concurrent sessions)")
    args = ap.parse_args(argv)
    from protocol.cli import pin_blas_threads

    pin_blas_threads()
    print("make bench: BLAS pinned to one thread (threadpoolctl), as in both nodes\n", flush=True)
    want = set(args.only or SECTIONS)
    if args.skip_zenoh:
        want -= {"zenoh", "latency", "load", "sessions"}
    if args.skip_load:
        want.discard("load")
    q = args.quick
    plan = [
        ("error_sets", "bench_error_sets", ["--repeat", "7"] if q else []),
        ("rci", "bench_rci", ["--quick"] if q else []),
        ("implicit", "bench_implicit", ["--samples", "150", "--skip-large"] if q else []),
        ("mpc", "bench_mpc", ["--steps", "500", "--skip-large"] if q else []),
        ("pipeline", "bench_pipeline", ["--quick"] if q else []),
        ("witness", "bench_witness", ["--quick"] if q else []),
        ("zenoh", "bench_zenoh", None),
        ("latency", "bench_latency", ["--rounds", "5"] if q else []),
        ("load", "bench_load", []),
        ("sessions", "bench_sessions", ["--quick"] if q else []),
        ("disclosure", "bench_disclosure", ["--quick"] if q else []),
    ]
    for name, module, margv in plan:
        if name not in want:
            continue
        print(f"=== {name} " + "=" * (90 - len(name)), flush=True)
        try:
            _run(module, margv)
        except ImportError as exc:
            print(f"(section {name} skipped: {exc})")
        print(flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
