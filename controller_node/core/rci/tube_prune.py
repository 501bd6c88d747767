"""Removal of redundant lifted rows of the tube set (:mod:`.tube`'s docstring): LPs over windows of
the prediction first, then over the whole set, within a time budget; a row goes only when a
multiplier bound proves it strictly redundant, and the rows not examined in time stay.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..sets.lp import PairBox, WarmLP, box_one_lp, box_pairs, dual_bound, normalise_rows
from .tube_sets import RED_TOL, Tube

__all__ = ["prune", "window", "PruneStats", "PRUNE_WINDOWS", "PRUNE_SECONDS", "PRUNE_SHARE"]

#: half-widths (steps) of the windows of the cheap redundancy tests, tried in turn (see _prune)
PRUNE_WINDOWS = (4, 8)
#: default wall time for removing redundant rows (window LPs, then LPs over the whole set); the
#: rows not examined in time are kept (always sound). At most PRUNE_SHARE of the time left.
PRUNE_SECONDS = 0.5
PRUNE_SHARE = 0.25


def window(tb: Tube, N: int, blocks, a: int, e: int, total: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows (unit norm) of T_a..T_e, and of S when e = N-1, in the variables (s_a, c_a..c_e) with
    s_a free: a relaxation of the lifted set (the rows of the other steps are dropped and s_a
    need not be reachable from an x). Returns (A, b, pos), pos[i] = the window row of lifted row
    i (-1 if not in the window)."""
    m, r = tb.m, tb.M.shape[0]
    L = e - a + 1
    rows_A, rows_b, idx = [], [], []
    for k in range(a, e + 1):
        Az = np.zeros((r, L * m))
        for l in range(a, k):
            Az[:, (l - a) * m:(l - a + 1) * m] = tb.MPhiB[k - 1 - l]
        Az[:, (k - a) * m:(k - a + 1) * m] = tb.H
        rows_A.append(np.hstack([tb.MPhi[k - a], Az]))
        rows_b.append(tb.g - tb.sigma[k])
        idx.append(k * r + np.arange(r))
    if e == N - 1:
        row = N * r
        for kk, rows in blocks:
            Az = np.zeros((len(rows), L * m))
            for l in range(a, N):
                Az[:, (l - a) * m:(l - a + 1) * m] = tb.MPhiB[kk + N - 1 - l][rows]
            rows_A.append(np.hstack([tb.MPhi[kk + N - a][rows], Az]))
            rows_b.append((tb.g_bar - tb.sigma[N + kk])[rows] + tb.MPhi[kk][rows] @ tb.x_bar)
            idx.append(row + np.arange(len(rows)))
            row += len(rows)
    A, b, _ = normalise_rows(np.vstack(rows_A), np.concatenate(rows_b))
    pos = np.full(total, -1)
    pos[np.concatenate(idx)] = np.arange(A.shape[0])
    return np.ascontiguousarray(A), b, pos


@dataclass
class PruneStats:
    """What :func:`prune` did: rows examined, LPs by kind, whether it finished, its time."""

    examined: int = 0
    window_lps: int = 0
    full_lps: int = 0
    box_lps: int = 0
    complete: bool = True
    seconds: float = 0.0


def prune(tb: Tube, N: int, blocks, A: np.ndarray, b: np.ndarray, deadline: float) -> tuple[np.ndarray, PruneStats]:
    """Mask of lifted rows to keep: a row goes when its maximum over a relaxation of the set is
    below its bound by RED_TOL (it is then strictly redundant in the set itself, and strictly
    redundant rows can be dropped together: none of them touches the set).

    1. Windows: for the row of step j, the rows of steps j-w .. j+w (and S if that reaches N-1)
       in (s_{j-w}, c_{j-w} .. c_{j+w}) with s_{j-w} free (:func:`window`), w = PRUNE_WINDOWS in
       turn: LPs in n + (2w+1) m variables instead of n + N_t m.
    2. The rows left, likeliest redundant first (smallest window excess): one LP each over the
       rows still kept.
    Stops at ``deadline`` (perf_counter); the rows not examined by then stay (always sound)."""
    t0 = time.perf_counter()
    st_ = PruneStats()
    total, r = A.shape[0], tb.M.shape[0]
    keep = np.ones(total, bool)
    excess = np.full(total, np.inf)
    step = np.r_[np.repeat(np.arange(N), r), np.full(total - N * r, N)]
    examined = np.zeros(total, bool)
    boxes: dict[int, PairBox | None] = {}
    for w in PRUNE_WINDOWS:
        if w >= N:
            break
        for j in range(N + 1):
            idx = np.flatnonzero(keep & (step == j))
            if idx.size == 0:
                continue
            a, e = (max(0, j - w), min(N - 1, j + w)) if j < N else (max(0, N - w), N - 1)
            Aw, bw, pos = window(tb, N, blocks, a, e, total)
            # the windows away from the end differ in b only: one pseudo-inverse per length
            if e < N - 1:
                if e - a not in boxes:
                    boxes[e - a] = PairBox.make(Aw)
                pb = boxes[e - a]
            else:
                pb = PairBox.make(Aw)
            if pb is not None:
                ymax = pb.ymax(bw)
            else:
                ymax = box_one_lp(Aw, bw)
                st_.box_lps += 1
            if ymax is None:
                continue             # no bound on the window: its rows stay
            lp = WarmLP(Aw, bw)
            for i in idx:
                if time.perf_counter() > deadline:
                    st_.complete, st_.examined = False, int(examined.sum())
                    st_.seconds = time.perf_counter() - t0
                    return keep, st_
                k = pos[i]
                st, v, mu = lp.max(Aw[k])
                st_.window_lps += 1
                if st == 0:
                    excess[i] = min(excess[i], v - bw[k])
                    if v <= bw[k] - RED_TOL and dual_bound(Aw, bw, Aw[k], mu, ymax) <= bw[k] - RED_TOL:
                        keep[i] = False
                        examined[i] = True
    cand = np.flatnonzero(keep)
    cand = cand[np.argsort(excess[cand], kind="stable")]
    ymax = None
    if cand.size and time.perf_counter() < deadline:
        ymax = box_pairs(A, b)
        if ymax is None:
            ymax = box_one_lp(A, b)
            st_.box_lps += 1
    if ymax is not None:
        # over all rows (strictly redundant rows of the whole set can go together), on one
        # workspace so that every LP starts from the previous one's working set
        lp = WarmLP(A, b)
        for i in cand:
            if time.perf_counter() > deadline:
                st_.complete = False
                break
            st, v, mu = lp.max(A[i])
            st_.full_lps += 1
            examined[i] = True
            if st == 0 and v <= b[i] - RED_TOL and dual_bound(A, b, A[i], mu, ymax) <= b[i] - RED_TOL:
                keep[i] = False
    elif cand.size:
        st_.complete = False
    st_.examined = int(examined.sum())
    st_.seconds = time.perf_counter() - t0
    return keep, st_
