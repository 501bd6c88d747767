"""``controller-node run``: negotiate with the actuator over Zenoh, build C, run the MPC against the
bench, write ``summary.json`` and the figures. One function per step, in the order they run:

1. :func:`read_case` and :func:`plan_designs`: the case file and the designs to run;
2. :func:`checked_options`: every command-line option checked before anything is opened;
3. :func:`connect`: the actuator found, its ports (one actuator, or several suppliers) and the bench;
4. :func:`stored_or_replaced`: with ``--state-dir``, the stored contract, or a replaced actuator's check;
5. :func:`agree`: the contract of one design (negotiated, or resumed) accepted and the bench bound;
6. :func:`run_design`: the closed loop of one design against the bench, and its record.

Errors end the command with the exit status of their kind (:mod:`.exits`); a run stopped by a lost
actuator or a bench that broke the rules keeps the designs that finished in ``summary.json``.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.casefile import CaseFile, LimitCheck, read_case_file
from protocol.cli import ExitCode, actuator_id, busy_poll_seconds
from protocol.config import ConfigError
from protocol.keys import Keys
from protocol.messages import ErrorSetReply
from protocol.session import make_config, open_session, wait_for_liveliness

from ..core.loop import drive
from ..core.monitor import ContractMonitor
from ..core.negotiation import NegotiationError
from ..design.build import Design, build_controller, negotiate_design
from ..design.case import CaseConfig, from_case_file
from ..design.kinds import DesignKind
from ..design.records import LinkPart, RunRecord, Truth, run_record
from ..design.switching import switching_case
from ..node.bench import ZenohBench
from ..node.composition import ZenohCompositePort, wait_for_suppliers
from ..node.errors import ActuatorLost, ActuatorUnavailable, BenchProtocolError, ContractRefused, RemoteError
from ..node.loop_core import checked_loop_cpu
from ..node.remote import ActuatorWatch, ZenohActuatorPort
from ..node.resume import (StoredComposite, channel_fingerprint, composite_fingerprint, resume, resume_composite,
                           store_composite, stored_composite, stored_contract)
from ..node.substitution import ContractNotShared, load_basis, on_replacement, store_agreed
from ..node.switching import run_switching_zenoh
from .exits import exit_code_for
from .figures import write_figures, write_switching_figures
from .report import print_table, write_summary
from .view import ViewedActuatorPort, ViewedPlantPort, ViewStore, start_view

__all__ = ["cmd_run", "plan_designs", "du_arg", "contract_arg", "loop_id"]

log = logging.getLogger("controller_node")


def du_arg(values, m: int, flag: str, deg: bool) -> np.ndarray:
    """A Delta u_max from the command line: one value for every input, or one per input
    (degrees converted to radians)."""
    if len(values) not in (1, m):
        raise ConfigError(f"{flag}: expected 1 or {m} value(s), one per input, got {len(values)}")
    du = np.broadcast_to(np.array(values, float), (m,)).copy()
    return np.deg2rad(du) if deg else du


def contract_arg(case: CaseConfig, args) -> np.ndarray | None:
    """The Delta u_max of ``--contract`` (command units) or ``--contract-deg`` (degrees, for angle
    commands only), or None if neither is given."""
    m = case.plant.m
    if args.contract is not None:
        return du_arg(args.contract, m, "--contract", False)
    if args.contract_deg is None:
        return None
    if any(u and u.lower() not in ("rad", "radian", "radians") for u in case.plant.input_units):
        raise ConfigError("--contract-deg: degrees are for angle commands; use --contract in the command's unit")
    return du_arg(args.contract_deg, m, "--contract-deg", True)


def plan_designs(case: CaseConfig, args) -> list[tuple[DesignKind, np.ndarray | None]]:
    """The designs to run, in order: (kind, Delta u_max in command units; None for switching)."""
    try:
        kinds = DesignKind.parse_list(args.designs)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    du = contract_arg(case, args)
    du_list = list(case.du_max_list) if du is None else [du]
    plan: list = [(DesignKind.ROBUST, du) for du in du_list] if DesignKind.ROBUST in kinds else []
    if DesignKind.NOMINAL in kinds:
        if case.nominal_du_max is None:
            if kinds == [DesignKind.NOMINAL]:
                raise ConfigError(f"--designs nominal: {case.path} has no [negotiation] nominal_du_max")
        else:
            plan.append((DesignKind.NOMINAL, case.nominal_du_max))
    if DesignKind.ROBUST_INTERSAMPLE in kinds:   # the constraints at every t (docs/math.md)
        plan += [(DesignKind.ROBUST_INTERSAMPLE, du) for du in du_list]
    if DesignKind.SWITCHING in kinds:
        if case.switching is None:
            raise ConfigError(f"--designs switching: {case.path} has no [switching] table (docs/cases.md)")
        plan.append((DesignKind.SWITCHING, None))
    return plan


def loop_id(case: CaseConfig, design: DesignKind, du: np.ndarray) -> str:
    """A loop id: the design, its contract and a clock, as a key chunk of at most 64 characters."""
    return f"{design}-{case.step_unit.tag(du)}-{int(time.time() * 1000) % 10**9}"[:64]


def read_case(args) -> tuple[CaseFile, CaseConfig, list[str]]:
    """The case file, the controller's case and the names of the quantities the bench checks."""
    cf = read_case_file(args.plant)
    return cf, from_case_file(cf), list(LimitCheck.for_case(cf).names)


@dataclass(frozen=True)
class Options:
    """The checked options of one run."""

    keys: Keys
    token_key: str
    busy_poll: float
    loop_cpu: int | None
    out: Path


def checked_options(args, case: CaseConfig, cf: CaseFile, plan) -> Options:
    """Every option checked against the case and the plan before a session opens (ConfigError)."""
    comp = cf.composition          # several suppliers (controller_node.node.composition), or None
    if comp is not None and args.substitution != "refuse":
        raise ConfigError(f"--substitution {args.substitution}: not supported for a composite case (several "
                          "suppliers' contracts); a supplier that no longer holds its part is refused")
    try:
        keys = Keys(args.prefix, actuator_id(args, comp))
        token_key = keys.controller_liveliness(args.controller_id)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.substitution != "refuse" and not args.state_dir:
        raise ConfigError(f"--substitution {args.substitution}: needs --state-dir (the stored contract to check a "
                          "replaced actuator against)")
    if args.state_dir and len(plan) != 1:
        raise ConfigError("--state-dir: a stored contract is one contract; run one design "
                          "(--designs robust --contract X, or --designs nominal)")
    if any(not kind.one_contract for kind, _ in plan) and (args.state_dir or comp is not None):
        raise ConfigError("--designs switching: holds two contracts of one actuator; not with --state-dir or a "
                          "composite case")
    busy_poll = busy_poll_seconds(args)
    try:
        loop_cpu = checked_loop_cpu(args.loop_cpu, busy_poll, "--loop-cpu")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.view_hold and not args.view:
        raise ConfigError("--view-hold: needs --view")
    return Options(keys, token_key, busy_poll, loop_cpu, Path(args.out))


def connect(session, args, case: CaseConfig, cf: CaseFile, opts: Options):
    """Wait for the actuator (every supplier of a composite case) and open its ports and the
    bench's client: (watch, port, bench). ActuatorUnavailable if one does not answer in time."""
    keys = opts.keys
    log.info("waiting up to %g s for the actuator at %s", args.wait, keys.liveliness)
    if not wait_for_liveliness(session, keys.liveliness, args.wait):
        raise ActuatorUnavailable(f"no actuator node answered at {keys.liveliness} within {args.wait:g} s (is "
                                  f"'actuator-node serve' running, with the same --prefix/--id, reachable at "
                                  f"{args.connect or 'the configured endpoints'}?)")
    watch = ActuatorWatch(session, keys)
    comp = cf.composition
    if comp is not None:
        gone = wait_for_suppliers(session, comp, args.prefix, args.wait)
        if gone is not None:
            watch.close()
            raise ActuatorUnavailable(f"no supplier answered at {gone} within {args.wait:g} s (is its "
                                      "'actuator-node serve --id' running and reachable?)")
        port = ZenohCompositePort(session, comp, args.prefix, keys, case.plant.n, args.timeout, args.retries,
                                  args.controller_id, case.plant.input_names)
    else:
        port = ZenohActuatorPort(session, keys, args.timeout, retries=args.retries, controller_id=args.controller_id)
    bench = ZenohBench(session, keys, args.timeout, watch=watch, busy_wait=args.wait, busy_poll=opts.busy_poll,
                       loop_cpu=opts.loop_cpu)
    return watch, port, bench


def stored_or_replaced(args, case: CaseConfig, port, kind: DesignKind, fp: str, events: list,
                       composite: bool = False):
    """With ``--state-dir``: the stored contract to resume (id, reply; for a composite case a
    :class:`~controller_node.node.resume.StoredComposite`), or None to negotiate afresh. A
    contract the actuator (a supplier) does not share is refused (ContractNotShared), unless
    ``--substitution`` checks (and renegotiates) a replaced actuator
    (:func:`controller_node.node.substitution.on_replacement`)."""
    if composite:                  # several suppliers: no substitution (checked_options)
        return stored_composite(port, args.state_dir, fp)
    try:
        return stored_contract(port, args.state_dir, fp)
    except ContractNotShared as exc:
        if args.substitution == "refuse":
            raise
        return on_replacement(case, port, args.state_dir, fp, args.substitution, events, str(exc), kind)


def agree(args, case: CaseConfig, port, bench: ZenohBench, kind: DesignKind, du, stored, fp: str, events: list,
          on_round=None, composite: bool = False):
    """The contract of one design: the stored one resumed (C rebuilt for its terms, accepted again:
    that opens a new session), or Algorithm 1 run and its contract accepted (and stored with
    ``--state-dir``); then the bench is bound to the session. Returns (model, negotiation)."""
    decl = port.declare()
    if isinstance(stored, StoredComposite):
        model, neg = resume_composite(case, kind, port, stored)
        ack = port.accept_replies(stored.replies)
        events.append(f"resumed composite contract {stored.contract_id[:12]} from {args.state_dir}")
        log.info("resumed composite contract %s from %s", stored.contract_id[:12], args.state_dir)
    elif stored is not None:
        cid, content = stored
        reply = ErrorSetReply.model_validate(content)
        # after a substitution C stays the one designed for the agreed terms (design.json)
        model, neg = resume(case, kind, reply, decl, load_basis(args.state_dir, cid, fp))
        ack = port.accept_reply(reply)
        events.append(f"resumed contract {cid[:12]} from {args.state_dir}")
        log.info("resumed contract %s from %s", cid[:12], args.state_dir)
    else:
        model, neg = negotiate_design(case, port, du, kind, decl, on_round=on_round)
        ack = port.accept(neg.contract)
        if args.state_dir and ack.accepted and composite:
            store_composite(args.state_dir, port, neg.contract, kind, neg.rci.method, fp)
        elif args.state_dir and ack.accepted:
            store_agreed(args.state_dir, port.reply_for(neg.contract), neg.contract, decl.dc_gain, port.keys.actuator_id,
                         fp, kind, neg.rci.method)
    if not ack.accepted:
        raise ContractRefused(ack.message)
    bench.bind(args.controller_id, port.session_key)
    return model, neg


def run_design(case: CaseConfig, d: Design, bench: ZenohBench, lid: str, quantity_names, events: list) -> RunRecord:
    """One design's closed loop against the bench, checked by the contract monitor; its record with
    the bench's truth and what the link saw. ActuatorLost and BenchProtocolError stop it."""
    neg, model = d.negotiation, d.model
    mon = ContractMonitor(model.sampled.A_m, model.sampled.B_m, neg.contract.W_x)
    log.info("%s design, du_max %s: C has %d %s (%s); closed loop %s", d.kind,
             np.array2string(neg.contract.du_max, precision=4), neg.rci.C.n_rows,
             "lifted rows" if neg.rci.C.is_lifted else "facets", neg.rci.method, lid)
    trace = drive(d.loop, bench, lid, case.steps, monitor=mon)
    rep = bench.report(lid)
    mp = model.sampled.plant
    trace.with_controller_view(mp.C, mp.D)
    run = run_record(d.kind, neg, d.mpc, d.loop, trace, Truth.from_report(rep.model_dump(), quantity_names), case,
                     d.mpc_setup_seconds)
    run.link = LinkPart(bench.dropped, bench.forged, rep.model_dump(), d.loop.commands_not_applied)
    run.contract_monitor = mon.summary()
    events.extend(f"{lid}: {e}" for e in mon.events + bench.events)
    bench.events.clear()
    events.extend(f"{lid}: t={u['t']:g} s: request {u['requested']} is outside C; tracking the "
                  f"nearest reachable {u['nearest_reachable']}" for u in run.unreachable_requests)
    if mon.breaches:
        log.warning("%s: the actuator breached the contract at %d of %d steps (first at k=%d)", lid,
                    mon.breaches, mon.checks, mon.first_breach_k)
    return run


def cmd_run(args) -> int:
    """``controller-node run`` (the module docstring); returns the exit status."""
    cf, case, quantity_names = read_case(args)
    plan = plan_designs(case, args)
    opts = checked_options(args, case, cf, plan)
    opts.out.mkdir(parents=True, exist_ok=True)
    view = None
    if args.view:                  # the live view (controller_node.cli.view): the controller's side only
        view = start_view(ViewStore(case), args.view)
        print(f"live view: {view.url}", flush=True)
    session = open_session(make_config(args.zenoh_config, args.listen, args.connect))
    runs: list[RunRecord] = []
    events: list[str] = []
    if view is not None:
        view.store.attach_events(events)
    watch = port = None
    status = ExitCode.OK
    t_neg = 0.0

    def summary(complete: bool) -> dict:
        return write_summary(opts.out / "summary.json", case.name, "zenoh", runs,
                             {"negotiation_seconds_total": t_neg, "events": events, "aborted": status != 0,
                              "error_set_round_trip_median": float(np.median(port.round_trips))
                              if port is not None and port.round_trips else None}, complete=complete)

    try:
        token = session.liveliness().declare_token(opts.token_key)
        watch, port, bench = connect(session, args, case, cf, opts)
        on_round = None
        if view is not None:
            port = ViewedActuatorPort(port, view.store)
            bench = ViewedPlantPort(bench, view.store, case.plant.m)
            on_round = port.on_round
            view.store.status("negotiating")
        fp = channel_fingerprint(case) if cf.composition is None else composite_fingerprint(case, cf.composition)
        composite = cf.composition is not None
        stored = stored_or_replaced(args, case, port, plan[0][0], fp, events, composite) if args.state_dir else None
        for kind, du in plan:
            if kind is DesignKind.SWITCHING:        # two contracts, switched during the loop
                sw_name = loop_id(case, kind, case.switching.du_slow)
                live = {} if view is None else {
                    "on_design": lambda sd: view.store.begin_switching(sw_name, sd, switching_case(case)),
                    "on_switch": lambda sw: view.store.switched(sw_name, sw)}
                try:
                    run = run_switching_zenoh(case, port, bench, args.controller_id, quantity_names, events, sw_name,
                                              **live)
                except (ActuatorLost, BenchProtocolError) as exc:
                    print(f"controller-node: error: {exc}", file=sys.stderr)
                    status = exit_code_for(exc)
                    break
                runs.append(run)
                t_neg += run.switching.switching_build_seconds
                summary(complete=False)
                continue
            t0 = time.perf_counter()
            model, neg = agree(args, case, port, bench, kind, du, stored, fp, events, on_round, composite)
            t_neg += time.perf_counter() - t0
            d = build_controller(case, model, neg, kind)
            lid = loop_id(case, kind, neg.contract.du_max)
            if view is not None:
                view.store.begin_design(lid, kind, d, case)
            try:
                runs.append(run_design(case, d, bench, lid, quantity_names, events))
            except ActuatorLost as exc:
                # stop commanding; record what happened; the bench (if alive) holds the last command
                events.append(f"{lid}: {exc} after {len(d.loop.records)} commands; stopped commanding")
                events.extend(watch.events)
                print(f"controller-node: error: {exc}; stopped commanding after {len(d.loop.records)} steps",
                      file=sys.stderr)
                status = exit_code_for(exc)
                break
            except BenchProtocolError as exc:
                events.append(f"{lid}: {exc} after {len(d.loop.records)} commands")
                events.extend(bench.events)
                print(f"controller-node: error: {exc}", file=sys.stderr)
                status = exit_code_for(exc)
                break
            summary(complete=False)   # a run stopped half-way keeps its finished contracts
        bench.close()
        if runs:
            write_figures(opts.out, runs, case)
            write_switching_figures(opts.out, runs, case)
        doc = summary(complete=status == ExitCode.OK)
        if runs:
            print_table(doc)
        print(f"wrote {opts.out}/summary.json" + (" and the figures" if runs else ""))
        token.undeclare()
        return status
    except (ActuatorUnavailable, RemoteError, NegotiationError) as exc:
        print(f"controller-node: error: {exc}", file=sys.stderr)
        status = exit_code_for(exc)
        return status
    finally:
        if watch is not None:
            watch.close()
        session.close()
        if view is not None:
            view.store.status("run ended" if status == 0 else f"stopped (exit status {int(status)})")
            if args.view_hold > 0:
                print(f"live view: serving {view.url} for {args.view_hold:g} s more", flush=True)
            view.close(args.view_hold)
