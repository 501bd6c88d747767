"""The controller's steps for one contract, in the order of the data flow (configuration, then
contract, then sets, then the loop), shared by ``controller-node run`` and ``casestudy``:

1. :func:`model_for` - the incremental model (17) in command units for the declaration;
2. :func:`negotiate_design` - Algorithm 1 with the case's limits and RCI method;
3. :func:`build_controller` - the MPC (18)-(19) for the agreed C, the target calculator and the
   run-time loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from typing import Callable

from protocol.config import ConfigError

from ..core.loop import ControlLoop, MPCLike
from ..core.model import IncrementalModel
from ..core.mpc.mpc import MPC
from ..core.mpc.target import TargetCalculator, TargetError
from ..core.mpc.tube_mpc import TubeMPC
from ..core.negotiation import ActuatorPort, Attempt, Declaration, NegotiationResult, negotiate
from ..core.rci.planner import RCIPlanner
from ..core.rci.result import RCIBudget, RCIMethod
from .case import CaseConfig
from .kinds import DesignKind

__all__ = ["Design", "model_for", "negotiate_design", "build_controller", "rci_for", "signal_widths", "make_mpc"]


@dataclass(frozen=True, eq=False)
class Design:
    """One design ready to run: the agreed contract and C, the MPC, the targets and the loop."""

    kind: DesignKind
    model: IncrementalModel
    negotiation: NegotiationResult
    mpc: MPCLike              # MPC over an explicit C, TubeMPC over a lifted one
    target: TargetCalculator
    loop: ControlLoop
    mpc_setup_seconds: float


def model_for(case: CaseConfig, decl: Declaration) -> IncrementalModel:
    """The incremental model (17) of the case's plant in command units for the declared dc gain."""
    with np.errstate(over="ignore", invalid="ignore"):
        model = case.model_plant(decl.dc_gain).sampled(case.ts).incremental()
    if not (np.all(np.isfinite(model.A)) and np.all(np.isfinite(model.B))):
        raise ConfigError(f"{case.path}: the sampled plant model overflows; check plant.A and controller.ts")
    return model


def rci_for(case: CaseConfig, progress: bool = True, share: float = 1.0,
            method: RCIMethod | None = None) -> RCIPlanner:
    """C from a constraint set with the case's method (or ``method``) and budget ([controller]
    rci_*): one :class:`RCIPlanner` per negotiation, so the budget covers all its rounds.
    ``share`` scales the time budget (the intersample design computes C twice per round: the
    sampled design's, then the one with the inter-sample constraints)."""
    budget = RCIBudget(max_facets=case.rci_max_facets, max_seconds=case.rci_max_seconds * share)
    return RCIPlanner(case.rci_method if method is None else method, case.Q, case.R, budget, progress)


def negotiate_design(case: CaseConfig, port: ActuatorPort, du_max, kind: DesignKind = DesignKind.ROBUST,
                     decl: Declaration | None = None, progress: bool = True, *, max_rounds: int = 12,
                     method: RCIMethod | None = None, on_round: Callable[[Attempt], None] | None = None,
                     ) -> tuple[IncrementalModel, NegotiationResult]:
    """Steps 1-7 of Algorithm 1 for one contract of the case, for a design of one contract
    (:class:`DesignKind`: robust, nominal, robust-intersample). ``method`` overrides the case's
    RCI method (a resumed contract is rebuilt with the method it was designed with)."""
    kind = DesignKind(kind)
    if not kind.one_contract:
        raise ValueError(f"negotiate_design: the {kind} design holds two contracts (build_switching)")
    decl = port.declare() if decl is None else decl
    model = model_for(case, decl)
    grid = kind.intersample
    neg = negotiate(port, model, du_bar=du_max, robust=kind.robust, limits=case.limits(decl.dc_gain),
                    declaration=decl, rci=rci_for(case, progress, 2.0 if grid else 1.0, method),
                    intersample=grid, max_rounds=max_rounds, on_round=on_round)
    return model, neg


def signal_widths(case: CaseConfig) -> dict[str, float]:
    """Width of each named signal's constraint box (finite ones), for the target weights."""
    P, out = case.plant, {}
    for names, lo, hi in ((P.state_names, case.x_lo, case.x_hi), (P.output_names, case.y_lo, case.y_hi),
                          (P.input_names, case.u_lo, case.u_hi)):
        for nm, a, b in zip(names, lo, hi):
            if np.isfinite(a) and np.isfinite(b) and nm not in out:
                out[nm] = float(b - a)
    return out


def make_mpc(case: CaseConfig, neg: NegotiationResult) -> MPCLike:
    """The MPC for the agreed set: (18) over an explicit C, or the lifted form over a lifted one."""
    kw = {} if case.mpc_solver is None else {"solver": case.mpc_solver}
    if neg.rci.C.is_lifted:
        return TubeMPC(neg.constraints, neg.rci, case.Q, case.R, case.horizon, **kw)
    return MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon, prune=case.prune,
               prune_budget_s=case.prune_max_seconds, **kw)


def build_controller(case: CaseConfig, model: IncrementalModel, neg: NegotiationResult, kind: DesignKind) -> Design:
    """The MPC, the target calculator and the loop for an agreed contract."""
    t0 = time.perf_counter()
    mpc = make_mpc(case, neg)
    setup = time.perf_counter() - t0
    try:
        target = TargetCalculator(model, neg.rci.C, case.references, case.weights, signal_widths(case),
                                  hold=neg.constraints if case.holdable_targets else None)
    except TargetError as exc:
        raise ConfigError(f"{case.path}: {exc}") from None
    loop = ControlLoop(mpc, model, case.reference_values, target, neg.contract.u_lo, neg.contract.u_hi, case.ts)
    return Design(DesignKind(kind), model, neg, mpc, target, loop, setup)
