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
* ``python -m <project module> ...`` is forked from a fork server (tests/forkserver.py) that has
  the third-party libraries imported already: the same process a fresh interpreter would be, a
  second sooner. ``CASCADE_TEST_FORK=0`` execs a fresh interpreter for everything; ``fresh=True``
  does for one process (the tests of the entry points themselves).
"""

from __future__ import annotations

import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARKER = "CASCADE_TEST_OWNER"
FORK_MODULES = ("protocol", "controller_node", "actuator_node", "casestudy")
#: variables a Python reads at start-up: a child forked from the server must see the same values
STARTUP_VARS = ("PYTHONPATH", "PYTHONHOME", "PYTHONHASHSEED", "PYTHONWARNINGS", "PYTHONOPTIMIZE", "PYTHONSAFEPATH",
                "PYTHONDEVMODE", "PYTHONMALLOC", "PYTHONFAULTHANDLER", "PYTHONTRACEMALLOC", "PYTHONIOENCODING",
                "PYTHONUTF8", "PYTHONNOUSERSITE", "PYTHONUSERBASE", "PYTHONPLATLIBDIR", "PYTHONINTMAXSTRDIGITS",
                "PYTHONNODEBUGRANGES", "PYTHONVERBOSE", "PYTHONINSPECT", "PYTHONSTARTUP", "PYTHONEXECUTABLE",
                "PYTHONBREAKPOINT", "PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX", "PYTHONCOERCECLOCALE",
                "LC_ALL", "LC_CTYPE", "LANG")
#: ... and the preloaded libraries at import (matplotlib's backend, the BLAS thread pools, numpy)
STARTUP_PREFIXES = ("MPL", "OPENBLAS", "OMP_", "MKL_", "GOTO", "NPY_", "NUMPY_", "SCIPY_")

#: this process's token (set by conftest: the session's, and the xdist worker's)
TOKEN: str | None = None
#: every Processes not closed yet (their processes may legitimately run)
_LIVE: set["Processes"] = set()
#: pid -> command line of what the owners started (a forked child's /proc cmdline is the server's)
_STARTED: dict[int, str] = {}


def node_env() -> dict:
    """The environment a node gets (as casestudy.processes.node_env: the project on PYTHONPATH)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _marked(env) -> dict:
    env = dict(os.environ if env is None else env)
    if TOKEN is not None:
        env[MARKER] = TOKEN
    return env


def _path_list(value: str | None) -> list[str]:
    out: list[str] = []
    for p in (value or "").split(os.pathsep):
        if p and os.path.abspath(p) not in out:
            out.append(os.path.abspath(p))
    return out


# --- the fork server ---------------------------------------------------------------------------

class ForkServer:
    """One per test process, started on first use; see tests/forkserver.py."""

    _instance: "ForkServer | None" = None
    _lock = threading.Lock()

    def __init__(self):
        self.dir = tempfile.mkdtemp(prefix="cascade-forkserver-")
        self.path = os.path.join(self.dir, "sock")
        self.env = _marked(node_env())
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("forkserver.py")), self.path],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=self.env, cwd=self.dir,
                                     start_new_session=True)
        line = self.proc.stdout.readline()
        if line.strip() != b"ready":
            self.proc.kill()
            raise RuntimeError(f"the fork server did not start (exit {self.proc.wait()})")

    @classmethod
    def get(cls) -> "ForkServer | None":
        if os.environ.get("CASCADE_TEST_FORK", "1") == "0":
            return None
        with cls._lock:
            if cls._instance is None or cls._instance.proc.poll() is not None:
                cls._instance = ForkServer()
            return cls._instance

    @classmethod
    def shutdown(cls) -> None:
        with cls._lock:
            fs, cls._instance = cls._instance, None
        if fs is not None:
            fs.proc.stdin.close()
            try:
                fs.proc.wait(10)
            except subprocess.TimeoutExpired:
                fs.proc.kill()
                fs.proc.wait()
            fs.proc.stdout.close()
            try:
                os.unlink(fs.path)
                os.rmdir(fs.dir)
            except OSError:
                pass

    @classmethod
    def pid(cls) -> int | None:
        return cls._instance.proc.pid if cls._instance is not None else None

    def can_fork(self, cmd, env: dict, cwd) -> tuple[str, str, list[str]] | None:
        """What to run if ``cmd`` is ``python -m <project module> ...`` ("module", name, args) or
        ``python tests/<script>.py ...`` ("script", path, args) and ``env`` starts a Python as the
        server's did; else None."""
        if len(cmd) < 2 or str(cmd[0]) != sys.executable:
            return None
        if cmd[1] == "-m" and len(cmd) >= 3 and str(cmd[2]).split(".")[0] in FORK_MODULES:
            target, first = ("module", str(cmd[2]), [str(a) for a in cmd[3:]]), os.path.abspath(cwd)
        elif str(cmd[1]).endswith(".py") and Path(cmd[1]).resolve().parent == ROOT / "tests":
            path = str(Path(cmd[1]).resolve())
            target, first = ("script", path, [str(a) for a in cmd[2:]]), os.path.dirname(path)
        else:
            return None
        prefixed = {v for e in (self.env, env) for v in e if v.startswith(STARTUP_PREFIXES)}
        for var in (*STARTUP_VARS, *sorted(prefixed)):
            mine, theirs = self.env.get(var), env.get(var)
            if var == "PYTHONPATH":            # sys.path[0] is the working directory (-m) or the script's
                if [p for p in _path_list(mine) if p != first] != [p for p in _path_list(theirs) if p != first]:
                    return None
            elif (mine or None) != (theirs or None):
                return None
        return target

    def spawn(self, target: tuple, env: dict, cwd: str, fds: list[int], new_session: bool):
        kind, name, args = target
        conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            conn.connect(self.path)
            body = pickle.dumps({kind: name, "args": args, "env": env, "cwd": cwd, "new_session": new_session})
            socket.send_fds(conn, [struct.pack("!Q", len(body))], fds)
            conn.sendall(body)
            pid = struct.unpack("!i", _recv_exactly(conn, 4, None))[0]
        except BaseException:
            conn.close()
            raise
        return pid, conn


def _recv_exactly(conn: socket.socket, n: int, timeout: float | None) -> bytes:
    conn.settimeout(timeout)
    data = b""
    while len(data) < n:
        part = conn.recv(n - len(data))
        if not part:
            raise EOFError
        data += part
    return data


class ForkedPopen(subprocess.Popen):
    """A :class:`subprocess.Popen` whose child is forked by the fork server instead of exec'd:
    everything else (pipes, communicate, wait, signals, exit status) works as for Popen."""

    def __init__(self, server: ForkServer, target: tuple, cmd, **kw):
        self._server, self._target = server, target
        self._conn = None
        super().__init__(cmd, **kw)

    def _execute_child(self, args, executable, preexec_fn, close_fds, pass_fds, cwd, env, startupinfo, creationflags,
                       shell, p2cread, p2cwrite, c2pread, c2pwrite, errread, errwrite, restore_signals, gid, gids,
                       uid, umask, start_new_session, process_group):
        fds = [p2cread if p2cread != -1 else 0, c2pwrite if c2pwrite != -1 else 1, errwrite if errwrite != -1 else 2]
        sys.audit("subprocess.Popen", executable or args[0], args, cwd, env)
        self.pid, self._conn = self._server.spawn(self._target, dict(os.environ if env is None else env),
                                                  os.path.abspath(cwd or os.getcwd()), fds, start_new_session)
        self._child_created = True
        self._close_pipe_fds(p2cread, p2cwrite, c2pread, c2pwrite, errread, errwrite)

    def _status(self, timeout):
        """The wait status from the server (None while it runs)."""
        try:
            return struct.unpack("!i", _recv_exactly(self._conn, 4, timeout))[0]
        except (BlockingIOError, socket.timeout):
            return None
        except (EOFError, OSError):          # the server is gone; it killed its children
            return 9                          # as killed by SIGKILL

    def _internal_poll(self, _deadstate=None, **_):
        if self.returncode is None and self._waitpid_lock.acquire(False):
            try:
                if self.returncode is None:
                    sts = self._status(0.0)
                    if sts is not None:
                        self._handle_exitstatus(sts)
                        self._conn.close()
            finally:
                self._waitpid_lock.release()
        return self.returncode

    def _wait(self, timeout):
        if self.returncode is not None:
            return self.returncode
        end = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            with self._waitpid_lock:
                if self.returncode is not None:
                    break
                left = None if end is None else max(0.0, end - time.monotonic())
                sts = self._status(left if left is None else max(left, 1e-6))
                if sts is not None:
                    self._handle_exitstatus(sts)
                    self._conn.close()
                    break
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode


# --- owning processes ---------------------------------------------------------------------------

def _signal_group(p: subprocess.Popen, sig: int) -> None:
    """``sig`` to ``p``'s process group if it leads one of its own (never ours), else (or if the
    group is not there yet: a forked child an instant before its setsid) to ``p`` alone."""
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
    def popen(self, cmd, *, env=None, fresh: bool = False, start_new_session: bool = True, **kw) -> subprocess.Popen:
        """:class:`subprocess.Popen` (same arguments), owned. ``python -m <project module>`` and
        ``python tests/<script>.py`` are forked from the fork server unless ``fresh`` (or
        CASCADE_TEST_FORK=0)."""
        if self not in _LIVE:
            raise RuntimeError(f"{self.name or 'Processes'} is closed")
        env = _marked(env)
        cmd = [str(c) for c in cmd] if not isinstance(cmd, (str, bytes)) else cmd
        server = None if fresh or isinstance(cmd, (str, bytes)) or set(kw) - _FORKABLE_KW else ForkServer.get()
        target = server.can_fork(cmd, env, kw.get("cwd") or os.getcwd()) if server is not None else None
        if target is not None:
            p = ForkedPopen(server, target, cmd, env=env, start_new_session=start_new_session, **kw)
        else:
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
        """As casestudy.processes.start_node: start a node, return it once it prints its "serving"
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
        """As casestudy.processes.start_actuator: ``actuator-node serve`` on tcp/127.0.0.1:port."""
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
        """As casestudy.processes.stop (SIGTERM, wait, SIGKILL if it does not stop; the exit status),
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


_FORKABLE_KW = {"stdin", "stdout", "stderr", "text", "universal_newlines", "encoding", "errors", "cwd", "bufsize"}


def live_pids() -> set[int]:
    """The processes of owners not closed yet, and the fork server: they may run."""
    pids = {p.pid for o in _LIVE for p in o.procs if p.returncode is None}
    fs = ForkServer.pid()
    if fs is not None:
        pids.add(fs)
    return pids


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
