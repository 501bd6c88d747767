"""Paired loop-latency comparison of this tree with an earlier revision, on the same machine.

    python benchmarks/loop_ab.py --base REV [--rounds 5] [--loops 30]

Checks REV out into a temporary git worktree, then alternates: this tree, REV, this tree, ...
(`--rounds` times each). Each run starts that tree's own `actuator-node serve` (lockstep, vehicle
case), negotiates the 0.3 degree contract with that tree's controller code, runs `--loops` closed
loops of 34 steps and takes the median of the bench's per-loop median latency (state published ->
command received), and of the per-loop p99. Prints every run and the median of each side. This machine's run-to-run spread
is several percent, hence the pairing and the rounds. Not part of `make bench` (it needs git).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

RUN = r'''
import sys, statistics
ROOT = sys.argv[1]; sys.path.insert(0, ROOT)
from pathlib import Path
from protocol.cli import pin_blas_threads; pin_blas_threads()
from casestudy.demo import free_port, start_actuator, stop
from controller_node.plant import load_case
from controller_node.remote import ZenohActuatorPort, ZenohBench
from controller_node.negotiation import negotiate
from controller_node.mpc import MPC
from controller_node.loop import ControlLoop, drive
from protocol import Keys
from protocol.session import make_config, open_session, wait_for_liveliness
cases = Path(ROOT) / "cases"
case = load_case(cases / "vehicle_steering.toml")
port = free_port()
act = start_actuator(port, cases / "steering_actuator.toml", cases / "vehicle_steering.toml")
s = open_session(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
keys = Keys()
try:
    assert wait_for_liveliness(s, keys.liveliness, 10)
    model = case.plant.sampled(case.ts).incremental()
    p = ZenohActuatorPort(s, keys, timeout=5)
    neg = negotiate(p, model, case.y_max, case.u_max, case.du_max_list[2])
    p.accept(neg.contract)
    mpc = MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon)
    bench = ZenohBench(s, keys, timeout=5)
    if hasattr(bench, "bind"):
        bench.bind(p.controller_id, p.session_key)
    lat, p99 = [], []
    for r in range(int(sys.argv[2])):
        loop = ControlLoop(mpc, model, case.reference, case.ref_index, neg.contract.u_lo, neg.contract.u_hi, case.ts)
        drive(loop, bench, f"ab-{r}", 34)
        rep = bench.report(f"ab-{r}")
        lat.append(rep.latency_median)
        p99.append(rep.latency_p99)
    bench.close()
    print(statistics.median(lat), statistics.median(p99))
finally:
    s.close()
    stop(act)
'''


def _one(tree: Path, loops: int) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", RUN, str(tree), str(loops)], cwd=str(tree), capture_output=True,
                         text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {out.stderr.strip()[-500:]}")
    med, p99 = out.stdout.strip().splitlines()[-1].split()
    return float(med), float(p99)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the earlier revision (any git rev)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--loops", type=int, default=30)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-f", "--detach", str(base), args.base],
                       check=True, capture_output=True)
        try:
            ours, theirs = [], []
            for i in range(args.rounds):
                ours.append(_one(ROOT, args.loops))
                theirs.append(_one(base, args.loops))
                print(f"round {i + 1}: this tree {ours[-1][0] * 1e6:.0f} us (p99 {ours[-1][1] * 1e6:.0f} us), "
                      f"{args.base} {theirs[-1][0] * 1e6:.0f} us (p99 {theirs[-1][1] * 1e6:.0f} us)", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)
    a, b = statistics.median(m for m, _ in ours), statistics.median(m for m, _ in theirs)
    pa, pb = statistics.median(p for _, p in ours), statistics.median(p for _, p in theirs)
    print(f"loop latency, median of {args.rounds} runs x {args.loops} loops: this tree {a * 1e6:.0f} us, "
          f"{args.base} {b * 1e6:.0f} us, ratio {a / b:.3f}; per-loop p99 (median): {pa * 1e6:.0f} us vs "
          f"{pb * 1e6:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
