"""One closed loop on the bench, and the contract session that owns it.

A :class:`Session` is opened by an accepted contract: it belongs to one controller id, holds that
controller's contract and the session key (:mod:`protocol.auth`). A :class:`BenchLoop` is started
by a session and owned by it: only messages tagged with that session's key start it, command it
or end it with a report. Everything a loop keeps is bounded (the latencies in a ring buffer).
"""

from __future__ import annotations

import time

import numpy as np

from protocol.auth import state_tag
from protocol.messages import BenchReport, PlantState

from ..core.model import ActuatorModel
from ..sim.bench import Bench, BenchCase, TruthMonitor

__all__ = ["Session", "BenchLoop", "LATENCIES_KEPT"]

#: Latencies kept per loop (the most recent ones; 512 KiB as float64).
LATENCIES_KEPT = 65536


class Session:
    """One controller's contract session: its contract's terms (du_max, ts, W_x, W_u) and id, and
    the session key (None for a contract restored from disk until its controller accepts it again)."""

    __slots__ = ("controller_id", "terms", "contract_id", "key", "du_max", "loop")

    def __init__(self, controller_id: str, terms: dict, contract_id: str, key: str | None):
        self.controller_id, self.terms, self.contract_id, self.key = controller_id, terms, contract_id, key
        self.du_max = np.array(terms["du_max"], dtype=float)
        self.loop: BenchLoop | None = None


class BenchLoop:
    """One closed loop on the bench (lockstep or real time), owned by ``owner``."""

    def __init__(self, loop_id: str, case: BenchCase, actuator: ActuatorModel, substeps: int, owner: Session,
                 realtime: bool):
        self.loop_id, self.owner, self.realtime = loop_id, owner, realtime
        # ``actuator`` is the TRUE actuator of the bench (normally the declared model)
        self.bench = Bench(case.plant, actuator, case.ts, substeps=substeps)
        self.monitor = TruthMonitor(case.check)
        self.seq = 0
        self.stale = 0
        self.missing = 0
        self.foreign = 0
        self.deadline_misses = 0
        self._lat = np.zeros(LATENCIES_KEPT)
        self._n_lat = 0
        self.published_at = time.perf_counter()
        self.last_activity = time.monotonic()
        self.started = self.last_activity          # real time: the first period ends T_s after this
        self.pending: np.ndarray | None = None   # real time: command for the current k
        self.last_u = np.zeros(actuator.m)       # the command held over the current period
        self.last_cmd_seq = -1
        self.breaches = 0
        self.controller_lost = False
        self.confirming = False                  # a liveliness check of the owner is under way
        self.ended = False

    def latency(self, seconds: float) -> None:
        self._lat[self._n_lat % LATENCIES_KEPT] = seconds
        self._n_lat += 1

    def state(self, first: bool = False) -> PlantState:
        """The next PlantState message (x_p only), tagged with the owner's session key."""
        x = self.bench.x_p.tolist()
        u = self.last_u.tolist()
        k, t, seq = self.bench.k, self.bench.t, self.seq
        auth = None if self.owner.key is None else state_tag(self.owner.key, self.loop_id, seq, k, t, x, u)
        msg = PlantState.model_construct(loop_id=self.loop_id, seq=seq, k=k, t=t, x_p=x, u_held=u, auth=auth,
                                         realtime=self.realtime if first else None)
        self.seq += 1
        return msg

    def advance(self, u: np.ndarray) -> None:
        self.monitor.update(self.bench.apply(u))
        self.last_u = u

    def report(self) -> BenchReport:
        n = min(self._n_lat, LATENCIES_KEPT)
        lat = self._lat[:n] if n else np.zeros(1)
        m = self.monitor
        return BenchReport(
            loop_id=self.loop_id, steps=m.steps, violations=m.violations,
            max_constraint_ratio=float(m.max_ratio.max()), intersample_max_ratio=float(m.inter_ratio.max()),
            max_ratio_by_quantity=m.max_ratio.tolist(), intersample_ratio_by_quantity=m.inter_ratio.tolist(),
            stale_commands=self.stale, missing_commands=self.missing, contract_breaches=self.breaches,
            controller_lost=self.controller_lost,
            latency_median=float(np.median(lat)), latency_p99=float(np.percentile(lat, 99)),
            foreign_commands=self.foreign, deadline_misses=self.deadline_misses,
        )
