"""The QP and LP back ends the MPC and the set code share: DAQP (a dual active-set solver) and
PIQP (an interior-point solver), their status names, their tolerances, and one PIQP set-up.

A solve is acted on only when its status is optimal (``DAQP_EXIT_OPTIMAL``, ``PIQP_SOLVED``);
both solvers skip a vector of the wrong length in ``update`` with at most a message on stderr,
so every caller checks the shapes itself.
"""

from __future__ import annotations

import enum

import piqp

__all__ = ["QPSolver", "DAQP_STATUS", "PIQP_STATUS", "DAQP_INF", "DAQP_PRIMAL_TOL", "PIQP_EPS_ABS", "PIQP_EPS_REL",
           "piqp_dense"]


class QPSolver(enum.StrEnum):
    """The MPC's QP back end (``[controller] mpc_solver`` in the case file)."""

    DAQP = "daqp"
    """Dual active set, its workspace set up once, each solve warm-started (the default)."""
    PIQP = "piqp"
    """Interior point, dense, its preconditioner reused between solves."""

    @classmethod
    def parse(cls, value) -> "QPSolver":
        """The solver named ``value`` (a member or its string); ValueError listing the names."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"solver must be one of {', '.join(repr(s.value) for s in cls)}, got {value!r}") from None


#: DAQP's exit flags by name
DAQP_STATUS = {
    1: "DAQP_EXIT_OPTIMAL",
    2: "DAQP_EXIT_SOFT_OPTIMAL",
    4: "DAQP_EXIT_OPTIMAL_INEXACT",
    -1: "DAQP_EXIT_INFEASIBLE",
    -2: "DAQP_EXIT_CYCLE",
    -3: "DAQP_EXIT_UNBOUNDED",
    -4: "DAQP_EXIT_ITERLIMIT",
    -5: "DAQP_EXIT_NONCONVEX",
    -6: "DAQP_EXIT_OVERDETERMINED_INITIAL",
    -7: "DAQP_EXIT_TIMELIMIT",
    -8: "DAQP_EXIT_UNSUPPORTED",
}
#: PIQP's statuses by name
PIQP_STATUS = {getattr(piqp, n): n for n in dir(piqp) if n.startswith("PIQP_")}
#: "no bound" for DAQP (its DAQP_INF)
DAQP_INF = 1e30
#: DAQP's feasibility tolerance (its default 1e-6 is coarse next to a Delta u_max of a few 1e-3)
DAQP_PRIMAL_TOL = 1e-9
#: PIQP's stopping tolerances (absolute, relative): tighter than its defaults (1e-8 / 1e-9), at
#: which Delta u_0 was off by up to 7e-6 from the exact optimum on a 2-input case (the objective
#: by 5e-11)
PIQP_EPS_ABS = 1e-10
PIQP_EPS_REL = 1e-11


def piqp_dense() -> "piqp.DenseSolver":
    """A quiet PIQP dense solver with the tolerances above, whose preconditioner is reused on an
    update (only vectors change between the MPC's solves)."""
    s = piqp.DenseSolver()
    s.settings.verbose = False
    s.settings.preconditioner_reuse_on_update = True
    s.settings.eps_abs = s.settings.eps_duality_gap_abs = PIQP_EPS_ABS
    s.settings.eps_rel = s.settings.eps_duality_gap_rel = PIQP_EPS_REL
    return s
