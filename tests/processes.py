"""Processes the tests start, owned: each one is stopped when its owner closes (a fixture's
teardown: also when the test fails or a wait times out), its whole process group with it; and
every one carries an environment marker, so that anything left behind can be found afterwards.

* :class:`Processes` starts processes (``popen``, ``run``, ``start_node``, ``start_actuator``,
  ``controller``) in a session of their own (``start_new_session``: the process group is theirs to
  kill) with ``CASCADE_TEST_OWNER=<token>`` in their environment, and stops them all in
  :meth:`Processes.close`. tests/conftest.py gives the fixtures ``procs`` (one test) and
  ``module_procs`` (one test module).
* :func:`survivors` finds the processes that carry a token (``/proc/*/environ``); conftest checks
  after each test module and at the end of the session that none is left, kills any and fails.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARKER = "CASCADE_TEST_OWNER"

#: this process's token (set by conftest: the session's, and the xdist worker's)
TOKEN: str | None = None
#: every Processes not closed yet (their processes may legitimately run)
_LIVE: set["Processes"] = set()
#: pid -> command line of what the owners started
_STARTED: dict[int, str] = {}


def node_env() -> dict:
    """The environment a node gets (as casestudy.demo._env: the project on PYTHONPATH)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _marked(env) -> dict:
    env = dict(os.environ if env is None else env)
    if TOKEN is not None:
        env[MARKER] = TOKEN
    return env


# --- owning processes ---------------------------------------------------------------------------

def _signal_group(p: subprocess.Popen, sig: int) -> None:
    """``sig`` to ``p``'s process group if it leads one of its own (never ours), else to ``p``."""
    if getattr(p, "_cascade_group", False) and p.pid != os.getpgid(0):
        try:
            os.killpg(p.pid, sig)
            return
        except (ProcessLookupError, PermissionError):
            pass
    if p.returncode is None:
        try:
            os.kill(p.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


class Processes:
    """Owner of the processes it starts: :meth:`close` stops every one still running (SIGCONT and
    SIGTERM to its process group, SIGKILL to the group after ``grace`` seconds) and kills what is
    left of each group."""

    def __init__(self, name: str = "", grace: float = 5.0):
        self.name, self.grace = name, grace
        self.procs: list[subprocess.Popen] = []
        _LIVE.add(self)

    # starting
    def popen(self, cmd, *, env=None, start_new_session: bool = True, **kw) -> subprocess.Popen:
        """:class:`subprocess.Popen` (same arguments), owned."""
        if self not in _LIVE:
            raise RuntimeError(f"{self.name or 'Processes'} is closed")
        env = _marked(env)
        cmd = [str(c) for c in cmd] if not isinstance(cmd, (str, bytes)) else cmd
        p = subprocess.Popen(cmd, env=env, start_new_session=start_new_session, **kw)
        p._cascade_group = start_new_session
        self.procs.append(p)
        _STARTED[p.pid] = " ".join(cmd) if isinstance(cmd, list) else str(cmd)
        return p

    def run(self, cmd, *, input=None, timeout=None, check=False, capture_output=False,
            **kw) -> subprocess.CompletedProcess:
        """:func:`subprocess.run` (same arguments), owned; on a timeout the process group is killed."""
        if capture_output:
            kw["stdout"] = kw["stderr"] = subprocess.PIPE
        if input is not None:
            kw["stdin"] = subprocess.PIPE
        p = self.popen(cmd, **kw)
        with p:
            try:
                out, err = p.communicate(input, timeout=timeout)
            except subprocess.TimeoutExpired as exc:
                self.kill(p)
                exc.stdout, exc.stderr = p.communicate()
                raise
            except BaseException:
                self.kill(p)
                raise
        if check and p.returncode:
            raise subprocess.CalledProcessError(p.returncode, p.args, out, err)
        return subprocess.CompletedProcess(p.args, p.returncode, out, err)

    def adopt(self, p: subprocess.Popen) -> subprocess.Popen:
        """Own ``p``, started elsewhere (e.g. by casestudy): stopped at :meth:`close` like the
        others (``p`` alone if it does not lead a process group of its own)."""
        try:
            p._cascade_group = os.getpgid(p.pid) == p.pid
        except ProcessLookupError:
            p._cascade_group = False
        self.procs.append(p)
        return p

    def start_node(self, cmd, env=None, timeout: float = 30.0, name: str = "actuator-node",
                   cpus=None) -> subprocess.Popen:
        """As casestudy.demo.start_node: start a node, return it once it prints its "serving"
        line (on ``cpus`` only, if given)."""
        proc = self.popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          env=env if env is not None else node_env())
        if cpus is not None:
            os.sched_setaffinity(proc.pid, cpus)
        ready = threading.Event()

        def pump():
            try:
                for line in proc.stdout:
                    if "serving" in line:
                        ready.set()
            except (ValueError, OSError):      # closed under it
                pass

        threading.Thread(target=pump, daemon=True).start()
        if not ready.wait(timeout):
            self.kill(proc)
            err = proc.stderr.read() if proc.stderr else ""
            raise RuntimeError(f"{name} did not start within {timeout:g} s: {err.strip()[-500:]}")
        if cpus is not None:
            for tid in os.listdir(f"/proc/{proc.pid}/task"):
                try:
                    os.sched_setaffinity(int(tid), cpus)
                except ProcessLookupError:
                    pass
        return proc

    def start_actuator(self, port: int, actuator, case, extra=(), env=None, timeout: float = 30.0, cpus=None):
        """As casestudy.demo.start_actuator: ``actuator-node serve`` on tcp/127.0.0.1:port."""
        cmd = [sys.executable, "-m", "actuator_node", "serve", "--actuator", str(actuator), "--bench-case", str(case),
               "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING", *map(str, extra)]
        return self.start_node(cmd, env, timeout, cpus=cpus)

    def controller(self, port: int, out, *extra, env=None, case=None, **kw) -> subprocess.Popen:
        """``controller-node run`` (the vehicle case unless ``case``) against the actuator on
        127.0.0.1:port, with pipes; ``env`` adds variables, ``extra`` are more flags."""
        from helpers import CASE

        cmd = [sys.executable, "-m", "controller_node", "run", "--plant", str(case or CASE), "--connect",
               f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0", "--out", str(out), *map(str, extra)]
        return self.popen(cmd, env={**node_env(), **(env or {})}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, **kw)

    # stopping
    def kill(self, p: subprocess.Popen) -> None:
        """SIGKILL to ``p``'s process group (thawed first), and wait for ``p``."""
        _signal_group(p, signal.SIGCONT)
        _signal_group(p, signal.SIGKILL)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            pass

    def stop(self, p: subprocess.Popen, timeout: float = 10.0) -> int:
        """As casestudy.demo.stop (SIGTERM, wait, SIGKILL if it does not stop; the exit status),
        then SIGKILL to whatever is left of its process group."""
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill(p)
        _signal_group(p, signal.SIGKILL)
        return p.returncode

    def close(self) -> list[str]:
        """Stop everything; returns what was still running (for the report)."""
        _LIVE.discard(self)
        left = [p for p in self.procs if p.poll() is None]
        for p in left:
            _signal_group(p, signal.SIGCONT)
            _signal_group(p, signal.SIGTERM)
        end = time.monotonic() + self.grace
        for p in left:
            try:
                p.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs:
            _signal_group(p, signal.SIGKILL)     # the rest of each group, or a leader that ignored SIGTERM
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                pass
        self.procs.clear()           # (their pipes close with them: a reader thread may still be at EOF)
        return [" ".join(map(str, p.args))[:200] if isinstance(p.args, list) else str(p.args) for p in left]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def live_pids() -> set[int]:
    """The processes of owners not closed yet: they may run."""
    return {p.pid for o in _LIVE for p in o.procs if p.returncode is None}


# --- finding what is left ------------------------------------------------------------------------

def survivors(token: str, prefix: bool = False, exclude=()) -> dict[int, str]:
    """The processes whose environment carries ``CASCADE_TEST_OWNER=<token>`` (or a token
    starting with ``token`` if ``prefix``), with their command lines; not this process, not
    ``exclude`` nor any process in the process group of one of those."""
    want = f"{MARKER}={token}".encode()
    me = os.getpid()
    groups = set()
    for pid in exclude:
        try:
            groups.add(os.getpgid(pid))
        except ProcessLookupError:
            pass
    found = {}
    for name in os.listdir("/proc"):
        if not name.isdigit() or int(name) == me or int(name) in exclude:
            continue
        pid = int(name)
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                entries = f.read().split(b"\0")
            if not any(e.startswith(want) if prefix else e == want for e in entries):
                continue
            if os.getpgid(pid) in groups:
                continue
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
            found[pid] = _STARTED.get(pid, cmdline)[:300]
        except (OSError, ProcessLookupError):      # gone, or not ours to read
            continue
    return found


def kill_survivors(found: dict[int, str]) -> None:
    for pid in found:
        for sig in (signal.SIGCONT, signal.SIGKILL):
            try:
                os.kill(pid, sig)
            except OSError:
                pass
