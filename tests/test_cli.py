"""The two command lines as real processes: good calls print JSON, bad input gives exit status 2
and exactly one line on stderr that names the offending field or flag (never a traceback)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ACT = ROOT / "cases" / "steering_actuator.toml"
CASE = ROOT / "cases" / "vehicle_steering.toml"

# case-study.md, "Reference numbers": at Delta u_max = 0.3 degree (0.005236 rad)
REF_DU = 0.005236
REF_WX = (0.0178, 0.0240)
REF_WU = 0.0041
REF_MAX_EQ = 0.2618  # largest yaw-rate equilibrium in C for the 0.3 degree contract
REF_MAX_EQ_NOMINAL = 0.285  # the same without error sets


def run(procs, module: str, *args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return procs.run(
        [sys.executable, "-m", module, *map(str, args)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )


def strict_json(text: str) -> dict:
    """Parse standard JSON only (Python's json would also accept NaN and Infinity)."""
    def reject(name):
        raise ValueError(f"not JSON: {name}")
    return json.loads(text, parse_constant=reject)


def assert_one_line_error(res: subprocess.CompletedProcess, *needles: str) -> str:
    assert res.returncode == 2, f"exit {res.returncode}\nstdout: {res.stdout}\nstderr: {res.stderr}"
    assert "Traceback" not in res.stderr, res.stderr
    lines = res.stderr.splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{res.stderr}"
    assert res.stdout == ""
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    return lines[0]


def variant(tmp_path: Path, src: Path, edits, name: str = "variant.toml") -> Path:
    """Copy ``src`` with each (regex, replacement) applied to exactly one line."""
    text = src.read_text()
    for pattern, repl in edits:
        text, n = re.subn(pattern, repl, text, count=1, flags=re.M)
        assert n == 1, f"edit {pattern!r} did not match {src.name}"
    out = tmp_path / name
    out.write_text(text)
    return out


# actuator-node error-sets ----------------------------------------------------------------------

def error_sets_args(act=ACT, plant=CASE, ts="0.3", du=("0.005",)):
    return ["error-sets", "--actuator", act, "--plant", plant, "--ts", ts, "--du-max", *du]


def error_sets_json(procs, du: float) -> dict:
    res = run(procs, "actuator_node", *error_sets_args(du=(repr(du),)))
    assert res.returncode == 0, res.stderr
    return strict_json(res.stdout)


def test_error_sets_good_call_matches_reference_numbers(procs):
    doc = error_sets_json(procs, 0.005)
    assert len(doc["W_x"]) == 2 and len(doc["W_u"]) == 1 and len(doc["W_x_paper"]) == 2
    scale = 0.005 / REF_DU
    assert doc["W_x"][0] == pytest.approx(REF_WX[0] * scale, rel=0.01)
    assert doc["W_x"][1] == pytest.approx(REF_WX[1] * scale, rel=0.01)
    assert doc["W_u"][0] == pytest.approx(REF_WU * scale, rel=0.01)
    # the exact l1 bound is never larger than the paper's M_s + M_c form (case-study.md, item 4)
    assert all(w <= p for w, p in zip(doc["W_x"], doc["W_x_paper"]))


def test_error_sets_are_linear_in_du_max(procs):
    one, two = error_sets_json(procs, 0.005), error_sets_json(procs, 0.010)
    for key in ("W_x", "W_u", "W_x_paper", "W_u_paper"):
        assert two[key] == pytest.approx([2 * w for w in one[key]], rel=1e-9), key


BAD_ACTUATOR_FILE = [
    pytest.param([(r"^\[actuator\]$", "[actuator")], "malformed TOML", id="malformed-toml"),
    pytest.param([(r"^\[actuator\]$", "[actuatr]")], "[actuator]", id="missing-table"),
    pytest.param([(r"^A = .*$", "A = [[0.0, 1.0], [21.141604, -4.4609796]]")], "actuator.A", id="not-hurwitz"),
    pytest.param([(r"^A = .*$", "A = [[0.0, 1.0], [-21.141604, 0.0]]")], "actuator.A", id="marginally-stable"),
    pytest.param([(r"^B = .*$", "B = [[0.0], [42.283208]]")], "dc gain", id="dc-gain-2"),
    pytest.param([(r"^C = .*$", "C = [[1.0, 0.0, 0.0]]")], "actuator.C", id="C-wrong-width"),
    pytest.param([(r"^D = .*$", "D = [[0.0, 0.0]]")], "actuator.D", id="D-wrong-shape"),
    pytest.param([(r"^A = .*$", "A = [[0.0, 1.0, 0.0], [-21.1, -4.46, 0.0]]")], "actuator.A", id="A-not-square"),
    pytest.param([(r"^u_min = .*$", "u_min = [0.5]")], "actuator.u_min", id="u_min-equals-u_max"),
    pytest.param([(r"^u_min = .*$", "u_min = [-0.5, -0.5]")], "actuator.u_min", id="u_min-wrong-length"),
    pytest.param([(r"^u_max = .*$", "")], "u_max", id="u_max-missing"),
    pytest.param([(r"^C = .*$", "")], "actuator.C", id="C-missing"),
    pytest.param([(r"^A = .*$", "A = [[nan, 1.0], [-21.141604, -4.4609796]]")], "actuator.A", id="nan-in-A"),
    pytest.param([(r"^B = .*$", "B = [[0.0], [inf]]")], "actuator.B", id="inf-in-B"),
    pytest.param([(r"^C = .*$", "C = [[-inf, 0.0]]")], "actuator.C", id="minus-inf-in-C"),
    pytest.param([(r"^A = .*$", 'A = [["0.0", "1.0"], ["-21.141604", "-4.4609796"]]')], "actuator.A",
                 id="strings-in-A"),
    pytest.param([(r"^B = .*$", "B = [[[0.0]], [[21.141604]]]")], "actuator.B", id="B-nested-too-deep"),
    pytest.param([(r"^B = .*$", "B = [[false], [true]]")], "actuator.B", id="booleans-in-B"),
    pytest.param([(r"^A = .*$", "A = 1.0")], "actuator.A", id="A-scalar"),
    pytest.param([(r"^\[actuator\]$", "[actuator]\ngain = 1.0")], "actuator.gain", id="unknown-field"),
]


@pytest.mark.parametrize("edits, needle", BAD_ACTUATOR_FILE)
def test_error_sets_bad_actuator_file(procs, tmp_path, edits, needle):
    act = variant(tmp_path, ACT, edits, "bad_actuator.toml")
    line = assert_one_line_error(run(procs, "actuator_node", *error_sets_args(act=act)), needle)
    assert "bad_actuator.toml" in line  # the file is named too


BAD_PLANT_FILE = [
    pytest.param([(r"^B = .*$", "B = [[43.4, 1.0], [38.0, 1.0]]"),
                  (r"^D = .*$", "D = [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]")], "plant.B", id="plant-B-two-columns"),
    pytest.param([(r"^B = .*$", "B = [[43.4, 1.0], [38.0, 1.0]]")], "plant.D", id="plant-D-mismatch"),
    pytest.param([(r"^A = .*$", "A = [[nan, 0.0], [0.0, -1.0]]")], "plant.A", id="nan-in-plant-A"),
    pytest.param([(r"^B = .*$", "B = [[43.4], [38.0], [1.0]]")], "plant.B", id="plant-B-wrong-rows"),
    pytest.param([(r"^\[plant\]$", "[plnt]")], "[plant]", id="missing-plant-table"),
]


@pytest.mark.parametrize("edits, needle", BAD_PLANT_FILE)
def test_error_sets_bad_plant_file(procs, tmp_path, edits, needle):
    plant = variant(tmp_path, CASE, edits, "bad_plant.toml")
    line = assert_one_line_error(run(procs, "actuator_node", *error_sets_args(plant=plant)), needle)
    assert "bad_plant.toml" in line


BAD_ERROR_SETS_FLAGS = [
    pytest.param(dict(ts="0"), "--ts", id="ts-zero"),
    pytest.param(dict(ts="-0.3"), "--ts", id="ts-negative"),
    pytest.param(dict(ts="nan"), "--ts", id="ts-nan"),
    pytest.param(dict(ts="fast"), "--ts", id="ts-not-a-number"),
    pytest.param(dict(ts="1e100"), "ts", id="ts-overflows"),  # e^{A T_s} overflows
    pytest.param(dict(du=("0",)), "--du-max", id="du-zero"),
    pytest.param(dict(du=("-0.005",)), "--du-max", id="du-negative"),
    pytest.param(dict(du=("1e308",)), "--du-max", id="du-overflows"),
    pytest.param(dict(du=("0.005", "0.005")), "--du-max", id="du-two-values"),
    pytest.param(dict(act="no/such/actuator.toml"), "no/such/actuator.toml", id="actuator-file-missing"),
    pytest.param(dict(plant="no/such/plant.toml"), "no/such/plant.toml", id="plant-file-missing"),
    pytest.param(dict(act="cases"), "is a directory", id="actuator-is-a-directory"),
]


@pytest.mark.parametrize("kwargs, needle", BAD_ERROR_SETS_FLAGS)
def test_error_sets_bad_flags(procs, kwargs, needle):
    assert_one_line_error(run(procs, "actuator_node", *error_sets_args(**kwargs)), needle)


def test_error_sets_missing_flag(procs):
    args = error_sets_args()
    i = args.index("--ts")
    del args[i : i + 2]
    assert_one_line_error(run(procs, "actuator_node", *args), "--ts")


# controller-node rci ---------------------------------------------------------------------------

def rci_args(case=CASE, du=("0.3",), wx=("0.0178", "0.0240"), wu=("0.0041",)):
    args = ["rci", "--case", case, "--du-max-deg", *du]
    if wx is not None:
        args += ["--wx", *wx]
    if wu is not None:
        args += ["--wu", *wu]
    return args


def rci_json(procs, **kwargs) -> dict:
    res = run(procs, "controller_node", *rci_args(**kwargs))
    assert res.returncode == 0, res.stderr
    return strict_json(res.stdout)


def test_rci_good_call(procs):
    doc = rci_json(procs)
    assert doc["empty"] is False
    assert doc["facets"] > 0
    assert len(doc["A"]) == len(doc["b"]) == doc["facets"]
    assert all(len(row) == 3 for row in doc["A"])  # x = (v_y, yaw rate, previous command)
    assert doc["margin"] >= -1e-10  # certified invariant for the declared W
    assert doc["max_equilibrium"] == pytest.approx(REF_MAX_EQ, rel=0.01)


def test_rci_nominal_is_larger_than_robust(procs):
    nominal = rci_json(procs, wx=None, wu=None)
    assert nominal["empty"] is False
    assert nominal["max_equilibrium"] == pytest.approx(REF_MAX_EQ_NOMINAL, rel=0.01)
    assert nominal["max_equilibrium"] > REF_MAX_EQ * 1.02


def test_rci_empty_result_is_valid_json(procs):
    doc = rci_json(procs, wx=("10", "10"))  # a W_x this large leaves no invariant set
    assert doc["empty"] is True
    assert "A" not in doc and "max_equilibrium" not in doc


BAD_CASE_FILE = [
    pytest.param([(r"^\[constraints\]$", "[constraints")], "malformed TOML", id="malformed-toml"),
    pytest.param([(r"^\[constraints\]$", "[limits]")], "[constraints]", id="missing-constraints"),
    pytest.param([(r"^\[plant\]$", "[plnt]")], "[plant]", id="missing-plant"),
    pytest.param([(r"^y_max = .*$", "y_max = [1.0, -0.05, 0.05]")], "constraints.y_max", id="negative-y_max"),
    pytest.param([(r"^y_max = .*$", "y_max = [1.0, 0.05]")], "constraints.y_max", id="y_max-wrong-length"),
    pytest.param([(r"^u_max = .*$", "u_max = [0.0]")], "constraints.u_max", id="zero-u_max"),
    pytest.param([(r"^A = .*$", "A = [[nan, 0.0], [0.0, -1.0]]")], "plant.A", id="nan-in-plant-A"),
    pytest.param([(r"^ts = .*$", "ts = -0.3")], "controller.ts", id="negative-ts"),
    pytest.param([(r"^ts = .*$", "ts = 1e300")], "controller.ts", id="ts-overflows"),
    pytest.param([(r"^B = .*$", "B = [[0.0], [0.0]]")], "plant.B", id="plant-without-input"),
]


@pytest.mark.parametrize("edits, needle", BAD_CASE_FILE)
def test_rci_bad_case_file(procs, tmp_path, edits, needle):
    case = variant(tmp_path, CASE, edits, "bad_case.toml")
    line = assert_one_line_error(run(procs, "controller_node", *rci_args(case=case)), needle)
    assert "bad_case.toml" in line


BAD_RCI_FLAGS = [
    pytest.param(dict(wx=("0.0178",)), "--wx", id="wx-one-value"),
    pytest.param(dict(wx=("-0.0178", "0.0240")), "--wx", id="wx-negative"),
    pytest.param(dict(wx=("nan", "0.0240")), "--wx", id="wx-nan"),
    pytest.param(dict(wu=("0.0041", "0.0041")), "--wu", id="wu-two-values"),
    pytest.param(dict(wu=("10",)), "W_u", id="wu-leaves-no-room"),
    pytest.param(dict(du=("0",)), "--du-max-deg", id="du-zero"),
    pytest.param(dict(du=("0.3", "0.3")), "--du-max-deg", id="du-two-values"),
    pytest.param(dict(case="no/such/case.toml"), "no/such/case.toml", id="case-file-missing"),
    pytest.param(dict(case=ACT), "[plant]", id="actuator-file-as-case"),
]


@pytest.mark.parametrize("kwargs, needle", BAD_RCI_FLAGS)
def test_rci_bad_flags(procs, kwargs, needle):
    assert_one_line_error(run(procs, "controller_node", *rci_args(**kwargs)), needle)


def test_rci_missing_case_flag(procs):
    assert_one_line_error(run(procs, "controller_node", "rci", "--du-max-deg", "0.3"), "--case")


@pytest.mark.parametrize("cmd", [
    ["actuator_node", "serve", "--actuator", "cases/steering_actuator.toml", "--bench-case", "cases/vehicle_steering.toml"],
    ["controller_node", "run", "--plant", "cases/vehicle_steering.toml", "--wait", "0.1"],
], ids=["serve", "run"])
@pytest.mark.parametrize("value, needle", [("-1", "must be >= 0"), ("70000", "at most 60000"), ("nan", "finite"),
                                           ("x", "not a number")])
def test_busy_poll_ms_is_checked_before_anything_runs(procs, cmd, value, needle):
    """--busy-poll-ms (both nodes): a bad value is one line and status 2, before any session opens."""
    assert_one_line_error(run(procs, *cmd, "--busy-poll-ms", value), "--busy-poll-ms", needle)


def test_checked_busy_poll():
    from protocol.cli import checked_busy_poll

    assert checked_busy_poll(0) == 0.0 and checked_busy_poll(0.005) == 0.005
    for bad in (-0.001, 61, float("nan"), "5", None):
        with pytest.raises(ValueError, match="busy_poll must be a number of seconds"):
            checked_busy_poll(bad)
