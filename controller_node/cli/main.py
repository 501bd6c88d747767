"""controller-node: the plant controller's command line (``run``, ``rci``, ``select``).

Bad input gives a one-line error naming the field and exit status 2; every exit status is a
:class:`protocol.cli.ExitCode`, and which failure ends with which is :mod:`.exits`.
"""

from __future__ import annotations

import argparse
import logging
import sys

from protocol.cli import OneLineParser as _Parser
from protocol.cli import add_busy_poll_arg, add_zenoh_args, number_arg, run_command

from .rci import cmd_rci
from .run import cmd_run
from .select import add_parser as add_select_parser
from .select import cmd_select

__all__ = ["build_parser", "main"]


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
                         "the case ([negotiation] du_max or du_max_deg) and the nominal comparison, build C, run the MPC "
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
                     help="keep the agreed contract in DIR/contract.json (a composite case: every supplier's in "
                          "DIR/composite.json); on restart resume it if the actuator (every supplier) holds the "
                          "same one, refuse loudly if not (one design only)")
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
    add_select_parser(sub)   # controller-node select (several suppliers: docs/selection.md)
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


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    verbose = args.verbose
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    # progress lines of the long work (negotiation rounds, RCI sets) by default; every RCI
    # iteration with -v
    logging.getLogger("controller_node").setLevel(logging.DEBUG if verbose else logging.INFO)
    command = {"select": cmd_select, "rci": cmd_rci, "run": cmd_run}[args.command]
    return int(run_command("controller-node", lambda: command(args)))


if __name__ == "__main__":
    sys.exit(main())
