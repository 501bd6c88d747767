"""The truth simulation: exact sampling of the cascade (4) agrees with an ODE solver."""

from __future__ import annotations

import numpy as np
from helpers import ACTUATOR, CASE
from scipy.integrate import solve_ivp

from actuator_node.files import load_actuator
from actuator_node.sim.bench import Bench, load_plant_truth


def test_bench_matches_ode_of_the_cascade():
    plant, act = load_plant_truth(CASE), load_actuator(ACTUATOR)
    bench = Bench(plant, act, 0.3, substeps=10)
    A_s = np.block([[plant.A, plant.B @ act.C], [np.zeros((2, 2)), act.A]])
    B_s = np.vstack([plant.B @ act.D, act.B])
    x = np.zeros(4)
    rng = np.random.default_rng(0)
    for k in range(8):
        u = rng.uniform(-0.05, 0.05, 1)
        out = bench.apply(u)
        sol = solve_ivp(lambda t, z: A_s @ z + B_s @ u, (0, 0.3), x, rtol=1e-11, atol=1e-13,
                        dense_output=True)
        x = sol.y[:, -1]
        np.testing.assert_allclose(bench.x_s, x, atol=1e-10)
        # fine grid values are the ODE's at t + i T_s / 10
        tt = 0.3 * np.arange(1, 11) / 10
        up = (act.C @ sol.sol(tt)[2:]).T
        np.testing.assert_allclose(out["u_p_fine"], up, atol=1e-10)
        assert np.all(out["u_p_max_intersample"] >= np.abs(up).max(axis=0) - 1e-12)


def test_bench_publishes_only_plant_state():
    bench = Bench(load_plant_truth(CASE), load_actuator(ACTUATOR), 0.3)
    assert bench.x_p.shape == (2,)
    bench.apply([0.01])
    assert bench.x_p.shape == (2,)


def test_actuator_overshoot_shows_between_samples():
    """A step of the 17.5 % overshooting actuator peaks between samples (case-study.md, item 6)."""
    bench = Bench(load_plant_truth(CASE), load_actuator(ACTUATOR), 0.3, substeps=60)
    peaks = [bench.apply([0.1])["u_p_max_intersample"][0] for _ in range(5)]
    assert max(peaks) > 0.1 * 1.15
