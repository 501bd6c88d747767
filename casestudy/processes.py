"""The processes of the demos and of the tests that run nodes: a free port, the environment a node
runs in, a node started and waited for ("serving"), the controller run (with the live view's
address printed as it comes), and a node stopped cleanly (SIGTERM, then SIGKILL)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

__all__ = ["ROOT", "free_port", "node_env", "start_node", "start_actuator", "stop", "run_controller", "VIEW_HOLD"]

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def node_env() -> dict:
    """The environment a node process runs in: this one, with the repository on PYTHONPATH."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def start_node(cmd: list[str], env=None, timeout: float = 30.0, name: str = "actuator-node",
               cpus=None) -> subprocess.Popen:
    """Start a node process; returns it once it prints its "serving" line. ``cpus``: the CPUs it
    may run on (as ``taskset -c``; Linux), e.g. to keep it off a controller's ``--loop-cpu``."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env or node_env())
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
