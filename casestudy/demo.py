"""``make demo``: the whole case study as two OS processes talking over Zenoh on 127.0.0.1.

Starts ``actuator-node serve`` (private actuator model, bench) and ``controller-node run``
(negotiation, C, MPC) in peer mode with explicit loopback endpoints and multicast scouting off,
waits for the controller to finish all five robust contracts and the nominal comparison, stops
the actuator cleanly (SIGTERM), and prints a short table. Results go to --out (default results/).
With --view 127.0.0.1:PORT (``make demo VIEW=1``) the bench runs on the wall clock and the
controller serves its live view (controller_node.cli.view) there, printing the address.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from protocol.casefile import read_case_file
from protocol.cli import ExitCode
from protocol.config import ConfigError

from .cases import resolve_case
from .composition import run_demo
from .processes import ROOT, VIEW_HOLD, free_port, node_env, run_controller, start_actuator, stop
from .tables import print_short_table, switching_line

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m casestudy.demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results"), help="output folder (default: results)")
    ap.add_argument("--case", default=str(ROOT / "cases" / "vehicle_steering.toml"),
                    help="the OEM's case file, or a shipped case's name (e.g. maglev); default: the vehicle case")
    ap.add_argument("--actuator", type=Path, default=None,
                    help="the supplier's file (default: cases/<name>_actuator.toml beside the case)")
    ap.add_argument("--realtime", action="store_true", help="bench on the wall clock (default: lockstep)")
    ap.add_argument("--view", metavar="127.0.0.1:PORT",
                    help="serve the controller's live view at http://127.0.0.1:PORT/ (PORT 0: any free port) and "
                         "run the bench on the wall clock (--realtime); make demo VIEW=1")
    ap.add_argument("--view-hold", type=float, default=VIEW_HOLD, metavar="SECONDS",
                    help=f"with --view: keep the page up this long after the run (default {VIEW_HOLD:g})")
    args = ap.parse_args(argv)
    if args.view:
        args.realtime = True       # the live view shows the loop at the wall-clock T_s
    try:
        args.case, args.actuator = resolve_case(args.case, args.actuator)
    except ConfigError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    if args.actuator is None:      # a composite case: one file per supplier (casestudy.composition)
        return run_demo(args.case, args.out, args.realtime, view=args.view, hold=args.view_hold)
    t0 = time.perf_counter()
    a_port, c_port = free_port(), free_port()
    print(f"demo: actuator-node on tcp/127.0.0.1:{a_port}, controller-node on tcp/127.0.0.1:{c_port}", flush=True)
    act = start_actuator(a_port, args.actuator, args.case, extra=["--realtime"] if args.realtime else ())
    try:
        cmd = [sys.executable, "-m", "controller_node", "run", "--plant", str(args.case),
               "--connect", f"tcp/127.0.0.1:{a_port}", "--listen", f"tcp/127.0.0.1:{c_port}",
               "--out", str(args.out), "--wait", "30"]
        if read_case_file(args.case).switching is not None:   # the case's switching design runs too
            cmd += ["--designs", "robust,nominal,switching"]
        ctl = run_controller(cmd, node_env(), 1800 if args.view else 300, args.view, args.view_hold)
    finally:
        a_status = stop(act)
    if ctl.returncode != 0:
        sys.stderr.write(ctl.stderr)
        print(f"demo: controller-node failed with status {ctl.returncode}", file=sys.stderr)
        return ctl.returncode
    doc = json.loads((args.out / "summary.json").read_text())
    print_short_table(doc)
    for r in doc["runs"]:
        if r["design"] == "switching":
            print(switching_line(r))
    print(f"\ndemo: transport {doc['transport']}, results in {args.out}/, actuator stopped (status {a_status}), "
          f"{time.perf_counter() - t0:.1f} s")
    return ExitCode.OK if a_status == 0 else ExitCode.FAILED


if __name__ == "__main__":
    sys.exit(main())
