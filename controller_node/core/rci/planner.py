"""Which robust control invariant set: the exact maximal C where it fits, an inner approximation
beyond (issue: set computation that scales). Every returned set is certified.

* ``"exact"``: :func:`.exact.maximal_rci`, the backward fixed point of Section III-B, within an
  :class:`RCIBudget` (facets, rows, time, memory);
* ``"implicit"``: :func:`.tube.implicit_rci`, a certified RCI inner approximation in lifted form
  C = {x : exists z, A_x x + A_z z <= b} that needs no projection;
* ``"auto"`` (default): exact where the problem's size lets it finish (``AUTO_EXACT_MAX_DIM``)
  within its share of the budget, implicit otherwise or when the exact one exceeds its budget.
  The choice and the reason are reported (``RCIResult.method``, ``RCIResult.note``).

Theorem 1 needs only that C is RCI for the declared W and inside the constraints, so any
certified RCI set keeps the guarantee; an inner approximation only reaches fewer setpoints.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

from ..constraints import ConstraintSet
from .exact import maximal_rci
from .result import BudgetExceeded, RCIBudget, RCIMethod, RCIResult
from .tube import implicit_rci

log = logging.getLogger(__name__)

__all__ = ["compute_rci", "RCIPlanner", "EXACT_SHARE"]

#: share of a contract's time budget that ``"auto"`` gives the exact set before the fallback
EXACT_SHARE = 0.4
#: ``"auto"`` tries the exact set only up to this dimension of the lifted (x, Delta u) space: the
#: projection's redundancy removal is one qhull call per step in that space, which no clock can
#: interrupt, and measured in 7-9 dimensions with m >= 2 it takes 3-180 s (benchmarks/bench_rci.py)
AUTO_EXACT_MAX_DIM = {1: 7}       # m = 1: n + 1 <= 7
AUTO_EXACT_MAX_DIM_MIMO = 6       # m >= 2: n + m <= 6


def exact_fits(cs: ConstraintSet) -> bool:
    """Whether ``"auto"`` tries the exact set for this problem size (see AUTO_EXACT_MAX_DIM)."""
    n, m = cs.model.n, cs.model.m
    return n + m <= AUTO_EXACT_MAX_DIM.get(m, AUTO_EXACT_MAX_DIM_MIMO)


def compute_rci(cs: ConstraintSet, method: RCIMethod | str = RCIMethod.AUTO, Q=None, R=None, budget: RCIBudget | None = None,
                progress: bool = True) -> RCIResult:
    """C for the constraints and error sets in ``cs`` by ``method`` (see the module docstring).

    ``Q``, ``R`` (diagonals or matrices over (x, Delta u)) are the MPC weights; the implicit method
    uses their LQR gain. Raises the RCI errors of :mod:`.result` (``Unbounded``,
    ``NotCertified``, ``BudgetExceeded`` when even the fallback does not fit)."""
    return RCIPlanner(method, Q, R, budget or RCIBudget(), progress)(cs)


class RCIPlanner:
    """C for every round of one negotiation within one time budget (``[controller]
    rci_max_seconds``, default 10 s per contract, the issue's target).

    ``"auto"`` gives the exact set at most :data:`EXACT_SHARE` of the budget; once it has exceeded
    its budget in a round, later rounds of the same negotiation go straight to the implicit inner
    approximation (a smaller Delta U rarely makes the exact set simpler, and each failed try costs
    its whole share). A round that starts with no time left raises :class:`BudgetExceeded`.
    """

    def __init__(self, method: RCIMethod | str, Q, R, budget: RCIBudget, progress: bool = True,
                 policy_search: bool = True):
        #: False: the implicit set with the MPC weights' gain only (the benchmarks' baseline)
        self.policy_search = policy_search
        self.method = RCIMethod.parse(method)
        self.Q, self.R, self.budget, self.progress = Q, R, budget, progress
        self._t0 = time.perf_counter()
        self.fell_back: str | None = None

    def remaining(self) -> float:
        return self.budget.max_seconds - (time.perf_counter() - self._t0)

    def __call__(self, cs: ConstraintSet) -> RCIResult:
        left = self.remaining()
        if left <= 0:
            raise BudgetExceeded(f"the negotiation used its whole time budget of {self.budget.max_seconds:g} s "
                                 "(controller.rci_max_seconds)", "max_seconds", self.budget.max_seconds,
                                 self.budget.max_seconds)
        method = self.method
        if method is RCIMethod.AUTO and not self.fell_back and not exact_fits(cs):
            n, m = cs.model.n, cs.model.m
            limit = AUTO_EXACT_MAX_DIM.get(m, AUTO_EXACT_MAX_DIM_MIMO)
            self.fell_back = (f"exact C not tried: (x, Delta u) has {n + m} dimensions, above the {limit} "
                              "up to which its projection stays within budget; using the implicit inner "
                              "approximation (set controller.rci_method = \"exact\" to try it anyway)")
            log.info("%s", self.fell_back)
        if method is RCIMethod.AUTO and self.fell_back:
            method = RCIMethod.IMPLICIT
        if method is RCIMethod.AUTO:
            share = replace(self.budget, max_seconds=min(left, EXACT_SHARE * self.budget.max_seconds))
            try:
                return maximal_rci(cs, progress=self.progress, budget=share)
            except BudgetExceeded as exc:
                self.fell_back = f"exact C exceeds its budget ({exc}); using the implicit inner approximation"
                log.info("%s", self.fell_back)
                method = RCIMethod.IMPLICIT
        left = self.remaining()
        if method is RCIMethod.EXACT:
            return maximal_rci(cs, progress=self.progress, budget=replace(self.budget, max_seconds=max(left, 1e-3)))
        if self.Q is None or self.R is None:
            raise ValueError("the implicit RCI set needs the MPC weights Q and R (its LQR gain)")
        res = implicit_rci(cs, self.Q, self.R, budget=replace(self.budget, max_seconds=max(left, 1e-3)),
                           progress=self.progress, policy_search=self.policy_search)
        why = self.fell_back or "implicit inner approximation requested"
        return replace(res, note=f"{why}; {res.note}" if res.note else why)
