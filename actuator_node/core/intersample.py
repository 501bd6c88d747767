"""Inter-sample error bounds: what the actuator guarantees at every time t, not only at t = k T_s.

The paper's error sets (10)-(16) bound the one-step prediction error at the next sampling instant.
Between instants, for tau in [0, T_s] and the command u(k) = v(k) + Delta u(k) held (zero-order
hold), the reasoning of (11) gives, with delta x_a(k^+) = x_a(k T_s) - G u(k) (``error_sets``),

    x_p(k T_s + tau) = e^{A_p tau} x_p(k) + Gamma(tau) K_a u(k) + w_x(k, tau),   Gamma(tau) = int_0^tau e^{A_p s} ds B_p,

where the error state e(tau) = (w_x(k, tau), delta x_a(k T_s + tau)) is the free response of
A_e = [[A_p, B_p C_a], [0, A_a]] from (0, delta x_a(k^+)): w_x(k, tau) = Phi_c(tau) delta x_a(k^+),
Phi_c(tau) the integral (11) up to tau. With delta x_a(k^+) = -sum_{t>=0} Abar_a^t G Delta u(k-t),
the worst case over |Delta u| <= du_max at a fixed tau is the l1 norm of an impulse response:

    |w_x(k, tau)| <= sum_{t>=0} |Phi_c(tau) Abar_a^t G| du_max.

The plant input u_p = K_a u(k) + C_a delta x_a(tau) moves from near K_a v(k) towards K_a u(k); its
bound is against the segment between them, not against u(k) (which would cost the whole step):

    u_p(k T_s + tau) - K_a (v(k) + diag(lam(tau)) Delta u(k)) = (S(tau) - K_a diag(lam(tau))) Delta u(k) - r(tau),
    S(tau) = K_a - C_a e^{A_a tau} G (the step response),  r(tau) = sum_{t>=1} C_a e^{A_a tau} Abar_a^t G Delta u(k-t),

for any lam(tau) in [0, 1]^m; the bound takes lam_j = clip(S_jj / k_j, 0, 1) at the grid points and
linear in between (:func:`_step_term`). W_u^inter is the bound on this distance, in the command's
unit (divided by |k_j|), and the controller uses u_p in K_a (v + diag(lam) Delta u + W_u^inter) for
some lam in [0, 1]^m.

Declared per cell c of ``cells`` equal cells of [0, T_s], on a grid tau_i = i h of N >= 256 points
(h = T_s / N, each cell holding N / cells of them): with S_i the l1 sums at tau_i (each with its
rigorous tail, ``error_sets._l1_impulse_sums``), E_i = sum_t |e^{A_e tau_i} [0; I] Abar_a^t G| the
bound on |e(tau_i)| per unit du_max and D = e^{|A_e| h} - I (entrywise absolute value),

    W_x^inter[c] = max_{i in c} (S^x_i + (D E_i)_x) du_max,
    W_u^inter[c] = diag(1/|k_j|) max_{i in c} (step_i + S^r_i + |C_a| D_a E^r_i) du_max,

where step_i bounds |S(tau) - K_a diag(lam(tau))| over grid cell i, S^r_i = sum_{t>=1} |C_a e^{A_a tau_i}
Abar_a^t G|, E^r_i the same for e^{A_a tau_i} and D_a = e^{|A_a| h} - I. The margins cover the gaps:
for tau = tau_i + s, s in [0, h], e(tau) = e^{A_e s} e(tau_i) and |e^{A_e s} - I| <= sum_{k>=1} |A_e|^k
s^k / k! = e^{|A_e| s} - I <= D entrywise, so |e(tau) - e(tau_i)| <= D E_i du_max (the same for r with
A_a). Hence the declared bounds are never below the truth at any tau in the cell; they exceed the
grid maxima by about |A_e| h (below 1 % at N = 256 on the shipped cases) and the plant-input bound
by the step term's slope over h / 64. The bounds are linear in du_max per grid point, so the gains
are computed once per (A_p, B_p, T_s, cells) and each request is a max over N products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from .error_sets import (
    ROUNDOFF_INFLATION,
    _l1_impulse_sums,
    check_request,
    sampled_channels,
)
from .errors import RequestError
from .model import ActuatorModel

__all__ = ["IntersampleGains", "intersample_gains", "intersample_bounds", "INTERSAMPLE_GRID", "MAX_CELLS"]

#: Grid points per sampling period (at least) at which the l1 sums are evaluated (the gaps are
#: covered by D).
INTERSAMPLE_GRID = 256
#: Most cells of [0, T_s] a request may ask bounds for.
MAX_CELLS = 64


@dataclass(frozen=True, eq=False)
class IntersampleGains:
    """Per-grid-point gains: W_x^inter = max_i Gx[i] du_max, W_u^inter = max_i Gu[i] du_max."""

    Gx: np.ndarray      # (N, n_p, m)
    Gu: np.ndarray      # (N, m, m), command units
    horizon: int
    grid: int           # grid points N (cells x points per cell)
    cells: int


def intersample_gains(act: ActuatorModel, A_p, B_p, ts, cells: int = 1) -> IntersampleGains:
    """The gains of W_x^inter, W_u^inter for the plant channel (A_p, B_p) and T_s (module docstring),
    per cell of ``cells`` equal cells of [0, T_s] (each with at least INTERSAMPLE_GRID / cells grid
    points of its own).

    Raises :class:`~.errors.RequestError` for a bad channel or ``cells`` (and ActuatorTooSlow for a T_s the
    actuator's responses do not decay within, as for the error sets)."""
    A_p, B_p, ts, _ = check_request(act, A_p, B_p, ts, np.ones(act.m))
    if isinstance(cells, bool) or not isinstance(cells, (int, np.integer)) or not 1 <= int(cells) <= MAX_CELLS:
        raise RequestError(f"intersample: the number of cells must be an integer in 1 .. {MAX_CELLS}, got {cells!r}")
    cells = int(cells)
    sub = -(-INTERSAMPLE_GRID // cells)
    N = cells * sub
    n_p, n_a, m = A_p.shape[0], act.n, act.m
    ch = sampled_channels(act, A_p, B_p, ts)
    n_e = n_p + n_a
    A_e = np.zeros((n_e, n_e))
    A_e[:n_p, :n_p] = A_p
    A_e[:n_p, n_p:] = B_p @ act.C
    A_e[n_p:, n_p:] = act.A
    h = ts / N
    with np.errstate(all="ignore"):
        X = np.stack([expm(A_e * (i * h))[:, n_p:] for i in range(N)])     # e^{A_e tau_i} [0; I]
        D = expm(np.abs(A_e) * h) - np.eye(n_e)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(D))):
        raise RequestError("A_p, B_p or ts: the cascade's error dynamics overflow within one period")
    D = np.maximum(D, 0.0)
    # rows per grid point: the whole error state e (n_e rows, for S^x and E) and C_a delta x_a (m rows)
    Ls = [np.vstack([Xi, act.C @ Xi[n_p:]]) for Xi in X]
    AG = ch.Abar_a @ ch.G
    # sum_{t>=0} |L Abar^t G| = |L G| + sum_{t>=0} |L Abar^t (Abar G)|
    sums, T, _ = _l1_impulse_sums(Ls, ch.Abar_a, AG, ts)
    infl = 1.0 + ROUNDOFF_INFLATION
    per_unit = 1.0 / np.abs(act.gain_diagonal)[:, None]
    absC = np.abs(act.C)
    step = _step_term(act, ts, N)                          # (N, m, m)
    with np.errstate(all="ignore"):
        D_a = np.maximum(expm(np.abs(act.A) * h) - np.eye(n_a), 0.0)
    Gx, Gu = np.empty((N, n_p, m)), np.empty((N, m, m))
    for i, (L, S) in enumerate(zip(Ls, sums)):
        E = (S[:n_e] + np.abs(L[:n_e] @ ch.G)) * infl      # |e(tau_i)| per unit du_max (all t >= 0)
        Gx[i] = E[:n_p] + (D @ E)[:n_p] * infl
        # the plant input: the step term of Delta u(k) against the segment (_step_term), and the
        # rest r(tau) = C_a e^{A_a s} delta_r(tau_i) of the earlier steps (t >= 1), which moves by at
        # most |C_a| D_a |delta_r(tau_i)| within the cell
        rest = S[n_e:] + absC @ (D_a @ S[n_p:n_e]) * infl
        Gu[i] = (step[i] + rest) * per_unit * infl
    return IntersampleGains(Gx, Gu, T, N, cells)


def _step_term(act: ActuatorModel, ts: float, N: int, Q: int = 64) -> np.ndarray:
    """sup over cell i of |S(tau) - K_a diag(lam(tau))| (entrywise, per unit du_max), for the step
    response S(tau) = K_a - C_a e^{A_a tau} G of the newest step and lam(tau) linear in each cell
    between lam_i = clip(S_jj(tau_i) / k_j, 0, 1) at its ends: u_p(tau) - K_a (v + diag(lam) Delta u)
    = (S(tau) - K_a diag(lam)) Delta u(k) - r(tau). Evaluated at Q + 1 points per cell; between them
    f = S - K_a diag(lam) moves by at most (h/Q) sup |f'|, |f'| <= |C_a A_a e^{A_a tau_q}|
    e^{|A_a| h/Q} |G| + |K_a| |lam_{i+1} - lam_i| / h entrywise."""
    n_a, m = act.n, act.m
    k = act.gain_diagonal
    K_a = np.diag(k)
    d = ts / (N * Q)
    with np.errstate(all="ignore"):
        F = expm(act.A * d)
        grow = expm(np.abs(act.A) * d)
    X = np.empty((N * Q + 1, n_a, n_a))
    X[0] = np.eye(n_a)
    for j in range(N * Q):
        X[j + 1] = X[j] @ F
    S = K_a[None] - np.einsum("ia,jab,bk->jik", act.C, X, act.G)            # (NQ + 1, m, m)
    lam_end = np.clip(np.diagonal(S[::Q], axis1=1, axis2=2) / k, 0.0, 1.0)    # (N + 1, m)
    t = (np.arange(N * Q + 1) % Q) / Q
    cell = np.minimum(np.arange(N * Q + 1) // Q, N - 1)
    t[-1] = 1.0
    lam = lam_end[cell] + t[:, None] * (lam_end[cell + 1] - lam_end[cell])
    f = np.abs(S - K_a[None] * lam[:, None, :])                              # |S - K_a diag(lam)|
    CA = np.abs(np.einsum("ia,ab,jbc->jic", act.C, act.A, X))                 # |C_a A_a e^{A_a tau}|
    dS = np.einsum("jia,ab,bk->jik", CA, grow, np.abs(act.G))
    dlam = np.abs(lam_end[1:] - lam_end[:-1]) / (ts / N)                        # (N, m)
    out = np.empty((N, m, m))
    for i in range(N):
        q = slice(i * Q, (i + 1) * Q)
        slope = dS[q] + np.abs(k)[None, :, None] * np.eye(m)[None] * dlam[i][None, None, :]
        out[i] = np.max(f[q] + d * slope, axis=0)
        out[i] = np.maximum(out[i], f[(i + 1) * Q])
    return out


def intersample_bounds(g: IntersampleGains, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(W_x^inter, W_u^inter) for a validated du_max: one row of half-widths per cell (cells x n_p,
    cells x m), the max over the cell's grid points."""
    du = np.asarray(du, float)
    N, c = g.grid, g.cells
    wx, wu = g.Gx @ du, g.Gu @ du
    return wx.reshape(c, N // c, -1).max(axis=1), wu.reshape(c, N // c, -1).max(axis=1)
