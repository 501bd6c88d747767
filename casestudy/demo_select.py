"""``make demo-select``: selection among three steering suppliers, as four OS processes over Zenoh.

Starts three ``actuator-node serve`` processes on 127.0.0.1 with different ``--id`` and actuator
models of different quality (cases/steering_actuator.toml, cases/suppliers/steering_fast.toml,
cases/suppliers/steering_slow.toml), runs ``controller-node select`` connected to all three, and
stops them. The controller discovers them by liveliness, negotiates with each (the largest Delta U
within DeltaUbar = 2 degree that keeps yaw rates of +-0.2 rad/s in C), ranks them and agrees the
contract of the best. The ranking is printed; selection.json goes to --out (default results/).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from casestudy.processes import ROOT, free_port, node_env, start_actuator, stop

CASE = ROOT / "cases" / "vehicle_steering.toml"
SUPPLIERS = (("steering", ROOT / "cases" / "steering_actuator.toml"),
             ("steering-fast", ROOT / "cases" / "suppliers" / "steering_fast.toml"),
             ("steering-slow", ROOT / "cases" / "suppliers" / "steering_slow.toml"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m casestudy.demo_select", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results"), help="output folder (default: results)")
    ap.add_argument("select_args", nargs="*", help="more flags for controller-node select (after --)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    procs, ports = [], []
    try:
        for aid, model in SUPPLIERS:
            port = free_port()
            procs.append(start_actuator(port, model, CASE, extra=["--id", aid]))
            ports.append(port)
            print(f"demo-select: actuator-node --id {aid} ({model.relative_to(ROOT)}) on tcp/127.0.0.1:{port}",
                  flush=True)
        cmd = [sys.executable, "-m", "controller_node", "select", "--plant", str(CASE), "--out", str(args.out),
               "--listen", f"tcp/127.0.0.1:{free_port()}", "--expect", *(a for a, _ in SUPPLIERS),
               "--contract-deg", "2", "--require-setpoint", "0.2", *args.select_args]
        for p in ports:
            cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
        ctl = subprocess.run(cmd, env=node_env(), capture_output=True, text=True, timeout=120)
    finally:
        status = [stop(p) for p in procs]
    sys.stdout.write(ctl.stdout)
    if ctl.returncode != 0:
        sys.stderr.write(ctl.stderr)
        print(f"demo-select: controller-node select failed with status {ctl.returncode}", file=sys.stderr)
        return ctl.returncode
    print(f"\ndemo-select: results in {args.out}/selection.json, actuators stopped (status "
          f"{', '.join(map(str, status))}), {time.perf_counter() - t0:.1f} s")
    return 0 if all(s == 0 for s in status) else 1


if __name__ == "__main__":
    sys.exit(main())
