"""MPC step time per QP back end, and offline row pruning time (issue 7), from one run.

    python benchmarks/bench_mpc.py [--steps 2000] [--skip-large] [--large-seed 9 --large-ts 0.3] [--lp-per-row]

* one MPC step of the vehicle case (Delta u_max = 0.3 deg, N from the case): vector update, QP
  solve, reading Delta u_0, i.e. one ``MPC.solve`` call, timed over ``--steps`` states in C; median
  and p99 for DAQP (the default) and PIQP, pruned and unpruned, against the 15 us target, and
  how far the two solvers' Delta u_0 are apart;
* offline row pruning (``prune="auto"``, i.e. with the LP budget, and ``prune=True``, without
  it) on the vehicle case and on a random 2-input system whose C has a few hundred facets;
  ``--lp-per-row`` adds the landed method before issue 7 (one fresh ``linprog`` per row against
  all other rows; about 50 s on the large case).

BLAS is pinned to one thread (threadpoolctl) for everything here: the matrices are small and a
second BLAS thread only adds scheduling noise. Timings are wall-clock on this machine, each step
configuration over the same states, one after the other (as benchmarks/run.py does). A p99 near
4 ms is a preemption by another process (one scheduler tick), not the solver: it shows up on a
loaded machine, more often for the longer PIQP solves. Nothing here is asserted in the tests.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linprog
from threadpoolctl import threadpool_info, threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from actuator_node.core.error_sets import error_sets  # noqa: E402
from actuator_node.files import load_actuator  # noqa: E402
from controller_node.core.constraints import Limits, build_constraints, constraint_set  # noqa: E402
from controller_node.core.model import Plant
from controller_node.core.mpc.mpc import MPC
from controller_node.core.mpc.prune import DEFAULT_PRUNE_BUDGET_S
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.result import RCIBudget  # noqa: E402
from controller_node.core.solvers import QPSolver  # noqa: E402
from controller_node.design.case import load_case  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TARGET_US = 15.0


def vehicle():
    """(cs, C, Q, R, N, model, x_e) of the case study at Delta u_max = 0.3 deg, as benchmarks/run.py."""
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    act = load_actuator(ROOT / "cases" / "steering_actuator.toml")
    model = case.plant.sampled(case.ts).incremental()
    du = np.array([np.deg2rad(0.3)])
    e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
    cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du, e.W_x, e.W_u)
    C = maximal_rci(cs, progress=False).C
    return cs, C, case.Q, case.R, case.horizon, model, model.equilibrium(case.ref_index, 0.1)


def random_two_input(seed: int = 9, ts: float = 0.3):
    """A random stable plant with 3 states, 2 inputs, 3 outputs (n = 5), boxes |y| <= 1, |u| <= 1,
    |Delta u| <= 0.1. Seed 9 at T_s = 0.3 s gives a C with 330 facets (about 5 s to compute);
    seed 6 at T_s = 0.2 s one with 663 facets (about 20 s)."""
    rng = np.random.default_rng(seed)
    n_p, m, p = 3, 2, 3
    Qm, _ = np.linalg.qr(rng.normal(size=(n_p, n_p)))
    T = np.triu(rng.normal(size=(n_p, n_p)) * 0.5, 1)
    np.fill_diagonal(T, -rng.uniform(0.5, 3.0, size=n_p))
    A = Qm @ T @ Qm.T
    B = rng.normal(size=(n_p, m))
    Cp = rng.normal(size=(p, n_p))
    model = Plant.from_matrices(A, B, Cp, np.zeros((p, m))).sampled(ts).incremental()
    lim = Limits.from_bounds(p, n_p, m, y_min=-np.ones(p), y_max=np.ones(p), u_min=-np.ones(m), u_max=np.ones(m))
    cs = constraint_set(model, lim, np.full(m, 0.1))
    C = maximal_rci(cs, progress=False, budget=RCIBudget(max_seconds=600.0)).C
    return cs, C, np.ones(model.n), np.ones(m), 10


def lp_per_row(M, S, g, C, z_lo, z_hi) -> tuple[int, float]:
    """The pruning landed before issue 7: one fresh linprog per row against all rows still kept."""
    t0 = time.perf_counter()
    nz, n = M.shape[1], S.shape[1]
    keep = np.ones(M.shape[0], bool)
    AA = np.hstack([M, S])
    nr = np.linalg.norm(AA, axis=1)
    nr[nr == 0] = 1.0
    bounds = [(lo, hi) for lo, hi in zip(z_lo, z_hi)] + [(None, None)] * n
    CA = np.hstack([np.zeros((C.n_rows, nz)), C.A])
    for i in range(M.shape[0]):
        keep[i] = False
        idx = np.flatnonzero(keep)
        res = linprog(-AA[i], A_ub=np.vstack([AA[idx], CA, AA[i : i + 1]]),
                      b_ub=np.concatenate([g[idx], C.b, [g[i] + 1.0]]), bounds=bounds, method="highs")
        if res.status != 0 or -res.fun > g[i] + 1e-9 * nr[i]:
            keep[i] = True
    return int(keep.sum()), time.perf_counter() - t0


def bench_steps(steps: int) -> None:
    cs, C, Q, R, N, model, xe = vehicle()
    rng = np.random.default_rng(0)
    V = C.vertices()
    X = [rng.dirichlet(np.ones(len(V)) * 0.5) @ V for _ in range(steps)]
    configs = [(s, p) for s in QPSolver for p in (True, False)]
    mpcs = {k: MPC(cs, C, Q, R, N, prune=k[1], solver=k[0]) for k in configs}
    ts = {k: [] for k in configs}
    du0 = {k: np.empty((steps, model.m)) for k in configs}
    for k, mpc in mpcs.items():          # one configuration after the other, as make bench does
        for x in X[:20]:
            mpc.solve(x, xe)             # warm caches
        for j, x in enumerate(X):
            t = time.perf_counter()
            r = mpc.solve(x, xe)
            ts[k].append(time.perf_counter() - t)
            if not r.solved:
                raise RuntimeError(f"{k}: solve failed at state {j} ({r.status})")
            du0[k][j] = r.du
    print(f"One MPC step, vehicle case at Delta u_max = 0.3 deg, N = {N}: vector update + QP solve + "
          f"reading Delta u_0 (one MPC.solve call), {steps} states in C; target <= {TARGET_US:.0f} us median")
    print(f"  {'solver':<15} {'rows':>5} {'median':>9} {'p99':>9} {'median/target':>14}")
    for (s, p) in configs:
        med, p99 = statistics.median(ts[s, p]) * 1e6, float(np.percentile(ts[s, p], 99)) * 1e6
        label = f"{s}{' (default)' if s is QPSolver.DAQP else ''}"
        print(f"  {label:<15} {mpcs[s, p].rows:5d} {med:7.1f}us {p99:7.1f}us {med / TARGET_US:13.2f}x"
              f"   {'pruned' if p else 'unpruned'}")
    for p in (True, False):
        d = np.max(np.abs(du0["daqp", p] - du0["piqp", p]))
        print(f"  max |Delta u_0 daqp - piqp| over the {steps} states ({'pruned' if p else 'unpruned'}): {d:.1e}")
    d = max(np.max(np.abs(du0[s, True] - du0[s, False])) for s in QPSolver)
    print(f"  max |Delta u_0 pruned - unpruned| (same solver): {d:.1e}")


def bench_pruning(skip_large: bool, with_lp_per_row: bool, seed: int, ts: float) -> None:
    cases = [("vehicle, 0.3 deg, N = 10", vehicle()[:5])]
    print(f"\nOffline row pruning: prune='auto' (budget {DEFAULT_PRUNE_BUDGET_S:g} s; rows not examined "
          "in time are kept) and prune=True (no budget)")
    if not skip_large:
        t = time.perf_counter()
        big = random_two_input(seed, ts)
        cases.append(("random 2-input n=5, N = 10", big))
        print(f"  (C of the random 2-input system, seed {seed}, T_s = {ts:g} s: {big[1].n_rows} facets, "
              f"computed in {time.perf_counter() - t:.1f} s)")
    print(f"  {'case':<28} {'facets':>6} {'rows':>5}   {'auto: kept/examined':>19} {'s':>7}   "
          f"{'True: kept':>10} {'s':>7}" + (f"   {'LP-per-row: kept':>16} {'s':>7}" if with_lp_per_row else ""))
    for name, (cs, C, Q, R, N) in cases:
        a = MPC(cs, C, Q, R, N, prune="auto")
        b = MPC(cs, C, Q, R, N, prune=True)
        line = (f"  {name:<28} {C.n_rows:6d} {a.rows_full:5d}   {a.rows:>8d}/{a.rows_examined:<5d}"
                f"{'' if a.prune_complete else '*':>5} {a.prune_seconds:6.2f}s   {b.rows:10d} {b.prune_seconds:6.2f}s")
        if with_lp_per_row:
            kept, sec = lp_per_row(b._Mf, b._Sf, b._gf, C, b.z_lo, b.z_hi)
            line += f"   {kept:16d} {sec:6.1f}s"
        print(line)
    print("  (* the budget ran out before every row was examined)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000, help="MPC solves to time per configuration (default 2000)")
    ap.add_argument("--skip-large", action="store_true", help="no pruning figures on the random 2-input system")
    ap.add_argument("--large-seed", type=int, default=9, help="seed of the random 2-input system (default 9)")
    ap.add_argument("--large-ts", type=float, default=0.3,
                    help="its sampling period in s (default 0.3; --large-seed 6 --large-ts 0.2: 663 facets)")
    ap.add_argument("--lp-per-row", action="store_true",
                    help="also time the pruning landed before issue 7 (slow: ~50 s on the large case)")
    args = ap.parse_args(argv)
    with threadpool_limits(limits=1):
        libs = ", ".join(sorted({f"{i['internal_api']} ({i['num_threads']} thread)" for i in threadpool_info()})) or "none found"
        print(f"BLAS pinned to 1 thread with threadpoolctl.threadpool_limits(1): {libs}\n")
        bench_steps(args.steps)
        bench_pruning(args.skip_large, args.lp_per_row, args.large_seed, args.large_ts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
