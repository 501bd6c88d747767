"""The controller's Zenoh client of the actuator: the port of Algorithm 1 (:class:`ZenohActuatorPort`),
the query with retries that every client uses (:func:`query`) and the watch on the actuator's
liveliness token. The bench's client is :mod:`.bench`.

Only :mod:`protocol` messages cross: Delta U, T_s, (A_p, B_p) out; U_a, W_x, W_u in. Every reply
is decoded and checked before use; an error reply becomes a :class:`RemoteError` with the
actuator's code, a missing reply a :class:`ActuatorUnavailable`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid

import numpy as np
import zenoh

from protocol.codec import ProtocolError, content_hash, decode, encode
from protocol.constants import DEFAULT_CONTROLLER_ID
from protocol.keys import Keys
from protocol.messages import (
    ActuatorDeclaration, ContractAck, ContractAcceptance, ContractQuery, ErrorCode, ErrorReply, ErrorSetReply,
    ErrorSetRequest, SwitchBoundsReply, SwitchBoundsRequest,
)
from protocol.tap import tap

from ..core.negotiation import Contract, Declaration, ErrorSetAnswer
from .errors import ActuatorUnavailable, RemoteError

__all__ = ["ZenohActuatorPort", "query", "ActuatorWatch", "as_declaration", "RETRIES", "BACKOFF"]

#: A query without a reply is retried this many times, waiting BACKOFF * 2**i between attempts.
RETRIES = 3
BACKOFF = 0.2

log = logging.getLogger("controller_node")


def query(session: "zenoh.Session", key: str, msg, expected, timeout: float, retries: int = RETRIES,
          backoff: float = BACKOFF):
    """One decoded answer to a get(), or an exception that says what happened.

    A get() that brings no reply within ``timeout`` (the actuator killed, frozen or cut off) is
    retried ``retries`` times with exponential backoff; then :class:`ActuatorUnavailable`. The
    bound on the total wait is (retries + 1) * timeout + backoff * (2**retries - 1). Every query
    here is idempotent, so a retry cannot do harm. An error reply is final (no retry), except
    ``BUSY``: the actuator's queue was full, and the request is retried after the same backoff.
    """
    payload = None if msg is None else encode(msg, revalidate=False)   # built here, hence validated
    transport = ""
    for attempt in range(retries + 1):
        if attempt:
            if transport == " (actuator busy)":
                log.warning("the actuator is busy on %s; retry %d of %d", key, attempt, retries)
            else:
                log.warning("no reply on %s within %g s%s; retry %d of %d", key, timeout, transport, attempt, retries)
            time.sleep(backoff * 2 ** (attempt - 1))
        tap("controller", "query-out", key, payload)
        for reply in session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                tap("controller", "reply-in", key, data)
                try:
                    return decode(data, expected)
                except ProtocolError as exc:
                    raise RemoteError(exc.code, f"unusable reply on {key}: {exc.message}") from None
            data = reply.err.payload.to_bytes()
            tap("controller", "reply-err-in", key, data)
            try:
                err = decode(data, ErrorReply)
            except ProtocolError:
                # not the actuator's answer: Zenoh's own (e.g. its query timeout); retried
                transport = f" (Zenoh: {data[:60].decode('utf-8', 'replace')})"
                break
            if err.code is ErrorCode.BUSY and attempt < retries:
                transport = " (actuator busy)"
                break
            raise RemoteError(err.code, err.message)
    raise ActuatorUnavailable(f"no reply on {key} after {retries + 1} attempts of {timeout:g} s each "
                              "(actuator stopped, frozen or unreachable)")


class ActuatorWatch:
    """Follows the actuator's liveliness token; ``lost`` is set when it goes away."""

    def __init__(self, session: "zenoh.Session", keys: Keys):
        self.lost = threading.Event()
        self.events: list[str] = []
        self._sub = session.liveliness().declare_subscriber(keys.liveliness, self._on)

    def _on(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.events.append(f"actuator liveliness token {sample.key_expr} dropped at {time.time():.3f}")
            self.lost.set()

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


def as_declaration(d: ActuatorDeclaration) -> Declaration:
    """Algorithm 1's :class:`~controller_node.core.negotiation.Declaration` from a decoded declaration."""
    # dc_gain: K_a = diag(dc_gain), already checked by decode (m nonzero finite floats); None = unit gain
    menu = None if d.menu is None else tuple((o.ts, np.array(o.du_max, float)) for o in d.menu)
    return Declaration(np.array(d.u_min, float), np.array(d.u_max, float),
                       None if d.dc_gain is None else np.array(d.dc_gain, dtype=float), menu)


class ZenohActuatorPort:
    """:class:`controller_node.core.negotiation.ActuatorPort` over Zenoh queries."""

    def __init__(self, session: "zenoh.Session", keys: Keys, timeout: float = 5.0, retries: int = RETRIES,
                 controller_id: str = DEFAULT_CONTROLLER_ID):
        self.session, self.keys, self.timeout, self.retries = session, keys, timeout, retries
        self.controller_id = controller_id
        #: the key of the session the last accepted contract opened (None before)
        self.session_key: str | None = None
        self.replies: dict[tuple, ErrorSetReply] = {}
        self.round_trips: list[float] = []
        self._channel: tuple | None = None   # (A_p, B_p) objects and their lists, converted once
        self._rid = (uuid.uuid4().hex[:16], 0)   # request ids: a random prefix per port and a counter

    def declare(self) -> Declaration:
        return as_declaration(query(self.session, self.keys.declaration, None, ActuatorDeclaration, self.timeout,
                                    self.retries))

    def error_sets(self, du_max, ts, A_p, B_p, intersample: int | None = None) -> ErrorSetAnswer:
        # Plain Python on the request path: it runs once per query on a cold cache, where each
        # numpy call costs more than the arithmetic (see make bench).
        du = [float(x) for x in np.ravel(du_max)]
        ts = float(ts)
        if not all(math.isfinite(x) and x > 0 for x in du) or not (math.isfinite(ts) and ts > 0):
            raise ValueError(f"error-set request needs finite du_max > 0 and ts > 0, got {du}, {ts}")
        if self._channel is None or self._channel[0] is not A_p or self._channel[1] is not B_p:
            A, B = np.asarray(A_p, float), np.asarray(B_p, float)
            if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
                raise ValueError("the plant channel (A_p, B_p) must be finite")
            self._channel = (A_p, B_p, A.tolist(), B.tolist())
        # checked above; the actuator validates every request again on arrival
        prefix, n = self._rid
        self._rid = (prefix, n + 1)
        inter = {} if intersample is None else {"intersample": int(intersample)}
        req = ErrorSetRequest.model_construct(request_id=f"{prefix}-{n}", du_max=du, ts=ts,
                                              A_p=self._channel[2], B_p=self._channel[3], **inter)
        t0 = time.perf_counter()
        rep = query(self.session, self.keys.error_sets, req, ErrorSetReply, self.timeout, self.retries)
        self.round_trips.append(time.perf_counter() - t0)
        if not rep.answers(req):
            raise RemoteError(ErrorCode.BAD_VALUE, "error-set reply does not answer the request sent")
        self.replies[(tuple(du), ts)] = rep
        ans = ErrorSetAnswer(np.array(rep.W_x), np.array(rep.W_u),
                             None if rep.W_x_paper is None else np.array(rep.W_x_paper))
        if intersample is None:
            return ans
        # the inter-sample bounds ride along (controller_node.core.negotiation reads them by name)
        return ErrorSetAnswer(ans.W_x, ans.W_u, ans.W_x_paper, np.array(rep.W_x_inter, float),
                              np.array(rep.W_u_inter, float))

    def switch_bounds(self, du_from, du_to, ts, A_p, B_p, steps: int) -> SwitchBoundsReply:
        """The actuator's transition bounds W_x^(s), W_u^(s), s = 0 .. steps, for a switch from
        Delta U = du_from to du_to (:class:`protocol.SwitchBoundsRequest`); the reply's ``W_x``,
        ``W_u`` are lists of rows, one per s."""
        prefix, n = self._rid
        self._rid = (prefix, n + 1)
        try:
            req = SwitchBoundsRequest(request_id=f"{prefix}-{n}", du_from=[float(v) for v in np.ravel(du_from)],
                                      du_to=[float(v) for v in np.ravel(du_to)], ts=float(ts),
                                      A_p=np.asarray(A_p, float).tolist(), B_p=np.asarray(B_p, float).tolist(),
                                      steps=int(steps))
        except ValueError as exc:
            raise ValueError(f"switch-bounds request: {exc}") from None
        rep = query(self.session, self.keys.switch_bounds, req, SwitchBoundsReply, self.timeout, self.retries)
        if not rep.answers(req):
            raise RemoteError(ErrorCode.BAD_VALUE, "switch-bounds reply does not answer the request sent")
        return rep

    def reply_for(self, contract: Contract) -> ErrorSetReply:
        """The actuator's reply that a contract was built from."""
        return self.replies[(tuple(np.asarray(contract.du_max, float).tolist()), float(contract.ts))]

    def current_contract(self) -> str:
        """The id of the contract the actuator holds for this controller (RemoteError if none)."""
        msg = None if self.controller_id == DEFAULT_CONTROLLER_ID else ContractQuery(controller_id=self.controller_id)
        ack = query(self.session, self.keys.contract_current, msg, ContractAck, self.timeout, self.retries)
        return ack.contract_id

    def accept(self, contract: Contract, accepted: bool = True) -> ContractAck:
        """Tell the actuator which of its replies is the agreed contract (8); an accepted one
        opens this controller's session (``session_key``).

        If the actuator no longer knows this reply (``UNKNOWN_CONTRACT``: it was restarted since
        it sent it), the same (Delta U, T_s) is asked again and the new reply accepted, provided
        its error sets are the same."""
        rep = self.reply_for(contract)
        try:
            return self.accept_reply(rep, accepted)
        except RemoteError as exc:
            if exc.code is not ErrorCode.UNKNOWN_CONTRACT or self._channel is None:
                raise
        log.info("the actuator no longer holds reply %s; asking for the same error sets again", rep.request_id)
        self.error_sets(np.array(rep.du_max), rep.ts, self._channel[0], self._channel[1])
        again = self.replies[(tuple(rep.du_max), rep.ts)]
        if (again.W_x, again.W_u) != (rep.W_x, rep.W_u):
            raise RemoteError(ErrorCode.BAD_VALUE, "the actuator's error sets for the agreed Delta U changed between the "
                              "negotiation and the acceptance; refusing to accept either")
        return self.accept_reply(again, accepted)

    def accept_reply(self, rep: ErrorSetReply, accepted: bool = True) -> ContractAck:
        """Accept (or decline) the actuator's reply ``rep`` itself (e.g. a stored contract)."""
        cid = None if self.controller_id == DEFAULT_CONTROLLER_ID else self.controller_id
        acc = ContractAcceptance(contract_id=content_hash(rep), du_max=rep.du_max, ts=rep.ts, W_x=rep.W_x,
                                 W_u=rep.W_u, accepted=accepted, controller_id=cid, issuer_tag=rep.issuer_tag)
        ack = query(self.session, self.keys.contract, acc, ContractAck, self.timeout, self.retries)
        if ack.contract_id != acc.contract_id:
            raise RemoteError(ErrorCode.BAD_VALUE, "contract acknowledgement names another contract")
        if accepted and ack.accepted:
            if ack.session_key is None:
                raise RemoteError(ErrorCode.BAD_VALUE, "the actuator agreed the contract but opened no session (no key)")
            self.session_key = ack.session_key
        return ack
