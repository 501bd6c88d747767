"""Safe switching from a large to a small contract (controller_node.core.rci.transition): the claim of its
docstring, checked on the true cascade of the vehicle case.

The bench (exact simulation of actuator and plant) runs 0.5 degree steps for a long while, then
the controller switches to the 0.1 degree contract at a state inside T_0 and, at each of the D
transition steps, applies the most extreme admissible step of T_s (alternating ends, the hardest
choice it may make), then steps admissible for C_D. Every true constraint must hold at every
sample, and the true incremental state must lie in T_s at every s.

This checks that the construction is sound, not that the transition bounds are needed: from this
state (near the origin) sets built with W_j alone hold as well. Showing that they can fail needs a
switch near the boundary of C_j (issue 9).
"""

from __future__ import annotations

import numpy as np
from helpers import ACTUATOR, CASE

from actuator_node.core.switching import switch_bounds
from actuator_node.files import load_actuator
from actuator_node.sim.bench import Bench, TruthMonitor, load_bench_case
from controller_node.core.constraints import constraint_set
from controller_node.core.rci.exact import maximal_rci
from controller_node.core.rci.steps import input_interval, lift
from controller_node.core.rci.transition import transition_sets
from controller_node.core.sets.polytope import Box, Polytope
from controller_node.design.case import load_case


def _admissible(model, lim, du, W_x, W_u, T_next, x):
    cs = constraint_set(model, lim, du, W_x, W_u)
    A, b = lift(cs, T_next, Box.symmetric(W_x))
    return input_interval(Polytope.from_halfspaces(A, b), x, model.A.shape[0])


def test_switch_inside_T0_keeps_every_true_constraint():
    case = load_case(CASE)
    act = load_actuator(ACTUATOR)
    model = case.plant.sampled(case.ts).incremental()
    lim = case.limits(None, (act.u_min, act.u_max))
    big, small = np.deg2rad([0.5]), np.deg2rad([0.1])
    sb = switch_bounds(act, case.plant.A, case.plant.B, case.ts, big, small, 40)
    D = sb.dwell(0.05)
    assert D is not None and D >= 1
    C_D = maximal_rci(constraint_set(model, lim, small, sb.W_x[D], sb.W_u[D]), progress=False).C
    T = transition_sets(model, lim, small, sb.W_x[:D], sb.W_u[:D], C_D)
    assert len(T) == D + 1 and not T[0].is_empty()
    # the truth: a long history of 0.5 degree steps around the origin, then the switch
    bc = load_bench_case(CASE)
    bench = Bench(bc.plant, act, bc.ts, substeps=10)
    mon = TruthMonitor(bc.check)
    u = np.zeros(1)
    for k in range(200):                              # u = 0, big, 0, big, ...: every step is +-big
        u = big.copy() if k % 2 == 0 else np.zeros(1)
        mon.update(bench.apply(u))
    x = np.concatenate([bench.x_p, u])
    assert T[0].contains(x), "the history did not end inside T_0; pick another"
    visited = 0
    for s in range(D + 15):
        if s < D:
            lo, hi = _admissible(model, lim, small, sb.W_x[s], sb.W_u[s], T[s + 1], x)
        else:
            lo, hi = _admissible(model, lim, small, sb.W_x[D], sb.W_u[D], C_D, x)
        assert lo <= hi + 1e-12, f"no admissible step at s = {s}"
        du = hi if s % 2 == 0 else lo                # the extreme admissible step, alternating
        u = u + du
        mon.update(bench.apply(u))
        x = np.concatenate([bench.x_p, u])
        target = T[s + 1] if s + 1 <= D else C_D
        assert target.contains(x, tol=1e-9), f"the true state left T_{min(s + 1, D)} at s = {s}"
        visited += 1
    assert mon.violations == 0 and mon.max_ratio.max() <= 1 + 1e-9
    assert visited == D + 15
