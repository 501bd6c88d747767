"""Composition (issue 9, item 2): the quadruple tank with its two pumps from two vendors.

The error sets compose (W_x = W_x^1 + W_x^2 through each vendor's own column of B_p, checked
against the simulated true two-pump cascade), the case file's [composition] is validated, a
vendor whose actuator has the wrong number of inputs is refused, and the whole case runs as four
real processes over Zenoh (two vendors, the bench, the controller) with no violation. The bench
opens a session only for a composite contract that every vendor confirms holding."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from helpers import ROOT, ask, wait_alive, zenoh_session

from actuator_node.core.error_sets import error_sets
from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from actuator_node.node.composite import compose_actuators
from actuator_node.sim.bench import Bench, load_plant_truth, zoh
from casestudy.cases import local_parts, supplier_files
from casestudy.composition import start_composite
from casestudy.processes import free_port, node_env
from controller_node.core.negotiation import NegotiationError
from controller_node.design.build import negotiate_design
from controller_node.design.case import load_case
from controller_node.node.composition import CompositePort
from protocol.casefile import parse_case, read_case_file
from protocol.codec import encode
from protocol.config import ConfigError, load_toml
from protocol.keys import Keys
from protocol.messages import CompositeAcceptance, ErrorSetReply, SupplierTerms

CASE = ROOT / "cases" / "quadruple_tank_two_vendors.toml"
FILES = supplier_files(CASE)
DU = np.array([0.5, 0.5])


def _truth():
    cf = read_case_file(CASE)
    models = {sid: load_actuator(f) for sid, f in FILES.items()}
    return cf, models, compose_actuators(cf.composition, models)


def _w_x(bench: Bench, A_m, B_m, K, dus) -> np.ndarray:
    """Run the true cascade under the command steps ``dus``; the realised w_x(k) of (10) per step."""
    u = np.zeros(bench.m)
    out = []
    for du in dus:
        x0 = bench.x_p
        u = u + du
        bench.apply(u)
        out.append(bench.x_p - A_m @ x0 - B_m @ (K * u))
    return np.array(out)


def test_composed_error_sets_bound_the_true_two_pump_cascade_and_are_tight():
    cf, models, truth = _truth()
    A_p, B_p = cf.A, cf.B
    ts = cf.ts
    comp = cf.composition
    # each vendor declares through its own column of B_p; the composition is their sum
    parts = [error_sets(models[s.id], A_p, B_p[:, list(s.inputs)], ts, DU[list(s.inputs)]) for s in comp.suppliers]
    W_x = sum(p.W_x for p in parts)
    W_u = np.concatenate([p.W_u for p in parts])
    # superposition: the same as the error sets of both pumps as one actuator on the whole B_p
    both = error_sets(truth, A_p, B_p, ts, DU)
    np.testing.assert_allclose(W_x, both.W_x, rtol=1e-9)
    np.testing.assert_allclose(W_u, both.W_u, rtol=1e-9)
    # pump 1 fills tanks 1 and 4 (and 2 through 4), pump 2 tanks 2 and 3 (and 1 through 3): the
    # levels h1, h2 carry both vendors' errors, h3 only vendor B's, h4 only vendor A's
    assert np.all(parts[0].W_x[[0, 1, 3]] > 0) and parts[0].W_x[2] == 0
    assert np.all(parts[1].W_x[[0, 1, 2]] > 0) and parts[1].W_x[3] == 0

    A_m, B_m = zoh(A_p, B_p, ts)
    K = truth.dc_gain
    plant = load_plant_truth(CASE)
    rng = np.random.default_rng(9)
    worst = np.zeros_like(W_x)
    for _ in range(20):                          # random steps within Delta U (and at its corners)
        dus = rng.uniform(-1, 1, size=(60, 2)) * DU
        corner = rng.random(60) < 0.5
        dus[corner] = np.where(dus[corner] >= 0, 1.0, -1.0) * DU
        w = np.abs(_w_x(Bench(plant, truth, ts, substeps=1), A_m, B_m, K, dus))
        assert np.all(w <= W_x * (1 + 1e-9) + 1e-12), (w.max(axis=0), W_x)
        worst = np.maximum(worst, w.max(axis=0))
    assert np.all(worst >= 0.5 * W_x), worst / W_x

    # the worst-case sign sequence of each state attains the composed bound (both vendors at once)
    T = 40
    H = np.zeros((T, len(W_x), 2))               # impulse response of w_x to a unit step on each channel
    for c in range(2):
        dus = np.zeros((T, 2))
        dus[0, c] = 1.0
        H[:, :, c] = _w_x(Bench(plant, truth, ts, substeps=1), A_m, B_m, K, dus)
    for j in range(len(W_x)):
        dus = (np.sign(H[::-1, j, :]) * DU)      # Delta u(k - t) = du_max sign(H_t[j, :])
        w = _w_x(Bench(plant, truth, ts, substeps=1), A_m, B_m, K, dus)[-1, j]
        assert abs(w) == pytest.approx(W_x[j], rel=1e-3)


def test_in_process_negotiation_composes_both_vendors():
    case = load_case(CASE)
    truth, make_port = local_parts(CASE)
    port = make_port()
    model, neg = negotiate_design(case, port, DU, "robust", progress=False)
    assert neg.rci.certified and not neg.rci.empty
    assert model.sampled.plant.input_gain.tolist() == [3.33, 3.35]      # each vendor's declared gain
    np.testing.assert_allclose(neg.contract.u_lo, [-3.0, -3.0])
    np.testing.assert_allclose(neg.contract.u_hi, [7.0, 6.0])          # vendor B's amplifier: 9 V
    ans = port.answers[(tuple(DU), case.ts)]
    np.testing.assert_allclose(neg.contract.W_x, ans[0].W_x + ans[1].W_x)
    np.testing.assert_allclose(neg.contract.W_u, [ans[0].W_u[0], ans[1].W_u[0]])


def test_a_vendor_with_the_wrong_number_of_inputs_is_refused():
    cf = read_case_file(CASE)
    two_pumps = load_actuator(ROOT / "cases" / "quadruple_tank_actuator.toml")
    port = CompositePort(cf.composition, {"pump_a": LocalActuatorPort(load_actuator(FILES["pump_a"])),
                                          "pump_b": LocalActuatorPort(two_pumps)}, 4, cf.input_names)
    with pytest.raises(NegotiationError, match=r"supplier 'pump_b' \(input v2\) declares an actuator with 2 "
                                               r"input\(s\); the case assigns it 1"):
        negotiate_design(load_case(CASE), port, DU, "robust", progress=False)
    with pytest.raises(ConfigError, match="--bench-actuator pump_b: the actuator has 2 input"):
        compose_actuators(cf.composition, {"pump_a": load_actuator(FILES["pump_a"]), "pump_b": two_pumps})


def _with_composition(text: str):
    doc = load_toml(CASE)
    doc["composition"] = __import__("tomllib").loads(text)["composition"]
    return doc


BAD = [
    ("twice", 'suppliers = [{id = "a", inputs = ["v1"]}, {id = "b", inputs = ["v1", "v2"]}]',
     "input 'v1' is already driven by supplier 'a'; every input is driven by exactly one supplier"),
    ("missing", 'suppliers = [{id = "a", inputs = ["v1"]}]', "input 'v2' is driven by no supplier"),
    ("unknown input", 'suppliers = [{id = "a", inputs = ["v1"]}, {id = "b", inputs = ["v3"]}]',
     "'v3' is not an input of the plant; inputs: v1, v2"),
    ("index out of range", 'suppliers = [{id = "a", inputs = [0]}, {id = "b", inputs = [2]}]',
     "index 2 is out of range; the plant has 2 input(s)"),
    ("same supplier twice", 'suppliers = [{id = "a", inputs = ["v1"]}, {id = "a", inputs = ["v2"]}]',
     "supplier 'a' is listed twice"),
    ("bad id", 'suppliers = [{id = "a/b", inputs = ["v1"]}, {id = "b", inputs = ["v2"]}]',
     "composition.suppliers[0].id 'a/b' must be 1 to 64 characters"),
    ("no id", 'suppliers = [{inputs = ["v1"]}, {id = "b", inputs = ["v2"]}]', "composition.suppliers[0].id: missing"),
    ("unknown key", 'suppliers = [{id = "a", inputs = ["v1"], input = 1}, {id = "b", inputs = ["v2"]}]',
     "unknown key composition.suppliers[0].input"),
    ("bench is a supplier", 'bench = "a"\nsuppliers = [{id = "a", inputs = ["v1"]}, {id = "b", inputs = ["v2"]}]',
     "'a' is also composition.bench"),
    ("no suppliers", 'bench = "rig"', "composition.suppliers: expected one or more"),
]


@pytest.mark.parametrize("name, text, needle", BAD, ids=[b[0] for b in BAD])
def test_bad_composition_tables_are_refused_clearly(name, text, needle):
    with pytest.raises(ConfigError) as exc:
        parse_case(_with_composition("[composition]\n" + text), str(CASE))
    assert needle in str(exc.value)


def test_bad_composite_case_and_bench_flags_exit_2(procs, tmp_path):
    bad = tmp_path / "two.toml"
    bad.write_text(CASE.read_text().replace('inputs = ["v2"]', 'inputs = ["v1"]'))
    r = procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(bad), "--wait", "1",
                   "--out", str(tmp_path)], env=node_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "already driven by supplier 'pump_a'" in r.stderr and "Traceback" not in r.stderr
    r = procs.run([sys.executable, "-m", "actuator_node", "bench", "--bench-case", str(CASE),
                   "--bench-actuator", f"pump_a={FILES['pump_a']}", "--bench-actuator", f"pump_c={FILES['pump_b']}"],
                  env=node_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "'pump_c' is not a supplier of the case; suppliers: pump_a, pump_b" in r.stderr


# --- real processes over Zenoh ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def nodes(module_procs):
    """casestudy.composition.start_composite (what make demo runs), its processes owned here."""
    env = node_env()
    ports = {"pump_a": free_port(), "pump_b": free_port()}
    started, eps = start_composite(CASE, env, ports, free_port())
    for p in started:
        module_procs.adopt(p)
    yield started, eps, ports
    for p in started:
        assert module_procs.stop(p) == 0, "a node did not stop cleanly on SIGTERM"


def _controller(procs, case, eps, out, *extra):
    cmd = [sys.executable, "-m", "controller_node", "run", "--plant", str(case), "--listen", "tcp/127.0.0.1:0",
           "--out", str(out), "--wait", "10", *extra]
    for ep in eps:
        cmd += ["--connect", ep]
    return procs.run(cmd, env=node_env(), capture_output=True, text=True, timeout=180)


def test_two_vendors_and_the_bench_over_zenoh_no_violation(procs, nodes, tmp_path):
    _, eps, _ = nodes
    r = _controller(procs, CASE, eps, tmp_path, "--designs", "robust", "--contract", "0.5", "0.5")
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["transport"] == "zenoh" and doc["complete"] and doc["case"] == "quadruple_tank_two_vendors"
    (run,) = doc["runs"]
    assert run["certified"] and run["violations"] == 0 and run["infeasible_steps"] == 0
    assert run["bench_contract_breaches"] == 0 and run["contract_monitor"]["breaches"] == 0
    assert run["commands_not_applied"] == 0 and run["dc_gain"] == [3.33, 3.35]
    # what crossed the wire composes to what each vendor computes privately
    cf, models, _ = _truth()
    parts = [error_sets(models[s.id], cf.A, cf.B[:, list(s.inputs)], cf.ts, DU[list(s.inputs)])
             for s in cf.composition.suppliers]
    np.testing.assert_allclose(run["W_x"], parts[0].W_x + parts[1].W_x, rtol=1e-12)
    np.testing.assert_allclose(run["W_u"], [parts[0].W_u[0], parts[1].W_u[0]], rtol=1e-12)
    # the loop used the composed W_x: the realised one-step errors stay inside it, and come close
    assert 0.5 < run["contract_monitor"]["worst_ratio"] <= 1 + 1e-9


def test_the_bench_refuses_a_contract_no_vendor_holds(nodes):
    """A third peer asks the bench for a session with a made-up, huge Delta U: FORBIDDEN; with a
    vendor's genuine reply it never accepted: FORBIDDEN too."""
    _, eps, ports = nodes
    bench = Keys("cascade", "tank_rig")
    s = zenoh_session(int(eps[-1].rsplit(":", 1)[1]))
    try:
        wait_alive(s, bench.liveliness)
        fake = [ErrorSetReply(request_id=f"r{i}", du_max=[100.0], ts=5.0, W_x=[0.0] * 4, W_u=[0.0], truncation=1,
                              tail_bound=0.0) for i in (0, 1)]
        acc = CompositeAcceptance(ts=5.0, controller_id="intruder", parts=[
            SupplierTerms(supplier_id="pump_a", inputs=[0], reply=fake[0]),
            SupplierTerms(supplier_id="pump_b", inputs=[1], reply=fake[1])])
        kind, err = ask(s, bench.contract, encode(acc), timeout=15)
        assert kind == "err" and err.code == "FORBIDDEN" and "holds no contract for controller 'intruder'" in err.message
        # wrong channels: refused before any vendor is asked
        swapped = CompositeAcceptance(ts=5.0, parts=[SupplierTerms(supplier_id="pump_a", inputs=[1], reply=fake[0]),
                                                     SupplierTerms(supplier_id="pump_b", inputs=[0], reply=fake[1])])
        kind, err = ask(s, bench.contract, encode(swapped), timeout=15)
        assert kind == "err" and err.code == "BAD_VALUE" and "this plant's are" in err.message
    finally:
        s.close()


def test_a_vendor_node_with_two_inputs_is_refused_over_zenoh(procs, nodes, tmp_path):
    _, eps, _ = nodes
    port = free_port()
    wide = procs.start_actuator(port, ROOT / "cases" / "quadruple_tank_actuator.toml",
                                ROOT / "cases" / "quadruple_tank.toml", extra=["--id", "pump_wide"])
    try:
        case = tmp_path / "wide.toml"
        case.write_text(CASE.read_text().replace('id = "pump_b"', 'id = "pump_wide"'))
        r = _controller(procs, case, eps + [f"tcp/127.0.0.1:{port}"], tmp_path, "--designs", "robust", "--contract", "0.5")
    finally:
        assert procs.stop(wide) == 0
    assert r.returncode == 4, r.stderr
    assert "supplier 'pump_wide' (input v2) declares an actuator with 2 input(s); the case assigns it 1" in r.stderr


def test_inter_sample_bounds_compose_per_cell():
    """Between sampling instants the composition is a bound too: per cell, the sum of the vendors'
    worst cases covers the worst case of both pumps as one actuator (and W_u stacks)."""
    cf, models, truth = _truth()
    port = CompositePort(cf.composition, {sid: LocalActuatorPort(a) for sid, a in models.items()}, 4, cf.input_names)
    ans = port.error_sets(DU, cf.ts, cf.A, cf.B, intersample=8)
    both = LocalActuatorPort(truth).error_sets(DU, cf.ts, cf.A, cf.B, intersample=8)
    assert ans.W_x_inter.shape == (8, 4) and ans.W_u_inter.shape == (8, 2)
    assert np.all(both.W_x_inter <= ans.W_x_inter * (1 + 1e-9) + 1e-15)
    np.testing.assert_allclose(ans.W_u_inter, both.W_u_inter, rtol=1e-9, atol=1e-15)
    assert np.all(ans.W_x_inter[-1] >= ans.W_x * (1 - 1e-9))   # the last cell ends at the sampling instant
