"""The bench of a composite plant: the true plant and every supplier's true actuator, one process.

``actuator-node bench --bench-case CASE.toml --bench-actuator pump_a=A.toml --bench-actuator
pump_b=B.toml --id tank_rig`` runs the physical world of a plant whose input channels are driven
by several suppliers' actuators (``[composition]`` of the case file, :mod:`protocol.composition`).
Each supplier runs its own ``actuator-node serve --actuator ITS.toml --id ITS_ID`` (declaration,
error sets, contract; no bench). Why a bench of its own (docs/protocol.md, "Composition"): the
world is one cascade, (4) with every actuator at once, and no supplier should host another
supplier's hardware model.

The true actuators act in parallel on separate channels, so together they are one actuator with
block-diagonal dynamics (:func:`compose_actuators`): the existing bench (:class:`BenchLoop`, the
loops, sessions, commands and real-time ticker of :class:`BenchQueryables`) runs it unchanged.

**The session on the bench.** The bench checks every command against U_a and the agreed Delta U
per channel. The controller opens its session with a :class:`CompositeAcceptance` carrying each
supplier's reply as the supplier sent it. The bench accepts it only if, for every supplier of the
case, the part covers exactly that supplier's channels, is for the case's T_s, and the supplier
itself (its ``contract/current`` for this controller id) holds the contract whose id is the hash
of that reply. A peer can therefore not make the bench enforce a Delta U that a supplier did not
agree with this controller id.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict

import numpy as np
import zenoh

from protocol.casefile import read_case_file
from protocol.cli import BUSY_POLL, busy_poll_seconds
from protocol.codec import ProtocolError, content_hash, decode, encode
from protocol.composition import Composition
from protocol.config import ConfigError
from protocol.constants import DEFAULT_CONTROLLER_ID
from protocol.keys import Keys
from protocol.messages import CompositeAcceptance, ContractAck, ContractQuery, ErrorCode
from protocol.session import make_config

from ..core.model import ActuatorModel
from ..files import load_actuator
from ..sim.bench import BenchCase, load_bench_case
from ..sim.composite import compose_actuators
from .bench_loop import Session
from .bench_service import BenchQueryables
from .plumbing import QueryPlumbing, serve_until_stopped

__all__ = ["compose_actuators", "CompositeBench", "bench_main"]

log = logging.getLogger("actuator_node")




class CompositeBench(QueryPlumbing, BenchQueryables):
    """The bench node of a composite plant on ``session`` under ``keys`` (its own id): a liveliness
    token, ``contract`` (:class:`CompositeAcceptance` in, :class:`ContractAck` out), ``bench/reset``,
    ``bench/report``, the command subscriber and the state publisher. :meth:`close` undeclares."""

    def __init__(self, session: "zenoh.Session", keys: Keys, composition: Composition, truth: ActuatorModel,
                 bench: BenchCase, realtime: bool = False, substeps: int = 30, on_breach: str = "reject",
                 verify_timeout: float = 5.0, busy_poll: float = BUSY_POLL):
        if on_breach not in ("reject", "clamp"):
            raise ConfigError(f"--on-breach: expected reject or clamp, got {on_breach!r}")
        self.session, self.keys, self.composition = session, keys, composition
        # the bench's U_a and Delta U checks and its simulation use the composed true actuator
        self.model = self.truth = truth
        self.bench_case, self.realtime, self.substeps, self.on_breach = bench, realtime, substeps, on_breach
        self.verify_timeout = verify_timeout
        self._lock = threading.RLock()
        self._sessions: OrderedDict[str, Session] = OrderedDict()
        self._loops: OrderedDict = OrderedDict()
        self._current = None
        self.counters = {"requests": 0, "errors": 0, "commands": 0, "busy": 0, "forbidden": 0,
                         "foreign_commands": 0, "conflicts": 0}
        self._event_budget = (time.monotonic(), 0)
        self._stop = threading.Event()
        self._verifying = threading.Semaphore(2)   # acceptances checked at once (each asks the suppliers)
        s, k = session, keys
        self._state_pub = s.declare_publisher(k.plant_state, congestion_control=zenoh.CongestionControl.DROP,
                                              express=True)
        self._events = s.declare_publisher(k.events, congestion_control=zenoh.CongestionControl.DROP)
        self._entities = [s.declare_queryable(k.contract, self._on_contract_query)] + \
            self._declare_bench(s, k, realtime, busy_poll)
        self._token = s.liveliness().declare_token(k.liveliness)

    # the composite contract (the plumbing, _answer, _guard, _reply_err, _event: QueryPlumbing) ----
    def _on_contract_query(self, query) -> None:
        """Zenoh's thread: the check asks every supplier, so it runs on a thread of its own (at
        most two at once; a third is answered BUSY)."""
        if not self._verifying.acquire(blocking=False):
            with query:
                self.counters["busy"] += 1
                self._reply_err(query, ErrorCode.BUSY, "the bench is checking other acceptances; retry")
            return

        def work():
            try:
                self._guard(self._on_contract)(query)
            finally:
                self._verifying.release()

        threading.Thread(target=work, name="composite-acceptance", daemon=True).start()

    def _held(self, supplier_id: str, owner: str) -> str | None:
        """The id of the contract supplier ``supplier_id`` holds for controller ``owner`` (None if
        it holds none or does not answer)."""
        keys = Keys(self.keys.prefix, supplier_id)
        payload = None if owner == DEFAULT_CONTROLLER_ID else encode(ContractQuery(controller_id=owner))
        for reply in self.session.get(keys.contract_current, payload=payload, timeout=self.verify_timeout):
            if reply.ok is None:
                return None
            try:
                return decode(reply.ok.payload.to_bytes(), ContractAck).contract_id
            except ProtocolError:
                return None
        return None

    def _on_contract(self, payload: bytes) -> ContractAck:
        acc = decode(payload, CompositeAcceptance)
        owner, comp = acc.owner, self.composition
        want = {s.id: s.inputs for s in comp.suppliers}
        got = {p.supplier_id: tuple(p.inputs) for p in acc.parts}
        if got != want:
            raise ProtocolError(ErrorCode.BAD_VALUE, "the acceptance's suppliers and channels are "
                                f"{sorted(got.items())}; this plant's are {sorted(want.items())}")
        ts = self.bench_case.ts
        if abs(acc.ts - ts) > 1e-12 * ts:
            raise ProtocolError(ErrorCode.BAD_VALUE, f"ts {acc.ts:g} s: this bench samples at {ts:g} s")
        m, n_p = comp.m, self.bench_case.plant.A.shape[0]
        du, W_x, W_u = np.zeros(m), np.zeros(n_p), np.zeros(m)
        for p in acc.parts:
            rep = p.reply
            if abs(rep.ts - ts) > 1e-12 * ts or len(rep.W_x) != n_p:
                raise ProtocolError(ErrorCode.BAD_VALUE, f"supplier {p.supplier_id}: its reply is not for this "
                                    f"plant's T_s = {ts:g} s and {n_p} states")
            held = self._held(p.supplier_id, owner)
            if held != content_hash(rep):
                self.counters["forbidden"] += 1
                self._event(f"refused a composite acceptance for {owner}: supplier {p.supplier_id} does not hold "
                            "that contract", peer=True)
                raise ProtocolError(ErrorCode.FORBIDDEN, f"supplier {p.supplier_id!r} holds "
                                    f"{'no contract' if held is None else 'another contract'} for controller "
                                    f"{owner!r}; accept its reply with the supplier first")
            idx = list(p.inputs)
            du[idx], W_u[idx] = rep.du_max, rep.W_u
            W_x += np.array(rep.W_x)
        cid = content_hash(acc)
        terms = {"du_max": du.tolist(), "ts": ts, "W_x": W_x.tolist(), "W_u": W_u.tolist()}
        with self._lock:
            old = self._sessions.get(owner)
            self._refuse_if_running(owner, old)
            sess = self._open_session(owner, terms, cid, old)
        self._event(f"composite contract {cid[:12]} with {owner}: du_max {terms['du_max']} "
                    f"({', '.join(p.supplier_id for p in acc.parts)})")
        return ContractAck(contract_id=cid, accepted=True, message="composite contract agreed", session_key=sess.key)

    def close(self) -> None:
        self._stop.set()
        for e in [self._token, *self._entities, self._state_pub, self._events]:
            try:
                e.undeclare()
            except Exception:
                pass
        self._join_bench()


def parse_bench_actuators(values, composition: Composition) -> dict[str, str]:
    """``--bench-actuator ID=FILE`` (repeatable): one true actuator file per supplier of the case."""
    out: dict[str, str] = {}
    ids = [s.id for s in composition.suppliers]
    for v in values or []:
        sid, sep, path = v.partition("=")
        if not sep or not sid or not path:
            raise ConfigError(f"--bench-actuator: expected SUPPLIER_ID=FILE.toml, got {v!r}")
        if sid not in ids:
            raise ConfigError(f"--bench-actuator: {sid!r} is not a supplier of the case; suppliers: {', '.join(ids)}")
        if sid in out:
            raise ConfigError(f"--bench-actuator: supplier {sid!r} given twice")
        out[sid] = path
    missing = [s for s in ids if s not in out]
    if missing:
        raise ConfigError(f"--bench-actuator: no true actuator for supplier {missing[0]!r} "
                          f"(give --bench-actuator {missing[0]}=FILE.toml for each of {', '.join(ids)})")
    return out


def bench_main(args) -> int:
    """``actuator-node bench``: run the composite plant's bench until SIGINT/SIGTERM."""
    busy_poll = busy_poll_seconds(args)
    cf = read_case_file(args.bench_case)
    if cf.composition is None:
        raise ConfigError(f"{args.bench_case}: no [composition] table; the bench of a plant with one actuator "
                          "is 'actuator-node serve --bench-case'")
    files = parse_bench_actuators(args.bench_actuator, cf.composition)
    truth = compose_actuators(cf.composition, {sid: load_actuator(f) for sid, f in files.items()})
    case = load_bench_case(args.bench_case)
    bench_id = args.id if args.id is not None else cf.composition.bench
    if bench_id is None:
        raise ConfigError("--id: give the bench's id (or composition.bench in the case file)")
    try:
        keys = Keys(args.prefix, bench_id)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if bench_id in files:
        raise ConfigError(f"--id: {bench_id!r} is a supplier's id; the bench needs its own")
    cfg = make_config(args.zenoh_config, args.listen, args.connect)

    def start(session):
        svc = CompositeBench(session, keys, cf.composition, truth, case, realtime=args.realtime,
                             substeps=args.substeps, on_breach=args.on_breach, busy_poll=busy_poll)
        log.info("bench %s of %s serving (%s)", bench_id, ", ".join(files), "real time" if args.realtime else "lockstep")
        return svc

    return serve_until_stopped(cfg, start, f"actuator-node: bench serving {keys.actuator} ")
