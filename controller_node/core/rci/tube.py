"""A certified robust control invariant inner approximation of C that needs no projection: the
tube construction (its parts: :mod:`.tube_sets`, :mod:`.tube_horizon`, :mod:`.tube_prune`,
:mod:`.tube_certificate`; the MPC over it: :mod:`controller_node.core.mpc.tube_mpc`).

The exact maximal RCI set of Section III-B (:func:`.exact.maximal_rci`) eliminates the inputs by
Fourier-Motzkin at every backward step; the facet count, not n, drives its cost, and it stops
beyond n = n_p + m ~ 5-6 or for m >= 2 at realistic sampling (sets-notes.md). This module gives
the fallback: an RCI set that is kept *implicit*, as the projection onto x of a polytope in (x, z)
that is never projected,

    C = {x : exists z, A_x x + A_z z <= b}                                         (LiftedSet)

Membership, "C non-empty", the reachable equilibria and the MPC (18) are LPs / a QP in (x, z).

Construction chosen: constraint tightening (Chisci, Rossiter, Zappa, "Systems with persistent
disturbances: predictive control with restricted constraints", Automatica 37(7), 2001; the tube
view: Mayne, Seron, Rakovic, Automatica 41(2), 2005). With the LQR gain of the incremental model
(:func:`controller_node.core.model.lqr`, Delta u = F x, F = -K_lqr, Phi = A + B F Schur) and

    Delta u_j = F s_j + c_j,  s_{j+1} = Phi s_j + B c_j,  s_0 = x,  z = (c_0, ..., c_{N_t-1}),

the true state is x_j = s_j + e_j with e_j in E_j = (+)_{i<j} Phi^i B_w W_x. Writing K of (17)
as G x + H Delta u <= g and M = G + H F, the constraints at step j are tightened by the support of
E_j (closed form for the box W_x),

    M s_j + H c_j <= g - sigma_j,   sigma_j = sum_{i<j} |M Phi^i B_w| h_w,              (T_j)

and the nominal state after N_t steps must lie in the terminal set

    S = {s : M Phi^k (s - xbar) <= g - G xbar - sigma_{N_t+k},  k = 0, 1, ...}         (S)

(the maximal output admissible set of the tail c_j = c_inf = -F xbar, Gilbert and Tan, IEEE TAC
36(9), 1991, with the disturbance tightening of Kolmanovsky and Gilbert, Math. Probl. Eng. 4,
1998). xbar is an equilibrium of (17a) (A xbar = xbar); the origin when it has room, otherwise the
equilibrium with the most room (one LP). S is finitely determined: the blocks k = 0..t* are
stacked until block t*+1 is strictly redundant (one small LP per candidate row, in s only), which
by the Kolmanovsky-Gilbert argument (S_{t+1} = S_0 n Pre(S_t)) gives S exactly. No projection is
ever computed. The feasible set of (T_0..T_{N_t-1}, S) is RCI by construction: the shifted
z' = (c_1, ..., c_{N_t-1}, c_inf) is feasible at A x + B Delta u_0 + B_w w for every w in W_x
(sigma_{j+1} = sigma_j + |M Phi^j B_w| h_w).

Choice of N_t (:func:`.tube_horizon.choose_horizon`). Let F_N be the projection onto x (F_N c F_{N+1}: append
c_N = c_inf) and R_N the set of x from which the nominal prediction meets T_0..T_{N-1} alone, with
no terminal set (R_{N+1} c R_N). Every point of F_inf = U_N F_N meets every T_j, so

    F_N c F_inf c R_N    for every N,

and h_{R_N}(d) - h_{F_N}(d) bounds what any longer horizon can add along d. The search tries
N = 1, 2, 4, .., MAX_HORIZON until this gap is below ``GROWTH_TOL`` of the width along every test
direction (the axes and RANDOM_DIRECTIONS_MIN or more fixed random directions, both signs; on the
vehicle and the 4+2 cascade of issue 7 it closed exactly, to 0, where F_N stopped growing), then bisects
for the smallest N whose F_N is within GROWTH_TOL of that one (R_N converges slowly along unstable
modes, F_N often much sooner) and adds ``PATIENCE`` steps for the directions not tested. If the
gap is still open at MAX_HORIZON, the same bisection against F_MAX_HORIZON (note "still
growing" unless it stops PATIENCE steps before). The support LPs are solved in sparse form
(states as variables: O(N) per interior-point iteration) by PIQP; a probe stops at the first
direction that fails, so the whole search costs 100-400 LPs instead of the 4n LPs per N of a
step-by-step growth test. The choice is a heuristic; the certificate checks the set built.

Redundant lifted rows (:func:`.tube_prune.prune`, at most ``PRUNE_SECONDS``) are found by LPs over windows
of the prediction: the rows of steps j-w..j+w in (s_{j-w}, c_{j-w}..c_{j+w}) with s_{j-w} free
(a relaxation: n + (2w+1) m variables instead of n + N_t m), then, time permitting, by LPs over
the whole set; a row goes only when the multiplier bound of its LP (valid whatever the LP's
accuracy) is below its bound by ``RED_TOL``. Rows not examined in time stay (always sound).

Why this one: it needs only matrix products and small LPs whose number grows linearly with N_t,
and its lifted form is exactly what the MPC carries as decision variables. The alternatives of
sets-notes.md were not taken: Rakovic and Baric's parameterized RCI sets (IEEE TAC 55(7), 2010)
approximate the *minimal* RPI end (a fixed-complexity set by one LP) rather than the maximal set;
the closed-form implicit sets of Anevlavis, Liu, Ozay and Tabuada (IEEE TAC 2022) lift with an
eventually periodic open-loop input and no disturbance feedback, so a persistent W has to be
absorbed without a stabilising gain. It is an inner approximation: the disturbance response is
that of one gain F (searched: :mod:`.tube_gain`) or of F with LP corrections over L steps
(:mod:`.tube_response`), and the tail is c_inf; the benchmark (benchmarks/bench_implicit.py) measures what it
loses against the exact C where that is computable.

The iteration sees W_x enlarged by ``W_INFLATION`` (:mod:`.result`) (relative; sets-notes.md pitfall 1),
and strictly redundant rows are found with a margin ``RED_TOL``; the certificate
(:func:`.tube_certificate.certify_implicit`) uses the declared W_x and nothing of the construction but the policy.

Measured (benchmarks/bench_implicit.py, one run): on the vehicle contracts and on 20 random
systems with n = 3..6 where the exact C is computable, the implicit set keeps the reachable
equilibrium range (worst 0.998 of it) and 0.985-1.00 of the exact volume; it accepts contracts up
to 0.73-0.90 of the largest W_x (the vehicle: Delta u_max up to 1.77 deg against 1.97 deg),
because the LQR gain's minimal RPI set must fit the constraints. It costs more than the exact set
where that one is easy (0.04-0.2 s against 0.003 s on the vehicle) and keeps going where that one
stops: on the random cascades of benchmarks/bench_pipeline.py (n = 3..8, m = 1..3, Delta u_max =
0.05 per input; N_t 27-60, up to 1,644 lifted rows and 180 z, peak traced allocations <= 32 MB)
0.2-2.1 s, median 0.9 s, where the previous step-by-step growth test with LP-per-row pruning took
up to 123 s (the 4+2 cascade of issue 7: 19.8 s, now 0.9 s), with sets at least as large (the
same or a longer N_t; equal supports along 100 random directions or larger).

LPs: DAQP (a dual active-set solver, also the default QP backend of the tube MPC) solves
these small dense LPs 30-80 times faster than ``scipy.optimize.linprog`` (measured here: 0.02 ms
against 1.3 ms on a 30 x 5 LP, 1.7 ms against 40 ms on 600 x 60) with the same optimum to
1e-14; HiGHS is the fallback whenever DAQP does not report an optimum. The certificate's bound on
|(x, z)| needs no LP where the rows come in opposite pairs (symmetric constraints) and one LP
otherwise (:mod:`controller_node.core.sets.lp`); its LPs for rows that are not rows of the set
are solved over windows of the prediction first.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np

from ..constraints import ConstraintSet
from ..sets.base import EMPTY_TOL, UnboundedError
from ..sets.lifted import LiftedSet, TubePolicy
from ..sets.lp import LPFailed
from .result import CERT_TOL, NotCertified, RCIBudget, RCIMethod, RCIResult, SolverFailed, Unbounded
from .tube_certificate import certify_implicit
from .tube_gain import GainChoice, search_gain
from .tube_response import Response, best_response
from .tube_horizon import choose_horizon
from .tube_prune import PRUNE_SECONDS, PRUNE_SHARE, prune
from .tube_sets import Clock, extend, make_tube

__all__ = ["implicit_rci", "GAIN_SHARE", "HORIZON_SHARE", "RESPONSE_SHARE"]

#: share of the budget the choice of the tube's gain may use (:func:`.tube_gain.search_gain`)
GAIN_SHARE = 0.3
#: the horizon search ends by this share of the budget (with the largest N_t but one built: every N_t gives a
#: certified set), leaving the rest to the pruning and the certificate
HORIZON_SHARE = 0.45
#: the disturbance-response LP (only where no gain has room) ends by this share of the budget
RESPONSE_SHARE = 0.35

log = logging.getLogger(__name__)


def implicit_rci(
    cs: ConstraintSet,
    Q,
    R,
    horizon: int | None = None,
    budget: RCIBudget | None = None,
    progress: bool = True,
    *,
    prune_seconds: float | None = None,
    policy_search: bool = True,
) -> RCIResult:
    """A certified RCI inner approximation of C as a lifted polytope (constraint tightening).

    ``Q``, ``R`` (vectors = diagonals, or matrices) give the LQR gain of the incremental model that
    absorbs the disturbance. ``horizon`` fixes N_t; None chooses it: the smallest N at which the
    nominal set F_N and its outer bound R_N (the tightened constraints alone, F_N c F_inf c R_N)
    agree to ``GROWTH_TOL`` of the width along the test directions, at most ``MAX_HORIZON``
    (:func:`.tube_horizon.choose_horizon`). ``prune_seconds`` (default ``PRUNE_SECONDS``, at most
    ``PRUNE_SHARE`` of the time left; 0: no pruning) bounds the removal of redundant lifted rows
    (:func:`.tube_prune.prune`); rows not examined in time are kept. Returns an :class:`RCIResult` with
    ``method="implicit"``, ``C`` a :class:`LiftedSet` (with its :class:`TubePolicy`),
    ``iterations`` = N_t, ``history`` = lifted rows per N_t tried, ``margin`` from
    :func:`certify_implicit`. ``empty=True`` means that this *inner approximation* is empty (the
    tube of the LQR gain cannot absorb W_x); the exact maximal C may still be non-empty.

    Raises :class:`BudgetExceeded` (with the numbers) when ``budget`` is exceeded,
    :class:`Unbounded` when K does not bound (x, Delta u), :class:`NotCertified` if the
    certificate fails (a bug: the set is RCI by construction).
    """
    budget = RCIBudget() if budget is None else budget
    clock = Clock(budget)
    mdl = cs.model
    Qm = np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
    Rm = np.diag(np.asarray(R, float)) if np.ndim(R) == 1 else np.asarray(R, float)
    if horizon is not None and (isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1):
        raise ValueError(f"horizon must be a positive integer or None, got {horizon!r}")
    if prune_seconds is not None and not prune_seconds >= 0:
        raise ValueError(f"prune_seconds must be >= 0 or None, got {prune_seconds!r}")
    try:
        choice = search_gain(cs, Qm, Rm, clock.t0 + GAIN_SHARE * budget.max_seconds, clock.lp,
                             search=policy_search)
        if choice.blocking is None and choice.rel_room > 0:
            return _construct(cs, choice, clock, horizon, prune_seconds, progress)
        if not policy_search:
            return _no_certificate(cs, clock, choice, progress)
        # no gain has room: the disturbance response by LP (corrections T on the MPC gain's tube)
        resp = best_response(cs, choice.F_mpc, clock.t0 + RESPONSE_SHARE * budget.max_seconds)
        if resp is None or not resp.rel_room > EMPTY_TOL:
            why = (f"{choice.blocking.text()} (the disturbance-response LP gave no answer in time)" if resp is None
                   else f"with the best disturbance response of {resp.L} steps (LP, {resp.seconds:.2f} s), "
                        f"{resp.blocking.text()}")
            return _no_certificate(cs, clock, choice if resp is None else replace(choice, blocking=resp.blocking),
                                   progress, why)
        return _construct(cs, choice, clock, horizon, prune_seconds, progress, resp)
    except LPFailed as exc:
        raise SolverFailed(f"implicit RCI set: {exc}") from exc
    except UnboundedError as exc:
        if isinstance(exc, Unbounded):
            raise
        raise Unbounded(f"implicit RCI set: {exc}") from exc


def _no_certificate(cs: ConstraintSet, clock: Clock, choice: GainChoice, progress: bool,
                    detail: str | None = None) -> RCIResult:
    """The empty inner approximation: no gain of the search gives the tube room. Not a proof that C
    is empty (``RCIResult.proven_empty`` is False); the note names the blocking row and by how much."""
    why = detail or (choice.blocking.text() if choice.blocking is not None else "no gain of the family has room")
    tried = (f"{choice.tried} gain(s) scored" if not choice.searched or choice.tried == 1 else
             f"{choice.tried} gains scored, the best {choice.label}")
    note = (f"no certificate found (implicit tube; {tried}): {why}; the exact maximal C may still be "
            f"non-empty")
    if progress:
        log.info("implicit RCI set: %s", note)
    return RCIResult(C=LiftedSet.empty(cs.model.n), empty=True, iterations=0, converged=True, margin=-np.inf,
                     seconds=clock.elapsed, history=(), method=RCIMethod.IMPLICIT, note=note, lps=clock.lp.n,
                     blocking=choice.blocking)


def _construct(cs: ConstraintSet, choice: GainChoice, clock: Clock, horizon: int | None, prune_seconds: float | None,
               progress: bool, resp: Response | None = None) -> RCIResult:
    """:func:`implicit_rci` for the chosen gain (its docstring); LP failures and unbounded LPs raise
    the sets' errors, which it turns into RCI errors."""
    mdl = cs.model
    n = mdl.n
    F = choice.F if resp is None else choice.F_mpc
    budget = clock.budget
    tb = make_tube(cs, F, clock, None, choice.sigma) if resp is None else make_tube(cs, F, clock, resp.T)
    if isinstance(tb, str):
        return _no_certificate(cs, clock, choice, progress, tb)

    def grow(i):
        extend(tb, i, mdl.B, mdl.B_w)

    N, stalled, history, nominal = choose_horizon(tb, cs, grow, clock, horizon, progress,
                                                  clock.t0 + HORIZON_SHARE * budget.max_seconds, tb.L)
    t_search = clock.elapsed
    blocks = nominal.blocks
    A_all, b_all = nominal.dense()
    clock.check_time(f"N_t = {N}")
    left = budget.max_seconds - clock.elapsed
    p_s = PRUNE_SECONDS if prune_seconds is None else float(prune_seconds)
    keep, pst = prune(tb, N, blocks, A_all, b_all, time.perf_counter() + min(p_s, PRUNE_SHARE * max(left, 0.0)))
    w_gain = None
    if tb.T is not None:      # z' = shift(z) + w_gain w: the corrections T_j of the first L <= N_t steps
        w_gain = np.zeros((N * mdl.m, tb.T.shape[2]))
        w_gain[: tb.L * mdl.m] = tb.T.reshape(tb.L * mdl.m, -1)
    policy = TubePolicy(_frozen(F), N, _frozen(-F @ tb.x_bar), _frozen(tb.x_bar), len(blocks), A_all.shape[0],
                        None if w_gain is None else _frozen(w_gain))
    C = LiftedSet.from_rows(A_all[keep, :n], A_all[keep, n:], b_all[keep], policy)
    clock.check_time("before the certificate")
    cert = certify_implicit(cs, C, _clock=clock)
    seconds = clock.elapsed
    lps = clock.lp.n + pst.window_lps + pst.full_lps + pst.box_lps + cert.lps
    if resp is not None:
        gain = (f"the MPC weights' LQR gain and disturbance corrections over {resp.L} steps from an LP (no gain "
                f"of {choice.tried} scored has room; LP relative room {resp.rel_room:.3g}, {resp.seconds:.2f} s)")
    elif choice.searched:
        gain = (f"{choice.label} (the MPC weights' gain leaves no room; {choice.tried} gains scored, relative room "
                f"{choice.rel_room:.3g})")
    else:
        gain = "the LQR gain"
    note = (f"tube (Chisci-Rossiter-Zappa) with {gain}: N_t = {N}"
            f"{' (the horizon search reached its time share: the largest N_t but one built)' if nominal.truncated else ''}"
            f"{' (still growing at MAX_HORIZON)' if stalled and horizon is None and not nominal.truncated else ''} "
            f"({len(history)} horizons tried, {t_search:.2f} s), "
            f"{len(blocks)} terminal blocks, {C.n_rows} of {A_all.shape[0]} lifted rows kept "
            f"({pst.window_lps} window + {pst.full_lps} full LPs, {pst.seconds:.2f} s"
            f"{'' if pst.complete else ', time up: the rows not examined are kept'}), "
            f"xbar {'= 0' if not np.any(tb.x_bar) else np.array2string(tb.x_bar, precision=4)}, "
            f"room {tb.room:.3g}; certificate: {cert.lps} LPs, {cert.matched} rows matched, "
            f"{cert.seconds:.2f} s")
    res = RCIResult(C=C, empty=C.is_empty(), iterations=N, converged=True, margin=cert.margin,
                    seconds=seconds, history=tuple(history), method=RCIMethod.IMPLICIT, note=note, lps=lps)
    if progress:
        log.info("implicit RCI set: N_t = %d, %d lifted rows (%d z), certified margin %.3g, %.1f ms",
                 N, C.n_rows, C.n_lifted, cert.margin, 1e3 * seconds)
    if cert.margin < -CERT_TOL:
        raise NotCertified(f"the implicit RCI set is not robustly invariant for the declared W "
                           f"(margin {cert.margin:.3g} at {cert.worst}); it is RCI by construction, "
                           f"so this is a bug, please report it")
    return res


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a
