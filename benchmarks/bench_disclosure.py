"""Disclosure figures: how precisely a receiver can still fit the actuator's omega_n and zeta.

    python benchmarks/bench_disclosure.py [--quick] [--requests N]

The vehicle case (EPS actuator, omega_n = 4.598 rad/s, zeta = 0.4851), attacked with the fit of
:mod:`casestudy.disclosure_fit` (announced structure: second order, unit gain, C_a = [1, 0]):

* per disclosure setting (exact; outward rounding to 4, 3, 2, 1 significant digits; a menu of 2
  entries, T_s = 0.3 s and Delta u_max = 0.3 and 0.1 deg, exact and rounded to 2 digits), and per
  set of requests the setting lets a receiver make: the demo's one reply (T_s = 0.3 s,
  Delta u_max = 0.3 deg), N free requests at T_s = 0.02 .. 1 s (log spaced, 0.3 deg), and N free
  requests at the demo's T_s with Delta u_max = 0.15 .. 0.6 deg;
* the fit's relative error in each parameter (least squares to the replies, or to the middle of
  their rounding intervals), and the relative width ln(hi / lo) of the set of (omega_n, zeta)
  whose replies round to the same numbers ("-" for exact replies: the set is a point). The widths
  are lower bounds (every end is a verified consistent candidate); a brute-force grid agrees to
  within its spacing on the vehicle rows checked.

The second table is what each setting costs the controller: for every contract of the vehicle case,
the negotiation (Algorithm 1) with the actuator's answers as that setting declares them, and the
largest reachable yaw rate of the resulting C (reachable setpoints), beside the exact answers'. BLAS
is pinned to one thread; nothing here is asserted by the tests (tests/test_disclosure.py checks the
fit figures with margins).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from protocol.cli import pin_blas_threads  # noqa: E402

pin_blas_threads()

from actuator_node.core.disclosure import Disclosure  # noqa: E402
from actuator_node.files import load_actuator  # noqa: E402
from casestudy.disclosure_fit import (  # noqa: E402
    consistent_set,
    fit_second_order,
    is_consistent,
    replies_for,
)
from controller_node.design.case import load_case  # noqa: E402


def run(quick: bool = False, requests: int | None = None) -> list[dict]:
    """One row per (setting, requests): fit errors, consistent-set widths, times."""
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    act = load_actuator(ROOT / "cases" / "steering_actuator.toml")
    A_p, B_p = case.plant.A, case.plant.B
    wn, zeta = math.sqrt(-act.A[1, 0]), -act.A[1, 1] / (2 * math.sqrt(-act.A[1, 0]))
    du = float(case.nominal_du_max[0])
    n = requests or (20 if quick else 40)
    one = [(case.ts, [du])]
    many_ts = [(float(t), [du]) for t in np.geomspace(0.02, 1.0, n)]
    many_du = [(case.ts, [float(d)]) for d in du * np.geomspace(0.5, 2.0, n)]
    menu = ((case.ts, (du,)), (case.ts, (du / 3,)))
    plan = [("exact", Disclosure(), one)]
    for d in (4, 3, 2, 1):
        plan.append((f"round {d}", Disclosure(d), one))
    for d in (4, 3, 2, 1):
        plan.append((f"round {d}", Disclosure(d), many_ts))
    plan.append(("round 2", Disclosure(2), many_du))
    plan.append(("menu of 2, exact", Disclosure(menu=menu), [(t, list(v)) for t, v in menu]))
    plan.append(("menu of 2, round 2", Disclosure(2, menu), [(t, list(v)) for t, v in menu]))
    labels = {id(one): "1 (demo)", id(many_ts): f"{n}, T_s 0.02..1 s", id(many_du): f"{n}, du 0.15..0.6 deg"}
    rows = []
    for name, dis, reqs in plan:
        replies = replies_for(act, A_p, B_p, reqs, dis)
        t0 = time.perf_counter()
        fit = fit_second_order(replies, A_p, B_p, dis)
        t1 = time.perf_counter()
        row = {"setting": name, "requests": labels.get(id(reqs), f"{len(reqs)} (menu)"),
               "fit_err_omega": abs(fit.omega_n / wn - 1), "fit_err_zeta": abs(fit.zeta / zeta - 1),
               "branches": len(fit.solutions), "width_omega": None, "width_zeta": None,
               "truth_inside": None, "fit_s": t1 - t0, "set_s": 0.0}
        if dis.round_digits is not None:
            cs = consistent_set(replies, A_p, B_p, dis, fit)
            row.update(width_omega=cs.rel_width_omega, width_zeta=cs.rel_width_zeta,
                       truth_inside=cs.contains(wn, zeta) and is_consistent(wn, zeta, replies, A_p, B_p, dis),
                       set_s=time.perf_counter() - t1)
        rows.append(row)
    return rows


def cost_rows() -> list[dict]:
    """Per setting and contract of the vehicle case: the agreed Delta U and the reachable range of
    the first reference (yaw rate), negotiated in-process through LocalActuatorPort with the
    setting's disclosure control."""
    from actuator_node.core.port import LocalActuatorPort
    from controller_node.core.mpc.target import TargetCalculator
    from controller_node.design.build import negotiate_design, signal_widths

    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    act = load_actuator(ROOT / "cases" / "steering_actuator.toml")
    deg = np.deg2rad
    menu = ((case.ts, (float(deg(0.3)),)), (case.ts, (float(deg(0.1)),)))
    settings = [("exact", Disclosure())] + [(f"round {d}", Disclosure(d)) for d in (4, 3, 2, 1)] + \
        [("menu of 2, exact", Disclosure(menu=menu)), ("menu of 2, round 2", Disclosure(2, menu))]
    rows, ref = [], {}
    for name, dis in settings:
        port = LocalActuatorPort(act, dis)
        for du in case.du_max_list:
            key = float(np.rad2deg(du[0]))
            try:
                model, neg = negotiate_design(case, port, du, "robust", progress=False)
                tc = TargetCalculator(model, neg.rci.C, case.references, case.weights, signal_widths(case),
                                      hold=neg.constraints if case.targets == "holdable" else None)
                hi = float(tc.reachable_ranges()[0][1])
                agreed = float(np.rad2deg(neg.contract.du_max[0]))
            except Exception as exc:       # e.g. no offer of the menu fits
                hi, agreed = float("nan"), f"none ({type(exc).__name__})"
            if name == "exact":
                ref[key] = hi
            rows.append({"setting": name, "asked_deg": key, "agreed_deg": agreed, "reachable": hi,
                         "ratio": hi / ref[key] if ref.get(key) else float("nan")})
    return rows


def _e(v) -> str:
    return "-" if v is None else f"{v:.1e}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 free requests instead of 40")
    ap.add_argument("--requests", type=int, default=None, help="free requests per row (default 40, quick 20)")
    args = ap.parse_args(argv)
    rows = run(args.quick, args.requests)
    print("Fitting omega_n = 4.598 rad/s and zeta = 0.4851 from the vehicle actuator's replies "
          "(relative figures; width = ln(hi/lo) of the consistent set)")
    print(f"  {'setting':<20} {'requests':<22} {'fit err w_n':>11} {'fit err zeta':>12} "
          f"{'width w_n':>10} {'width zeta':>10} {'truth in':>8} {'time':>7}")
    for r in rows:
        inside = "-" if r["truth_inside"] is None else ("yes" if r["truth_inside"] else "NO")
        print(f"  {r['setting']:<20} {r['requests']:<22} {r['fit_err_omega']:11.1e} {r['fit_err_zeta']:12.1e} "
              f"{_e(r['width_omega']):>10} {_e(r['width_zeta']):>10} {inside:>8} "
              f"{r['fit_s'] + r['set_s']:6.2f}s")
    print("\nWhat it costs the controller: largest reachable yaw rate (rad/s) of C per contract, beside exact")
    print(f"  {'setting':<20} {'asked (deg)':>11} {'agreed (deg)':>12} {'reachable':>10} {'ratio':>7}")
    for r in cost_rows():
        ag = r["agreed_deg"] if isinstance(r["agreed_deg"], str) else f"{r['agreed_deg']:.3g}"
        print(f"  {r['setting']:<20} {r['asked_deg']:11.3g} {ag:>12} {r['reachable']:10.4f} {r['ratio']:7.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
