"""Algorithm 1 (constraint negotiation) over an abstract actuator port.

    1: Actuator declares U_a.
    2: Controller selects U in U_p n U_a and a bounded DeltaUbar.
    3: Controller chooses Delta U in DeltaUbar.
    4: Controller declares Delta U to the actuator.
    5: Actuator determines W_x, W_u by (16).
    6: Controller receives W_x, W_u and constructs C.
    7: If C is non-empty terminate; otherwise choose a smaller DeltaUbar and go to 3.

The port is anything with ``declare()`` and ``error_sets(du_max, ts, A_p, B_p)``: an in-process
adapter around the actuator's model, or the Zenoh client of the actuator service. The controller
discloses Delta U, T_s and the plant's input channel (A_p, B_p) (eqs. (10)-(11) need
e^{A_p t} B_p); it learns U_a and W_x, W_u, nothing else.

When the actuator declares a menu (disclosure control, docs/protocol.md), step 3 chooses from it:
the offers at the case's T_s with Delta U inside DeltaUbar, largest first, and step 7 moves to the
next smaller offer (:func:`menu_sequence`).

Two sequences for step 7: the paper's decreasing one (DeltaU_{j+1} = factor * DeltaU_j), and a
bisection on the scale of DeltaUbar, which finds (to a relative tolerance) the largest Delta U
that is acceptable. Acceptance is C non-empty, or, if requested, a range of equilibria
X_e = {x_e(s) : s in [lo, hi]} inside C (the paper's alternative termination test).
"""

from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from .constraints import ConstraintSet, Limits, NoRoomError, constraint_set
from .model import IncrementalModel
from .rci.exact import maximal_rci
from .rci.intersample import intersample_design
from .rci.result import BudgetExceeded, RCIError, RCIResult, Unbounded

__all__ = [
    "ActuatorPort",
    "Declaration",
    "ErrorSetAnswer",
    "Contract",
    "Attempt",
    "Outcome",
    "NegotiationResult",
    "NegotiationError",
    "negotiate",
    "menu_sequence",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Declaration:
    """Step 1: the actuator's range U_a = [u_min, u_max]."""

    u_min: np.ndarray
    u_max: np.ndarray
    #: the actuator's declared dc gain K_a = diag(dc_gain) (None: unit gain, the paper's assumption)
    dc_gain: np.ndarray | None = None
    #: disclosure control: the only (T_s, du_max) pairs the actuator answers (None: any)
    menu: tuple[tuple[float, np.ndarray], ...] | None = None


@dataclass(frozen=True)
class ErrorSetAnswer:
    """Step 5: the declared half-widths of W_x, W_u (and the paper's looser W_x for comparison)."""

    W_x: np.ndarray
    W_u: np.ndarray
    W_x_paper: np.ndarray | None = None
    #: intersample requests: one row of half-widths per cell of [0, T_s] (docs/math.md)
    W_x_inter: np.ndarray | None = None
    W_u_inter: np.ndarray | None = None


class ActuatorPort(Protocol):
    """What Algorithm 1 needs from the actuator, whatever the transport."""

    def declare(self) -> Declaration: ...

    def error_sets(self, du_max: np.ndarray, ts: float, A_p: np.ndarray, B_p: np.ndarray,
                   intersample: int | None = None) -> ErrorSetAnswer: ...


class NegotiationError(RuntimeError):
    """No acceptable contract in the sequence, or the actuator's answers are unusable.

    ``outcome`` is the last round's :class:`Outcome` (None when no round ended, e.g. a malformed
    answer) and ``attempts`` the rounds that ended, so callers need not read the message."""

    def __init__(self, message: str, outcome: "Outcome | None" = None, attempts: tuple = ()):
        super().__init__(message)
        self.outcome, self.attempts = outcome, tuple(attempts)


@dataclass(frozen=True, eq=False)
class Contract:
    """The agreed contract (8): u in U, Delta u in Delta U  =>  w_x in W_x, w_u in W_u."""

    du_max: np.ndarray
    ts: float
    u_lo: np.ndarray
    u_hi: np.ndarray
    W_x: np.ndarray
    W_u: np.ndarray
    W_x_paper: np.ndarray | None
    #: the actuator's bounds for every t between sampling instants (intersample designs only)
    W_x_inter: np.ndarray | None = None
    W_u_inter: np.ndarray | None = None


class Outcome(enum.StrEnum):
    """How one round of Algorithm 1 ended (step 7's test, or why there was none)."""

    ACCEPTED = "accepted"
    """C is non-empty (and holds the required equilibria, if any): the contract."""
    EMPTY = "empty"
    """C is empty, proven: the exact maximal RCI set is empty for this Delta U."""
    NO_CERTIFICATE = "no_certificate"
    """No certified set found: the inner approximation is empty (its policy cannot absorb W), which
    proves nothing about C; the reason names the method, the blocking row and by how much."""
    SHORT = "short"
    """C is non-empty but does not hold the required equilibria."""
    NO_ROOM = "no_room"
    """W_u leaves no room in the output or input constraints."""
    FAILED = "failed"
    """The RCI computation gave no certified set (its error code is in the reason)."""


@dataclass(frozen=True, eq=False)
class Attempt:
    """One round of Algorithm 1: the Delta U asked, the error sets answered, and how it ended."""

    du_max: np.ndarray
    W_x: np.ndarray
    W_u: np.ndarray
    accepted: bool
    reason: str              # for people; ``outcome`` for code
    rci_facets: int
    rci_seconds: float
    max_equilibrium: float
    outcome: Outcome = Outcome.FAILED
    #: a no-certificate round: the blocking row of the implicit method (:class:`~.rci.tube_gain.Blocking`)
    blocking: object | None = None
    #: a failed round: the RCI error's code (``RCIError.code``, e.g. ``BudgetExceeded.code``), else ""
    code: str = ""


@dataclass(frozen=True, eq=False)
class NegotiationResult:
    contract: Contract
    constraints: ConstraintSet
    rci: RCIResult
    attempts: tuple[Attempt, ...]
    seconds: float = field(default=0.0)


def _check_answer(ans: ErrorSetAnswer, n_p: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    W_x = np.asarray(ans.W_x, float).ravel()
    W_u = np.asarray(ans.W_u, float).ravel()
    if W_x.shape != (n_p,) or W_u.shape != (m,):
        raise NegotiationError(f"actuator answered W_x of size {W_x.size} (want {n_p}) and W_u of size "
                               f"{W_u.size} (want {m})")
    if not (np.all(np.isfinite(W_x)) and np.all(np.isfinite(W_u))) or np.any(W_x < 0) or np.any(W_u < 0):
        raise NegotiationError("actuator answered non-finite or negative error-set half-widths")
    return W_x, W_u


def _check_inter(ans, cells: int, n_p: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The actuator's inter-sample bounds: present, one row per cell, finite, >= 0, and the last
    cell's not below W_x (the sampling instant tau = T_s is one of the times it covers)."""
    wx, wu = ans.W_x_inter, ans.W_u_inter
    if wx is None or wu is None:
        raise NegotiationError("the actuator did not declare inter-sample error bounds (W_x_inter, W_u_inter); "
                               "it cannot support an intersample design")
    W_xi, W_ui = np.asarray(wx, float), np.asarray(wu, float)
    if W_xi.shape != (cells, n_p) or W_ui.shape != (cells, m):
        raise NegotiationError(f"actuator answered W_x_inter of shape {W_xi.shape} (want {(cells, n_p)}) and "
                               f"W_u_inter of shape {W_ui.shape} (want {(cells, m)})")
    if not (np.all(np.isfinite(W_xi)) and np.all(np.isfinite(W_ui))) or np.any(W_xi < 0) or np.any(W_ui < 0):
        raise NegotiationError("actuator answered non-finite or negative inter-sample half-widths")
    if np.any(W_xi[-1] < np.asarray(ans.W_x, float).ravel() * (1 - 1e-9)):
        raise NegotiationError("the actuator's W_x_inter is below its W_x at the sampling instant; "
                               "an inter-sample bound must cover the instant too")
    return W_xi, W_ui


def negotiate(
    port: ActuatorPort,
    model: IncrementalModel,
    y_max=None,
    u_max=None,
    du_bar=None,
    strategy: str = "decreasing",
    factor: float = 0.5,
    max_rounds: int = 12,
    rel_tol: float = 0.02,
    equilibria: tuple[int, float, float] | None = None,
    robust: bool = True,
    *,
    limits: Limits | None = None,
    declaration: Declaration | None = None,
    rci: Callable[[ConstraintSet], RCIResult] | None = None,
    intersample: int | None = None,
    on_round: Callable[[Attempt], None] | None = None,
) -> NegotiationResult:
    """Run Algorithm 1 and return the accepted contract with its (certified) RCI set.

    Parameters
    ----------
    port : the actuator (declaration and error sets).
    model : the controller's incremental model (17) (sampled plant with T_s), in command units
        (built from ``Plant.commanded(declaration.dc_gain)`` when the actuator declares a gain).
    y_max, u_max : symmetric plant constraints |y_p| <= y_max, |u_p| <= u_max (U_p); or
    limits : general constraints (:class:`controller_node.core.constraints.Limits`, command units);
        U = U_p n U_a is formed here (step 2).
    du_bar : DeltaUbar, the largest step bound per input the controller would like (> 0).
    strategy : ``"decreasing"`` (paper) or ``"bisection"``.
    factor : shrink factor of the decreasing sequence, in (0, 1).
    max_rounds : bound on the number of error-set requests.
    rel_tol : bisection stops when the bracket is narrower than this fraction of DeltaUbar.
    equilibria : ``(state_index, lo, hi)``: also require the equilibria with that state in
        [lo, hi] to lie in C (setpoints that must stay reachable).
    robust : False gives the nominal design (error sets requested but not used: W = {0}).
    declaration : the actuator's step-1 answer, if the caller already asked (it needs the dc
        gain to build ``model``); else ``port.declare()`` is called here.
    rci : builds C from a constraint set (default: the exact :func:`maximal_rci`); see
        :func:`controller_node.core.rci.planner.compute_rci`. Only a certified, non-empty set is accepted.
    intersample : constraints at every time t, not only at the sampling instants (needs
        ``robust``): the actuator is asked for its inter-sample bounds as well and K gets the
        rows of :mod:`controller_node.core.rci.intersample` on a grid of this many intervals per period.
        None: the paper's design.
    on_round : called with each :class:`Attempt` as soon as its round ends (e.g. the live view).
    """
    t0 = time.perf_counter()
    sp = model.sampled
    n_p, m = sp.plant.n, sp.plant.m
    if du_bar is None:
        raise ValueError("du_bar: missing (the largest step bound per input)")
    du_bar = np.asarray(du_bar, float).reshape(m)
    if not np.all(np.isfinite(du_bar)) or np.any(du_bar <= 0):
        raise ValueError(f"du_bar: every entry must be finite and > 0, got {du_bar.tolist()}")
    if strategy not in ("decreasing", "bisection"):
        raise ValueError("strategy must be 'decreasing' or 'bisection'")
    if not 0 < factor < 1:
        raise ValueError("factor must be in (0, 1)")
    if limits is None:
        if y_max is None or u_max is None:
            raise ValueError("give the plant constraints: limits=, or y_max and u_max")
        limits = Limits.symmetric(y_max, -np.asarray(u_max, float), u_max, n_p)
    build_rci = rci or (lambda cs: maximal_rci(cs))
    # Steps 1-2
    decl = port.declare() if declaration is None else declaration
    gain = None if decl.dc_gain is None else np.asarray(decl.dc_gain, float)
    held = sp.plant.input_gain
    if not _same_gain(gain, held, m):
        raise NegotiationError(f"the actuator declares dc gain {None if gain is None else gain.tolist()}, but the "
                               f"model was built for {None if held is None else held.tolist()}; build it with "
                               "Plant.commanded(declaration.dc_gain)")
    u_lo = np.maximum(limits.u_lo, np.asarray(decl.u_min, float))
    u_hi = np.minimum(limits.u_hi, np.asarray(decl.u_max, float))
    if np.any(u_lo >= u_hi):
        raise NegotiationError(f"U_p n U_a is empty: plant allows [{limits.u_lo.tolist()}, {limits.u_hi.tolist()}], "
                               f"actuator declares [{decl.u_min.tolist()}, {decl.u_max.tolist()}]")
    lim = limits.with_input_range(u_lo, u_hi)
    attempts: list[Attempt] = []

    def record(att: Attempt) -> None:
        attempts.append(att)
        if on_round is not None:
            on_round(att)

    best: tuple[Contract, ConstraintSet, RCIResult] | None = None
    e_dir = None
    if equilibria is not None:
        idx, lo, hi = equilibria
        e_dir = model.equilibrium(int(idx), 1.0)

    def evaluate(scale: float, du=None):
        du = du_bar * scale if du is None else du
        if intersample:
            ans = port.error_sets(du, sp.ts, sp.plant.A, sp.plant.B_physical, intersample=int(intersample))
        else:
            ans = port.error_sets(du, sp.ts, sp.plant.A, sp.plant.B_physical)   # steps 4-5
        W_x, W_u = _check_answer(ans, n_p, m)
        wx, wu = (W_x, W_u) if robust else (None, None)
        inter = _check_inter(ans, int(intersample), n_p, m) if intersample else (None, None)
        try:
            if intersample:                                              # step 6, at every t
                cs, rci = intersample_design(model, lim, du, wx, wu, *inter, build_rci)
            else:
                cs = constraint_set(model, lim, du, wx, wu)              # step 6
                rci = build_rci(cs)
        except NoRoomError as exc:
            record(Attempt(du, W_x, W_u, False, str(exc), 0, 0.0, 0.0, Outcome.NO_ROOM))
            return None
        except RCIError as exc:   # unbounded, not certified, over budget: no contract from this round
            record(Attempt(du, W_x, W_u, False, f"{exc.code}: {exc}", 0, 0.0, 0.0, Outcome.FAILED, code=exc.code))
            log.info("negotiation round %d: du_max %s: %s", len(attempts), np.array2string(du, precision=5), exc)
            if isinstance(exc, Unbounded):
                raise NegotiationError(str(exc), Outcome.FAILED, attempts) from None
            if isinstance(exc, BudgetExceeded):
                # a smaller Delta U rarely makes the set cheaper: stop with a clear answer
                raise NegotiationError(f"budget exceeded in round {len(attempts)}: {exc}", Outcome.FAILED,
                                       attempts) from None
            return None
        if not rci.empty and not rci.certified:
            raise NegotiationError(f"the RCI set is not certified (margin {rci.margin:.3g}); refusing it")
        blocking = None
        if rci.empty and rci.proven_empty:
            ok, reason, eq, outcome = False, "C is empty", 0.0, Outcome.EMPTY
        elif rci.empty:
            ok, eq, outcome, blocking = False, 0.0, Outcome.NO_CERTIFICATE, rci.blocking
            reason = rci.note or f"no certificate found ({rci.method} method)"
        else:
            eq = rci.C.max_along(e_dir) if e_dir is not None else float("nan")
            if e_dir is not None:
                eq_neg = rci.C.max_along(-e_dir)
                ok = (hi <= eq) and (-lo <= eq_neg)
                reason = (f"equilibria [{lo:g}, {hi:g}] inside C" if ok else
                          f"equilibria reach only [{-eq_neg:.4g}, {eq:.4g}], need [{lo:g}, {hi:g}]")
            else:
                ok, reason = True, "C is non-empty"
            outcome = Outcome.ACCEPTED if ok else Outcome.SHORT
        prev = attempts[-1] if attempts else None
        record(Attempt(du, W_x, W_u, ok, reason, rci.C.n_rows, rci.seconds, eq, outcome, blocking))
        log.info("negotiation round %d: du_max %s -> W_x %s, W_u %s: %s", len(attempts),
                 np.array2string(du, precision=5), np.array2string(W_x, precision=4),
                 np.array2string(W_u, precision=4), reason)
        invariant = None if ok else _scale_invariant(prev, attempts[-1])
        if invariant:
            raise NegotiationError(
                f"no acceptable contract: shrinking Delta U cannot cure this failure. {reason}. {invariant}. "
                f"Stopped after {len(attempts)} rounds instead of halving on; a contract needs another "
                f"controller policy (rci_method, the MPC weights Q, R) or a better actuator",
                Outcome.NO_CERTIFICATE, attempts) from None
        if not ok:
            return None
        contract = Contract(du, sp.ts, u_lo, u_hi, W_x, W_u,
                            None if ans.W_x_paper is None else np.asarray(ans.W_x_paper, float), *inter)
        return contract, cs, rci

    menu = decl.menu
    if menu is not None:                                                 # steps 3-7 over the menu
        for du in menu_sequence(menu, sp.ts, du_bar)[:max_rounds]:
            best = evaluate(1.0, du)
            if best is not None:
                break
        if best is None:
            raise NegotiationError(f"no acceptable contract among the {len(attempts)} offer(s) of the actuator's "
                                   f"menu tried: {attempts[-1].reason}", attempts[-1].outcome, attempts)
        contract, cs, rci = best
        return NegotiationResult(contract, cs, rci, tuple(attempts), time.perf_counter() - t0)
    scale, fail = 1.0, None
    for _ in range(max_rounds):                                          # steps 3-7
        res = evaluate(scale)
        if res is not None:
            best = res
            break
        fail = scale
        scale *= factor
    if best is None:
        raise NegotiationError(f"no acceptable contract after {len(attempts)} rounds (smallest du_max tried "
                               f"{(du_bar * scale / factor).tolist()}): {attempts[-1].reason}",
                               attempts[-1].outcome, attempts)
    if strategy == "bisection" and fail is not None:
        lo_s, hi_s = scale, fail
        while hi_s - lo_s > rel_tol and len(attempts) < max_rounds:
            mid = 0.5 * (lo_s + hi_s)
            res = evaluate(mid)
            if res is None:
                hi_s = mid
            else:
                lo_s, best = mid, res
    contract, cs, rci = best
    return NegotiationResult(contract, cs, rci, tuple(attempts), time.perf_counter() - t0)


#: two rounds whose blocking ratios agree to this (relative) failed for a reason the scale does not change
SCALE_INVARIANT_TOL = 1e-3


def _scale_invariant(prev: Attempt | None, cur: Attempt) -> str | None:
    """Why halving Delta U further cannot cure a no-certificate failure, or None. Two rounds without
    a certificate, and either

    * W scaled with Delta U between them (W_x and W_u by the same factor as du_max) and the method's
      best relative room for the rows whose bound scales with Delta U alone (the |Delta u_j| <=
      du_j rows: ``Blocking.limit``) is negative: every other row gains room as Delta U shrinks,
      these never do, so no smaller Delta U of this sequence can give a certificate; or
    * the same row of K blocked both rounds at the same ratio need/room (to SCALE_INVARIANT_TOL).

    A row whose bound does not scale (an output) changes its ratio with Delta U and never matches."""
    if prev is None or cur.outcome is not Outcome.NO_CERTIFICATE or prev.outcome is not Outcome.NO_CERTIFICATE:
        return None
    b0, b1 = prev.blocking, cur.blocking
    if b0 is None or b1 is None or np.allclose(prev.du_max, cur.du_max, rtol=1e-9, atol=0):
        return None
    f = cur.du_max / prev.du_max
    linear = (np.allclose(f, f[0], rtol=1e-9, atol=0)
              and np.allclose(cur.W_x, f[0] * prev.W_x, rtol=1e-6, atol=1e-300)
              and np.allclose(cur.W_u, f[0] * prev.W_u, rtol=1e-6, atol=1e-300))
    if linear and np.isfinite(b1.limit) and b1.limit < -SCALE_INVARIANT_TOL:
        return (f"W scaled with Delta U (x{f[0]:g} from du_max {prev.du_max.tolist()} to {cur.du_max.tolist()}), "
                f"and the rows |Delta u| <= du_max alone, whose bounds scale too, need {1 - b1.limit:.4g}x "
                f"their room with the best policy found: every smaller Delta U gives the same")
    same_row = (b0.normal is not None and b1.normal is not None and b0.normal.shape == b1.normal.shape
                and bool(np.allclose(b0.normal, b1.normal, rtol=0, atol=1e-9)))
    if same_row and np.isfinite(b0.ratio) and np.isfinite(b1.ratio) and \
            abs(b0.ratio - b1.ratio) <= SCALE_INVARIANT_TOL * max(b0.ratio, b1.ratio):
        return (f"at du_max {prev.du_max.tolist()} the same row needed {b0.ratio:.4g}x its room, at "
                f"{cur.du_max.tolist()} {b1.ratio:.4g}x: W scales with Delta U, and so does that row's bound")
    return None


def menu_sequence(menu, ts: float, du_bar: np.ndarray) -> list[np.ndarray]:
    """The offers of an actuator's menu to try, in order: those at T_s = ``ts`` (relative
    tolerance 1e-9) whose du_max lies inside DeltaUbar, largest first (by the largest ratio
    du_max_j / du_bar_j). Raises :class:`NegotiationError` naming what the menu offers if none fits."""
    at_ts = [np.asarray(d, float) for t, d in menu if abs(t - ts) <= 1e-9 * max(t, ts)]
    if not at_ts:
        offered = ", ".join(f"{t:g}" for t in sorted({t for t, _ in menu}))
        raise NegotiationError(f"the actuator's menu offers T_s = {offered} s only; this case samples at {ts:g} s")
    fits = [d for d in at_ts if d.shape == du_bar.shape and np.all(d <= du_bar * (1 + 1e-9))]
    if not fits:
        raise NegotiationError(f"no offer of the actuator's menu at T_s = {ts:g} s lies within du_max "
                               f"{du_bar.tolist()}; it offers {[d.tolist() for d in at_ts]}")
    return sorted(fits, key=lambda d: -float(np.max(d / du_bar)))


def _same_gain(a, b, m: int) -> bool:
    one = np.ones(m)
    a = one if a is None else np.asarray(a, float).reshape(m)
    b = one if b is None else np.asarray(b, float).reshape(m)
    return bool(np.all(a == b))
