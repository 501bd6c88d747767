"""The controller's Zenoh client of the bench (:class:`ZenohBench`): commands out, plant states in,
bound to the contract session; the lockstep loop is its mixin :mod:`.lockstep`."""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import zenoh

from protocol.auth import loop_tags, request_tag, state_tag, tag_ok
from protocol.cli import BUSY_POLL, checked_busy_poll
from protocol.codec import ProtocolError, decode, decode_plant_state, encode_command
from protocol.constants import DEFAULT_CONTROLLER_ID
from protocol.keys import Keys
from protocol.messages import BenchReport, ErrorCode, LoopStart, PlantState
from protocol.tap import ON as TAP, tap
from protocol.trace import ON as TRACE, mark

from .errors import ActuatorLost, ActuatorUnavailable, BenchProtocolError, RemoteError
from .lockstep import Lockstep, LockstepRun
from .loop_core import checked_loop_cpu
from .remote import ActuatorWatch, query

__all__ = ["ZenohBench"]

log = logging.getLogger("controller_node")


class ZenohBench(Lockstep):
    """:class:`controller_node.core.loop.LockstepPlant` over Zenoh: commands out, plant states in.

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
    thread has that CPU alone (:class:`.loop_core.LoopCore`: the process's other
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
        self._run: LockstepRun | None = None              # the lockstep loop of run_lockstep, if one runs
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
            raise RemoteError(ErrorCode.FORBIDDEN, "no contract session: accept a contract first (ZenohBench.bind)")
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
                if exc.code is not ErrorCode.LOOP_RUNNING or time.monotonic() > deadline:
                    raise
                log.warning("%s; waiting (up to %.1f s more)", exc.message, max(0.0, deadline - time.monotonic()))
                time.sleep(pause)
                pause = min(2 * pause, 2.0)
                self._check_alive()
        if st.loop_id != loop_id or st.k != 0 or not self._genuine(st):
            raise RemoteError(ErrorCode.BAD_VALUE, "bench reset answered for another loop, or without the session's tag")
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
