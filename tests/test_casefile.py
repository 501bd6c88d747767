"""The case file format (docs/cases.md): every key checked, on both sides, with errors that name it."""

from __future__ import annotations

import re

import numpy as np
import pytest
from helpers import CASE

from actuator_node.sim.bench import load_bench_case
from controller_node.design.case import load_case
from protocol.config import ConfigError

BASE = CASE.read_text()


def variant(tmp_path, edits=(), append: str = "", name: str = "case.toml"):
    text = BASE
    for pat, rep in edits:
        new = re.sub(pat, rep, text, count=1, flags=re.M)
        assert new != text, f"pattern {pat!r} did not match"
        text = new
    p = tmp_path / name
    p.write_text(text + append)
    return p


def error_of(path, loader=load_case) -> str:
    with pytest.raises(ConfigError) as exc:
        loader(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_vehicle_file_keeps_its_meaning():
    c = load_case(CASE)
    assert c.contracts_unit == "deg"
    assert [float(np.rad2deg(d[0])) for d in c.du_max_list] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    assert np.rad2deg(c.nominal_du_max[0]) == pytest.approx(0.3)
    np.testing.assert_array_equal(c.y_max, [1.0, 0.05, 0.05])
    np.testing.assert_array_equal(c.u_max, [0.5])
    assert c.ref_index == 1 and c.reference(3.1) == 0.3 and c.steps == 34
    assert c.report["inputs_figure"] == "fig3_steering.png"


@pytest.mark.parametrize("edits, append, needle", [
    pytest.param([(r"^case = .*$", 'case = "v"\ncolour = "red"')], "", "unknown key colour", id="top-level"),
    pytest.param([(r"^\[constraints\]$", "[constraints]\ny_mni = [0.0, 0.0, 0.0]")], "", "did you mean 'y_min'",
                 id="constraints-typo"),
    pytest.param([(r"^\[plant\]$", "[plant]\nE = [[1.0]]")], "", "unknown key plant.E", id="plant"),
    pytest.param([(r"^ts = .*$", "ts = 0.3\nhorizn = 10")], "", "did you mean 'horizon'", id="controller"),
    pytest.param([(r"^\[negotiation\]$", "[negotiation]\nstrategy = 'x'")], "", "unknown key negotiation.strategy",
                 id="negotiation"),
    pytest.param([(r"^yaw_rate = ", "yaw_rat = ")], "", "did you mean 'yaw_rate'", id="reference-name"),
    pytest.param([], "\n[reference.weights]\nyaw = 1.0\n", "reference.weights.yaw", id="weight-name"),
    pytest.param([(r"^yaw_rate = .*$", 'state = "yawrate"\nvalue = [0.0, 0.1, 0.3, -0.2]')], "",
                 "reference.state: 'yawrate'", id="misspelled-reference-state"),
    pytest.param([(r"^yaw_rate = .*$", "value = [0.0, 0.1, 0.3, -0.2]")], "", "reference.state", id="value-without-state"),
    pytest.param([(r"^yaw_rate = .*$", "yaw_rate = [0.0, 0.1]")], "", "reference.yaw_rate: expected 4", id="ref-length"),
    pytest.param([(r"^outputs_figure = .*$", 'outputs_figure = "../x.png"')], "", "report.outputs_figure",
                 id="report-path"),
    pytest.param([(r"^\[report\]$", "[report]\ncolour = 1")], "", "unknown key report.colour", id="report-key"),
    pytest.param([(r"^du_max_deg = .*$", "du_max_deg = [0.1]\ndu_max = [0.001]")], "", "not both", id="both-du"),
    pytest.param([(r"^du_max_deg = .*$", "du_max = [0.001, 0.002]")], "", "[[0.001], [0.002]", id="du-ambiguous"),
    pytest.param([(r"^du_max_deg = .*$", "du_max = [-0.001]")], "", "negotiation.du_max: every bound", id="du-neg"),
    pytest.param([(r"^input_units = .*$", 'input_units = ["V"]')], "", "degrees are for angle commands",
                 id="deg-for-volts"),
    pytest.param([(r"^state_names = .*$", 'state_names = ["v_y", "v_y"]')], "", "appears twice", id="dup-name"),
    pytest.param([(r"^state_names = .*$", 'state_names = ["v y", "r"]')], "", "not a valid name", id="bad-name"),
    pytest.param([(r"^u_max = .*$", "u_max = [0.5]\nu_min = [0.6]")], "", "u_min[0] = 0.6 must be <", id="u-order"),
    pytest.param([(r"^y_max = .*$", "y_min = [0.0, 0.0, 0.0]")], "", "y_min: given without", id="ymin-alone"),
    pytest.param([(r"^y_max = .*$", "y_max = [1.0, nan, 0.05]")], "", "contains NaN", id="y-nan"),
    pytest.param([(r"^\[constraints\]$", "[constraints]\nH_y = [[1.0, 0.0, 0.0]]")], "", "give both", id="H-alone"),
    pytest.param([(r"^rci_method = .*$|^R = .*$", 'R = [100.0]\nrci_method = "fast"')], "",
                 "controller.rci_method", id="method"),
    pytest.param([(r"^R = .*$", 'R = [100.0]\nmpc_solver = "osqp"')], "", "controller.mpc_solver", id="solver"),
    pytest.param([(r"^R = .*$", 'R = [100.0]\nprune = "maybe"')], "", "controller.prune", id="prune"),
])
def test_bad_key_or_name_is_an_error_naming_it(tmp_path, edits, append, needle):
    msg = error_of(variant(tmp_path, edits, append))
    assert needle in msg, msg


def test_the_bench_refuses_the_same_mistakes(tmp_path):
    """Strict on both sides: the actuator node's bench reads the OEM file through the same reader."""
    p = variant(tmp_path, [(r"^\[constraints\]$", "[constraints]\ny_mni = [0.0, 0.0, 0.0]")])
    assert "y_mni" in error_of(p, load_bench_case)


def test_asymmetric_infinite_and_polytopic_bounds(tmp_path):
    p = variant(tmp_path, [(r"^y_max = .*$", "y_min = [-1.0, -0.05, -inf]\ny_max = [0.5, 0.05, 0.05]\n"
                            "x_min = [-inf, -0.4]\nx_max = [inf, 0.4]\nH_y = [[1.0, 1.0, 0.0]]\nh_y = [0.9]")])
    c = load_case(p)
    np.testing.assert_array_equal(c.y_lo, [-1.0, -0.05, -np.inf])
    lim = c.limits(None, (np.array([-0.3]), np.array([0.4])))
    # rows: 3 upper output bounds, 2 lower (the -inf one gives none), the general row; 2 state rows
    assert lim.H_y.shape == (6, 3) and lim.H_x.shape == (2, 2)
    np.testing.assert_array_equal(lim.u_lo, [-0.3])
    np.testing.assert_array_equal(lim.u_hi, [0.4])
    with pytest.raises(ConfigError, match="not symmetric"):
        _ = c.y_max
    bc = load_bench_case(p)
    assert bc.names == ("v_y", "alpha_f", "alpha_r", "delta", "yaw_rate", "H_y[0]")


def test_contracts_in_command_units_and_several_references(tmp_path):
    p = variant(tmp_path, [(r"^du_max_deg = .*$", "du_max = [[0.002], [0.004]]"),
                           (r"^nominal_du_max_deg = .*$", "nominal_du_max = [0.003]"),
                           (r"^yaw_rate = .*$", "yaw_rate = [0.0, 0.1, 0.3, -0.2]\nalpha_r = [0.0, 0.0, 0.01, 0.0]"),
                           # the switching run's own reference names every referenced signal too
                           (r"^yaw_rate = \[0.0, 0.275, -0.1\]$", "yaw_rate = [0.0, 0.275, -0.1]\nalpha_r = [0.0, 0.0, 0.0]")],
                append="\n[reference.weights]\nyaw_rate = 2.0\ndelta = 0.5\n")
    c = load_case(p)
    assert c.contracts_unit == "command"
    assert [d.tolist() for d in c.du_max_list] == [[0.002], [0.004]]
    assert c.nominal_du_max.tolist() == [0.003]
    assert [(s.name, s.kind, s.index) for s in c.references] == [("yaw_rate", "state", 1), ("alpha_r", "output", 2)]
    np.testing.assert_array_equal(c.reference_values(3.5), [0.3, 0.01])
    assert c.weights == {"yaw_rate": 2.0, "delta": 0.5}


def test_single_contract_for_two_inputs_and_dc_gain_mapping(tmp_path):
    text = """
[plant]
state_names = ["h1", "h2"]
input_names = ["v1", "v2"]
output_names = ["h1", "h2"]
input_units = ["V", "V"]
A = [[-0.1, 0.0], [0.0, -0.2]]
B = [[1.0, 0.0], [0.0, 1.0]]
C = [[1.0, 0.0], [0.0, 1.0]]
[constraints]
u_min = [-2.0, -4.0]
u_max = [6.0, 8.0]
y_min = [-5.0, -5.0]
y_max = [5.0, 5.0]
[controller]
ts = 1.0
horizon = 5
Q = [1.0, 1.0, 0.0, 0.0]
R = [1.0, 1.0]
[negotiation]
du_max = [0.5, 0.25]
[reference]
t = [0.0, 10.0]
t_end = 20.0
h1 = [0.0, 1.0]
"""
    p = tmp_path / "two.toml"
    p.write_text(text)
    c = load_case(p)
    assert [d.tolist() for d in c.du_max_list] == [[0.5, 0.25]] and c.nominal_du_max is None
    lo, hi = c.input_range([2.0, -4.0])          # K_a u in U_p, a negative gain swaps the ends
    np.testing.assert_allclose(lo, [-1.0, -2.0])
    np.testing.assert_allclose(hi, [3.0, 1.0])
    P = c.model_plant([2.0, -4.0])
    np.testing.assert_allclose(P.B, [[2.0, 0.0], [0.0, -4.0]])
    np.testing.assert_allclose(P.B_physical, c.plant.B)


def test_switching_table(tmp_path):
    """[switching] (issue 9): two contracts, the second smaller; its own reference all or nothing."""
    c = load_case(variant(tmp_path))
    assert np.allclose(np.rad2deg(c.switching.du_fast), [0.5]) and np.allclose(np.rad2deg(c.switching.du_slow), [0.1])
    assert c.switching.t_end == 20.0 and c.switching.references[0].values.tolist() == [0.0, 0.275, -0.1]
    cases = [
        ((r"^du_max_deg = \[0.5, 0.1\].*$", "du_max_deg = [0.1, 0.5]"), "smaller than the first"),
        ((r"^du_max_deg = \[0.5, 0.1\].*$", "du_max_deg = [0.5, 0.1, 0.05]"), "expected two contracts"),
        ((r"^du_max_deg = \[0.5, 0.1\].*$", "du_max_deg = [0.5, -0.1]"), "switching.du_max_deg[1]"),
        ((r"^t_end = 20.0$", "t_ned = 20.0"), "did you mean 't_end'"),
        ((r"^yaw_rate = \[0.0, 0.275, -0.1\]$", "yaw_rate = [0.0, 0.275]"), "switching.yaw_rate"),
        ((r"^yaw_rate = \[0.0, 0.275, -0.1\]$", "yawrate = [0.0, 0.275, -0.1]"), "yawrate"),
    ]
    for edit, text in cases:
        msg = error_of(variant(tmp_path, [edit]))
        assert text in msg, msg
    # no reference of its own: the case's [reference]
    p = variant(tmp_path, [(r"^t = \[0.0, 0.5, 12.0\]\n", ""), (r"^yaw_rate = \[0.0, 0.275, -0.1\]\n", ""),
                           (r"^t_end = 20.0\n", "")])
    assert load_case(p).switching.ref_t is None

