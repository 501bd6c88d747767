"""The kinds of design a controller runs for a case: one question, one place ("is this design
robust?", "does it hold the constraints between samples?") instead of string tests."""

from __future__ import annotations

import enum

__all__ = ["DesignKind", "INTERSAMPLE_GRID"]

#: cells of [0, T_s] the intersample design asks the actuator's bounds for (its grid is the
#: fewest of them, from 10 on, that keeps the interpolation margin within 1 % of each limit)
INTERSAMPLE_GRID = 40


class DesignKind(enum.StrEnum):
    """A design of ``controller-node run --designs`` (and the ``design`` of a run record)."""

    ROBUST = "robust"
    """The paper's: C robustly invariant for the declared W_x, W_u (Section III-B)."""
    NOMINAL = "nominal"
    """The comparison without the contract: the error sets are asked for but not used (W = {0})."""
    ROBUST_INTERSAMPLE = "robust-intersample"
    """The robust design with the constraints at every t, not only at the sampling instants."""
    SWITCHING = "switching"
    """Two robust contracts of one actuator, switched during the loop (docs/math.md)."""

    @property
    def robust(self) -> bool:
        """Whether C is built for the declared error sets (every kind but the nominal one)."""
        return self is not DesignKind.NOMINAL

    @property
    def intersample(self) -> int | None:
        """The cells per period the actuator is asked for (None: constraints at the instants only)."""
        return INTERSAMPLE_GRID if self is DesignKind.ROBUST_INTERSAMPLE else None

    @property
    def one_contract(self) -> bool:
        """Whether the design holds one contract (the switching design holds two)."""
        return self is not DesignKind.SWITCHING

    @classmethod
    def parse_list(cls, text: str, flag: str = "--designs") -> list["DesignKind"]:
        """The kinds of a comma-separated list (``robust,nominal``), in the order given; ValueError
        naming the flag and the kinds there are."""
        names = [d.strip() for d in text.split(",") if d.strip()]
        try:
            kinds = [cls(n) for n in names]
        except ValueError:
            raise ValueError(f"{flag}: expected {', '.join(k.value for k in cls)} (comma-separated), "
                             f"got {text!r}") from None
        if not kinds:
            raise ValueError(f"{flag}: expected {', '.join(k.value for k in cls)} (comma-separated), got {text!r}")
        return kinds
