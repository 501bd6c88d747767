"""Algorithm 1 with several suppliers: one actuator port per supplier, composed into one.

A composite plant's input channels are driven by actuators of different suppliers
(``[composition]`` of the case file, :mod:`protocol.composition`). :class:`CompositePort` is an
:class:`~controller_node.core.negotiation.ActuatorPort` over the suppliers' own ports, so
:func:`~controller_node.core.negotiation.negotiate` runs unchanged:

* step 1: each supplier declares its U_a^i (and dc gain); the composite U_a is their product, the
  dc gain diag(K_a^1, ..., K_a^S) (unit entries for a supplier that declares none);
* steps 4-5: each round asks every supplier, with its own channels' Delta u_max^i and its own
  columns B_p^i of the plant's input matrix (the existing error-set request: A_p, B_p^i, T_s);
  the answers compose as W_x = sum_i W_x^i, W_u = (W_u^1, ..., W_u^S) (docs/math.md, "Composition");
* step 7: the shrink step scales Delta Ubar as a whole, so every supplier's Delta U shrinks by the
  same factor (C is one set: an empty C does not say which supplier's error is to blame).

The agreed contract is then accepted with every supplier (:meth:`CompositePort.accept`), and the
session on the bench is opened with a :class:`~protocol.messages.CompositeAcceptance` that
carries each supplier's reply; the bench checks each with its supplier. Nothing of any supplier's
model is seen here, only what each declares.
"""

from __future__ import annotations

import time

import numpy as np

from protocol.codec import content_hash
from protocol.composition import Composition, compose
from protocol.constants import DEFAULT_CONTROLLER_ID
from protocol.keys import Keys
from protocol.messages import CompositeAcceptance, ContractAck, ErrorCode, SupplierTerms
from protocol.session import wait_for_liveliness

from ..core.negotiation import Contract, Declaration, ErrorSetAnswer, NegotiationError
from .errors import RemoteError
from .remote import query, ZenohActuatorPort

__all__ = ["CompositePort", "SupplierPort", "ZenohCompositePort", "wait_for_suppliers"]


class SupplierPort:
    """One supplier's port (its id, its channels) inside a :class:`CompositePort`."""

    def __init__(self, supplier_id: str, inputs, port):
        self.id, self.inputs, self.port = supplier_id, tuple(int(j) for j in inputs), port


class CompositePort:
    """Algorithm 1's port over several suppliers (see the module docstring).

    ``ports`` maps each supplier id of ``composition`` to its port (``declare()``,
    ``error_sets(du_max, ts, A_p, B_p)``; over Zenoh a :class:`~.remote.ZenohActuatorPort`
    with ``accept_reply`` and ``replies``). ``n_p`` is the number of plant states.
    """

    def __init__(self, composition: Composition, ports: dict, n_p: int, input_names=None):
        missing = [s.id for s in composition.suppliers if s.id not in ports]
        if missing:
            raise ValueError(f"no port for supplier {missing[0]!r}")
        self.composition = composition
        self.parts = [SupplierPort(s.id, s.inputs, ports[s.id]) for s in composition.suppliers]
        self.n_p, self.m = n_p, composition.m
        self.input_names = tuple(input_names) if input_names else tuple(f"u{j}" for j in range(self.m))
        #: (du_max, ts) -> each supplier's answer, in the order of ``parts``
        self.answers: dict[tuple, list] = {}
        #: the bench's session key once :meth:`open_bench_session` succeeded
        self.session_key: str | None = None
        self.declarations: list[Declaration] = []

    def _where(self, part: SupplierPort) -> str:
        return f"supplier {part.id!r} (input{'s' if len(part.inputs) > 1 else ''} " \
               f"{', '.join(self.input_names[j] for j in part.inputs)})"

    # step 1 ----------------------------------------------------------------------------------
    def declare(self) -> Declaration:
        lo, hi, gain = np.zeros(self.m), np.zeros(self.m), np.ones(self.m)
        any_gain = False
        self.declarations = []
        for p in self.parts:
            d = p.port.declare()
            self.declarations.append(d)
            k = len(p.inputs)
            u_min, u_max = np.ravel(np.asarray(d.u_min, float)), np.ravel(np.asarray(d.u_max, float))
            if u_min.size != k or u_max.size != k:
                raise NegotiationError(f"{self._where(p)} declares an actuator with {u_min.size} input(s); the case "
                                       f"assigns it {k}: check [composition] of the case file and the supplier's "
                                       "--id")
            if getattr(d, "menu", None) is not None:
                raise NegotiationError(f"{self._where(p)} answers only a menu of (T_s, Delta U) offers; "
                                       "negotiating a composite plant over menus is not supported")
            idx = list(p.inputs)
            lo[idx], hi[idx] = u_min, u_max
            if d.dc_gain is not None:
                g = np.ravel(np.asarray(d.dc_gain, float))
                if g.size != k:
                    raise NegotiationError(f"{self._where(p)} declares {g.size} dc gain(s) for {k} input(s)")
                gain[idx] = g
                any_gain = True
        return Declaration(lo, hi, gain if any_gain else None, None)

    # steps 4-5 -------------------------------------------------------------------------------
    def error_sets(self, du_max, ts, A_p, B_p, intersample=None) -> ErrorSetAnswer:
        """Every supplier's W^i for its own channels (A_p, B_p^i, Delta u_max^i), composed. With
        ``intersample`` (passed on to every supplier: the number of cells of [0, T_s]) also the
        bounds between sampling instants, per cell composed the same way: the sum of each
        supplier's worst case over a cell bounds the worst case of the sum."""
        du = np.asarray(du_max, float).reshape(self.m)
        B = np.asarray(B_p, float)
        answers, parts, papers, inter = [], [], [], []
        kw = {"intersample": intersample} if intersample else {}
        for p in self.parts:
            idx = list(p.inputs)
            ans = p.port.error_sets(du[idx], ts, A_p, B[:, idx], **kw)   # A_p and supplier i's columns B_p^i
            wx, wu = np.ravel(np.asarray(ans.W_x, float)), np.ravel(np.asarray(ans.W_u, float))
            if wx.size != self.n_p or wu.size != len(idx):
                raise NegotiationError(f"{self._where(p)} answered W_x of size {wx.size} (want {self.n_p}) and W_u "
                                       f"of size {wu.size} (want {len(idx)})")
            if intersample:
                wxi, wui = ans.W_x_inter, ans.W_u_inter
                if wxi is None or wui is None:
                    raise NegotiationError(f"{self._where(p)} did not declare inter-sample error bounds")
                wxi, wui = np.asarray(wxi, float), np.asarray(wui, float)
                if wxi.shape[-1:] != (self.n_p,) or wui.shape[-1:] != (len(idx),) or wxi.shape[:-1] != wui.shape[:-1]:
                    raise NegotiationError(f"{self._where(p)} answered inter-sample bounds of shapes {wxi.shape}, "
                                           f"{wui.shape} (want cells x {self.n_p}, cells x {len(idx)})")
                inter.append((wxi, wui))
            answers.append(ans)
            parts.append((du[idx], wx, wu))
            papers.append(None if ans.W_x_paper is None else np.asarray(ans.W_x_paper, float))
        _, W_x, W_u = compose(self.composition, self.n_p, parts)
        self.answers[(tuple(du.tolist()), float(ts))] = answers
        W_x_paper = None if any(w is None for w in papers) else np.sum(papers, axis=0)
        if not intersample:
            return ErrorSetAnswer(W_x, W_u, W_x_paper)
        shapes = {wxi.shape[:-1] for wxi, _ in inter}
        if len(shapes) != 1:
            raise NegotiationError(f"the suppliers answered inter-sample bounds on different grids: {sorted(shapes)}")
        W_xi = np.sum([wxi for wxi, _ in inter], axis=0)
        W_ui = np.zeros(shapes.pop() + (self.m,))
        for p, (_, wui) in zip(self.parts, inter):
            W_ui[..., list(p.inputs)] = wui
        return ErrorSetAnswer(W_x, W_u, W_x_paper, W_xi, W_ui)

    # acceptance ------------------------------------------------------------------------------
    def supplier_replies(self, contract: Contract) -> list:
        """Each supplier's reply the contract was composed from (ports with ``replies``, i.e. Zenoh)."""
        du = np.asarray(contract.du_max, float)
        out = []
        for p in self.parts:
            key = (tuple(du[list(p.inputs)].tolist()), float(contract.ts))
            out.append(p.port.replies[key])
        return out

    def accept(self, contract: Contract, accepted: bool = True):
        """Accept the contract with every supplier (each its own reply); returns their acks. A
        supplier that refuses is a NegotiationError naming it."""
        return self.accept_replies(self.supplier_replies(contract), accepted)

    def accept_replies(self, replies: list, accepted: bool = True):
        """Accept with every supplier its reply (``replies`` in the order of ``parts``: a fresh
        contract's, or the stored ones of a resumed contract); returns their acks."""
        if len(replies) != len(self.parts):
            raise ValueError(f"accept_replies: {len(replies)} replies for {len(self.parts)} suppliers")
        acks = []
        for p, rep in zip(self.parts, replies):
            ack = p.port.accept_reply(rep, accepted)
            if accepted and not ack.accepted:
                raise NegotiationError(f"{self._where(p)} refused the contract: {ack.message}")
            acks.append(ack)
        return acks

    def bench_acceptance(self, contract: Contract, controller_id: str | None) -> CompositeAcceptance:
        """The message that opens this controller's session on the composite plant's bench."""
        return self.acceptance_of(self.supplier_replies(contract), float(contract.ts), controller_id)

    def acceptance_of(self, replies: list, ts: float, controller_id: str | None) -> CompositeAcceptance:
        """The bench's session request carrying ``replies`` (in the order of ``parts``)."""
        parts = [SupplierTerms(supplier_id=p.id, inputs=list(p.inputs), reply=rep) for p, rep in zip(self.parts, replies)]
        return CompositeAcceptance(ts=float(ts), parts=parts, controller_id=controller_id)


class ZenohCompositePort(CompositePort):
    """:class:`CompositePort` over Zenoh: one :class:`~.remote.ZenohActuatorPort`
    per supplier (keys ``<prefix>/actuator/<supplier id>``), and the bench under ``bench_keys``.
    :meth:`accept` accepts with every supplier, then opens the session on the bench."""

    def __init__(self, session, composition: Composition, prefix: str, bench_keys, n_p: int, timeout: float = 5.0,
                 retries: int = 3, controller_id: str = DEFAULT_CONTROLLER_ID, input_names=None):
        ports = {s.id: ZenohActuatorPort(session, Keys(prefix, s.id), timeout, retries=retries,
                                         controller_id=controller_id) for s in composition.suppliers}
        super().__init__(composition, ports, n_p, input_names)
        self.session, self.bench_keys, self.timeout, self.retries = session, bench_keys, timeout, retries
        self.controller_id = controller_id

    @property
    def round_trips(self) -> list[float]:
        """Every supplier's error-set round trips (seconds)."""
        return [t for p in self.parts for t in p.port.round_trips]

    def accept(self, contract: Contract, accepted: bool = True):
        """Accept with every supplier, then open this controller's session on the bench; returns the
        bench's :class:`~protocol.messages.ContractAck` (``session_key`` is kept)."""
        return self.accept_replies(self.supplier_replies(contract), accepted)

    def accept_replies(self, replies: list, accepted: bool = True):
        """:meth:`CompositePort.accept_replies`, then the session on the bench (as :meth:`accept`):
        a resumed composite contract is accepted again with its stored replies."""
        super().accept_replies(replies, accepted)
        cid = None if self.controller_id == DEFAULT_CONTROLLER_ID else self.controller_id
        acc = self.acceptance_of(replies, float(replies[0].ts), cid)
        ack = query(self.session, self.bench_keys.contract, acc, ContractAck, self.timeout, self.retries)
        if ack.contract_id != content_hash(acc):
            raise RemoteError(ErrorCode.BAD_VALUE, "the bench's acknowledgement names another contract")
        if ack.accepted:
            if ack.session_key is None:
                raise RemoteError(ErrorCode.BAD_VALUE, "the bench agreed the contract but opened no session (no key)")
            self.session_key = ack.session_key
        return ack


def wait_for_suppliers(session, composition: Composition, prefix: str, wait: float) -> str | None:
    """Wait for every supplier's liveliness token; the key of the first one missing, or None."""
    deadline = time.monotonic() + wait
    for s in composition.suppliers:
        key = Keys(prefix, s.id).liveliness
        if not wait_for_liveliness(session, key, max(0.01, deadline - time.monotonic())):
            return key
    return None
