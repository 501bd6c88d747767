"""The kernel trace markers of the lockstep loop (protocol.trace) and benchmarks/trace_loop.py,
which reads where a step's latency goes from them (docs/latency.md).

The test of a real traced loop writes the kernel's trace settings (root, tracefs mounted): it
runs only when asked for, alone (``make test-privileged``); the others need no kernel."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import sys

import pytest
from helpers import ROOT

# benchmarks/trace_loop.py as a module, without putting benchmarks/ on sys.path (importing it
# changes nothing: its CASCADE_TRACE and sys.path are set in main() and when run as a script)
_spec = importlib.util.spec_from_file_location("trace_loop", ROOT / "benchmarks" / "trace_loop.py")
trace_loop = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(trace_loop)

STAGES = ("B_pub", "C_got", "C_dec", "C_tag", "C_step", "C_enc", "C_sent", "B_recv")


def test_importing_trace_loop_changes_nothing(procs):
    """Importing benchmarks/trace_loop.py (as this file does) sets no environment variable and no
    sys.path entry: before, its CASCADE_TRACE=1 reached every later test of the process."""
    code = ("import importlib.util, os, sys; before = (dict(os.environ), list(sys.path)); "
            "spec = importlib.util.spec_from_file_location('trace_loop', %r); "
            "spec.loader.exec_module(importlib.util.module_from_spec(spec)); "
            "print((dict(os.environ), list(sys.path)) == before)" % str(ROOT / "benchmarks" / "trace_loop.py"))
    out = procs.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.split() == ["True"], out.stderr


def test_tracefs_ready_only_looks(monkeypatch, tmp_path):
    """tracefs_ready() mounts nothing: without tracefs it says how to mount it, and leaves it so."""
    monkeypatch.setattr(trace_loop, "TRACEFS", tmp_path / "tracing")
    calls = []
    monkeypatch.setattr(os, "system", lambda cmd: calls.append(cmd) or 0)
    why = trace_loop.tracefs_ready()
    assert calls == [] and not (tmp_path / "tracing").exists()
    if os.geteuid() == 0:
        where = tmp_path / "tracing"
        assert why == f"no tracefs at {where} (mount it first: mount -t tracefs nodev {where})"
    else:
        assert why == "needs root (the kernel's trace is root's)"


def test_markers_are_off_unless_asked_for(procs):
    env = {k: v for k, v in os.environ.items() if k != "CASCADE_TRACE"}
    code = ("import protocol.trace as t; t.mark('x'); print(t.ON, t.STAGES == %r)" % (STAGES,))
    for value in (None, "", "0"):
        if value is not None:
            env["CASCADE_TRACE"] = value
        out = procs.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                        timeout=60)
        assert out.returncode == 0 and out.stdout.split() == ["False", "True"], (value, out.stderr)


def test_steps_are_taken_only_whole_and_in_order():
    t = iter(range(100))
    whole = [(next(t), s) for s in STAGES]
    off_lane = [(next(t), s) for s in STAGES if s != "C_tag"]        # a state the full rules judged
    cut = [(next(t), s) for s in STAGES[:3]]                           # a step that never ended
    again = [(next(t), s) for s in STAGES]
    noise = [(next(t), "C_step")]                                      # e.g. the first command's
    steps, partial = trace_loop.steps_of(noise + whole + off_lane + cut + again, STAGES)
    assert [list(s) for s in steps] == [list(STAGES)] * 2
    assert [s["B_pub"] for s in steps] == [whole[0][0], again[0][0]]
    assert partial == 2


def test_a_chain_merges_repeats_and_keeps_to_its_window():
    sw = [(1.0, "tx-0"), (2.0, "tx-0"), (3.0, "net-0"), (4.0, "python"), (9.0, "rx-0")]
    assert trace_loop.chain(sw, 0.5, 5.0) == ("tx-0", "net-0", "python")
    assert trace_loop.chain(sw, 5.0, 8.0) == ()


def _tracing_state() -> tuple[str, ...]:
    tf = trace_loop.TRACEFS
    return tuple((tf / f).read_text().strip() for f in
                 ("tracing_on", "buffer_size_kb", *(f"events/{e}/enable" for e in trace_loop.EVENTS)))


@pytest.mark.privileged("CASCADE_TEST_KERNEL_TRACE", "writes the kernel's trace settings (root, tracefs mounted)")
def test_trace_of_a_real_loop_shows_every_stage(procs):
    """Two real processes, a lockstep loop of the vehicle case, the kernel's trace: every step's
    stages are found in order, the controller's share is inside the whole, and the tracing is
    left as it was found. Needs root and a mounted tracefs (skipped otherwise; nothing mounts it)."""
    why = trace_loop.tracefs_ready()
    if why is not None:
        pytest.skip(why)
    before = _tracing_state()
    out = procs.run([sys.executable, str(ROOT / "benchmarks" / "trace_loop.py"), "--loops", "1", "--steps", "12",
                     "--floor", "50"],
                    cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-3000:]
    assert _tracing_state() == before
    text = out.stdout
    m = re.search(r"traced: (\d+) complete steps of 1 x 12", text)
    assert m and int(m.group(1)) >= 8, text
    values = {}
    for line in text.splitlines():
        v = re.match(r"\s+(.+?)\s+([\d.]+) us$", line)
        if v:
            values[v.group(1)] = float(v.group(2))
    assert len(values) == 9 and all(x > 0 for x in values.values()), text
    whole = values["bench put -> command at the bench (what make bench measures)"]
    assert values["of which the controller (arrival -> after its put)"] < whole
    assert re.search(r"state's hop: median \d+ context switches; most common threads: \S", text), text
    assert re.search(r"The floor, traced: 50 round trips, median [\d.]+ us, \d+ context switches", text), text


def test_trace_loop_says_why_it_cannot_trace(procs):
    """Run by another user than root: exit 2 and the reason, before anything starts."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "trace_loop.py")]
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("root here, and no setpriv to run as another user")
        cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", *cmd]
    out = procs.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip() == "trace_loop: cannot trace here: needs root (the kernel's trace is root's)"
