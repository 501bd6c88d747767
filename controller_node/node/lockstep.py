"""The lockstep loop of :class:`.bench.ZenohBench` (:meth:`Lockstep.run_lockstep`):
each command computed as its plant state arrives, in the thread that polls the states' channel
(``busy_poll``) or in Zenoh's receive callback, under the rules of ZenohBench's ``_fresh``.

A mixin of ZenohBench, kept apart from the step-by-step port (``reset``, ``apply``, ``report``)
that it shares its session, its rules and its counters with.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import zenoh

from protocol.messages import PlantState
from protocol.auth import loop_tags, tag_ok
from protocol.trace import ON as TRACE, mark

from .errors import ActuatorUnavailable, BenchProtocolError
from ..core.loop import Observation
from .loop_core import LoopCore

__all__ = ["Lockstep", "LockstepRun", "POLL_SLEEP", "POLL_CHANNEL"]

#: After busy_poll (protocol.cli.BUSY_POLL by default) a lockstep loop polls every POLL_SLEEP.
POLL_SLEEP = 0.0005
#: The lockstep loop's state channel: a FIFO, so that a flood of other peers' states holds up
#: their own link (Zenoh's receive thread waits) instead of pushing the bench's state out.
POLL_CHANNEL = 1024

log = logging.getLogger("controller_node")


class LockstepRun:
    """A lockstep loop that :meth:`ZenohBench.run_lockstep` steps as each state arrives."""

    __slots__ = ("loop_id", "handler", "after", "owed", "k", "progress", "done", "error", "tags")

    def __init__(self, loop_id: str, handler, k: int, key: str | None = None):
        self.loop_id, self.handler, self.k = loop_id, handler, k
        self.tags = None if key is None else loop_tags(key, loop_id)   # the session's tags of this loop
        self.after = getattr(handler, "after", None)   # bookkeeping once a command has left
        self.owed: int | None = None          # the instant whose after() is still to run
        self.progress = time.monotonic()      # when the last fresh state arrived
        self.done = threading.Event()
        self.error: BaseException | None = None


class Lockstep:
    """ZenohBench's lockstep loop; the attributes and methods it uses (``session``, ``keys``,
    ``busy_poll``, ``loop_cpu``, ``timeout``, ``realtime``, ``_run``, ``_run_lock``, ``_states``, ``_sub``,
    ``_last_state_seq``, ``dropped``, ``_key``, ``_on_state``, ``_fresh``, ``_command``,
    ``_put``, ``_check_alive``) are ZenohBench's."""

    def _step_next(self, run: "LockstepRun", d: dict) -> bool:
        """Step ``run`` on the plant state ``d`` (a map that passed the codec's fast check) if it
        is this run's next state and genuine: what :meth:`_step_in_callback` does with it, by
        the same rules, without building the message. False (nothing done, nothing counted)
        for any other state: :meth:`_step_in_callback` then applies the full rules to it."""
        seq, k, x_p, u_held = d["seq"], d["k"], d["x_p"], d.get("u_held")
        if (d["loop_id"] != run.loop_id or run.tags is None
                or not tag_ok(run.tags.state(seq, k, d["t"], x_p, u_held), d.get("auth"))):
            return False
        if TRACE:
            mark("C_tag")
        with self._run_lock:
            if self._run is not run or run.done.is_set() or k != run.k + 1 or seq <= self._last_state_seq:
                return False
            data = self._step_locked(run, seq, k, x_p, u_held)
        self._send(run, data, k)
        return True

    def _step_in_callback(self, st: PlantState) -> None:
        """Lockstep (:meth:`run_lockstep`): the same rules as :meth:`apply`, and the next command
        computed and published right here, on the thread that received the state (the poller, or
        Zenoh's receive thread). The lock keeps one step at a time (states of other peers can
        arrive on other threads); the command is published after it is released."""
        with self._run_lock:
            run = self._run
            if run is None or run.done.is_set():
                self.dropped += 1
                return
            try:
                if not self._fresh(st, run.loop_id, run.k):
                    return
            except BenchProtocolError as exc:
                run.error = exc
                run.done.set()
                return
            data = self._step_locked(run, st.seq, st.k, st.x_p, st.u_held)
        self._send(run, data, st.k)

    def _step_locked(self, run: "LockstepRun", seq: int, k: int, x_p: list, u_held: list | None) -> bytes | None:
        """The step on a fresh state of ``run`` (instant k), under the run lock: the handler's
        command, encoded, or None when the run has ended (no command, or an error for the
        waiting thread)."""
        self._last_state_seq = seq
        run.progress = time.monotonic()
        try:
            if run.owed is not None:
                # the thread that sent command k has not run its after() yet, and state k + 1 is
                # here (so command k has left): after() of k runs now, before the step of k + 1,
                # and that thread's later _after(run, k) finds nothing owed
                run.owed = None
                run.after()
            # the message's own lists: ControlLoop.step takes them with one conversion
            u = run.handler(Observation(k, x_p, u_held))
            data = None if u is None else self._command(run.loop_id, k, u)
        except BaseException as exc:     # handed to the waiting thread, raised there
            run.error = exc
            run.done.set()
            return None
        run.k = k
        if data is None:
            run.done.set()
        elif run.after is not None:
            run.owed = k
        return data

    def _send(self, run: "LockstepRun", data: bytes | None, k: int) -> None:
        """Publish the command of instant ``k`` (outside the run lock), then the handler's
        bookkeeping."""
        if data is None:
            return
        self._put(data)
        # Zenoh's sending thread, just woken by the put (most often on this core), gets the core
        # now, before the bookkeeping below (tens of microseconds), not after it (benchmarks/
        # bench_latency.py: about 5% off the loop's latency)
        os.sched_yield()
        if run.after is not None:
            self._after(run, k)

    def _after(self, run: "LockstepRun", k: int) -> None:
        """The handler's bookkeeping once the command of instant ``k`` has left
        (``handler.after``): once per command, and before the handler's step of k + 1 (if that
        step came first, on another thread, it ran this after() itself)."""
        with self._run_lock:
            if run.owed != k:
                return
            run.owed = None
            try:
                run.after()
            except BaseException as exc:     # handed to the waiting thread, raised there
                run.error = exc
                run.done.set()

    def run_lockstep(self, loop_id: str, first, handler) -> None:
        """Run a lockstep loop from its first observation (what :meth:`reset` returned, as an
        :class:`~controller_node.core.loop.Observation`): ``handler(obs)`` gives the command for
        obs.k, or None to stop; ``handler.after()``, if it has one, is called once for each
        command, after it has left and before the handler's next step (bookkeeping off the
        latency path). The first command is computed here; every later one as its state
        arrives: with ``busy_poll``, in this thread, which polls the states' channel
        (:meth:`_poll`); without, in the state subscriber's callback, while this thread waits.
        Either way it raises what :meth:`apply` would (ActuatorLost, ActuatorUnavailable after
        ``timeout`` without a fresh state, BenchProtocolError) and anything the handler raised."""
        if self.realtime is not False:
            raise ValueError("run_lockstep needs a lockstep bench (reset first)")
        u = handler(first)
        if u is None:
            return
        run = LockstepRun(loop_id, handler, first.k, self._key)
        data = self._command(loop_id, first.k, u)
        if run.after is not None:
            run.owed = first.k
        polled = None
        if self.busy_poll > 0:
            # the states go to a channel that this thread polls; the callback subscriber is
            # undeclared meanwhile (a Python callback would have to take the GIL from the poller),
            # after the channel is declared, so that the bench's route to this session never lapses
            polled = self.session.declare_subscriber(self.keys.plant_state, zenoh.handlers.FifoChannel(POLL_CHANNEL))
            self._sub.undeclare()
        with self._run_lock:
            while not self._states.empty():
                self._states.get_nowait()
            self._run = run
        try:
            self._send(run, data, first.k)
            if polled is not None:
                if self.loop_cpu is None:
                    self._poll(run, polled, os.sched_yield)
                else:
                    with LoopCore(self.loop_cpu) as core:    # alone on its CPU: nobody to yield to
                        self._poll(run, polled, None if core.pinned else os.sched_yield)
            else:
                while not run.done.wait(0.05):
                    self._idle_checks(run)
        finally:
            with self._run_lock:
                run.done.set()
                self._run = None
            if polled is not None:
                try:
                    self._sub = self.session.declare_subscriber(self.keys.plant_state, self._on_state)
                    polled.undeclare()
                except Exception as exc:     # a closed session: the next reset or apply says so
                    log.warning("could not restore the plant-state subscriber: %s", exc)
        if run.error is not None:
            raise run.error

    def _poll(self, run: LockstepRun, sub, yield_) -> None:
        """:meth:`run_lockstep`'s loop with ``busy_poll``: each state from the channel is handled
        here as :meth:`_on_state` handles it in the callback (same checks, same step); between
        states the thread spins for ``busy_poll`` seconds after the last fresh one, then sleeps
        POLL_SLEEP before each poll. The liveliness and timeout checks (and whether to spin) run
        every 256 empty polls. ``yield_`` (``os.sched_yield``) runs between two polls, so that
        the threads that share this core still get it; None (a core of its own, ``loop_cpu``):
        none, but for one yield with each check."""
        try_recv, on_state, spin = sub.try_recv, self._on_state, self.busy_poll
        empty, spinning = 0, True
        while not run.done.is_set():
            sample = try_recv()
            if sample is not None:
                on_state(sample)
                spinning = True
                continue
            empty += 1
            if not empty & 255:
                if self._idle_checks(run):
                    return
                spinning = time.monotonic() - run.progress <= spin
                if yield_ is None:
                    os.sched_yield()      # (insurance, should anything share the loop's CPU)
            if not spinning:
                time.sleep(POLL_SLEEP)
            elif yield_ is not None:
                yield_()

    def _idle_checks(self, run: LockstepRun) -> bool:
        """Between states of a lockstep run: raise ActuatorLost, or ActuatorUnavailable once
        ``timeout`` has passed without a fresh state; True if the run has just ended."""
        self._check_alive()
        if time.monotonic() - run.progress > self.timeout:
            with self._run_lock:
                if run.done.is_set():
                    return True
                run.done.set()
                k = run.k
            raise ActuatorUnavailable(f"no plant state after k = {k} within {self.timeout:g} s")
        return False
