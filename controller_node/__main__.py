"""controller-node: the plant controller's command line.

    controller-node rci --case CASE.toml --du-max-deg 0.3 --wx 0.0178 0.0240 --wu 0.0041

builds the maximal RCI set C for a contract whose error sets the actuator supplier declared, and
prints it as JSON. Bad input gives a one-line error naming the field and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys

import numpy as np

from protocol.cli import (
    OneLineParser as _Parser, add_busy_poll_arg, add_zenoh_args, busy_poll_seconds, number_arg, run_command,
)
from protocol.config import ConfigError



def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="controller-node", description="The controller side of cascade-contract: plant model, "
                 "negotiation (Algorithm 1), robust control invariant set, MPC.")
    ap.add_argument("-v", "--verbose", action="store_true", help="also a line per RCI iteration")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("rci", help="build the maximal RCI set C for given error sets, print JSON",
                       description="Maximal robust control invariant set C of the incremental model (17) "
                       "for Delta U and the declared W_x, W_u (omit --wx/--wu for the nominal design).")
    r.add_argument("--case", required=True, metavar="CASE.toml", help="case file: [plant], [constraints], [controller]")
    g = r.add_mutually_exclusive_group(required=True)
    g.add_argument("--du-max", nargs="+", type=number_arg(), metavar="DU",
                   help="Delta u_max per input, in the command's unit (one value, or one per input)")
    g.add_argument("--du-max-deg", nargs="+", type=number_arg(), metavar="DEG",
                   help="Delta u_max per input, degrees (angle commands)")
    r.add_argument("--ua-min", nargs="+", type=float, metavar="U",
                   help="the actuator's declared range U_a, lower ends (default: U_p only); with --ua-max this "
                        "builds the same C as 'run', which intersects U_p with U_a")
    r.add_argument("--ua-max", nargs="+", type=float, metavar="U", help="the actuator's declared U_a, upper ends")
    r.add_argument("--dc-gain", nargs="+", type=float, metavar="K",
                   help="the actuator's declared dc gain, one per input (default: unit gain)")
    r.add_argument("--method", choices=["auto", "exact", "implicit"],
                   help="exact maximal C, implicit inner approximation, or auto (default: the case's "
                        "[controller] rci_method, else auto)")
    r.add_argument("--wx", nargs="+", type=number_arg(positive=False), metavar="W",
                   help="half-widths of W_x, one per plant state (default: zeros)")
    r.add_argument("--wu", nargs="+", type=number_arg(positive=False), metavar="W",
                   help="half-widths of W_u, one per input (default: zeros)")
    run = sub.add_parser("run", help="negotiate with the actuator over Zenoh, build C, run the MPC against the bench",
                         description="Wait for the actuator node, run Algorithm 1 over Zenoh for every contract of "
                         "the case ([negotiation] du_max_deg) and the nominal comparison, build C, run the MPC "
                         "against the bench, and write summary.json and Figs. 2-5. Exit status: 0 done, 2 bad "
                         "input, 3 actuator absent or not answering, 4 negotiation failed or refused (or the two "
                         "sides hold different contracts, or the bench refused this controller's session), 5 "
                         "actuator lost during a closed loop, 6 the bench broke the state sequence rules.")
    run.add_argument("--plant", required=True, metavar="CASE.toml",
                     help="the controller's case file: [plant], [constraints], [controller], [negotiation], [reference]")
    run.add_argument("--out", default="results", help="output folder (default: results)")
    run.add_argument("--wait", type=number_arg(), default=30.0,
                     help="seconds to wait for the actuator's liveliness token, and for the bench while another "
                          "controller's loop holds it (default 30)")
    run.add_argument("--timeout", type=number_arg(), default=5.0,
                     help="seconds to wait for each reply or plant state (default 5)")
    run.add_argument("--controller-id", default="controller", help="this controller's id (default: controller)")
    run.add_argument("--designs", default="robust,nominal",
                     help="comma-separated: robust (every contract of the case), nominal, robust-intersample "
                          "(the robust design with the constraints at every t, not only at the sampling "
                          "instants), switching (the case's [switching] design, docs/math.md) "
                          "(default: robust,nominal)")
    cg = run.add_mutually_exclusive_group()
    cg.add_argument("--contract", nargs="+", type=number_arg(), metavar="DU",
                    help="run one robust contract at this Delta u_max (command units, one value or one per "
                         "input) instead of the case's list")
    cg.add_argument("--contract-deg", nargs="+", type=number_arg(), metavar="DEG",
                    help="the same in degrees (angle commands)")
    run.add_argument("--retries", type=int, default=3,
                     help="retries of a query without reply, with exponential backoff (default 3)")
    run.add_argument("--state-dir", metavar="DIR",
                     help="keep the agreed contract in DIR/contract.json; on restart resume it if the actuator "
                          "holds the same one, refuse loudly if not (one design only)")
    run.add_argument("--substitution", choices=["refuse", "check", "renegotiate"], default="refuse",
                     help="with --state-dir, when the actuator does not hold the stored contract (it was replaced "
                          "or lost its state): refuse (default, exit 4); check whether its error sets for the "
                          "agreed Delta U lie inside the agreed ones and its U_a contains the agreed U, then keep "
                          "the contract and C, else refuse (exit 7); renegotiate: the same check, else negotiate "
                          "a new contract (docs/selection.md, 'Substitution')")
    run.add_argument("--view", metavar="127.0.0.1:PORT",
                     help="serve the live view (negotiation rounds, a section of C with the state, the outputs "
                          "against their limits, the events) at http://127.0.0.1:PORT/, JSON at /api/state; "
                          "PORT 0: any free port; loopback only (README, 'Live view')")
    run.add_argument("--view-hold", type=number_arg(positive=False), default=0.0, metavar="SECONDS",
                     help="with --view: keep serving the page this long after the run ends (default 0)")
    add_zenoh_args(run)
    add_busy_poll_arg(run, "the bench's next plant state")
    run.add_argument("--loop-cpu", type=_cpu_arg, metavar="N",
                     help="while a lockstep loop runs, give its polling thread CPU N alone (this process's other "
                          "threads are moved off it) and let it spin without yielding; keep other busy processes "
                          "off CPU N too (e.g. taskset -c 1 actuator-node serve ...). Linux, two CPUs or more, "
                          "--busy-poll-ms > 0 (docs/latency.md, 'A CPU for the loop')")
    from .selection_cli import add_parser as _add_select

    _add_select(sub)   # controller-node select (several suppliers: docs/selection.md)
    return ap


def _cpu_arg(s: str) -> int:
    """An argparse ``type``: a CPU number (an integer >= 0)."""
    try:
        cpu = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a CPU number: {s!r}") from None
    if cpu < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {s}")
    return cpu


EXIT_NO_ACTUATOR = 3
EXIT_NEGOTIATION = 4
EXIT_ACTUATOR_LOST = 5
EXIT_BENCH_PROTOCOL = 6


def _channel_fingerprint(case) -> str:
    """What a stored contract's W_x, W_u depend on, on the controller's side: the plant channel
    (A_p, B_p) and T_s sent in every error-set request."""
    from protocol.contract_store import fingerprint

    return fingerprint(A_p=np.asarray(case.plant.A, float).tolist(), B_p=np.asarray(case.plant.B, float).tolist(),
                       ts=float(case.ts))


def _stored_contract_matches(port, state_dir, fp=None):
    """Restart logic: (contract record, None) to resume, (None, None) to negotiate afresh,
    or (None, message) to refuse because the two sides hold different contracts (or the stored
    one was negotiated for another plant channel than the case's: fingerprint ``fp``)."""
    from protocol.contract_store import ContractMismatch, clean_temp, load_contract

    from .remote import RemoteError

    clean_temp(state_dir)
    try:
        stored = load_contract(state_dir, fp)
    except ContractMismatch as exc:
        return None, (f"{exc} (the case's plant (A_p, B_p) or T_s changed since it was negotiated); remove it "
                      "to renegotiate")
    if stored is None:
        return None, None
    cid, content = stored
    try:
        held = port.current_contract()
    except RemoteError as exc:
        return None, (f"this controller stored contract {cid[:12]} in {state_dir}, but the actuator holds none "
                      f"({exc}); remove {state_dir}/contract.json to renegotiate")
    if held != cid:
        return None, (f"this controller stored contract {cid[:12]} in {state_dir}, but the actuator holds "
                      f"{held[:12]}; refusing to run on a contract the other side does not share "
                      f"(remove {state_dir}/contract.json to renegotiate)")
    return (cid, content), None


def _du_arg(values, m: int, flag: str, deg: bool) -> np.ndarray:
    if len(values) not in (1, m):
        raise ConfigError(f"{flag}: expected 1 or {m} value(s), one per input, got {len(values)}")
    du = np.broadcast_to(np.array(values, float), (m,)).copy()
    return np.deg2rad(du) if deg else du


def _plan(case, args) -> list[tuple[str, np.ndarray]]:
    """The designs to run: (kind, Delta u_max in command units)."""
    designs = [d.strip() for d in args.designs.split(",") if d.strip()]
    switching = "switching" in designs
    designs = [d for d in designs if d != "switching"]
    if (not designs and not switching) or any(d not in ("robust", "nominal", "robust-intersample") for d in designs):
        raise ConfigError(f"--designs: expected robust, nominal, robust-intersample and/or switching, got "
                          f"{args.designs!r}")
    m = case.plant.m
    if args.contract is not None:
        du_list = [_du_arg(args.contract, m, "--contract", False)]
    elif args.contract_deg is not None:
        if any(u and u.lower() not in ("rad", "radian", "radians") for u in case.plant.input_units):
            raise ConfigError("--contract-deg: degrees are for angle commands; use --contract in the command's unit")
        du_list = [_du_arg(args.contract_deg, m, "--contract-deg", True)]
    else:
        du_list = list(case.du_max_list)
    plan = [("robust", du) for du in du_list] if "robust" in designs else []
    if "nominal" in designs:
        if case.nominal_du_max is None:
            if designs == ["nominal"]:
                raise ConfigError(f"--designs nominal: {case.path} has no [negotiation] nominal_du_max")
        else:
            plan.append(("nominal", case.nominal_du_max))
    if "robust-intersample" in designs:   # the constraints at every t (docs/math.md)
        plan += [("robust-intersample", du) for du in du_list]
    if switching:
        if case.switching is None:
            raise ConfigError(f"--designs switching: {case.path} has no [switching] table (docs/cases.md)")
        plan.append(("switching", None))
    return plan


def _loop_id(case, design: str, du: np.ndarray) -> str:
    import time

    if case.contracts_unit == "deg":
        tag = f"{int(round(np.rad2deg(du[0]) * 1000))}mdeg"
    else:
        tag = "-".join(f"{v:.4g}".replace(".", "p").replace("-", "m").replace("+", "") for v in du)
    return f"{design}-{tag}-{int(time.time() * 1000) % 10**9}"[:64]


def _resume(case, port, design, rep, decl, basis=None):
    """A stored contract as a NegotiationResult, with a certified C (refused otherwise). With a
    ``basis`` (controller_node.substitution: the terms C was designed for, kept through a
    substitution), C is built for its W_x, W_u and U; the contract keeps the reply's sets."""
    import time

    from .constraints import constraint_set
    from .design import model_for, rci_for
    from .negotiation import Attempt, Contract, NegotiationError, NegotiationResult

    t0 = time.perf_counter()
    model = model_for(case, decl)
    lim = case.limits(decl.dc_gain, (decl.u_min, decl.u_max))
    W_x, W_u = np.array(rep.W_x), np.array(rep.W_u)
    du = np.array(rep.du_max)
    wx, wu = (W_x, W_u) if design == "robust" else (None, None)
    if basis is not None:
        lim = case.limits(decl.dc_gain, (basis.u_lo, basis.u_hi))
        wx, wu = (basis.W_x, basis.W_u) if design == "robust" else (None, None)
    cs = constraint_set(model, lim, du, wx, wu)
    rci = rci_for(case, progress=False)(cs)
    if rci.empty:
        raise NegotiationError("the stored contract no longer gives a non-empty C")
    if not rci.certified:
        raise NegotiationError(f"the stored contract's C is not certified (margin {rci.margin:.3g}); refusing it")
    contract = Contract(du, rep.ts, lim.u_lo, lim.u_hi, W_x, W_u,
                        None if rep.W_x_paper is None else np.array(rep.W_x_paper))
    neg = NegotiationResult(contract, cs, rci, (Attempt(du, W_x, W_u, True, "resumed", rci.C.n_rows,
                                                        rci.seconds, 0.0),), time.perf_counter() - t0)
    return model, neg


def cmd_run(args) -> int:
    import time
    from pathlib import Path

    from protocol import ErrorSetReply, Keys
    from protocol.casefile import LimitCheck, read_case_file
    from protocol.session import make_config, open_session, wait_for_liveliness

    from .case import from_case_file
    from .design import build_controller, negotiate_design
    from .loop import drive
    from .monitor import ContractMonitor
    from .negotiation import NegotiationError
    from .remote import (ActuatorLost, ActuatorUnavailable, ActuatorWatch, BenchProtocolError, RemoteError,
                         ZenohActuatorPort, ZenohBench)
    from .report import controller_view, print_table, run_record, write_figures, write_summary

    log = logging.getLogger("controller_node")
    cf = read_case_file(args.plant)
    case = from_case_file(cf)
    quantity_names = list(LimitCheck.for_case(cf).names)
    plan = _plan(case, args)
    comp = cf.composition          # several suppliers (controller_node.composition), or None
    if comp is not None and args.id == "steering" and comp.bench:
        args.id = comp.bench       # the default --id of a composite case: its bench, composition.bench
    if comp is not None and args.state_dir:
        raise ConfigError("--state-dir: not supported for a composite case (several suppliers' contracts)")
    try:
        keys = Keys(args.prefix, args.id)
        token_key = keys.controller_liveliness(args.controller_id)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.substitution != "refuse" and not args.state_dir:
        raise ConfigError(f"--substitution {args.substitution}: needs --state-dir (the stored contract to check a "
                          "replaced actuator against)")
    if args.state_dir and len(plan) != 1:
        raise ConfigError("--state-dir: a stored contract is one contract; run one design "
                          "(--designs robust --contract X, or --designs nominal)")
    if any(d == "switching" for d, _ in plan) and (args.state_dir or comp is not None):
        raise ConfigError("--designs switching: holds two contracts of one actuator; not with --state-dir or a "
                          "composite case")
    busy_poll = busy_poll_seconds(args)
    from .loop_core import checked_loop_cpu

    try:
        loop_cpu = checked_loop_cpu(args.loop_cpu, busy_poll, "--loop-cpu")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    view = None
    if args.view:                  # the live view (controller_node.view): the controller's side only
        from .view import ViewStore, start_view

        view = start_view(ViewStore(case), args.view)
        print(f"live view: {view.url}", flush=True)
    elif args.view_hold:
        raise ConfigError("--view-hold: needs --view")
    cfg = make_config(args.zenoh_config, args.listen, args.connect)
    session = open_session(cfg)
    runs, events = [], []
    if view is not None:
        view.store.attach_events(events)
    watch = None
    status = 0
    t_neg = 0.0
    port = None

    def summary(complete: bool):
        return write_summary(out / "summary.json", case.name, "zenoh", runs,
                             {"negotiation_seconds_total": t_neg, "events": events, "aborted": status != 0,
                              "error_set_round_trip_median": float(np.median(port.round_trips))
                              if port is not None and port.round_trips else None}, complete=complete)

    try:
        token = session.liveliness().declare_token(token_key)
        log.info("waiting up to %g s for the actuator at %s", args.wait, keys.liveliness)
        if not wait_for_liveliness(session, keys.liveliness, args.wait):
            print(f"controller-node: error: no actuator node answered at {keys.liveliness} within {args.wait:g} s "
                  f"(is 'actuator-node serve' running, with the same --prefix/--id, reachable at "
                  f"{args.connect or 'the configured endpoints'}?)", file=sys.stderr)
            return EXIT_NO_ACTUATOR
        watch = ActuatorWatch(session, keys)
        if comp is not None:
            from .composition import ZenohCompositePort, wait_for_suppliers

            gone = wait_for_suppliers(session, comp, args.prefix, args.wait)
            if gone is not None:
                print(f"controller-node: error: no supplier answered at {gone} within {args.wait:g} s (is its "
                      "'actuator-node serve --id' running and reachable?)", file=sys.stderr)
                return EXIT_NO_ACTUATOR
            port = ZenohCompositePort(session, comp, args.prefix, keys, case.plant.n, args.timeout, args.retries,
                                      args.controller_id, case.plant.input_names)
        else:
            port = ZenohActuatorPort(session, keys, args.timeout, retries=args.retries,
                                     controller_id=args.controller_id)
        bench = ZenohBench(session, keys, args.timeout, watch=watch, busy_wait=args.wait,
                           busy_poll=busy_poll, loop_cpu=loop_cpu)
        if view is not None:
            from .view import ViewedActuatorPort, ViewedPlantPort

            port = ViewedActuatorPort(port, view.store)
            bench = ViewedPlantPort(bench, view.store, case.plant.m)
            view.store.status("negotiating")
        resumed = None
        fp = _channel_fingerprint(case)
        if args.state_dir:
            resumed, refusal = _stored_contract_matches(port, args.state_dir, fp)
            refused_status = EXIT_NEGOTIATION
            if refusal and args.substitution != "refuse":   # a replaced actuator (controller_node.substitution)
                from .substitution import on_replacement

                resumed, refusal, refused_status = on_replacement(case, port, args.state_dir, fp, args.substitution,
                                                                  events, refusal)
            if refusal:
                print(f"controller-node: error: {refusal}", file=sys.stderr)
                return refused_status
        for design, du in plan:
            if design == "switching":        # issue 9: two contracts, switched during the loop
                from .switch_loop import run_switching_zenoh, switching_case

                sw_name = _loop_id(case, "switching", case.switching.du_slow)
                live = {} if view is None else {
                    "on_design": lambda sd: view.store.begin_switching(sw_name, sd, switching_case(case)),
                    "on_switch": lambda sw: view.store.switched(sw_name, sw)}
                run, failure = run_switching_zenoh(case, port, bench, args.controller_id, quantity_names, events,
                                                   sw_name, **live)
                status = {None: 0, "actuator_lost": EXIT_ACTUATOR_LOST, "bench_protocol": EXIT_BENCH_PROTOCOL}[failure]
                if run is not None:
                    runs.append(run)
                    t_neg += run["switching_build_seconds"]
                    summary(complete=False)
                if status:
                    break
                continue
            t0 = time.perf_counter()
            decl = port.declare()
            if resumed is not None:
                cid, content = resumed
                stored = ErrorSetReply.model_validate(content)
                from .substitution import load_basis

                # after a substitution C stays the one designed for the agreed terms (design.json)
                model, neg = _resume(case, port, design, stored, decl, load_basis(args.state_dir, cid, fp))
                ack = port.accept_reply(stored)      # the same contract again: it opens a new session
                events.append(f"resumed contract {cid[:12]} from {args.state_dir}")
                log.info("resumed contract %s from %s", cid[:12], args.state_dir)
            else:
                model, neg = negotiate_design(case, port, du, design, decl)
                ack = port.accept(neg.contract)
                if args.state_dir and ack.accepted:
                    from .substitution import store_agreed

                    store_agreed(args.state_dir, port.reply_for(neg.contract), neg.contract, decl.dc_gain, args.id, fp)
            if not ack.accepted:
                raise RemoteError("REFUSED", ack.message)
            bench.bind(args.controller_id, port.session_key)
            t_neg += time.perf_counter() - t0
            d = build_controller(case, model, neg, design)
            mon = ContractMonitor(model.sampled.A_m, model.sampled.B_m, neg.contract.W_x)
            loop_id = _loop_id(case, design, neg.contract.du_max)
            if view is not None:
                view.store.begin_design(loop_id, design, d, case)
            log.info("%s design, du_max %s: C has %d %s (%s); closed loop %s", design,
                     np.array2string(neg.contract.du_max, precision=4), neg.rci.C.n_rows,
                     "facets" if neg.rci.method == "exact" else "lifted rows", neg.rci.method, loop_id)
            try:
                trace = drive(d.loop, bench, loop_id, case.steps, monitor=mon)
            except ActuatorLost as exc:
                # stop commanding; record what happened; the bench (if alive) holds the last command
                events.append(f"{loop_id}: {exc} after {len(d.loop.records)} commands; stopped commanding")
                events.extend(watch.events)
                print(f"controller-node: error: {exc}; stopped commanding after {len(d.loop.records)} steps",
                      file=sys.stderr)
                status = EXIT_ACTUATOR_LOST
                break
            except BenchProtocolError as exc:
                events.append(f"{loop_id}: {exc} after {len(d.loop.records)} commands")
                events.extend(bench.events)
                print(f"controller-node: error: {exc}", file=sys.stderr)
                status = EXIT_BENCH_PROTOCOL
                break
            rep_b = bench.report(loop_id)
            mp = model.sampled.plant
            trace.update(controller_view(trace, mp.C, mp.D))
            truth = rep_b.model_dump()
            if len(quantity_names) == len(truth["max_ratio_by_quantity"]):
                truth["names"] = quantity_names
            run = run_record(design, neg, d.mpc, d.loop, trace, truth, case, d.mpc_setup_seconds)
            run.update({"stale_states_dropped": bench.dropped, "forged_states_dropped": bench.forged,
                        "bench_foreign_commands": rep_b.foreign_commands,
                        "bench_deadline_misses": rep_b.deadline_misses,
                        "bench_stale_commands": rep_b.stale_commands,
                        "bench_missing_commands": rep_b.missing_commands,
                        "bench_contract_breaches": rep_b.contract_breaches,
                        "commands_not_applied": d.loop.commands_not_applied,
                        "contract_monitor": mon.summary(),
                        "loop_latency_median": rep_b.latency_median, "loop_latency_p99": rep_b.latency_p99})
            events.extend(f"{loop_id}: {e}" for e in mon.events + bench.events)
            bench.events.clear()
            events.extend(f"{loop_id}: t={u['t']:g} s: request {u['requested']} is outside C; tracking the "
                          f"nearest reachable {u['nearest_reachable']}" for u in run["unreachable_requests"])
            if mon.breaches:
                log.warning("%s: the actuator breached the contract at %d of %d steps (first at k=%d)", loop_id,
                            mon.breaches, mon.checks, mon.first_breach_k)
            runs.append(run)
            summary(complete=False)   # a run stopped half-way keeps its finished contracts
        bench.close()
        if runs:
            write_figures(out, runs, case)
            from .switch_figure import write_switching_figures

            write_switching_figures(out, runs, case)
        doc = summary(complete=status == 0)
        if runs:
            print_table(doc)
        print(f"wrote {out}/summary.json" + (" and the figures" if runs else ""))
        token.undeclare()
        return status
    except ActuatorUnavailable as exc:
        print(f"controller-node: error: {exc}", file=sys.stderr)
        return EXIT_NO_ACTUATOR
    except (RemoteError, NegotiationError) as exc:
        print(f"controller-node: error: {exc}", file=sys.stderr)
        return EXIT_NEGOTIATION
    finally:
        if watch is not None:
            watch.close()
        session.close()
        if view is not None:
            view.store.status("run ended" if status == 0 else f"stopped (exit status {status})")
            if args.view_hold > 0:
                print(f"live view: serving {view.url} for {args.view_hold:g} s more", flush=True)
            view.close(args.view_hold)


def cmd_rci(args) -> int:
    from .case import load_case
    from .constraints import NoRoomError, constraint_set
    from .design import rci_for, signal_widths
    from .invariance import RCIError
    from .negotiation import Declaration
    from .target import TargetCalculator, TargetError

    case = load_case(args.case)
    n_p, m = case.plant.n, case.plant.m

    def vec(v, name, k, default=None):
        if v is None:
            return default
        if len(v) != k:
            raise ConfigError(f"{name}: expected {k} value(s), got {len(v)}")
        return np.array(v, float)

    if args.du_max is not None:
        du = _du_arg(args.du_max, m, "--du-max", False)
    else:
        if any(u and u.lower() not in ("rad", "radian", "radians") for u in case.plant.input_units):
            raise ConfigError("--du-max-deg: degrees are for angle commands; use --du-max in the command's unit")
        du = _du_arg(args.du_max_deg, m, "--du-max-deg", True)
    wx = vec(args.wx, "--wx", n_p, np.zeros(n_p))
    wu = vec(args.wu, "--wu", m, np.zeros(m))
    gain = vec(args.dc_gain, "--dc-gain", m)
    if gain is not None and np.any(gain == 0):
        raise ConfigError("--dc-gain: every entry must be nonzero")
    if (args.ua_min is None) != (args.ua_max is None):
        raise ConfigError("--ua-min and --ua-max: give both (the actuator's declared range U_a) or neither")
    ua_lo, ua_hi = vec(args.ua_min, "--ua-min", m), vec(args.ua_max, "--ua-max", m)
    if ua_lo is not None and np.any(ua_lo >= ua_hi):
        raise ConfigError("--ua-min: must be < --ua-max in every entry")
    from dataclasses import replace

    if args.method:
        case = replace(case, rci_method=args.method)
    from .design import model_for

    model = model_for(case, Declaration(ua_lo, ua_hi, gain))
    lim = case.limits(gain, None if ua_lo is None else (ua_lo, ua_hi))
    try:
        cs = constraint_set(model, lim, du, wx, wu)
        res = rci_for(case, progress=args.verbose)(cs)
    except NoRoomError as exc:
        raise ConfigError(f"--wu: {exc}") from None
    except ValueError as exc:
        if isinstance(exc, RCIError):
            print(json.dumps({"outcome": exc.code.lower(), "certified": False, "message": str(exc)}, indent=1))
            return EXIT_NEGOTIATION
        raise ConfigError(str(exc)) from None
    method = getattr(res, "method", "exact")
    doc = {"outcome": "empty" if res.empty else "certified", "rci_method": method, "note": getattr(res, "note", ""),
           "empty": res.empty, "certified": bool(res.certified), "iterations": res.iterations,
           # JSON has no infinity: the margin of an empty set (-inf) is written as null
           "margin": res.margin if math.isfinite(res.margin) else None, "seconds": res.seconds,
           "state": list(case.plant.state_names) + [f"v_{u}" for u in case.plant.input_names]}
    if method != "implicit":
        doc["facets"] = res.C.n_rows
    if not res.empty:
        try:
            tc = TargetCalculator(model, res.C, case.references, case.weights, signal_widths(case))
        except TargetError as exc:
            raise ConfigError(f"{args.case}: {exc}") from None
        doc["reachable_setpoints"] = {s.name: {"min": _num(lo), "max": _num(hi)}
                                      for s, (lo, hi) in zip(case.references, tc.reachable_ranges())}
        first = case.references[0]
        doc["max_equilibrium"] = doc["reachable_setpoints"][first.name]["max"]
        if method == "implicit":
            A_x, A_z, b = res.C.lifted()
            doc["rows"] = int(b.size)
            doc.update({"A_x": A_x.tolist(), "A_z": A_z.tolist(), "b": b.tolist()})
        else:
            doc["A"] = res.C.A.tolist()
            doc["b"] = res.C.b.tolist()
    print(json.dumps(doc, indent=1))
    return 0


def _num(x):
    return float(x) if math.isfinite(x) else None


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    verbose = getattr(args, "verbose", False)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    # progress lines of the long work (negotiation rounds, RCI sets) by default; every RCI
    # iteration with -v
    logging.getLogger("controller_node").setLevel(logging.DEBUG if verbose else logging.INFO)
    if args.command == "select":
        from .selection_cli import cmd_select

        return run_command("controller-node", lambda: cmd_select(args))
    return run_command("controller-node", lambda: cmd_rci(args) if args.command == "rci" else cmd_run(args))


if __name__ == "__main__":
    sys.exit(main())
