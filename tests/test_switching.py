"""Error bounds through a switch between contracts (actuator_node.core.switching): valid and tight.

Checked against the bench, an exact simulation of the true cascade: a long run of steps at the
old contract's bound, then steps at the new one's, with the worst-case signs of each component's
measured impulse response; the simulated error at every s after the switch must stay within the
declared bound and attain it within 1 %. Random admissible sequences never exceed it.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ACTUATOR, CASE, random_actuator, random_plant
from test_error_sets import _errors

from actuator_node.core.errors import RequestError
from actuator_node.core.switching import switch_bounds
from actuator_node.files import load_actuator
from controller_node.design.case import load_case


def _impulse(act, A_p, B_p, ts, T):
    n_p, m = A_p.shape[0], B_p.shape[1]
    Hx, Hu = np.zeros((T, n_p, m)), np.zeros((T, m, m))
    for j in range(m):
        d = np.zeros((T, m))
        d[0, j] = 1.0
        wx, wu = _errors(act, A_p, B_p, ts, d)
        Hx[:, :, j], Hu[:, :, j] = wx, wu
    return Hx, Hu


def _check(act, A_p, B_p, ts, du_from, du_to, steps, rng):
    sb = switch_bounds(act, A_p, B_p, ts, du_from, du_to, steps)
    T = 400
    Hx, Hu = _impulse(act, A_p, B_p, ts, T + steps + 1)
    for s in (0, 1, 3, steps):
        k = T + s                                   # error at k = k0 + s, switch at k0 = T
        for H, W, which in ((Hx, sb.W_x[s], 0), (Hu, sb.W_u[s], 1)):
            for i in range(H.shape[1]):
                # Delta u(k - t) = bound(k - t) * sign(H_t[i, :]), the bound du_to from k0 on
                seq = np.zeros((k + 1, len(du_to)))
                for t in range(k + 1):
                    seq[k - t] = np.sign(H[t, i, :]) * (du_to if k - t >= T else du_from)
                w = _errors(act, A_p, B_p, ts, seq)[which][-1, i]
                assert abs(w) <= W[i] * (1 + 1e-9) + _errors.roundoff, (s, which, i, abs(w), W[i])
                assert abs(w) >= 0.99 * W[i], (s, which, i, abs(w), W[i])
    # random admissible sequences: old bound before the switch, new bound after it
    seq = np.vstack([rng.uniform(-1, 1, (T, len(du_from))) * du_from,
                     rng.uniform(-1, 1, (steps + 1, len(du_to))) * du_to])
    wx, wu = _errors(act, A_p, B_p, ts, seq)
    for s in range(steps + 1):
        assert np.all(np.abs(wx[T + s]) <= sb.W_x[s] * (1 + 1e-9) + _errors.roundoff)
        assert np.all(np.abs(wu[T + s]) <= sb.W_u[s] * (1 + 1e-9) + _errors.roundoff)
    return sb


def test_vehicle_switch_from_large_to_small_step_bound():
    case = load_case(CASE)
    act = load_actuator(ACTUATOR)
    big, small = np.deg2rad([0.5]), np.deg2rad([0.1])
    sb = _check(act, case.plant.A, case.plant.B, case.ts, big, small, 12, np.random.default_rng(0))
    # right after the switch the small contract's W_x does not hold yet; it decays towards it
    assert np.all(sb.W_x[0] > sb.W_x_to * 1.5)
    assert np.all(np.diff(sb.W_x, axis=0) <= 1e-15)
    assert np.allclose(sb.W_x[-1], sb.W_x_to, rtol=1e-3)
    d = sb.dwell(0.01)
    assert d is not None and 0 < d <= 12
    assert np.all(sb.W_x[d:] <= 1.01 * sb.W_x_to)


def test_switch_to_a_larger_bound_is_below_the_new_w_at_once():
    case = load_case(CASE)
    act = load_actuator(ACTUATOR)
    sb = switch_bounds(act, case.plant.A, case.plant.B, case.ts, np.deg2rad([0.1]), np.deg2rad([0.5]), 5)
    assert np.all(sb.W_x <= sb.W_x_to * (1 + 1e-12)) and sb.dwell() == 0


@pytest.mark.parametrize("seed", [1, 2])
def test_random_mimo_switch(seed):
    rng = np.random.default_rng(seed)
    act = random_actuator(rng, 3, 2)
    A_p, B_p = random_plant(rng, 3, 2)
    _check(act, A_p, B_p, 0.2, np.array([0.02, 0.01]), np.array([0.005, 0.008]), 6, rng)


def test_bad_arguments():
    case = load_case(CASE)
    act = load_actuator(ACTUATOR)
    with pytest.raises(RequestError, match="steps"):
        switch_bounds(act, case.plant.A, case.plant.B, case.ts, [0.01], [0.005], -1)
    with pytest.raises(RequestError, match="du_max"):
        switch_bounds(act, case.plant.A, case.plant.B, case.ts, [0.01], [0.0], 3)
