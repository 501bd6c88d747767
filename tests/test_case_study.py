"""The paper's claims on the vehicle case study, end to end in one process (make reproduce)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import ACTUATOR, CASE

from casestudy.reproduce import reproduce


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    # 40 points per period on the truth's fine grid: the grid tests/test_intersample.py checks the
    # robust-intersample designs on (it leaves the vehicle's five to this one reproduction)
    out = tmp_path_factory.mktemp("results")
    doc = reproduce(out, CASE, ACTUATOR, substeps=40)
    return out, doc


def test_outputs_written(summary):
    out, doc = summary
    for f in ("fig2_states.png", "fig3_steering.png", "fig4_slip.png", "fig5_rai_section.png"):
        assert (out / f).stat().st_size > 10_000
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["case"] == "vehicle_steering" and on_disk["transport"] == "in-process"
    keys = {"design", "du_max_deg", "W_x", "W_u", "rci_facets", "rci_seconds", "max_equilibrium_yaw_rate",
            "violations", "max_constraint_ratio", "intersample_max_ratio", "infeasible_steps", "rci"}
    for r in on_disk["runs"]:
        assert keys <= set(r)
        A, b = np.array(r["rci"]["A"]), np.array(r["rci"]["b"])
        assert A.shape == (r["rci_facets"], 3) and b.shape == (r["rci_facets"],)
    assert [(r["design"], round(r["du_max_deg"], 2)) for r in on_disk["runs"] if r["design"] in ("robust", "nominal")] \
        == [("robust", 0.1), ("robust", 0.2), ("robust", 0.3), ("robust", 0.4), ("robust", 0.5), ("nominal", 0.3)]
    # the constraints at every t (docs/math.md, "Constraints between samples"): one per contract
    inter = [r for r in on_disk["runs"] if r["design"] == "robust-intersample"]
    assert [round(r["du_max_deg"], 2) for r in inter] == [0.1, 0.2, 0.3, 0.4, 0.5]
    assert all(r["intersample_guarantee"] and r["intersample_max_ratio"] <= 1.0 for r in inter)
    assert not any(r["intersample_guarantee"] for r in on_disk["runs"] if r["design"] in ("robust", "nominal"))


def test_every_intersample_design_holds_the_constraints_on_the_fine_grid(summary):
    """tests/test_intersample.py's check of a robust-intersample design, on each of the vehicle's
    five contracts (reproduced here once, not there again)."""
    _, doc = summary
    inter = [r for r in doc["runs"] if r["design"] == "robust-intersample"]
    assert len(inter) == 5
    for rec in inter:
        assert rec["intersample_guarantee"] is True
        assert rec["certified"] and rec["violations"] == 0 and rec["infeasible_steps"] == 0
        assert rec["intersample_max_ratio"] <= 1.0, rec["intersample_max_ratio_by_quantity"]
        grid = rec["intersample_grid"]
        assert 40 % grid == 0 and np.asarray(rec["W_x_inter"]).shape == (grid, 2)


def test_no_robust_design_violates_a_constraint(summary):
    _, doc = summary
    for r in doc["runs"]:
        if r["design"] == "robust":
            assert r["violations"] == 0 and r["max_constraint_ratio"] <= 1.0 + 1e-9
            assert r["infeasible_steps"] == 0


def test_nominal_design_violates_with_the_real_actuator(summary):
    _, doc = summary
    (nom,) = [r for r in doc["runs"] if r["design"] == "nominal"]
    assert nom["violations"] >= 1 and nom["max_constraint_ratio"] > 1.0
    # the violated quantity is a slip angle
    by = nom["max_constraint_ratio_by_quantity"]
    assert max(by, key=by.get) in ("alpha_f", "alpha_r")


def test_reachable_equilibria_shrink_as_du_max_grows(summary):
    _, doc = summary
    eq = [r["max_equilibrium_yaw_rate"] for r in doc["runs"] if r["design"] == "robust"]
    assert all(a > b for a, b in zip(eq, eq[1:]))
    (nom,) = [r for r in doc["runs"] if r["design"] == "nominal"]
    assert nom["max_equilibrium_yaw_rate"] > eq[0]
