"""``controller-node select``: the command line of the selection among several suppliers
(:mod:`controller_node.node.selection`), the ranking table and ``selection.json`` (docs/selection.md)."""

from __future__ import annotations

import difflib
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from protocol.casefile import read_case_file
from protocol.cli import ExitCode, add_zenoh_args, number_arg
from protocol.config import ConfigError
from protocol.keys import Keys, check_id
from protocol.session import make_config, open_session

from ..design.case import from_case_file
from ..design.kinds import DesignKind
from ..design.metrics import EXACT_VOLUME_MAX_DIM, MC_SAMPLES, RESPONSE_LEVEL
from ..node.resume import channel_fingerprint
from ..node.selection import (
    DEFAULT_WEIGHTS,
    SELECTION_SCHEMA,
    SelectionResult,
    check_weights,
    discover,
    select,
)
from ..node.substitution import store_agreed
from .run import contract_arg

__all__ = ["add_parser", "cmd_select", "selection_doc", "print_ranking"]

log = logging.getLogger("controller_node")


def selection_doc(res: SelectionResult, case, prefix: str, controller_id: str, discovered: list[str]) -> dict:
    """The content of ``selection.json`` (docs/selection.md)."""
    return {
        "schema": SELECTION_SCHEMA, "case": case.name, "prefix": prefix, "controller_id": controller_id,
        "du_bar": res.du_bar.tolist(), "ts": float(case.ts),
        "criteria": {
            "order": ["reachable", "volume", "response"],
            "weights": {"reachable": res.weights[0], "volume": res.weights[1], "response": res.weights[2]},
            "setpoints": res.setpoints,
            "reachable": ("width max - min of each referenced signal over the equilibria "
                          + ("in C" if res.setpoints == "reachable" else "held robustly (x_e in C ~ W_x)")
                          + " (metrics.<setpoints>_setpoints), / best, averaged"),
            "volume": f"(vol / best vol) ** (1/dim); exact (qhull) up to {EXACT_VOLUME_MAX_DIM} dims, else Monte "
                      f"Carlo ({MC_SAMPLES} samples)",
            "response": f"best / this: time to {RESPONSE_LEVEL:.0%} of a step of the first reference to "
                        f"response_step, nominal closed loop on the plant model",
        },
        "require_setpoint": res.require, "response_step": res.step, "discovered": discovered, "missing": res.missing, "notes": res.notes,
        "candidates": [c.doc() for c in res.ordered()],
        "chosen": None if res.chosen is None else res.chosen.actuator_id,
    }


def print_ranking(res: SelectionResult, case, file=None) -> None:
    file = file or sys.stdout
    first = case.references[0].name
    unit = case.unit(first) or ""
    head = f"{first} {res.setpoints}" + (f" [{unit}]" if unit else "")
    print(f"\n{'rank':>4} {'actuator':<16} {'score':>6} {'Delta U':>10} {head:>28} "
          f"{'vol C':>9} {'t90 [s]':>7}  note", file=file)
    for c in res.ordered():
        if c.status != "ranked":
            print(f"{'-':>4} {c.actuator_id:<16} {'':>6} {'':>10} {'':>28} {'':>9} {'':>7}  skipped: {c.reason}",
                  file=file)
            continue
        m = c.metrics
        rs = m[f"{res.setpoints}_setpoints"][first]
        rng = "-" if rs["min"] is None or rs["max"] is None else f"[{rs['min']:.4g}, {rs['max']:.4g}]"
        du = c.contract["du_max"]
        du_s = case.step_unit.text(du, fmt_deg=".3g")
        vol = "-" if m.get("volume") is None else f"{m['volume']:.4g}"
        t = m.get("response_time")
        t_s = "-" if t is None else f"{t:.2f}"
        note = "CHOSEN" if c is res.chosen else ""
        shown = [n for n in c.notes if not n.startswith("contract declined")]   # in selection.json
        if shown:
            note = (note + "; " if note else "") + "; ".join(shown)
        print(f"{c.rank:>4} {c.actuator_id:<16} {c.score if c.score is not None else 0:6.3f} {du_s:>10} {rng:>28} "
              f"{vol:>9} {t_s:>7}  {note}", file=file)
    for n in res.notes:
        print(f"note: {n}", file=file)


# --- command line -------------------------------------------------------------------------------

def add_parser(sub) -> None:
    """The ``select`` subcommand of controller-node."""
    s = sub.add_parser(
        "select", help="discover every actuator on the network, negotiate with each, rank them, write selection.json",
        description="Find every actuator under <prefix>/actuator/* (liveliness), skip those that do not offer the "
        "case's kind of input (with the reason), run Algorithm 1 with each for the same DeltaUbar, rank the "
        "contracts by reachable setpoints, volume of C and response time (docs/selection.md), agree the contract "
        "of the best one and decline the others. Prints the ranking, writes OUT/selection.json. Exit status: 0 "
        "one chosen, 2 bad input, 3 no actuator found, 4 none acceptable (or none agreed its contract).")
    s.add_argument("--plant", required=True, metavar="CASE.toml", help="the controller's case file")
    s.add_argument("--out", default="results", help="output folder for selection.json (default: results)")
    s.add_argument("--wait", type=number_arg(), default=10.0,
                   help="seconds to look for actuators (default 10): until --expect are all seen, or the set "
                        "is stable for --settle seconds")
    s.add_argument("--settle", type=number_arg(positive=False), default=1.0,
                   help="seconds without a new actuator after which discovery ends (default 1)")
    s.add_argument("--expect", nargs="+", metavar="ID", default=(),
                   help="actuator ids to wait for; a missing one is reported, with the closest id seen")
    s.add_argument("--only", nargs="+", metavar="ID", help="negotiate only with these of the discovered ids")
    s.add_argument("--timeout", type=number_arg(), default=2.0, help="seconds to wait for each reply (default 2)")
    s.add_argument("--retries", type=int, default=1, help="retries of a query without reply (default 1)")
    s.add_argument("--controller-id", default="controller", help="this controller's id (default: controller)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--contract", nargs="+", type=number_arg(), metavar="DU",
                   help="DeltaUbar in command units (one value or one per input); default: the middle entry of "
                        "the case's [negotiation] list")
    g.add_argument("--contract-deg", nargs="+", type=number_arg(), metavar="DEG", help="the same in degrees")
    s.add_argument("--weights", nargs=3, type=number_arg(positive=False), metavar=("R", "V", "T"),
                   default=list(DEFAULT_WEIGHTS),
                   help="weights of reachable setpoints, volume of C, response time (default 0.5 0.25 0.25)")
    s.add_argument("--step", type=float, default=None,
                   help="setpoint of the first reference for the response time (default: 0.8 x the smallest "
                        "reachable maximum among the candidates)")
    s.add_argument("--setpoints", choices=["reachable", "holdable"],
                   help="the setpoints criterion: equilibria in C (reachable), or those the loop holds robustly "
                        "(holdable: x_e in C ~ W_x, where the MPC can settle); default: what the case's "
                        "[reference] targets says (in_C: reachable)")
    s.add_argument("--require-setpoint", type=float, metavar="S",
                   help="negotiate, by bisection, the largest Delta U within DeltaUbar that keeps the first "
                        "reference's equilibria in [-S, S] inside C (a plant state only); default: the paper's "
                        "decreasing sequence until C is non-empty")
    s.add_argument("--dc-gain", nargs="+", type=float, metavar="K",
                   help="require this declared dc gain, one per input (1 = the command is the plant input); "
                        "default: any declared gain")
    s.add_argument("--no-accept", action="store_true", help="rank only: agree no contract, decline none")
    s.add_argument("--state-dir", metavar="DIR",
                   help="keep the chosen contract in DIR/contract.json, so that 'controller-node run --id CHOSEN "
                        "--state-dir DIR' resumes it")

    add_zenoh_args(s)


def _default_du(case) -> np.ndarray:
    lst = list(case.du_max_list)
    if not lst:
        raise ConfigError(f"{case.path}: no [negotiation] contracts; give --contract")
    return np.asarray(lst[(len(lst) - 1) // 2], float)


def cmd_select(args) -> int:
    cf = read_case_file(args.plant)
    if cf.composition is not None:
        raise ConfigError(f"{args.plant}: a composite case (several suppliers on separate inputs) is not a "
                          "selection among suppliers of one input; select is for a case with one supplier")
    case = from_case_file(cf)
    m = case.plant.m
    du = contract_arg(case, args)
    if du is None:
        du = _default_du(case)
    if args.retries < 0:
        raise ConfigError(f"--retries: must be >= 0, got {args.retries}")
    gain = None
    if args.dc_gain is not None:
        if len(args.dc_gain) not in (1, m) or not all(math.isfinite(k) and k != 0 for k in args.dc_gain):
            raise ConfigError(f"--dc-gain: expected {'one' if m == 1 else f'1 or {m}'} finite nonzero value(s), "
                              f"got {args.dc_gain}")
        gain = np.broadcast_to(np.array(args.dc_gain, float), (m,)).copy()
    check_weights(args.weights)
    if args.require_setpoint is not None:      # checked before the network is touched
        if not (math.isfinite(args.require_setpoint) and args.require_setpoint > 0):
            raise ConfigError(f"--require-setpoint: must be a finite number > 0, got {args.require_setpoint}")
        if case.references[0].kind != "state":
            raise ConfigError(f"--require-setpoint: the first reference {case.references[0].name!r} is an output; "
                              "the negotiation's equilibrium test takes a plant state")
    if args.step is not None and not (math.isfinite(args.step) and args.step != 0):
        raise ConfigError(f"--step: must be a finite nonzero number, got {args.step}")
    try:
        Keys(args.prefix, "x")
        token_key = Keys(args.prefix).controller_liveliness(args.controller_id)
        for i in list(args.expect) + list(args.only or []):
            check_id(i, "--expect/--only id")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    session = open_session(make_config(args.zenoh_config, args.listen, args.connect))
    t0 = time.perf_counter()
    try:
        token = session.liveliness().declare_token(token_key)
        log.info("select: looking for actuators under %s/actuator/* for up to %g s", args.prefix, args.wait)
        found = discover(session, args.prefix, args.wait, args.settle, tuple(args.expect))
        missing = []
        for e in args.expect:
            if e not in found:
                close = difflib.get_close_matches(e, found, n=1)
                missing.append(e)
                print(f"controller-node: warning: expected actuator {e!r} not found"
                      + (f" (did you mean {close[0]!r}?)" if close else ""), file=sys.stderr)
        ids = found
        if args.only:
            for e in args.only:
                if e not in found:
                    close = difflib.get_close_matches(e, found, n=1)
                    print(f"controller-node: warning: --only {e!r}: no such actuator on the network"
                          + (f" (did you mean {close[0]!r}?)" if close else ""), file=sys.stderr)
            ids = [i for i in found if i in set(args.only)]
        log.info("select: found %d actuator(s): %s", len(found), ", ".join(found) or "none")
        res = select(session, case, args.prefix, ids, du, timeout=args.timeout, retries=args.retries,
                     controller_id=args.controller_id, weights=args.weights, step=args.step, dc_gain=gain,
                     accept=not args.no_accept, missing=missing, require_setpoint=args.require_setpoint,
                     setpoints=args.setpoints)
        doc = selection_doc(res, case, args.prefix, args.controller_id, found)
        doc["seconds"] = time.perf_counter() - t0
        if args.state_dir and res.chosen is not None and res.chosen.accepted:
            ch = res.chosen
            store_agreed(args.state_dir, ch.port.reply_for(ch.neg.contract), ch.neg.contract,
                         ch.model.sampled.plant.input_gain, ch.actuator_id, channel_fingerprint(case),
                         DesignKind.ROBUST, ch.neg.rci.method)
            doc["state_dir"] = str(args.state_dir)
        (out / "selection.json").write_text(json.dumps(doc, indent=1))
        if not ids:
            where = f"{args.prefix}/actuator/*"
            print(f"controller-node: error: no actuator found under {where} within {args.wait:g} s (are the "
                  f"'actuator-node serve' processes running with --prefix {args.prefix}, reachable at "
                  f"{args.connect or 'the configured endpoints'}?); wrote {out}/selection.json", file=sys.stderr)
            return ExitCode.NO_ACTUATOR
        print_ranking(res, case)
        if res.chosen is None:
            print(f"controller-node: error: none of the {len(ids)} actuator(s) gave an acceptable contract that it "
                  f"agreed; wrote {out}/selection.json", file=sys.stderr)
            return ExitCode.NEGOTIATION
        print(f"chose {res.chosen.actuator_id}" + ("" if args.no_accept else " (contract agreed)")
              + f"; wrote {out}/selection.json")
        token.undeclare()
        return ExitCode.OK
    finally:
        session.close()
