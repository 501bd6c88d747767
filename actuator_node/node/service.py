"""The actuator node over Zenoh: private model in, declarations and error sets out; the bench.

Queryables (keys from :mod:`protocol.keys`):

* ``declaration``: replies :class:`ActuatorDeclaration` (U_a, the dc gain if not unit, the menu);
* ``error_sets``: :class:`ErrorSetRequest` in, :class:`ErrorSetReply` out (Section III-A);
* ``switch_bounds``: :class:`SwitchBoundsRequest` in, :class:`SwitchBoundsReply` out: the error
  bounds for the samples right after a switch between two contracts (docs/math.md);
* ``contract``: :class:`ContractAcceptance` in, :class:`ContractAck` out (opens a session);
* ``contract/current``: :class:`ContractQuery` (or nothing) in, the contract held for that controller;
* ``bench/reset`` and ``bench/report``: start a closed loop on the bench, get its verdict;
* ``ping``: echoes its payload, up to MAX_PAYLOAD_BYTES (the raw round-trip baseline of ``make bench``).

**Contract sessions.** The actuator holds one contract per controller id. Accepting one opens that
controller's session and returns its key (:mod:`protocol.auth`); an acceptance for a controller
whose loop runs is refused (``CONFLICT``), so no peer can swap the contract under a running loop.
The bench runs one loop at a time, owned by the session that started it: a reset, command or
report request without that session's tag is refused (``FORBIDDEN``) or dropped and counted, and
never changes what the owner's loop applies. Commands must be for the current k with a sequence
number above every one seen. Only the owner's liveliness token going away marks the loop
``controller_lost``.

**Fair, bounded service.** Error sets are computed on a worker thread, not on Zenoh's: requests
wait in a :class:`~actuator_node.node.stores.FairQueue` (per requester and in total); a full queue is
answered ``BUSY`` at once. Answers and refusals are cached by (A_p, B_p, T_s), the cost of a
request is bounded before the work starts (:func:`~actuator_node.core.error_sets.predicted_horizons`),
and everything a peer can make grow is bounded by bytes. State and event publishers never block:
they drop for a subscriber that stops reading (congestion control DROP) and run outside every
lock, so the real-time bench keeps its period whatever any subscriber does.

The bench half (loops, commands, the real-time ticker) is :mod:`actuator_node.node.bench_service`.

A bad request never crashes the node: it gets ``reply_err`` with an :class:`ErrorReply` whose code
says what was wrong, and the node keeps serving. No actuator parameter or state is ever put on the
wire, except the declared dc gain and menu (public, part of the declaration; docs/protocol.md).
"""

from __future__ import annotations

import hashlib
import logging
import math
import secrets
import struct
import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
import zenoh

from protocol.auth import issuer_tag, tag_ok
from protocol.cli import BUSY_POLL, actuator_id, busy_poll_seconds
from protocol.codec import ProtocolError, decode, encode
from protocol.config import ConfigError
from protocol.constants import DEFAULT_CONTROLLER_ID
from protocol.contract_store import (
    CONTRACT_FILE,
    ContractMismatch,
    clean_temp,
    contract_file,
    fingerprint,
    load_contract,
    save_contract,
)
from protocol.keys import Keys
from protocol.messages import (
    ActuatorDeclaration,
    ContractAcceptance,
    ContractAck,
    ContractQuery,
    ErrorCode,
    ErrorSetReply,
    ErrorSetRequest,
    Offer,
    SwitchBoundsReply,
    SwitchBoundsRequest,
)
from protocol.session import make_config

from ..core.disclosure import Disclosure
from ..core.error_sets import (
    MAX_HORIZON,
    ROUNDOFF_INFLATION,
    TAIL_ABS_TOL,
    TAIL_REL_TOL,
    check_request,
    error_gains,
)
from ..core.errors import RequestError
from ..core.intersample import intersample_bounds, intersample_gains
from ..core.model import ActuatorModel
from ..core.switching import switch_bounds
from ..files import load_actuator, load_menu
from ..sim.bench import BenchCase, load_bench_case
from .bench_loop import BenchLoop, Session
from .bench_service import BenchQueryables
from .plumbing import QueryPlumbing, request_error_code, serve_until_stopped
from .plumbing import payload_of as _payload
from .plumbing import reply_with as _reply
from .stores import ByteLRU, FairQueue, client_of, list_bytes

__all__ = ["ActuatorService"]

log = logging.getLogger("actuator_node")

GAINS_BYTES = 4 << 20          # computed gains and cached refusals, by (A_p, B_p, T_s)
QUEUE_PER_CLIENT = 4           # error-set requests waiting, per requester
QUEUE_ITEMS = 64               # ... and in total
QUEUE_BYTES = 4 << 20          # ... in bytes (payloads)


def _channel_key(req: ErrorSetRequest) -> bytes:
    """A 32-byte digest of (A_p, B_p, T_s): the cache key of the gains (not the lists themselves,
    which are up to 2,500 floats)."""
    flat = [v for row in req.A_p for v in row] + [v for row in req.B_p for v in row]
    h = hashlib.sha256(struct.pack(f"<IId{len(flat)}d", len(req.A_p), len(req.B_p[0]), req.ts, *flat))
    return h.digest()


class ActuatorService(QueryPlumbing, BenchQueryables):
    """Declare the Zenoh entities of the actuator node on ``session``; :meth:`close` undeclares."""

    def __init__(self, session: "zenoh.Session", keys: Keys, model: ActuatorModel,
                 bench: BenchCase | None = None, realtime: bool = False, substeps: int = 30,
                 state_dir: str | None = None, on_breach: str = "reject",
                 bench_actuator: ActuatorModel | None = None, disclosure: Disclosure | None = None,
                 busy_poll: float = BUSY_POLL):
        if on_breach not in ("reject", "clamp"):
            raise ConfigError(f"--on-breach: expected reject or clamp, got {on_breach!r}")
        self.session, self.keys, self.model = session, keys, model
        self.bench_case, self.realtime, self.substeps = bench, realtime, substeps
        self.state_dir, self.on_breach = state_dir, on_breach
        self.disclosure = disclosure or Disclosure()
        self._u_decl = self.disclosure.declared_range(model.u_min, model.u_max)   # refuses an emptied U_a
        if self.disclosure.menu is not None and any(len(d) != model.m for _, d in self.disclosure.menu):
            raise ConfigError(f"--menu: every offer needs {model.m} du_max value(s), one per input")
        # the bench simulates this actuator; a test sets a slower one than the declared model
        self.truth = bench_actuator or model
        self._lock = threading.RLock()
        self._persist_lock = threading.Lock()
        self._gains = ByteLRU(GAINS_BYTES)           # channel digest -> gains lists, or a cached refusal
        # the secret of the issuer tags: an acceptance proves with the reply's tag that this
        # process declared the sets, so no reply is kept for it (nothing a peer can fill)
        self._issuer = secrets.token_bytes(32)
        self._work = FairQueue(QUEUE_PER_CLIENT, QUEUE_ITEMS, QUEUE_BYTES)
        self._sessions: OrderedDict[str, Session] = OrderedDict()
        self._loops: OrderedDict[str, BenchLoop] = OrderedDict()
        self._current: BenchLoop | None = None
        self.counters = {"requests": 0, "errors": 0, "commands": 0, "busy": 0, "forbidden": 0,
                         "foreign_commands": 0, "conflicts": 0}
        self._event_budget = (time.monotonic(), 0)
        self._stop = threading.Event()
        self._entities = []
        self.fingerprint = fingerprint(
            model={f: getattr(model, f).tolist() for f in ("A", "B", "C", "D", "u_min", "u_max")},
            dc_gain=None if model.dc_gain is None else model.dc_gain.tolist(),
            disclosure=self.disclosure.settings(),
            algorithm=[TAIL_REL_TOL, TAIL_ABS_TOL, MAX_HORIZON, ROUNDOFF_INFLATION])
        if state_dir:
            self._restore_contracts()
        s, k = session, keys
        # DROP: a subscriber that stops reading loses states, it never stalls the bench; express:
        # each state leaves at once instead of waiting to be batched
        self._state_pub = s.declare_publisher(k.plant_state, congestion_control=zenoh.CongestionControl.DROP,
                                              express=True)
        self._events = s.declare_publisher(k.events, congestion_control=zenoh.CongestionControl.DROP)
        self._worker = threading.Thread(target=self._serve_error_sets, name="error-sets", daemon=True)
        self._worker.start()
        self._entities += [
            s.declare_queryable(k.declaration, self._guard(self._on_declaration)),
            s.declare_queryable(k.error_sets, self._on_error_sets_query),
            s.declare_queryable(k.switch_bounds, self._on_switch_bounds_query),
            s.declare_queryable(k.contract, self._guard(self._on_contract)),
            s.declare_queryable(k.contract_current, self._guard(self._on_contract_current)),
            s.declare_queryable(k.ping, self._on_ping),
        ]
        if bench is not None:
            self._entities += self._declare_bench(s, k, realtime, busy_poll)
        # last: the token says "ready"
        self._token = s.liveliness().declare_token(k.liveliness)

    def _on_ping(self, query) -> None:
        with query:
            if not self._too_large(query):
                _reply(query, _payload(query))

    # contract queryables --------------------------------------------------------------------
    def _on_declaration(self, payload: bytes) -> ActuatorDeclaration:
        """Step 1 of Algorithm 1: U_a (rounded inward under disclosure control), the dc gain
        K_a = diag(dc_gain) when the model declares one, and the menu if there is one."""
        m = self.model
        gain = None if m.dc_gain is None else m.dc_gain.tolist()
        menu = None if self.disclosure.menu is None else [Offer(ts=ts, du_max=list(du)) for ts, du in self.disclosure.menu]
        lo, hi = self._u_decl
        return ActuatorDeclaration(actuator_id=self.keys.actuator_id, n_inputs=m.m, u_min=lo, u_max=hi,
                                   dc_gain=gain, menu=menu)

    def _take_in(self, query, parse):
        """Zenoh's thread: size check and decoding (bounded by the payload limit) of a request for
        the worker. Returns (payload, ``parse(payload)``), or None when the query is already dropped
        or refused (the typed refusal of the ProtocolError ``parse`` raised)."""
        if self._too_large(query):
            query.drop()
            return None
        data = _payload(query)
        try:
            return data, parse(data)
        except ProtocolError as exc:
            with query:
                self.counters["requests"] += 1
                self._reply_err(query, exc.code, exc.message, exc.request_id)
            return None

    def _offer(self, query, req, handler, data: bytes, what: str) -> None:
        """Queue ``handler`` for the worker (fair per requester), or answer BUSY at once."""
        if not self._work.offer(client_of(req.request_id), (query, handler), len(data) + 1024):
            with query:
                self.counters["busy"] += 1
                self._reply_err(query, ErrorCode.BUSY, f"the actuator is busy (too many {what} waiting); "
                                "retry after a short backoff", req.request_id)

    def _on_error_sets_query(self, query) -> None:
        """A request whose answer or refusal is cached is answered on Zenoh's thread at once (a
        lookup and a few products); any other goes to the worker through the fair queue, or is
        answered BUSY at once."""
        taken = self._take_in(query, self._parse)
        if taken is None:
            return
        data, (req, key) = taken
        g = self._gains.get(key)
        if g is not None:
            with query:
                self._answer(query, lambda _: self._error_sets(req, key, g), data)
            return
        self._offer(query, req, lambda _: self._error_sets(req, key), data, "error-set requests")

    def _serve_error_sets(self) -> None:
        """The worker: one request at a time, round robin over requesters."""
        while not self._stop.is_set():
            item = self._work.take(timeout=0.5)
            if item is None:
                continue
            query, handler = item
            with query:
                self._answer(query, handler, b"")

    def _on_switch_bounds_query(self, query) -> None:
        """Transition bounds after a switch between two contracts (issue 9): decoded and checked on
        Zenoh's thread, computed by the worker through the same fair queue as the error sets (the
        cost grows with the steps asked for, so it never runs on Zenoh's thread)."""
        taken = self._take_in(query, self._parse_switch)
        if taken is not None:
            data, req = taken
            self._offer(query, req, lambda _: self._switch_bounds(req), data, "requests")

    def _parse_switch(self, payload: bytes) -> SwitchBoundsRequest:
        """Decode and check a switch-bounds request (raises only ProtocolError, as :meth:`_parse`)."""
        req = decode(payload, SwitchBoundsRequest)
        m = self.model.m
        if len(req.du_to) != m:
            raise ProtocolError(ErrorCode.BAD_DIMENSIONS, f"du_to has {len(req.du_to)} entries; this actuator "
                                f"has {m} input(s)", req.request_id)
        if min(req.du_from + req.du_to) <= 0:
            raise ProtocolError(ErrorCode.BAD_VALUE, "du_from, du_to: every entry must be > 0", req.request_id)
        for name, du in (("du_from", req.du_from), ("du_to", req.du_to)):
            if not self.disclosure.match(req.ts, du):
                raise ProtocolError(ErrorCode.BAD_VALUE, f"{name}: (ts, du) = ({req.ts:g}, {du}) is not on this "
                                    "actuator's menu; its declaration lists the (ts, du_max) pairs it answers",
                                    req.request_id)
        return req

    def _switch_bounds(self, req: SwitchBoundsRequest) -> SwitchBoundsReply:
        """W_x^(s), W_u^(s) (actuator_node.core.switching), rounded up under disclosure control."""
        try:
            sb = switch_bounds(self.model, np.array(req.A_p), np.array(req.B_p), req.ts, np.array(req.du_from),
                               np.array(req.du_to), req.steps)
        except RequestError as exc:   # as in _error_sets: the code of its kind, with the request's id
            raise ProtocolError(request_error_code(exc), str(exc), req.request_id) from None
        W_x, W_u, W_x_to, W_u_to = sb.W_x.tolist(), sb.W_u.tolist(), sb.W_x_to.tolist(), sb.W_u_to.tolist()
        if not all(math.isfinite(w) for w in W_x_to + W_u_to + [v for row in W_x + W_u for v in row]):
            raise ProtocolError(ErrorCode.INFEASIBLE, "no finite transition bound for these contracts and T_s",
                                req.request_id)
        d = self.disclosure
        if d.round_digits is not None:   # outward, like the error sets
            W_x, W_u = d.rows(W_x), d.rows(W_u)
            W_x_to, W_u_to = d.bounds(W_x_to), d.bounds(W_u_to)
        reply = SwitchBoundsReply(request_id=req.request_id, du_from=list(req.du_from), du_to=list(req.du_to),
                                  ts=req.ts, W_x=W_x, W_u=W_u, W_x_to=W_x_to, W_u_to=W_u_to)
        try:   # steps + 1 rows of n_p may not fit in a payload: TOO_LARGE with the request's id
            encode(reply, revalidate=False)
        except ProtocolError as exc:
            raise ProtocolError(exc.code, exc.message, req.request_id) from None
        return reply

    def _parse(self, payload: bytes) -> tuple[ErrorSetRequest, bytes]:
        """Decode and check an error-set request; returns it with its channel's cache key. Raises
        only ProtocolError (decode's, or a refusal of the checks here)."""
        req = decode(payload, ErrorSetRequest)   # schema, finiteness, square A_p, B_p rows x len(du_max)
        m = self.model.m
        if req.n_inputs != m:
            raise ProtocolError(ErrorCode.BAD_DIMENSIONS, f"du_max has {req.n_inputs} entries; this actuator "
                                f"has {m} input(s)", req.request_id)
        du = req.du_max
        if min(du) <= 0:
            raise ProtocolError(ErrorCode.BAD_VALUE, "du_max: every entry must be > 0", req.request_id)
        if not self.disclosure.match(req.ts, du):
            raise ProtocolError(ErrorCode.BAD_VALUE, f"(ts, du_max) = ({req.ts:g}, {du}) is not on this actuator's "
                                "menu; its declaration lists the (ts, du_max) pairs it answers", req.request_id)
        return req, _channel_key(req)

    def _error_sets(self, req: ErrorSetRequest, key: bytes, g=None) -> ErrorSetReply:
        """(16a)-(16b) for a parsed request, from the cached gains ``g`` or computed now."""
        du = req.du_max
        # The gains depend on (A_p, B_p, T_s) only; W is linear in du_max (16a)-(16b). Refusals are
        # cached as well, so a repeated bad request costs a lookup. The request path is plain
        # Python on small lists, where numpy's per-call overhead would dominate.
        if g is None:
            g = self._gains.get(key)
        if g is None:
            try:
                A_p, B_p, _, _ = check_request(self.model, np.array(req.A_p), np.array(req.B_p), req.ts, np.array(du))
                G = error_gains(self.model, A_p, B_p, req.ts)
                g = (G.Hx.tolist(), G.Hu.tolist(), G.Hx_paper.tolist(), G.horizon, G.tail_x.tolist(),
                     G.tail_u.tolist())
                self._gains.put(key, g, list_bytes(*g[:3], *g[4:]))
            except RequestError as exc:
                g = ProtocolError(request_error_code(exc), str(exc))
                self._gains.put(key, g, 800 + len(g.message))   # ~740 B measured (tracemalloc)
        if isinstance(g, ProtocolError):
            raise ProtocolError(g.code, g.message, req.request_id)
        Hx, Hu, Hxp, horizon, tx, tu = g

        def times(M):
            return [sum(a * b for a, b in zip(row, du)) for row in M]

        W_x, W_u, W_xp = times(Hx), times(Hu), times(Hxp)
        tail = max(times(tx) + times(tu))
        if not all(math.isfinite(w) and w >= 0 for w in W_x + W_u + W_xp):
            raise ProtocolError(ErrorCode.INFEASIBLE, "no finite error set for this Delta U and T_s", req.request_id)
        d = self.disclosure
        if d.round_digits is not None:   # outward: the declared sets still contain the true ones
            W_x, W_u, W_xp, tail, horizon = d.bounds(W_x), d.bounds(W_u), None, d.bounds([tail])[0], d.horizon(horizon)
        inter = {} if req.intersample is None else self._intersample(req, key, du)
        # built from validated inputs and checked values: no second validation pass
        reply = ErrorSetReply.model_construct(request_id=req.request_id, du_max=list(du), ts=req.ts, W_x=W_x,
                                              W_u=W_u, W_x_paper=W_xp, truncation=horizon, tail_bound=tail,
                                              issuer_tag=issuer_tag(self._issuer, du, req.ts, W_x, W_u), **inter)
        return reply

    def _intersample(self, req: ErrorSetRequest, key: bytes, du) -> dict:
        """W_x_inter, W_u_inter for a request with ``intersample`` (actuator_node.core.intersample), from
        gains cached per channel and number of cells; rounded up under disclosure control. The
        issuer tag stays over (du_max, ts, W_x, W_u), the terms an acceptance repeats: these bounds
        are a disclosure derived from the same request, not a term the actuator holds a loop to."""
        ikey = key + b"|intersample|%d" % req.intersample
        g = self._gains.get(ikey)
        if g is None:
            try:
                g = intersample_gains(self.model, np.array(req.A_p), np.array(req.B_p), req.ts, req.intersample)
                self._gains.put(ikey, g, g.Gx.nbytes + g.Gu.nbytes + 400)
            except RequestError as exc:
                g = ProtocolError(request_error_code(exc), str(exc))
                self._gains.put(ikey, g, 800 + len(g.message))
        if isinstance(g, ProtocolError):
            raise ProtocolError(g.code, g.message, req.request_id)
        wx, wu = intersample_bounds(g, np.array(du, float))
        wx, wu = wx.tolist(), wu.tolist()
        if not all(math.isfinite(w) and w >= 0 for row in wx + wu for w in row):
            raise ProtocolError(ErrorCode.INFEASIBLE, "no finite inter-sample bound for this Delta U and T_s",
                                req.request_id)
        d = self.disclosure
        if d.round_digits is not None:   # outward, like the error sets
            wx, wu = d.rows(wx), d.rows(wu)
        return {"W_x_inter": wx, "W_u_inter": wu}

    def _on_contract(self, payload: bytes) -> ContractAck:
        acc = decode(payload, ContractAcceptance)
        owner = acc.owner
        terms = {"du_max": list(acc.du_max), "ts": acc.ts, "W_x": list(acc.W_x), "W_u": list(acc.W_u)}
        genuine = tag_ok(issuer_tag(self._issuer, acc.du_max, acc.ts, acc.W_x, acc.W_u), acc.issuer_tag)
        with self._lock:
            old = self._sessions.get(owner)
            # a contract restored from disk (no key yet) may be accepted again by its controller
            restored = (old is not None and old.key is None and old.contract_id == acc.contract_id
                        and old.terms == terms)
            if not (genuine or restored):
                raise ProtocolError(ErrorCode.UNKNOWN_CONTRACT, f"unknown contract id {acc.contract_id[:16]}...: accept a "
                                    "reply of this actuator process as it was sent, with its issuer_tag (a reply of "
                                    "an earlier run, or with other sets, is not one: ask for the error sets again)")
            self._refuse_if_running(owner, old)
            if not acc.accepted:
                return ContractAck(contract_id=acc.contract_id, accepted=False, message="declined contract noted")
            sess = self._open_session(owner, terms, acc.contract_id, old)
        if self.state_dir:
            with self._persist_lock:
                save_contract(self.state_dir, acc.contract_id, terms, self.fingerprint, contract_file(owner))
        self._event(f"contract {acc.contract_id[:12]} agreed with {owner}: du_max {terms['du_max']}, ts {acc.ts}")
        return ContractAck(contract_id=acc.contract_id, accepted=True, message="contract agreed",
                           session_key=sess.key)

    def _on_contract_current(self, payload: bytes) -> ContractAck:
        owner = decode(payload, ContractQuery).controller_id if payload else DEFAULT_CONTROLLER_ID
        with self._lock:
            sess = self._sessions.get(owner)
        if sess is None:
            raise ProtocolError(ErrorCode.BAD_VALUE, f"no contract agreed with this actuator for controller {owner!r}")
        return ContractAck(contract_id=sess.contract_id, accepted=True, message="contract held")

    def _restore_contracts(self) -> None:
        """Resume the contracts of ``state_dir`` that this model and these settings computed. One
        computed from another model (or other disclosure settings, or by an older version without
        a fingerprint) is set aside as ``*.stale`` with a warning: the controller renegotiates."""
        d = Path(self.state_dir)
        for p in clean_temp(d):
            log.warning("removed %s (left by an interrupted write)", p)
        for path in sorted(d.glob("contract*.json")) if d.is_dir() else []:
            owner = DEFAULT_CONTROLLER_ID if path.name == CONTRACT_FILE else path.stem[len("contract-"):]
            try:
                stored = load_contract(d, self.fingerprint, path.name)
            except ContractMismatch as exc:
                stale = path.with_name(path.name + ".stale")
                path.replace(stale)
                log.warning("%s; moved to %s, controller %r must negotiate again", exc, stale.name, owner)
                continue
            if stored is None:
                continue
            cid, content = stored
            if (not isinstance(content, dict) or set(content) != {"du_max", "ts", "W_x", "W_u"}
                    or len(content["du_max"]) != self.model.m):
                raise ConfigError(f"{path}: stored contract is not one of this actuator's; remove it")
            # no key: the controller accepts it again to open a session
            self._sessions[owner] = Session(owner, content, cid, None)
            log.info("resumed contract %s of controller %s from %s", cid[:12], owner, self.state_dir)

    def close(self) -> None:
        self._stop.set()
        for q, _ in self._work.drain():   # (query, handler)
            try:
                with q:
                    self._reply_err(q, ErrorCode.BUSY, "the actuator is shutting down")
            except Exception:
                pass
        for e in [self._token, *self._entities, self._state_pub, self._events]:
            try:
                e.undeclare()
            except Exception:
                pass
        self._worker.join(timeout=2)
        self._join_bench()


def serve_main(args) -> int:
    """``actuator-node serve``: run until SIGINT/SIGTERM."""
    model = load_actuator(args.actuator)
    truth = load_actuator(args.bench_actuator) if args.bench_actuator else None
    if truth is not None and truth.m != model.m:
        raise ConfigError(f"--bench-actuator: {truth.m} input(s), the declared model has {model.m}")
    case = load_bench_case(args.bench_case) if args.bench_case else None
    if case is not None and case.plant.B.shape[1] != model.m:
        raise ConfigError(f"{args.bench_case}: plant.B has {case.plant.B.shape[1]} input(s), the actuator {model.m}")
    busy_poll = busy_poll_seconds(args)
    disclosure = Disclosure(getattr(args, "round_digits", None),
                            load_menu(args.menu, model.m) if getattr(args, "menu", None) else None)
    try:
        keys = Keys(args.prefix, actuator_id(args))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    cfg = make_config(args.zenoh_config, args.listen, args.connect)

    def start(session):
        svc = ActuatorService(session, keys, model, case, realtime=args.realtime, substeps=args.substeps,
                              state_dir=args.state_dir, on_breach=args.on_breach, bench_actuator=truth,
                              disclosure=disclosure, busy_poll=busy_poll)
        log.info("actuator %s serving under %s (bench: %s)", keys.actuator_id, keys.actuator,
                 "off" if case is None else ("real time" if args.realtime else "lockstep"))
        return svc

    return serve_until_stopped(cfg, start, f"actuator-node: serving {keys.actuator} ")
