"""A controller restarted with ``--state-dir``: is the stored contract the one the actuator holds,
and the design rebuilt for it (:func:`controller_node.design.resume.resume_design`).

``contract.json`` holds the actuator's reply the controller agreed (:mod:`protocol.contract_store`)
and ``design.json`` the terms C was designed for (:mod:`.substitution`); both carry the
fingerprint of the plant channel (A_p, B_p) and T_s every error-set request discloses, so a stored
contract is never resumed for another plant.
"""

from __future__ import annotations

import numpy as np

from protocol.contract_store import ContractMismatch, clean_temp, fingerprint, load_contract
from protocol.messages import ErrorSetReply

from ..core.model import IncrementalModel
from ..core.negotiation import Declaration, NegotiationResult
from ..core.rci.result import RCIMethod
from ..design.case import CaseConfig
from ..design.kinds import DesignKind
from ..design.resume import StoredTerms, resume_design
from .errors import RemoteError
from .substitution import Basis, ContractNotShared

__all__ = ["channel_fingerprint", "stored_contract", "resume"]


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
    try:
        held = port.current_contract()
    except RemoteError as exc:
        raise ContractNotShared(f"this controller stored contract {cid[:12]} in {state_dir}, but the actuator holds "
                                f"none ({exc}); remove {state_dir}/contract.json to renegotiate") from None
    if held != cid:
        raise ContractNotShared(f"this controller stored contract {cid[:12]} in {state_dir}, but the actuator holds "
                                f"{held[:12]}; refusing to run on a contract the other side does not share "
                                f"(remove {state_dir}/contract.json to renegotiate)")
    return cid, content


def _array(v) -> np.ndarray | None:
    return None if v is None else np.asarray(v, float)


def resume(case: CaseConfig, kind: DesignKind, reply: ErrorSetReply, decl: Declaration, basis: Basis | None = None,
           progress: bool = True) -> tuple[IncrementalModel, NegotiationResult]:
    """The design ``kind`` rebuilt for a stored contract (the actuator's ``reply``). With a
    ``basis`` (``design.json``) C is built for its terms: its error sets and U (which differ from
    the reply's after a substitution) and, if it was designed for this kind, its RCI method; the
    contract keeps the reply's error sets (what the actuator now promises)."""
    kind = DesignKind(kind)
    held = StoredTerms(np.asarray(reply.du_max, float), float(reply.ts), np.asarray(reply.W_x, float),
                       np.asarray(reply.W_u, float), _array(reply.W_x_paper), _array(reply.W_x_inter),
                       _array(reply.W_u_inter))
    if basis is None:
        return resume_design(case, kind, decl, held, progress=progress)
    method = RCIMethod(basis.rci_method) if basis.rci_method and basis.design == kind else None
    designed = StoredTerms(basis.du_max, basis.ts, basis.W_x, basis.W_u, held.W_x_paper,
                           held.W_x_inter if basis.W_x_inter is None else basis.W_x_inter,
                           held.W_u_inter if basis.W_u_inter is None else basis.W_u_inter,
                           basis.u_lo, basis.u_hi, method)
    return resume_design(case, kind, decl, designed, contract_terms=held, progress=progress)
