"""The controller's half of the run-time contract check (assume-guarantee, both ways).

The contract (8) promises w_x(k) = x_p(k+1) - A_m x_p(k) - B_m u(k) in W_x whenever the commands
honour U and Delta U. The controller measures x_p and knows the command that was held (the bench
echoes it), so it can check the promise every period: a realised error outside W_x (beyond a
small tolerance for the bench's floating point) is an actuator breach, counted and reported with
its instant and size. W_u is not checked: the controller never measures the plant input (the
actuator's output).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ContractMonitor"]

#: A realised error counts as a breach when |w_i| > W_x_i (1 + REL_TOL) + ABS_TOL.
REL_TOL = 1e-6
ABS_TOL = 1e-12


@dataclass
class ContractMonitor:
    A_m: np.ndarray
    B_m: np.ndarray
    W_x: np.ndarray
    checks: int = 0
    breaches: int = 0
    first_breach_k: int | None = None
    worst_ratio: float = 0.0
    events: list[str] = field(default_factory=list)

    def update(self, k: int, x_p: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> bool:
        """Check the step from instant k to k+1; returns True on a breach."""
        w = np.asarray(x_next) - self.A_m @ np.asarray(x_p) - self.B_m @ np.asarray(u)
        self.checks += 1
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(self.W_x > 0, np.abs(w) / self.W_x, np.where(np.abs(w) > ABS_TOL, np.inf, 0.0))
        self.worst_ratio = max(self.worst_ratio, float(np.max(ratio)))
        if np.any(np.abs(w) > self.W_x * (1 + REL_TOL) + ABS_TOL):
            self.breaches += 1
            if self.first_breach_k is None:
                self.first_breach_k = k
                self.events.append(f"actuator breach at k={k}: prediction error {np.round(w, 6).tolist()} "
                                   f"outside W_x {np.round(self.W_x, 6).tolist()}")
            return True
        return False

    def summary(self) -> dict:
        return {"checks": self.checks, "breaches": self.breaches, "first_breach_k": self.first_breach_k,
                "worst_ratio": self.worst_ratio}
