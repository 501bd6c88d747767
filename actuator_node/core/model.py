"""The actuator model (3): a stable linear system from command to plant input, of known dc gain.

    dx_a/dt = A_a x_a + B_a u_a,      y_a = u_p = C_a x_a + D_a u_a          (3)

The paper assumes (3) asymptotically stable with unitary dc gain; both are checked on load,
because the error sets of Section III-A are meaningless otherwise (the equilibrium map
x_a^e(u) = -A_a^{-1} B_a u needs A_a invertible, and an undeclared non-unit gain is a steady
error that no bound on Delta u controls: the paper's epsilon_r of Section III-A).

Beyond the paper, an actuator may declare a diagonal dc gain K_a = diag(dc_gain), every entry
nonzero and finite (a pump commanded in volts whose output is a flow): it is public, sent in the
declaration, and the controller models the plant input as K_a u. On load the model's gain
C_a (-A_a^{-1}) B_a + D_a must equal diag(dc_gain) within DC_GAIN_TOL (relative to the largest
|k_j|, at least 1); without ``dc_gain`` it must be the identity, as in the paper. The error sets
then keep their meaning (see :mod:`actuator_node.core.error_sets`): W_x unchanged, W_u in the command's
unit.

The actuator file (TOML; read by :func:`actuator_node.files.load_actuator`)::

    [actuator]
    description = "free text"          # optional
    source = "free text"               # optional: where the numbers come from
    A = [[...]]  B = [[...]]  C = [[...]]  D = [[...]]   # D optional (zero)
    u_min = [...]  u_max = [...]       # U_a, in the command's unit
    dc_gain = [k_1, ..., k_m]          # optional: K_a = diag(k), plant-input unit per command unit

Unknown keys are refused (a misspelt ``dc_gain`` must not silently mean unit gain).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ModelError, as_vector, checked_state_space

__all__ = ["ActuatorModel", "KNOWN_KEYS"]

#: Largest allowed real part of an eigenvalue of A_a (strictly negative, with a margin so that a
#: numerically marginal actuator is refused rather than given near-infinite error sets).
HURWITZ_MARGIN = 1e-9
#: Tolerance on |C_a (-A_a^{-1}) B_a + D_a - K_a| (max entry, K_a = I or diag(dc_gain)) for the
#: dc-gain check, relative to max(1, max |k_j|).
DC_GAIN_TOL = 1e-6
#: Keys of the [actuator] table; any other is refused.
KNOWN_KEYS = frozenset({"A", "B", "C", "D", "u_min", "u_max", "dc_gain", "description", "source"})


@dataclass(frozen=True, eq=False)
class ActuatorModel:
    """Continuous-time actuator (3), its declared range U_a = {u_min <= u <= u_max} and, if not
    unit, its declared diagonal dc gain (``dc_gain``: the k_j of K_a = diag(k); None = unit gain).

    Use :meth:`from_matrices` (checks everything) rather than the raw constructor.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    dc_gain: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of actuator states n_a."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of commands (= plant inputs) m."""
        return self.B.shape[1]

    @property
    def G(self) -> np.ndarray:
        """Equilibrium map x_a^e(u) = G u, G = -A_a^{-1} B_a (= (I - Abar_a)^{-1} Bbar_a)."""
        return -np.linalg.solve(self.A, self.B)

    def steady_state_gain(self) -> np.ndarray:
        """The model's dc gain C_a (-A_a^{-1}) B_a + D_a (m x m), computed from the matrices."""
        return self.C @ self.G + self.D

    @property
    def gain_diagonal(self) -> np.ndarray:
        """The k_j of K_a = diag(k): the declared ``dc_gain``, or ones for unit gain."""
        return np.ones(self.m) if self.dc_gain is None else self.dc_gain

    @classmethod
    def from_matrices(cls, A, B, C, D=None, u_min=None, u_max=None, where: str = "actuator",
                      dc_gain=None) -> "ActuatorModel":
        """Build and check: shapes, finiteness, Hurwitz A_a, u_min < u_max, and the dc gain: equal
        to diag(dc_gain) if declared (every entry nonzero and finite), else to the identity."""
        A, B, C, D = checked_state_space(A, B, C, D, f"{where}.")
        m = B.shape[1]
        if C.shape[0] != m:
            raise ModelError(f"{where}.C: expected shape {m}x{A.shape[0]} (one output per command), "
                              f"got {C.shape[0]}x{C.shape[1]}")
        if u_min is None or u_max is None:
            raise ModelError(f"{where}.u_min/u_max: the range U_a must be declared")
        lo = as_vector(u_min, f"{where}.u_min", m, ModelError)
        hi = as_vector(u_max, f"{where}.u_max", m, ModelError)
        if np.any(lo >= hi):
            raise ModelError(f"{where}.u_min: must be < u_max in every entry (got {lo.tolist()} and {hi.tolist()})")
        eig = np.linalg.eigvals(A)
        if np.max(eig.real) >= -HURWITZ_MARGIN:
            raise ModelError(
                f"{where}.A: not Hurwitz (eigenvalue with real part {np.max(eig.real):.3g}); "
                "the paper requires an asymptotically stable actuator"
            )
        k = None
        if dc_gain is not None:
            k = as_vector(dc_gain, f"{where}.dc_gain", m, ModelError)
            if np.any(k == 0):
                raise ModelError(f"{where}.dc_gain: every entry must be nonzero, got {k.tolist()}")
        model = cls(A, B, C, D, lo, hi, k)
        gain = model.steady_state_gain()
        want = np.eye(m) if k is None else np.diag(k)
        err = np.max(np.abs(gain - want))
        if not err <= DC_GAIN_TOL * max(1.0, float(np.max(np.abs(want)))):
            shown = _show(gain)
            if k is not None:
                raise ModelError(
                    f"{where}.dc_gain: declared {k.tolist()} but the model's dc gain C(-A^-1)B + D is {shown} "
                    f"(max deviation {err:.3g}); fix dc_gain or the model (the gain must be diagonal)"
                )
            off = gain - np.diag(np.diag(gain))
            diagonal = np.max(np.abs(off)) <= DC_GAIN_TOL * max(1.0, float(np.max(np.abs(gain))))
            hint = (f"declare dc_gain = {_show(np.diag(gain))} in [actuator] if the unit conversion is intended"
                    if diagonal and np.all(np.diag(gain) != 0)
                    else "a diagonal non-unit gain can be declared as dc_gain = [k_1, ..., k_m] in [actuator]")
            raise ModelError(
                f"{where}: dc gain C(-A^-1)B + D = {shown} is not the identity "
                f"(max deviation {err:.3g}); the paper requires unit dc gain; {hint}"
            )
        for arr in (A, B, C, D, lo, hi) + (() if k is None else (k,)):
            arr.setflags(write=False)
        return model


def _show(a: np.ndarray):
    """An array as a short list for a message (6 significant digits)."""
    return np.vectorize(lambda x: float(f"{x:.6g}"))(a).tolist()
