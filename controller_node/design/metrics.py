"""The metrics of a contract that ``controller-node select`` ranks by (docs/selection.md): the
volume of C, and the response time of the contract's MPC in a nominal closed loop on the
controller's own plant model. Controller side only: no actuator model is needed."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ..core.loop import ControlLoop, Observation, drive
from ..core.mpc.target import signal_rows
from ..core.sets.base import ConvexSet
from .build import build_controller
from .kinds import DesignKind

__all__ = ["c_volume", "response_time", "EXACT_VOLUME_MAX_DIM", "MC_SAMPLES", "RESPONSE_LEVEL"]

#: the response is the time until the signal first reaches RESPONSE_LEVEL x the step
RESPONSE_LEVEL = 0.9
#: exact volume (qhull on the vertices) up to this dimension, Monte Carlo above
EXACT_VOLUME_MAX_DIM = 6
MC_SAMPLES = 20000


def c_volume(C: ConvexSet, seed: int = 0) -> tuple[float | None, str]:
    """(volume, method) of an explicit C: ``exact`` (qhull on its vertices) up to
    EXACT_VOLUME_MAX_DIM dimensions, ``monte-carlo`` (hit rate of MC_SAMPLES points of C's bounding
    box, fixed seed) above; (None, reason) for an implicit (lifted) or unbounded C."""
    if C.is_lifted:
        return None, "not computed: C is implicit (lifted)"
    A, _, b = C.lifted()
    if A.shape[0] == 0:
        return None, "not computed: C has no half-space form"
    n = A.shape[1]
    try:
        if n <= EXACT_VOLUME_MAX_DIM:
            return float(ConvexHull(C.vertices()).volume), "exact"
        lo, hi = C.bounding_box()
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            return None, "not computed: C is unbounded"
        rng = np.random.default_rng(seed)
        X = lo + (hi - lo) * rng.random((MC_SAMPLES, n))
        hit = np.all(X @ A.T <= b + 1e-12, axis=1).mean()
        return float(hit * np.prod(hi - lo)), f"monte-carlo ({MC_SAMPLES} samples)"
    except (QhullError, ValueError) as exc:   # a degenerate set: no volume, say why
        return None, f"not computed ({type(exc).__name__})"


class _NominalPlant:
    """The controller's own sampled plant model as a loop.PlantPort: x_p(k+1) = A_m x_p + B_m u."""

    def __init__(self, model):
        self.A, self.B = model.sampled.A_m, model.sampled.B_m
        self.n, self.m = self.A.shape[0], self.B.shape[1]

    def reset(self, loop_id):
        self.k, self.x = 0, np.zeros(self.n)
        return Observation(0, self.x.copy(), np.zeros(self.m))

    def apply(self, loop_id, k, u):
        u = np.asarray(u, float)
        self.x = self.A @ self.x + self.B @ u
        self.k += 1
        return Observation(self.k, self.x.copy(), u.copy())


def response_time(case, model, neg, step: float, horizon: float | None = None) -> float | None:
    """Seconds until the first referenced signal first reaches RESPONSE_LEVEL x ``step`` in a
    nominal closed loop from rest (the contract's MPC on the controller's plant model, w = 0,
    the other references held at 0); None if it does not within ``horizon`` seconds (default:
    the case's t_end). A request outside C is tracked at the nearest reachable equilibrium, as
    in a real run."""
    if not (isinstance(step, (int, float)) and math.isfinite(step) and step != 0):
        raise ValueError(f"step: must be a finite nonzero number, got {step!r}")
    horizon = float(case.t_end if horizon is None else horizon)
    d = build_controller(case, model, neg, DesignKind.ROBUST)
    k_ref = len(case.references)
    r = np.zeros(k_ref)
    r[0] = step
    loop = ControlLoop(d.mpc, model, lambda t: r if k_ref > 1 else r[0], d.target, neg.contract.u_lo,
                       neg.contract.u_hi, case.ts)
    steps = max(1, int(round(horizon / case.ts)))
    trace = drive(loop, _NominalPlant(model), "select-response", steps)
    row = signal_rows(model, case.references[:1])[0]
    x = np.hstack([np.vstack([trace.x_p[1:], trace.x_p_final[None, :]]), trace.u])
    y = x @ row
    hit = np.nonzero(np.sign(step) * y >= RESPONSE_LEVEL * abs(step))[0]
    return None if hit.size == 0 else float((hit[0] + 1) * case.ts)
