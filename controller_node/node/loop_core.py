"""A CPU of its own for the lockstep loop's polling thread (``ZenohBench(loop_cpu=N)``,
``controller-node run --loop-cpu N``).

While a lockstep loop runs with ``busy_poll``, one thread of the controller polls the plant
states' channel and steps the loop on each one (:meth:`ZenohBench.run_lockstep`). Left to the
scheduler, that thread shares its core with Zenoh's runtime threads (both nodes' receive and send
threads run between two states) and yields to them on every empty poll. The step that follows
then runs on a core whose caches and branch predictors those threads and the system calls have
just used: in the loop it costs 1.5 to 3 times what the same step costs back to back in one
process (docs/latency.md).

:class:`LoopCore` gives the polling thread a CPU alone for the length of one run: it moves every
other thread of the process off that CPU, pins the polling thread to it, and the poller then
spins without ``sched_yield`` (there is nobody on its core to yield to). At the end every thread
gets the CPUs it had back. Nothing here reaches other processes: keep them off that CPU yourself
(``taskset -c 1 actuator-node serve ...`` for a bench on the same machine, or ``isolcpus``/a
cpuset for the whole system), or the poller's spinning takes the CPU from them until the
scheduler's next tick. Linux only (``os.sched_setaffinity`` on thread ids, ``/proc/self/task``).
"""

from __future__ import annotations

import logging
import os
import threading

__all__ = ["LoopCore", "checked_loop_cpu"]

_TASKS = "/proc/self/task"

log = logging.getLogger("controller_node")


def _can_pin() -> bool:
    return hasattr(os, "sched_setaffinity") and os.path.isdir(_TASKS)


def checked_loop_cpu(cpu, busy_poll: float, name: str = "loop_cpu") -> int | None:
    """``cpu`` as the loop's CPU (None: no pinning); ValueError with what to change otherwise: it
    must be a CPU number this process may run on, with at least one more such CPU left for
    Zenoh's threads, on Linux, and the loop must poll (``busy_poll`` > 0). ``name`` is what the
    messages call it (the CLI's ``--loop-cpu``)."""
    if cpu is None:
        return None
    if isinstance(cpu, bool) or not isinstance(cpu, int) or cpu < 0:
        raise ValueError(f"{name} must be a CPU number (an integer >= 0), got {cpu!r}")
    if not _can_pin():
        raise ValueError(f"{name}: this platform cannot pin a thread to a CPU (needs Linux's sched_setaffinity "
                         "and /proc/self/task); run without it")
    _check_cpus(cpu, os.sched_getaffinity(0), "this process", name)
    if not busy_poll > 0:
        raise ValueError(f"{name} needs busy polling (busy_poll > 0, --busy-poll-ms): without it the loop steps "
                         "in Zenoh's receive threads, which are not pinned")
    return cpu


def _check_cpus(cpu: int, cpus: set, who: str, name: str = "loop_cpu") -> None:
    """ValueError unless ``cpu`` is among the CPUs ``who`` may run on (``cpus``) and another is left."""
    listed = ",".join(map(str, sorted(cpus)))
    if cpu not in cpus:
        raise ValueError(f"{name} {cpu}: not among the CPUs {who} may run on ({listed}); pick one of them")
    if len(cpus) < 2:
        raise ValueError(f"{name} {cpu}: {who} may run on one CPU only ({listed}); the loop needs one for its "
                         "polling thread and another for Zenoh's threads")


def _threads() -> list[int]:
    """The ids of this process's threads now (a thread may end while the list is used)."""
    try:
        return [int(t) for t in os.listdir(_TASKS)]
    except OSError:
        return []


#: one LoopCore at a time in a process: a second one would move the first one's thread
_ACTIVE = threading.Lock()


class LoopCore:
    """CPU ``cpu`` for the calling thread alone while the ``with`` block runs; every thread's CPUs
    as before once it ends. Threads that start during the block (Zenoh starts some on demand)
    inherit their creator's CPUs, so they keep off ``cpu`` too, and get the calling thread's
    former CPUs at the end.

    One at a time per process: while another thread's LoopCore holds its CPU, this one pins
    nothing (``pinned`` False, a warning in the log), and the caller polls as without it."""

    def __init__(self, cpu: int):
        self.cpu = cpu
        self.pinned = False
        self._saved: dict[int, set] = {}
        self._me: int | None = None

    def __enter__(self) -> "LoopCore":
        if not _ACTIVE.acquire(blocking=False):
            log.warning("loop_cpu %d: another lockstep loop of this process holds a loop CPU; this one polls "
                        "without one", self.cpu)
            return self
        me = threading.get_native_id()
        mine = os.sched_getaffinity(0)
        try:
            _check_cpus(self.cpu, mine, "the polling thread")
        except ValueError:
            _ACTIVE.release()
            raise
        self.pinned = True
        self._me, self._saved = me, {me: mine}
        try:
            for tid in _threads():
                if tid == me:
                    continue
                try:
                    cpus = os.sched_getaffinity(tid)
                    rest = cpus - {self.cpu}
                    if rest and rest != cpus:      # (a thread pinned to this CPU alone stays)
                        os.sched_setaffinity(tid, rest)
                        self._saved[tid] = cpus
                except OSError:          # the thread has ended meanwhile
                    continue
            os.sched_setaffinity(0, {self.cpu})
        except BaseException:
            self._restore()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._restore()

    def _restore(self) -> None:
        if not self.pinned:
            return
        try:
            self._give_back()
        finally:
            self.pinned = False
            _ACTIVE.release()

    def _give_back(self) -> None:
        mine = self._saved.get(self._me)
        if mine is None:
            return
        inherited = mine - {self.cpu}
        for tid in _threads():
            cpus = self._saved.get(tid)
            try:
                if cpus is not None:
                    os.sched_setaffinity(tid, cpus)
                elif os.sched_getaffinity(tid) == inherited:
                    os.sched_setaffinity(tid, mine)     # started during the run, by a thread moved off the CPU
            except OSError:
                continue
        self._saved = {}
