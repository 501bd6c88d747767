"""The implicit (tube) RCI set against the exact maximal C: conservatism, time, memory (issue 7).

    python benchmarks/bench_implicit.py [--samples 400] [--exact-seconds 3] [--skip-large]

* every case where both run: the vehicle contracts (Delta u_max = 0.1..0.5 deg, and the nominal
  design without error sets) and random systems with n = n_p + m = 3..6 (C_p = I, |y| <= 1,
  |u| <= 1, |Delta u| <= 0.3, W_x 5 % of one step's effect; stable and unstable plants), plus
  unstable ones with W_x at 50 % and 100 % of a step's effect (where the loss shows): the
  reachable equilibrium range along ``model.equilibrium(index, 1.0)`` (both signs; the ratio
  implicit / exact, the worse sign), the volume ratio vol(implicit) / vol(exact) by hit-and-run
  in the exact C (the implicit set is inside it, so the ratio is the fraction of uniform samples
  of the exact C that the implicit set contains; +- its binomial standard error), the time of
  each method, N_t, lifted rows, the certificate's time and LPs, and the peak of traced
  allocations (tracemalloc) of the implicit construction;
* the largest contract each method accepts (non-empty set), by bisection: Delta u_max for the
  vehicle, the W_x scale for three random systems;
* larger random systems, n = 7..8, m = 1..3 (n = 6 is in the first table), where the exact set
  is tried under a short budget only: time, N_t, rows, certificate time, peak allocations;
* the random cascades of benchmarks/bench_pipeline.py (n = n_p + m = 3..8, m = 1..3, stable and
  unstable, Delta u_max = 0.05 per input, seed 100 n + 10 m; W_x from the actuator's error sets):
  per system the outcome, time, N_t, lifted rows kept / before pruning, z, certificate time and
  LPs, peak traced allocations, beside the numbers of the previous construction (a growth test
  with 4n LPs at every N = 1, 2, 3, .. and one LP per lifted row for the pruning, measured once
  on this machine before the change and kept here as text: BEFORE);
* one MPC step: TubeMPC on DAQP and on PIQP (and their largest Delta u_0 difference), beside the
  MPC over the exact C, on the vehicle 0.3 deg contract, a 2-input random system and the 4+2
  cascade of issue 7.

BLAS is pinned to one thread. Timings are wall-clock, one run each, on this machine; nothing here
is asserted in the tests. Output through ``logging`` (stdout, message only).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))   # the tests' random systems

from helpers import random_cs  # noqa: E402  (tests/helpers.py: the same systems as tests/test_implicit.py)

from actuator_node.core.error_sets import error_sets  # noqa: E402
from actuator_node.files import load_actuator  # noqa: E402
from controller_node.core.constraints import Limits, build_constraints, constraint_set  # noqa: E402
from controller_node.core.model import Plant
from controller_node.core.mpc.mpc import MPC  # noqa: E402
from controller_node.core.mpc.tube_mpc import TubeMPC
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.result import RCIBudget, RCIError  # noqa: E402
from controller_node.core.rci.tube import implicit_rci
from controller_node.core.rci.tube_certificate import certify_implicit
from controller_node.core.sets.base import PolytopeError  # noqa: E402
from controller_node.design.case import load_case  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
log = logging.getLogger("bench_implicit")

#: the previous construction on the cascades of bench_cascades (growth test with 4n LPs at every
#: N = 1, 2, 3, .., LP-per-row pruning), measured once on this machine with a 120 s budget:
#: (n_p, m, unstable) -> (seconds, N_t, rows kept, rows before pruning), or (outcome, seconds).
#: The 4+2 stable one is the system of issue 7 (19.8 s there: 5,972 LPs, 14.0 s of them pruning).
BEFORE = {
    (2, 1, False): (0.16, 31, 104, 328), (2, 1, True): (0.18, 31, 96, 330),
    (1, 2, False): (0.41, 26, 136, 382), (1, 2, True): (2.28, 48, 370, 694),
    (3, 1, False): (0.32, 35, 124, 438), (3, 1, True): (2.83, 60, 300, 756),
    (2, 2, False): (0.67, 27, 154, 460), (2, 2, True): (1.31, 32, 218, 542),
    (1, 3, False): (2.31, 30, 276, 626), (1, 3, True): (2.89, 35, 316, 732),
    (4, 1, False): (0.35, 33, 142, 486), (4, 1, True): (1.98, 55, 298, 796),
    (3, 2, False): (1.26, 29, 212, 558), (3, 2, True): ("empty", 0.05),
    (2, 3, False): (5.37, 33, 328, 760), (2, 3, True): (5.57, 33, 302, 762),
    (5, 1, False): (0.77, 37, 208, 632), (5, 1, True): (1.34, 44, 194, 746),
    (4, 2, False): (18.62, 58, 474, 1202), (4, 2, True): ("empty", 0.0),
    (3, 3, False): (34.27, 49, 556, 1236), (3, 3, True): (89.53, 60, 718, 1492),
    (6, 1, False): (1.27, 37, 232, 734), (6, 1, True): ("empty", 0.02),
    (5, 2, False): (7.06, 43, 386, 988), (5, 2, True): (14.91, 48, 466, 1120),
    (4, 3, False): (11.33, 36, 408, 990), (4, 3, True): ("budget exceeded (120 s)", 122.8),
    (7, 1, False): (0.96, 35, 228, 766), (7, 1, True): (2.29, 42, 264, 916),
    (6, 2, False): (4.83, 35, 370, 910), (6, 2, True): ("empty", 0.04),
    (5, 3, False): (103.28, 55, 736, 1616), (5, 3, True): ("empty", 0.01),
}


# --- cases --------------------------------------------------------------------------------------

def vehicle_cases():
    """(label, cs, Q, R, equilibrium direction) per contract, and the nominal design."""
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    act = load_actuator(ROOT / "cases" / "steering_actuator.toml")
    model = case.plant.sampled(case.ts).incremental()
    e = model.equilibrium(case.ref_index, 1.0)
    out = []
    for du in case.du_max_list:
        es = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
        cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du, es.W_x, es.W_u)
        out.append((f"vehicle {np.rad2deg(du[0]):.1f} deg", cs, case.Q, case.R, e))
    du = case.nominal_du_max
    cs = build_constraints(model, case.y_max, -case.u_max, case.u_max, du)
    out.append((f"vehicle nominal {np.rad2deg(du[0]):.1f} deg", cs, case.Q, case.R, e))
    return out


# --- measurements ---------------------------------------------------------------------------------

def hit_and_run(A: np.ndarray, b: np.ndarray, x0: np.ndarray, k: int, rng, thin: int = 5,
                burn: int = 200) -> np.ndarray:
    """k approximately uniform points of {A x <= b} (bounded) from the interior point x0."""
    x = x0.copy()
    out = []
    for it in range(burn + k * thin):
        d = rng.normal(size=x.size)
        d /= np.linalg.norm(d)
        ad, r = A @ d, b - A @ x
        with np.errstate(divide="ignore"):
            t = r / ad
        hi = np.min(t[ad > 1e-15]) if np.any(ad > 1e-15) else np.inf
        lo = np.max(t[ad < -1e-15]) if np.any(ad < -1e-15) else -np.inf
        x = x + rng.uniform(lo, hi) * d
        if it >= burn and (it - burn) % thin == 0:
            out.append(x.copy())
    return np.array(out)


def _peak_mb(fn) -> float:
    """Peak of traced allocations of fn() in MB (a second run: tracing slows the timed one)."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def compare(label, cs, Q, R, e, samples: int, exact_seconds: float, rng) -> dict:
    row = {"case": label, "n": cs.model.n, "m": cs.model.m}
    t = time.perf_counter()
    try:
        ex = maximal_rci(cs, progress=False, budget=RCIBudget(max_seconds=exact_seconds))
        row["exact_s"] = time.perf_counter() - t
        row["facets"] = ex.C.n_rows if not ex.empty else 0
        row["exact_empty"] = ex.empty
        C_ex = ex.C
    except (RCIError, PolytopeError) as exc:
        row["exact_s"] = time.perf_counter() - t
        row["exact_error"] = type(exc).__name__
        C_ex = None
    t = time.perf_counter()
    try:
        im = implicit_rci(cs, Q, R, progress=False)
    except (RCIError, PolytopeError) as exc:
        row["implicit_error"] = type(exc).__name__
        return row
    row["implicit_s"] = time.perf_counter() - t
    row["peak_mb"] = _peak_mb(lambda: implicit_rci(cs, Q, R, progress=False))
    row["implicit_empty"] = im.empty
    if im.empty:
        return row
    t = time.perf_counter()
    cert = certify_implicit(cs, im.C)
    row["cert_s"] = time.perf_counter() - t
    row["cert_lps"] = cert.lps
    row["margin"] = cert.margin
    row["N_t"] = im.iterations
    row["rows"] = im.C.n_rows
    row["z"] = im.C.n_lifted
    if C_ex is None or row.get("exact_empty"):
        return row
    eq = []
    for s in (1.0, -1.0):
        a, b_ = im.C.max_along(s * e), C_ex.max_along(s * e)
        eq.append(a / b_ if b_ > 0 else np.nan)
    row["eq_ratio"] = min(eq)
    x0, _ = C_ex.chebyshev()
    X = hit_and_run(C_ex.A, C_ex.b, x0, samples, rng)
    inside = np.array([im.C.contains(x, tol=1e-9) for x in X])
    p = float(inside.mean())
    row["vol_ratio"], row["vol_se"] = p, float(np.sqrt(max(p * (1 - p), 1e-12) / len(X)))
    return row


def _fmt(row: dict) -> str:
    def g(key, f="{:.3f}", missing="-"):
        v = row.get(key)
        return missing if v is None else f.format(v)

    exact = (f"{row['exact_error']:>13}" if "exact_error" in row
             else f"{g('exact_s'):>7} s {g('facets', '{:d}'):>4}")
    if "implicit_error" in row:
        impl = f"{row['implicit_error']:>42}"
    elif row.get("implicit_empty"):
        impl = f"{g('implicit_s'):>7} s {'(inner approx. empty)':>33}"
    else:
        impl = (f"{g('implicit_s'):>7} s {g('N_t', '{:d}'):>3} {g('rows', '{:d}'):>5} {g('z', '{:d}'):>4} "
                f"{g('cert_s'):>7} s {g('cert_lps', '{:d}'):>5} {g('peak_mb', '{:.1f}'):>5}")
    cons = ""
    if "vol_ratio" in row:
        cons = f"{row['eq_ratio']:7.3f} {row['vol_ratio']:7.3f} +- {row['vol_se']:.3f}"
    return f"  {row['case']:<28} {row['n']:>2} {row['m']:>2}  {exact}  {impl}  {cons}"


HEADER = (f"  {'case':<28} {'n':>2} {'m':>2}  {'exact':>7}   {'facets':>4}  {'implicit':>7}   {'N_t':>3} "
          f"{'rows':>5} {'z':>4} {'cert':>7}   {'LPs':>5} {'MB':>5}  {'eq':>7} {'volume':>7}")


def bench_conservatism(samples: int, exact_seconds: float) -> list[dict]:
    rng = np.random.default_rng(0)
    log.info("Both methods (exact budget %g s): time, exact facets; implicit N_t, lifted rows, z "
             "variables, certificate time and LPs;\nconservatism: equilibrium range ratio (worse "
             "sign) and volume ratio implicit/exact (%d hit-and-run samples)", exact_seconds, samples)
    log.info(HEADER)
    rows = []
    for label, cs, Q, R, e in vehicle_cases():
        rows.append(compare(label, cs, Q, R, e, samples, exact_seconds, rng))
        log.info(_fmt(rows[-1]))
    for n_p, m in ((2, 1), (3, 1), (4, 1), (5, 1), (2, 2), (3, 2), (4, 2), (2, 3), (3, 3)):
        for unstable in (False, True):
            cs, Q, R, e = random_cs(0, n_p, m, unstable)
            label = f"random {n_p}+{m} {'unstable' if unstable else 'stable'}"
            rows.append(compare(label, cs, Q, R, e, samples, exact_seconds, rng))
            log.info(_fmt(rows[-1]))
    for w in (0.5, 1.0):
        for seed, n_p, m in ((0, 2, 1), (1, 2, 1), (2, 2, 1), (0, 1, 2)):
            cs, Q, R, e = random_cs(seed, n_p, m, True, w_frac=w)
            label = f"random {n_p}+{m} unst. s{seed} W x{w / 0.05:.0f}"
            rows.append(compare(label, cs, Q, R, e, samples, exact_seconds, rng))
            log.info(_fmt(rows[-1]))
    both = [r for r in rows if "vol_ratio" in r]
    if both:
        log.info("  over the %d cases where both ran: volume ratio median %.3f (min %.3f), equilibrium "
                 "ratio median %.3f (min %.3f); time implicit/exact median %.2f",
                 len(both), statistics.median(r["vol_ratio"] for r in both), min(r["vol_ratio"] for r in both),
                 statistics.median(r["eq_ratio"] for r in both), min(r["eq_ratio"] for r in both),
                 statistics.median(r["implicit_s"] / r["exact_s"] for r in both))
    return rows


def _accepts_exact(cs, seconds: float) -> bool | None:
    try:
        return not maximal_rci(cs, progress=False, budget=RCIBudget(max_seconds=seconds)).empty
    except (RCIError, PolytopeError):
        return None


def _bisect(accepts, lo: float, hi: float, steps: int) -> float:
    """Largest s in [lo, hi] with accepts(s) (accepts(lo) assumed); nan if a call cannot decide."""
    for _ in range(steps):
        mid = (lo + hi) / 2
        ok = accepts(mid)
        if ok is None:
            return np.nan
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def bench_largest_contract(exact_seconds: float, steps: int = 10) -> None:
    log.info("\nLargest contract accepted (a non-empty set), bisection with %d steps:", steps)
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    act = load_actuator(ROOT / "cases" / "steering_actuator.toml")
    model = case.plant.sampled(case.ts).incremental()

    def vcs(deg):
        du = np.array([np.deg2rad(deg)])
        es = error_sets(act, case.plant.A, case.plant.B, case.ts, du)
        return build_constraints(model, case.y_max, -case.u_max, case.u_max, du, es.W_x, es.W_u)

    ex = _bisect(lambda d: _accepts_exact(vcs(d), exact_seconds), 0.5, 5.0, steps)
    im = _bisect(lambda d: not implicit_rci(vcs(d), case.Q, case.R, progress=False).empty, 0.5, 5.0, steps)
    log.info("  %-34s exact %.3f deg, implicit %.3f deg (ratio %.2f)", "vehicle Delta u_max", ex, im, im / ex)
    for seed, n_p, m, unstable in ((0, 2, 1, True), (1, 2, 1, True), (0, 3, 1, False)):
        def mk(w):
            return random_cs(seed, n_p, m, unstable, w_frac=w)[:3]

        ex = _bisect(lambda w: _accepts_exact(mk(w)[0], exact_seconds), 0.0, 10.0, steps)
        im = _bisect(lambda w: not implicit_rci(*mk(w), progress=False).empty, 0.0, 10.0, steps)
        label = f"random {n_p}+{m} {'unstable' if unstable else 'stable'} s{seed} W scale"
        log.info("  %-34s exact %.2f, implicit %.2f x the default W_x (ratio %.2f)", label, ex / 0.05,
                 im / 0.05, im / ex)


def bench_large(exact_seconds: float) -> list[dict]:
    log.info("\nLarger systems, implicit set only (exact tried with a %g s budget): time, N_t, rows, "
             "z, certificate, peak traced allocations", exact_seconds)
    log.info(f"  {'case':<28} {'n':>2} {'m':>2}  {'exact':>13}  {'implicit':>7}   {'N_t':>3} {'rows':>5} "
             f"{'z':>4} {'cert':>7}   {'peak MB':>7}")
    rows = []
    for n_p, m in ((6, 1), (5, 2), (4, 3), (7, 1), (6, 2), (5, 3)):
        for unstable in (False, True):
            cs, Q, R, _ = random_cs(0, n_p, m, unstable)
            label = f"random {n_p}+{m} {'unstable' if unstable else 'stable'}"
            row = {"case": label, "n": n_p + m, "m": m}
            t = time.perf_counter()
            try:
                ex = maximal_rci(cs, progress=False, budget=RCIBudget(max_seconds=exact_seconds))
                exact = f"{time.perf_counter() - t:7.3f} s {ex.C.n_rows:3d}f"
            except (RCIError, PolytopeError) as exc:
                exact = f"{type(exc).__name__[:13]:>13}"
            t = time.perf_counter()
            try:
                im = implicit_rci(cs, Q, R, progress=False)
                row["implicit_s"] = time.perf_counter() - t
            except (RCIError, PolytopeError) as exc:
                log.info(f"  {label:<28} {n_p + m:>2} {m:>2}  {exact}  {type(exc).__name__}")
                continue
            if im.empty:
                log.info(f"  {label:<28} {n_p + m:>2} {m:>2}  {exact}  {row['implicit_s']:7.3f} s  (inner approx. empty)")
                continue
            t = time.perf_counter()
            certify_implicit(cs, im.C)
            cert_s = time.perf_counter() - t
            peak = _peak_mb(lambda: implicit_rci(cs, Q, R, progress=False)) * 1e6
            row.update(N_t=im.iterations, rows=im.C.n_rows, z=im.C.n_lifted, cert_s=cert_s, peak_mb=peak / 1e6)
            rows.append(row)
            log.info(f"  {label:<28} {n_p + m:>2} {m:>2}  {exact}  {row['implicit_s']:7.3f} s {im.iterations:>3} "
                     f"{im.C.n_rows:>5} {im.C.n_lifted:>4} {cert_s:7.3f} s {peak / 1e6:7.1f}")
    return rows


def cascade_cs(n_p: int, m: int, unstable: bool, seed: int):
    """The constraint set of bench_pipeline's random cascade (as its _random_job builds it, without
    the negotiation: the first Delta u_max asked for), with Q and R."""
    from actuator_node.core.model import ActuatorModel
    from benchmarks.bench_pipeline import random_cascade

    r = random_cascade(n_p, m, unstable, seed)
    act = ActuatorModel.from_matrices(r["Aa"], r["Ba"], r["Ca"], None, -r["u"] * 2, r["u"] * 2)
    model = Plant.from_matrices(r["A"], r["B"], r["C"]).sampled(r["ts"]).incremental()
    lim = Limits.from_bounds(n_p, n_p, m, y_min=-r["y"], y_max=r["y"], u_min=-r["u"], u_max=r["u"])
    es = error_sets(act, r["A"], r["B"], r["ts"], r["du"])
    return constraint_set(model, lim, r["du"], es.W_x, es.W_u), r["Q"], r["R"]


def _before(key) -> str:
    b = BEFORE.get(key)
    if b is None:
        return "-"
    if isinstance(b[0], str):
        return f"{b[0]} ({b[1]:.2f} s)"
    return f"{b[0]:7.2f} s {b[1]:3d} {b[2]:5d}/{b[3]:<5d}"


def bench_cascades(max_n: int = 8) -> list[dict]:
    log.info("\nRandom cascades of bench_pipeline (Delta u_max 0.05, seed 100 n + 10 m, default RCIBudget): "
             "time, N_t, lifted rows kept/before pruning, z, certificate, peak traced MB; BEFORE: the "
             "previous construction (measured once, see BEFORE)")
    log.info(f"  {'n':>2} {'m':>2} {'plant':8} {'outcome':22} {'time':>8} {'N_t':>3} {'rows':>11} {'z':>4} "
             f"{'cert':>7} {'LPs':>4} {'MB':>6}   {'BEFORE: time, N_t, rows':>30}")
    rows = []
    for n in range(3, max_n + 1):
        for m in (1, 2, 3):
            n_p = n - m
            if n_p < 1:
                continue
            for unstable in (False, True):
                cs, Q, R = cascade_cs(n_p, m, unstable, 100 * n + 10 * m)
                row = {"n": n, "m": m, "unstable": unstable}
                t = time.perf_counter()
                try:
                    im = implicit_rci(cs, Q, R, progress=False)
                    row["s"] = time.perf_counter() - t
                    row["outcome"] = "empty (inner approx.)" if im.empty else "certified"
                except (RCIError, PolytopeError) as exc:
                    row["s"] = time.perf_counter() - t
                    row["outcome"] = type(exc).__name__
                    im = None
                txt = f"  {n:2d} {m:2d} {'unstable' if unstable else 'stable':8} {row['outcome']:22} {row['s']:7.2f}s"
                if im is not None and not im.empty:
                    t = time.perf_counter()
                    cert = certify_implicit(cs, im.C)
                    row.update(N_t=im.iterations, rows=im.C.n_rows, rows_full=im.C.policy.rows_unpruned,
                               z=im.C.n_lifted, cert_s=time.perf_counter() - t, cert_lps=cert.lps,
                               peak_mb=_peak_mb(lambda: implicit_rci(cs, Q, R, progress=False)))
                    txt += (f" {row['N_t']:3d} {row['rows']:5d}/{row['rows_full']:<5d} {row['z']:4d} "
                            f"{row['cert_s']:6.3f}s {row['cert_lps']:4d} {row['peak_mb']:6.1f}")
                else:
                    txt += " " * 45
                log.info(f"{txt}   {_before((n_p, m, unstable)):>30}")
                rows.append(row)
    done = [r for r in rows if "N_t" in r]
    if done:
        log.info("  certified %d of %d; time median %.2f s, max %.2f s (BEFORE: median %.2f s, max %.1f s and "
                 "one budget overrun)", len(done), len(rows), statistics.median(r["s"] for r in done),
                 max(r["s"] for r in rows), statistics.median(b[0] for b in BEFORE.values() if not isinstance(b[0], str)),
                 max(b[0] for b in BEFORE.values() if not isinstance(b[0], str)))
    return rows


def _step_times(ctl, pts, x_e):
    ts, ok, dus = [], 0, []
    for x in pts:
        t = time.perf_counter()
        st = ctl.solve(x, x_e)
        ts.append(time.perf_counter() - t)
        ok += st.solved
        dus.append(st.du)
    return statistics.median(ts) * 1e6, float(np.percentile(ts, 99)) * 1e6, ok, np.array(dus)


def bench_mpc_step(steps: int = 500) -> None:
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    label, cs, Q, R, e = vehicle_cases()[2]
    systems = [(label, cs, Q, R, case.horizon, 0.1 * e, True)]
    cs2, Q2, R2, _ = random_cs(1, 2, 2, True)
    systems.append(("random 2+2 unstable s1", cs2, Q2, R2, 10, np.zeros(cs2.model.n), False))
    cs3, Q3, R3 = cascade_cs(4, 2, False, 620)
    systems.append(("cascade 4+2 stable (issue 7)", cs3, Q3, R3, 10, np.zeros(cs3.model.n), False))
    log.info("\nOne MPC step (%d states in the implicit set, median / 99th percentile; TubeMPC over the "
             "implicit set, MPC over the exact C where it is computed):", steps)
    for label, cs, Q, R, N, x_e, exact in systems:
        im = implicit_rci(cs, Q, R, progress=False)
        rng = np.random.default_rng(1)
        X = np.array([im.C.maximizer(d)[1] for d in rng.normal(size=(20, cs.model.n))])
        xc, _ = im.C.interior_point()
        pts = [xc + lam * (X[i % 20] - xc) for i, lam in enumerate(rng.uniform(0, 1, steps))]
        ctls = [(f"TubeMPC ({s})", TubeMPC(cs, im, Q, R, N=N, solver=s)) for s in ("daqp", "piqp")]
        if exact:
            C = maximal_rci(cs, progress=False).C
            ctls += [(f"MPC, exact C ({s})", MPC(cs, C, Q, R, N, solver=s)) for s in ("daqp", "piqp")]
        log.info("  %s: N_t = %d, %d z, %d lifted rows, prediction N = %d", label, im.iterations,
                 im.C.n_lifted, im.C.n_rows, ctls[0][1].N)
        res = {name: _step_times(ctl, pts, x_e) for name, ctl in ctls}
        for name, (med, p99, ok, _) in res.items():
            log.info("    %-22s median %8.1f us, p99 %8.1f us, solved %d/%d", name, med, p99, ok, steps)
        d = np.max(np.abs(res["TubeMPC (daqp)"][3] - res["TubeMPC (piqp)"][3]))
        log.info("    TubeMPC DAQP vs PIQP: largest |Delta u_0 difference| %.1e", d)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=400, help="hit-and-run samples per case (default 400)")
    ap.add_argument("--exact-seconds", type=float, default=2.0, help="time budget of the exact set (default 2 s)")
    ap.add_argument("--skip-large", action="store_true", help="no n = 6..8 systems (random and cascades)")
    ap.add_argument("--only", choices=("conservatism", "largest", "large", "cascades", "mpc"),
                    help="run one section only")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout, force=True)
    t0 = time.perf_counter()
    def want(name):
        return args.only in (None, name)

    with threadpool_limits(limits=1):
        if want("conservatism"):
            bench_conservatism(args.samples, args.exact_seconds)
        if want("largest"):
            bench_largest_contract(args.exact_seconds)
        if want("large") and not args.skip_large:
            bench_large(min(args.exact_seconds, 1.0))
        if want("cascades"):
            bench_cascades(5 if args.skip_large else 8)
        if want("mpc"):
            bench_mpc_step()
    log.info("\ntotal %.1f s", time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
