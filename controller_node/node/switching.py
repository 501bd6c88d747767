"""The switching design over Zenoh (``controller-node run --designs ...,switching``)."""

from __future__ import annotations

from ..core.monitor import ContractMonitor
from ..design.case import CaseConfig
from ..design.records import LinkPart, RunRecord, Truth
from ..design.switching import run_switching
from .bench import ZenohBench
from .errors import ActuatorLost, BenchProtocolError, ContractRefused

__all__ = ["run_switching_zenoh"]


def run_switching_zenoh(case: CaseConfig, port, bench: ZenohBench, controller_id: str, quantity_names, events: list,
                        name: str, on_design=None, on_switch=None) -> RunRecord:
    """:func:`run_switching` over Zenoh (``controller-node run --designs ...,switching``): both
    contracts negotiated, the transition bounds asked, the fast contract (the envelope of every
    step) accepted and the bench bound to its session; then the two fixed contracts and the
    switching design run on the bench. Returns the record; an actuator lost or a bench that broke
    the sequence rules raise (:class:`ActuatorLost`, :class:`BenchProtocolError`) after the events
    say what happened."""
    monitors = []

    def on_agreed(sd):
        ack = port.accept(sd.fast.negotiation.contract)
        if not ack.accepted:
            raise ContractRefused(ack.message)
        bench.bind(controller_id, port.session_key)
        if on_design is not None:   # the live view: the loops about to run and their sets
            on_design(sd)

    def monitor_for(model, W_x):
        mon = ContractMonitor(model.sampled.A_m, model.sampled.B_m, W_x)
        monitors.append(mon)
        return mon

    def truth_of(loop_id: str) -> Truth:
        return Truth.from_report(bench.report(loop_id).model_dump(), quantity_names)

    try:
        rec, _ = run_switching(case, port, bench, truth_of, name, monitor_for=monitor_for, on_agreed=on_agreed,
                               on_switch=on_switch)
    except ActuatorLost as exc:
        events.append(f"{name}: {exc}; stopped commanding")
        raise
    except BenchProtocolError as exc:
        events.append(f"{name}: {exc}")
        events.extend(bench.events)
        raise
    for mon in monitors:
        events.extend(f"{name}: {e}" for e in mon.events)
    events.extend(f"{name}: {e}" for e in bench.events)
    bench.events.clear()
    events.extend(f"{name}: t={s['t']:g} s: switch {s['from']} -> {s['to']}" for s in rec.switching.switches)
    rec.link = LinkPart(bench.dropped, bench.forged)
    return rec
