"""Negotiation + C + MPC setup per contract, for every shipped case and for random cascades.

    python benchmarks/bench_pipeline.py [--quick]

Target (issue 7): at most 10 s and 2 GB per contract, with a certified set or a clear answer
(empty, unbounded, budget exceeded). Each contract runs in a child process (fork) so that its
peak resident memory (ru_maxrss of the child) is its own; a child that runs past the hard limit
is killed and reported as such. BLAS is pinned to one thread, as in the nodes.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TIME_TARGET_S = 10.0
MEM_TARGET_MB = 2048.0
HARD_LIMIT_S = 60.0


def _pin():
    import logging

    from protocol.cli import pin_blas_threads

    pin_blas_threads()
    logging.getLogger().setLevel(logging.WARNING)       # a table, not the progress lines
    logging.getLogger("controller_node").setLevel(logging.WARNING)


def _case_job(case_path: str, act_path: str, index: int, q):
    _pin()
    from actuator_node.core.port import LocalActuatorPort
    from actuator_node.files import load_actuator
    from controller_node.core.negotiation import NegotiationError
    from controller_node.design.build import build_controller, negotiate_design
    from controller_node.design.case import load_case

    case = load_case(case_path)
    port = LocalActuatorPort(load_actuator(act_path))
    du = case.du_max_list[index]
    t0 = time.perf_counter()
    try:
        model, neg = negotiate_design(case, port, du, "robust", progress=False)
        t1 = time.perf_counter()
        build_controller(case, model, neg, "robust")
        t2 = time.perf_counter()
        outcome = f"certified ({neg.rci.method}, {neg.rci.C.n_rows} rows)"
        parts = (t1 - t0, neg.rci.seconds, t2 - t1)
    except NegotiationError as exc:
        t2 = time.perf_counter()
        outcome, parts = f"no contract: {str(exc)[:60]}", (t2 - t0, 0.0, 0.0)
    q.put((outcome, t2 - t0, parts, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0))


def random_cascade(n_p: int, m: int, unstable: bool, seed: int):
    """A random plant (n_p states, m inputs), a unit-gain second-order actuator per input that is
    about 5-10x faster than the plant, output boxes on every state, input boxes, T_s, Q, R."""
    rng = np.random.default_rng(seed)
    while True:
        M = rng.normal(size=(n_p, n_p))
        ev = rng.uniform(0.2, 1.0, n_p) * (-1.0)
        if unstable:
            ev[0] = rng.uniform(0.1, 0.5)
        V = np.linalg.qr(M)[0]
        A = V @ np.diag(ev) @ V.T + 0.2 * (M - M.T) / 2
        B = rng.normal(size=(n_p, m))
        if np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n_p)])) == n_p:
            break
    wn = rng.uniform(8.0, 15.0, m)
    zeta = rng.uniform(0.5, 0.9, m)
    Aa = np.zeros((2 * m, 2 * m))
    Ba = np.zeros((2 * m, m))
    Ca = np.zeros((m, 2 * m))
    for j in range(m):
        Aa[2 * j:2 * j + 2, 2 * j:2 * j + 2] = [[0, 1], [-wn[j] ** 2, -2 * zeta[j] * wn[j]]]
        Ba[2 * j + 1, j] = wn[j] ** 2
        Ca[j, 2 * j] = 1.0
    return dict(A=A, B=B, C=np.eye(n_p), Aa=Aa, Ba=Ba, Ca=Ca, ts=0.2, y=np.ones(n_p) * 2.0, u=np.ones(m),
                du=np.ones(m) * 0.05, Q=np.ones(n_p + m), R=np.ones(m))


def _random_job(n_p: int, m: int, unstable: bool, seed: int, q, before: bool = False):
    _pin()
    if before:
        # the method before issue 19, in this child only: qhull at every dimension (K's reduction
        # enumerated the vertices of its boxes) and the MPC weights' gain alone
        from controller_node.core.sets import hull
        hull.QHULL_MAX_DIM = 10**9
    from actuator_node.core.model import ActuatorModel
    from actuator_node.core.port import LocalActuatorPort
    from controller_node.core.constraints import Limits
    from controller_node.core.model import Plant
    from controller_node.core.negotiation import NegotiationError, negotiate
    from controller_node.core.rci.planner import RCIPlanner
    from controller_node.core.rci.result import RCIBudget, RCIError
    from controller_node.design.build import make_mpc

    r = random_cascade(n_p, m, unstable, seed)
    act = ActuatorModel.from_matrices(r["Aa"], r["Ba"], r["Ca"], None, -r["u"] * 2, r["u"] * 2)
    model = Plant.from_matrices(r["A"], r["B"], r["C"]).sampled(r["ts"]).incremental()
    lim = Limits.from_bounds(n_p, n_p, m, y_min=-r["y"], y_max=r["y"], u_min=-r["u"], u_max=r["u"])
    t0 = time.perf_counter()
    try:
        neg = negotiate(LocalActuatorPort(act), model, du_bar=r["du"], limits=lim, max_rounds=4,
                        rci=RCIPlanner("auto", r["Q"], r["R"], RCIBudget(), progress=False,
                                       policy_search=not before))

        class _Case:  # what make_mpc reads from a case
            Q, R, horizon, mpc_solver, prune, prune_max_seconds = r["Q"], r["R"], 10, None, "auto", 1.0

        make_mpc(_Case, neg)
        outcome = f"certified ({neg.rci.method}, {neg.rci.C.n_rows} rows)"
    except NegotiationError as exc:
        outcome = f"no contract ({str(exc)[:50]})"
    except RCIError as exc:
        outcome = exc.code
    q.put((outcome, time.perf_counter() - t0, (), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0))


def _random_job_before(n_p: int, m: int, unstable: bool, seed: int, q):
    _random_job(n_p, m, unstable, seed, q, before=True)


def run_child(target, args) -> tuple[str, float, tuple, float]:
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(*args, q))
    t0 = time.perf_counter()
    p.start()
    p.join(HARD_LIMIT_S)
    if p.is_alive():
        p.kill()
        p.join()
        return (f"KILLED after {HARD_LIMIT_S:g} s", time.perf_counter() - t0, (), float("nan"))
    if q.empty():
        return (f"child failed (exit {p.exitcode})", time.perf_counter() - t0, (), float("nan"))
    return q.get()


def verdict(t: float, mb: float) -> str:
    return "ok" if t <= TIME_TARGET_S and (mb != mb or mb <= MEM_TARGET_MB) else "OVER"


def shipped_cases() -> list[tuple[Path, Path]]:
    out = []
    for p in sorted((ROOT / "cases").glob("*.toml")):
        if p.stem.endswith("_actuator"):
            continue
        act = p.with_name(f"{p.stem}_actuator.toml")
        if p.stem == "vehicle_steering":
            act = p.with_name("steering_actuator.toml")
        if act.exists():
            out.append((p, act))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer random systems")
    args = ap.parse_args(argv)
    _pin()
    from controller_node.design.case import load_case

    print(f"Negotiation + C + MPC setup per contract (targets: <= {TIME_TARGET_S:g} s, <= {MEM_TARGET_MB:g} MB "
          "peak RSS of the child; BLAS 1 thread)")
    print(f"  {'case':18} {'contract':>16} {'outcome':44} {'total':>8} {'C':>8} {'MPC':>7} {'RSS MB':>7}")
    for case_p, act_p in shipped_cases():
        case = load_case(case_p)
        for i, du in enumerate(case.du_max_list):
            outcome, t, parts, mb = run_child(_case_job, (str(case_p), str(act_p), i))
            tc = f"{parts[1]:7.3f}s" if parts else "-"
            tm = f"{parts[2]:6.3f}s" if parts else "-"
            dtxt = ",".join(f"{v:.3g}" for v in (np.rad2deg(du) if case.contracts_unit == "deg" else du))
            print(f"  {case.name:18} {dtxt:>16} {outcome[:44]:44} {t:7.2f}s {tc:>8} {tm:>7} {mb:7.0f} "
                  f"{verdict(t, mb)}", flush=True)
    print("\nRandom cascades (incremental state n = n_p + m; actuator 2nd order per input; every state "
          "bounded; auto: exact C within budget, else implicit)")
    print(f"  {'n':>2} {'m':>2} {'plant':8} {'outcome':48} {'time':>8} {'RSS MB':>7}")
    seeds = (0,) if args.quick else (0, 1)
    for n in range(3, 9):
        for m in (1, 2, 3):
            n_p = n - m
            if n_p < 1:
                continue
            for unstable in (False, True):
                for seed in seeds:
                    outcome, t, _, mb = run_child(_random_job, (n_p, m, unstable, 100 * n + 10 * m + seed))
                    print(f"  {n:2d} {m:2d} {'unstable' if unstable else 'stable':8} {outcome[:48]:48} {t:7.2f}s "
                          f"{mb:7.0f} {verdict(t, mb)}", flush=True)
    print("\nLarge random cascades (issue 19: n_p up to 20, m up to 3), beside the method before issue 19 "
          f"(qhull reduction of K at every dimension, the MPC weights' gain only; killed after {HARD_LIMIT_S:g} s)")
    print(f"  {'n_p':>3} {'m':>2} {'plant':8} {'outcome now':34} {'time':>7} {'RSS MB':>6} | "
          f"{'before issue 19':34} {'time':>7} {'RSS MB':>6}")
    sizes = ((10, 2), (14, 2), (20, 3)) if args.quick else ((10, 2), (12, 3), (14, 2), (17, 3), (20, 3))
    for n_p, m in sizes:
        for unstable in (False, True):
            seed = 1000 + 10 * n_p + m + (5 if unstable else 0)
            o1, t1, _, mb1 = run_child(_random_job, (n_p, m, unstable, seed))
            o0, t0, _, mb0 = run_child(_random_job_before, (n_p, m, unstable, seed))
            print(f"  {n_p:3d} {m:2d} {'unstable' if unstable else 'stable':8} {o1[:34]:34} {t1:6.2f}s {mb1:6.0f} | "
                  f"{o0[:34]:34} {t0:6.2f}s {mb0:6.0f}  {verdict(t1, mb1)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
