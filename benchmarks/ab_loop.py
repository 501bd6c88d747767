"""Paired A/B of the lockstep loop's latency: two trees (or one tree under two environments).

    python benchmarks/ab_loop.py TREE_A TREE_B [--rounds 16] [--env-a "K=V;K2=V2"] [--env-b ...]
    python benchmarks/ab_loop.py --base REV [--rounds 16]      # this tree (A) against git revision REV (B)

Each side is a worker process that imports the nodes from its tree (``PYTHONPATH``, working
folder) and keeps an actuator node and the vehicle case's 0.3 degree contract up, as
``make bench``'s latency section does (bench_latency.Loops). Each round runs two loops of 34
steps on each side, the sides alternating which goes first, and prints the median of B/A over
the rounds: a change is measured against its own baseline on the same machine state, which moves
more between runs than most changes do (docs/latency.md). ``--env-a``/``--env-b`` set variables
for one side (e.g. ``ZENOH_RUNTIME``, ``BP=0`` for both nodes' ``--busy-poll-ms 0``, or ``LOOP_CPU=0``
for the controller's ``--loop-cpu 0``, the actuator node then on the other CPUs).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def worker(tree: str) -> int:
    """One side: loops on request (a line with a count on stdin -> the median latency on stdout)."""
    sys.path.insert(0, str(Path(tree) / "benchmarks"))
    sys.path.insert(0, tree)
    os.chdir(tree)
    from protocol.cli import pin_blas_threads

    pin_blas_threads()
    import bench_latency as bl

    cpu = os.environ.get("LOOP_CPU", "")
    loops = bl.Loops(False, float(os.environ.get("BP", "5")), **({"loop_cpu": int(cpu)} if cpu else {}))
    try:
        loops.run(1, 34)
        print("ready", flush=True)
        for line in sys.stdin:
            reports = loops.run(int(line), 34)
            print(statistics.median(r.latency_median for r in reports), flush=True)
    finally:
        loops.close()
    return 0


def _env(spec: str) -> dict:
    extra = dict(kv.split("=", 1) for kv in spec.split(";") if kv)
    return {k: v for k, v in {**os.environ, **extra}.items() if v != ""}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tree_a", type=Path, nargs="?")
    ap.add_argument("tree_b", type=Path, nargs="?")
    ap.add_argument("--base", metavar="REV", help="B: git revision REV of this repository (a temporary worktree), "
                    "A: this tree")
    ap.add_argument("--rounds", type=int, default=16)
    ap.add_argument("--env-a", default="", help='variables for side A, "K=V;K2=V2" (an empty value unsets)')
    ap.add_argument("--env-b", default="")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(str(args.tree_a))
    if args.base is not None:
        if args.tree_a is not None:
            ap.error("--base REV compares this tree with REV: give no trees with it")
        with tempfile.TemporaryDirectory() as tmp:
            base = Path(tmp) / "base"
            out = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-f", "--detach", str(base), args.base],
                                 capture_output=True, text=True)
            if out.returncode != 0:
                ap.error(f"--base {args.base}: {out.stderr.strip()}")
            try:
                if not (base / "benchmarks" / "bench_latency.py").read_text().count("class Loops"):
                    ap.error(f"--base {args.base}: that revision has no benchmarks/bench_latency.Loops to run")
                args.tree_a, args.tree_b = ROOT, base
                return _compare(ap, args)
            finally:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)
    if args.tree_a is None or args.tree_b is None:
        ap.error("give two trees, or --base REV")
    return _compare(ap, args)


def _compare(ap, args) -> int:
    for tree in (args.tree_a, args.tree_b):
        if not (tree / "controller_node").is_dir():
            ap.error(f"{tree}: not a tree of this project (no controller_node/)")
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    procs = []
    for tree, spec in ((args.tree_a, args.env_a), (args.tree_b, args.env_b)):
        env = dict(_env(spec), PYTHONPATH=str(tree.resolve()))
        procs.append(subprocess.Popen([sys.executable, __file__, str(tree.resolve()), str(tree.resolve()), "--worker"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                                      cwd=str(tree)))
    try:
        for p in procs:
            if p.stdout.readline().strip() != "ready":
                raise SystemExit("ab_loop: a worker did not start")
        res: list[list[float]] = [[], []]
        for i in range(args.rounds):
            for j in ((0, 1) if i % 2 == 0 else (1, 0)):
                procs[j].stdin.write("2\n")
                procs[j].stdin.flush()
                res[j].append(float(procs[j].stdout.readline()) * 1e6)
    finally:
        for p in procs:
            if p.stdin:
                p.stdin.close()
            p.wait(30)
    ratios = [b / a for a, b in zip(*res)]
    print(f"A {statistics.median(res[0]):.1f} us  B {statistics.median(res[1]):.1f} us  B/A median "
          f"{statistics.median(ratios):.3f} (min {min(ratios):.3f}, max {max(ratios):.3f}; {args.rounds} rounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
