"""A controller restarted with ``--state-dir``: is the stored contract the one the actuator holds,
and the design rebuilt for it (:func:`controller_node.design.resume.resume_design`).

``contract.json`` holds the actuator's reply the controller agreed (:mod:`protocol.contract_store`)
and ``design.json`` the terms C was designed for (:mod:`.substitution`); both carry the
fingerprint of the plant channel (A_p, B_p) and T_s every error-set request discloses, so a stored
contract is never resumed for another plant.

A composite case (several suppliers, ``[composition]``) keeps one file, ``composite.json``: every
supplier's reply, as the acceptance that opens the bench's session carries them, with the design
kind and the RCI method; its fingerprint adds which supplier drives which channels. On a restart
each supplier must still hold its part (its ``contract/current``), and C is rebuilt by composing
the stored replies as a fresh run composes the live answers (:func:`resume_composite`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.codec import content_hash
from protocol.composition import Composition
from protocol.config import ConfigError
from protocol.contract_store import ContractMismatch, clean_temp, fingerprint, load_contract, save_contract
from protocol.messages import CompositeAcceptance, ErrorSetReply

from ..core.model import IncrementalModel
from ..core.negotiation import Declaration, NegotiationResult
from ..core.rci.result import RCIMethod
from ..design.case import CaseConfig
from ..design.kinds import DesignKind
from ..design.resume import StoredTerms, StoredTermsPort, resume_design, resume_with_port, terms_of_reply
from .composition import CompositePort
from .errors import RemoteError
from .substitution import Basis, ContractNotShared

__all__ = ["channel_fingerprint", "stored_contract", "resume", "COMPOSITE_FILE", "StoredComposite",
           "composite_fingerprint", "store_composite", "stored_composite", "resume_composite"]


def channel_fingerprint(case: CaseConfig) -> str:
    """What a stored contract's W_x, W_u depend on, on the controller's side: the plant channel
    (A_p, B_p) and T_s sent in every error-set request."""
    return fingerprint(A_p=np.asarray(case.plant.A, float).tolist(), B_p=np.asarray(case.plant.B, float).tolist(),
                       ts=float(case.ts))


def stored_contract(port, state_dir, fp: str | None = None) -> tuple[str, dict] | None:
    """The contract this controller stored in ``state_dir`` if the actuator holds the same one:
    (contract id, the reply as stored); None if none is stored (negotiate afresh). Raises
    :class:`ContractNotShared` when the two sides hold different contracts, or the stored one was
    negotiated for another plant channel than the case's (fingerprint ``fp``)."""
    clean_temp(state_dir)
    try:
        stored = load_contract(state_dir, fp)
    except ContractMismatch as exc:
        raise ContractNotShared(f"{exc} (the case's plant (A_p, B_p) or T_s changed since it was negotiated); "
                                "remove it to renegotiate") from None
    if stored is None:
        return None
    cid, content = stored
    _check_held(port, cid, f"contract {cid[:12]} in {state_dir}", "the actuator", f"{state_dir}/contract.json")
    return cid, content


def _check_held(port, mine: str, stored: str, peer: str, where: str) -> None:
    """:class:`ContractNotShared` unless ``peer`` (its ``port``) holds contract ``mine``."""
    try:
        held = port.current_contract()
    except RemoteError as exc:
        raise ContractNotShared(f"this controller stored {stored}, but {peer} holds none ({exc}); remove {where} "
                                "to renegotiate") from None
    if held != mine:
        raise ContractNotShared(f"this controller stored {stored}, but {peer} holds {held[:12]}; refusing to run on "
                                f"a contract the other side does not share (remove {where} to renegotiate)")


def resume(case: CaseConfig, kind: DesignKind, reply: ErrorSetReply, decl: Declaration, basis: Basis | None = None,
           progress: bool = True) -> tuple[IncrementalModel, NegotiationResult]:
    """The design ``kind`` rebuilt for a stored contract (the actuator's ``reply``). With a
    ``basis`` (``design.json``) C is built for its terms: its error sets and U (which differ from
    the reply's after a substitution) and, if it was designed for this kind, its RCI method; the
    contract keeps the reply's error sets (what the actuator now promises)."""
    kind = DesignKind(kind)
    held = terms_of_reply(reply)
    if basis is None:
        return resume_design(case, kind, decl, held, progress=progress)
    method = basis.rci_method if basis.design is kind else None
    designed = StoredTerms(basis.du_max, basis.ts, basis.W_x, basis.W_u, held.W_x_paper,
                           held.W_x_inter if basis.W_x_inter is None else basis.W_x_inter,
                           held.W_u_inter if basis.W_u_inter is None else basis.W_u_inter,
                           basis.u_lo, basis.u_hi, method)
    return resume_design(case, kind, decl, designed, contract_terms=held, progress=progress)


# --- a composite case: one contract per supplier -------------------------------------------------

COMPOSITE_FILE = "composite.json"


@dataclass(frozen=True)
class StoredComposite:
    """A composite case's stored contracts: each supplier's reply the controller agreed (in the
    order of the case's ``[composition]``), the design kind and the RCI method C was built with."""

    contract_id: str
    acceptance: CompositeAcceptance
    design: DesignKind | None
    rci_method: RCIMethod | None

    @property
    def replies(self) -> list[ErrorSetReply]:
        return [p.reply for p in self.acceptance.parts]


def composite_fingerprint(case: CaseConfig, composition: Composition) -> str:
    """:func:`channel_fingerprint` and the composition: which supplier drives which channels."""
    return fingerprint(A_p=np.asarray(case.plant.A, float).tolist(), B_p=np.asarray(case.plant.B, float).tolist(),
                       ts=float(case.ts), suppliers=[[s.id, list(s.inputs)] for s in composition.suppliers])


def store_composite(state_dir, port, contract, kind: DesignKind, rci_method: RCIMethod, fp: str) -> str:
    """Keep a freshly agreed composite contract in ``DIR/composite.json`` (atomically, with a hash
    and ``fp``): every supplier's reply (``port``, a
    :class:`~.composition.CompositePort`, knows them), the design kind and the RCI method.
    Returns its id (the hash of the acceptance that opens the bench's session)."""
    acc = port.bench_acceptance(contract, None)
    cid = content_hash(acc)
    save_contract(state_dir, cid, {"design": str(DesignKind(kind)), "rci_method": str(RCIMethod(rci_method)),
                                   "acceptance": acc.model_dump(mode="json")}, fp, COMPOSITE_FILE)
    return cid


def stored_composite(port, state_dir, fp: str) -> StoredComposite | None:
    """The composite contract stored in ``state_dir`` if every supplier still holds its part; None
    if none is stored. :class:`ContractNotShared` names the first supplier that holds another
    contract or none (or says the stored one is for another plant or composition)."""
    clean_temp(state_dir)
    where = f"{state_dir}/{COMPOSITE_FILE}"
    try:
        got = load_contract(state_dir, fp, COMPOSITE_FILE)
    except ContractMismatch as exc:
        raise ContractNotShared(f"{exc} (the case's plant (A_p, B_p), T_s or [composition] changed since it was "
                                "negotiated); remove it to renegotiate") from None
    if got is None:
        return None
    cid, content = got
    try:
        acc = CompositeAcceptance.model_validate(content["acceptance"])
        design = DesignKind(content["design"])
        method = RCIMethod(content["rci_method"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: not a stored composite contract ({type(exc).__name__}); remove it to "
                          "renegotiate") from None
    if [(p.supplier_id, list(p.inputs)) for p in acc.parts] != [(p.id, list(p.inputs)) for p in port.parts]:
        raise ContractNotShared(f"{where} is for other suppliers than the case's [composition]; remove it to "
                                "renegotiate")
    for part, terms in zip(port.parts, acc.parts):
        mine = content_hash(terms.reply)
        _check_held(part.port, mine, f"contract {mine[:12]} with supplier {part.id!r} in {where}", "the supplier",
                    where)
    return StoredComposite(cid, acc, design, method)


def resume_composite(case: CaseConfig, kind: DesignKind, port, stored: StoredComposite,
                     progress: bool = True) -> tuple[IncrementalModel, NegotiationResult]:
    """Design ``kind`` rebuilt for a stored composite contract by the steps of a fresh run: a
    :class:`~.composition.CompositePort` over one :class:`StoredTermsPort` per supplier (each with
    the supplier's live declaration, ``port.declarations``: call ``port.declare()`` first) composes
    the stored replies exactly as the live suppliers' answers were composed. The RCI method is the
    stored one if the contract was designed for this kind."""
    kind = DesignKind(kind)
    if len(port.declarations) != len(port.parts):
        raise ValueError("resume_composite: declare() the composite port first")
    replies = stored.replies
    ports = {p.id: StoredTermsPort(d, terms_of_reply(r)) for p, d, r in zip(port.parts, port.declarations, replies)}
    composite = CompositePort(port.composition, ports, port.n_p, port.input_names)
    du = np.zeros(port.m)
    for p, r in zip(port.parts, replies):
        du[list(p.inputs)] = np.asarray(r.du_max, float)
    method = stored.rci_method if stored.design is kind else None
    return resume_with_port(case, kind, composite, du, method, progress)
