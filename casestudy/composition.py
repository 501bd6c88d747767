"""Composite cases (several suppliers, ``[composition]``): where their files are, the in-process
parts for ``make reproduce``, and the processes of ``make demo``.

A composite case ``cases/NAME.toml`` has one supplier file per supplier id beside it,
``NAME_<id>_actuator.toml`` (the supplier's private model). ``make demo CASE=NAME`` starts one
``actuator-node serve`` per supplier (declaration, error sets, contract), one ``actuator-node
bench`` (the true plant and every true actuator) and ``controller-node run``, all on 127.0.0.1.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from casestudy.demo import start_node
from protocol.casefile import read_case_file
from protocol.composition import Composition
from protocol.config import ConfigError

__all__ = ["composition_of", "supplier_files", "local_parts", "start_composite"]


def composition_of(case_path) -> Composition | None:
    """The case's [composition] (None for a plant with one actuator)."""
    return read_case_file(case_path).composition


def supplier_files(case_path, composition: Composition | None = None) -> dict[str, Path]:
    """Each supplier's file, ``<case stem>_<id>_actuator.toml`` beside the case; a ConfigError
    naming the first one missing."""
    p = Path(case_path)
    comp = composition or composition_of(p)
    out = {}
    for s in comp.suppliers:
        f = p.with_name(f"{p.stem}_{s.id}_actuator.toml")
        if not f.exists():
            raise ConfigError(f"{p}: no file {f.name} beside it for supplier {s.id!r} ([composition])")
        out[s.id] = f
    return out


def local_parts(case_path, files: dict | None = None):
    """In process: (the composed true actuator for the bench, a function that makes a fresh
    :class:`~controller_node.composition.CompositePort` over one LocalActuatorPort per supplier)."""
    from actuator_node.composite import compose_actuators
    from actuator_node.model import load_actuator
    from actuator_node.port import LocalActuatorPort
    from controller_node.composition import CompositePort

    cf = read_case_file(case_path)
    comp = cf.composition
    models = {sid: load_actuator(f) for sid, f in (files or supplier_files(case_path, comp)).items()}
    truth = compose_actuators(comp, models)

    def port():
        return CompositePort(comp, {sid: LocalActuatorPort(a) for sid, a in models.items()}, cf.A.shape[0],
                             cf.input_names)

    return truth, port


def start_composite(case_path, env: dict, ports: dict[str, int], bench_port: int, extra=(),
                    bench_extra=()) -> tuple[list[subprocess.Popen], list[str]]:
    """One ``actuator-node serve`` per supplier (on ``ports[id]``) and the ``actuator-node bench``
    (on ``bench_port``, connected to every supplier: it asks them about contracts). Returns the
    processes (stop them all) and the endpoints a controller connects to."""
    comp = composition_of(case_path)
    files = supplier_files(case_path, comp)
    procs: list[subprocess.Popen] = []
    eps = []
    try:
        for s in comp.suppliers:
            ep = f"tcp/127.0.0.1:{ports[s.id]}"
            procs.append(start_node([sys.executable, "-m", "actuator_node", "serve", "--actuator", str(files[s.id]),
                                     "--id", s.id, "--listen", ep, "--log-level", "WARNING", *extra], env,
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
    import json
    import time

    from .demo import _env, free_port, print_short_table, run_controller, stop

    t0 = time.perf_counter()
    comp = composition_of(case_path)
    env = _env()
    ports = {s.id: free_port() for s in comp.suppliers}
    b_port, c_port = free_port(), free_port()
    print("demo: " + ", ".join(f"supplier {sid} on tcp/127.0.0.1:{p}" for sid, p in ports.items())
          + f", bench {comp.bench or 'steering'} on tcp/127.0.0.1:{b_port}, controller-node on tcp/127.0.0.1:{c_port}",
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
    return 0 if not any(statuses) else 1
