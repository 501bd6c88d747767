"""The exact maximal RCI set against its baselines, side by side from one run (issue 7, item 3).

    python benchmarks/bench_rci.py [--repeat 15] [--budget 4] [--quick]

* the vehicle case, per contract (Delta u_max = 0.1 .. 0.5 deg): ``maximal_rci`` against the exact
  method as it was before (``baseline.maximal_rci_old``: a Chebyshev LP and a fresh qhull call per
  new set) and the LP-per-row fixed point (``baseline.maximal_rci_lp``): median wall time, the
  Chebyshev LPs of ours, facets, and whether the sets agree (facets and max_equilibrium to 1e-9);
* the certificate: ours (chunked 1-D max-min; block LP for several inputs) against the old one
  (vertices x rows x rows array; one LP per vertex): time and peak traced allocations, on the
  vehicle's C, a synthetic polytope of about 1,000 facets (the old array is predicted, not built,
  when it would exceed 1 GB) and a two-input set;
* random systems n = n_p + m = 3 .. 8, m = 1 .. 3, stable and unstable plants (n_p outputs
  |y| <= 1, |u| <= 1, |Delta u| <= 0.2, |w_x| <= 0.005): outcome (certified / empty /
  BudgetExceeded / ...), time (and the old method's where ours took < 0.5 s), facets and the
  peak resident memory, each in a forked child process (so qhull's own memory counts too) that is
  killed at 3 x the budget + 2 s, because a single qhull call cannot be interrupted by the
  budget's clock.

* the exact method before and after issue 19, side by side on maglev's contracts and on random
  cascades where the plain Fourier-Motzkin projection explodes (n = n_p + m = 4 .. 6, lifted
  6 .. 7 dimensions), within the budget ``"auto"`` gives it (``--exact-budget``, default 3.2 s =
  40 % of rci_max_seconds = 8 s): "old" is the same code with the new parts switched off
  (``exact.ADJACENCY_ROWS = None``: every Fourier-Motzkin pair; the certificate's LPs all by
  HiGHS; no qhull forecast; iterations under 0.5 s not extrapolated), "new" the pruned
  projection (only facet pairs that meet in a ridge), the DAQP certificate and the qhull and
  iteration forecasts. Both in forked children killed at 3 x budget + 2 s; "same" compares the
  two sets (support functions along both row sets, 1e-9) where both finish.

BLAS is pinned to one thread. Wall-clock times on this machine; nothing here is asserted by the
tests. The whole run takes about two minutes (``--quick``: fewer repeats and systems).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull
from threadpoolctl import threadpool_limits

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests"))   # the tests' random systems

from baseline import certify_rci_old, maximal_rci_lp, maximal_rci_old  # noqa: E402
from helpers import random_cascade, random_cs  # noqa: E402  (tests/helpers.py: the systems of the tests)
from timing import median_time  # noqa: E402

from actuator_node.core.error_sets import error_sets  # noqa: E402
from actuator_node.files import load_actuator  # noqa: E402
from controller_node.core.constraints import build_constraints
from controller_node.core.rci.certificate import certify_rci
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.result import RCIBudget, RCIError
from controller_node.core.sets.polytope import Polytope  # noqa: E402
from controller_node.design.case import load_case  # noqa: E402

#: random systems (n, m, unstable, seed); n = n_p + m
SYSTEMS = [(3, 1, False, 0), (3, 1, True, 0), (3, 2, True, 3), (4, 1, False, 2), (4, 1, True, 1),
           (4, 2, False, 0), (4, 3, True, 0), (5, 1, False, 0), (5, 1, True, 0), (5, 2, False, 1),
           (5, 3, False, 0), (6, 1, False, 0), (6, 2, False, 0), (6, 3, False, 0), (7, 1, False, 0),
           (7, 2, False, 0), (8, 1, False, 0), (8, 2, False, 0)]
QUICK = [(3, 1, False, 0), (3, 1, True, 0), (4, 2, False, 0), (5, 1, False, 0), (6, 2, False, 0),
         (8, 1, False, 0)]


def peak_traced(fn) -> tuple[float, object]:
    """(peak of traced allocations in bytes, fn()); numpy's arrays are traced, qhull's are not."""
    tracemalloc.start()
    try:
        out = fn()
        return float(tracemalloc.get_traced_memory()[1]), out
    finally:
        tracemalloc.stop()


def secs(x: float) -> str:
    return f"{x * 1e3:6.1f}ms" if x < 1.0 else f"{x:7.2f}s"


def mb(x: float) -> str:
    return f"{x / 1e6:8.2f} MB" if x < 1e9 else f"{x / 1e9:8.2f} GB"


# --- the vehicle case ---------------------------------------------------------------------------

def vehicle():
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    act = load_actuator(ROOT / "cases" / "steering_actuator.toml")
    model = case.plant.sampled(case.ts).incremental()
    e_dir = model.equilibrium(case.ref_index, 1.0)
    out = []
    for du in case.du_max_list:
        e = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
        out.append((du, build_constraints(model, case.y_max, -case.u_max, case.u_max, du, e.W_x, e.W_u)))
    return out, e_dir


def bench_vehicle(repeat: int) -> list:
    css, e_dir = vehicle()
    print("Vehicle case: maximal RCI set C per contract (median wall time; target <= 5 ms per contract)")
    print(f"  {'du_max':>8} {'facets':>6} {'ours':>9} {'LPs':>4} {'old exact':>10} {'LP-per-row':>11} "
          f"{'old/ours':>9}  same set")
    sets = []
    for du, cs in css:
        res = maximal_rci(cs, progress=False)
        ours = median_time(lambda: maximal_rci(cs, progress=False), repeat)
        old = median_time(lambda: maximal_rci_old(cs), repeat)
        lp = median_time(lambda: maximal_rci_lp(cs), max(1, repeat // 5))
        A_o, b_o, _ = maximal_rci_old(cs)
        C_o = Polytope(A_o, b_o)
        same = (A_o.shape[0] == res.C.n_rows
                and abs(C_o.max_along(e_dir) - res.C.max_along(e_dir)) <= 1e-9
                and res.C <= Polytope(C_o.A, C_o.b + 1e-9) and C_o <= Polytope(res.C.A, res.C.b + 1e-9))
        print(f"  {np.rad2deg(du[0]):6.2f}deg {res.C.n_rows:6d} {ours * 1e3:7.2f}ms {res.lps:4d} "
              f"{old * 1e3:8.2f}ms {lp * 1e3:9.1f}ms {old / ours:8.1f}x  {'yes' if same else 'NO'}")
        sets.append((cs, res.C))
    return sets


# --- the certificate ----------------------------------------------------------------------------

def old_certificate_bytes(cs, C: Polytope) -> float:
    """Size of the old certificate's (vertices, positive rows, negative rows) float64 array."""
    from controller_node.core.rci.steps import lift

    A_l, _ = lift(cs, C, cs.W_x)
    a = A_l[:, cs.model.n]
    return 8.0 * C.vertices().shape[0] * np.sum(a > 1e-14) * np.sum(a < -1e-14)


def bench_certificate(vehicle_sets) -> None:
    print("\nCertificate (min over vertices of the best robust slack): ours vs old, peak traced allocations")
    print(f"  {'set':<34} {'facets':>6} {'vertices':>8} {'ours':>9} {'peak':>11} {'old':>9} {'peak':>11}  margins")
    cs, C = vehicle_sets[2]
    rows = [("vehicle 0.3 deg", cs, C)]
    # a synthetic polytope with ~1,000 facets in R^4 (a scaled hull of random points on a sphere)
    cs4 = random_cascade(0, 3, 1, False)
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(165, 4))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    hull = ConvexHull(pts * np.array([0.3, 0.3, 0.3, 0.5]))
    big = Polytope.from_halfspaces(hull.equations[:, :-1], -hull.equations[:, -1]).reduce()
    rows.append(("synthetic 4-D polytope", cs4, big))
    cs2 = random_cascade(1, 2, 2, False)
    rows.append(("random n_p = 2, m = 2 (its C)", cs2, maximal_rci(cs2, progress=False).C))
    for label, cs_, C_ in rows:
        t_new = median_time(lambda: certify_rci(cs_, C_), 5)   # timed untraced: tracing slows numpy
        p_new, m_new = peak_traced(lambda: certify_rci(cs_, C_))
        predicted = old_certificate_bytes(cs_, C_) if cs_.model.m == 1 else 0.0
        if predicted > 1e9:
            old = f"{'-':>9} {mb(predicted):>11} (predicted, not run)"
        else:
            t_old = median_time(lambda: certify_rci_old(cs_, C_), 1 if predicted > 1e8 else 3)
            p_old, m_old = peak_traced(lambda: certify_rci_old(cs_, C_))
            old = f"{t_old * 1e3:7.1f}ms {mb(p_old):>11}  {m_new:.3g} / {m_old:.3g}"
        print(f"  {label:<34} {C_.n_rows:6d} {C_.vertices().shape[0]:8d} {t_new * 1e3:7.1f}ms "
              f"{mb(p_new):>11} {old}")


# --- random systems -----------------------------------------------------------------------------

def _run_one(n: int, m: int, unstable: bool, seed: int, budget_s: float, q) -> None:
    """In a forked child: one maximal_rci call; reports outcome, time, facets and peak RSS."""
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cs = random_cascade(seed, n - m, m, unstable)
    t = time.perf_counter()
    try:
        res = maximal_rci(cs, progress=False, budget=RCIBudget(max_seconds=budget_s))
        outcome = "empty" if res.empty else f"certified (margin {res.margin:.1g})"
        facets, its = (0 if res.empty else res.C.n_rows), res.iterations
    except RCIError as exc:
        outcome, facets, its = f"{type(exc).__name__}: {getattr(exc, 'limit', '') or ''}".rstrip(": "), -1, -1
    dt = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    old = np.nan
    if facets > 0 and dt < 0.5:  # the old method has no budget: only where ours was quick
        t = time.perf_counter()
        maximal_rci_old(cs)
        old = time.perf_counter() - t
    q.put((outcome, dt, facets, its, max(0, rss - rss0) * 1024.0, old))


def bench_random(systems, budget_s: float) -> None:
    print(f"\nRandom systems (budget: RCIBudget(max_seconds={budget_s:g}), other limits default; "
          "peak RSS above the parent's)")
    print(f"  {'n':>2} {'m':>2} {'plant':>8} {'time':>8} {'old':>8} {'facets':>6} {'iters':>5} {'peak RSS':>11}  outcome")
    ctx = mp.get_context("fork")
    for n, m, unstable, seed in systems:
        q = ctx.Queue()
        p = ctx.Process(target=_run_one, args=(n, m, unstable, seed, budget_s, q))
        t = time.perf_counter()
        p.start()
        p.join(3 * budget_s + 2.0)
        if p.is_alive():
            p.kill()
            p.join()
            row = ("killed: one qhull call overran the budget", time.perf_counter() - t, -1, -1, np.nan, np.nan)
        else:
            row = q.get() if not q.empty() else (f"child failed (exit {p.exitcode})", time.perf_counter() - t,
                                                 -1, -1, np.nan, np.nan)
        outcome, dt, facets, its, rss, old = row
        f = f"{facets:6d}" if facets >= 0 else f"{'-':>6}"
        i = f"{its:5d}" if its >= 0 else f"{'-':>5}"
        r = mb(rss) if np.isfinite(rss) else f"{'-':>11}"
        o = secs(old) if np.isfinite(old) else f"{'-':>8}"
        print(f"  {n:2d} {m:2d} {'unstable' if unstable else 'stable':>8} {secs(dt)} {o} {f} {i} {r:>11}  {outcome}",
              flush=True)


# --- the exact method before and after issue 19 -----------------------------------------------

#: (label, generator, seed, n_p, m): random cascades of tests/helpers.py, all unstable, on which the
#: plain projection exceeded 200,000 rows or its time (and a few easy ones for the speed)
HARD = [("random_cs", 0, 2, 2), ("random_cs", 1, 2, 2), ("random_cs", 4, 2, 2), ("random_cs", 7, 2, 2),
        ("random_cs", 0, 3, 2), ("random_cs", 2, 3, 2), ("random_cs", 6, 3, 2), ("random_cascade", 1, 2, 2),
        ("random_cascade", 2, 3, 2), ("random_cs", 0, 4, 1), ("random_cs", 2, 4, 1), ("random_cs", 1, 5, 1)]
HARD_QUICK = [HARD[2], HARD[4], HARD[6], HARD[9]]


class _Captured(Exception):
    """Stops a negotiation once its first constraint set is known."""


def case_contracts(case_file: str, actuator_file: str) -> list:
    """(label, constraint set) of round 1 of each contract of a shipped case, as the design API
    builds them (negotiate, step 6), without computing C."""
    from actuator_node.core.port import LocalActuatorPort
    from controller_node.core.negotiation import negotiate
    from controller_node.design.build import model_for

    case = load_case(ROOT / "cases" / case_file)
    port = LocalActuatorPort(load_actuator(ROOT / "cases" / actuator_file))
    decl = port.declare()
    model = model_for(case, decl)
    out = []
    for du in case.du_max_list:
        seen = []

        def grab(cs):
            seen.append(cs)
            raise _Captured

        try:
            negotiate(port, model, du_bar=np.asarray(du, float), limits=case.limits(decl.dc_gain), declaration=decl,
                      rci=grab, max_rounds=1)
        except _Captured:
            pass
        out.append((f"{case.name} du {np.asarray(du).round(4).tolist()}", seen[0]))
    return out


def _old_exact() -> None:
    """Switch this (forked) process to the exact method as it was before issue 19."""
    import controller_node.core.rci.certificate as certificate
    import controller_node.core.rci.exact as exact
    import controller_node.core.sets.hull as hull

    exact.ADJACENCY_ROWS = None
    exact._FORECAST_MIN_S = 0.5
    certificate._max_min_daqp = lambda beta, Gu: np.full(beta.shape[0], -np.inf)
    hull._qhull_clock = lambda *args, **kw: None


def _exact_one(cs, old: bool, budget_s: float, q) -> None:
    if old:
        _old_exact()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    try:
        res = maximal_rci(cs, progress=False, budget=RCIBudget(max_seconds=budget_s))
        out = ("empty", None) if res.empty else (f"certified, {res.iterations} it", (res.C.A, res.C.b))
        facets = 0 if res.empty else res.C.n_rows
    except RCIError as exc:
        lim = getattr(exc, "limit", "") or type(exc).__name__
        out, facets = (f"{lim}" + (" (forecast)" if "forecast" in str(exc) else ""), None), -1
    dt = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    q.put((out[0], dt, facets, max(0, rss - rss0) * 1024.0, out[1]))


def _run_child(cs, old: bool, budget_s: float):
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_exact_one, args=(cs, old, budget_s, q))
    t = time.perf_counter()
    p.start()
    res = None
    deadline = t + 3 * budget_s + 2.0
    while p.is_alive() and time.perf_counter() < deadline:
        try:
            res = q.get(timeout=0.1)   # read before join: a large result would block the child
            break
        except Exception:  # noqa: BLE001 - queue.Empty
            continue
    p.join(max(0.0, deadline - time.perf_counter()))
    if p.is_alive():
        p.kill()
        p.join()
        return ("killed: one call overran", time.perf_counter() - t, -1, np.nan, None)
    if res is None and not q.empty():
        res = q.get()
    return res if res is not None else (f"child failed (exit {p.exitcode})", time.perf_counter() - t, -1, np.nan, None)


def _same(a, b) -> str:
    if a is None or b is None:
        return "-"
    P, Q = Polytope(*a), Polytope(*b)
    D = np.vstack([P.A, Q.A])
    return "yes" if np.max(np.abs(P.support(D) - Q.support(D))) <= 1e-9 else "NO"


def bench_exact(systems, budget_s: float) -> None:
    print(f"\nExact method before / after issue 19 (RCIBudget(max_seconds={budget_s:g}); old: every Fourier-Motzkin "
          "pair, HiGHS certificate; new: ridge pairs only, DAQP certificate, qhull forecast)")
    print(f"  {'system':<34} {'n+m':>3} | {'old':>9} {'facets':>6}  {'outcome':<22}| {'new':>9} {'facets':>6} "
          f"{'RSS':>9}  {'outcome':<22} same")
    rows = [(label, cs) for label, cs in case_contracts("maglev.toml", "maglev_actuator.toml")]
    for gen, seed, n_p, m in systems:
        cs = random_cs(seed, n_p, m, True)[0] if gen == "random_cs" else random_cascade(seed, n_p, m, True)
        rows.append((f"{gen}(seed {seed}, n_p {n_p}, m {m})", cs))
    for label, cs in rows:
        o = _run_child(cs, True, budget_s)
        nw = _run_child(cs, False, budget_s)
        fo = f"{o[2]:6d}" if o[2] >= 0 else f"{'-':>6}"
        fn = f"{nw[2]:6d}" if nw[2] >= 0 else f"{'-':>6}"
        r = mb(nw[3]) if np.isfinite(nw[3]) else f"{'-':>11}"
        print(f"  {label:<34} {cs.model.n + cs.model.m:3d} | {secs(o[1])} {fo}  {o[0][:22]:<22}| {secs(nw[1])} {fn} "
              f"{r:>9}  {nw[0][:22]:<22} {_same(o[4], nw[4])}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=15, help="repetitions per vehicle timing (default 15)")
    ap.add_argument("--budget", type=float, default=4.0, help="max_seconds per random system (default 4)")
    ap.add_argument("--quick", action="store_true", help="5 repetitions and 6 random systems")
    ap.add_argument("--exact-budget", type=float, default=3.2,
                    help="max_seconds of the exact method's before/after comparison (default 3.2)")
    ap.add_argument("--only-exact", action="store_true", help="only the before/after comparison of the exact method")
    args = ap.parse_args(argv)
    repeat = 5 if args.quick else args.repeat
    t0 = time.perf_counter()
    with threadpool_limits(1):
        if not args.only_exact:
            sets = bench_vehicle(repeat)
            bench_certificate(sets)
            bench_random(QUICK if args.quick else SYSTEMS, args.budget)
        bench_exact(HARD_QUICK if args.quick else HARD, args.exact_budget)
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
