"""What every set of :mod:`controller_node.core.sets` shares: the tolerance policy, the errors,
the work limits, and the interface that the explicit :class:`~.polytope.Polytope` and the lifted
:class:`~.lifted.LiftedSet` both implement (:class:`ConvexSet`).

Tolerance policy (one place, used everywhere in the set code):

* rows are normalised to unit Euclidean norm on construction, so every slack below is a
  distance in the state space's units;
* ``ABS_TOL`` (1e-9): a point is in P if ``A x <= b + ABS_TOL``; P is a subset of Q if
  ``h_P(a_i) <= b_i + ABS_TOL`` for every row of Q;
* ``EMPTY_TOL`` (1e-9): P counts as empty when its Chebyshev radius is at most this; a set that is
  not full-dimensional is therefore "empty", as in the paper ("no full-dimensional RCI set");
* ``DUP_TOL`` (1e-10): two normalised rows closer than this are one row (the smaller b is kept);
* ``ZERO_TOL`` (1e-12): a row whose normal is shorter than this is a constant constraint
  (dropped if 0 <= b, otherwise the set is empty);
* ``HINT_MIN_SLACK`` (1e-7): a caller's interior point is given to qhull only if every row has at
  least this slack (else the Chebyshev centre is computed).

Work limits: :class:`WorkLimits` bounds the rows a Fourier-Motzkin step may produce (checked as
positives x negatives before any array is built), the bytes of a work array, the wall time
(checked between steps and inside long loops) and the rows the LP fallback may take. Exceeding one
raises :class:`LimitExceeded`, which names the limit and the numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["ABS_TOL", "EMPTY_TOL", "DUP_TOL", "ZERO_TOL", "HINT_MIN_SLACK", "RADIUS_CAP", "PolytopeError",
           "UnboundedError", "LimitExceeded", "WorkLimits", "NO_LIMITS", "ConvexSet"]

ABS_TOL = 1e-9
EMPTY_TOL = 1e-9
DUP_TOL = 1e-10
ZERO_TOL = 1e-12
#: cap on the Chebyshev radius LP, so that unbounded sets still give an interior point.
RADIUS_CAP = 1e9
#: an interior hint is used only if its slack (distance to the nearest row) exceeds this.
HINT_MIN_SLACK = 1e-7
#: default cap on the rows of the LP-per-row fallback (about 1.6 ms per row).
LP_FALLBACK_ROWS = 5_000
#: largest temporary array the pre-filters and checks build at once (they work in chunks).
CHUNK_BYTES = 32 * 1024**2


class PolytopeError(ValueError):
    """An operation does not apply to this set (unbounded where boundedness is needed, shapes)."""


class UnboundedError(PolytopeError):
    """A set is unbounded in a direction that must be bounded (a support function is infinite)."""

    code = "UNBOUNDED"


class LimitExceeded(PolytopeError):
    """A set operation would exceed a :class:`WorkLimits` entry; ``limit`` names it (``"max_rows"``,
    ``"max_bytes"``, ``"max_seconds"``, ``"max_lp_rows"``), ``value`` and ``bound`` give the numbers."""

    code = "LIMIT_EXCEEDED"

    def __init__(self, limit: str, value: float, bound: float, what: str):
        self.limit, self.value, self.bound, self.what = limit, value, bound, what
        unit = {"max_bytes": " bytes", "max_seconds": " s"}.get(limit, "")
        fmt = (lambda v: f"{v:.3g}") if limit == "max_seconds" else (lambda v: f"{int(v):,}")
        super().__init__(f"{what}: {fmt(value)}{unit} exceeds {limit} = {fmt(bound)}{unit}")


@dataclass(frozen=True)
class WorkLimits:
    """Bounds on the work of a set computation (``None``: no bound); see the module docstring.

    ``start`` is a :func:`time.perf_counter` value; ``max_seconds`` counts from it.
    """

    max_rows: int | None = None
    max_bytes: int | None = None
    max_seconds: float | None = None
    start: float = 0.0
    max_lp_rows: int = LP_FALLBACK_ROWS

    def check_rows(self, rows: int, what: str) -> None:
        if self.max_rows is not None and rows > self.max_rows:
            raise LimitExceeded("max_rows", rows, self.max_rows, what)

    def check_bytes(self, nbytes: int, what: str) -> None:
        if self.max_bytes is not None and nbytes > self.max_bytes:
            raise LimitExceeded("max_bytes", nbytes, self.max_bytes, what)

    def check_time(self, what: str) -> None:
        if self.max_seconds is not None:
            elapsed = time.perf_counter() - self.start
            if elapsed > self.max_seconds:
                raise LimitExceeded("max_seconds", elapsed, self.max_seconds, what)

    def chunk(self, row_bytes: int) -> int:
        """Rows per chunk so that one chunk of ``row_bytes`` per row stays within the limits."""
        cap = CHUNK_BYTES if self.max_bytes is None else min(CHUNK_BYTES, self.max_bytes)
        return max(1, int(cap // max(1, row_bytes)))


#: no limits except the LP fallback's row cap (the default for the plain set algebra).
NO_LIMITS = WorkLimits()


@runtime_checkable
class ConvexSet(Protocol):
    """The interface of a robust control invariant set C, whatever its representation: the
    explicit polytope {x : A x <= b} (:class:`~.polytope.Polytope`) or the projection of a
    polytope in (x, z) that is never computed (:class:`~.lifted.LiftedSet`). Code that only
    needs C asks it these questions, never which class it is."""

    @property
    def dim(self) -> int:
        """The dimension of x."""

    @property
    def n_rows(self) -> int:
        """Rows of the representation (facets of a reduced polytope, lifted rows otherwise)."""

    @property
    def is_lifted(self) -> bool:
        """Whether C carries lifted variables z (then the MPC carries them too)."""

    def is_empty(self) -> bool:
        """No interior (as the tolerance policy defines it)."""

    def contains(self, x, tol: float = ABS_TOL) -> bool:
        """x in C up to ``tol``."""

    def support(self, d) -> np.ndarray:
        """h_C(d) = max over C of d'x, for every row of d."""

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The smallest box containing C."""

    def max_along(self, direction, x0=None) -> float:
        """The largest s >= 0 with x0 + s * direction in C (x0 default 0): an equilibrium range."""

    def lifted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_x, A_z, b) of C = {x : exists z, A_x x + A_z z <= b} (no z columns if explicit)."""
