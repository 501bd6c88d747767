"""The plant (1), its sampled model (5) and the incremental model (17), and the LQR of (17).

    dx_p/dt = A_p x_p + B_p u_p,   y_p = C_p x_p + D_p u_p                                 (1)
    x_m(k+1) = A_m x_m(k) + B_m u(k),  A_m = e^{A_p T_s},  B_m = int_0^T_s e^{A_p s} ds B_p   (5)
    x(k+1) = A x(k) + B Delta u(k) + B_w w_x(k),   x = (x_m, v),  v(k) = u(k-1)              (17a)

with A = [[A_m, B_m], [0, I]], B = [[B_m], [I]], B_w = [[I], [0]].
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.linalg import expm, solve_discrete_are

__all__ = ["Plant", "SampledPlant", "IncrementalModel", "ModelError", "SignalRef", "lqr", "as_matrix",
           "checked_state_space"]


class ModelError(ValueError):
    """Model data that cannot describe a system: a shape, a non-finite entry, a non-positive
    period. The message names the field (``plant.B: ...``)."""


class SignalRef(Protocol):
    """A named signal of the plant: a state or an output, by its index (what a reference or a
    target names; the case file's signals are such)."""

    name: str
    kind: str        # "state" or "output"
    index: int


def as_matrix(value, field: str, shape: tuple[int | None, int | None] = (None, None)) -> np.ndarray:
    """A finite float64 matrix (2-d) of the given shape (None entries are free), or ModelError."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ModelError(f"{field}: expected a matrix of numbers") from None
    if arr.ndim != 2 or 0 in arr.shape:
        raise ModelError(f"{field}: expected a non-empty matrix (rows of numbers), got shape {arr.shape}")
    if any(want is not None and want != got for want, got in zip(shape, arr.shape)):
        want = "x".join("n" if s is None else str(s) for s in shape)
        raise ModelError(f"{field}: expected shape {want}, got {arr.shape[0]}x{arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{field}: contains NaN or infinity")
    return arr


def checked_state_space(A, B, C, D=None, where: str = ""):
    """Checked float64 (A, B, C, D) of dx/dt = A x + B u, y = C x + D u: A square, B with A's rows,
    C with A's columns, D of C's rows and B's columns (zeros if None). Errors name the field."""
    A = as_matrix(A, f"{where}A")
    n = A.shape[0]
    if A.shape != (n, n):
        raise ModelError(f"{where}A: must be square, got {A.shape[0]}x{A.shape[1]}")
    B = as_matrix(B, f"{where}B", (n, None))
    C = as_matrix(C, f"{where}C", (None, n))
    D = np.zeros((C.shape[0], B.shape[1])) if D is None else as_matrix(D, f"{where}D", (C.shape[0], B.shape[1]))
    return A, B, C, D


@dataclass(frozen=True, eq=False)
class Plant:
    """Continuous-time plant (1): matrices and signal names."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    output_units: tuple[str, ...] = ()
    #: K_a of :meth:`commanded` (None: the input is the plant's own input u_p)
    input_gain: np.ndarray | None = None
    #: B_p of the plant in its own input units (set by :meth:`commanded`; else B)
    physical_B: np.ndarray | None = None

    @property
    def B_physical(self) -> np.ndarray:
        """B_p in the plant's own input units: what the error-set request discloses ((10)-(11))."""
        return self.B if self.physical_B is None else self.physical_B

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @classmethod
    def from_matrices(cls, A, B, C, D=None, where: str = "plant", **names) -> "Plant":
        """Checked plant (1); ``D`` defaults to zeros. ``names``: ``state_names`` etc."""
        A, B, C, D = checked_state_space(A, B, C, D, f"{where}.")
        for arr in (A, B, C, D):
            arr.setflags(write=False)
        return cls(A, B, C, D, **names)

    def commanded(self, dc_gain=None) -> "Plant":
        """The plant as the controller drives it, in the command's unit: (A_p, B_p K_a, C_p, D_p K_a)
        with K_a = diag(dc_gain), the actuator's declared dc gain (u_p = K_a u at steady state).

        The paper assumes K_a = I (returns ``self``); a pump commanded in volts whose output is a
        flow has K_a != I, and then the model (5), the constraints on u and W_u are in volts."""
        if dc_gain is None:
            return self
        k = np.asarray(dc_gain, float).reshape(self.m)
        if not np.all(np.isfinite(k)) or np.any(k == 0):
            raise ModelError(f"dc gain must be finite and nonzero, got {k.tolist()}")
        if np.all(k == 1.0):
            return self
        B, D = self.B * k[None, :], self.D * k[None, :]
        for arr in (B, D):
            arr.setflags(write=False)
        return Plant(self.A, B, self.C, D, self.state_names, self.input_names, self.output_names,
                     self.state_units, self.input_units, self.output_units, k, self.B)

    def sampled(self, ts: float) -> "SampledPlant":
        """Exact zero-order-hold sampling (5) with period ``ts``."""
        if isinstance(ts, bool) or not isinstance(ts, (int, float, np.integer, np.floating)) or not (
                math.isfinite(ts) and ts > 0):
            raise ModelError(f"ts: must be a finite number > 0, got {ts!r}")
        ts = float(ts)
        n, m = self.n, self.m
        M = np.zeros((n + m, n + m))
        M[:n, :n] = self.A
        M[:n, n:] = self.B
        E = expm(M * ts)
        return SampledPlant(self, ts, E[:n, :n], E[:n, n:])


@dataclass(frozen=True, eq=False)
class SampledPlant:
    """The control-design model (5): A_m, B_m for period ts; C_m = C_p, D_m = D_p."""

    plant: Plant
    ts: float
    A_m: np.ndarray
    B_m: np.ndarray

    def incremental(self) -> "IncrementalModel":
        return IncrementalModel.from_sampled(self)

    def equilibrium(self, index: int, value: float) -> tuple[np.ndarray, np.ndarray]:
        """The equilibrium (x_e, u_e) of (5) whose state ``index`` equals ``value``.

        Solves (A_m - I) x_e + B_m u_e = 0 with [x_e]_index = value (square for m = 1).
        """
        n, m = self.plant.n, self.plant.m
        M = np.zeros((n + 1, n + m))
        M[:n, :n] = self.A_m - np.eye(n)
        M[:n, n:] = self.B_m
        M[n, index] = 1.0
        rhs = np.zeros(n + 1)
        rhs[n] = value
        sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
        if np.linalg.norm(M @ sol - rhs) > 1e-9 * max(1.0, abs(value)):
            raise ValueError(f"no equilibrium with state {index} = {value}")
        return sol[:n], sol[n:]


@dataclass(frozen=True, eq=False)
class IncrementalModel:
    """The incremental model (17a): x = (x_m, v), x+ = A x + B Delta u + B_w w_x."""

    sampled: SampledPlant
    A: np.ndarray
    B: np.ndarray
    B_w: np.ndarray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @functools.cached_property
    def dims(self) -> tuple[int, int]:
        """(n_p, m): the sizes of x_m and v in x = (x_m, v), looked up once (read on every step)."""
        return self.sampled.plant.n, self.B.shape[1]

    @classmethod
    def from_sampled(cls, s: SampledPlant) -> "IncrementalModel":
        n_p, m = s.plant.n, s.plant.m
        A = np.block([[s.A_m, s.B_m], [np.zeros((m, n_p)), np.eye(m)]])
        B = np.vstack([s.B_m, np.eye(m)])
        B_w = np.vstack([np.eye(n_p), np.zeros((m, n_p))])
        return cls(s, A, B, B_w)

    def coordinate_name(self, j: int) -> str:
        """The name of coordinate j of x = (x_m, v) for messages: ``x_m[1] (name)``, or
        ``v[0] (previous command name)`` with the plant's signal names where it has them."""
        plant = self.sampled.plant
        n_p = plant.n
        if j < n_p:
            names = plant.state_names
            return f"x_m[{j}]" + (f" ({names[j]})" if j < len(names) and names[j] else "")
        names = plant.input_names
        k = j - n_p
        return f"v[{k}] (previous command" + (f" {names[k]})" if k < len(names) and names[k] else ")")

    def equilibrium(self, index: int, value: float) -> np.ndarray:
        """Incremental equilibrium x_e = (x_me, u_e) with [x_me]_index = value (Delta u_e = 0)."""
        x_me, u_e = self.sampled.equilibrium(index, value)
        return np.concatenate([x_me, u_e])


def lqr(model: IncrementalModel, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Terminal weight P (the DARE of (A, B, Q, R); Remark 1, step 1) and gain K of the incremental
    model (17a): Delta u = -K x."""
    A, B = model.A, model.B
    P = solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return P, K
