"""Error-set figures (issue 7): blocked impulse-response sums vs the per-step loop they replaced.

    python benchmarks/bench_error_sets.py [--repeat N]

All from the same run, BLAS pinned to one thread (as the nodes run, protocol.cli.run_command):

* error gains (16a)-(16b) of the vehicle case (T = 42) and of a slow first-order actuator whose
  horizon is about 11,610 at T_s = 0.3 s: the blocked sums (``error_gains``) beside the same
  computation with the old per-step loop (:func:`old_l1_impulse_sums`, a copy kept here as the
  baseline), with their agreement (max relative difference, same horizon);
* the time to refuse an actuator too slow for T_s (target <= 10 ms): predicted horizon above
  MAX_HORIZON, spectral radius >= MAX_SPECTRAL_RADIUS, and an actuator that passes the prediction
  and is refused when the blocked sums reach the cap; the old loop beside each.

Timings are wall-clock medians on this machine; nothing here is asserted in the tests.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from protocol.cli import pin_blas_threads  # noqa: E402

pin_blas_threads()

from timing import median_time  # noqa: E402

import actuator_node.core.error_sets as es  # noqa: E402
from actuator_node.core.errors import RequestError  # noqa: E402
from actuator_node.core.model import ActuatorModel
from actuator_node.files import load_actuator  # noqa: E402
from controller_node.design.case import load_case  # noqa: E402

TS = 0.3
TARGET_HORIZON = 11_610
REFUSE_TARGET_MS = 10.0


def old_l1_impulse_sums(Ls, Abar, R, ts=None):
    """The per-step loop of actuator_node.core.error_sets before issue 7 (the baseline), verbatim but for
    the unused ``ts`` argument and the refusal texts."""
    n = Abar.shape[0]
    rho = float(np.max(np.abs(np.linalg.eigvals(Abar))))
    if not rho < es.MAX_SPECTRAL_RADIUS:
        raise RequestError("ts: the actuator is too slow for this sampling period")
    P = np.eye(n)
    S_b = 0.0
    for _ in range(es.MAX_HORIZON):
        S_b += np.sqrt(np.sum(P * P))
        P = P @ Abar
        q = np.sqrt(np.sum(P * P))
        if q <= 0.5:
            break
    else:
        raise RequestError("actuator too slow for this ts: |Abar_a^t| does not decay within the horizon cap")
    K = S_b / (1.0 - q)
    Lall = np.vstack(Ls)
    scale = np.linalg.norm(Lall, axis=1)[:, None] * np.linalg.norm(R, axis=0)[None, :] * K
    total = np.zeros((Lall.shape[0], R.shape[1]))
    X = R.copy()   # Abar^t R
    Ap = np.eye(n)  # Abar^t
    for T in range(1, es.MAX_HORIZON + 1):
        total += np.abs(Lall @ X)
        X = Abar @ X
        Ap = Ap @ Abar
        tail = scale * np.sqrt(np.sum(Ap * Ap))
        if np.all(tail <= np.maximum(es.TAIL_REL_TOL * total, es.TAIL_ABS_TOL)):
            break
    else:
        raise RequestError("actuator too slow for this ts: impulse response does not decay within the horizon cap")
    cuts = np.cumsum([0] + [L.shape[0] for L in Ls])
    sums = [(total + tail)[i:j] for i, j in zip(cuts[:-1], cuts[1:])]
    tails = [tail[i:j] for i, j in zip(cuts[:-1], cuts[1:])]
    return sums, T, tails


def old_error_gains(act, A_p, B_p, ts):
    """``error_gains`` with the old loop in place of the blocked sums (everything else shared)."""
    blocked = es._l1_impulse_sums
    es._l1_impulse_sums = old_l1_impulse_sums
    try:
        return es.error_gains(act, A_p, B_p, ts)
    finally:
        es._l1_impulse_sums = blocked


def first_order(tau: float) -> ActuatorModel:
    return ActuatorModel.from_matrices([[-1.0 / tau]], [[1.0 / tau]], [[1.0]], None, [-1.0], [1.0])


def resonant(lam: float, coupling: float) -> ActuatorModel:
    """A double pole with a large coupling: its horizon is far above the spectral-radius prediction."""
    A = np.array([[-lam, coupling], [0.0, -lam]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[0.0, 1.0]])
    return ActuatorModel.from_matrices(A, B, C / (C @ -np.linalg.solve(A, B)), None, [-1.0], [1.0])


def refuse_time(fn, repeat: int) -> tuple[float, str]:
    msg = ""

    def run():
        nonlocal msg
        try:
            fn()
        except RequestError as exc:
            msg = str(exc)
            return
        raise AssertionError("not refused")

    return median_time(run, repeat), msg


def max_rel(a, b) -> float:
    return max(float(np.max(np.abs(x - y) / np.maximum(np.abs(y), 1e-300)))
               for x, y in zip(a, b))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=21, help="timing repeats per figure (median; default 21)")
    args = ap.parse_args(argv)
    rep = max(1, args.repeat)
    case = load_case(ROOT / "cases" / "vehicle_steering.toml")
    A_p, B_p = case.plant.A, case.plant.B
    from threadpoolctl import threadpool_info

    print("BLAS threads: " + ", ".join(f"{i['internal_api']} {i['num_threads']}" for i in threadpool_info()))

    # tau for a horizon of about TARGET_HORIZON: for a first-order actuator T ~ ln(1e10) / (T_s / tau)
    tau = TS * TARGET_HORIZON / math.log(1.0 / es.TAIL_REL_TOL)
    cases = [("vehicle (EPS, 2nd order)", load_actuator(ROOT / "cases" / "steering_actuator.toml")),
             (f"first order, tau = {tau:.2f} s", first_order(tau))]
    print(f"\nError gains (16a)-(16b) at T_s = {TS} s (median wall time)")
    print(f"  {'actuator':<30} {'horizon':>7} {'blocked':>10} {'per-step':>10} {'ratio':>7} {'max rel diff':>13}")
    for name, act in cases:
        new = es.error_gains(act, A_p, B_p, TS)
        old = old_error_gains(act, A_p, B_p, TS)
        assert new.horizon == old.horizon, (new.horizon, old.horizon)
        diff = max_rel([new.Hx, new.Hu, new.Hx_paper, new.Hu_paper], [old.Hx, old.Hu, old.Hx_paper, old.Hu_paper])
        slow = new.horizon > 1000
        t_new = median_time(lambda: es.error_gains(act, A_p, B_p, TS), rep)
        t_old = median_time(lambda: old_error_gains(act, A_p, B_p, TS), max(3, rep // 4) if slow else rep)
        print(f"  {name:<30} {new.horizon:7d} {t_new * 1e3:8.3f}ms {t_old * 1e3:8.3f}ms "
              f"{t_old / t_new:6.1f}x {diff:13.1e}")

    print(f"\nRefusing an actuator too slow for T_s (median wall time; target <= {REFUSE_TARGET_MS:g} ms)")
    print(f"  {'actuator':<44} {'ours':>9} {'per-step':>10} {'ok':>3}")
    slow_cases = [
        ("first order, tau = 1e4 s (predicted T > cap)", first_order(1e4), A_p, B_p, TS),
        ("first order, tau = 1e6 s (rho >= max)", first_order(1e6), A_p, B_p, TS),
        ("resonant, passes prediction (cap reached)", resonant(0.003, 1e3), np.array([[-1.0]]),
         np.array([[1.0]]), 1.0),
    ]
    msg = ""
    for name, act, Ap_, Bp_, ts in slow_cases:
        t_new, msg_new = refuse_time(lambda: es.error_gains(act, Ap_, Bp_, ts), rep)
        t_old, _ = refuse_time(lambda: old_error_gains(act, Ap_, Bp_, ts), 3)
        msg = msg or msg_new
        ok = "yes" if t_new * 1e3 <= REFUSE_TARGET_MS else "NO"
        print(f"  {name:<44} {t_new * 1e3:7.3f}ms {t_old * 1e3:8.1f}ms {ok:>3}")
    print(f"  refusal: {msg}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
