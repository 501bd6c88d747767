"""The live view (issue 10): the store and its JSON, a real run served over HTTP, and the page
rendered by a real headless Chromium (the Debian package ``chromium``; skipped without it)."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import time
import urllib.request

import numpy as np
import pytest
from helpers import CASE, actuator  # noqa: F401  (actuator: fixture)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH: install the Debian package "
                                    "chromium (make test does it when apt-get exists)")


def _dump_dom(procs, url: str, profile, budget_ms: int) -> subprocess.CompletedProcess:
    """The page at ``url`` rendered by headless Chromium; its DOM is the process's stdout."""
    return procs.run([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}",
                           f"--virtual-time-budget={budget_ms}", "--dump-dom", url],
                     capture_output=True, text=True, timeout=60)


def _store(max_points=5):
    from controller_node.cli.view import ViewStore
    from controller_node.design.case import load_case

    return ViewStore(load_case(CASE), max_points=max_points)


def test_store_json_is_strict_bounded_and_keeps_texts_as_data():
    from controller_node.cli.view import MAX_EVENTS, ViewStore
    from controller_node.core.negotiation import Attempt, Outcome

    st = _store(max_points=5)
    st.round_asked(np.array([0.01]))
    st.round_answered(np.array([0.1, float("nan")]), np.array([float("inf")]))
    st.round_done(Attempt(np.array([0.01]), np.array([0.1, 0.2]), np.array([0.0]), False, "C is empty", 0, 0.0,
                          float("nan"), Outcome.EMPTY))
    st.round_asked(np.array([0.005]))
    st.round_done(Attempt(np.array([0.005]), np.array([0.05, 0.1]), np.array([0.01]), True, "C is non-empty", 14,
                          0.0, float("nan"), Outcome.ACCEPTED))
    st.begin_loop("loop-1", 2, 1)
    for k in range(12):
        st.point(k, 0.3 * k, np.array([k, float("nan")]), np.array([0.0]), np.array([float("-inf")]))
    events = []
    st.attach_events(events)
    events.append('<script>alert("x")</script> & </li>')
    for i in range(MAX_EVENTS + 20):
        st.event(f"e{i}")
    raw = st.json()
    doc = json.loads(raw, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert b"NaN" not in raw and b"Infinity" not in raw
    r1, r2 = doc["rounds"]
    assert (r1["round"], r1["accepted"], r1["C_empty"]) == (1, False, True)
    assert r2["accepted"] and r2["facets"] == 14 and r2["W_x"] == [0.05, 0.1]
    pts = doc["loops"][0]["points"]
    assert len(pts) == 5 and pts[-1]["k"] == 11                 # bounded: the last N
    assert pts[-1]["x_p"] == [11.0, None] and pts[-1]["du"] == [None]
    assert doc["events"][0]["text"] == '<script>alert("x")</script> & </li>'   # data, escaped by JSON only
    assert len(doc["events"]) <= MAX_EVENTS + 1
    assert doc["case"]["states"]["names"] == ["v_y", "yaw_rate"] and doc["case"]["states"]["units"] == ["m/s", "rad/s"]
    # the page never puts data into innerHTML
    from controller_node.cli.view import page

    html = page().decode()
    assert ".innerHTML" not in html and "insertAdjacentHTML" not in html and "document.write" not in html
    assert "<script src" not in html and "http" not in html.replace(
        "http://www.w3.org/2000/svg", "")
    assert isinstance(st, ViewStore)


def test_view_binds_to_loopback_only():
    from controller_node.cli.view import parse_address, start_view
    from protocol.config import ConfigError

    for bad in ("0.0.0.0:8765", "192.168.1.2:80", "example.org:1", "[::]:80"):
        with pytest.raises(ConfigError, match="127.0.0.1 only"):
            parse_address(bad)
    assert parse_address("127.0.0.1:0") == ("127.0.0.1", 0)
    v = start_view(_store(), "127.0.0.1:0")
    try:
        assert v.server.server_address[0] == "127.0.0.1"
        with urllib.request.urlopen(v.url + "api/state", timeout=5) as r:
            assert r.headers["Content-Type"] == "application/json"
            assert json.loads(r.read())["case"]["name"] == "vehicle_steering"
        with urllib.request.urlopen(v.url, timeout=5) as r:
            assert b"live view" in r.read()
    finally:
        v.close()


def _start_view_run(procs, actuator, tmp_path, hold: float):  # noqa: F811
    """An actuator process and ``controller-node run --view 127.0.0.1:0``; returns (proc, url)."""
    _, port = actuator()
    proc = procs.controller(port, tmp_path / "out", "--designs", "robust", "--contract-deg", "0.3",
                            "--view", "127.0.0.1:0", "--view-hold", f"{hold:g}")
    line = proc.stdout.readline()
    m = re.match(r"live view: (http://127\.0\.0\.1:\d+/)$", line.strip())
    assert m, f"first line {line!r}; stderr {proc.stderr.read() if proc.poll() is not None else ''}"
    return proc, m.group(1)


def _state(url: str) -> dict:
    with urllib.request.urlopen(url + "api/state", timeout=5) as r:
        return json.loads(r.read(), parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))


def _wait_ended(url: str, timeout: float = 30.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        doc = _state(url)
        if doc["status"] == "run ended":
            return doc
        time.sleep(0.2)
    pytest.fail(f"the run did not end within {timeout:g} s: {doc['status']}")


@pytest.fixture
def view_run(procs, actuator, tmp_path):  # noqa: F811
    proc, url = _start_view_run(procs, actuator, tmp_path, hold=15)
    yield proc, url, _wait_ended(url)
    proc.kill()
    proc.wait(5)


def test_a_real_run_served_as_json(view_run):
    proc, url, doc = view_run
    assert doc["case"]["name"] == "vehicle_steering"
    (rnd,) = doc["rounds"]
    assert rnd["accepted"] and rnd["C_empty"] is False and rnd["facets"] == 14
    assert rnd["du_max"] == pytest.approx([math.radians(0.3)])
    # W_x = (0.0178 m/s, 0.0240 rad/s), W_u = 0.0041 rad (README; shared/case-study.md)
    assert rnd["W_x"] == pytest.approx([0.0178, 0.0240], rel=0.01)
    assert rnd["W_u"] == pytest.approx([0.0041], rel=0.01)
    assert rnd["reachable"]["yaw_rate"]["max"] == pytest.approx(0.2616, rel=1e-3)
    (lp,) = doc["loops"]
    assert lp["design"] == "robust" and len(lp["section"]) >= 3
    assert lp["verdict"]["violations"] == 0
    assert len(lp["points"]) > 10
    V = np.array(lp["section"])
    for p in lp["points"]:
        assert len(p["y"]) == 3 and len(p["sec"]) == 2
        # the controller's view of the outputs: y = C_p x_p + D_p v (the vehicle's first output is v_y)
        assert p["y"][0] == pytest.approx(p["x_p"][0])
        # the section's axes: the first referenced signal (yaw rate) and Delta u_1 within the contract
        assert p["sec"][0] == pytest.approx(p["x_p"][1]) and abs(p["sec"][1]) <= rnd["du_max"][0] * (1 + 1e-9)
    assert V[:, 0].min() < 0 < V[:, 0].max()
    assert any("outside C" in e["text"] for e in doc["events"])   # the 0.30 rad/s request
    assert doc["contract"]["W_x"] == pytest.approx(rnd["W_x"])
    assert proc.poll() is None                                     # still holding the page


@needs_chromium
def test_the_page_in_headless_chromium(procs, view_run, tmp_path):
    proc, url, doc = view_run
    profile = tmp_path / "chromium-profile"
    out = _dump_dom(procs, url, profile, 4000)
    dom = out.stdout
    assert "<body" in dom, out.stderr[-2000:]
    body = dom[dom.index("<body"):dom.index("<script")]
    text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", body))
    assert "live view: vehicle_steering" in text
    assert "status: run ended" in text
    # the case's own signal names and units
    for s in ("v_y", "yaw_rate", "alpha_f [rad]", "alpha_r [rad]", "v_y [m/s]", "m/s", "rad/s",
              "equilibrium yaw_rate [rad/s]", "Delta delta [deg]"):
        assert s in text, s
    # the negotiation row: Delta U asked, W_x and W_u answered, C non-empty, reachable setpoints
    rows = re.findall(r'<tr class="round ok">(.*?)</tr>', body, re.S)
    assert len(rows) == 1
    row = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", rows[0]))
    assert "0.3 deg" in row and "v_y 0.01783 m/s" in row and "yaw_rate 0.02404 rad/s" in row
    assert "delta 0.004125 rad" in row and "C non-empty (14 rows): accepted" in row
    assert "yaw_rate in [-0.2616, 0.2616] rad/s" in row
    # the section and the trajectory in it
    assert re.search(r'<polygon id="section-poly" points="[-\d., ]+"', body)
    traj = re.search(r'<polyline id="traj" points="([^"]*)"', body)
    n = len(doc["loops"][0]["points"])
    assert traj and len(traj.group(1).split()) == n > 10
    assert f"trajectory points: {n}" in text
    # outputs against their limits, the bench's verdict, the events
    assert "limits [-0.05, 0.05]" in text
    assert re.search(r"robust-300mdeg-\d+ robust " + str(n) + r" 0 0\.8", text)
    assert "is outside C; tracking the nearest reachable" in text


def test_run_refuses_a_view_on_another_host(tmp_path, capsys):
    from controller_node.cli.main import main

    assert main(["run", "--plant", str(CASE), "--out", str(tmp_path), "--view", "0.0.0.0:8765",
                 "--wait", "0.1"]) == 2
    assert "binds to 127.0.0.1 only" in capsys.readouterr().err


@needs_chromium
def test_peer_and_case_texts_stay_text_in_the_browser(procs, tmp_path):
    """A hostile event text (from a peer) and signal name (from a case file) are shown as text."""
    from controller_node.cli.view import start_view

    st = _store()
    st._case["states"]["names"][0] = '<img src=x onerror="document.title=1">'
    st.begin_loop("loop-1", 2, 1)
    st.event('<b id="injected">bold</b>')
    from controller_node.core.negotiation import Attempt, Outcome

    st.round_asked(np.array([0.01]))
    st.round_answered(np.array([0.1, 0.2]), np.array([0.0]))
    st.round_done(Attempt(np.array([0.01]), np.array([0.1, 0.2]), np.array([0.0]), False, "C is empty", 0, 0.0, 0.0,
                          Outcome.EMPTY))
    st.round_asked(np.array([0.005]))           # a round in flight: asked, not answered yet
    v = start_view(st, "127.0.0.1:0")
    try:
        out = _dump_dom(procs, v.url, tmp_path / "profile", 3000)
    finally:
        v.close()
    dom = out.stdout
    assert "&lt;b id=\"injected\"&gt;bold&lt;/b&gt;" in dom and '<b id="injected">' not in dom
    assert "&lt;img src=x" in dom and "<img" not in dom
    rows = re.findall(r'<tr class="round (\w+)">(.*?)</tr>', dom, re.S)
    assert [c for c, _ in rows] == ["no", "pending"]
    assert "C empty" in rows[0][1] and "waiting for the actuator" in rows[1][1]
