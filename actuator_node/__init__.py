"""The actuator supplier's side of contract-based modular control: the private actuator model (3),
the error sets W_x, W_u of Section III-A, an in-process port for Algorithm 1, and the simulated
actuator-plant bench. Nothing in here is imported by ``controller_node``; what crosses to the
controller is U_a, the declared dc gain and W_x, W_u (``docs/protocol.md``). Importing it loads no
Zenoh, pydantic or msgpack.

A notebook needs::

    from actuator_node import load_actuator, compute_error_sets, LocalActuatorPort

The layers (``docs/architecture.md``): :mod:`actuator_node.core` (the model and its error sets),
:mod:`actuator_node.files` (the supplier's files), :mod:`actuator_node.sim` (the bench),
:mod:`actuator_node.node` (the Zenoh service) and :mod:`actuator_node.cli`.
"""

from .core.error_sets import ActuatorTooSlow, ErrorGains, ErrorSets, error_gains
from .core.error_sets import error_sets as compute_error_sets
from .core.errors import ModelError, RequestError
from .core.model import ActuatorModel
from .core.port import DeclaredRange, LocalActuatorPort
from .core.switching import SwitchBounds, switch_bounds
from .files import load_actuator
from .sim.bench import Bench, BenchCase, BenchPort, PlantTruth, TruthMonitor, load_bench_case, load_plant_truth

__all__ = [
    # the actuator (3) and its file
    "ActuatorModel", "load_actuator", "ModelError",
    # the error sets of Section III-A, and the transition bounds of a contract switch
    "ErrorSets", "ErrorGains", "compute_error_sets", "error_gains", "ActuatorTooSlow", "RequestError",
    "SwitchBounds", "switch_bounds",
    # Algorithm 1 in one process
    "LocalActuatorPort", "DeclaredRange",
    # the true cascade (4)
    "Bench", "BenchPort", "BenchCase", "PlantTruth", "TruthMonitor", "load_bench_case", "load_plant_truth",
]
