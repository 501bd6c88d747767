"""Resuming a stored contract: C rebuilt for the agreed terms by the same steps as a fresh
negotiation, so that every design kind resumes with the C it was designed with.

A restarted controller (``controller-node run --state-dir``) holds the actuator's reply it agreed
and, in ``design.json``, the terms C was designed for (after a substitution these differ from
the reply: :mod:`controller_node.node.substitution`). :func:`resume_design` runs Algorithm 1 for
one round against :class:`StoredTermsPort`, a port that answers from those terms: the model, the
limits U = U_p n U_a, the design kind's error sets (none for the nominal design, the inter-sample
bounds for the intersample one), the RCI method and its budget are then exactly those of the
fresh run, with no second code path that could forget one of them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..core.model import IncrementalModel
from ..core.negotiation import Declaration, ErrorSetAnswer, NegotiationError, NegotiationResult
from ..core.rci.result import RCIMethod
from .build import negotiate_design
from .case import CaseConfig
from .kinds import DesignKind

__all__ = ["StoredTerms", "StoredTermsPort", "resume_design", "resume_with_port", "terms_of_reply"]


@dataclass(frozen=True, eq=False)
class StoredTerms:
    """The terms a stored contract's C is designed for (command units): the step bound and the
    period, the error sets (and the paper's W_x, and the inter-sample bounds where the actuator
    declared them), the agreed U if it is not the live actuator's U_a (after a substitution), and
    the RCI method C was built with (None: the case's)."""

    du_max: np.ndarray
    ts: float
    W_x: np.ndarray
    W_u: np.ndarray
    W_x_paper: np.ndarray | None = None
    W_x_inter: np.ndarray | None = None
    W_u_inter: np.ndarray | None = None
    u_lo: np.ndarray | None = None
    u_hi: np.ndarray | None = None
    rci_method: RCIMethod | None = None


class StoredTermsPort:
    """An actuator port that answers Algorithm 1 from stored terms: its declaration is the live
    actuator's (its dc gain; U_a replaced by the agreed U where the terms give one, and no menu),
    and it answers the error sets of exactly the stored Delta U and T_s."""

    def __init__(self, live: Declaration, terms: StoredTerms):
        self.terms = terms
        lo = live.u_min if terms.u_lo is None else terms.u_lo
        hi = live.u_max if terms.u_hi is None else terms.u_hi
        self.declaration = Declaration(np.asarray(lo, float), np.asarray(hi, float), live.dc_gain, None)

    def declare(self) -> Declaration:
        return self.declaration

    def error_sets(self, du_max, ts, A_p, B_p, intersample: int | None = None) -> ErrorSetAnswer:
        t = self.terms
        du = np.asarray(du_max, float)
        if du.shape != t.du_max.shape or not np.array_equal(du, t.du_max) or float(ts) != float(t.ts):
            raise NegotiationError(f"the stored contract is for Delta U {t.du_max.tolist()}, T_s {t.ts:g}; asked "
                                   f"for {du.tolist()}, {float(ts):g}")
        if intersample and (t.W_x_inter is None or t.W_u_inter is None):
            raise NegotiationError("the stored contract has no inter-sample error bounds (it was agreed for a design "
                                   "at the sampling instants only): the robust-intersample design cannot resume it; "
                                   "remove the stored contract to renegotiate")
        if intersample:
            return ErrorSetAnswer(t.W_x, t.W_u, t.W_x_paper, t.W_x_inter, t.W_u_inter)
        return ErrorSetAnswer(t.W_x, t.W_u, t.W_x_paper)


def resume_design(case: CaseConfig, kind: DesignKind, live: Declaration, terms: StoredTerms,
                  contract_terms: StoredTerms | None = None, progress: bool = True
                  ) -> tuple[IncrementalModel, NegotiationResult]:
    """The model and the negotiation result of a stored contract, C rebuilt for ``terms`` as a
    fresh run of design ``kind`` builds it (one round of Algorithm 1, see the module docstring).
    ``contract_terms`` (default ``terms``) are the error sets the contract itself carries, what
    the contract monitor checks the actuator against: after a substitution, the new actuator's
    reply, inside the terms C was designed for. NegotiationError if the terms no longer give a
    certified, non-empty C."""
    model, neg = resume_with_port(case, kind, StoredTermsPort(live, terms), terms.du_max, terms.rci_method, progress)
    c = contract_terms or terms
    contract = dataclasses.replace(neg.contract, W_x=np.asarray(c.W_x, float), W_u=np.asarray(c.W_u, float),
                                   W_x_paper=None if c.W_x_paper is None else np.asarray(c.W_x_paper, float))
    return model, dataclasses.replace(neg, contract=contract)


def resume_with_port(case: CaseConfig, kind: DesignKind, port, du_max, method: RCIMethod | None = None,
                     progress: bool = True) -> tuple[IncrementalModel, NegotiationResult]:
    """One round of Algorithm 1 for design ``kind`` at ``du_max`` against a port that answers from
    stored terms (a :class:`StoredTermsPort`, or a composite port over one per supplier): the
    steps of a fresh negotiation, C built with ``method`` (None: the case's). NegotiationError if
    the terms no longer give a certified, non-empty C."""
    kind = DesignKind(kind)
    try:
        return negotiate_design(case, port, np.asarray(du_max, float), kind, port.declare(), progress, max_rounds=1,
                                method=method)
    except NegotiationError as exc:
        raise NegotiationError(f"the stored contract no longer gives an acceptable C: {exc}") from None


def terms_of_reply(reply, rci_method: RCIMethod | None = None) -> StoredTerms:
    """The terms an actuator's stored reply (a :class:`protocol.messages.ErrorSetReply`, or
    anything with its fields) states: its Delta U, T_s, error sets and inter-sample bounds."""
    def arr(v):
        return None if v is None else np.asarray(v, float)

    return StoredTerms(np.asarray(reply.du_max, float), float(reply.ts), np.asarray(reply.W_x, float),
                       np.asarray(reply.W_u, float), arr(reply.W_x_paper), arr(reply.W_x_inter), arr(reply.W_u_inter),
                       rci_method=rci_method)
