"""Two hosts: the actuator and the controller in two network namespaces joined by a veth pair.

The actuator node serves on one end of the pair, the controller node connects to it from the
other end over TCP, negotiates every robust contract of the case and closes the loop against the
bench. The test also checks that the traffic really crossed the veth pair (its byte counters) and
that the two namespaces do not share a loopback (the controller cannot reach the actuator's
127.0.0.1 listener).

Needs root and ``ip netns``. It changes the machine while it runs (two network namespaces, bound
under /run/netns, and a veth pair), so it runs only when asked for, alone: ``make
test-privileged`` (CASCADE_TEST_NETNS=1); skipped otherwise. The namespaces and the addresses on
the veth ends (10.213.7.1/30 and 10.213.7.2/30) exist only for the duration of the test and are
removed by the fixture's finalizer, also on failure.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ACT = ROOT / "cases" / "steering_actuator.toml"
CASE = ROOT / "cases" / "vehicle_steering.toml"

ACT_IP, CTL_IP, PREFIX_LEN = "10.213.7.1", "10.213.7.2", 30
PORT = 7447  # free by construction: the namespace is new
LOOPBACK_PORT = 7448  # the actuator also listens on its own loopback, to show the controller cannot reach it

pytestmark = [pytest.mark.slow,
              pytest.mark.privileged("CASCADE_TEST_NETNS", "adds network namespaces and a veth pair (root)")]


def _ip(procs, *args, check=True, timeout=10) -> subprocess.CompletedProcess:
    res = procs.run(["ip", *args], capture_output=True, text=True, timeout=timeout)
    if check and res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: exit {res.returncode}: {res.stderr.strip()}")
    return res


class Hosts:
    """Two namespaces ``act`` and ``ctl``, a veth pair between them, ``lo`` up in both."""

    def __init__(self, tag: str, procs):
        self.procs = procs
        self.act, self.ctl = f"cc-act-{tag}", f"cc-ctl-{tag}"
        # interface names are limited to 15 characters
        self.act_if, self.ctl_if = f"cca{tag}"[:15], f"ccc{tag}"[:15]
        self.made: list[str] = []

    def up(self) -> None:
        for ns in (self.act, self.ctl):
            _ip(self.procs, "netns", "add", ns)
            self.made.append(ns)
        _ip(self.procs, "link", "add", self.act_if, "netns", self.act, "type", "veth", "peer", "name", self.ctl_if,
            "netns", self.ctl)
        for ns, ifname, addr in ((self.act, self.act_if, ACT_IP), (self.ctl, self.ctl_if, CTL_IP)):
            _ip(self.procs, "-n", ns, "link", "set", "lo", "up")
            _ip(self.procs, "-n", ns, "addr", "add", f"{addr}/{PREFIX_LEN}", "dev", ifname)
            _ip(self.procs, "-n", ns, "link", "set", ifname, "up")

    def down(self) -> None:
        # deleting a namespace removes its veth end, and with it the peer
        for ns in reversed(self.made):
            _ip(self.procs, "netns", "del", ns, check=False)
        self.made.clear()

    def exec_argv(self, ns: str, *argv) -> list[str]:
        return ["ip", "netns", "exec", ns, *map(str, argv)]

    def counters(self, ns: str, ifname: str) -> tuple[int, int]:
        """(tx_bytes, rx_bytes) of ``ifname`` as seen inside ``ns``."""
        res = self.procs.run(self.exec_argv(ns, "cat", f"/sys/class/net/{ifname}/statistics/tx_bytes",
                                            f"/sys/class/net/{ifname}/statistics/rx_bytes"),
                             capture_output=True, text=True, timeout=10, check=True)
        tx, rx = res.stdout.split()
        return int(tx), int(rx)


@pytest.fixture
def hosts(request, procs):
    if os.geteuid() != 0:
        pytest.skip("needs root (network namespaces)")
    if shutil.which("ip") is None:
        pytest.skip("needs the 'ip' command (iproute2)")
    h = Hosts(f"{os.getpid()}", procs)
    request.addfinalizer(h.down)
    try:
        h.up()
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        what = "'ip netns add' not possible here" if not h.made else "cannot join two namespaces by a veth pair"
        pytest.skip(f"{what}: {exc}")
    return h


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    env.pop("ZENOH_CONFIG", None)  # the command-line endpoints only
    return env


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass


def _can_connect(procs, h: Hosts, ns: str, host: str, port: int) -> bool:
    code = ("import socket,sys\n"
            f"try: socket.create_connection(({host!r}, {port}), timeout=2).close()\n"
            "except OSError: sys.exit(1)\n")
    res = procs.run(h.exec_argv(ns, sys.executable, "-c", code), capture_output=True, timeout=15)
    return res.returncode == 0


def test_negotiation_and_closed_loop_between_two_namespaces(procs, hosts, tmp_path):
    h = hosts
    out = tmp_path / "results"
    act_tx0, act_rx0 = h.counters(h.act, h.act_if)
    ctl_tx0, ctl_rx0 = h.counters(h.ctl, h.ctl_if)

    actuator = procs.popen(
        h.exec_argv(h.act, sys.executable, "-m", "actuator_node", "serve", "--actuator", ACT,
                    "--bench-case", CASE, "--listen", f"tcp/{ACT_IP}:{PORT}",
                    "--listen", f"tcp/127.0.0.1:{LOOPBACK_PORT}", "--log-level", "WARNING"),
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    controller = None
    try:
        # wait for the "serving" line, with a deadline (readline alone could block forever)
        ready = threading.Event()
        first_lines: list[str] = []

        def read_stdout():
            for line in actuator.stdout:
                first_lines.append(line)
                if line.startswith("actuator-node: serving"):
                    ready.set()
        reader = threading.Thread(target=read_stdout, daemon=True)
        reader.start()
        if not ready.wait(timeout=20):
            _stop(actuator)
            pytest.fail(f"actuator did not start: exit {actuator.poll()}\nstdout: {''.join(first_lines)}\n"
                        f"stderr: {actuator.stderr.read()}")

        # separate hosts: the actuator's loopback listener is reachable in its own namespace only
        assert _can_connect(procs, h, h.act, "127.0.0.1", LOOPBACK_PORT)
        assert not _can_connect(procs, h, h.ctl, "127.0.0.1", LOOPBACK_PORT)
        assert _can_connect(procs, h, h.ctl, ACT_IP, PORT)

        t0 = time.monotonic()
        controller = procs.popen(
            h.exec_argv(h.ctl, sys.executable, "-m", "controller_node", "run", "--plant", CASE,
                        "--connect", f"tcp/{ACT_IP}:{PORT}", "--listen", f"tcp/{CTL_IP}:0", "--out", out,
                        "--designs", "robust", "--wait", "20", "--timeout", "5"),
            cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            c_out, c_err = controller.communicate(timeout=45)
        except subprocess.TimeoutExpired:
            _stop(controller)
            c_out, c_err = controller.communicate(timeout=5)
            pytest.fail(f"controller did not finish within 45 s\nstdout: {c_out}\nstderr: {c_err}")
        elapsed = time.monotonic() - t0
        assert controller.returncode == 0, f"exit {controller.returncode}\nstdout: {c_out}\nstderr: {c_err}"

        # the actuator stops cleanly on SIGTERM
        actuator.send_signal(signal.SIGTERM)
        try:
            a_rc = actuator.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pytest.fail("actuator did not stop within 10 s of SIGTERM")
        reader.join(timeout=5)
        a_err = actuator.stderr.read()
        assert a_rc == 0, f"actuator exit {a_rc}\nstderr: {a_err}"
    finally:
        _stop(actuator)
        if controller is not None:
            _stop(controller)

    doc = json.loads((out / "summary.json").read_text())
    assert doc["transport"] == "zenoh"
    assert doc["runs"], "no closed-loop runs in summary.json"
    for run in doc["runs"]:
        assert run["design"] == "robust"
        assert run["violations"] == 0, run
    assert list(out.glob("fig*.png"))

    # the whole exchange went over the veth pair: both ends sent and received real traffic
    act_tx, act_rx = h.counters(h.act, h.act_if)
    ctl_tx, ctl_rx = h.counters(h.ctl, h.ctl_if)
    sent_by_act, sent_by_ctl = act_tx - act_tx0, ctl_tx - ctl_tx0
    # (five negotiations and closed loops: about 40 kB each way; a failed connection would be < 1 kB)
    assert sent_by_act > 20_000 and sent_by_ctl > 20_000, (sent_by_act, sent_by_ctl)
    # a veth pair: what one end sends, the other receives (give or take a packet still in flight)
    assert abs((ctl_rx - ctl_rx0) - sent_by_act) < 2_000 and abs((act_rx - act_rx0) - sent_by_ctl) < 2_000
    print(f"\ntwo hosts: {len(doc['runs'])} robust contracts negotiated and run in {elapsed:.1f} s; "
          f"veth traffic actuator->controller {sent_by_act} B, controller->actuator {sent_by_ctl} B")
