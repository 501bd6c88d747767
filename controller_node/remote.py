"""The controller's Zenoh clients: the actuator port of Algorithm 1 and the remote bench.

Only :mod:`protocol` messages cross: Delta U, T_s, (A_p, B_p) and commands out; U_a, W_x, W_u
and plant states x_p in. Every reply is decoded and checked before use; an error reply becomes a
:class:`RemoteError` with the actuator's code, a missing reply a :class:`ActuatorUnavailable`.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
import uuid

import numpy as np
import zenoh

from protocol import (
    ActuatorDeclaration, BenchReport, ContractAck, ContractAcceptance, ErrorCode, ErrorReply, ErrorSetReply,
    ErrorSetRequest, Keys, LoopStart, PlantState, ProtocolError, content_hash, decode, encode,
)
from protocol.cli import BUSY_POLL, checked_busy_poll
from protocol.codec import decode_plant_state, encode_command
from protocol.auth import loop_tags, request_tag, state_tag, tag_ok
from protocol.messages import DEFAULT_CONTROLLER_ID, ContractQuery, SwitchBoundsReply, SwitchBoundsRequest

from protocol.tap import ON as TAP, tap
from protocol.trace import ON as TRACE, mark

from .errors import ActuatorLost, ActuatorUnavailable, BenchProtocolError, RemoteError
from .lockstep import POLL_CHANNEL, POLL_SLEEP, _Lockstep, _Run  # noqa: F401 (re-exported)
from .loop_core import checked_loop_cpu
from .negotiation import Contract, Declaration, ErrorSetAnswer

__all__ = ["ActuatorLost", "ActuatorUnavailable", "RemoteError", "BenchProtocolError", "ZenohActuatorPort",
           "ZenohBench", "query", "ActuatorWatch"]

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
                    raise RemoteError(str(exc.code), f"unusable reply on {key}: {exc.message}") from None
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
            raise RemoteError(str(err.code), err.message)
    raise ActuatorUnavailable(f"no reply on {key} after {retries + 1} attempts of {timeout:g} s each "
                              "(actuator stopped, frozen or unreachable)")


class ActuatorWatch:
    """Follows the actuator's liveliness token; ``lost`` is set when it goes away."""

    def __init__(self, session: "zenoh.Session", keys: Keys):
        import threading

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
    """Algorithm 1's :class:`~controller_node.negotiation.Declaration` from a decoded declaration."""
    # dc_gain: K_a = diag(dc_gain), already checked by decode (m nonzero finite floats); None = unit gain
    menu = None if d.menu is None else tuple((o.ts, np.array(o.du_max, float)) for o in d.menu)
    return Declaration(np.array(d.u_min, float), np.array(d.u_max, float),
                       None if d.dc_gain is None else np.array(d.dc_gain, dtype=float), menu)


class ZenohActuatorPort:
    """:class:`controller_node.negotiation.ActuatorPort` over Zenoh queries."""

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
            raise RemoteError("BAD_VALUE", "error-set reply does not answer the request sent")
        self.replies[(tuple(du), ts)] = rep
        ans = ErrorSetAnswer(np.array(rep.W_x), np.array(rep.W_u),
                             None if rep.W_x_paper is None else np.array(rep.W_x_paper))
        if intersample is None:
            return ans
        # the inter-sample bounds ride along (controller_node.negotiation reads them by name)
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
            raise RemoteError("BAD_VALUE", "switch-bounds reply does not answer the request sent")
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

        If the actuator no longer knows this reply ("unknown contract id": it was restarted since
        it sent it), the same (Delta U, T_s) is asked again and the new reply accepted, provided
        its error sets are the same."""
        rep = self.reply_for(contract)
        try:
            return self.accept_reply(rep, accepted)
        except RemoteError as exc:
            if exc.code != "BAD_VALUE" or "unknown contract id" not in str(exc) or self._channel is None:
                raise
        log.info("the actuator no longer holds reply %s; asking for the same error sets again", rep.request_id)
        self.error_sets(np.array(rep.du_max), rep.ts, self._channel[0], self._channel[1])
        again = self.replies[(tuple(rep.du_max), rep.ts)]
        if (again.W_x, again.W_u) != (rep.W_x, rep.W_u):
            raise RemoteError("BAD_VALUE", "the actuator's error sets for the agreed Delta U changed between the "
                              "negotiation and the acceptance; refusing to accept either")
        return self.accept_reply(again, accepted)

    def accept_reply(self, rep: ErrorSetReply, accepted: bool = True) -> ContractAck:
        """Accept (or decline) the actuator's reply ``rep`` itself (e.g. a stored contract)."""
        cid = None if self.controller_id == DEFAULT_CONTROLLER_ID else self.controller_id
        acc = ContractAcceptance(contract_id=content_hash(rep), du_max=rep.du_max, ts=rep.ts, W_x=rep.W_x,
                                 W_u=rep.W_u, accepted=accepted, controller_id=cid, issuer_tag=rep.issuer_tag)
        ack = query(self.session, self.keys.contract, acc, ContractAck, self.timeout, self.retries)
        if ack.contract_id != acc.contract_id:
            raise RemoteError("BAD_VALUE", "contract acknowledgement names another contract")
        if accepted and ack.accepted:
            if ack.session_key is None:
                raise RemoteError("BAD_VALUE", "the actuator agreed the contract but opened no session (no key)")
            self.session_key = ack.session_key
        return ack


class ZenohBench(_Lockstep):
    """:class:`controller_node.loop.PlantPort` over Zenoh: commands out, plant states in.

    Bound to this controller's contract session (:meth:`bind`, with the key the accepted contract
    opened): the loop start, every command and the report request carry the session's tags, and
    only plant states tagged with the same key are acted on (:mod:`protocol.auth`). States
    without a valid tag (another peer's, or forged) are dropped and counted (``forged``), so are
    replays of genuine ones (``dropped``). The sequence rules are strict: in lockstep the next
    state is for k + 1 exactly; in real time (the bench says which in its first state) for any
    instant above k, the newest one being used. A genuine state that breaks them raises
    :class:`BenchProtocolError`: the run stops with a non-zero exit, never quietly.

    ``busy_poll`` (seconds, default :data:`protocol.cli.BUSY_POLL`): a lockstep loop (:meth:`run_lockstep`)
    reads the plant states from a Zenoh FIFO channel in the calling thread, and for this long
    after each command it polls without sleeping (``os.sched_yield`` between polls, so that any
    other runnable thread still gets the core). On this machine (a VM) a core that idles for
    even 300 us comes back with cold caches: the same step then costs about 1.5x as long as
    after 300 us of spinning, and the whole loop about 1.13x as long (benchmarks/bench_latency.py,
    section ``latency``, prints both). The cost is one core kept busy while a lockstep loop waits
    for its bench. 0 turns polling off: the loop then steps in Zenoh's receive callback and the
    core sleeps between states.

    ``loop_cpu`` (a CPU number, default None): while a polled lockstep loop runs, its polling
    thread has that CPU alone (:class:`controller_node.loop_core.LoopCore`: the process's other
    threads are moved off it for the run) and spins without yielding. Keep other busy processes
    off that CPU too (the actuator node of a bench on the same machine: ``taskset``). On this
    2-CPU VM it takes the loop's latency to about 0.9x (benchmarks/bench_latency.py prints both;
    docs/latency.md). It needs Linux, two CPUs or more, and ``busy_poll`` > 0.

    A plant state of the running lockstep loop takes a short lane (:meth:`_step_next`): its map
    from :func:`protocol.codec.decode_plant_state`, its tag from the loop's
    :class:`protocol.auth.LoopTags`, no message object built; a state that is not this run's
    genuine next one takes the full rules of :meth:`_step_in_callback`, so the lane changes no
    verdict and no counter.
    """

    def __init__(self, session: "zenoh.Session", keys: Keys, timeout: float = 5.0, watch: ActuatorWatch | None = None,
                 busy_wait: float = 30.0, busy_poll: float = BUSY_POLL, loop_cpu: int | None = None):
        self.session, self.keys, self.timeout = session, keys, timeout
        self.watch = watch
        #: how long :meth:`reset` waits while another controller's loop holds the bench
        self.busy_wait = busy_wait
        self.busy_poll = checked_busy_poll(busy_poll)
        self.loop_cpu = checked_loop_cpu(loop_cpu, self.busy_poll)
        self._said_realtime = False        # the warning that loop_cpu does nothing in real time, said once
        self._states: "queue.Queue[PlantState]" = queue.Queue(maxsize=1024)
        self.dropped = 0
        self.forged = 0
        self.events: list[str] = []
        self.realtime: bool | None = None
        self._seq = 0
        self._last_state_seq = -1
        self._controller_id = DEFAULT_CONTROLLER_ID
        self._key: str | None = None
        self._run: _Run | None = None              # the lockstep loop of run_lockstep, if one runs
        self._run_lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.plant_state, self._on_state)
        # DROP: a third peer subscribed to the commands that stops reading must not stall this loop
        self._pub = session.declare_publisher(keys.command, congestion_control=zenoh.CongestionControl.DROP,
                                              express=True)

    def bind(self, controller_id: str, session_key: str) -> None:
        """Use the session that ``controller_id``'s accepted contract opened (its key)."""
        self._controller_id, self._key = controller_id, session_key

    def _on_state(self, sample) -> None:
        if TRACE:
            mark("C_got")
        data = sample.payload.to_bytes()
        if TAP:
            tap("controller", "sub-in", sample.key_expr, data)
        run = self._run
        if run is not None:
            # the loop's lane: a well-formed state of this run, genuine and the next one, is
            # stepped from its map; anything else (or a full check's verdict) takes the full way
            d = decode_plant_state(data)
            if TRACE:
                mark("C_dec")
            if d is not None and self._step_next(run, d):
                return
        try:
            st = decode(data, PlantState)
        except ProtocolError:
            self.dropped += 1
            return
        if self._run is not None:
            self._step_in_callback(st)
            return
        try:
            self._states.put_nowait(st)
        except queue.Full:
            self.dropped += 1          # a flood: the loop reads the newest states only anyway

    def _command(self, loop_id: str, k: int, u) -> bytes:
        if TRACE:
            mark("C_step")
        u = np.asarray(u, float).tolist()
        auth = None if self._key is None else loop_tags(self._key, loop_id).command(self._seq, k, u)
        data = encode_command(loop_id, self._seq, k, u, auth)   # = encode(Command(...)), checked
        self._seq += 1
        if TRACE:
            mark("C_enc")
        return data

    def _put(self, data: bytes) -> None:
        if TAP:
            tap("controller", "put", self.keys.command, data)
        self._pub.put(data)
        if TRACE:
            mark("C_sent")

    def _genuine(self, st: PlantState) -> bool:
        key = self._key
        ok = key is not None and tag_ok(state_tag(key, st.loop_id, st.seq, st.k, st.t, st.x_p, st.u_held), st.auth)
        if not ok:
            self.forged += 1
            if self.forged <= 10:
                self.events.append(f"dropped a plant state for loop {st.loop_id} k={st.k} without the session's "
                                   "tag (not from the bench)")
        return ok

    def _fresh(self, st: PlantState, loop_id: str, k: int) -> bool:
        """The rules a plant state passes before the loop acts on it (after the command for
        ``k``): this loop's, genuine, not a replay nor (real time) one already passed; False if it
        is dropped (counted). In lockstep a genuine state for another instant than k + 1 raises
        :class:`BenchProtocolError`."""
        if st.loop_id != loop_id:
            self.dropped += 1     # another loop's
            return False
        if not self._genuine(st):
            return False
        if st.seq <= self._last_state_seq or st.k <= k:
            self.dropped += 1     # a replay of a genuine state, or (real time) one we already passed
            return False
        if not self.realtime and st.k != k + 1:
            raise BenchProtocolError(f"the lockstep bench sent k = {st.k} after the command for k = {k} "
                                     f"(want {k + 1}); stopping the loop")
        return True

    def _check_alive(self) -> None:
        if self.watch is not None and self.watch.lost.is_set():
            raise ActuatorLost("the actuator's liveliness token went away during the closed loop")

    def _request(self, purpose: str, loop_id: str) -> LoopStart:
        if self._key is None:
            raise RemoteError("FORBIDDEN", "no contract session: accept a contract first (ZenohBench.bind)")
        cid = None if self._controller_id == DEFAULT_CONTROLLER_ID else self._controller_id
        return LoopStart(loop_id=loop_id, controller_id=cid, auth=request_tag(self._key, purpose, loop_id))

    def reset(self, loop_id: str) -> PlantState:
        while not self._states.empty():
            self._states.get_nowait()
        self._check_alive()
        deadline, pause = time.monotonic() + self.busy_wait, 0.1
        while True:
            try:
                st = query(self.session, self.keys.bench_reset, self._request("reset", loop_id), PlantState,
                           self.timeout, retries=0)
                break
            except RemoteError as exc:
                # another controller's loop holds the bench: wait for it (bounded), then give up loudly
                if exc.code != "CONFLICT" or "is running loop" not in str(exc) or time.monotonic() > deadline:
                    raise
                log.warning("%s; waiting (up to %.1f s more)", str(exc).split(": ", 1)[-1],
                            max(0.0, deadline - time.monotonic()))
                time.sleep(pause)
                pause = min(2 * pause, 2.0)
                self._check_alive()
        if st.loop_id != loop_id or st.k != 0 or not self._genuine(st):
            raise RemoteError("BAD_VALUE", "bench reset answered for another loop, or without the session's tag")
        self.realtime = bool(st.realtime)
        if self.realtime and self.loop_cpu is not None and not self._said_realtime:
            self._said_realtime = True
            log.warning("loop_cpu %d: the bench runs in real time; only a lockstep loop polls, so this loop "
                        "runs without a CPU of its own", self.loop_cpu)
        self._last_state_seq = st.seq
        return st

    def apply(self, loop_id: str, k: int, u) -> PlantState:
        self._put(self._command(loop_id, k, u))
        deadline = time.monotonic() + self.timeout
        newest = None
        while True:
            self._check_alive()
            remaining = deadline - time.monotonic()
            if newest is not None and self._states.empty():
                break
            if remaining <= 0:
                raise ActuatorUnavailable(f"no plant state after k = {k} within {self.timeout:g} s")
            try:
                st = self._states.get(timeout=min(remaining, 0.05) if newest is None else 0.0005)
            except queue.Empty:
                continue
            if not self._fresh(st, loop_id, k):
                continue
            if newest is not None:
                self.dropped += 1     # superseded by a newer state: compute on the newest only
            newest = st
            self._last_state_seq = st.seq
            if not self.realtime:
                break
        return newest

    def report(self, loop_id: str) -> BenchReport:
        return query(self.session, self.keys.bench_report, self._request("report", loop_id), BenchReport,
                     self.timeout)

    def close(self) -> None:
        for e in (self._sub, self._pub):
            try:
                e.undeclare()
            except Exception:
                pass
