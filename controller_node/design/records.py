"""The record of one closed-loop run, as ``summary.json`` holds it: a dataclass that serialises
itself (:meth:`RunRecord.to_json`), with the case's own signal names and units.

A record has the contract and C (:func:`run_record` builds it from the design), the truth the
bench reported (violations and ratios of the TRUE cascade, never a trajectory of the actuator),
the controller's :class:`~controller_node.core.loop.Trace` and the section of C_Delta_u for the
figures (both kept out of the JSON), and, where they apply, a :class:`SwitchingPart` (the
switching design) and a :class:`LinkPart` (what the Zenoh link saw).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ..core.loop import ControlLoop, Trace
from ..core.mpc.target import TargetCalculator
from ..core.negotiation import NegotiationResult
from ..core.rci.intersample import IntersampleSpec
from ..core.rci.steps import admissible_inputs
from ..core.sets.polytope import Polytope
from .case import CaseConfig
from .kinds import DesignKind

__all__ = ["RunRecord", "Truth", "SwitchingPart", "LinkPart", "run_record", "jsonable", "rai_section", "c_section"]


def jsonable(x):
    """x as plain JSON values: arrays to lists, NaN and infinity to None (JSON has neither).
    Shared by ``summary.json`` and the live view."""
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, deque)):
        return [jsonable(v) for v in x]
    return x


def _by(names, values) -> dict:
    return {str(k): float(v) for k, v in zip(names, np.asarray(values, float).ravel())}


@dataclass(frozen=True)
class Truth:
    """The bench's verdict on the true cascade: violations at the sampling instants, the largest
    |value| / limit at the instants and between them, per quantity (outputs, inputs, bounded
    states, general rows) under ``names``."""

    violations: int
    max_constraint_ratio: float
    intersample_max_ratio: float
    max_ratio_by_quantity: tuple[float, ...]
    intersample_ratio_by_quantity: tuple[float, ...]
    names: tuple[str, ...]

    @classmethod
    def from_report(cls, rep: Mapping, names) -> "Truth":
        """From a bench report's fields (a mapping); ``names`` label the quantities when they match
        their number (else the case's outputs and inputs are used by the record)."""
        by_q = tuple(float(v) for v in rep["max_ratio_by_quantity"])
        names = tuple(names or ())
        return cls(int(rep["violations"]), float(rep["max_constraint_ratio"]), float(rep["intersample_max_ratio"]),
                   by_q, tuple(float(v) for v in rep["intersample_ratio_by_quantity"]),
                   names if len(names) == len(by_q) else ())


@dataclass
class SwitchingPart:
    """The switching design's part of its record (docs/math.md, "Switching contracts")."""

    contracts: list
    contracts_used: list
    switches: list
    contract_by_step: list
    dwell: int
    transition_steps: int
    transition_W_x: np.ndarray
    transition_W_u: np.ndarray
    W_x_after_dwell: np.ndarray
    W_u_after_dwell: np.ndarray
    T0_facets: int
    reference: dict
    response: list
    compared: list
    switching_build_seconds: float
    #: the referenced signal over the run and the fixed contracts' runs (figures only)
    switching_y: np.ndarray | None = None
    compared_traces: list = field(default_factory=list)

    def to_json(self) -> dict:
        return {"contracts": self.contracts, "contracts_used": self.contracts_used, "switches": self.switches,
                "contract_by_step": self.contract_by_step, "dwell": self.dwell,
                "transition_steps": self.transition_steps, "transition_W_x": self.transition_W_x,
                "transition_W_u": self.transition_W_u, "W_x_after_dwell": self.W_x_after_dwell,
                "W_u_after_dwell": self.W_u_after_dwell, "T0_facets": self.T0_facets, "reference": self.reference,
                "response": self.response, "compared": self.compared,
                "switching_build_seconds": self.switching_build_seconds}


@dataclass
class LinkPart:
    """What the Zenoh link saw in one loop: plant states dropped (stale, or forged: without the
    session's tag), and for a loop of one contract the bench's own counters and latencies and the
    commands the bench did not hold as sent."""

    stale_states_dropped: int
    forged_states_dropped: int
    bench: Mapping | None = None           # the bench report's fields
    commands_not_applied: int | None = None

    def to_json(self, monitor: dict | None) -> dict:
        out = {"stale_states_dropped": self.stale_states_dropped, "forged_states_dropped": self.forged_states_dropped}
        if self.bench is None:
            return out
        b = self.bench
        out.update({"bench_foreign_commands": b["foreign_commands"], "bench_deadline_misses": b["deadline_misses"],
                    "bench_stale_commands": b["stale_commands"], "bench_missing_commands": b["missing_commands"],
                    "bench_contract_breaches": b["contract_breaches"],
                    "commands_not_applied": self.commands_not_applied, "contract_monitor": monitor,
                    "loop_latency_median": b["latency_median"], "loop_latency_p99": b["latency_p99"]})
        return out


@dataclass
class RunRecord:
    """One entry of ``summary.json`` (:meth:`to_json`), with the trace and the section of C_Delta_u
    for the figures. Built by :func:`run_record`."""

    design: DesignKind
    du_max: np.ndarray
    du_max_deg: float | None        # the first input's bound in degrees (a case in degrees), else None
    du_max_by_input: dict
    input_units: list
    W_x: np.ndarray                 # the error sets C was built for (zeros for the nominal design)
    W_u: np.ndarray
    W_x_by_state: dict
    W_u_by_input: dict
    W_x_declared: np.ndarray        # what the actuator declared
    W_u_declared: np.ndarray
    W_x_paper: np.ndarray | None
    dc_gain: np.ndarray | None
    intersample: IntersampleSpec | None
    rci_method: str
    rci_note: str
    certified: bool
    rci_margin: float
    rci_facets: int
    rci_seconds: float
    rci_iterations: int
    reachable_setpoints: dict
    holdable_setpoints: dict
    targets: str
    max_equilibrium: dict           # the largest reachable value of each referenced signal
    unreachable_requests: list
    truth: Truth
    truth_names: list
    infeasible_steps: int
    steps_outside_C: int
    mpc_rows: int
    mpc_rows_unpruned: int
    mpc_solver: str
    mpc_setup_seconds: float
    mpc_prune_seconds: float | None
    negotiation_rounds: int
    negotiation_seconds: float
    rci: dict                       # C's rows: A, b (explicit) or A_x, A_z, b (lifted)
    trace: Trace
    rai_section: np.ndarray
    switching: SwitchingPart | None = None
    link: LinkPart | None = None
    contract_monitor: dict | None = None

    @property
    def violations(self) -> int:
        return self.truth.violations

    def to_json(self) -> dict:
        """The record as ``summary.json`` writes it (plain JSON values; trace and section left out)."""
        t = self.truth
        out = {"design": self.design, "intersample_guarantee": self.intersample is not None}
        if self.intersample is not None:
            s = self.intersample
            out.update({"W_x_inter": s.W_x_inter, "W_u_inter": s.W_u_inter, "intersample_grid": s.grid,
                        "intersample_margin": s.margin})
        out["du_max_deg"] = self.du_max_deg
        if self.du_max_deg is not None:
            out["du_max_rad"] = self.du_max
        out.update({
            "du_max": self.du_max, "du_max_by_input": self.du_max_by_input, "input_units": self.input_units,
            "W_x": self.W_x, "W_u": self.W_u, "W_x_by_state": self.W_x_by_state, "W_u_by_input": self.W_u_by_input,
            "W_x_declared": self.W_x_declared, "W_u_declared": self.W_u_declared, "W_x_paper": self.W_x_paper,
            "dc_gain": self.dc_gain, "rci_method": self.rci_method, "rci_note": self.rci_note,
            "certified": self.certified, "rci_margin": self.rci_margin, "rci_facets": self.rci_facets,
            "rci_seconds": self.rci_seconds, "rci_iterations": self.rci_iterations,
            "reachable_setpoints": self.reachable_setpoints, "holdable_setpoints": self.holdable_setpoints,
            "targets": self.targets})
        out.update({f"max_equilibrium_{name}": hi for name, hi in self.max_equilibrium.items()})
        out.update({
            "unreachable_requests": self.unreachable_requests,
            "violations": t.violations, "max_constraint_ratio": t.max_constraint_ratio,
            "max_constraint_ratio_by_quantity": _by(self.truth_names, t.max_ratio_by_quantity),
            "intersample_max_ratio": t.intersample_max_ratio,
            "intersample_max_ratio_by_quantity": _by(self.truth_names, t.intersample_ratio_by_quantity),
            "infeasible_steps": self.infeasible_steps, "steps_outside_C": self.steps_outside_C,
            "mpc_rows": self.mpc_rows, "mpc_rows_unpruned": self.mpc_rows_unpruned, "mpc_solver": self.mpc_solver,
            "mpc_setup_seconds": self.mpc_setup_seconds, "mpc_prune_seconds": self.mpc_prune_seconds,
            "negotiation_rounds": self.negotiation_rounds, "negotiation_seconds": self.negotiation_seconds,
            "rci": self.rci})
        if self.switching is not None:
            out.update(self.switching.to_json())
            if self.contract_monitor is not None:
                out["contract_monitor"] = self.contract_monitor
        if self.link is not None:
            out.update(self.link.to_json(self.contract_monitor))
        return jsonable(out)


def rai_section(L_A: np.ndarray, L_b: np.ndarray, e_dir: np.ndarray, n: int) -> np.ndarray:
    """Vertices of {(s, Delta u_1) : (s e_dir, Delta u_1, 0, ...) in C_Delta_u} (section figure)."""
    A2 = np.column_stack([L_A[:, :n] @ e_dir, L_A[:, n]])
    P = Polytope.from_halfspaces(A2, L_b)
    if P.is_empty():
        return np.zeros((0, 2))
    try:
        V = P.vertices()
    except ValueError:   # an unbounded or degenerate section is only not drawn
        return np.zeros((0, 2))
    c = V.mean(axis=0)
    order = np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))
    return V[order]


def c_section(neg: NegotiationResult, model, e_dir: np.ndarray) -> np.ndarray:
    """The section figure's vertices of the contract's C_Delta_u along the equilibrium direction
    ``e_dir`` (:func:`rai_section`; an explicit C only). Shared with the live view."""
    L = admissible_inputs(neg.constraints, neg.rci.C)
    return rai_section(L.A, L.b, e_dir, model.n)


def run_record(design: DesignKind, neg: NegotiationResult, mpc, loop: ControlLoop, trace: Trace, truth: Truth,
               case: CaseConfig, mpc_setup: float, target: TargetCalculator | None = None) -> RunRecord:
    """The record of one run of ``design`` on the agreed contract ``neg``: its MPC and loop, the
    controller's trace and the bench's ``truth`` (:class:`Truth`)."""
    design = DesignKind(design)
    c, rci, model = neg.contract, neg.rci, loop.model
    target = target if target is not None else loop.target
    P = case.plant
    robust = design.robust
    unit = case.step_unit
    W_x = c.W_x if robust else np.zeros_like(c.W_x)
    W_u = c.W_u if robust else np.zeros_like(c.W_u)
    in_C = TargetCalculator(model, rci.C, case.references).reachable_ranges()
    held = TargetCalculator(model, rci.C, case.references, hold=neg.constraints).reachable_ranges()
    names = list(truth.names or (list(P.output_names) + list(P.input_names)))
    if rci.C.is_lifted:
        A_x, A_z, b = rci.C.lifted()
        rows = {"A_x": A_x, "A_z": A_z, "b": b}
    else:
        rows = {"A": rci.C.A, "b": rci.C.b}
    e = target.unit_direction()
    section = c_section(neg, model, e) if e is not None and not rci.C.is_lifted else np.zeros((0, 2))
    return RunRecord(
        design=design, du_max=c.du_max, du_max_deg=float(unit.show(c.du_max)[0]) if unit.degrees else None,
        du_max_by_input=_by(P.input_names, c.du_max), input_units=list(P.input_units), W_x=W_x, W_u=W_u,
        W_x_by_state=_by(P.state_names, W_x), W_u_by_input=_by(P.input_names, W_u), W_x_declared=c.W_x,
        W_u_declared=c.W_u, W_x_paper=c.W_x_paper, dc_gain=model.sampled.plant.input_gain,
        intersample=neg.constraints.intersample, rci_method=rci.method, rci_note=rci.note,
        certified=bool(rci.certified), rci_margin=rci.margin, rci_facets=int(rci.C.n_rows), rci_seconds=rci.seconds,
        rci_iterations=rci.iterations,
        # reachable: equilibria in C; holdable: equilibria the loop can keep robustly (x_e in C ~ W_x,
        # Delta u = 0 admissible), the targets when the case says [reference] targets = "holdable"
        reachable_setpoints={s.name: {"min": lo, "max": hi, "unit": case.unit(s.name), "kind": s.kind}
                             for s, (lo, hi) in zip(case.references, in_C)},
        holdable_setpoints={s.name: {"min": lo, "max": hi} for s, (lo, hi) in zip(case.references, held)},
        targets="holdable" if target.hold else "in_C",
        max_equilibrium={s.name: hi for s, (lo, hi) in zip(case.references, in_C)},
        unreachable_requests=[{"t": float(t), "requested": _by(case.signal_names(), r),
                               "nearest_reachable": _by(case.signal_names(), v)} for t, r, v in loop.unreachable],
        truth=truth, truth_names=names, infeasible_steps=loop.infeasible_steps, steps_outside_C=loop.left_C_steps,
        mpc_rows=mpc.rows, mpc_rows_unpruned=mpc.rows_full, mpc_solver=mpc.solver, mpc_setup_seconds=mpc_setup,
        mpc_prune_seconds=mpc.prune_seconds, negotiation_rounds=len(neg.attempts), negotiation_seconds=neg.seconds,
        rci=rows, trace=trace, rai_section=section)
