"""The plant controller's side of contract-based modular control (Di Cairano, Baethge, Findeisen):
the plant model, constraints, sets, the robust control invariant set C, the MPC (18)-(19) and
Algorithm 1. It never imports ``actuator_node``; importing it loads no Zenoh, pydantic or msgpack.

A notebook needs (``docs/api.md`` has a worked example)::

    from controller_node import Plant, Limits, constraint_set, maximal_rci, MPC, negotiate, load_case

The layers (``docs/architecture.md``): :mod:`controller_node.core` (the mathematics),
:mod:`controller_node.design` (a case file's designs), :mod:`controller_node.node` (Zenoh) and
:mod:`controller_node.cli` (the command line, reports, figures, the live view).
"""

from .core.constraints import ConstraintSet, Limits, NoRoomError, constraint_set
from .core.loop import ControlLoop, Observation, PlantPort, Trace, drive
from .core.model import IncrementalModel, ModelError, Plant, SampledPlant, lqr
from .core.monitor import ContractMonitor
from .core.mpc.mpc import MPC, MPCStep
from .core.mpc.target import Target, TargetCalculator, TargetError
from .core.mpc.terminal import TerminalIngredients, terminal_ingredients
from .core.mpc.tube_mpc import TubeMPC
from .core.negotiation import (
    ActuatorPort, Attempt, Contract, Declaration, ErrorSetAnswer, NegotiationError, NegotiationResult, Outcome,
    negotiate,
)
from .core.rci.certificate import certify_rci
from .core.rci.exact import maximal_rci
from .core.rci.planner import compute_rci
from .core.rci.result import (
    BudgetExceeded, NotCertified, NotConverged, RCIBudget, RCIError, RCIMethod, RCIResult, Unbounded,
)
from .core.rci.steps import admissible_inputs
from .core.rci.tube import implicit_rci
from .core.rci.tube_certificate import certify_implicit
from .core.sets.base import ConvexSet, PolytopeError
from .core.sets.lifted import LiftedSet
from .core.sets.polytope import Box, Polytope
from .design.build import Design, build_controller, negotiate_design
from .design.case import CaseConfig, load_case
from .design.kinds import DesignKind

__all__ = [
    # the plant (1), its sampled model (5) and the incremental model (17)
    "Plant", "SampledPlant", "IncrementalModel", "ModelError", "lqr",
    # sets and the constraints K of (17)
    "Polytope", "Box", "LiftedSet", "ConvexSet", "PolytopeError",
    "Limits", "ConstraintSet", "constraint_set", "NoRoomError",
    # the robust control invariant set C (Section III-B) and its certificates
    "maximal_rci", "implicit_rci", "compute_rci", "certify_rci", "certify_implicit", "admissible_inputs",
    "RCIResult", "RCIBudget", "RCIMethod", "RCIError", "NotConverged", "NotCertified", "Unbounded", "BudgetExceeded",
    # the MPC (18)-(19), its targets and Remark 1
    "MPC", "TubeMPC", "MPCStep", "TargetCalculator", "Target", "TargetError", "terminal_ingredients",
    "TerminalIngredients",
    # Algorithm 1
    "negotiate", "ActuatorPort", "Declaration", "ErrorSetAnswer", "Contract", "Attempt", "Outcome",
    "NegotiationResult", "NegotiationError",
    # the closed loop
    "ControlLoop", "Observation", "PlantPort", "Trace", "drive", "ContractMonitor",
    # a case file's designs
    "load_case", "CaseConfig", "DesignKind", "Design", "negotiate_design", "build_controller",
]
