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

from .case import CaseConfig
from .invariance import RCIBudget
from .loop import ControlLoop
from .negotiation import ActuatorPort, Declaration, NegotiationResult, negotiate
from .plant import IncrementalModel
from .rci import RCIPlanner
from .target import TargetCalculator, TargetError

#: the designs: the paper's robust one, the nominal one, and the robust one at every t (issue 9)
DESIGNS = ("robust", "nominal", "robust-intersample")
#: cells of [0, T_s] the intersample design asks the actuator's bounds for (its grid is the
#: fewest of them, from 10 on, that keeps the interpolation margin within 1 % of each limit)
INTERSAMPLE_GRID = 40

__all__ = ["DESIGNS", "Design", "model_for", "negotiate_design", "build_controller", "rci_for", "signal_widths",
           "make_mpc"]


@dataclass(frozen=True, eq=False)
class Design:
    """One design ready to run: the agreed contract and C, the MPC, the targets and the loop."""

    kind: str                 # one of DESIGNS
    model: IncrementalModel
    negotiation: NegotiationResult
    mpc: object               # controller_node.mpc.MPC or controller_node.implicit.TubeMPC
    target: TargetCalculator
    loop: ControlLoop
    mpc_setup_seconds: float


def model_for(case: CaseConfig, decl: Declaration) -> IncrementalModel:
    """The incremental model (17) of the case's plant in command units for the declared dc gain."""
    with np.errstate(over="ignore", invalid="ignore"):
        model = case.model_plant(decl.dc_gain).sampled(case.ts).incremental()
    if not (np.all(np.isfinite(model.A)) and np.all(np.isfinite(model.B))):
        from protocol.config import ConfigError

        raise ConfigError(f"{case.path}: the sampled plant model overflows; check plant.A and controller.ts")
    return model


def rci_for(case: CaseConfig, progress: bool = True, share: float = 1.0) -> RCIPlanner:
    """C from a constraint set with the case's method and budget ([controller] rci_*): one
    :class:`RCIPlanner` per negotiation, so the budget covers all its rounds. ``share`` scales the
    time budget (the intersample design computes C twice per round: the sampled design's, then
    the one with the inter-sample constraints)."""
    budget = RCIBudget(max_facets=case.rci_max_facets, max_seconds=case.rci_max_seconds * share)
    return RCIPlanner(case.rci_method, case.Q, case.R, budget, progress)


def negotiate_design(case: CaseConfig, port: ActuatorPort, du_max, kind: str = "robust",
                     decl: Declaration | None = None, progress: bool = True) -> tuple[IncrementalModel, NegotiationResult]:
    """Steps 1-7 of Algorithm 1 for one contract of the case. ``kind``: ``"robust"`` (the paper's
    design), ``"nominal"`` (no error sets) or ``"robust-intersample"`` (the robust design with the
    constraints at every time t, :mod:`controller_node.intersample`)."""
    decl = port.declare() if decl is None else decl
    model = model_for(case, decl)
    kw = {"intersample": INTERSAMPLE_GRID} if kind == "robust-intersample" else {}
    neg = negotiate(port, model, du_bar=du_max, robust=kind.startswith("robust"), limits=case.limits(decl.dc_gain),
                    declaration=decl, rci=rci_for(case, progress, 2.0 if kw else 1.0), **kw)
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


def make_mpc(case: CaseConfig, neg: NegotiationResult):
    """The MPC for the agreed set: (18) over an explicit C, or the lifted form over an implicit one."""
    if getattr(neg.rci, "method", "exact") == "implicit":
        from .implicit import TubeMPC

        kw = {} if case.mpc_solver is None else {"solver": case.mpc_solver}
        return TubeMPC(neg.constraints, neg.rci, case.Q, case.R, case.horizon, **kw)
    from .mpc import MPC

    kw = {}
    if case.mpc_solver is not None:
        kw["solver"] = case.mpc_solver
    kw["prune"] = case.prune
    kw["prune_budget_s"] = case.prune_max_seconds
    try:
        return MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon, **kw)
    except TypeError:   # an MPC without the solver / pruning-budget options
        return MPC(neg.constraints, neg.rci.C, case.Q, case.R, case.horizon, prune=case.prune is not False)


def build_controller(case: CaseConfig, model: IncrementalModel, neg: NegotiationResult, kind: str) -> Design:
    """The MPC, the target calculator and the loop for an agreed contract."""
    t0 = time.perf_counter()
    mpc = make_mpc(case, neg)
    setup = time.perf_counter() - t0
    try:
        target = TargetCalculator(model, neg.rci.C, case.references, case.weights, signal_widths(case),
                                  hold=neg.constraints if case.targets == "holdable" else None)
    except TargetError as exc:
        from protocol.config import ConfigError

        raise ConfigError(f"{case.path}: {exc}") from None
    loop = ControlLoop(mpc, model, case.reference_values, target, neg.contract.u_lo, neg.contract.u_hi, case.ts)
    return Design(kind, model, neg, mpc, target, loop, setup)
