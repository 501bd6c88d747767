"""Composite cases (several suppliers, ``[composition]``) as processes for ``make demo``: one
``actuator-node serve`` per supplier (declaration, error sets, contract), one ``actuator-node
bench`` (the true plant and every true actuator) and ``controller-node run``, all on 127.0.0.1.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from protocol.cli import ExitCode
from protocol.keys import DEFAULT_ACTUATOR_ID

from .cases import composition_of, supplier_files
from .processes import free_port, node_env, run_controller, start_node, stop
from .tables import print_short_table

__all__ = ["start_composite", "run_demo"]


def start_composite(case_path, env: dict, ports: dict[str, int], bench_port: int, extra=(),
                    bench_extra=(), state_dir=None) -> tuple[list[subprocess.Popen], list[str]]:
    """One ``actuator-node serve`` per supplier (on ``ports[id]``) and the ``actuator-node bench``
    (on ``bench_port``, connected to every supplier: it asks them about contracts). With
    ``state_dir`` each supplier keeps its contracts in ``state_dir/<its id>``. Returns the
    processes (stop them all) and the endpoints a controller connects to."""
    comp = composition_of(case_path)
    files = supplier_files(case_path, comp)
    procs: list[subprocess.Popen] = []
    eps = []
    try:
        for s in comp.suppliers:
            ep = f"tcp/127.0.0.1:{ports[s.id]}"
            own = [] if state_dir is None else ["--state-dir", str(Path(state_dir) / s.id)]
            procs.append(start_node([sys.executable, "-m", "actuator_node", "serve", "--actuator", str(files[s.id]),
                                     "--id", s.id, "--listen", ep, "--log-level", "WARNING", *own, *extra], env,
                                    name=f"actuator-node serve --id {s.id}"))
            eps.append(ep)
        bench = [sys.executable, "-m", "actuator_node", "bench", "--bench-case", str(case_path),
                 "--listen", f"tcp/127.0.0.1:{bench_port}", "--log-level", "WARNING", *bench_extra]
        for s in comp.suppliers:
            bench += ["--bench-actuator", f"{s.id}={files[s.id]}"]
        for ep in eps:
            bench += ["--connect", ep]
        procs.append(start_node(bench, env, name="actuator-node bench"))
    except Exception:
        for p in procs:
            p.kill()
        raise
    return procs, eps + [f"tcp/127.0.0.1:{bench_port}"]


def run_demo(case_path, out: Path, realtime: bool = False, view: str | None = None, hold: float = 30.0) -> int:
    """``make demo CASE=<composite case>``: the supplier nodes, the bench and the controller as
    processes; prints the short table. Returns the exit status."""
    t0 = time.perf_counter()
    comp = composition_of(case_path)
    env = node_env()
    ports = {s.id: free_port() for s in comp.suppliers}
    b_port, c_port = free_port(), free_port()
    print("demo: " + ", ".join(f"supplier {sid} on tcp/127.0.0.1:{p}" for sid, p in ports.items())
          + f", bench {comp.bench or DEFAULT_ACTUATOR_ID} on tcp/127.0.0.1:{b_port}, controller-node on tcp/127.0.0.1:{c_port}",
          flush=True)
    extra = ["--realtime"] if realtime else []
    procs, eps = start_composite(case_path, env, ports, b_port, bench_extra=extra)
    try:
        cmd = [sys.executable, "-m", "controller_node", "run", "--plant", str(case_path),
               "--listen", f"tcp/127.0.0.1:{c_port}", "--out", str(out), "--wait", "30"]
        for ep in eps:
            cmd += ["--connect", ep]
        ctl = run_controller(cmd, env, 1800 if view else 600, view, hold)
    finally:
        statuses = [stop(p) for p in procs]
    if ctl.returncode != 0:
        sys.stderr.write(ctl.stderr)
        print(f"demo: controller-node failed with status {ctl.returncode}", file=sys.stderr)
        return ctl.returncode
    doc = json.loads((Path(out) / "summary.json").read_text())
    print_short_table(doc)
    print(f"\ndemo: transport {doc['transport']}, {len(comp.suppliers)} suppliers "
          f"({', '.join(s.id for s in comp.suppliers)}) and the bench, results in {out}/, nodes stopped "
          f"(status {', '.join(map(str, statuses))}), {time.perf_counter() - t0:.1f} s")
    return ExitCode.OK if not any(statuses) else ExitCode.FAILED
