"""The error sets W_x, W_u of Section III-A: what the actuator guarantees for a declared Delta U.

Between sampling instants the command u(k) is held (zero-order hold) and the plant sees the
actuator output u_p(t) instead of u(k). With the actuator state error relative to the equilibrium
of the current command, delta x_a = x_a - x_a^e(u(k)), x_a^e(u) = G u, G = -A_a^{-1} B_a, and the
actuator's dc gain K_a = C_a G + D_a, one has u_p - K_a u(k) = C_a x_a + D_a u(k) - (C_a G + D_a) u(k)
= C_a delta x_a, so the one-step prediction error of (6a) is

    w_x(k) = x_p(k+1) - A_m x_p(k) - B_m K_a u(k) = Phi_c delta x_a(k^+),
    Phi_c = int_0^T_s e^{A_p (T_s - tau)} B_p C_a e^{A_a tau} dtau                         (11)

and delta x_a(k^+) = Abar_a delta x_a((k-1)^+) - G Delta u(k). Unrolled (case-study.md, item 4):

    w_x(k) = sum_{t>=0} H_t Delta u(k-t),   H_0 = -Phi_s = -Phi_c G,
                                            H_t = Phi_c Abar_a^{t-1} (Bbar_a - G), t >= 1

(Phi_s is the step-input error of (10), with K_a in place of its I; Bbar_a - G = -Abar_a G.)
With |Delta u_j| <= du_max_j and the Delta u(k-t) free, the exact worst case of each component
is the l1 norm of the impulse response, attained by a sign sequence:

    W_x = {|w| <= sum_t |H_t| du_max}.

The plant input error at a sampling instant (case-study.md, item 5) is, with v(k) = u(k-1),

    u_p(k T_s) - K_a v(k) = sum_{t>=0} K_t Delta u(k-t),  K_0 = D_a,  K_t = -C_a Abar_a^t G,

(u_p(kT_s) = C_a x_a(kT_s) + D_a u(k) and x_a(kT_s) - G v(k) = Abar_a delta x_a((k-1)^+)), so
|u_p(kT_s) - K_a v(k)| <= sum_t |K_t| du_max. This is the paper's (15) with the input error
measured against the previous command, which is what the plant input really is at the instant the
new command is applied; with D_a != 0 the value just after the command update is taken.

**Dc gain.** The paper assumes unit dc gain, K_a = I. An actuator may declare a diagonal
K_a = diag(k_1, ..., k_m), every k_j nonzero (e.g. a pump commanded in volts whose output is a
flow); the controller then models the plant input as K_a u, i.e. uses B_p K_a in (5). Nothing
above changes: the impulse responses H_t, K_t are the same matrices, so W_x needs no change. W_u
is declared in the COMMAND's unit, the unit of v and of U: u_p(kT_s) lies in K_a (v(k) + W_u), i.e.

    W_u = {|w| <= diag(1/|k_j|) sum_t |K_t| du_max},

the plant-input error divided componentwise by |k_j|, which is exact for a diagonal K_a
((K_a^{-1} e)_j = e_j / k_j). With K_a = I this is the unit-gain W_u.

The infinite sums are truncated at a horizon T and a rigorous tail bound is added, so the
declared sets are never smaller than the true ones. The sums are blocked: Abar_a^t for a block of
t at a time, no Python loop over the horizon. An actuator whose responses would need more than
MAX_HORIZON terms at this T_s is refused at once, before any long computation, from a lower bound
on the horizon that needs only the spectral radius of Abar_a (:func:`predicted_horizons`). The
paper's (16a) form, M_s + M_c with M_c obtained by composing |Phi_c| with the state-wise bound
(13), is computed alongside for comparison; it is never smaller than the exact one (if instead
M_c is taken as the l1 norm of the map Delta u -> epsilon_c directly, M_s + M_c equals the exact
bound).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from .errors import RequestError, RequestShapeError, as_matrix, as_vector
from .model import ActuatorModel

__all__ = ["ErrorSets", "ErrorGains", "error_sets", "error_gains", "check_request", "sampled_channels",
           "error_sets_from_gains", "ActuatorTooSlow", "predicted_horizons"]

#: Truncation stops once the tail bound is below TAIL_REL_TOL times the smallest non-negligible
#: entry of the bound (and below TAIL_ABS_TOL absolutely, for entries that are exactly zero).
TAIL_REL_TOL = 1e-10
TAIL_ABS_TOL = 1e-14
#: Hard cap on the truncation horizon (an actuator that needs more is too slow for T_s).
MAX_HORIZON = 20_000
#: Spectral radius of Abar_a above which the actuator counts as too slow for T_s.
MAX_SPECTRAL_RADIUS = 1.0 - 1e-6
#: Relative inflation for floating-point round-off in the sums (a few hundred ulps).
ROUNDOFF_INFLATION = 1e-12
#: Most float64 entries one block of the blocked sums holds (powers, products and running sums):
#: bounds their memory (8 MiB) whatever the horizon and the dimensions.
BLOCK_ELEMS = 1 << 20


@dataclass(frozen=True, eq=False)
class ErrorSets:
    """The declared boxes W_x = {|w| <= W_x}, W_u = {|w| <= W_u} (half-widths), with diagnostics.

    Attributes
    ----------
    W_x, W_u : exact l1-norm bounds plus the tail bound (what the actuator declares).
    W_x_paper, W_u_paper : the paper's (16a)/(16b) forms, M_s + M_c = |Phi_s| + |Phi_c| M_delta.
    horizon : truncation horizon T of the impulse responses.
    tail_bound : the largest tail bound added to any entry.
    """

    du_max: np.ndarray
    ts: float
    W_x: np.ndarray
    W_u: np.ndarray
    W_x_paper: np.ndarray
    W_u_paper: np.ndarray
    horizon: int
    tail_bound: float


@dataclass(frozen=True, eq=False)
class SampledChannels:
    """Sampled quantities of the cascade over one period: Abar_a, Bbar_a, G, Phi_c, Phi_s."""

    Abar_a: np.ndarray
    Bbar_a: np.ndarray
    G: np.ndarray
    Phi_c: np.ndarray
    Phi_s: np.ndarray


def sampled_channels(act: ActuatorModel, A_p: np.ndarray, B_p: np.ndarray, ts: float) -> SampledChannels:
    """Abar_a = e^{A_a T_s}, Bbar_a, G and Phi_c of (11) by one augmented matrix exponential.

    Phi_c is the (x_p, x_a) block of e^{A_s T_s} for A_s = [[A_p, B_p C_a], [0, A_a]], the free
    response of (4) from (0, delta x_a), as the paper notes below (11).
    """
    n_p, n_a, m = A_p.shape[0], act.n, act.m
    A_s = np.zeros((n_p + n_a + m, n_p + n_a + m))
    A_s[:n_p, :n_p] = A_p
    A_s[:n_p, n_p : n_p + n_a] = B_p @ act.C
    A_s[n_p : n_p + n_a, n_p : n_p + n_a] = act.A
    A_s[n_p : n_p + n_a, n_p + n_a :] = act.B
    with np.errstate(all="ignore"):
        E = expm(A_s * ts)
    if not np.all(np.isfinite(E)):
        raise RequestError("A_p, B_p or ts: the matrix exponential of the cascade over one period overflows; "
                          "the plant channel or the sampling period is far too large")
    Phi_c = E[:n_p, n_p : n_p + n_a]
    Abar = E[n_p : n_p + n_a, n_p : n_p + n_a]
    Bbar = E[n_p : n_p + n_a, n_p + n_a :]
    G = act.G
    return SampledChannels(Abar, Bbar, G, Phi_c, Phi_c @ G)


class ActuatorTooSlow(RequestError):
    """The error impulse responses do not decay within :data:`MAX_HORIZON` sampling periods at this
    T_s: no error set is declared. The message names ``ts`` (what the controller can change) and
    quotes no property of the private dynamics (no spectral radius, no time constant)."""


def _too_slow(ts: float | None) -> ActuatorTooSlow:
    limit = f"{MAX_HORIZON} sampling periods"
    if ts is not None:
        limit += f", {MAX_HORIZON * ts:.6g} s at ts = {ts:g} s"
    return ActuatorTooSlow(f"ts: the actuator is too slow for this sampling period; use a longer T_s "
                           f"(its error sets must converge within {limit})")


def _log_ratio_ceil(c: float, rho: float) -> int:
    """Smallest integer T >= 1 with rho^T <= c (0 <= rho < 1, c > 0), rounded down by a hair so that
    it stays a lower bound despite round-off in the logarithms."""
    if c >= 1.0 or rho == 0.0:
        return 1
    return max(1, math.ceil(math.log(c) / math.log(rho) - 1e-3))


def predicted_horizons(rho: float, lr: np.ndarray, n: int) -> tuple[int, int]:
    """Lower bounds (b_min, T_min) on the block length b and the horizon T that :func:`_l1_impulse_sums`
    will find, from the spectral radius rho of Abar alone (microseconds, no loop over t).

    rho(Abar)^t <= |Abar^t|_2 <= |Abar^t|_F =: f_t for every t. The block length needs f_b <= 1/2,
    hence rho^b <= 1/2. The truncation stops at T when, entrywise, s_ij K f_T <= max(REL total_ij, ABS)
    with s_ij = |L_i|_2 |R^j|_2 (``lr``); since total_ij <= s_ij sum_t f_t <= s_ij K and K >= f_0 =
    sqrt(n), this needs rho^T <= f_T <= max(REL, ABS / (s_ij sqrt n)) for every entry with s_ij > 0.
    So a T_min above MAX_HORIZON proves that the truncated sum would not converge in time either.
    """
    b_min = _log_ratio_ceil(0.5, rho)
    s = lr[lr > 0] * math.sqrt(n)
    if s.size == 0:
        return b_min, 1
    c = float(np.min(np.maximum(TAIL_REL_TOL, TAIL_ABS_TOL / s)))
    return b_min, _log_ratio_ceil(c, rho)


def _times(P: np.ndarray, M: np.ndarray) -> np.ndarray:
    """P[s] @ M for every s of a (B, n, n) stack, as one (B n x n) @ (n x n) matrix product."""
    B, n, _ = P.shape
    return (P.reshape(B * n, n) @ M).reshape(B, n, n)


def _powers(Abar: np.ndarray, B: int) -> np.ndarray:
    """Abar^0 ... Abar^{B-1} as a (B, n, n) stack, by repeated squaring: P[k:2k] = P[:k] Abar^k."""
    n = Abar.shape[0]
    P = np.empty((B, n, n))
    P[0] = np.eye(n)
    k, Ak = 1, Abar
    while k < B:
        c = min(k, B - k)
        P[k : k + c] = _times(P[:c], Ak)
        k += c
        if k < B:
            Ak = Ak @ Ak
    return P


def _power_blocks(Abar: np.ndarray, first: int, cap: int):
    """Consecutive blocks (t0, P) with P[s] = Abar^{t0+s}, from t0 = 0 on, each computed at once.

    The first block has ``first`` terms (:func:`_powers`); every later one is the base block times
    Abar^{t0} (X_{t+b} = Abar^b X_t, one matrix product), and the base doubles up to ``cap`` terms
    so that a horizon far above the prediction still takes only a few blocks.
    """
    base = _powers(Abar, max(1, min(first, cap)))
    t0, Z = 0, None   # Z = Abar^{t0}
    while True:
        yield t0, (base if Z is None else _times(base, Z))
        L = len(base)
        step = base[-1] @ Abar      # Abar^L
        Z = step if Z is None else step @ Z
        t0 += L
        if 2 * L <= cap:
            base = np.concatenate([base, _times(base, step)])


def _l1_impulse_sums(Ls: list[np.ndarray], Abar: np.ndarray, R: np.ndarray, ts: float | None = None):
    """sum_{t>=0} |L Abar^t R| (elementwise) for each L in ``Ls``, truncated at a common T, plus
    a rigorous tail bound. Returns ([sum + tail per L], T, [tail per L]).

    The tail after T terms is bounded by |[L Abar^t R]_ij| <= |L_i|_2 |R^j|_2 |Abar^t|_F and the
    sub-multiplicativity of the Frobenius norm: sum_{t>=T} |Abar^t|_F <= |Abar^T|_F K with
    K = (sum_{r<b} |Abar^r|_F) / (1 - |Abar^b|_F) for the first block length b >= 1 with
    |Abar^b|_F <= 1/2 (it exists because Abar is Schur stable). The Frobenius norm bounds the
    spectral one, without an SVD. T is the first T >= 1 at which the tail bound of every entry is
    at most max(TAIL_REL_TOL * sum, TAIL_ABS_TOL).

    No Python loop runs over t: Abar^t for a whole block of t is one stack (:func:`_power_blocks`),
    the block's terms are one matrix product |W vec(Abar^t)| with W = (L (x) R^T) arranged so
    that [L Abar^t R]_ij = sum_ab L_ia [Abar^t]_ab R_bj, their running sums are a cumsum, and the
    stopping test is evaluated for every t of the block at once. The first block is sized from the
    :func:`predicted_horizons`, which also refuse an actuator that is too slow for ``ts`` before
    anything long runs (:class:`ActuatorTooSlow`).
    """
    n = Abar.shape[0]
    Lall = np.vstack(Ls)
    p, r = Lall.shape[0], R.shape[1]
    lr = np.linalg.norm(Lall, axis=1)[:, None] * np.linalg.norm(R, axis=0)[None, :]
    rho = float(np.max(np.abs(np.linalg.eigvals(Abar))))
    if not rho < MAX_SPECTRAL_RADIUS:
        raise _too_slow(ts)
    b_min, T_min = predicted_horizons(rho, lr, n)
    if b_min > MAX_HORIZON or T_min > MAX_HORIZON:
        raise _too_slow(ts)
    cap = max(16, BLOCK_ELEMS // (n * n + n * r + 4 * p * r))

    # the block length b and K (the old per-step loop: S_b += f_r for r < b, q = f_b <= 1/2)
    S_b = 0.0
    for t0, P in _power_blocks(Abar, 2 * b_min + 16, cap):
        f = np.sqrt(np.sum(P.reshape(len(P), n * n) ** 2, axis=1))   # |Abar^t|_F
        t = t0 + np.arange(len(f))
        hit = np.flatnonzero((f <= 0.5) & (t >= 1) & (t <= MAX_HORIZON))
        if hit.size:
            s = int(hit[0])
            S_b += float(np.sum(f[:s]))
            q = float(f[s])
            break
        S_b += float(np.sum(f))
        if t0 + len(f) > MAX_HORIZON:
            raise _too_slow(ts)
    K = S_b / (1.0 - q)
    scale = (lr * K).reshape(p * r, 1)

    # [L Abar^t R]_ij = sum_ab L_ia [Abar^t]_ab R_bj: one product W vec(Abar^t) for all t of a block
    W = np.einsum("ia,bj->ijab", Lall, R).reshape(p * r, n * n)
    # the truncated sums: candidate horizon T = t0 + s sums the terms t < T and has tail scale f_T
    prev = np.zeros((p * r, 1))
    for t0, P in _power_blocks(Abar, max(32, T_min + T_min // 4 + 8), cap):
        flat = P.reshape(len(P), n * n)
        f = np.sqrt(np.sum(flat * flat, axis=1))
        Y = np.abs(W @ flat.T)                      # (p r, B): |L Abar^t R| for the block's t
        sums = np.cumsum(Y, axis=1)
        sums[:, 1:] = sums[:, :-1]
        sums[:, 0] = 0.0
        sums += prev                                # sum_{t' < t0+s} of the terms
        tails = scale * f[None, :]
        t = t0 + np.arange(len(f))
        done = np.all(tails <= np.maximum(TAIL_REL_TOL * sums, TAIL_ABS_TOL), axis=0)
        hit = np.flatnonzero(done & (t >= 1) & (t <= MAX_HORIZON))
        if hit.size:
            s = int(hit[0])
            T, total, tail = t0 + s, sums[:, s].reshape(p, r), tails[:, s].reshape(p, r)
            break
        prev = sums[:, -1:] + Y[:, -1:]
        if t0 + len(f) > MAX_HORIZON:
            raise _too_slow(ts)
    cuts = np.cumsum([0] + [L.shape[0] for L in Ls])
    out = [(total + tail)[i:j] for i, j in zip(cuts[:-1], cuts[1:])]
    tails = [tail[i:j] for i, j in zip(cuts[:-1], cuts[1:])]
    return out, T, tails


@dataclass(frozen=True, eq=False)
class ErrorGains:
    """Per-unit-Delta-u gains of one plant channel and T_s: W_x = Hx du_max, W_u = Hu du_max.

    The error sets are linear in du_max (they are l1 norms of impulse responses), so an actuator
    service computes these once per (A_p, B_p, T_s) and answers each Delta U with a product.
    """

    Hx: np.ndarray
    Hu: np.ndarray
    Hx_paper: np.ndarray
    Hu_paper: np.ndarray
    horizon: int
    tail_x: np.ndarray
    tail_u: np.ndarray


def error_gains(act: ActuatorModel, A_p: np.ndarray, B_p: np.ndarray, ts: float) -> ErrorGains:
    """The gain matrices of (16a)-(16b), exact and paper form, for validated arrays.

    With a declared dc gain K_a = diag(k) the W_u rows are divided by |k_j| (the command's unit,
    see the module docstring); W_x is the same as for unit gain.

    Raises
    ------
    ActuatorTooSlow
        (a :class:`~.errors.RequestError` naming ``ts``) if the responses do not decay within
        MAX_HORIZON sampling periods; refused before the sums run.
    RequestError
        if the cascade's matrix exponential over one period overflows.
    """
    ch = sampled_channels(act, A_p, B_p, float(ts))
    AG = ch.Abar_a @ ch.G
    # With AG = Abar_a G (so Bbar_a - G = -AG):
    #   W_x: |H_0| + sum_{t>=1} |Phi_c Abar^{t-1} AG| = |Phi_s| + sum_{t>=0} |Phi_c Abar^t AG|
    #   W_u: |K_0| + sum_{t>=1} |C_a Abar^t G|       = |D_a|   + sum_{t>=0} |C_a Abar^t AG|
    #   paper (13): M_delta = sum_{t>=1} |Abar^t G| (l_inf gains of (12)); (14): M_c = |Phi_c| M_delta
    (Sx, Su, Md), T, (tail_x, tail_u, _) = _l1_impulse_sums([ch.Phi_c, act.C, np.eye(act.n)], ch.Abar_a, AG,
                                                           float(ts))
    infl = 1.0 + ROUNDOFF_INFLATION
    # (15) in the command's unit: row j of the plant-input error over |k_j| (1 for unit gain)
    per_unit = 1.0 / np.abs(act.gain_diagonal)[:, None]
    return ErrorGains(
        Hx=(np.abs(ch.Phi_s) + Sx) * infl,
        Hu=(np.abs(act.D) + Su) * per_unit * infl,
        Hx_paper=(np.abs(ch.Phi_s) + np.abs(ch.Phi_c) @ Md) * infl,
        Hu_paper=(np.abs(act.D) + np.abs(act.C) @ Md) * per_unit * infl,
        horizon=T,
        tail_x=tail_x,
        tail_u=tail_u * per_unit,
    )


def check_request(act: ActuatorModel, A_p, B_p, ts, du_max):
    """Validate an error-set request; returns float arrays (A_p, B_p, ts, du_max)."""
    A_p = as_matrix(A_p, "A_p")
    n_p = A_p.shape[0]
    if A_p.shape != (n_p, n_p):
        raise RequestShapeError(f"A_p: must be square, got {A_p.shape[0]}x{A_p.shape[1]}")
    B_p = as_matrix(B_p, "B_p", (n_p, act.m))
    if isinstance(ts, bool) or not isinstance(ts, (int, float, np.floating)) or not np.isfinite(ts):
        raise RequestError(f"ts: must be a finite number, got {ts!r}")
    if ts <= 0:
        raise RequestError(f"ts: must be > 0 seconds, got {ts:g}")
    du = as_vector(du_max, "du_max", act.m)
    if np.any(du <= 0):
        raise RequestError(f"du_max: every entry must be > 0, got {du.tolist()}")
    return A_p, B_p, float(ts), du


def error_sets(act: ActuatorModel, A_p, B_p, ts, du_max, gains: ErrorGains | None = None) -> ErrorSets:
    """W_x, W_u for Delta U = {|Delta u_j| <= du_max_j}, sampling period ``ts``, plant channel (A_p, B_p).

    Parameters
    ----------
    act : the private actuator model (3).
    A_p, B_p : the plant's continuous-time state and input matrices of (1a) (n_p x n_p, n_p x m).
    ts : sampling period T_s > 0 in seconds.
    du_max : one bound per command, > 0, in the command's unit (radians for an angle command).
        W_x is in plant-state units; W_u is in the command's unit, also for a declared dc gain.
    gains : precomputed :func:`error_gains` for this (A_p, B_p, ts), if the caller caches them.

    Raises
    ------
    RequestShapeError, RequestError
        naming the offending argument, for wrong shapes, non-finite or non-positive values;
        :class:`ActuatorTooSlow` (naming ``ts``) when the actuator is too slow for ``ts``.
    """
    A_p, B_p, ts, du = check_request(act, A_p, B_p, ts, du_max)
    g = error_gains(act, A_p, B_p, ts) if gains is None else gains
    return error_sets_from_gains(g, du, ts)


def error_sets_from_gains(g: ErrorGains, du: np.ndarray, ts: float) -> ErrorSets:
    """(16a)-(16b) for a validated du_max (> 0, one per input) from precomputed gains."""
    return ErrorSets(
        du_max=du,
        ts=ts,
        W_x=g.Hx @ du,
        W_u=g.Hu @ du,
        W_x_paper=g.Hx_paper @ du,
        W_u_paper=g.Hu_paper @ du,
        horizon=g.horizon,
        tail_bound=float(max(np.max(g.tail_x @ du), np.max(g.tail_u @ du))),
    )
