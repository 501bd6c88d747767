"""Switching between two agreed contracts during a loop (docs/math.md, "Switching contracts"):
respond as fast as the large Delta U and reach the setpoints of the small one.

The paper ends (Section VI) with this as future work. The design holds two contracts of one
actuator, both negotiated by Algorithm 1:

* F, the *fast* one (the larger Delta U_F), with its robust control invariant set C_F;
* S, the *far-reaching* one (Delta U_S <= Delta U_F), whose C reaches more equilibria.

Safety of the switches (proofs in docs/math.md and :mod:`controller_node.core.rci.transition`):

* **S -> F** needs nothing but x in C_F: every past step was within Delta U_F, so the error is
  within W_F from the switch on (the actuator's transition bounds are <= W_F), and C_F is robustly
  invariant for W_F.
* **F -> S** is the subtle one: for s samples after the switch the error remembers the large
  steps and is bounded by the actuator's transition bounds W^(s) (SwitchBoundsRequest), not by
  W_S. With a dwell D (W^(s) within a margin of W_S for s >= D) the controller builds
  C_D = a robust control invariant set for Delta U_S and W^(>=D), the transition sets
  T_D = C_D, T_s = {x : exists Delta u, (x, Delta u) in K_S^(s), A x + B Delta u in T_{s+1} ~ W^(s)},
  and switches only when x in T_0. At step s of the transition the command is the S-MPC's step
  projected onto the admissible steps of T_s (a small QP), which exist by the definition of T_s.

The supervisor (:class:`SwitchingLoop`) runs F while F can reach the request as well as S can;
when only S gets closer, it waits until F has done what it can (the state stopped moving, or the
referenced signals came within 5 % of the way to F's nearest equilibrium) and the state is in T_0,
then switches; from S it switches back as soon as F reaches the request as well and
x in C_F.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import piqp

from ..core.constraints import constraint_set
from ..core.loop import ControlLoop, StepRecord, Trace, drive
from ..core.monitor import ContractMonitor
from ..core.mpc.target import signal_rows
from ..core.negotiation import NegotiationError
from ..core.rci.transition import transition_sets
from .build import Design, build_controller, negotiate_design, rci_for
from .case import CaseConfig
from .kinds import DesignKind
from .records import RunRecord, SwitchingPart, Truth, run_record

log = logging.getLogger("controller_node.core.rci.transition")

__all__ = ["SwitchingDesign", "SwitchingLoop", "Role", "build_switching", "run_switching", "switching_case",
           "response_times", "DWELL_MARGIN", "MAX_DWELL"]

#: dwell: the first s from which W^(s) <= (1 + DWELL_MARGIN) W_S (componentwise)
DWELL_MARGIN = 0.02
#: transition bounds asked for (samples after the switch); no dwell within them refuses the design
MAX_DWELL = 60
#: F has settled (done what it can) when no coordinate of x moved by more than this over one
#: period, relative to the width of C_F in that coordinate, SETTLE_STEPS periods in a row after
#: F began to act on the current request
SETTLE_TOL = 5e-3
SETTLE_STEPS = 2
#: ... or when the referenced signals are within this fraction of the way to F's nearest equilibrium
NEAR_BAND = 0.05


class Role(enum.StrEnum):
    """The two contracts of the switching design (``contract_by_step`` in summary.json)."""

    FAST = "fast"
    """F: the larger Delta U, the faster response."""
    SLOW = "slow"
    """S: the smaller Delta U, whose C reaches more equilibria (far-reaching)."""


@dataclass(frozen=True, eq=False)
class SwitchingDesign:
    """Both contracts and the sets of the F -> S transition."""

    fast: Design                 # contract F and C_F
    slow: Design                 # contract S over C_D (built with the bounds from D on)
    slow_declared: object        # contract S's own NegotiationResult (C_S with W_S, for the report)
    dwell: int                   # D
    W_x_seq: np.ndarray          # (D, n_p): W_x^(s), s = 0 .. D-1
    W_u_seq: np.ndarray          # (D, m)
    W_x_after: np.ndarray        # the bound used for every s >= D (C_D's)
    W_u_after: np.ndarray
    T: list                      # T_0 .. T_D (T_D = C_D)
    admissible: list             # (A, b) over (x, Delta u): the admissible steps at s = 0 .. D-1
    seconds: float

    @property
    def contracts(self) -> list[dict]:
        """The contracts held, for the run record."""
        out = []
        for name, d, neg in ((Role.FAST, self.fast, self.fast.negotiation), (Role.SLOW, self.slow, self.slow_declared)):
            c = neg.contract
            out.append({"role": name, "du_max": c.du_max, "W_x": c.W_x, "W_u": c.W_u,
                        "rci_facets": int(d.negotiation.rci.C.n_rows)})
        return out


def _bounds(rep, n_p: int, m: int, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The reply's transition bounds as arrays, checked (a peer's numbers: sizes, finite, >= 0)."""
    try:
        Wx, Wu = np.array(rep.W_x, float), np.array(rep.W_u, float)
        Wx_to, Wu_to = np.array(rep.W_x_to, float).ravel(), np.array(rep.W_u_to, float).ravel()
    except (TypeError, ValueError) as exc:
        raise NegotiationError(f"the actuator's transition bounds are not numeric arrays ({exc})") from None
    if Wx.shape != (steps + 1, n_p) or Wu.shape != (steps + 1, m) or Wx_to.shape != (n_p,) or Wu_to.shape != (m,):
        raise NegotiationError(f"the actuator's transition bounds have shapes W_x {Wx.shape}, W_u {Wu.shape}; "
                               f"expected ({steps + 1}, {n_p}) and ({steps + 1}, {m})")
    arrs = (Wx, Wu, Wx_to, Wu_to)
    if not all(np.all(np.isfinite(a)) and np.all(a >= 0) for a in arrs):
        raise NegotiationError("the actuator's transition bounds are not finite and >= 0")
    return arrs


def dwell_of(Wx: np.ndarray, Wu: np.ndarray, Wx_to: np.ndarray, Wu_to: np.ndarray, margin: float) -> int | None:
    """The first s from which every declared W^(s') (s' >= s) is within (1 + margin) of the target
    contract's W (None: not within the declared steps)."""
    ok = np.all(Wx <= (1 + margin) * Wx_to + 1e-300, axis=1) & np.all(Wu <= (1 + margin) * Wu_to + 1e-300, axis=1)
    bad = np.flatnonzero(~ok)
    s = 0 if bad.size == 0 else int(bad[-1]) + 1
    return s if s < len(ok) else None


def build_switching(case: CaseConfig, port, du_fast, du_slow, progress: bool = True,
                    margin: float = DWELL_MARGIN, max_dwell: int = MAX_DWELL) -> SwitchingDesign:
    """Negotiate F and S (Algorithm 1 each), ask the actuator for the F -> S transition bounds, and
    build C_D and T_0 .. T_D (docs/math.md, "Switching contracts")."""
    t0 = time.perf_counter()
    decl = port.declare()
    model, neg_f = negotiate_design(case, port, du_fast, DesignKind.ROBUST, decl, progress)
    _, neg_s = negotiate_design(case, port, du_slow, DesignKind.ROBUST, decl, progress)
    du_f, du_s = neg_f.contract.du_max, neg_s.contract.du_max
    if np.any(du_s > du_f):
        raise NegotiationError(f"switching: the far-reaching contract's Delta U {du_s.tolist()} must not exceed the "
                               f"fast one's {du_f.tolist()} in any input")
    sp = model.sampled.plant
    n_p, m = sp.n, sp.m
    rep = port.switch_bounds(du_f, du_s, case.ts, sp.A, sp.B_physical, max_dwell)
    Wx, Wu, Wx_to, Wu_to = _bounds(rep, n_p, m, max_dwell)
    # The transition bounds can never be below the target contract's steady W: an actuator that
    # says so contradicts its own error sets (W_S), and its numbers are not used.
    tol = 1e-9 * np.maximum(1.0, neg_s.contract.W_x.max())
    if np.any(Wx < neg_s.contract.W_x - tol) or np.any(Wu < neg_s.contract.W_u - 1e-9 * max(1.0, neg_s.contract.W_u.max())):
        raise NegotiationError("switching: the actuator's transition bounds are below its own W_x, W_u of the "
                               "far-reaching contract; refusing to switch on inconsistent declarations")
    D = dwell_of(Wx, Wu, Wx_to, Wu_to, margin)
    if D is None:
        raise NegotiationError(f"switching: the transition bounds do not come within {margin:.0%} of W_S within "
                               f"{max_dwell} samples; no dwell")
    # every s >= D: the largest declared bound from D on and W_to (together they bound every later
    # s, SwitchBoundsReply), and never less than W_S
    W_x_after = np.maximum(Wx[D:].max(axis=0), np.maximum(Wx_to, neg_s.contract.W_x))
    W_u_after = np.maximum(Wu[D:].max(axis=0), np.maximum(Wu_to, neg_s.contract.W_u))
    limits = case.limits(decl.dc_gain, (decl.u_min, decl.u_max))
    cs_d = constraint_set(model, limits, du_s, W_x_after, W_u_after)
    rci_d = rci_for(case, progress)(cs_d)
    if rci_d.C.is_empty():
        raise NegotiationError("switching: C_D (the far-reaching contract with the bounds after the dwell) is empty")
    contract_d = dataclasses.replace(neg_s.contract, W_x=W_x_after, W_u=W_u_after)
    neg_d = dataclasses.replace(neg_s, contract=contract_d, constraints=cs_d, rci=rci_d)
    fast = build_controller(case, model, neg_f, DesignKind.ROBUST)
    slow = build_controller(case, model, neg_d, DesignKind.ROBUST)
    C_D = rci_d.C
    adm: list = []      # the lifted (x, Delta u) rows of each T_s: the admissible steps at s
    T = transition_sets(model, limits, du_s, Wx[:D], Wu[:D], C_D, lifted=adm)
    if T[0].is_empty():
        raise NegotiationError("switching: T_0 is empty: no state from which the switch to the far-reaching "
                               "contract is safe")
    log.info("switching: F %s, S %s, dwell D = %d, C_D %d facets, T_0 %d facets", du_f.tolist(), du_s.tolist(), D,
             C_D.n_rows, T[0].n_rows)
    return SwitchingDesign(fast, slow, neg_s, D, Wx[:D], Wu[:D], W_x_after, W_u_after, T, adm,
                           time.perf_counter() - t0)


class _Projection:
    """argmin ||Delta u - p||^2 over {Delta u : A_u Delta u <= b - A_x x, |Delta u| <= du} (PIQP)."""

    def __init__(self, A: np.ndarray, b: np.ndarray, n: int, du: np.ndarray):
        self.A_x, self.A_u, self.b, self.du = A[:, :n], A[:, n:], b, du

    def __call__(self, x: np.ndarray, p: np.ndarray) -> np.ndarray | None:
        m = self.du.size
        h = self.b - self.A_x @ x
        r = self.A_u @ p - h
        if np.all(r <= 0) and np.all(np.abs(p) <= self.du):
            return p                                   # already admissible
        s = piqp.DenseSolver()
        s.settings.verbose = False
        s.setup(np.eye(m) * 2.0, -2.0 * p, G=np.asfortranarray(self.A_u), h_u=h, x_l=-self.du, x_u=self.du)
        if s.solve() != piqp.PIQP_SOLVED:
            return None
        z = np.array(s.result.x)
        if z.shape != (m,) or np.any(self.A_u @ z - h > 1e-9 * max(1.0, np.abs(h).max())):
            return None
        return z


@dataclass
class SwitchingLoop:
    """The run-time supervisor: the interface of :class:`controller_node.core.loop.ControlLoop`
    (``step``, ``prepare``, ``records``, counters), plus the switch instants and the contract of
    every step."""

    design: SwitchingDesign
    ts: float
    v: np.ndarray = field(default=None)
    records: list = field(default_factory=list)
    infeasible_steps: int = 0
    left_C_steps: int = 0
    commands_not_applied: int = 0
    unreachable: list = field(default_factory=list)
    switches: list = field(default_factory=list)
    modes: list = field(default_factory=list)
    transition_steps: int = 0
    #: a ContractMonitor: each step it checks the realised error against the bound of that step
    #: (W_F in F; W^(s) at transition step s; the bound after the dwell in S), the tightest the
    #: actuator declared, so that a transition bound it breaks is caught
    monitor: ContractMonitor | None = None
    #: called with each switch's record as it happens (e.g. the live view)
    on_switch: Callable[[dict], None] | None = None

    def __post_init__(self) -> None:
        d = self.design
        self.model = d.slow.loop.model
        self.target = d.slow.target
        self.mpc = d.slow.mpc
        self.v = np.zeros(self.model.m) if self.v is None else np.asarray(self.v, float).reshape(self.model.m)
        self.mode = Role.FAST
        self.s: int | None = None           # transition step (F -> S), None outside a transition
        n = self.model.n
        self._proj = [_Projection(A, b, n, d.slow.negotiation.contract.du_max) for A, b in d.admissible]
        # the scale of "settled": the width of C_F's bounding box per coordinate
        lo, hi = d.fast.negotiation.rci.C.bounding_box()
        self._scale = np.where(np.isfinite(hi - lo) & (hi - lo > 0), hi - lo, 1.0)
        self._last_request = None
        self._x_prev: np.ndarray | None = None
        self._still = 0                      # periods the state has not moved (in F)
        self._y_start: np.ndarray | None = None   # the referenced signals when the request changed

    def prepare(self, k: int) -> None:
        """Nothing to compute ahead: which contract steps at k depends on the state at k."""

    def _switch(self, k: int, to: "Role") -> None:
        self.switches.append({"k": k, "t": k * self.ts, "from": self.mode, "to": to})
        log.info("t = %.3f s: switch %s -> %s", k * self.ts, self.mode, to)
        if self.on_switch is not None:
            self.on_switch(self.switches[-1])
        self.mode = to
        self.s = 0 if to is Role.SLOW else None

    def _decide(self, k: int, x: np.ndarray, r: np.ndarray) -> None:
        d = self.design
        tf, ts_ = d.fast.target(r), d.slow.target(r)
        err_f, err_s = np.abs(tf.values - r).max(), np.abs(ts_.values - r).max()
        gain = err_s < err_f - 1e-6 * max(1.0, np.abs(r).max())
        if self.mode is Role.FAST:
            still = self._x_prev is not None and np.all(np.abs(x - self._x_prev) <= SETTLE_TOL * self._scale)
            self._still = self._still + 1 if still else 0
            # F has done what it can: the state stopped moving, or the referenced signals came within
            # the band of F's nearest equilibrium (of the way from where they were at the request)
            y = d.fast.target.Cs @ x
            if self._y_start is None:
                self._y_start = y
            near = np.all(np.abs(y - tf.values) <= NEAR_BAND * np.maximum(np.abs(tf.values - self._y_start), 1e-12))
            settled = self._still >= SETTLE_STEPS or near
            if gain and settled and d.T[0].contains(x):
                self._switch(k, Role.SLOW)
        elif not gain and d.fast.negotiation.rci.C.contains(x):
            self._switch(k, Role.FAST)

    def step(self, k: int, x_p, v_measured=None) -> np.ndarray:
        """One period: the command u(k) for the measured x_p(k) (see the module docstring)."""
        x_p = ControlLoop.measure(self, x_p, v_measured)
        x = np.concatenate([x_p, self.v])
        d = self.design
        r = np.atleast_1d(np.asarray(d.slow.loop.reference(k * self.ts), float))
        key = tuple(r.tolist())
        new_request = key != self._last_request
        if new_request:
            self._still, self._y_start = 0, None
        self._decide(k, x, r)
        self._x_prev = x
        inner = (d.fast if self.mode is Role.FAST else d.slow).loop
        inner.v = self.v.copy()
        u = inner.step(k, x_p)
        rec = inner.records[-1]
        solved, in_C = rec.solved, rec.in_C
        # (s is None outside a transition, in particular in F)
        transition = self.s is not None and self.s < d.dwell
        if self.monitor is not None:
            self.monitor.W_x = (d.fast.negotiation.contract.W_x if self.mode is Role.FAST else
                                d.W_x_seq[self.s] if transition else d.W_x_after)
        if transition:
            # transition step s: the S-MPC's step projected onto the admissible steps of T_s
            s = self.s
            in_C = d.T[s].contains(x, tol=1e-9)
            # (the S-MPC may be infeasible here, outside C_D: then the projection of Delta u = 0)
            du = self._proj[s](x, rec.du if rec.solved else np.zeros(self.model.m))
            solved = du is not None
            if du is None:          # x outside T_s: only if the actuator broke its bounds
                du = np.zeros(self.model.m)
            u = self.v + du
            self.transition_steps += 1
            self.s = s + 1
        self.infeasible_steps += int(not solved)
        self.left_C_steps += int(not in_C)
        inner.v = u.copy()
        if new_request:
            self._last_request = key
            tgt = self.target(r)
            if not tgt.reachable:
                self.unreachable.append((k * self.ts, r.copy(), tgt.values.copy()))
        self.records.append(StepRecord(k, k * self.ts, x_p, self.v.copy(), u - self.v, u, r, rec.target, solved, in_C))
        self.modes.append(self.mode)
        self.v = u
        return u


# the switching run: the design, the fixed contracts on the same reference, the record ----------
def switching_case(case: CaseConfig) -> CaseConfig:
    """The case with the switching run's own reference ([switching] t, t_end, signals), if any."""
    sw = case.switching
    if sw is None:
        raise ValueError(f"{case.path}: no [switching] table (docs/cases.md)")
    if sw.ref_t is None:
        return case
    return dataclasses.replace(case, ref_t=sw.ref_t, t_end=sw.t_end, references=sw.references)


def response_times(t: np.ndarray, y: np.ndarray, ref_t: np.ndarray, r: np.ndarray, band: float = 0.025) -> list:
    """For each request change at ref_t[i] > 0: the time it took the referenced signal y to come within
    ``band`` of the step (|y - r_i| <= band |r_i - r_{i-1}|), or None if it never did before the next
    change; and the value it had just before the next change."""
    out = []
    for i in range(1, len(ref_t)):
        t0, t1 = ref_t[i], ref_t[i + 1] if i + 1 < len(ref_t) else np.inf
        sel = (t >= t0 - 1e-12) & (t < t1)
        if not np.any(sel):
            continue
        step = abs(r[i] - r[i - 1])
        hit = np.flatnonzero(np.abs(y[sel] - r[i]) <= band * step)
        out.append({"t_request": float(t0), "requested": float(r[i]),
                    "response_time": None if hit.size == 0 else float(t[sel][hit[0]] - t0),
                    "value_before_next": float(y[sel][-1])})
    return out


def run_switching(case: CaseConfig, port, bench, truth_of: "Callable[[str], Truth]", name: str,
                  progress: bool = True, monitor_for=None, on_agreed=None, on_switch=None
                  ) -> tuple[RunRecord, list[dict]]:
    """The switching design of ``case`` ([switching]) against ``bench`` (a PlantPort), with the two
    fixed contracts run on the same reference for comparison. ``truth_of(loop_id)`` gives a loop's
    :class:`~.records.Truth`; ``monitor_for(model, W_x)`` an optional contract monitor per loop;
    ``on_agreed(design)`` is called once both contracts and the sets are built, before any loop
    runs (over Zenoh: accept the fast contract, the envelope every step lies in, and bind the bench
    to the session it opens).

    Returns the record (``design: "switching"`` in summary.json) and the fixed runs' short records."""
    sw_case = switching_case(case)
    sw = case.switching
    sd = build_switching(sw_case, port, sw.du_fast, sw.du_slow, progress)
    if on_agreed is not None:
        on_agreed(sd)
    ref_signal = sw_case.references[0]
    r_vals = ref_signal.values
    compared = []
    for role, neg in ((Role.FAST, sd.fast.negotiation), (Role.SLOW, sd.slow_declared)):
        d = build_controller(sw_case, sd.fast.model, neg, DesignKind.ROBUST)
        loop_id = f"{name}-fixed-{role}"
        mon = monitor_for(sd.fast.model, neg.contract.W_x) if monitor_for else None
        tr = drive(d.loop, bench, loop_id, sw_case.steps, monitor=mon)
        truth = truth_of(loop_id)
        if mon is not None and mon.breaches:
            log.warning("%s: the actuator breached the contract at %d of %d steps", loop_id, mon.breaches, mon.checks)
        y = _signal(tr, d.loop.model, ref_signal)
        compared.append({"role": role, "du_max": neg.contract.du_max, "violations": truth.violations,
                         "infeasible_steps": d.loop.infeasible_steps,
                         "response": response_times(tr.t, y, sw_case.ref_t, r_vals), "t": tr.t, "y": y})
    mon = monitor_for(sd.fast.model, sd.fast.negotiation.contract.W_x) if monitor_for else None
    loop = SwitchingLoop(sd, sw_case.ts, monitor=mon, on_switch=on_switch)
    trace = drive(loop, bench, f"{name}-switching", sw_case.steps, monitor=mon)
    truth = truth_of(f"{name}-switching")
    rec = run_record(DesignKind.SWITCHING, sd.slow.negotiation, sd.slow.mpc, loop, trace, truth, sw_case,
                     sd.slow.mpc_setup_seconds)
    y = _signal(trace, loop.model, ref_signal)
    rec.switching = SwitchingPart(
        contracts=sd.contracts, contracts_used=sorted(set(loop.modes)), switches=loop.switches,
        contract_by_step=loop.modes, dwell=sd.dwell, transition_steps=loop.transition_steps,
        transition_W_x=sd.W_x_seq, transition_W_u=sd.W_u_seq, W_x_after_dwell=sd.W_x_after,
        W_u_after_dwell=sd.W_u_after, T0_facets=int(sd.T[0].n_rows),
        reference={"t": sw_case.ref_t, ref_signal.name: r_vals, "t_end": sw_case.t_end},
        response=response_times(trace.t, y, sw_case.ref_t, r_vals),
        compared=[{k: v for k, v in c.items() if k not in ("t", "y")} for c in compared],
        switching_build_seconds=sd.seconds, switching_y=y, compared_traces=compared)
    if mon is not None:
        rec.contract_monitor = mon.summary()
    return rec, compared


def _signal(trace: Trace, model, sig) -> np.ndarray:
    """The referenced signal over the run, from what the controller measured (x_p, v)."""
    return np.hstack([trace.x_p, trace.v]) @ signal_rows(model, [sig])[0]
