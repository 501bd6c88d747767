"""Disclosure control (actuator_node.core.disclosure) and the fit attack it is measured against.

The fit (casestudy.disclosure_fit) recovers omega_n and zeta of the vehicle's actuator from its
error-set replies using only the announced structure (second order, unit gain, C_a = [1, 0]).
Measured on this machine (the thresholds below keep a margin of 3x or more):

* exact replies, one reply of the demo contract (T_s = 0.3 s, Delta u_max = 0.3 deg): both
  parameters to about 1e-15 relative (7.8e-16 and 6.7e-16);
* rounded to 3 digits, one reply: consistent set of relative width 3.1e-3 (omega_n), 6.4e-3 (zeta);
  2 digits: 3.4e-2 and 6.3e-2;
* 2 digits, a menu of 2 entries (T_s = 0.3 s, Delta u_max = 0.3 and 0.1 deg): 1.1e-2 and 3.7e-2;
  2 digits, 40 free requests at T_s = 0.02 .. 1 s: 8.0e-4 and 6.4e-4, 14x and 57x narrower;
* 3 digits, 20 free requests at T_s = 0.02 .. 1 s (the fit once stopped 0.4 % off there, and no
  consistent point was found): fit off by 5.5e-6 and 7.7e-5, widths 8.9e-6 and 4.0e-5.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import ACTUATOR, CASE
from hypothesis import given
from hypothesis import strategies as st
from threadpoolctl import threadpool_limits

from actuator_node.core.disclosure import MENU_REL_TOL, Disclosure, round_down, round_up
from actuator_node.core.errors import RequestError, SettingError
from actuator_node.files import load_actuator, load_menu
from casestudy.disclosure_fit import (
    FitResult,
    consistent_set,
    fit_second_order,
    is_consistent,
    replies_for,
    slabs,
)
from controller_node.design.case import load_case
from protocol.config import ConfigError


@pytest.fixture(scope="module", autouse=True)
def one_blas_thread():
    with threadpool_limits(1):
        yield


@pytest.fixture(scope="module")
def vehicle():
    case = load_case(CASE)
    act = load_actuator(ACTUATOR)
    wn = math.sqrt(-act.A[1, 0])
    zeta = -act.A[1, 1] / (2 * wn)
    assert wn == pytest.approx(4.598, rel=1e-9) and zeta == pytest.approx(0.4851, rel=1e-9)
    return case, act, wn, zeta


def _demo_request(case):
    return [(case.ts, [float(v) for v in case.nominal_du_max])]


def _free_requests(case, n):
    """``n`` requests at T_s = 0.02 .. 1 s (geometric), each with the demo's Delta u_max."""
    du = float(case.nominal_du_max[0])
    return [(float(t), [du]) for t in np.geomspace(0.02, 1.0, n)]


def _rel(a, b):
    return abs(a / b - 1.0)


# ------------------------------------------------------------------------------ the fit attack

def test_one_exact_reply_gives_the_model_away(vehicle):
    case, act, wn, zeta = vehicle
    assert case.ts == 0.3 and case.nominal_du_max[0] == pytest.approx(math.radians(0.3))
    replies = replies_for(act, case.plant.A, case.plant.B, _demo_request(case))
    fit = fit_second_order(replies, case.plant.A, case.plant.B)
    # measured: 7.8e-16 (omega_n), 6.7e-16 (zeta); the issue says about 1e-11
    assert _rel(fit.omega_n, wn) < 1e-6 and _rel(fit.zeta, zeta) < 1e-6
    assert fit.consistent and fit.residual < 1e-12
    # the mismatch has many local minima: only the multi-start finds the true basin
    assert len(fit.solutions) == 1


@pytest.mark.parametrize("digits, floor", [(3, 1e-3), (2, 1e-2)])
def test_rounding_leaves_a_consistent_set_that_contains_the_truth(vehicle, digits, floor):
    # measured widths (omega_n, zeta): 3 digits 3.1e-3, 6.4e-3; 2 digits 3.4e-2, 6.3e-2
    case, act, wn, zeta = vehicle
    A_p, B_p = case.plant.A, case.plant.B
    dis = Disclosure(round_digits=digits)
    replies = replies_for(act, A_p, B_p, _demo_request(case), dis)
    exact = replies_for(act, A_p, B_p, _demo_request(case))
    for r, e in zip(replies, exact):   # outward: never below the exact bound
        assert all(a >= b for a, b in zip(r[2] + r[3], e[2] + e[3]))
    fit = fit_second_order(replies, A_p, B_p, dis)
    assert fit.consistent
    cs = consistent_set(replies, A_p, B_p, dis, fit)
    assert cs.rel_width_omega >= floor and cs.rel_width_zeta >= floor
    assert cs.rel_width_omega < 10 * floor and cs.rel_width_zeta < 10 * floor
    # every reported end is itself a consistent candidate, and the true model is consistent
    for w, z in cs.ends + (cs.center,):
        assert is_consistent(w, z, replies, A_p, B_p, dis)
    assert is_consistent(wn, zeta, replies, A_p, B_p, dis)
    assert cs.contains(wn, zeta)
    # the fit to the middle of the intervals is off by a fraction of the width, far above 1e-6
    assert max(_rel(fit.omega_n, wn), _rel(fit.zeta, zeta)) > 1e-6


def test_a_candidate_outside_the_set_is_not_consistent(vehicle):
    case, act, wn, zeta = vehicle
    A_p, B_p = case.plant.A, case.plant.B
    dis = Disclosure(round_digits=3)
    replies = replies_for(act, A_p, B_p, _demo_request(case), dis)
    cs = consistent_set(replies, A_p, B_p, dis)
    assert not is_consistent(cs.omega_n[1] * 1.01, zeta, replies, A_p, B_p, dis)
    assert not is_consistent(wn, cs.zeta[0] * 0.99, replies, A_p, B_p, dis)
    lo, hi = slabs(replies, dis)
    assert np.all(lo < hi) and np.all(lo > 0)


def test_free_requests_at_many_ts_narrow_the_set_more_than_a_menu(vehicle):
    # measured (2 digits): menu 1.1e-2 / 3.7e-2, 40 free requests 8.0e-4 / 6.4e-4
    case, act, wn, zeta = vehicle
    A_p, B_p = case.plant.A, case.plant.B
    du = float(case.nominal_du_max[0])
    menu = ((case.ts, (du,)), (case.ts, (du / 3,)))
    on_menu = Disclosure(round_digits=2, menu=menu)
    with pytest.raises(RequestError, match="not on the menu"):
        replies_for(act, A_p, B_p, [(0.1, [du])], on_menu)
    menu_replies = replies_for(act, A_p, B_p, [(t, list(d)) for t, d in menu], on_menu)
    free = Disclosure(round_digits=2)
    free_replies = replies_for(act, A_p, B_p, _free_requests(case, 40), free)
    cs_menu = consistent_set(menu_replies, A_p, B_p, on_menu)
    cs_free = consistent_set(free_replies, A_p, B_p, free)
    for cs, replies, dis in [(cs_menu, menu_replies, on_menu), (cs_free, free_replies, free)]:
        assert cs.contains(wn, zeta) and is_consistent(wn, zeta, replies, A_p, B_p, dis)
    assert cs_free.rel_width_omega < cs_menu.rel_width_omega / 3
    assert cs_free.rel_width_zeta < cs_menu.rel_width_zeta / 3
    assert cs_menu.rel_width_omega >= 3e-3 and cs_menu.rel_width_zeta >= 1e-2


def test_twenty_free_requests_find_the_true_basin_and_a_consistent_set(vehicle):
    # 20 requests at T_s = 0.02 .. 1 s (bench_disclosure --quick): the fit used to stop in a local
    # minimum ~0.4 % off (omega_n 4.58, zeta 0.4894), from which no consistent point was found
    # ("no consistent candidate found near the fit"), though the truth is consistent.
    # measured (3 digits): fit off by 5.5e-6 / 7.7e-5, widths 8.9e-6 / 4.0e-5 (omega_n / zeta)
    case, act, wn, zeta = vehicle
    A_p, B_p = case.plant.A, case.plant.B
    dis = Disclosure(round_digits=3)
    replies = replies_for(act, A_p, B_p, _free_requests(case, 20), dis)
    assert is_consistent(wn, zeta, replies, A_p, B_p, dis)
    fit = fit_second_order(replies, A_p, B_p, dis)
    # the wrong minimum is 3.6e-3 / 8.8e-3 off
    assert _rel(fit.omega_n, wn) < 3e-4 and _rel(fit.zeta, zeta) < 3e-4
    cs = consistent_set(replies, A_p, B_p, dis, fit)
    assert cs.contains(wn, zeta) and cs.rel_width_omega < 1e-4 and cs.rel_width_zeta < 2e-4
    for w, z in cs.ends + (cs.center,):
        assert is_consistent(w, z, replies, A_p, B_p, dis)
    # more replies never do worse than the demo's one (3.1e-3 / 6.4e-3)
    one = consistent_set(replies_for(act, A_p, B_p, _demo_request(case), dis), A_p, B_p, dis)
    assert cs.rel_width_omega < one.rel_width_omega / 10 and cs.rel_width_zeta < one.rel_width_zeta / 10


def test_consistent_set_from_a_fit_in_a_wrong_basin(vehicle):
    # the search for a consistent point does not need a good fit: from the old wrong minimum
    # (3 digits, 20 requests) with no other candidates, the phase 1 / hinge search on rings finds it
    case, act, wn, zeta = vehicle
    A_p, B_p = case.plant.A, case.plant.B
    dis = Disclosure(round_digits=3)
    replies = replies_for(act, A_p, B_p, _free_requests(case, 20), dis)
    wrong = FitResult(omega_n=4.581633785562499, zeta=0.48934594604495374, residual=0.15, consistent=False,
                      evals=0)
    assert not is_consistent(wrong.omega_n, wrong.zeta, replies, A_p, B_p, dis)
    cs = consistent_set(replies, A_p, B_p, dis, wrong)
    assert cs.contains(wn, zeta) and cs.rel_width_omega < 1e-3 and cs.rel_width_zeta < 1e-3
    for w, z in cs.ends + (cs.center,):
        assert is_consistent(w, z, replies, A_p, B_p, dis)


# ------------------------------------------------------------------------------ rounding

# bounds that are not powers of ten: see test_round_just_below_a_power_of_ten
finite = st.floats(min_value=3e-300, max_value=3e299, allow_nan=False, allow_infinity=False)
signed = st.one_of(finite, finite.map(lambda x: -x))
digits = st.integers(min_value=1, max_value=15)


def _sig_digits_ok(v: float, d: int) -> bool:
    """v is written exactly with d significant digits (its d-digit text parses back to v)."""
    return float(f"{v:.{d - 1}e}") == v


@given(signed, digits)
def test_round_up_and_down_bound_x_with_d_digits(x, d):
    up, down = round_up(x, d), round_down(x, d)
    assert down <= x <= up
    assert _sig_digits_ok(up, d) and _sig_digits_ok(down, d)
    assert round_up(up, d) == up and round_down(down, d) == down          # idempotent
    assert round_down(up, d) == up and round_up(down, d) == down
    # tight: the d-digit number just below round_up(x) is below x (and symmetrically)
    assert round_down(math.nextafter(up, -math.inf), d) < x
    assert round_up(math.nextafter(down, math.inf), d) > x
    assert round_up(-x, d) == -down                                       # negative numbers


def test_round_examples():
    assert round_up(0.0123, 2) == 0.013 and round_down(0.0123, 2) == 0.012
    assert round_up(0.012, 2) == 0.012 and round_down(0.012, 2) == 0.012
    assert round_up(-0.0123, 2) == -0.012 and round_down(-0.0123, 2) == -0.013
    assert round_up(9.91, 1) == 10.0 and round_down(10.01, 1) == 10.0
    assert round_up(1.0, 3) == 1.0 and round_up(0.0, 3) == 0.0
    assert round_up(123456.0, 2) == 130000.0 and round_down(123456.0, 2) == 120000.0
    assert round_up(math.inf, 2) == math.inf


@pytest.mark.parametrize("x", [math.nextafter(0.1, 0.0), math.nextafter(1000.0, 0.0), 9.999999999999346e299])
def test_round_just_below_a_power_of_ten(x):
    # math.log10 rounds up to k just below 10^k; the exponent comes from Decimal instead (an
    # earlier version lost a digit here: 0.09 for 0.099, and 0.0 for digits = 1)
    k = round(math.log10(x))                 # x = 10^k less an ulp
    assert round_down(x, 2) == float(f"99e{k - 2}")
    assert round_down(x, 1) == float(f"9e{k - 1}")
    assert round_up(-x, 2) == -float(f"99e{k - 2}")


def test_bounds_and_horizon():
    assert Disclosure().bounds([0.0123, 4.567]) == [0.0123, 4.567]
    assert Disclosure(2).bounds([0.0123, 4.567]) == [0.013, 4.6]
    assert not Disclosure().active and Disclosure(2).active and Disclosure(menu=((0.3, (0.1,)),)).active
    assert Disclosure().horizon(42) == 42 and Disclosure(3).horizon(42) == 64 and Disclosure(3).horizon(64) == 64
    for bad in (0, 16, True, 2.0, "3"):
        with pytest.raises(SettingError, match="round-digits"):
            Disclosure(round_digits=bad)


# ------------------------------------------------------------------------------ U_a, menu

def test_declared_range_is_rounded_inward():
    assert Disclosure().declared_range(np.array([-0.5123]), np.array([0.5123])) == ([-0.5123], [0.5123])
    lo, hi = Disclosure(2).declared_range(np.array([-0.5123, 0.0123]), np.array([0.5123, 7.89]))
    assert lo == [-0.51, 0.013] and hi == [0.51, 7.8]
    assert all(a >= b for a, b in zip(lo, [-0.5123, 0.0123])) and all(a <= b for a, b in zip(hi, [0.5123, 7.89]))


def test_declared_range_refuses_to_empty_a_range():
    # [0.12, 0.14] to one digit inward: [0.2, 0.1]
    with pytest.raises(SettingError, match=r"round-digits 1: rounding U_a inward empties input 1"):
        Disclosure(1).declared_range(np.array([-1.0, 0.12]), np.array([1.0, 0.14]))
    assert Disclosure(2).declared_range(np.array([0.12]), np.array([0.14])) == ([0.12], [0.14])


def test_load_menu(tmp_path):
    good = tmp_path / "menu.toml"
    good.write_text("[[offer]]\nts = 0.3\ndu_max = [0.005]\n\n[[offer]]\nts = 0.1\ndu_max = [0.002]\n")
    menu = load_menu(good, 1)
    assert menu == ((0.3, (0.005,)), (0.1, (0.002,)))
    assert Disclosure(menu=menu).match(0.1, [0.002])
    cases = {
        "[[offer]]\nts = 0.3\ndu_maxx = [0.005]\n": "expected exactly the keys ts and du_max",
        "[[offer]]\ntss = 0.3\ndu_max = [0.005]\n": "expected exactly the keys ts and du_max",
        "[[offer]]\nts = 0.3\ndu_max = [0.005]\nnote = 'x'\n": "expected exactly the keys",
        "[[offers]]\nts = 0.3\ndu_max = [0.005]\n": "unknown table 'offers'",
        "[[offer]]\nts = 0.3\ndu_max = [0.005, 0.1]\n": "du_max must be 1 number",
        "[[offer]]\nts = -0.3\ndu_max = [0.005]\n": "ts must be a number of seconds > 0",
        "[[offer]]\nts = 0.3\ndu_max = [0.0]\n": "du_max must be 1 number",
        "": "no \\[\\[offer\\]\\] entries",
    }
    for i, (text, msg) in enumerate(cases.items()):
        bad = tmp_path / f"bad{i}.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            load_menu(bad, 1)


def test_match_tolerance():
    menu = ((0.3, (0.005,)), (0.1, (0.002, 0.004)))
    dis = Disclosure(menu=menu)
    assert dis.match(0.3, [0.005])
    assert dis.match(0.3 * (1 + 0.5 * MENU_REL_TOL), [0.005 * (1 - 0.5 * MENU_REL_TOL)])
    assert not dis.match(0.3 * (1 + 10 * MENU_REL_TOL), [0.005])
    assert not dis.match(0.3, [0.005 * (1 + 10 * MENU_REL_TOL)])
    assert not dis.match(0.3, [0.005, 0.005])           # wrong length
    assert not dis.match(0.1, [0.002])
    assert dis.match(0.1, [0.002, 0.004]) and not dis.match(0.1, [0.004, 0.002])
    assert Disclosure().match(123.0, [9.0])              # no menu: everything is answered
