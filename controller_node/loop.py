"""The run-time loop of the controller: plant state in, command out (19).

The controller knows the plant state x_p(k) it measures and its own previous command v(k); it
never sees the actuator state. Each period it forms x = (x_p, v), picks the equilibrium of the
references (the target calculator: the admissible equilibrium in C nearest to the request), solves (18) and applies
u(k) = v(k) + Delta u_0*. A solve that does not end optimal (PIQP_SOLVED, DAQP_EXIT_OPTIMAL) is never acted on: the step
is counted as infeasible and the fallback is the shifted previous plan (or Delta u = 0), clipped
to Delta U and U so that the command itself still honours the contract.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .mpc import MPC
from .plant import IncrementalModel
from .target import TargetCalculator

__all__ = ["ControlLoop", "StepRecord"]


@dataclass(frozen=True)
class StepRecord:
    k: int
    t: float
    x_p: np.ndarray
    v: np.ndarray
    du: np.ndarray
    u: np.ndarray
    reference: np.ndarray   # requested values of the referenced signals
    target: np.ndarray      # the values at the equilibrium tracked (the nearest reachable)
    solved: bool
    in_C: bool


@dataclass
class ControlLoop:
    """Controller state between periods: previous command, last plan, counters.

    ``reference(t)`` gives the requested values of the referenced signals (a number for one);
    ``target`` is a :class:`controller_node.target.TargetCalculator`, or a state index (the
    vehicle case's single state reference, kept for existing callers).
    """

    mpc: MPC
    model: IncrementalModel
    reference: Callable[[float], object]
    target: object
    u_lo: np.ndarray
    u_hi: np.ndarray
    ts: float
    v: np.ndarray = field(default=None)
    records: list[StepRecord] = field(default_factory=list)
    infeasible_steps: int = 0
    left_C_steps: int = 0
    commands_not_applied: int = 0
    #: requests outside C: (t, requested, nearest reachable), once per change of request
    unreachable: list = field(default_factory=list)
    #: equilibria are kept this far inside C's equilibrium range (relative)
    eq_margin: float = 1e-3

    def __post_init__(self) -> None:
        m = self.model.m
        self.v = np.zeros(m) if self.v is None else np.asarray(self.v, float).reshape(m)
        if isinstance(self.target, (int, np.integer)):
            from protocol.casefile import Signal

            sig = Signal(f"x{int(self.target)}", "state", int(self.target), np.zeros(1))
            self.target = TargetCalculator(self.model, self.mpc.C, [sig], margin=self.eq_margin)
        self._plan: np.ndarray | None = None
        self._last_request: tuple | None = None
        self._prepared: tuple | None = None      # (k, t, r, target) computed ahead by prepare()

    def measure(self, x_p, v_measured) -> np.ndarray:
        """The measured x_p(k) as a checked array; ``v_measured`` (the command the bench held, if
        it says) replaces v, and a difference from ours counts as a command not applied. Shared by
        :class:`controller_node.switch_loop.SwitchingLoop`, which has the same counters."""
        # plain Python on these few numbers: numpy's allclose/isfinite cost more than the MPC
        x_p = np.asarray(x_p, float).ravel()
        if v_measured is not None:
            v_measured = np.asarray(v_measured, float).reshape(self.model.m)
            # np.allclose(v_measured, self.v, rtol=0, atol=1e-12): equal (also inf) or within atol
            if not all(a == b or abs(a - b) <= 1e-12 for a, b in zip(v_measured.tolist(), self.v.tolist())):
                self.commands_not_applied += 1
            self.v = v_measured
        if x_p.shape != (self.model.sampled.plant.n,) or not all(map(math.isfinite, x_p.tolist())):
            raise ValueError(f"plant state must be {self.model.sampled.plant.n} finite numbers")
        return x_p

    def _request(self, k: int) -> tuple:
        """(t, r, target) of instant k: the requested values r = reference(k T_s) and the target
        calculator's equilibrium for them; what :meth:`prepare` computed ahead, if it was for k."""
        p = self._prepared
        if p is not None and p[0] == k:
            return p[1:]
        t = k * self.ts
        r = np.atleast_1d(np.asarray(self.reference(t), float))
        return t, r, self.target(r)

    def prepare(self, k: int) -> None:
        """Compute ahead what :meth:`step` at instant k needs that does not depend on the
        measurement (the reference and its target), so that the step itself, between a plant
        state and its command, has less to do. The Zenoh loop calls it once a command has left,
        while it waits for the next state. ``reference`` must be a function of t alone (it is)."""
        self._prepared = (k, *self._request(k))

    def step(self, k: int, x_p, v_measured=None) -> np.ndarray:
        """One period: returns the command u(k) for the measured x_p(k).

        ``v_measured`` is the command the bench really held over the last period (it differs
        from ours only if ours was lost, late or rejected); the state x = (x_p, v) uses it.
        """
        x_p = self.measure(x_p, v_measured)
        t, r, tgt = self._request(k)
        key = tuple(r.tolist())
        if key != self._last_request:
            self._last_request = key
            if not tgt.reachable:
                self.unreachable.append((t, r.copy(), tgt.values.copy()))
        x = np.concatenate([x_p, self.v])
        res = self.mpc.solve(x, tgt.x_e)
        if res.solved:
            du = res.du
            self._plan = res.plan
        else:
            self.infeasible_steps += 1
            if self._plan is not None and self._plan.shape[0] > 1:
                self._plan = self._plan[1:]
                du = self._plan[0].copy()
            else:
                self._plan = None
                du = np.zeros(self.model.m)
        if not res.in_C:
            self.left_C_steps += 1
        # np.clip(a, lo, hi) is minimum(maximum(a, lo), hi); the ufuncs directly skip its wrappers
        du_max = self.mpc.du_max
        du = np.minimum(np.maximum(du, -du_max), du_max)
        u = np.minimum(np.maximum(self.v + du, self.u_lo), self.u_hi)
        du = u - self.v
        self.records.append(StepRecord(k, t, x_p, self.v.copy(), du, u, r, tgt.values, res.solved, res.in_C))
        self.v = u
        return u


@dataclass(frozen=True)
class Observation:
    """What the plant side reports at instant k: x_p(k) and the command held up to k (if known)."""

    k: int
    x_p: np.ndarray
    u_held: np.ndarray | None = None


class PlantPort:
    """What the closed loop needs from the plant side (in-process bench or Zenoh bench)."""

    def reset(self, loop_id: str) -> Observation: ...

    def apply(self, loop_id: str, k: int, u: np.ndarray) -> Observation: ...


def as_observation(st) -> Observation:
    """Observation from an Observation or a protocol PlantState."""
    if isinstance(st, Observation):
        return st
    return Observation(st.k, st.as_array(), None if st.u_held is None else np.array(st.u_held))


class _Stepper:
    """One step of :func:`drive` per observation: checks the last prediction with the monitor,
    records what was measured and returns the next command (None once instant ``steps`` is
    reached). It is called by :func:`drive` itself, or by a plant port that runs the loop in its
    own receive callback (:meth:`controller_node.remote.ZenohBench.run_lockstep`); one call at a
    time either way."""

    def __init__(self, loop: ControlLoop, steps: int, monitor=None):
        self.loop, self.steps, self.monitor = loop, steps, monitor
        self.xs: list = []
        self.ks: list = []
        self.last: Observation | None = None
        self._prev: tuple | None = None           # (observation, command) of the last step
        self._pending: tuple | None = None        # the same, until after() has booked it
        self._prepare = getattr(loop, "prepare", None)

    def __call__(self, obs: Observation):
        """The command for ``obs`` (None at instant ``steps``). Only the step itself runs here;
        the bookkeeping of the step before (monitor, trace) runs first if :meth:`after` has not."""
        if self._pending is not None:
            self.after()
        self.last = obs
        if obs.k >= self.steps:
            self._check(obs)
            self._prev = None
            return None
        u = self.loop.step(obs.k, obs.x_p, obs.u_held)
        self._pending = (obs, u)
        return u

    def after(self) -> None:
        """The bookkeeping of the last step, done once its command has left (a plant port that
        publishes commands calls it then; otherwise the next call does): the monitor's check of
        the prediction before it, the trace, and the next step's reference and target."""
        pending, self._pending = self._pending, None
        if pending is None:
            return
        obs, u = pending
        self._check(obs)
        self.xs.append(obs.x_p)
        self.ks.append(obs.k)
        self._prev = pending
        if self._prepare is not None and obs.k + 1 < self.steps:
            self._prepare(obs.k + 1)

    def _check(self, obs: Observation) -> None:
        """The monitor's check of the one-step prediction from the step before to ``obs``."""
        prev = self._prev
        if prev is not None and self.monitor is not None and obs.k == prev[0].k + 1:
            held = prev[1] if obs.u_held is None else obs.u_held
            self.monitor.update(prev[0].k, prev[0].x_p, held, obs.x_p)


def drive(loop: ControlLoop, plant: PlantPort, loop_id: str, steps: int, monitor=None) -> dict:
    """Run until instant ``steps``: measure x_p(k), command u(k) = kappa_MPC(x(k)), repeat.

    With a ``monitor`` (:class:`controller_node.monitor.ContractMonitor`) every one-step
    prediction error is checked against W_x. Returns the controller's trace: what it measured
    and what it commanded (never actuator data). A lockstep plant port that offers
    ``run_lockstep`` (the Zenoh bench) runs the steps in its receive callback, so that no
    thread hand-off lies between a plant state and the command it answers.
    """
    obs = as_observation(plant.reset(loop_id))
    stepper = _Stepper(loop, steps, monitor)
    run = getattr(plant, "run_lockstep", None)
    if run is not None and getattr(plant, "realtime", None) is False:
        run(loop_id, obs, stepper)
    else:
        u = stepper(obs)
        while u is not None:
            obs = as_observation(plant.apply(loop_id, obs.k, u))
            u = stepper(obs)
    stepper.after()
    ks, obs = stepper.ks, stepper.last
    return {
        "t": np.array(ks) * loop.ts,
        "k": np.array(ks),
        "x_p": np.array(stepper.xs),
        "x_p_final": obs.x_p,
        "u": np.array([r.u for r in loop.records]),
        "v": np.array([r.v for r in loop.records]),
        "du": np.array([r.du for r in loop.records]),
        "reference": np.array([r.reference for r in loop.records]),
        "target": np.array([r.target for r in loop.records]),
    }
