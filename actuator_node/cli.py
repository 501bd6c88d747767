"""actuator-node: the actuator supplier's command line.

    actuator-node error-sets --actuator ACT.toml --plant PLANT.toml --ts 0.3 --du-max 0.005

prints the error sets W_x, W_u (half-widths of boxes, Section III-A) as JSON, with the truncation
horizon of the sums and, when the actuator file declares one, its dc gain (W_u is then in the
command's unit). Bad input gives a one-line error naming the field and exit status 2. Every
command runs with BLAS pinned to one thread (protocol.cli.run_command).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np

from protocol.cli import ExitCode, add_busy_poll_arg, number_arg, run_command
from protocol.cli import OneLineParser as _Parser
from protocol.cli import add_zenoh_args as _add_zenoh_args
from protocol.config import ConfigError

from .core.error_sets import error_sets
from .core.errors import ModelError, RequestError, SettingError
from .files import load_actuator
from .node.composite import bench_main
from .node.service import serve_main
from .sim.bench import load_plant_truth

__all__ = ["build_parser", "main", "cmd_error_sets"]

#: the core's errors that are the user's input, reported as one line with exit status 2
BAD_INPUT = (ModelError, RequestError, SettingError)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="actuator-node", description="The actuator side of cascade-contract: the private "
                 "actuator model, its error sets, and (with 'serve') the Zenoh service and bench.")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    e = sub.add_parser("error-sets", help="print W_x, W_u for a Delta U box as JSON",
                       description="Error sets W_x, W_u of Section III-A for Delta U = {|du_j| <= du_max_j}: "
                       "exact l1 norm of the error impulse response plus a rigorous tail bound, and the "
                       "paper's looser M_s + M_c form (W_x_paper); 'horizon' is the number of terms summed, "
                       "'dc_gain' (only if declared) the actuator's diagonal dc gain K_a.")
    e.add_argument("--actuator", required=True, metavar="ACT.toml",
                   help="actuator model: [actuator] A, B, C, optional D (nested lists), u_min, u_max, optional "
                        "dc_gain (diagonal K_a, one nonzero entry per input; default unit gain), description, source")
    e.add_argument("--plant", required=True, metavar="PLANT.toml",
                   help="plant: [plant] A, B, C, D, continuous time (only A and B are used: the input channel)")
    e.add_argument("--ts", required=True, type=number_arg(), help="sampling period T_s in seconds (> 0)")
    e.add_argument("--du-max", required=True, nargs="+", type=number_arg(), metavar="DU",
                   help="one bound per actuator input, > 0, in the command's unit (radians for an angle)")
    e.set_defaults(log_level="WARNING")
    s = sub.add_parser("serve", help="serve declarations, error sets and the bench over Zenoh",
                       description="Run the actuator node: a liveliness token, queryables for the declaration, "
                       "the error sets and the contract, and (with --bench-case) the simulated actuator and plant. "
                       "Stops cleanly on SIGINT or SIGTERM.")
    s.add_argument("--actuator", required=True, metavar="ACT.toml", help="the private actuator model")
    add_zenoh_args(s)
    s.add_argument("--bench-case", metavar="CASE.toml",
                   help="run the bench: true plant, T_s and limits from this case file ([plant], [constraints], "
                        "[controller].ts); without it only the contract queryables are served")
    s.add_argument("--realtime", action="store_true",
                   help="bench advances on the wall clock every T_s (default: lockstep, one period per command)")
    s.add_argument("--substeps", type=int, default=30, help="bench fine-grid points per period (default 30)")
    s.add_argument("--state-dir", metavar="DIR",
                   help="keep the agreed contracts in DIR (contract.json, contract-<controller>.json; atomic "
                        "writes); a restart resumes those computed from the same model and settings")
    s.add_argument("--on-breach", choices=["reject", "clamp"], default="reject",
                   help="a command outside U_a or stepping beyond the agreed Delta U is rejected (the last "
                        "command is held) or clamped into the contract (default: reject)")
    s.add_argument("--round-digits", type=int, metavar="N",
                   help="disclosure control: declare every error bound rounded UP and U_a rounded INWARD to N "
                        "significant digits (the declared sets stay valid); W_x_paper is then left out "
                        "(default: exact answers; see docs/protocol.md)")
    s.add_argument("--menu", metavar="MENU.toml",
                   help="disclosure control: answer only these (T_s, Delta U) pairs, listed in the declaration: "
                        "[[offer]] tables with ts = seconds and du_max = [one per input] (default: any)")
    s.add_argument("--bench-actuator", metavar="ACT.toml",
                   help="simulate this actuator on the bench instead of the declared one (fault tests: a "
                        "slower actuator than declared breaches the contract)")
    add_busy_poll_arg(s, "the owner's next command")
    b = sub.add_parser("bench", help="run the bench of a composite plant (true plant and every supplier's actuator)",
                       description="The physical world of a plant whose inputs are driven by several suppliers' "
                       "actuators ([composition] of the case file): the true plant and every true actuator, over "
                       "Zenoh under its own id. Each supplier runs 'actuator-node serve' without --bench-case. A "
                       "controller's session is opened by a composite acceptance that every supplier confirms. "
                       "Stops cleanly on SIGINT or SIGTERM.")
    b.add_argument("--bench-case", required=True, metavar="CASE.toml",
                   help="the composite case: [plant], [constraints], [controller].ts and [composition]")
    b.add_argument("--bench-actuator", action="append", required=True, metavar="ID=ACT.toml",
                   help="the true actuator of supplier ID (repeatable: one per supplier of [composition])")
    add_zenoh_args(b)
    b.set_defaults(id=None)   # the bench's id: --id, else composition.bench of the case
    b.add_argument("--realtime", action="store_true", help="bench advances on the wall clock every T_s")
    b.add_argument("--substeps", type=int, default=30, help="bench fine-grid points per period (default 30)")
    b.add_argument("--on-breach", choices=["reject", "clamp"], default="reject",
                   help="a command outside U_a or stepping beyond the agreed Delta U of its channel is rejected "
                        "(the last command is held) or clamped (default: reject)")
    add_busy_poll_arg(b, "the owner's next command")
    return ap


def add_zenoh_args(p) -> None:
    """The Zenoh options both nodes share, and the log level."""
    _add_zenoh_args(p)
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="logging level (default INFO)")


def cmd_error_sets(args) -> int:
    """``actuator-node error-sets`` (the module docstring); returns the exit status."""
    act = load_actuator(args.actuator)
    plant = load_plant_truth(args.plant)
    if plant.B.shape[1] != act.m:
        raise ConfigError(f"{args.plant}: plant.B has {plant.B.shape[1]} input(s) but the actuator has {act.m}")
    if len(args.du_max) != act.m:
        raise ConfigError(f"--du-max: expected {act.m} value(s), one per actuator input, got {len(args.du_max)}")
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below instead
            e = error_sets(act, plant.A, plant.B, args.ts, args.du_max)
    except np.linalg.LinAlgError as exc:
        raise ConfigError(f"--ts: numerical failure computing the error sets for ts = {args.ts:g} ({exc})") from None
    if not all(np.all(np.isfinite(v)) for v in (e.W_x, e.W_u, e.W_x_paper, e.W_u_paper)):
        raise ConfigError("--du-max/--ts: the error sets overflow (not finite); use smaller values")
    doc = {
        "du_max": e.du_max.tolist(),
        "ts": e.ts,
        "W_x": e.W_x.tolist(),
        "W_u": e.W_u.tolist(),
        "W_x_paper": e.W_x_paper.tolist(),
        "W_u_paper": e.W_u_paper.tolist(),
        "horizon": e.horizon,
        "tail_bound": e.tail_bound,
    }
    if act.dc_gain is not None:
        doc["dc_gain"] = act.dc_gain.tolist()
    print(json.dumps(doc, indent=2))
    return ExitCode.OK


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s: %(message)s")

    def body() -> int:
        if args.command != "error-sets" and args.substeps < 1:
            raise ConfigError(f"--substeps: must be >= 1, got {args.substeps}")
        command = {"error-sets": cmd_error_sets, "bench": bench_main, "serve": serve_main}[args.command]
        return command(args)

    return int(run_command("actuator-node", body, BAD_INPUT))


if __name__ == "__main__":
    sys.exit(main())
