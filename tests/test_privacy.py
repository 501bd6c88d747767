"""Privacy, shown: no actuator parameter or state value crosses Zenoh, and the controller never
imports actuator_node (it runs with actuator_node not importable).

The whole demo (five robust contracts and the nominal one) runs as two processes. A third session
records every publication under ``**``; the nodes' wire taps record every query and reply (which a
subscriber cannot see). The actuator's secrets are its matrices, their derived quantities, and
its state x_a at every sampling instant and on the fine grid, replayed from the recorded commands.
"""

from __future__ import annotations

import ast
import json
import struct
import sys
import time

import msgpack
import numpy as np
import pytest
from helpers import ACTUATOR, CASE, ROOT, zenoh_session
from scipy.linalg import expm

from actuator_node.files import load_actuator
from actuator_node.sim.bench import Bench, load_plant_truth
from casestudy.processes import free_port, node_env
from protocol.keys import Keys

KEYS = Keys()


def floats_in(obj, out: list) -> list:
    if isinstance(obj, float):
        out.append(obj)
    elif isinstance(obj, int) and not isinstance(obj, bool):
        out.append(float(obj))
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            floats_in(v, out)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            floats_in(k, out)
            floats_in(v, out)
    return out


def unpack(payload: bytes):
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return payload.decode("utf-8", "replace")  # events are text


@pytest.fixture(scope="module")
def recorded(module_procs, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("privacy")
    tap_a, tap_c = tmp / "tap_actuator.jsonl", tmp / "tap_controller.jsonl"
    port = free_port()
    act = module_procs.start_actuator(port, ACTUATOR, CASE, env={**node_env(), "CASCADE_WIRE_TAP": str(tap_a)})
    observed: list[tuple[str, bytes]] = []
    obs = zenoh_session(port)
    sub = obs.declare_subscriber("**", lambda s: observed.append((str(s.key_expr), s.payload.to_bytes())))
    try:
        r = module_procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(CASE),
                              "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
                              "--out", str(tmp / "results")],
                             env={**node_env(), "CASCADE_WIRE_TAP": str(tap_c)}, capture_output=True, text=True,
                             timeout=180)
        time.sleep(0.3)
    finally:
        sub.undeclare()
        obs.close()
        status = module_procs.stop(act)
    assert r.returncode == 0, r.stderr
    assert status == 0
    taps = [json.loads(line) for f in (tap_a, tap_c) for line in f.read_text().splitlines()]
    return observed, taps, json.loads((tmp / "results" / "summary.json").read_text())


def secrets(taps) -> dict[str, float]:
    """Actuator parameters, derived quantities, and replayed states (sampled and fine grid)."""
    act = load_actuator(ACTUATOR)
    doc = {}
    for name, M in (("A_a", act.A), ("B_a", act.B), ("C_a", act.C)):
        for i, v in enumerate(np.ravel(M)):
            doc[f"{name}[{i}]"] = v
    wn2 = -act.A[1, 0]
    doc.update({"omega_n": np.sqrt(wn2), "zeta": -act.A[1, 1] / (2 * np.sqrt(wn2)), "omega_n^2": wn2,
                "2 zeta omega_n": -act.A[1, 1]})
    for i, v in enumerate(np.ravel(expm(act.A * 0.3))):
        doc[f"Abar_a[{i}]"] = v
    # replay every loop's commands through the bench to get x_a(k) and the fine grid
    plant = load_plant_truth(CASE)
    loops: dict[str, list] = {}
    for t in taps:
        if t["node"] == "controller" and t["dir"] == "put" and t["key"] == KEYS.command:
            cmd = msgpack.unpackb(bytes.fromhex(t["payload"]))
            loops.setdefault(cmd["loop_id"], []).append(cmd)
    assert len(loops) == 6, f"expected 6 closed loops in the recording, got {len(loops)}"
    for loop_id, cmds in loops.items():
        b = Bench(plant, act, 0.3, substeps=10)
        for cmd in sorted(cmds, key=lambda c: c["k"]):
            for i, v in enumerate(b.x_s[2:]):
                doc[f"{loop_id} x_a{i}({cmd['k']})"] = v
            out = b.apply(cmd["u"])
            for j, v in enumerate(out["u_p_fine"][:, 0]):
                doc[f"{loop_id} u_p({cmd['k']}+{j + 1}/10)"] = v
    # public or trivial values cannot be secrets: (numerically) 0, +-1, and U_a, which the
    # actuator declares; states start at rest, so their first fine-grid values are ~1e-27
    public = {1.0, -1.0, *act.u_min.tolist(), *act.u_max.tolist()}
    return {k: float(v) for k, v in doc.items() if float(v) not in public and abs(v) > 1e-12}


def test_recording_is_complete(recorded):
    observed, taps, _ = recorded
    tapped = {(t["key"], t["payload"]) for t in taps}
    assert observed, "the observer saw nothing"
    missing = [(k, p[:40]) for k, p in observed if (k, p.hex()) not in tapped]
    assert not missing, f"publications not in the wire taps: {missing[:3]}"
    kinds = {t["dir"] for t in taps}
    assert {"query-out", "reply-in", "query-in", "reply-out", "put", "sub-in"} <= kinds


def leaks(payloads: list[bytes], sec: dict[str, float]) -> list[str]:
    """Names of secrets found in the payloads: as a decoded number (within 1e-9 relative) or as
    the bytes of its float64 encoding, or as a telltale word of the actuator's file."""
    values = []
    for p in payloads:
        floats_in(unpack(p), values)
    wire = np.unique(np.array(values)) if values else np.zeros(1)
    names = np.array(list(sec))
    vals = np.array(list(sec.values()))
    idx = np.searchsorted(wire, vals)
    near = np.zeros(vals.size, bool)
    for off in (-1, 0):
        j = np.clip(idx + off, 0, wire.size - 1)
        near |= np.abs(wire[j] - vals) <= 1e-9 * np.abs(vals)
    found = list(names[near])
    blob = b"\n".join(payloads)
    found += [n for n, v in sec.items() if struct.pack(">d", v) in blob]
    text = blob.decode("latin-1").lower()
    found += [w for w in ("zeta", "omega", "0.4851", "4.598", "21.14") if w in text]
    return found


def test_no_actuator_parameter_or_state_crosses_the_wire(recorded):
    observed, taps, _ = recorded
    payloads = [p for _, p in observed] + [bytes.fromhex(t["payload"]) for t in taps]
    sec = secrets(taps)
    assert len(sec) > 1000
    found = leaks(payloads, sec)
    assert not found, f"secret values on the wire: {found[:5]}"


def test_the_leak_detector_detects_a_leak(recorded):
    """Sanity check of the check: a plant state that carried x_a would be caught."""
    _, taps, _ = recorded
    sec = secrets(taps)
    name = next(n for n in sec if " x_a1(" in n)
    from protocol.codec import encode
    from protocol.messages import PlantState

    leaky = encode(PlantState(loop_id="x", seq=0, k=0, t=0.0, x_p=[0.1, sec[name]]))
    assert name in leaks([leaky], sec)
    assert leaks([b"the actuator has zeta 0.4851"], sec)


def test_results_still_complete_without_actuator_data(recorded):
    _, _, doc = recorded
    assert doc["transport"] == "zenoh" and len(doc["runs"]) == 6
    assert all(r["violations"] == 0 for r in doc["runs"] if r["design"] == "robust")
    assert [r["violations"] > 0 for r in doc["runs"] if r["design"] == "nominal"] == [True]


def _imports(path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", ["controller_node", "protocol"])
def test_package_never_imports_actuator_node(package):
    files = list((ROOT / package).rglob("*.py"))
    assert files
    for f in files:
        assert "actuator_node" not in _imports(f), f"{f} imports actuator_node"


BLOCK = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "actuator_node" or name.startswith("actuator_node."):
            raise ImportError("actuator_node is not importable on the controller's side")
sys.meta_path.insert(0, Block())
try:
    import actuator_node
except ImportError:
    pass
else:
    sys.exit("blocker failed")
from controller_node.cli.main import main
rc = main(sys.argv[1:])
assert "actuator_node" not in sys.modules
sys.exit(rc)
"""


def test_controller_runs_with_actuator_node_not_importable(procs, tmp_path):
    port = free_port()
    act = procs.start_actuator(port, ACTUATOR, CASE)
    try:
        r = procs.run([sys.executable, "-c", BLOCK, "run", "--plant", str(CASE), "--connect",
                       f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0", "--designs", "nominal",
                       "--out", str(tmp_path)], env=node_env(), capture_output=True, text=True, timeout=120)
    finally:
        assert procs.stop(act) == 0
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["transport"] == "zenoh"
