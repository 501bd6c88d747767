"""A contract resumed from ``--state-dir`` gets the C it was designed with, for every design kind.

The defect this closes: a robust-intersample contract resumed with ``--state-dir`` got the
NOMINAL invariant set (``_resume`` asked ``design == "robust"``), and its run violated the slip
limit twice. A resumed contract is now rebuilt by the same steps as a fresh negotiation
(``controller_node.design.resume``): these tests run every kind fresh and resumed, in one process
and over Zenoh against a real actuator node, and compare C, the guarantee flags and the verdicts.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from helpers import ACTUATOR, CASE, ROOT, actuator  # noqa: F401 (actuator: a fixture)

from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from casestudy.cases import composition_of, supplier_files
from casestudy.composition import start_composite
from casestudy.processes import free_port, node_env
from controller_node.design.build import negotiate_design
from controller_node.design.case import load_case
from controller_node.design.kinds import DesignKind
from controller_node.design.resume import StoredTerms, StoredTermsPort, resume_design
from controller_node.core.negotiation import NegotiationError

ONE_CONTRACT = [k for k in DesignKind if k.one_contract]
TWO_VENDORS = ROOT / "cases" / "quadruple_tank_two_vendors.toml"


def _terms(neg, method=True) -> StoredTerms:
    c = neg.contract
    return StoredTerms(c.du_max, c.ts, c.W_x, c.W_u, c.W_x_paper, c.W_x_inter, c.W_u_inter,
                       rci_method=neg.rci.method if method else None)


@pytest.fixture(scope="module")
def vehicle():
    return load_case(CASE), LocalActuatorPort(load_actuator(ACTUATOR))


@pytest.mark.parametrize("kind", ONE_CONTRACT, ids=str)
def test_resume_rebuilds_the_fresh_C_in_process(vehicle, kind):
    """negotiate_design, then resume_design from its contract's terms: the same C to the bit, the
    same constraint set (inter-sample rows included) and the same contract."""
    case, port = vehicle
    model, fresh = negotiate_design(case, port, np.deg2rad([0.3]), kind, progress=False)
    _, again = resume_design(case, kind, port.declare(), _terms(fresh), progress=False)
    assert again.rci.method == fresh.rci.method and again.rci.certified and fresh.rci.certified
    A_f, Z_f, b_f = fresh.rci.C.lifted()
    A_a, Z_a, b_a = again.rci.C.lifted()
    assert A_a.tobytes() == A_f.tobytes() and Z_a.tobytes() == Z_f.tobytes() and b_a.tobytes() == b_f.tobytes()
    assert again.constraints.K.A.tobytes() == fresh.constraints.K.A.tobytes()
    assert (again.constraints.intersample is None) == (fresh.constraints.intersample is None) == (not kind.intersample)
    assert np.array_equal(again.constraints.W_x.half, fresh.constraints.W_x.half)   # zeros for the nominal design
    for name in ("du_max", "u_lo", "u_hi", "W_x", "W_u"):
        assert np.array_equal(getattr(again.contract, name), getattr(fresh.contract, name)), name


def test_an_intersample_design_cannot_resume_a_contract_without_inter_sample_bounds(vehicle):
    """A contract agreed for the sampled design carries no inter-sample bounds: resuming it as
    robust-intersample is refused, never built without them."""
    case, port = vehicle
    _, fresh = negotiate_design(case, port, np.deg2rad([0.3]), DesignKind.ROBUST, progress=False)
    with pytest.raises(NegotiationError, match="no inter-sample error bounds"):
        resume_design(case, DesignKind.ROBUST_INTERSAMPLE, port.declare(), _terms(fresh), progress=False)


def test_the_stored_terms_port_answers_only_its_contract(vehicle):
    case, port = vehicle
    _, fresh = negotiate_design(case, port, np.deg2rad([0.3]), DesignKind.ROBUST, progress=False)
    p = StoredTermsPort(port.declare(), _terms(fresh))
    plant = case.plant
    with pytest.raises(NegotiationError, match="stored contract is for Delta U"):
        p.error_sets(fresh.contract.du_max * 0.5, case.ts, plant.A, plant.B)
    with pytest.raises(NegotiationError, match="stored contract is for Delta U"):
        p.error_sets(fresh.contract.du_max, case.ts * 2, plant.A, plant.B)
    assert p.declare().menu is None


def _run(procs, port: int, out, state, cid: str, *args) -> dict:
    r = procs.controller(port, out, "--state-dir", str(state), "--controller-id", cid, *args)
    stdout, stderr = r.communicate(timeout=300)
    assert r.returncode == 0, stderr[-3000:]
    doc = json.loads((out / "summary.json").read_text())
    assert doc["complete"] and len(doc["runs"]) == 1
    return doc


@pytest.mark.slow
def test_every_design_kind_resumes_from_state_dir_over_zenoh(procs, actuator, tmp_path):
    """controller-node run --state-dir, then the same command again: the second run resumes the
    contract and has the same C (rows equal), the same guarantee flags and the same verdicts, and
    no robust design violates a constraint of the true cascade on it."""
    proc, port = actuator()
    for kind in ONE_CONTRACT:
        state, cid = tmp_path / f"state-{kind}", f"resume-{kind}"
        args = ("--designs", str(kind)) + (("--contract-deg", "0.3") if kind is not DesignKind.NOMINAL else ())
        fresh = _run(procs, port, tmp_path / f"fresh-{kind}", state, cid, *args)
        again = _run(procs, port, tmp_path / f"again-{kind}", state, cid, *args)
        assert not any("resumed contract" in e for e in fresh["events"])
        assert any("resumed contract" in e for e in again["events"]), again["events"]
        (f,), (a,) = fresh["runs"], again["runs"]
        assert a["design"] == f["design"] == kind
        for key in ("rci", "rci_method", "rci_facets", "certified", "intersample_guarantee", "du_max", "W_x", "W_u",
                    "W_x_declared", "reachable_setpoints", "violations", "max_constraint_ratio"):
            assert a[key] == f[key], (kind, key)
        if kind.robust:
            assert a["violations"] == 0 and a["certified"], (kind, a["violations"])
        if kind.intersample:
            assert a["intersample_guarantee"] and a["intersample_grid"] == f["intersample_grid"]
            assert a["W_x_inter"] == f["W_x_inter"]
    assert proc.poll() is None


@pytest.mark.parametrize("plant, extra, why", [
    (CASE, ("--designs", "switching"), "--designs switching: holds two contracts"),
    (TWO_VENDORS, ("--designs", "robust", "--substitution", "check"),
     "--substitution check: not supported for a composite case"),
])
def test_state_dir_is_refused_where_a_design_holds_several_contracts(procs, tmp_path, plant, extra, why):
    """The switching design (two contracts of one actuator) cannot be stored as one contract, and
    a composite case's suppliers cannot be substituted: refused with one line and status 2,
    before any session opens."""
    r = procs.run([sys.executable, "-m", "controller_node", "run", "--plant", str(plant), *extra,
                   "--state-dir", str(tmp_path / "s"), "--wait", "1", "--out", str(tmp_path / "o")],
                  env=node_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and why in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# --- a composite case: one contract per supplier -------------------------------------------------

def _support(rci: dict, directions: np.ndarray) -> np.ndarray:
    """max d'x over C = {x : exists z, A_x x + A_z z <= b} for each row d (an LP each, HiGHS): an
    oracle independent of the controller's own set code, to compare two row sets as sets."""
    from scipy.optimize import linprog

    A_x, b = np.asarray(rci["A_x"], float), np.asarray(rci["b"], float)
    A_z = np.asarray(rci.get("A_z") or np.zeros((len(b), 0)), float).reshape(len(b), -1)
    A = np.hstack([A_x, A_z])
    out = []
    for d in directions:
        c = -np.concatenate([d, np.zeros(A_z.shape[1])])
        r = linprog(c, A_ub=A, b_ub=b, bounds=(None, None), method="highs")
        assert r.status == 0, r.message
        out.append(-r.fun)
    return np.array(out)


def _composite_run(procs, eps, out, state, *extra, status=0, design="robust") -> tuple[dict | None, str]:
    cmd = [sys.executable, "-m", "controller_node", "run", "--plant", str(TWO_VENDORS), "--designs", design,
           "--contract", "0.5", "0.5", "--listen", "tcp/127.0.0.1:0", "--out", str(out), "--wait", "20",
           "--state-dir", str(state), *extra]
    for ep in eps:
        cmd += ["--connect", ep]
    r = procs.run(cmd, env=node_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == status, r.stderr[-3000:]
    return (json.loads((out / "summary.json").read_text()) if status == 0 else None), r.stderr


@pytest.mark.slow
def test_a_composite_contract_resumes_from_state_dir_over_zenoh(procs, tmp_path):
    """Two suppliers and the bench (cases/quadruple_tank_two_vendors.toml), each supplier with a
    state folder, under the kind of the defect (robust-intersample: the contract carries bounds
    between samples). After every node was restarted (the suppliers reload their parts from
    disk), the controller's second run resumes with the same C as the fresh run (as a set: the
    implicit C's redundant rows are pruned within a time budget, so the row count may differ), the
    same RCI method, W and guarantee flags, and no violation. A supplier restarted without its
    state holds no contract: refused with status 4."""
    comp = composition_of(TWO_VENDORS)
    ports = {s.id: free_port() for s in comp.suppliers}
    b_port = free_port()
    sup, state = tmp_path / "suppliers", tmp_path / "controller"

    def start():
        nodes, eps = start_composite(TWO_VENDORS, node_env(), ports, b_port, state_dir=sup)
        for p in nodes:
            procs.adopt(p)
        return nodes, eps

    nodes, eps = start()
    fresh, _ = _composite_run(procs, eps, tmp_path / "fresh", state, design="robust-intersample")
    assert (state / "composite.json").exists() and not (state / "contract.json").exists()
    assert not any("resumed" in e for e in fresh["events"])
    for p in nodes:
        assert procs.stop(p) == 0
    nodes, eps = start()
    again, _ = _composite_run(procs, eps, tmp_path / "again", state, design="robust-intersample")
    assert any("resumed composite contract" in e for e in again["events"]), again["events"]
    (f,), (a,) = fresh["runs"], again["runs"]
    for key in ("design", "rci_method", "certified", "intersample_guarantee", "du_max", "W_x", "W_u", "W_x_inter",
                "W_u_inter", "dc_gain"):
        assert a[key] == f[key], key
    assert a["intersample_guarantee"] and a["certified"]
    for name, r in f["reachable_setpoints"].items():     # equal up to rounding (other redundant rows)
        got = a["reachable_setpoints"][name]
        assert np.allclose([got["min"], got["max"]], [r["min"], r["max"]], rtol=1e-9, atol=1e-9), name
    assert a["violations"] == 0 and a["bench_contract_breaches"] == 0
    rng = np.random.default_rng(7)
    n = len(f["rci"]["A_x"][0])
    dirs = np.vstack([np.eye(n), -np.eye(n), rng.normal(size=(20, n))])
    np.testing.assert_allclose(_support(a["rci"], dirs), _support(f["rci"], dirs), rtol=1e-6, atol=1e-9)
    # a supplier restarted without its state folder holds no contract: refused, nothing run
    procs.stop(nodes[1])
    sid = comp.suppliers[1].id
    nodes[1] = procs.start_node([sys.executable, "-m", "actuator_node", "serve", "--actuator",
                                 str(supplier_files(TWO_VENDORS, comp)[sid]), "--id", sid,
                                 "--listen", f"tcp/127.0.0.1:{ports[sid]}", "--log-level", "WARNING"], node_env())
    _, err = _composite_run(procs, eps, tmp_path / "lost", state, status=4, design="robust-intersample")
    assert f"with supplier {sid!r}" in err and "holds none" in err and "composite.json to renegotiate" in err
