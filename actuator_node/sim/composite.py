"""The true actuators of a composite plant (several suppliers, ``[composition]``) as one, for the
bench that simulates them all."""

from __future__ import annotations

import numpy as np

from protocol.composition import Composition
from protocol.config import ConfigError

from ..core.model import ActuatorModel

__all__ = ["compose_actuators"]


def compose_actuators(composition: Composition, models: dict[str, ActuatorModel]) -> ActuatorModel:
    """Every supplier's actuator as one: x_a = (x_a^1, ..., x_a^S), block-diagonal (A_a, B_a, C_a,
    D_a) with supplier i's inputs and outputs on its channels, U_a and the dc gain stacked."""
    m = composition.m
    n = [models[s.id].n for s in composition.suppliers]
    N = sum(n)
    A, B, C, D = np.zeros((N, N)), np.zeros((N, m)), np.zeros((m, N)), np.zeros((m, m))
    lo, hi, gain = np.zeros(m), np.zeros(m), np.ones(m)
    any_gain = False
    r = 0
    for s, n_i in zip(composition.suppliers, n):
        a = models[s.id]
        if a.m != len(s.inputs):
            raise ConfigError(f"--bench-actuator {s.id}: the actuator has {a.m} input(s), the case assigns "
                              f"supplier {s.id!r} {len(s.inputs)}")
        idx = list(s.inputs)
        A[r:r + n_i, r:r + n_i] = a.A
        B[r:r + n_i, idx] = a.B
        C[np.ix_(idx, range(r, r + n_i))] = a.C
        D[np.ix_(idx, idx)] = a.D
        lo[idx], hi[idx] = a.u_min, a.u_max
        if a.dc_gain is not None:
            gain[idx] = a.dc_gain
            any_gain = True
        r += n_i
    return ActuatorModel.from_matrices(A, B, C, D, lo, hi, where="composite actuator",
                                       dc_gain=gain if any_gain else None)
