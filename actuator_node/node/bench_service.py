"""The bench half of the actuator service: loops owned by contract sessions (docs/protocol.md).

:class:`BenchQueryables` is mixed into :class:`actuator_node.node.service.ActuatorService`; it answers
``bench/reset`` and ``bench/report``, applies the owner's commands, follows the owner's liveliness
token and, in real time, ticks the bench every T_s. Everything a peer sends here is checked
against the loop owner's session (protocol.auth) before it can change anything, and states are
published outside every lock, with congestion control DROP.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import numpy as np
import zenoh

from protocol.auth import command_tag, new_session_key, request_tag, tag_ok
from protocol.cli import BUSY_POLL, checked_busy_poll
from protocol.codec import MAX_PAYLOAD_BYTES, ProtocolError, decode, encode_state
from protocol.messages import BenchReport, Command, ErrorCode, LoopStart, PlantState
from protocol.tap import ON as TAP
from protocol.tap import tap
from protocol.trace import ON as TRACE
from protocol.trace import mark

from .bench_loop import BenchLoop, Session

__all__ = ["BenchQueryables", "LOOPS_KEPT", "LOOP_IDLE_SECONDS", "SESSIONS_KEPT"]

log = logging.getLogger("actuator_node")

#: The command channel: a FIFO, so that a flood holds up its sender's link (Zenoh's receive
#: thread waits) rather than pushing the owner's command out
COMMAND_CHANNEL = 1024
LOOPS_KEPT = 16                # loops whose reports can still be asked for
LOOP_IDLE_SECONDS = 60.0       # a loop without a command of its owner for this long no longer blocks the bench
SESSIONS_KEPT = 64             # contract sessions held (an idle one goes first)


class BenchQueryables:
    """The bench's queryables and subscribers (a mixin: the service provides ``_lock``,
    ``_sessions``, ``_loops``, ``_current``, ``counters``, ``_event``, ``_state_pub`` and the case)."""

    def _declare_bench(self, s, k, realtime: bool, busy_poll: float = BUSY_POLL) -> list:
        """The bench's entities on session ``s`` (keys ``k``): reset and report queryables, the
        command subscriber (a channel that the thread ``bench-commands`` reads), the watch on
        controllers' tokens; and the real-time ticker. Undeclaring the subscriber ends the reader."""
        busy_poll = checked_busy_poll(busy_poll)      # the real-time bench never polls (its ticks wait)
        commands = s.declare_subscriber(k.command, zenoh.handlers.FifoChannel(COMMAND_CHANNEL))
        entities = [
            s.declare_queryable(k.bench_reset, self._guard(self._on_reset)),
            s.declare_queryable(k.bench_report, self._guard(self._on_report)),
            commands,
            s.liveliness().declare_subscriber(k.any_controller_liveliness, self._on_controller_liveliness),
        ]
        self._command_reader = threading.Thread(target=self._read_commands,
                                                args=(commands.handler, 0.0 if realtime else busy_poll),
                                                name="bench-commands", daemon=True)
        self._command_reader.start()
        if realtime:
            self._ticker = threading.Thread(target=self._tick, name="bench-realtime", daemon=True)
            self._ticker.start()
        return entities

    def _join_bench(self) -> None:
        """(After the entities are undeclared.) Wait for the command reader to see its channel close."""
        reader = getattr(self, "_command_reader", None)
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=2)

    def _read_commands(self, channel, busy_poll: float) -> None:
        """The command subscriber's reader: each command is handled by :meth:`_on_command`, in
        arrival order. After a command that produced the next lockstep state, the thread polls
        the channel for ``busy_poll`` seconds (``os.sched_yield`` between polls, so any other
        runnable thread still gets the core), then blocks in ``recv`` until the next one."""
        try_recv, recv, yield_, monotonic = channel.try_recv, channel.recv, os.sched_yield, time.monotonic
        spin_until = 0.0
        while True:
            try:
                sample = try_recv()
                if sample is None:
                    if spin_until and monotonic() < spin_until:
                        yield_()
                        continue
                    spin_until = 0.0
                    sample = recv()
            except zenoh.ZError:       # the subscriber was undeclared: the service is closing
                return
            try:
                if self._on_command(sample) and busy_poll:
                    spin_until = monotonic() + busy_poll
            except Exception:          # never lose the reader: the next command must be read
                log.exception("dropped a command")

    def _running(self, loop: BenchLoop | None) -> bool:
        """A loop blocks the bench (and its owner's contract) until its report is asked for, its
        controller is lost, or its owner has not commanded it for LOOP_IDLE_SECONDS."""
        return (loop is not None and not loop.ended and not loop.controller_lost
                and time.monotonic() - loop.last_activity < LOOP_IDLE_SECONDS)

    def _refuse_if_running(self, owner: str, old: Session | None) -> None:
        """CONFLICT for a new contract of controller ``owner`` while its loop (of session ``old``)
        runs on the bench: no peer can swap the contract under a running loop."""
        if old is not None and self._running(old.loop):
            self.counters["conflicts"] += 1
            raise ProtocolError(ErrorCode.CONFLICT, f"controller {owner!r} has loop {old.loop.loop_id!r} running "
                                "on the bench; its contract cannot change until the loop's report is asked for")

    def _open_session(self, owner: str, terms: dict, contract_id: str, old: Session | None) -> Session:
        """(Under the lock.) Open ``owner``'s session on an accepted contract, replacing ``old``
        (whose loop is then over); keep at most SESSIONS_KEPT, the oldest without a running loop
        go first."""
        sess = Session(owner, terms, contract_id, new_session_key())
        if old is not None and old.loop is not None:
            old.loop.ended = True
        self._sessions[owner] = sess
        self._sessions.move_to_end(owner)
        for cid in list(self._sessions):
            if len(self._sessions) <= SESSIONS_KEPT:
                break
            if not self._running(self._sessions[cid].loop):
                del self._sessions[cid]
        return sess

    def _session_for(self, start: LoopStart, purpose: str) -> Session:
        sess = self._sessions.get(start.owner)
        if sess is None or sess.key is None or not tag_ok(request_tag(sess.key, purpose, start.loop_id), start.auth):
            self.counters["forbidden"] += 1
            self._event(f"refused a bench/{purpose} for loop {start.loop_id} claiming controller {start.owner}: "
                        "no valid session tag", peer=True)
            raise ProtocolError(ErrorCode.FORBIDDEN, f"bench/{purpose} needs the session of controller "
                                f"{start.owner!r}: accept a contract first and tag the request with its key "
                                "(protocol.auth.request_tag)")
        return sess

    def _on_reset(self, payload: bytes) -> PlantState:
        start = decode(payload, LoopStart)
        with self._lock:
            sess = self._session_for(start, "reset")
            known = self._loops.get(start.loop_id)
            if known is not None and known.owner is not sess:   # for good: before a refusal to retry
                self.counters["conflicts"] += 1
                raise ProtocolError(ErrorCode.CONFLICT, f"loop id {start.loop_id!r} belongs to another session; "
                                    "use a new loop id")
            cur = self._current
            if self._running(cur) and cur.owner is not sess:
                self.counters["conflicts"] += 1
                raise ProtocolError(ErrorCode.LOOP_RUNNING, f"the bench is running loop {cur.loop_id!r} of controller "
                                    f"{cur.owner.controller_id!r}; try again when it has ended")
            if cur is not None and cur.owner is sess:
                cur.ended = True          # the owner restarts: its previous loop is over
            loop = BenchLoop(start.loop_id, self.bench_case, self.truth, self.substeps, sess, self.realtime)
            self._loops[start.loop_id] = loop
            self._loops.move_to_end(start.loop_id)
            while len(self._loops) > LOOPS_KEPT:
                self._loops.popitem(last=False)
            sess.loop = loop
            self._current = loop
            msg = loop.state(first=True)
            loop.published_at = time.perf_counter()
        self._event(f"bench loop {start.loop_id} of {sess.controller_id} started "
                    f"({'real time' if self.realtime else 'lockstep'})")
        return msg

    def _on_report(self, payload: bytes) -> BenchReport:
        start = decode(payload, LoopStart)
        with self._lock:
            sess = self._session_for(start, "report")
            loop = self._loops.get(start.loop_id)
            if loop is None or loop.owner is not sess:
                raise ProtocolError(ErrorCode.BAD_VALUE, f"no bench loop {start.loop_id!r} of this session")
            loop.ended = True             # the owner has its verdict: the bench is free again
            return loop.report()

    def _on_command(self, sample) -> bool:
        """One command from the channel; True if it produced (and published) the next lockstep
        state."""
        # the command's arrival, as the floor's ping-pong times its pong: before decoding and checks
        # (BenchLoop.latency takes it only for a command that passes them)
        received = time.perf_counter()
        if TRACE:
            mark("B_recv")
        data = sample.payload.to_bytes() if len(sample.payload) <= MAX_PAYLOAD_BYTES else b""
        if TAP:
            tap("actuator", "sub-in", sample.key_expr, data)
        try:
            cmd = decode(data, Command)
        except ProtocolError as exc:
            self.counters["errors"] += 1
            self._event(f"dropped a malformed command: {exc.code}", peer=True)
            return False
        except Exception:
            log.exception("dropped a command")
            return False
        event = msg = None
        peer = False
        with self._lock:
            loop = self._current
            if loop is None or loop.ended or cmd.loop_id != loop.loop_id:
                if loop is not None:
                    loop.stale += 1          # another loop's (or none running): never applied
                return False
            key = loop.owner.key
            if key is None or not tag_ok(command_tag(key, cmd.loop_id, cmd.seq, cmd.k, cmd.u), cmd.auth):
                loop.foreign += 1            # not the owner's: counted, and it touches nothing
                self.counters["foreign_commands"] += 1
                event, peer = f"dropped a command for loop {loop.loop_id} without its session's tag", True
            elif cmd.k != loop.bench.k or cmd.seq <= loop.last_cmd_seq:
                loop.stale += 1              # another instant, or a duplicate/replay: never applied
            else:
                u = cmd.as_array()
                if u.shape != (self.model.m,):
                    loop.stale += 1
                    event = f"dropped a command with {u.size} entries (want {self.model.m})"
                else:
                    loop.last_cmd_seq = cmd.seq
                    loop.last_activity = time.monotonic()
                    self.counters["commands"] += 1
                    loop.latency(received - loop.published_at)
                    u, event = self._check_contract(loop, u)
                    if self.realtime:
                        loop.pending = u
                    else:
                        loop.advance(u)
                        msg = loop.state()
        if msg is not None:                  # publish outside the lock
            self._publish_state(msg, loop)
        if event is not None:
            self._event(event, peer=peer)
        return msg is not None

    def _check_contract(self, loop: BenchLoop, u: np.ndarray) -> tuple[np.ndarray, str | None]:
        """Assume-guarantee at run time: the command must lie in U_a and step within the loop's
        contract Delta U. A breach is counted and reported (the event text is returned, to be
        published outside the lock); it is rejected (the last command is held, Delta u = 0) or
        clamped into the contract, as configured."""
        lo, hi = self.model.u_min, self.model.u_max
        du_max = loop.owner.du_max
        du = u - loop.last_u
        bad_range = np.any(u < lo - 1e-12) or np.any(u > hi + 1e-12)
        bad_step = np.any(np.abs(du) > du_max * (1 + 1e-9) + 1e-15)
        if not (bad_range or bad_step):
            return u, None
        loop.breaches += 1
        what = "outside U_a" if bad_range else f"step {np.abs(du).max():.3g} > Delta u_max"
        if self.on_breach == "clamp":
            fixed = np.clip(loop.last_u + np.clip(du, -du_max, du_max), lo, hi)
            return fixed, f"contract breach in loop {loop.loop_id} at k={loop.bench.k}: command {what}; clamped"
        return loop.last_u.copy(), (f"contract breach in loop {loop.loop_id} at k={loop.bench.k}: command {what}; "
                                    "rejected, holding the last command")

    def _on_controller_liveliness(self, sample) -> None:
        """A controller token went away: if it names the running loop's owner, confirm (another
        session may hold a token under the same id) and mark the loop ``controller_lost``."""
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        cid = str(sample.key_expr).split("/")[-2]
        with self._lock:
            loop = self._current
            mine = (loop is not None and not loop.ended and loop.owner.controller_id == cid and loop.monitor.steps > 0
                    and not loop.confirming)
            if mine:
                loop.confirming = True       # one check at a time: a flapping token cannot spawn threads
        if mine:
            threading.Thread(target=self._confirm_lost, args=(loop, str(sample.key_expr)), daemon=True).start()

    def _confirm_lost(self, loop: BenchLoop, key: str) -> None:
        try:
            alive = any(r.ok is not None for r in self.session.liveliness().get(key, timeout=0.5))
        except Exception:
            alive = False
        finally:
            loop.confirming = False
        if alive:
            self._event(f"a token {key} went away, but controller {loop.owner.controller_id} still holds one", peer=True)
            return
        with self._lock:
            loop.controller_lost = True
        self._event(f"controller {loop.owner.controller_id} lost during loop {loop.loop_id} at k={loop.bench.k}: "
                    "holding the last command")

    def _tick(self) -> None:
        """The real-time bench: one period every T_s on the monotonic clock. A period that starts
        more than T_s / 10 late is a deadline miss; periods missed altogether (the process was
        stopped) are simulated with the held command and only the newest state is published, so
        a stall never turns into a burst. A loop's periods count from its reset (when its state
        at k = 0 was sent), not from the schedule of the loop before: the first period lasts T_s
        on the wall clock as well."""
        ts = self.bench_case.ts
        next_t = time.monotonic() + ts
        ticking = None                     # the loop that next_t is the schedule of
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            late = time.monotonic() - next_t
            msg = None
            with self._lock:
                loop = self._current
                if loop is not None and not loop.ended and loop is not ticking:
                    ticking = loop         # a new loop: its first period ends T_s after its reset
                    late -= loop.started + ts - next_t
                    next_t = loop.started + ts
                    if late < 0:
                        continue
                periods = 1 + max(0, int(late // ts))
                next_t += periods * ts
                if loop is None or loop.ended:
                    continue
                if late > 0.1 * ts:
                    loop.deadline_misses += periods
                for i in range(periods):
                    if loop.pending is None:
                        loop.missing += 1
                        u = loop.last_u            # hold the last command
                    else:
                        u = loop.pending
                    loop.pending = None
                    loop.advance(u)
                msg = loop.state()
            self._publish_state(msg, loop)

    def _publish_state(self, msg: PlantState, loop: BenchLoop) -> None:
        """Encode and publish ``msg``; ``loop.published_at`` is stamped just before the put, where
        the floor's ping-pong starts its clock (the command for this state can only follow it)."""
        # = encode(msg): the wire map built directly (protocol.codec.encode_state)
        data = encode_state(msg.loop_id, msg.seq, msg.k, msg.t, msg.x_p, msg.u_held, msg.auth, msg.realtime)
        if TAP:
            tap("actuator", "put", self.keys.plant_state, data)
        loop.published_at = time.perf_counter()
        if TRACE:
            mark("B_pub")
        try:
            self._state_pub.put(data)
        except Exception:
            log.exception("could not publish a plant state")
