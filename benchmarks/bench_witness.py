"""Does a contract exist where Algorithm 1 finds none? An independent existence check ("witness")
beside the method under test, on random cascades n_p = 3..20, m = 1..3, stable and unstable.

    python benchmarks/bench_witness.py [--quick] [--seeds K] [--only-np N ...] [--only-m M ...]

For each system the method under test runs in a child process (fork; its own time and peak RSS,
BLAS on one thread, killed after 60 s): :func:`controller_node.core.negotiation.negotiate` with
``RCIPlanner("auto", Q, R, RCIBudget())`` and the default 12 rounds (the MPC setup is not part of
it: bench_pipeline has that). Its outcome is read from ``Attempt.outcome`` / ``NegotiationError``
attributes (:func:`classify`). Then, in children of their own (60 s each), the witness
is evaluated at the Delta U the negotiation tried (its attempts, collected by ``on_round``): the
first, the smallest, and where only the smallest shows a set the rounds in between in order, so
that a line can say "at round k a robust control invariant (RCI) set exists".

The witness is :func:`benchmarks.witness.tube_witness` (its module docstring has the LP and the
proof) with xbar free, the bounded LQR tail and L doubled from max(10, controllability index) until
it shows a set (or t stops improving, or its 45 s are used). Same systems and seeds as
bench_pipeline's random cascades (seed 100 n + 10 m, n = n_p + m).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_pipeline import (HARD_LIMIT_S, MEM_TARGET_MB, TIME_TARGET_S, _pin,  # noqa: E402
                                       random_cascade, run_child)
from benchmarks.witness import tube_witness, witness_constraints  # noqa: E402

#: the negotiation's round scales where it does not report its attempts (factor 0.5, 12 rounds)
ROUNDS, FACTOR = 12, 0.5

#: the witness's time per system for the rounds between the first and the smallest
WITNESS_ROUNDS_S = 90.0

NP_FULL = (3, 4, 5, 6, 8, 10, 12, 14, 17, 20)
NP_QUICK = (3, 8, 20)


# ------------------------------------------------------------------------------------------------
# the sweep
def build_random(n_p: int, m: int, unstable: bool, seed: int):
    """The random cascade of bench_pipeline: (actuator port, incremental model, limits, raw data)."""
    from actuator_node.core.model import ActuatorModel
    from actuator_node.core.port import LocalActuatorPort
    from controller_node.core.constraints import Limits
    from controller_node.core.model import Plant

    r = random_cascade(n_p, m, unstable, seed)
    act = ActuatorModel.from_matrices(r["Aa"], r["Ba"], r["Ca"], None, -r["u"] * 2, r["u"] * 2)
    model = Plant.from_matrices(r["A"], r["B"], r["C"]).sampled(r["ts"]).incremental()
    lim = Limits.from_bounds(n_p, n_p, m, y_min=-r["y"], y_max=r["y"], u_min=-r["u"], u_max=r["u"])
    return LocalActuatorPort(act), model, lim, r


def classify(exc) -> tuple[str, str]:
    """(kind, short reason) of a failed negotiation, by its typed outcome (``NegotiationError.outcome``,
    an Outcome) and, for a failed round, the RCI error's code (``Attempt.code``); no message is read."""
    from controller_node.core.negotiation import Outcome
    from controller_node.core.rci.result import BudgetExceeded

    last = exc.attempts[-1] if exc.attempts else None
    reason = last.reason if last is not None else str(exc)
    kind = {Outcome.EMPTY: "proven empty", Outcome.NO_CERTIFICATE: "no certificate",
            Outcome.NO_ROOM: "no room"}.get(exc.outcome, "other")
    if exc.outcome is Outcome.FAILED and last is not None and last.code == BudgetExceeded.code:
        kind = "budget"
    return kind, reason


def _attempt_record(att) -> dict:
    return dict(du=np.asarray(att.du_max, float).tolist(), outcome=att.outcome.value, reason=att.reason[:160])


def _method_job(n_p: int, m: int, unstable: bool, seed: int, q):
    _pin()
    from controller_node.core.negotiation import NegotiationError, negotiate
    from controller_node.core.rci.planner import RCIPlanner
    from controller_node.core.rci.result import BudgetExceeded, RCIBudget, RCIError

    port, model, lim, r = build_random(n_p, m, unstable, seed)
    seen: list[dict] = []
    info = dict(kind="other", reason="", message="", method="", rows=0, rounds=seen, rounds_from="on_round")
    t0 = time.perf_counter()
    try:
        neg = negotiate(port, model, du_bar=r["du"], limits=lim, on_round=lambda a: seen.append(_attempt_record(a)),
                        rci=RCIPlanner("auto", r["Q"], r["R"], RCIBudget(), progress=False))
        info.update(kind="certified", reason=neg.attempts[-1].reason, method=neg.rci.method.value,
                    rows=int(neg.rci.C.n_rows))
        info["rounds"] = [_attempt_record(a) for a in neg.attempts]
        info["rounds_from"] = "attempts"
    except NegotiationError as exc:
        if exc.attempts:
            info["rounds"], info["rounds_from"] = [_attempt_record(a) for a in exc.attempts], "error.attempts"
        info["kind"], info["reason"] = classify(exc)
        info["message"] = str(exc)[:240]
    except RCIError as exc:
        info["kind"] = "budget" if exc.code == BudgetExceeded.code else "other"
        info["reason"] = f"{exc.code}: {exc}"
    except Exception as exc:  # noqa: BLE001 (the table shows it)
        info["kind"], info["reason"] = "other", f"{type(exc).__name__}: {exc}"
    info["reason"] = info["reason"][:160]
    if not info["rounds"]:
        info["rounds_from"] = "recomputed"
        info["rounds"] = [dict(du=(r["du"] * FACTOR ** k).tolist(), outcome="", reason="") for k in range(ROUNDS)]
    q.put((info["kind"], time.perf_counter() - t0, info, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0))


def _witness_job(n_p: int, m: int, unstable: bool, seed: int, du: list, q, tail: bool = True):
    _pin()
    from controller_node.core.constraints import NoRoomError

    port, model, lim, _ = build_random(n_p, m, unstable, seed)
    t0 = time.perf_counter()
    try:
        w = tube_witness(witness_constraints(port, model, lim, du), tail=tail, stop_at_exists=True)
        info = dict(exists=w.exists, text=w.text(), t=w.t, L=w.L, worst=w.worst)
    except NoRoomError:
        info = dict(exists=False, text="none (no room)", t=-np.inf, L=0, worst=np.nan)
    q.put(("ok", time.perf_counter() - t0, info, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0))


def _fir_job(n_p: int, m: int, unstable: bool, seed: int, du: list, q):
    _witness_job(n_p, m, unstable, seed, du, q, tail=False)


def witness_rounds(n_p, m, unstable, seed, dus: list) -> tuple[dict, dict, str, float, float]:
    """The witness at the first and the smallest Delta U tried, the first round (1-based) at which
    it shows a set ("-": at neither the first nor the smallest; rounds in between are tried in
    order only where the smallest shows one, within WITNESS_ROUNDS_S: "<=k" if that ran out), the
    total witness time and its peak RSS."""
    done: dict[int, dict] = {}
    total, rss = 0.0, 0.0

    def at(k: int) -> dict:
        nonlocal total, rss
        if k not in done:
            kind, t, info, mb = run_child(_witness_job, (n_p, m, unstable, seed, dus[k]))
            total += t
            rss = max(rss, mb) if mb == mb else rss
            done[k] = info if kind == "ok" else dict(exists=False, text=kind[:30], t=np.nan, L=0, worst=np.nan)
        return done[k]

    first = at(0)
    last = at(len(dus) - 1)
    if first["exists"]:
        return first, last, "1", total, rss
    if not last["exists"]:
        return first, last, "-", total, rss
    for k in range(1, len(dus) - 1):
        if total > WITNESS_ROUNDS_S:
            return first, last, f"<={len(dus)}", total, rss
        if at(k)["exists"]:
            return first, last, str(k + 1), total, rss
    return first, last, str(len(dus)), total, rss


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help=f"n_p in {NP_QUICK} only")
    ap.add_argument("--seeds", type=int, default=1, help="seeds per system (default 1)")
    ap.add_argument("--only-np", type=int, nargs="+", help="these n_p only")
    ap.add_argument("--only-m", type=int, nargs="+", help="these m only")
    ap.add_argument("--fir-check", action="store_true",
                    help="where the method gives no contract and the witness shows a set: the pure FIR witness "
                         "(P_L = 0, no tail) at the first Delta U as well (slow: L up to 160)")
    args = ap.parse_args(argv)
    _pin()
    import controller_node.core.negotiation  # noqa: F401  (imported once, before the children fork)
    import controller_node.core.rci.planner  # noqa: F401

    nps = args.only_np or (NP_QUICK if args.quick else NP_FULL)
    ms = args.only_m or (1, 2, 3)
    print(f"Method under test: negotiate, RCIPlanner auto, RCIBudget(), 12 rounds (child killed after "
          f"{HARD_LIMIT_S:g} s; no MPC setup).\n"
          "Witness (benchmarks/witness.py): disturbance-feedback tube LP (HiGHS), xbar free, L doubled from 10 with "
          "a bounded LQR tail until t > 0;\n  'exists': a non-empty RCI set provably exists at that Delta U; rnd: the "
          "first round at which it does", flush=True)
    hdr = (f"  {'n_p':>3} {'m':>1} {'n':>2} {'plant':8} {'seed':>4}  {'outcome':16} {'reason / C':44} {'time':>7} "
           f"{'RSS':>5}  {'witness at first Delta U':28} {'witness at smallest':28} {'rnd':>4} {'w time':>6}")
    print(hdr, flush=True)
    rows = []
    for n_p in nps:
        for m in ms:
            for unstable in (False, True):
                for s in range(args.seeds):
                    seed = 100 * (n_p + m) + 10 * m + s
                    kind, t, info, mb = run_child(_method_job, (n_p, m, unstable, seed))
                    if not isinstance(info, dict):                 # killed / failed child
                        r = random_cascade(n_p, m, unstable, seed)
                        info = dict(kind=kind, reason=kind, method="", rows=0, rounds_from="killed",
                                    rounds=[dict(du=r["du"].tolist(), outcome="", reason="")])
                        kind = "killed" if kind.startswith("KILLED") else "other"
                    dus = [a["du"] for a in info["rounds"]]
                    w1, wl, found, wt, wmb = witness_rounds(n_p, m, unstable, seed, dus)
                    if kind == "certified":
                        what = f"{info['method']}, {info['rows']} rows, round {len(dus)}"
                    else:
                        what = info["reason"]
                    small = wl["text"] if len(dus) > 1 else "(first is smallest)"
                    print(f"  {n_p:3d} {m:1d} {n_p + m:2d} {'unstable' if unstable else 'stable':8} {seed:4d}  "
                          f"{kind:16} {what[:44]:44} {t:6.2f}s {mb:5.0f}  {w1['text'][:28]:28} {small[:28]:28} "
                          f"{found:>4} {wt:5.1f}s", flush=True)
                    fir = None
                    if args.fir_check and kind != "certified" and found != "-":
                        fk, ft, finfo, _ = run_child(_fir_job, (n_p, m, unstable, seed, dus[0]))
                        fir = (finfo["text"] if fk == "ok" else fk[:30]) + f" ({ft:.1f} s)"
                        print(f"        pure FIR witness at the first Delta U: {fir}", flush=True)
                    rows.append(dict(n_p=n_p, m=m, unstable=unstable, seed=seed, kind=kind, reason=info["reason"],
                                     message=info.get("message", ""), t=t, mb=mb, found=found, w1=w1, wl=wl, wt=wt,
                                     wmb=wmb, rounds=len(dus), fir=fir))
    _summary(rows)
    return 0


def _label(r: dict) -> str:
    return f"n_p={r['n_p']} m={r['m']} {'unstable' if r['unstable'] else 'stable'} seed {r['seed']}"


def _summary(rows: list[dict]) -> None:
    kinds = ("certified", "proven empty", "no certificate", "budget", "no room", "killed", "other")
    counts = {k: sum(r["kind"] == k for r in rows) for k in kinds}
    missed = [r for r in rows if r["kind"] != "certified" and r["found"] != "-"]
    false_empty = [r for r in missed if r["kind"] == "proven empty"]
    late = [r for r in rows if r["kind"] == "certified" and r["found"].isdigit() and int(r["found"]) < r["rounds"]]
    cert_no_w = [r for r in rows if r["kind"] == "certified" and r["found"] == "-"]
    times = [r["t"] for r in rows]
    mbs = [r["mb"] for r in rows if r["mb"] == r["mb"]]
    over = [r for r in rows if r["t"] > TIME_TARGET_S or (r["mb"] == r["mb"] and r["mb"] > MEM_TARGET_MB)]
    print(f"\nSummary over {len(rows)} systems: "
          + ", ".join(f"{k} {v}" for k, v in counts.items() if v or k in kinds[:2]))
    print(f"  no contract although the witness shows one: {len(missed)} (goal 0)"
          + (f"; of them the method says 'C is empty' (Outcome.EMPTY; today also an empty inner "
             f"approximation): {len(false_empty)}" if missed else ""))
    for r in missed:
        print(f"    {_label(r)}: {r['kind']} after {r['rounds']} round(s), {r['t']:.1f} s; witness: a set exists at "
              f"round {r['found']} ({r['w1']['text']} there)" + (f", pure FIR: {r['fir']}" if r["fir"] else "")
              + f"\n      {r['message'] or r['reason']}")
    print(f"  certified, but at a later round than the witness's first: {len(late)}"
          + "".join(f"\n    {_label(r)}: round {r['rounds']}, the witness's {r['found']}" for r in late))
    print(f"  certified where the witness found none (the witness is only sufficient): {len(cert_no_w)}")
    if times:
        print(f"  method time max {max(times):.2f} s, median {statistics.median(times):.2f} s; peak RSS max "
              f"{max(mbs) if mbs else float('nan'):.0f} MB; over {TIME_TARGET_S:g} s or {MEM_TARGET_MB:g} MB: "
              f"{len(over)}" + (" (" + ", ".join(_label(r) for r in over) + ")" if over else ""))
        wts = [r["wt"] for r in rows]
        print(f"  witness time per system max {max(wts):.1f} s, median {statistics.median(wts):.1f} s; witness peak "
              f"RSS max {max(r['wmb'] for r in rows):.0f} MB", flush=True)


if __name__ == "__main__":
    sys.exit(main())
