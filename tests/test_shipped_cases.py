"""Every shipped case, in one process against its true cascade: every robust contract is certified
and violates no constraint at any sampling instant (Theorem 1); the outputs use the case's names."""

from __future__ import annotations

import json

import pytest
from helpers import ROOT

from casestudy.cases import resolve_case
from casestudy.reproduce import reproduce
from controller_node.design.case import load_case

CASES = sorted(p.stem for p in (ROOT / "cases").glob("*.toml")
               if not p.stem.endswith("_actuator") and p.stem not in ("vehicle_steering",))


@pytest.fixture(scope="module", params=CASES)
def result(request, tmp_path_factory):
    name = request.param
    out = tmp_path_factory.mktemp(name)
    # a composite case (several suppliers) resolves to its suppliers' files: actuator None
    # the robust design, which carries the guarantee; robust-intersample and switching have their
    # own tests on every case (tests/test_intersample.py, tests/test_switching_loop.py); the
    # nominal design (no guarantee to check, the same records) only on the vehicle case
    # (tests/test_case_study.py) and in make demo: 13 s less CI
    doc = reproduce(out, *resolve_case(ROOT / "cases" / f"{name}.toml", None), substeps=10, designs=("robust",))
    return name, out, doc


def test_robust_designs_never_violate(result):
    name, _, doc = result
    robust = [r for r in doc["runs"] if r["design"] == "robust"]
    assert len(robust) == len(load_case(ROOT / "cases" / f"{name}.toml").du_max_list)
    for r in robust:
        assert r["certified"] and r["rci_margin"] >= -1e-10, r["rci_method"]
        assert r["violations"] == 0, (name, r["du_max"], r["max_constraint_ratio_by_quantity"])
        assert r["max_constraint_ratio"] <= 1 + 1e-9
        assert r["infeasible_steps"] == 0 and r["steps_outside_C"] == 0


def test_outputs_use_the_case_names(result):
    name, out, doc = result
    case = load_case(ROOT / "cases" / f"{name}.toml")
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["complete"] and on_disk["case"] == case.name
    for r in on_disk["runs"]:
        assert set(r["du_max_by_input"]) == set(case.plant.input_names)
        assert set(r["W_u_by_input"]) == set(case.plant.input_names)
        assert set(r["W_x_by_state"]) == set(case.plant.state_names)
        assert set(r["reachable_setpoints"]) == set(case.signal_names())
        assert set(case.plant.output_names) <= set(r["max_constraint_ratio_by_quantity"])
    for f in ("fig2_states.png", "fig3_inputs.png", "fig4_outputs.png", "fig5_rai_section.png"):
        assert (out / f).stat().st_size > 5_000


def test_the_trade_off_shows(result):
    """A larger Delta U gives larger error sets (the paper's trade-off)."""
    name, _, doc = result
    robust = [r for r in doc["runs"] if r["design"] == "robust"]
    wx = [sum(r["W_x"]) for r in robust]
    assert all(a < b for a, b in zip(wx, wx[1:])), (name, wx)
