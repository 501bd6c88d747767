"""Error bounds through a switch between two contracts (groundwork for issue 9).

The prediction error is one linear response to the past command steps (error_sets, module
docstring): w_x(k) = sum_{t>=0} H_t Delta u(k-t), H_t = -Phi_c Abar_a^t G, and the plant-input
error u_p(kT_s) - K_a v(k) = sum_{t>=0} K_t Delta u(k-t), K_0 = D_a, K_t = -C_a Abar_a^t G.

Suppose contract i held before the switch instant k0 (|Delta u_j(k')| <= du_i_j for k' < k0) and
contract j holds from k0 on. At k = k0 + s (s >= 0 steps after the switch) the terms t <= s see
steps of contract j and the terms t > s steps of contract i, so, componentwise and exactly
(the worst case is the sign sequence of each component's impulse response, as for W_x),

    |w_x(k0 + s)| <= sum_{t<=s} |H_t| du_j + sum_{t>s} |H_t| du_i
                   = W_x(du_j) + R_s (du_i - du_j),       R_s = sum_{t>s} |H_t|,

and the same with K_t for W_u. For a switch to a smaller Delta U the excess over W_x(du_j) decays
with the impulse response's tail; for a switch to a larger one the bound is below W_x(du_j) from
the start. R_s is the declared total (error_gains, which includes the rigorous tail bound and the
round-off inflation) minus the exact partial sum, so the bound is never smaller than the true one.

:func:`switch_bounds` returns the bounds for s = 0 .. steps, and :meth:`SwitchBounds.dwell` the
first s after which they stay within a margin of contract j's W (they decrease monotonically in s
when du_i >= du_j). Nothing here crosses the wire yet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .error_sets import ROUNDOFF_INFLATION, check_request, error_gains, sampled_channels
from .errors import RequestError
from .model import ActuatorModel

__all__ = ["SwitchBounds", "switch_bounds"]


@dataclass(frozen=True, eq=False)
class SwitchBounds:
    """W_x[s], W_u[s]: half-widths at s = 0 .. steps samples after the switch; W_x_to, W_u_to:
    the target contract's steady W (the limit as s grows)."""

    du_from: np.ndarray
    du_to: np.ndarray
    W_x: np.ndarray          # (steps + 1, n_p)
    W_u: np.ndarray          # (steps + 1, m)
    W_x_to: np.ndarray
    W_u_to: np.ndarray

    def dwell(self, margin: float = 0.0) -> int | None:
        """The first s from which W_x[s'] <= (1 + margin) W_x_to and W_u[s'] <= (1 + margin) W_u_to
        for every s' >= s up to ``steps`` (None if that does not happen within ``steps``)."""
        if margin < 0:
            raise ValueError("margin must be >= 0")
        ok = (np.all(self.W_x <= (1 + margin) * self.W_x_to + 1e-300, axis=1)
              & np.all(self.W_u <= (1 + margin) * self.W_u_to + 1e-300, axis=1))
        bad = np.flatnonzero(~ok)
        s = 0 if bad.size == 0 else int(bad[-1]) + 1
        return s if s < len(ok) else None


def switch_bounds(act: ActuatorModel, A_p, B_p, ts, du_from, du_to, steps: int) -> SwitchBounds:
    """Bounds on w_x, w_u at s = 0 .. ``steps`` samples after switching from Delta U = du_from to
    Delta U = du_to (module docstring)."""
    A_p, B_p, ts, du_i = check_request(act, A_p, B_p, ts, du_from)
    du_j = check_request(act, A_p, B_p, ts, du_to)[3]
    if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= 100_000:
        raise RequestError(f"steps: expected an integer from 0 to 100000, got {steps!r}")
    g = error_gains(act, A_p, B_p, ts)
    ch = sampled_channels(act, A_p, B_p, ts)
    # impulse responses H_t = -Phi_c Abar^t G and K_t (K_0 = D_a, K_t = -C_a Abar^t G for t >= 1),
    # in the command's unit for W_u (rows over |k_j|), and their exact partial sums
    per_unit = 1.0 / np.abs(act.gain_diagonal)[:, None]
    X = ch.G.copy()                     # Abar^t G
    Px = np.zeros_like(g.Hx)
    Pu = np.zeros_like(g.Hu)
    Wx, Wu = [], []
    infl = 1.0 + ROUNDOFF_INFLATION
    for t in range(steps + 1):
        Px += np.abs(ch.Phi_c @ X)
        Pu += (np.abs(act.D) if t == 0 else np.abs(act.C @ X)) * per_unit
        # tails: the declared totals (never below the true ones) less the partial sums, the
        # partial sums deflated by the same round-off factor so that the tails stay upper bounds
        Rx = np.maximum(g.Hx - Px / infl, 0.0)
        Ru = np.maximum(g.Hu - Pu / infl, 0.0)
        Wx.append(np.minimum(Px * infl @ du_j + Rx @ du_i, g.Hx @ np.maximum(du_i, du_j)))
        Wu.append(np.minimum(Pu * infl @ du_j + Ru @ du_i, g.Hu @ np.maximum(du_i, du_j)))
        X = ch.Abar_a @ X
    return SwitchBounds(du_i, du_j, np.array(Wx), np.array(Wu), g.Hx @ du_j, g.Hu @ du_j)
