"""The run-time loop of the controller: plant state in, command out (19).

The controller knows the plant state x_p(k) it measures and its own previous command v(k); it
never sees the actuator state. Each period it forms x = (x_p, v), picks the equilibrium of the
references (the target calculator: the admissible equilibrium in C nearest to the request), solves (18) and applies
u(k) = v(k) + Delta u_0*. A solve that does not end optimal (PIQP_SOLVED, DAQP_EXIT_OPTIMAL) is never acted on: the step
is counted as infeasible and the fallback is the shifted previous plan (or Delta u = 0), clipped
to Delta U and U so that the command itself still honours the contract.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import isfinite
from typing import Callable, NamedTuple, Protocol, runtime_checkable

import numpy as np

from .model import IncrementalModel
from .mpc.mpc import MPCStep
from .mpc.target import TargetCalculator
from .monitor import ContractMonitor

__all__ = ["ControlLoop", "StepRecord", "Observation", "PlantPort", "LockstepPlant", "Trace", "drive",
           "as_observation", "MPCLike"]


class MPCLike(Protocol):
    """What the loop needs of an MPC (:class:`~.mpc.mpc.MPC` and :class:`~.mpc.tube_mpc.TubeMPC`)."""

    du_max: np.ndarray
    C: object
    N: int

    def solve(self, x, x_e) -> MPCStep: ...

    def solve_raw(self, x: np.ndarray, x_e: np.ndarray) -> tuple: ...


def _held_differs(held: list, ours: list) -> bool:
    """Whether the command the bench held is not ours: not np.allclose(held, ours, rtol=0,
    atol=1e-12), i.e. some pair neither equal (inf included) nor within atol."""
    for a, b in zip(held, ours):
        if not (a == b or abs(a - b) <= 1e-12):
            return True
    return False


def _clip(du: list, v: list, du_max: list, u_lo: list, u_hi: list) -> tuple[list, list]:
    """The step and the command the contract allows: Delta u clipped to Delta U, then u = v +
    Delta u clipped to U, and the Delta u = u - v that leaves. Element by element as
    ``np.minimum(np.maximum(a, lo), hi)`` computes it (the same floats, NaN and signed zeros
    alike: numpy's maximum(a, b) is a if a > b or a is NaN, else b), on Python floats: on these
    few numbers seven ufunc calls cost more than the loop."""
    dus, us = [], []
    for d, vi, a, lo, hi in zip(du, v, du_max, u_lo, u_hi):
        na = -a
        d = d if d > na or d != d else na
        d = d if d < a or d != d else a
        w = vi + d
        w = w if w > lo or w != w else lo
        w = w if w < hi or w != w else hi
        us.append(w)
        dus.append(w - vi)
    return dus, us


class StepRecord(NamedTuple):
    """What one period measured, asked and commanded (a named tuple: built on every step)."""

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
    ``target`` is the :class:`~.mpc.target.TargetCalculator` that picks the equilibrium tracked.
    """

    mpc: MPCLike
    model: IncrementalModel
    reference: Callable[[float], object]
    target: TargetCalculator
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

    def __post_init__(self) -> None:
        m = self.model.m
        self.v = np.zeros(m) if self.v is None else np.asarray(self.v, float).reshape(m)
        self._plan: list | None = None           # the last solved plan, stacked
        self._last_request: tuple | None = None
        self._prepared: tuple | None = None      # (k, t, r, target, key) computed ahead by prepare()
        self._cl: tuple = (None, None, None)     # the contract's arrays and their lists (_contract_lists)

    def measure(self, x_p, v_measured) -> np.ndarray:
        """The measured x_p(k) as a checked array; ``v_measured`` (the command the bench held, if
        it says) replaces v, and a difference from ours counts as a command not applied. Shared by
        :class:`controller_node.design.switching.SwitchingLoop`, which has the same counters."""
        # plain Python on these few numbers: numpy's allclose/isfinite cost more than the MPC
        n, m = self.model.dims
        x_p = np.asarray(x_p, float).ravel()
        if v_measured is not None:
            v_measured = np.asarray(v_measured, float).reshape(m)
            if _held_differs(v_measured.tolist(), self.v.tolist()):
                self.commands_not_applied += 1
            self.v = v_measured
        if x_p.shape != (n,) or not all(map(isfinite, x_p.tolist())):
            raise ValueError(f"plant state must be {n} finite numbers")
        return x_p

    def _measure(self, x_p, v_measured) -> tuple[np.ndarray, np.ndarray, list]:
        """:meth:`measure`, with the MPC's state x = (x_p, v) and v as a list of floats.

        The plant states from the wire bring x_p(k) and the held command as lists of numbers:
        from those, x is one conversion, x_p and v are views of it, and the checks run on the
        lists. Each numpy call on these few numbers costs a microsecond or more, more than the
        Python around it; anything else takes the general route (:meth:`measure`)."""
        n, m = self.model.dims
        if type(x_p) is list and len(x_p) == n and (
                v_measured is None or type(v_measured) is list and len(v_measured) == m):
            vl = self.v.tolist() if v_measured is None else v_measured
            x = np.array(x_p + vl, float)      # ValueError for what is not a number, as np.asarray
            if v_measured is not None:
                if _held_differs(v_measured, self.v.tolist()):
                    self.commands_not_applied += 1
                # (the list's numbers, ints included, give the floats of the array in _clip's arithmetic)
                self.v = x[n:]
            for a in x_p:
                if not isfinite(a):
                    raise ValueError(f"plant state must be {n} finite numbers")
            return x[:n], x, vl
        x_p = self.measure(x_p, v_measured)
        return x_p, np.concatenate([x_p, self.v]), self.v.tolist()

    def _contract_lists(self) -> tuple:
        """(Delta u_max, u_lo, u_hi) as lists of floats, for :func:`_clip`; kept while the arrays
        are the same objects (the contract of a loop does not change while it runs)."""
        c = self._cl
        dm, lo, hi = self.mpc.du_max, self.u_lo, self.u_hi
        if c[0] is not dm or c[1] is not lo or c[2] is not hi:
            c = self._cl = (dm, lo, hi, dm.tolist(), np.asarray(lo, float).tolist(), np.asarray(hi, float).tolist())
        return c[3:]

    def _request(self, k: int) -> tuple:
        """(t, r, target, key) of instant k: the requested values r = reference(k T_s), the target
        calculator's equilibrium for them and r as a tuple; what :meth:`prepare` computed ahead,
        if it was for k."""
        p = self._prepared
        if p is not None and p[0] == k:
            return p[1:]
        t = k * self.ts
        r = np.atleast_1d(np.asarray(self.reference(t), float))
        return t, r, self.target(r), tuple(r.tolist())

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
        x_p, x, vl = self._measure(x_p, v_measured)
        t, r, tgt, key = self._request(k)
        if key != self._last_request:
            self._last_request = key
            if not tgt.reachable:
                self.unreachable.append((t, r.copy(), tgt.values.copy()))
        z, solved, in_C = self._solve(x, tgt.x_e, vl)
        m = len(vl)
        if solved:
            dul = z[:m]
            self._plan = z                  # the plan, stacked: Delta u_0, Delta u_1, ... (m each)
        else:
            self.infeasible_steps += 1
            p = self._plan
            if p is not None and len(p) > m:
                # the shifted previous plan (Delta u_1*, ... of the last solved step)
                p = self._plan = p[m:]
                dul = p[:m]
            else:
                self._plan = None
                dul = [0.0] * m
        if not in_C:
            self.left_C_steps += 1
        dul, ul = _clip(dul, vl, *self._contract_lists())
        u = np.array(ul)
        # (v is never changed in place: this loop replaces it, so the record keeps it as it is)
        self.records.append(StepRecord(k, t, x_p, self.v, np.array(dul), u, r, tgt.values, solved, in_C))
        self.v = u
        return u

    def _solve(self, x: np.ndarray, x_e: np.ndarray, vl: list) -> tuple:
        """The MPC's solve of (18) at x = (x_p, v) towards x_e as (plan, solved, in_C), the plan
        stacked (a list of N m floats, None unless solved). x_p is checked finite by
        :meth:`_measure`, v (``vl``) here; then the MPC's ``solve_raw`` skips the checks already
        made (a non-finite v goes to its ``solve``, which raises with the MPC's own message)."""
        for a in vl:
            if not isfinite(a):
                self.mpc.solve(x, x_e)
        z, _, in_C = self.mpc.solve_raw(x, x_e)
        return (None if z is None else z.tolist()), z is not None, in_C


class Observation(NamedTuple):
    """What the plant side reports at instant k: x_p(k) and the command held up to k (if known).
    (A named tuple: built on every step.)

    As arrays; a plant port that steps the loop straight from the wire (the Zenoh bench's
    lockstep loop) passes the message's own lists, which :meth:`ControlLoop.step` takes with
    one conversion, and :func:`as_observation` turns into arrays."""

    k: int
    x_p: np.ndarray
    u_held: np.ndarray | None = None


class PlantPort(Protocol):
    """What the closed loop needs from the plant side (an in-process bench or the Zenoh bench):
    each call returns an observation (an :class:`Observation`, or anything with its fields
    ``k``, ``x_p``, ``u_held``, such as a decoded plant state)."""

    def reset(self, loop_id: str) -> Observation: ...

    def apply(self, loop_id: str, k: int, u: np.ndarray) -> Observation: ...


@runtime_checkable
class LockstepPlant(PlantPort, Protocol):
    """A plant port that can run a lockstep loop itself, stepping it as each state arrives (the
    Zenoh bench): :func:`drive` hands it the stepper, so that no thread hand-off lies between a
    plant state and the command it answers. ``realtime`` is what the bench said at the reset."""

    realtime: bool | None

    def run_lockstep(self, loop_id: str, first: Observation, step: "Callable[[Observation], object]") -> None: ...


def as_observation(obs) -> Observation:
    """An :class:`Observation` with arrays from anything with ``k``, ``x_p`` and ``u_held`` (an
    Observation with the wire's lists, as a lockstep port passes it, or a decoded plant state)."""
    if type(obs) is Observation and type(obs.x_p) is np.ndarray and (
            obs.u_held is None or type(obs.u_held) is np.ndarray):
        return obs
    return Observation(obs.k, np.asarray(obs.x_p, float), None if obs.u_held is None else np.asarray(obs.u_held, float))


class _Stepper:
    """One step of :func:`drive` per observation: checks the last prediction with the monitor,
    records what was measured and returns the next command (None once instant ``steps`` is
    reached). It is called by :func:`drive` itself, or by a plant port that runs the loop in its
    own receive callback (:class:`LockstepPlant`); one call at a time either way."""

    def __init__(self, loop: "ControlLoop", steps: int, monitor: ContractMonitor | None = None):
        self.loop, self.steps, self.monitor = loop, steps, monitor
        self.xs: list = []
        self.ks: list = []
        self.last: Observation | None = None
        self._prev: tuple | None = None           # (observation, command) of the last step
        self._pending: tuple | None = None        # the same, until after() has booked it

    def __call__(self, obs: Observation):
        """The command for ``obs`` (None at instant ``steps``). Only the step itself runs here;
        the bookkeeping of the step before (monitor, trace) runs first if :meth:`after` has not."""
        if self._pending is not None:
            self.after()
        self.last = obs
        if obs.k >= self.steps:
            self._check(as_observation(obs))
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
        obs = as_observation(obs)
        self._check(obs)
        self.xs.append(obs.x_p)
        self.ks.append(obs.k)
        self._prev = (obs, u)
        if obs.k + 1 < self.steps:
            self.loop.prepare(obs.k + 1)

    def _check(self, obs: Observation) -> None:
        """The monitor's check of the one-step prediction from the step before to ``obs``."""
        prev = self._prev
        if prev is not None and self.monitor is not None and obs.k == prev[0].k + 1:
            held = prev[1] if obs.u_held is None else obs.u_held
            self.monitor.update(prev[0].k, prev[0].x_p, held, obs.x_p)


@dataclass(eq=False)
class Trace:
    """What the controller measured and commanded in one closed loop (never actuator data), over
    the sampling instants: ``t``, ``k``, ``x_p`` (n_p per row), ``u``, ``v``, ``du`` (m per row),
    the requested ``reference`` and the ``target`` values tracked; ``x_p_final`` is the state at
    the last instant. ``t_fine``, ``u_p_fine``, ``y_p_fine`` and ``y_p`` are the plant input and
    outputs for the figures: the truth on a fine grid where the bench is in the same process
    (``from_truth``, :meth:`with_truth`), the controller's own model of them otherwise
    (:meth:`with_controller_view`)."""

    t: np.ndarray
    k: np.ndarray
    x_p: np.ndarray
    x_p_final: np.ndarray
    u: np.ndarray
    v: np.ndarray
    du: np.ndarray
    reference: np.ndarray
    target: np.ndarray
    t_fine: np.ndarray | None = None
    u_p_fine: np.ndarray | None = None
    y_p_fine: np.ndarray | None = None
    y_p: np.ndarray | None = None
    from_truth: bool = True

    def with_controller_view(self, C_p: np.ndarray, D_p: np.ndarray) -> "Trace":
        """The figure data from what the controller knows: its commands and the measured x_p. At a
        sampling instant it models the plant input as the previous command v(k) (the true actuator
        output never crosses the wire). ``C_p``, ``D_p`` of the model in command units."""
        y = self.x_p @ C_p.T + self.v @ D_p.T
        self.t_fine, self.u_p_fine, self.y_p_fine, self.y_p, self.from_truth = self.t, self.u, y, y, False
        return self

    def with_truth(self, t_fine: np.ndarray, u_p_fine: np.ndarray, y_p_fine: np.ndarray, y_p: np.ndarray) -> "Trace":
        """The figure data from the true cascade (a bench in the same process)."""
        self.t_fine, self.u_p_fine, self.y_p_fine, self.y_p, self.from_truth = t_fine, u_p_fine, y_p_fine, y_p, True
        return self


def drive(loop: "ControlLoop", plant: PlantPort, loop_id: str, steps: int,
          monitor: ContractMonitor | None = None) -> Trace:
    """Run until instant ``steps``: measure x_p(k), command u(k) = kappa_MPC(x(k)), repeat.

    With a ``monitor`` (:class:`~.monitor.ContractMonitor`) every one-step prediction error is
    checked against W_x. Returns the controller's :class:`Trace`. A lockstep plant port
    (:class:`LockstepPlant` whose bench is not real time) runs the steps itself, as each state
    arrives.
    """
    obs = as_observation(plant.reset(loop_id))
    stepper = _Stepper(loop, steps, monitor)
    if isinstance(plant, LockstepPlant) and plant.realtime is False:
        plant.run_lockstep(loop_id, obs, stepper)
    else:
        u = stepper(obs)
        while u is not None:
            obs = as_observation(plant.apply(loop_id, obs.k, u))
            u = stepper(obs)
    stepper.after()
    ks, obs = stepper.ks, as_observation(stepper.last)
    recs = loop.records
    return Trace(t=np.array(ks) * loop.ts, k=np.array(ks), x_p=np.array(stepper.xs), x_p_final=obs.x_p,
                 u=np.array([r.u for r in recs]), v=np.array([r.v for r in recs]), du=np.array([r.du for r in recs]),
                 reference=np.array([r.reference for r in recs]), target=np.array([r.target for r in recs]))
