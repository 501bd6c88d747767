"""Shipped cases beyond the vehicle as two real processes over Zenoh on 127.0.0.1: the declared dc
gain crosses the wire (quadruple tank), the outputs carry the case's names, a misspelled key in
the OEM file is refused by both nodes."""

from __future__ import annotations

import json
import sys

import pytest
from helpers import ROOT

from casestudy.processes import free_port, node_env

CASES = ROOT / "cases"


def run_controller(procs, case, port, out, *extra, timeout=240):
    return procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(case),
                      "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
                      "--out", str(out), *extra], env=node_env(), capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("name, contract", [("quadruple_tank", ["0.5", "0.5"]), ("servo", ["10"])])
def test_one_contract_over_zenoh(procs, tmp_path, name, contract):
    case, act = CASES / f"{name}.toml", CASES / f"{name}_actuator.toml"
    port = free_port()
    proc = procs.start_actuator(port, act, case, extra=["--id", name])
    try:
        r = run_controller(procs, case, port, tmp_path, "--id", name, "--designs", "robust", "--contract", *contract)
    finally:
        assert procs.stop(proc) == 0
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["transport"] == "zenoh" and doc["complete"] and doc["case"] == name
    (run,) = doc["runs"]
    assert run["certified"] and run["violations"] == 0 and run["infeasible_steps"] == 0
    assert [float(c) for c in contract] == run["du_max"]
    if name == "quadruple_tank":      # the declared gain, from the declaration over the wire
        assert run["dc_gain"] == [3.33, 3.35] and run["rci_method"] == "implicit"
        assert set(run["W_u_by_input"]) == {"v1", "v2"}
    for f in ("fig2_states.png", "fig3_inputs.png", "fig4_outputs.png", "fig5_rai_section.png"):
        assert (tmp_path / f).exists()


def test_a_misspelled_key_is_refused_by_both_nodes(procs, tmp_path):
    bad = tmp_path / "servo.toml"
    bad.write_text((CASES / "servo.toml").read_text().replace("[constraints]\n", "[constraints]\nx_mx = [1.0]\n"))
    r = run_controller(procs, bad, free_port(), tmp_path, "--wait", "1")
    assert r.returncode == 2 and "x_mx" in r.stderr and "Traceback" not in r.stderr
    a = procs.run([sys.executable, "-m", "actuator_node", "serve", "--actuator", str(CASES / "servo_actuator.toml"),
                   "--bench-case", str(bad), "--listen", f"tcp/127.0.0.1:{free_port()}"],
                  env=node_env(), capture_output=True, text=True, timeout=60)
    assert a.returncode == 2 and "x_mx" in a.stderr and "Traceback" not in a.stderr
