"""The tests' fork server: a Python that has imported the third-party libraries the nodes use
(numpy, scipy, pydantic, zenoh, matplotlib, ...) and forks a child for each ``python -m
<project module> ...`` (or ``python tests/<script>.py``) a test starts (tests/processes.py decides
which, and talks to it).

Why: a fresh interpreter spends about a second importing those libraries before a node does
anything, and the tests start a few hundred node and command-line processes. A child forked from
here is still a separate process with its own pid, session, environment, working directory,
stdin/stdout/stderr and exit status, and runs the module as ``python -m`` would, through
:func:`runpy.run_module`. Of the project only the shared ``protocol`` package is loaded here
(0.2 s a child, its pydantic models), never ``protocol.trace`` nor ``protocol.tap`` (they read
the environment at import) and none of the nodes' packages: a child imports those itself, so a
controller child has no actuator_node module loaded. If the preload would bring in one of those,
the server starts again without the project preload. ``CASCADE_TEST_FORK=0`` makes the tests
exec a fresh interpreter for everything instead.

Protocol, one Unix-socket connection per child: the client sends one pickled request with its
three standard file descriptors (SCM_RIGHTS); the server answers the child's pid (4 bytes), and
later its raw wait status (4 bytes), then closes the connection. The server exits when its stdin
(a pipe from the test process) closes, killing what it started that still runs. Nothing here is
used outside the tests.
"""

from __future__ import annotations

import os
import pickle
import signal
import socket
import struct
import sys

PRELOAD = ("numpy", "numpy.linalg", "scipy.linalg", "scipy.optimize", "scipy.sparse", "scipy.spatial",
           "scipy.special", "pydantic", "msgpack", "zenoh", "threadpoolctl", "piqp", "daqp", "matplotlib",
           "matplotlib.pyplot", "tomllib", "argparse", "logging", "json", "hashlib", "hmac", "secrets")
#: the project's shared package, loaded here too (not its modules that read the environment)
PRELOAD_PROJECT = ("protocol", "protocol.messages", "protocol.codec", "protocol.casefile", "protocol.config",
                   "protocol.cli", "protocol.session", "protocol.auth", "protocol.keys", "protocol.composition",
                   "protocol.contract_store")
#: never loaded here, so that every child imports them (and reads its environment) itself
NEVER = ("protocol.trace", "protocol.tap")
NODE_PACKAGES = ("controller_node", "actuator_node", "casestudy")
UNPACK = struct.Struct("!i")


def _recv_request(conn: socket.socket):
    head, fds, _, _ = socket.recv_fds(conn, 8, 3)
    if len(head) < 8:
        raise EOFError("short request")
    size = struct.unpack("!Q", head)[0]
    body = b""
    while len(body) < size:
        part = conn.recv(size - len(body))
        if not part:
            raise EOFError("short request")
        body += part
    return pickle.loads(body), fds


def _stdio(unbuffered: bool) -> None:
    """New sys.stdin/stdout/stderr on fds 0-2, as a fresh interpreter makes them."""
    import io

    def writer(fd):
        raw = io.FileIO(fd, "w", closefd=False)
        tty = os.isatty(fd)
        buf = raw if unbuffered else io.BufferedWriter(raw)
        return io.TextIOWrapper(buf, encoding=sys.stdout.encoding, errors="strict" if fd == 1 else "backslashreplace",
                                line_buffering=tty or fd == 2, write_through=unbuffered)

    sys.stdin = sys.__stdin__ = io.TextIOWrapper(io.BufferedReader(io.FileIO(0, "r", closefd=False)),
                                                 encoding=sys.stdin.encoding, errors="strict")
    sys.stdout = sys.__stdout__ = writer(1)
    sys.stderr = sys.__stderr__ = writer(2)


def _exit_code(exc: SystemExit) -> int:
    code = exc.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def _child(req: dict, fds: list[int]) -> None:
    """In the forked child: become the process ``python -m module args`` (or ``python script
    args``) would be. Never returns."""
    code = 1
    try:
        if req.get("new_session", True):
            os.setsid()
        for target, fd in enumerate(fds):
            if fd != target:
                os.dup2(fd, target)
        for fd in set(fds):
            if fd > 2:
                os.close(fd)
        os.environ.clear()
        os.environ.update(req["env"])
        os.chdir(req["cwd"])
        _stdio(bool(req["env"].get("PYTHONUNBUFFERED")))
        import runpy

        try:
            if "script" in req:                 # python path/script.py: its folder first on sys.path
                sys.path[0] = os.path.dirname(req["script"])
                sys.argv = [req["script"], *req["args"]]
                runpy.run_path(req["script"], run_name="__main__")
            else:                               # python -m: the working directory first
                sys.path[0] = os.getcwd()
                sys.argv = [req["module"], *req["args"]]
                runpy.run_module(req["module"], run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exc:
            code = _exit_code(exc)
        except KeyboardInterrupt:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        except BaseException:
            sys.excepthook(*sys.exc_info())
            code = 1
        import threading

        threading._shutdown()                    # what the interpreter does at exit, in its order
        import atexit

        atexit._run_exitfuncs()
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except Exception:
                code = 120
    finally:
        os._exit(code)


def main(path: str, project: bool = True) -> int:
    import importlib

    for name in PRELOAD + (PRELOAD_PROJECT if project else ()):
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    loaded = sorted(m for m in sys.modules if m in NEVER or m.split(".")[0] in NODE_PACKAGES
                    or (not project and m.split(".")[0] == "protocol"))
    if loaded:
        if project:     # the project's imports changed: start again with the third-party libraries only
            os.execv(sys.executable, [sys.executable, __file__, path, "--no-project"])
        print(f"forkserver: modules loaded by the preload that a child must import itself: {loaded}",
              file=sys.stderr)
        return 1
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(64)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    children: dict[int, socket.socket] = {}
    # CASCADE_TEST_FORK_LOG=FILE: one JSON line per child (command, CPU seconds, wall seconds)
    log_path = os.environ.get("CASCADE_TEST_FORK_LOG")
    started: dict[int, tuple] = {}
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ, "accept")
    sel.register(wake_r, selectors.EVENT_READ, "child")
    sel.register(sys.stdin.fileno(), selectors.EVENT_READ, "parent")
    sys.stdout.write("ready\n")
    sys.stdout.flush()

    def reap():
        while children:
            try:
                pid, status, usage = os.wait4(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            if log_path and pid in started:
                import json
                import time

                argv, t0 = started.pop(pid)
                with open(log_path, "a") as f:
                    f.write(json.dumps({"argv": argv, "cpu": usage.ru_utime + usage.ru_stime,
                                        "wall": time.monotonic() - t0}) + "\n")
            conn = children.pop(pid, None)
            if conn is not None:
                try:
                    conn.sendall(UNPACK.pack(status))
                except OSError:
                    pass
                conn.close()

    running = True
    while running:
        for key, _ in sel.select(1.0):
            if key.data == "child":
                os.read(wake_r, 4096)
            elif key.data == "parent":
                if not os.read(sys.stdin.fileno(), 4096):
                    running = False
            else:
                conn, _ = listener.accept()
                try:
                    req, fds = _recv_request(conn)
                except (EOFError, OSError, pickle.UnpicklingError):
                    conn.close()
                    continue
                pid = os.fork()
                if pid == 0:
                    signal.set_wakeup_fd(-1)
                    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                    sel.close()
                    for c in (listener, conn, *children.values()):
                        c.close()
                    for fd in (wake_r, wake_w):
                        os.close(fd)
                    _child(req, fds)
                for fd in fds:
                    os.close(fd)
                children[pid] = conn
                if log_path:
                    import time

                    started[pid] = ([req.get("module") or req["script"], *req["args"]], time.monotonic())
                conn.sendall(UNPACK.pack(pid))
        reap()
    for pid in list(children):                  # the test process is gone: leave nothing behind
        for kill in (os.killpg, os.kill):
            try:
                kill(pid, signal.SIGKILL)
            except OSError:
                pass
    reap()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], "--no-project" not in sys.argv[2:]))
