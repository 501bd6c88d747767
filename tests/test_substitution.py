"""Substitution: an actuator replaced under an agreed contract. The check is a function (unit
test); on real processes a controller that stored its contract meets a better replacement
(contract and C stand, no redesign) and a worse one (refused with --substitution check, a new
contract with --substitution renegotiate)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import CASE, ROOT, actuator  # noqa: F401  (actuator: the fixture)

from controller_node.node.substitution import Basis, check_substitution, load_basis

FAST = ROOT / "cases" / "suppliers" / "steering_fast.toml"
SLOW = ROOT / "cases" / "suppliers" / "steering_slow.toml"
DU = float(np.deg2rad(0.3))


def basis(**kw):
    d = dict(du_max=[DU], ts=0.3, W_x=[0.0178, 0.0240], W_u=[0.0041], u_lo=[-0.5], u_hi=[0.5], dc_gain=None,
             contract_id="a" * 64, held="a" * 64)
    d.update(kw)
    return Basis(**d)


def decl(lo=-0.5, hi=0.5, gain=None):
    return SimpleNamespace(u_min=[lo], u_max=[hi], dc_gain=gain)


def reply(W_x=(0.0129, 0.0129), W_u=(0.0016,), du=DU, ts=0.3):
    return SimpleNamespace(du_max=[du], ts=ts, W_x=list(W_x), W_u=list(W_u))


def test_check_substitution_inside_and_each_way_out():
    b = basis()
    v = check_substitution(b, decl(), reply())
    assert v.inside and not v.reasons and "C stand" in v.summary
    assert check_substitution(b, decl(-0.6, 0.6), reply(W_x=b.W_x, W_u=b.W_u)).inside   # equal sets, wider U_a
    v = check_substitution(b, decl(), reply(W_x=(0.0129, 0.0466)))
    assert not v.inside and v.reasons == ("W_x [1] 0.0466 > 0.024",) and "NOT inside" in v.summary
    v = check_substitution(b, decl(-0.45, 0.45), reply(W_u=(0.0087,)))
    assert not v.inside and len(v.reasons) == 2 and "does not contain the agreed U" in v.reasons[0]
    assert "W_u [0] 0.0087 > 0.0041" in v.reasons[1]
    v = check_substitution(b, decl(gain=[1.01]), reply())
    assert not v.inside and "dc gain" in v.reasons[0]
    assert check_substitution(basis(dc_gain=[1.0]), decl(), reply()).inside      # unit gain, said or not
    v = check_substitution(b, decl(), reply(du=2 * DU))
    assert not v.inside and "not the agreed" in v.reasons[0]
    v = check_substitution(b, SimpleNamespace(u_min=[-1, -1], u_max=[1, 1], dc_gain=None), reply())
    assert not v.inside and "2 input(s)" in v.reasons[0]
    with pytest.raises(ValueError, match="W_x"):
        check_substitution(b, decl(), reply(W_x=(0.01, float("nan"))))
    with pytest.raises(ValueError, match="u_lo"):
        basis(u_lo=[0.6])
    with pytest.raises(ValueError, match="ts"):
        basis(ts=-1.0)
    with pytest.raises(TypeError):
        check_substitution({"du_max": [DU]}, decl(), reply())


def test_replaced_actuator_better_keeps_contract_and_C_worse_is_refused_or_renegotiated(procs, actuator, tmp_path):
    a_dir, c_dir = tmp_path / "a", tmp_path / "c"
    args = ("--designs", "robust", "--contract-deg", "0.3", "--state-dir", str(c_dir))

    def run(port, out, *more):
        r = procs.controller(port, tmp_path / out, *args, *more)
        o, e = r.communicate(timeout=120)
        doc = json.loads((tmp_path / out / "summary.json").read_text()) if (tmp_path / out / "summary.json").exists() \
            else None
        return r.returncode, e, doc

    proc, port = actuator("--state-dir", str(a_dir))
    status, err, first = run(port, "r1", "--substitution", "renegotiate")
    assert status == 0, err
    c1 = json.loads((c_dir / "contract.json").read_text())
    b1 = load_basis(c_dir, c1["contract_id"], c1["fingerprint"])
    assert b1 is not None and b1.W_x.tolist() == c1["content"]["W_x"] and b1.u_hi.tolist() == [0.5]
    # a better replacement (faster, better damped), same id, same state dir: it sets the old contract aside
    assert procs.stop(proc) == 0
    proc = procs.start_actuator(port, FAST, CASE, extra=["--state-dir", str(a_dir)])
    try:
        status, err, doc = run(port, "r2", "--substitution", "check")
        assert status == 0, err
        assert "contract and C stand, no redesign" in err                       # loudly, on stderr ...
        assert any("contract and C stand, no redesign" in e for e in doc["events"])   # ... and in the summary
        (r1,), (r2,) = first["runs"], doc["runs"]
        assert r2["rci"] == r1["rci"] and r2["rci_facets"] == r1["rci_facets"]  # the same C: no redesign
        assert r2["negotiation_rounds"] == 1 and r2["violations"] == 0 and r2["contract_monitor"]["breaches"] == 0
        assert all(a < b for a, b in zip(r2["W_x_declared"], r1["W_x_declared"]))   # the new, smaller sets
        c2 = json.loads((c_dir / "contract.json").read_text())
        assert c2["contract_id"] != c1["contract_id"]                           # the new actuator's reply
        b2 = load_basis(c_dir, c2["contract_id"], c2["fingerprint"])
        assert b2 is not None and b2.W_x.tolist() == b1.W_x.tolist() and b2.contract_id == c1["contract_id"]
        assert json.loads((a_dir / "contract.json").read_text())["contract_id"] == c2["contract_id"]
        # a plain restart of the same actuator now resumes the new contract, C still the agreed one
        status, err, doc = run(port, "r3")
        assert status == 0, err
        assert any("resumed contract" in e for e in doc["events"]) and doc["runs"][0]["rci"] == r1["rci"]
    finally:
        assert procs.stop(proc) == 0
    # a worse replacement (slower, less damped, smaller range)
    proc = procs.start_actuator(port, SLOW, CASE, extra=["--state-dir", str(a_dir)])
    try:
        status, err, doc = run(port, "r4", "--substitution", "check")
        assert status == 7, err
        assert "NOT inside the agreed contract" in err and "does not contain the agreed U" in err and "W_x" in err
        assert "Traceback" not in err and doc is None                           # no loop ran
        assert json.loads((c_dir / "contract.json").read_text())["contract_id"] == c2["contract_id"]
        status, err, doc = run(port, "r5", "--substitution", "renegotiate")
        assert status == 0, err
        assert any("NOT inside" in e for e in doc["events"]) and any("renegotiating" in e for e in doc["events"])
        (r5,) = doc["runs"]
        assert r5["rci"] != r1["rci"] and r5["violations"] == 0
        assert all(a > b for a, b in zip(r5["W_x_declared"], r1["W_x_declared"]))
        c5 = json.loads((c_dir / "contract.json").read_text())
        b5 = load_basis(c_dir, c5["contract_id"], c5["fingerprint"])
        assert b5 is not None and b5.W_x.tolist() == r5["W_x_declared"] and b5.u_hi.tolist() == [0.45]
    finally:
        assert procs.stop(proc) == 0
