"""Disclosure control: what the actuator's answers give away about its private model, and less of it.

The actuator never sends its model, but its answers determine much of it: W_x and W_u are l1 norms
of impulse responses of (A_a, B_a, C_a) through the controller's own plant channel, so a receiver
who knows the model's structure (second order, unit gain) can fit omega_n and zeta from a single
exact reply (to about 1e-15 relative in the vehicle case; ``make bench``, section disclosure). Two
options reduce that, each at a price in reachable setpoints that ``make bench`` measures:

* **Outward rounding** to ``round_digits`` significant digits. Every declared error bound (W_x,
  W_u, the tail bound) is rounded UP, so the declared sets still contain the true ones and the
  guarantee of Theorem 1 stands (a larger W only tightens (18)-(19)). U_a is rounded INWARD
  (u_min up, u_max down): a smaller range the actuator surely achieves. The paper's looser
  W_x_paper is left out (it is a comparison figure, and a second function of the model), and the
  truncation horizon (a function of the decay rate) is rounded up to a power of two. The dc gain is
  declared as it is: the controller models the plant with it, and a rounded gain would be an
  undeclared steady error (the paper's epsilon_r) that no bound on Delta u covers.
* **A menu**: the only (T_s, Delta U) pairs answered, published in the declaration. A receiver
  then has as many equations as menu entries, whatever it asks; without a menu it can ask for any
  T_s and fit from as many replies as it likes, and even the refusals leak (the T_s at which "too
  slow" starts bounds the decay rate). Off-menu requests are refused with BAD_VALUE and a text
  that quotes the request only.

Neither option changes a contract's meaning; both are part of the fingerprint of a persisted
contract (a restart with other settings does not resume one computed under the old ones).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from decimal import Decimal

import numpy as np

from .errors import SettingError

__all__ = ["Disclosure", "round_up", "round_down", "MENU_REL_TOL"]

#: A request matches a menu entry when its T_s and every Delta u_max agree to this relative tolerance.
MENU_REL_TOL = 1e-9
MAX_DIGITS = 15


def round_up(x: float, digits: int) -> float:
    """The smallest float >= x written with ``digits`` significant decimal digits (x if 0).

    The candidate n * 10^e is parsed from its decimal text (so 0.018 is the float nearest to
    0.018), and stepped until it is >= x and its predecessor is not."""
    if x == 0 or not math.isfinite(x):
        return x
    d = Decimal(x)                      # exact: log10 rounds up just below a power of ten
    e = d.adjusted() - digits + 1
    n = math.ceil(d.scaleb(-e))

    def val(k: int) -> float:
        return float(f"{k}e{e}")

    while val(n) < x:
        n += 1
    while val(n - 1) >= x:
        n -= 1
    return val(n)


def round_down(x: float, digits: int) -> float:
    """The largest number <= x with ``digits`` significant decimal digits."""
    return -round_up(-x, digits)


@dataclass(frozen=True)
class Disclosure:
    """The actuator's disclosure settings: ``round_digits`` (None: exact answers) and ``menu``
    (None: any request; else a tuple of (ts, du_max tuple))."""

    round_digits: int | None = None
    menu: tuple[tuple[float, tuple[float, ...]], ...] | None = None

    def __post_init__(self):
        d = self.round_digits
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or not 1 <= d <= MAX_DIGITS):
            raise SettingError(f"--round-digits: expected an integer from 1 to {MAX_DIGITS}, got {d!r}")

    @property
    def active(self) -> bool:
        return self.round_digits is not None or self.menu is not None

    def settings(self) -> dict:
        """What goes into a persisted contract's fingerprint."""
        return {"round_digits": self.round_digits,
                "menu": None if self.menu is None else [[ts, list(du)] for ts, du in self.menu]}

    def declared_range(self, u_min: np.ndarray, u_max: np.ndarray) -> tuple[list[float], list[float]]:
        """U_a as declared: rounded inward (a subset of the true range), or as it is."""
        lo, hi = [float(v) for v in u_min], [float(v) for v in u_max]
        d = self.round_digits
        if d is None:
            return lo, hi
        lo_r, hi_r = [round_up(v, d) for v in lo], [round_down(v, d) for v in hi]
        for j, (a, b) in enumerate(zip(lo_r, hi_r)):
            if not a < b:
                raise SettingError(f"--round-digits {d}: rounding U_a inward empties input {j} "
                                  f"([{lo[j]:g}, {hi[j]:g}]); use more digits")
        return lo_r, hi_r

    def match(self, ts: float, du: list[float]) -> bool:
        """Whether (ts, du) is on the menu (always True without a menu)."""
        if self.menu is None:
            return True

        def close(a, b):
            return abs(a - b) <= MENU_REL_TOL * max(abs(a), abs(b))

        return any(close(ts, t) and len(d) == len(du) and all(map(close, du, d)) for t, d in self.menu)

    def bounds(self, values: list[float]) -> list[float]:
        """Error-set half-widths as declared: rounded up, or as they are."""
        d = self.round_digits
        return values if d is None else [round_up(v, d) for v in values]

    def rows(self, rows: list[list[float]]) -> list[list[float]]:
        """:meth:`bounds` of every row (one row per inter-sample cell, or per step after a switch)."""
        return rows if self.round_digits is None else [self.bounds(r) for r in rows]

    def horizon(self, T: int) -> int:
        """The truncation horizon as declared: the next power of two when rounding."""
        return T if self.round_digits is None or T <= 1 else 1 << (T - 1).bit_length()
