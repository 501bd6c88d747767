"""What every RCI method returns and raises: :class:`RCIResult`, the :class:`RCIBudget` of one
computation, the error family (each error carries its ``code``; no caller reads a message), and
the tolerances that both methods and their certificates share.

Floating point never reaches the exact fixed point (sets-notes.md, pitfall 1): the iterations see
W_x enlarged by ``W_INFLATION`` (relative), and a set is certified against the declared,
un-enlarged W, with a worst slack ``margin`` that must not be below ``-CERT_TOL``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from ..sets.base import ConvexSet, PolytopeError, UnboundedError, WorkLimits

__all__ = ["RCIMethod", "RCIResult", "RCIBudget", "RCIError", "NotConverged", "NotCertified", "Unbounded",
           "BudgetExceeded", "SolverFailed", "CONV_TOL", "W_INFLATION", "CERT_TOL"]

#: Stop when every support function of C_i along the rows of C_{i+1} exceeds b by at most this.
CONV_TOL = 1e-9
#: W_x is enlarged by this relative amount during the iterations only (never in a certificate).
W_INFLATION = 1e-6
#: A certified margin below -CERT_TOL (round-off level) means "not invariant".
CERT_TOL = 1e-10


class RCIMethod(enum.StrEnum):
    """How C was computed (``rci_method`` in the case file and in ``summary.json``)."""

    AUTO = "auto"
    """Exact where it fits its share of the budget, the tube inner approximation otherwise."""
    EXACT = "exact"
    """The maximal RCI set, the backward fixed point of Section III-B (an explicit polytope)."""
    IMPLICIT = "implicit"
    """A certified RCI inner approximation in lifted form (a :class:`LiftedSet`)."""

    @classmethod
    def parse(cls, value) -> "RCIMethod":
        """The method named ``value`` (a member or its string); ValueError listing the names."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"rci method must be one of {', '.join(m.value for m in cls)}, got {value!r}") from None


class RCIError(PolytopeError):
    """The RCI computation cannot give a certified set; ``code`` says why (no message parsing)."""

    code = "RCI_ERROR"


class NotConverged(RCIError):
    """The backward iteration did not reach its fixed point within ``max_iter``."""

    code = "NOT_CONVERGED"


class NotCertified(RCIError):
    """A set was computed but its robust invariance margin is below ``-CERT_TOL``."""

    code = "NOT_CERTIFIED"


class Unbounded(RCIError, UnboundedError):
    """The constraints do not bound C (neither directly nor through the dynamics)."""

    code = "UNBOUNDED"


class SolverFailed(RCIError):
    """An LP of the construction was solved by neither DAQP nor HiGHS."""

    code = "LP_FAILED"


class BudgetExceeded(RCIError):
    """The computation would exceed its :class:`RCIBudget` (facets, rows, time or memory).

    ``limit`` names the :class:`RCIBudget` field, ``value`` and ``bound`` give the numbers."""

    code = "BUDGET_EXCEEDED"

    def __init__(self, message: str, limit: str = "", value: float = np.nan, bound: float = np.nan):
        super().__init__(message)
        self.limit, self.value, self.bound = limit, value, bound


@dataclass(frozen=True)
class RCIBudget:
    """Limits of one RCI computation; exceeding one raises :class:`BudgetExceeded` (the automatic
    method then falls back to an inner approximation)."""

    max_facets: int = 2000         # facets of any iterate C_i
    max_rows: int = 200_000        # rows of an intermediate set before redundancy removal
    max_seconds: float = 10.0      # wall time of the whole computation
    max_bytes: int = 2 * 1024**3   # largest single work array
    max_lp_rows: int = 5_000       # rows the LP-per-row fallback (where qhull fails) may take

    def limits(self, start: float) -> WorkLimits:
        """The set-level limits of a computation that started at ``start`` (perf_counter)."""
        return WorkLimits(self.max_rows, self.max_bytes, self.max_seconds, start, self.max_lp_rows)


@dataclass(frozen=True, eq=False)
class RCIResult:
    """Outcome of an RCI method: C (a :class:`~..sets.base.ConvexSet`: an explicit polytope for the
    exact method, a lifted set for the implicit one), how it was found and its certificate."""

    C: ConvexSet
    empty: bool
    iterations: int
    converged: bool
    margin: float          # certified robust invariance margin for the declared W (>= -CERT_TOL)
    seconds: float
    history: tuple[int, ...] = field(default=())  # facets (exact) or lifted rows (implicit) per step
    method: RCIMethod = RCIMethod.EXACT
    note: str = ""         # e.g. why the automatic choice fell back
    lps: int = 0           # LPs solved (exact: the Chebyshev LPs for interior points)
    #: why an empty inner approximation is empty (implicit method: a
    #: :class:`~.tube_gain.Blocking`, the row its best policy could not fit and by how much)
    blocking: object | None = None

    @property
    def proven_empty(self) -> bool:
        """C is empty and that is proven: the exact maximal set is empty (up to the documented
        tolerances). An empty *inner approximation* proves nothing about C ("no certificate found")."""
        return self.empty and self.method is RCIMethod.EXACT

    @property
    def certified(self) -> bool:
        return (not self.empty) and self.converged and self.margin >= -CERT_TOL
