"""Substitution: an actuator replaced under an agreed contract (a new version, or a degraded one).

The controller designed C for the agreed terms: Delta U and T_s, the error sets W_x, W_u, the
command range U = U_p n U_a and the dc gain. That C stays robustly invariant, and every command
it issues stays admissible, for any actuator whose

- dc gain is the agreed one (the model B_p K_a of C is unchanged),
- range U_a contains the agreed U (every command of the loop is accepted), and
- error sets for the agreed Delta U and T_s lie inside the agreed ones, componentwise
  (W_x' <= W_x, W_u' <= W_u: C is robust to every w in W, so to every w in W' too).

:func:`check_substitution` tests exactly this. If it holds, the contract and C stand with no
redesign: the controller accepts the new actuator's reply for the same Delta U (the new process
knows nothing of the old contract, docs/protocol.md "Contract sessions") and keeps the C it
built for the agreed sets. If not, it renegotiates or refuses, loudly
(``controller-node run --state-dir DIR --substitution check|renegotiate``).

The agreed terms live beside the stored contract, in ``DIR/design.json`` (:func:`save_basis`,
written atomically with a hash like the contract, by ``run`` and ``select`` whenever they store a
contract): after a substitution, ``contract.json`` holds the new actuator's reply (the contract
both sides now hold) and ``design.json`` still the terms C was designed for.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from protocol.codec import content_hash
from protocol.config import ConfigError
from protocol.contract_store import ContractMismatch, load_contract, save_contract

from ..core.negotiation import Contract, NegotiationError
from ..core.rci.result import RCIMethod
from ..design.build import model_for
from ..design.case import CaseConfig
from ..design.kinds import DesignKind
from .errors import ActuatorUnavailable, ContractRefused, RemoteError

__all__ = ["Basis", "Verdict", "check_substitution", "save_basis", "load_basis", "on_replacement", "store_agreed",
           "basis_for", "SubstitutionRefused", "ContractNotShared", "BASIS_FILE"]

log = logging.getLogger("controller_node")

BASIS_FILE = "design.json"
_REL = 1e-12    # round-off allowance of the comparisons (relative)


class ContractNotShared(NegotiationError):
    """The stored contract is not the one the actuator holds (or was negotiated for another plant
    channel): the controller refuses to run on it."""


class SubstitutionRefused(NegotiationError):
    """``--substitution check``: the replacement actuator is not inside the agreed terms."""


def _vec(x, name: str, n: int | None = None, positive: bool = False) -> np.ndarray:
    try:
        v = np.asarray(x, float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a list of numbers, got {x!r}") from None
    if n is not None and v.shape != (n,):
        raise ValueError(f"{name}: expected {n} value(s), got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: every entry must be finite")
    if positive and np.any(v <= 0):
        raise ValueError(f"{name}: every entry must be > 0")
    return v


@dataclass(frozen=True, eq=False)
class Basis:
    """The terms C was designed for (command units), and how: the design kind and the RCI method
    (empty in a file written before they were kept: then the case's method is used again)."""

    du_max: np.ndarray
    ts: float
    W_x: np.ndarray
    W_u: np.ndarray
    u_lo: np.ndarray          # the agreed U = U_p n U_a
    u_hi: np.ndarray
    dc_gain: np.ndarray | None
    contract_id: str          # the contract C was designed with
    held: str                 # the contract both sides hold now (== contract_id until a substitution)
    actuator_id: str = ""
    design: DesignKind | None = None       # the design kind C was designed for (None: an earlier file)
    rci_method: RCIMethod | None = None    # the method that built C (None: an earlier file)
    W_x_inter: np.ndarray | None = None   # the inter-sample bounds (a robust-intersample design)
    W_u_inter: np.ndarray | None = None

    def __post_init__(self):
        m = _vec(self.du_max, "du_max", positive=True).size
        object.__setattr__(self, "du_max", _vec(self.du_max, "du_max", m, positive=True))
        if not (isinstance(self.ts, (int, float)) and np.isfinite(self.ts) and self.ts > 0):
            raise ValueError(f"ts: must be a finite number > 0, got {self.ts!r}")
        object.__setattr__(self, "W_x", _vec(self.W_x, "W_x"))
        object.__setattr__(self, "W_u", _vec(self.W_u, "W_u", m))
        if np.any(self.W_x < 0) or np.any(self.W_u < 0):
            raise ValueError("W_x, W_u: half-widths must be >= 0")
        object.__setattr__(self, "u_lo", _vec(self.u_lo, "u_lo", m))
        object.__setattr__(self, "u_hi", _vec(self.u_hi, "u_hi", m))
        if np.any(self.u_lo >= self.u_hi):
            raise ValueError("u_lo: must be < u_hi in every entry")
        if self.dc_gain is not None:
            object.__setattr__(self, "dc_gain", _vec(self.dc_gain, "dc_gain", m))
        try:     # read from a file as strings ("" in files that had the key but no value)
            object.__setattr__(self, "design", DesignKind(self.design) if self.design else None)
        except ValueError:
            raise ValueError(f"design: unknown design kind {self.design!r}; one of "
                             f"{', '.join(map(str, DesignKind))}") from None
        try:
            object.__setattr__(self, "rci_method", RCIMethod(self.rci_method) if self.rci_method else None)
        except ValueError:
            raise ValueError(f"rci_method: expected exact or implicit, got {self.rci_method!r}") from None
        if self.rci_method is RCIMethod.AUTO:
            raise ValueError("rci_method: expected the method that built C (exact or implicit), got auto")
        if (self.W_x_inter is None) != (self.W_u_inter is None):
            raise ValueError("W_x_inter, W_u_inter: give both or neither")
        if self.W_x_inter is not None:
            wx, wu = np.asarray(self.W_x_inter, float), np.asarray(self.W_u_inter, float)
            if wx.ndim != 2 or wu.ndim != 2 or wx.shape[0] != wu.shape[0] or wx.shape[1] != self.W_x.size \
                    or wu.shape[1] != m or not (np.all(np.isfinite(wx)) and np.all(np.isfinite(wu))) \
                    or np.any(wx < 0) or np.any(wu < 0):
                raise ValueError("W_x_inter, W_u_inter: expected cells x n_p and cells x m finite half-widths >= 0")
            object.__setattr__(self, "W_x_inter", wx)
            object.__setattr__(self, "W_u_inter", wu)

    def doc(self) -> dict:
        out = {"du_max": self.du_max.tolist(), "ts": float(self.ts), "W_x": self.W_x.tolist(),
               "W_u": self.W_u.tolist(), "u_lo": self.u_lo.tolist(), "u_hi": self.u_hi.tolist(),
               "dc_gain": None if self.dc_gain is None else self.dc_gain.tolist(), "contract_id": self.contract_id,
               "held": self.held, "actuator_id": self.actuator_id,
               "design": "" if self.design is None else str(self.design),
               "rci_method": "" if self.rci_method is None else str(self.rci_method)}
        if self.W_x_inter is not None:
            out.update({"W_x_inter": self.W_x_inter.tolist(), "W_u_inter": self.W_u_inter.tolist()})
        return out

    @classmethod
    def from_doc(cls, d: dict) -> "Basis":
        if not isinstance(d, dict):
            raise ValueError("design basis: not a JSON object")
        keys = {"du_max", "ts", "W_x", "W_u", "u_lo", "u_hi", "dc_gain", "contract_id", "held", "actuator_id"}
        optional = {"design", "rci_method", "W_x_inter", "W_u_inter"}     # absent in files of earlier versions
        if not keys <= set(d) <= keys | optional:
            raise ValueError(f"design basis: fields {sorted((keys - set(d)) | (set(d) - keys - optional))} missing "
                             "or unknown")
        return cls(**d)


@dataclass(frozen=True)
class Verdict:
    """The outcome of :func:`check_substitution`: ``inside`` if the contract and C stand."""

    inside: bool
    reasons: tuple[str, ...]          # why not (empty if inside)
    summary: str                      # one line for the log and the summary's events


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in np.ravel(v)) + "]"


def check_substitution(basis: Basis, decl, reply) -> Verdict:
    """Whether an actuator (its declaration ``decl``: ``u_min``, ``u_max``, ``dc_gain``; and its
    error-set ``reply`` for the agreed Delta U: ``du_max``, ``ts``, ``W_x``, ``W_u``) may replace the
    one the contract ``basis`` was agreed with, with the contract and C standing."""
    if not isinstance(basis, Basis):     # a caller's type error, not a peer's data
        raise TypeError(f"basis must be a Basis, got {type(basis).__name__}")
    m, n_p = basis.du_max.size, basis.W_x.size
    why: list[str] = []
    u_min = _vec(decl.u_min, "declaration u_min")
    u_max = _vec(decl.u_max, "declaration u_max")
    if u_min.size != m or u_max.size != m:
        return Verdict(False, (f"declares {u_min.size} input(s); the contract has {m}",),
                       f"the replacement declares {u_min.size} input(s), the contract has {m}")
    gain = None if decl.dc_gain is None else _vec(decl.dc_gain, "declaration dc_gain", m)
    one = np.ones(m)
    if not np.array_equal(one if gain is None else gain, one if basis.dc_gain is None else basis.dc_gain):
        why.append(f"dc gain {_fmt(one if gain is None else gain)} differs from the agreed "
                   f"{_fmt(one if basis.dc_gain is None else basis.dc_gain)} (C's model B_p K_a would change)")
    tol_u = _REL * np.maximum(1.0, np.abs(np.concatenate([basis.u_lo, basis.u_hi])))
    lo_bad = u_min > basis.u_lo + tol_u[:m]
    hi_bad = u_max < basis.u_hi - tol_u[m:]
    if np.any(lo_bad) or np.any(hi_bad):
        why.append(f"its range U_a (from {_fmt(u_min)} to {_fmt(u_max)}) does not contain the agreed U (from "
                   f"{_fmt(basis.u_lo)} to {_fmt(basis.u_hi)})")
    du = _vec(reply.du_max, "reply du_max", m)
    if not np.allclose(du, basis.du_max, rtol=_REL, atol=0) or abs(float(reply.ts) - basis.ts) > _REL * basis.ts:
        why.append(f"its error sets answer Delta U {_fmt(du)}, T_s {float(reply.ts):g}, not the agreed "
                   f"{_fmt(basis.du_max)}, {basis.ts:g}")
        return Verdict(False, tuple(why), "the replacement's reply is not for the agreed Delta U: " + "; ".join(why))
    W_x = _vec(reply.W_x, "reply W_x", n_p)
    W_u = _vec(reply.W_u, "reply W_u", m)
    for name, new, old in (("W_x", W_x, basis.W_x), ("W_u", W_u, basis.W_u)):
        bad = np.nonzero(new > old * (1 + _REL))[0]
        if bad.size:
            why.append(f"{name} " + ", ".join(f"[{i}] {new[i]:.4g} > {old[i]:.4g}" for i in bad))
    if basis.W_x_inter is not None:      # an intersample design: its bounds between the instants too
        wxi, wui = reply.W_x_inter, reply.W_u_inter
        if wxi is None or wui is None:
            why.append("it declares no inter-sample bounds (the agreed design holds the constraints between "
                       "samples)")
        else:
            wxi, wui = np.asarray(wxi, float), np.asarray(wui, float)
            if wxi.shape != basis.W_x_inter.shape or wui.shape != basis.W_u_inter.shape:
                why.append(f"its inter-sample bounds have shapes {wxi.shape}, {wui.shape}; the agreed ones "
                           f"{basis.W_x_inter.shape}, {basis.W_u_inter.shape}")
            elif np.any(wxi > basis.W_x_inter * (1 + _REL)) or np.any(wui > basis.W_u_inter * (1 + _REL)):
                why.append("its inter-sample bounds exceed the agreed ones")
    sets = f"W_x {_fmt(W_x)} vs agreed {_fmt(basis.W_x)}, W_u {_fmt(W_u)} vs {_fmt(basis.W_u)}"
    if why:
        return Verdict(False, tuple(why), "the replacement is NOT inside the agreed contract: " + "; ".join(why))
    return Verdict(True, (), f"the replacement's error sets at the agreed Delta U lie inside the agreed ones ({sets}) "
                             "and its range contains the agreed U: the contract and C stand, no redesign")


# --- the stored basis ---------------------------------------------------------------------------

def save_basis(state_dir, basis: Basis, fingerprint: str):
    """Write ``DIR/design.json`` atomically (protocol.contract_store, with a hash and the channel
    fingerprint)."""
    return save_contract(state_dir, basis.held, basis.doc(), fingerprint, BASIS_FILE)


def store_agreed(state_dir, rep, contract: Contract, decl_dc_gain, actuator_id: str, fingerprint: str,
                 design: DesignKind | None = None, rci_method: RCIMethod | None = None) -> str:
    """Keep a freshly agreed contract in ``DIR``: the actuator's reply (``contract.json``) and the
    terms C was designed for, with the design kind and the RCI method (``design.json``,
    :func:`basis_for`). Returns the contract id."""
    cid = content_hash(rep)
    save_contract(state_dir, cid, rep.model_dump(mode="json"), fingerprint)
    save_basis(state_dir, basis_for(contract, cid, decl_dc_gain, actuator_id, design, rci_method), fingerprint)
    return cid


def basis_for(contract: Contract, contract_id: str, decl_dc_gain=None, actuator_id: str = "",
              design: DesignKind | None = None, rci_method: RCIMethod | None = None) -> Basis:
    """The basis of a freshly negotiated contract (:class:`controller_node.core.negotiation.Contract`)."""
    return Basis(contract.du_max, float(contract.ts), contract.W_x, contract.W_u, contract.u_lo, contract.u_hi,
                 None if decl_dc_gain is None else np.asarray(decl_dc_gain, float), contract_id, contract_id,
                 actuator_id, design, rci_method, contract.W_x_inter, contract.W_u_inter)


def load_basis(state_dir, held: str, fingerprint: str | None = None) -> Basis | None:
    """The basis of ``DIR/design.json`` if it belongs to the held contract ``held``; None if there
    is none or it belongs to another contract (e.g. written before a renegotiation)."""
    try:
        got = load_contract(state_dir, fingerprint, BASIS_FILE)
    except ContractMismatch:
        return None
    if got is None or got[0] != held:
        return None
    try:
        return Basis.from_doc(got[1])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{state_dir}/{BASIS_FILE}: {exc}; remove it to renegotiate") from None


def on_replacement(case: CaseConfig, port, state_dir, fp: str, mode: str, events: list, refusal: str = "",
                   kind: DesignKind = DesignKind.ROBUST) -> tuple | None:
    """``run --state-dir`` found that the actuator does not hold the stored contract (it was
    replaced, or restarted without its state: ``refusal`` says so). Returns:

    - ``(cid, content)``: the replacement is inside; its reply for the agreed Delta U (with its
      inter-sample bounds for an intersample design ``kind``) is accepted and stored, the basis
      kept; the caller resumes with C from the basis;
    - None: not inside, ``mode == "renegotiate"`` (or nothing stored): the caller negotiates afresh.

    Raises :class:`SubstitutionRefused` (not inside, ``mode == "check"``, or nothing to check
    against), :class:`ContractNotShared` (the stored contract is for another plant channel: the
    caller's ``refusal`` stands), :class:`ActuatorUnavailable` (it stopped answering during the
    check) and :class:`ContractRefused` (it refused the contract).
    """
    if mode not in ("check", "renegotiate"):
        raise ValueError(f"mode: expected check or renegotiate, got {mode!r}")
    try:
        stored = load_contract(state_dir, fp)
    except ContractMismatch:          # the plant changed, not the actuator: the caller's refusal stands
        raise ContractNotShared(refusal) from None
    if stored is None:
        return None
    cid, content = stored
    basis = load_basis(state_dir, cid, fp)

    def fail(msg: str):
        text = f"substitution: {msg}"
        events.append(text)
        log.warning("%s", text)
        if mode == "renegotiate":
            log.warning("substitution: renegotiating (Algorithm 1 again; C is rebuilt for the new contract)")
            events.append("substitution: renegotiating")
            return None
        raise SubstitutionRefused(f"{text}; refusing to run (--substitution check; use --substitution renegotiate "
                                  "to negotiate a new contract)")

    if basis is None:
        return fail(f"no record of the terms contract {cid[:12]} was designed for ({state_dir}/{BASIS_FILE}: its "
                    "U and dc gain), so a replacement cannot be checked")
    grid = None if basis.W_x_inter is None else basis.W_x_inter.shape[0]
    try:
        decl = port.declare()
        plant = model_for(case, decl).sampled.plant     # the channel every request sends: A_p, B_p
        port.error_sets(basis.du_max, basis.ts, plant.A, plant.B_physical, intersample=grid)
        new = port.replies[(tuple(basis.du_max.tolist()), float(basis.ts))]
    except ActuatorUnavailable as exc:
        raise ActuatorUnavailable(f"substitution: the actuator stopped answering during the check: {exc}") from None
    except RemoteError as exc:
        return fail(f"the actuator does not answer the agreed Delta U {_fmt(basis.du_max)}, T_s {basis.ts:g}: {exc}")
    verdict = check_substitution(basis, decl, new)
    if not verdict.inside:
        return fail(verdict.summary)
    ack = port.accept_reply(new)
    if not ack.accepted:
        raise ContractRefused(f"substitution: the replacement refused the contract: {ack.message}")
    new_cid = content_hash(new)
    save_contract(state_dir, new_cid, new.model_dump(mode="json"), fp)
    kept = Basis(basis.du_max, basis.ts, basis.W_x, basis.W_u, basis.u_lo, basis.u_hi, basis.dc_gain,
                 basis.contract_id, new_cid, port.keys.actuator_id, basis.design, basis.rci_method,
                 basis.W_x_inter, basis.W_u_inter)
    save_basis(state_dir, kept, fp)
    text = (f"substitution: actuator {port.keys.actuator_id} does not hold contract {cid[:12]}: "
            f"{verdict.summary}; accepted its reply {new_cid[:12]}")
    events.append(text)
    log.warning("%s", text)
    return new_cid, new.model_dump(mode="json")
