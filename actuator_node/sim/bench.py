"""The bench: the true actuator-plant cascade (4), simulated exactly between sampling instants.

    x_s = (x_p, x_a),  dx_s/dt = A_s x_s + B_s u,  A_s = [[A_p, B_p C_a], [0, A_a]],
    B_s = [[B_p D_a], [B_a]],  u_p = C_a x_a + D_a u,  y_p = C_p x_p + D_p u_p            (4)

The command u is held over each period (zero-order hold), so one period is exactly
x_s(k+1) = e^{A_s T_s} x_s(k) + int_0^{T_s} e^{A_s s} ds B_s u(k), computed once by the augmented
matrix exponential. A fine grid of ``substeps`` points per period (same exact formula with T_s /
substeps) gives the inter-sample maxima of |y_p| and |u_p| that sampled constraints cannot see
(case-study.md, item 6).

The bench is the actuator supplier's simulation of its own hardware: it knows the actuator state.
What leaves it is the plant state x_p (and, for the report, the true constrained quantities).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm

from protocol.casefile import LimitCheck, read_case_file
from protocol.config import ConfigError, load_toml, state_space, table
from protocol.constants import VIOLATION_TOL

from ..core.model import ActuatorModel

__all__ = ["PlantTruth", "load_plant_truth", "Bench", "BenchCase", "load_bench_case", "TruthMonitor", "BenchPort",
           "BenchState", "zoh"]


@dataclass(frozen=True, eq=False)
class PlantTruth:
    """The continuous-time plant (1) as the bench simulates it."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray


def load_plant_truth(path: str | Path) -> PlantTruth:
    """Read ``[plant]`` (A, B, C, D, continuous time) from a case or plant TOML file."""
    t = table(load_toml(path), "plant", f"{path}: ")
    try:
        A, B, C, D = state_space(t.get("A"), t.get("B"), t.get("C"), t.get("D"), "plant.",
                                 D_default_zero="D" not in t)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return PlantTruth(A, B, C, D)


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold sampling: (e^{A dt}, int_0^dt e^{A s} ds B) by one matrix exponential."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:]


@dataclass
class Bench:
    """Lockstep simulation of (4): each :meth:`apply` holds a command for one period.

    Parameters
    ----------
    plant, actuator : the true plant and actuator.
    ts : sampling period, s.
    substeps : fine-grid points per period for the inter-sample maxima.
    u0 : initial command; the actuator starts at its equilibrium for u0, the plant at rest.
    """

    plant: PlantTruth
    actuator: ActuatorModel
    ts: float
    substeps: int = 30
    u0: np.ndarray | None = None
    x_p0: np.ndarray | None = None
    k: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.ts) and self.ts > 0):
            raise ConfigError(f"ts: must be > 0 seconds, got {self.ts}")
        if int(self.substeps) < 1:
            raise ConfigError(f"substeps: must be >= 1, got {self.substeps}")
        P, a = self.plant, self.actuator
        if P.B.shape[1] != a.m:
            raise ConfigError(f"plant.B has {P.B.shape[1]} input(s) but the actuator has {a.m} output(s)")
        n_p, n_a, m = P.A.shape[0], a.n, a.m
        self.n_p, self.n_a, self.m = n_p, n_a, m
        A_s = np.block([[P.A, P.B @ a.C], [np.zeros((n_a, n_p)), a.A]])
        B_s = np.vstack([P.B @ a.D, a.B])
        self._Ad, self._Bd = zoh(A_s, B_s, self.ts)
        self._Af, self._Bf = zoh(A_s, B_s, self.ts / self.substeps)
        # the fine grid in one product per period: x(t + i T_s / substeps) = Af^i x + G_i u with
        # G_i = sum_{j < i} Af^j Bf, i = 1..substeps (the same recursion as stepping it, done once)
        S, n_s = int(self.substeps), n_p + n_a
        Phi, Gam = np.empty((S, n_s, n_s)), np.empty((S, n_s, m))
        P_i, G_i = np.eye(n_s), np.zeros((n_s, m))
        for i in range(S):
            P_i, G_i = self._Af @ P_i, self._Af @ G_i + self._Bf
            Phi[i], Gam[i] = P_i, G_i
        self._Phi_f, self._Gam_f = Phi.reshape(S * n_s, n_s), Gam.reshape(S * n_s, m)
        u0 = np.zeros(m) if self.u0 is None else np.asarray(self.u0, float).reshape(m)
        x_p0 = np.zeros(n_p) if self.x_p0 is None else np.asarray(self.x_p0, float).reshape(n_p)
        self.x_s = np.concatenate([x_p0, a.G @ u0])
        self.u_prev = u0.copy()

    # What the bench publishes ---------------------------------------------------------------
    @property
    def x_p(self) -> np.ndarray:
        """Plant state x_p(k) at the current sampling instant (what the controller measures)."""
        return self.x_s[: self.n_p].copy()

    @property
    def t(self) -> float:
        return self.k * self.ts

    # The truth, for reports ----------------------------------------------------------------
    def u_p(self, u: np.ndarray) -> np.ndarray:
        """Plant input (actuator output) now, if command ``u`` is applied from now on."""
        return self.actuator.C @ self.x_s[self.n_p :] + self.actuator.D @ u

    def outputs(self, u: np.ndarray) -> np.ndarray:
        """Constrained output y_p now, if command ``u`` is applied from now on."""
        return self.plant.C @ self.x_s[: self.n_p] + self.plant.D @ self.u_p(u)

    def apply(self, u) -> dict[str, np.ndarray]:
        """Hold command ``u`` for one period. Returns the sampled truth at this instant k
        (``y_p``, ``u_p``), the fine-grid values over the period (``y_p_fine``, ``u_p_fine``, at
        t + i T_s / substeps, i = 1..substeps) and their maxima including the sample."""
        u = np.asarray(u, dtype=float).reshape(self.m)
        if not np.all(np.isfinite(u)):
            raise ValueError("command contains NaN or infinity")
        up_k = self.u_p(u)
        y_k = self.plant.C @ self.x_s[: self.n_p] + self.plant.D @ up_k
        x = self.x_s
        x_k = x[: self.n_p].copy()
        Ca, Da, Cp, Dp = self.actuator.C, self.actuator.D, self.plant.C, self.plant.D
        X = (self._Phi_f @ x + self._Gam_f @ u).reshape(self.substeps, -1)   # rows: the fine-grid states
        xp_fine = X[:, : self.n_p].copy()
        up_fine = X[:, self.n_p :] @ Ca.T + Da @ u
        y_fine = xp_fine @ Cp.T + up_fine @ Dp.T
        y_hi = np.maximum(np.abs(y_k), np.abs(y_fine).max(axis=0))
        up_hi = np.maximum(np.abs(up_k), np.abs(up_fine).max(axis=0))
        # Advance with the exact one-period map (not the accumulated fine steps).
        self.x_s = self._Ad @ self.x_s + self._Bd @ u
        self.u_prev = u
        self.k += 1
        return {"y_p": y_k, "u_p": up_k, "x_p": x_k, "y_max_intersample": y_hi, "u_p_max_intersample": up_hi,
                "y_p_fine": y_fine, "u_p_fine": up_fine, "x_p_fine": xp_fine}


@dataclass(frozen=True, eq=False)
class BenchCase:
    """What the bench needs from the case file: the true plant, T_s and the limits it checks."""

    plant: PlantTruth
    ts: float
    check: LimitCheck
    names: tuple[str, ...]


def load_bench_case(path: str | Path) -> BenchCase:
    """Read [plant], [constraints] and [controller].ts from a case file, through the same strict
    reader as the controller (:func:`protocol.casefile.read_case_file`)."""
    f = read_case_file(path)
    check = LimitCheck.for_case(f)
    return BenchCase(PlantTruth(f.A, f.B, f.C, f.D), f.ts, check, check.names)


class TruthMonitor:
    """Constraint checks of the true cascade (:class:`protocol.casefile.LimitCheck`): the ratio of
    every output, input and bounded state to its limit at every sampling instant, and their maxima
    over the fine grid between instants (``TruthMonitor(case.check)``)."""

    def __init__(self, check: LimitCheck):
        self.check = check
        self.limits = check.b
        self.tol = VIOLATION_TOL
        self.steps = 0
        self.violations = 0
        q = len(check.names)
        self.max_ratio = np.zeros(q)
        self.inter_ratio = np.zeros(q)

    def update(self, out: dict) -> np.ndarray:
        """Account for one :meth:`Bench.apply` result; returns the sampled ratios."""
        r = self.check.ratios(np.concatenate([out["y_p"], out["u_p"], out["x_p"]]))[0]
        fine = np.hstack([out["y_p_fine"], out["u_p_fine"], out["x_p_fine"]])
        ri = np.maximum(r, self.check.ratios(fine).max(axis=0))
        self.steps += 1
        self.violations += int(np.any(r > 1 + self.tol))
        self.max_ratio = np.maximum(self.max_ratio, r)
        self.inter_ratio = np.maximum(self.inter_ratio, ri)
        return r


class BenchState(NamedTuple):
    """What the bench reports at instant k: the plant state x_p(k) and the command held up to k."""

    k: int
    x_p: np.ndarray
    u_held: np.ndarray


class BenchPort:
    """The bench as the plant of an in-process closed loop (``controller_node.drive``): ``reset``
    starts a fresh true cascade at rest, ``apply`` holds a command for one period; both return the
    plant state (never the actuator's). Every period's true outputs are checked by ``monitor``
    (:class:`TruthMonitor`) and kept in ``out`` (the fine grid, for figures)."""

    def __init__(self, case: BenchCase, actuator: ActuatorModel, substeps: int = 30):
        self.case, self.actuator, self.substeps = case, actuator, substeps
        self.bench: Bench | None = None
        self.monitor = TruthMonitor(case.check)
        self.out: list[dict] = []

    @classmethod
    def for_case(cls, path: str | Path, actuator: ActuatorModel, substeps: int = 30) -> "BenchPort":
        """The bench of the case file at ``path`` (its plant, T_s and limits) with ``actuator``."""
        return cls(load_bench_case(path), actuator, substeps)

    def reset(self, loop_id: str) -> BenchState:
        self.bench = Bench(self.case.plant, self.actuator, self.case.ts, substeps=self.substeps)
        self.monitor = TruthMonitor(self.case.check)
        self.out = []
        return BenchState(0, self.bench.x_p, self.bench.u_prev.copy())

    def apply(self, loop_id: str, k: int, u) -> BenchState:
        out = self.bench.apply(u)
        self.monitor.update(out)
        self.out.append(out)
        return BenchState(self.bench.k, self.bench.x_p, self.bench.u_prev.copy())

