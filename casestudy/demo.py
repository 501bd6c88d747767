"""``make demo``: the whole case study as two OS processes talking over Zenoh on 127.0.0.1.

Starts ``actuator-node serve`` (private actuator model, bench) and ``controller-node run``
(negotiation, C, MPC) in peer mode with explicit loopback endpoints and multicast scouting off,
waits for the controller to finish all five robust contracts and the nominal comparison, stops
the actuator cleanly (SIGTERM), and prints a short table. Results go to --out (default results/).
With --view 127.0.0.1:PORT (``make demo VIEW=1``) the bench runs on the wall clock and the
controller serves its live view (controller_node.view) there, printing the address.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def start_node(cmd: list[str], env=None, timeout: float = 30.0, name: str = "actuator-node",
               cpus=None) -> subprocess.Popen:
    """Start a node process; returns it once it prints its "serving" line. ``cpus``: the CPUs it
    may run on (as ``taskset -c``; Linux), e.g. to keep it off a controller's ``--loop-cpu``."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env or _env())
    if cpus is not None:
        # at once, before the node starts any thread (they inherit it); the threads are checked below
        os.sched_setaffinity(proc.pid, cpus)
    ready = threading.Event()

    def pump():
        for line in proc.stdout:
            if "serving" in line:
                ready.set()

    threading.Thread(target=pump, daemon=True).start()
    if not ready.wait(timeout):
        proc.kill()
        err = proc.stderr.read() if proc.stderr else ""
        raise RuntimeError(f"{name} did not start within {timeout:g} s: {err.strip()[-500:]}")
    if cpus is not None:
        for tid in os.listdir(f"/proc/{proc.pid}/task"):
            try:
                os.sched_setaffinity(int(tid), cpus)
            except ProcessLookupError:       # a thread that has just ended
                pass
    return proc


def start_actuator(port: int, actuator: Path, case: Path, extra=(), env=None, timeout: float = 30.0, cpus=None):
    """Start ``actuator-node serve`` on tcp/127.0.0.1:port; returns the process once it serves
    (on ``cpus`` only, if given: :func:`start_node`)."""
    cmd = [sys.executable, "-m", "actuator_node", "serve", "--actuator", str(actuator), "--bench-case", str(case),
           "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING", *extra]
    return start_node(cmd, env, timeout, cpus=cpus)


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGTERM, wait, SIGKILL if it does not stop; returns the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


#: with --view: seconds the page stays up after the run (make demo VIEW=1)
VIEW_HOLD = 30.0


def run_controller(cmd: list[str], env: dict, timeout: float, view: str | None = None,
                   hold: float = VIEW_HOLD) -> subprocess.CompletedProcess:
    """``controller-node run`` as a process; with ``view`` (127.0.0.1:PORT) it serves the live
    view and its "live view: URL" lines are printed as they come (the rest of stdout, and stderr,
    are returned as with ``capture_output``)."""
    if not view:
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    cmd = [*cmd, "--view", view, "--view-hold", f"{hold:g}"]
    import tempfile

    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=err, text=True)
        lines = []
        timer = threading.Timer(timeout, proc.kill)
        timer.start()
        try:
            for line in proc.stdout:
                lines.append(line)
                if line.startswith("live view:"):
                    print(f"demo: {line.strip()}", flush=True)
            proc.wait()
        finally:
            timer.cancel()
        err.seek(0)
        return subprocess.CompletedProcess(cmd, proc.returncode, "".join(lines), err.read())


def _has_switching(case: Path) -> bool:
    from protocol.casefile import read_case_file

    return read_case_file(case).switching is not None


def print_short_table(doc: dict) -> None:
    """contract, size of C, reachable range of the first reference, violations, max ratio."""
    runs = doc["runs"]
    if not runs:
        return
    ref = next(iter(runs[0]["reachable_setpoints"]))
    unit = runs[0]["reachable_setpoints"][ref].get("unit") or ""
    key = "holdable_setpoints" if runs[0].get("targets") == "holdable" else "reachable_setpoints"
    head = f"{ref} {key.split('_')[0]}" + (f" [{unit}]" if unit else "")
    print(f"\n{'contract':>26} {'C':>12} {head:>24} {'violations':>10} {'max ratio':>9}")
    for r in runs:
        du = f"{r['du_max_deg']:.1f} deg" if r.get("du_max_deg") is not None else \
            ", ".join(f"{v:g}" for v in r["du_max"])
        if r.get("contracts"):   # the switching design: its two contracts
            du = "/".join((f"{np.rad2deg(c['du_max'][0]):.1f}" if r.get("du_max_deg") is not None
                           else ", ".join(f"{v:g}" for v in c["du_max"])) for c in r["contracts"]) + \
                (" deg" if r.get("du_max_deg") is not None else "")
        size = f"{r['rci_facets']} facets" if r.get("rci_method", "exact") == "exact" else f"{r['rci_facets']} rows (i)"
        rs = r[key][ref]
        rng = "-" if rs["min"] is None or rs["max"] is None else f"[{rs['min']:.4g}, {rs['max']:.4g}]"
        ratio = r["max_constraint_ratio"]
        print(f"{r['design'] + ' ' + du:>26} {size:>12} {rng:>24} {r['violations']:10d} "
              f"{(f'{ratio:9.4f}' if ratio < 100 else f'{ratio:9.2g}')}")


def switching_line(r: dict) -> str:
    """One line on the switching run: switch instants, and its response beside the fixed contracts'."""
    sw = ", ".join(f"{s['from']}->{s['to']} at {s['t']:g} s" for s in r["switches"]) or "none"
    first = r["response"][0] if r["response"] else None
    parts = []
    for c in r["compared"]:
        rt = c["response"][0]["response_time"] if c["response"] else None
        parts.append(f"{c['role']} alone {'never' if rt is None else f'{rt:.1f} s'}")
    mine = "never" if first is None or first["response_time"] is None else f"{first['response_time']:.1f} s"
    req = "" if first is None else f" to {first['requested']:g}"
    return (f"\nswitching: switches {sw}; {r['violations']} violations; response{req}: {mine} "
            f"({', '.join(parts)}); fig6_switching.png")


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
    from casestudy.reproduce import resolve_case
    from protocol.config import ConfigError

    try:
        args.case, args.actuator = resolve_case(args.case, args.actuator)
    except ConfigError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    if args.actuator is None:      # a composite case: one file per supplier (casestudy.composition)
        from casestudy.composition import run_demo

        return run_demo(args.case, args.out, args.realtime, view=args.view, hold=args.view_hold)
    t0 = time.perf_counter()
    a_port, c_port = free_port(), free_port()
    print(f"demo: actuator-node on tcp/127.0.0.1:{a_port}, controller-node on tcp/127.0.0.1:{c_port}", flush=True)
    act = start_actuator(a_port, args.actuator, args.case, extra=["--realtime"] if args.realtime else ())
    try:
        cmd = [sys.executable, "-m", "controller_node", "run", "--plant", str(args.case),
               "--connect", f"tcp/127.0.0.1:{a_port}", "--listen", f"tcp/127.0.0.1:{c_port}",
               "--out", str(args.out), "--wait", "30"]
        if _has_switching(args.case):   # the case's switching design runs too (issue 9)
            cmd += ["--designs", "robust,nominal,switching"]
        ctl = run_controller(cmd, _env(), 1800 if args.view else 300, args.view, args.view_hold)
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
    return 0 if a_status == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
