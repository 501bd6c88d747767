"""The plant (1), sampled model (5), incremental model (17), and the case file's matrices."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from helpers import CASE
from scipy.integrate import solve_ivp

from controller_node.design.case import load_case, load_plant
from protocol.config import ConfigError


def test_case_matrices_are_the_corrected_single_track_model():
    doc = tomllib.loads(CASE.read_text())
    v = doc["vehicle"]
    m, Iz, lf, lr, Cf, Cr, vx = (v[k] for k in ("m", "I_z", "l_f", "l_r", "C_f", "C_r", "v_x"))
    A = [[-2 * (Cf + Cr) / (m * vx), -(2 * (Cf * lf - Cr * lr) / (m * vx) + vx)],
         [-2 * (Cf * lf - Cr * lr) / (Iz * vx), -2 * (Cf * lf**2 + Cr * lr**2) / (Iz * vx)]]
    B = [[2 * Cf / m], [2 * lf * Cf / Iz]]
    C = [[1, 0], [-1 / vx, -lf / vx], [-1 / vx, lr / vx]]     # v_y, alpha_f, alpha_r
    D = [[0], [1], [0]]
    P = load_plant(CASE)
    np.testing.assert_allclose(P.A, A, rtol=1e-12)
    np.testing.assert_allclose(P.B, B, rtol=1e-12)
    np.testing.assert_allclose(P.C, C, rtol=1e-12)
    np.testing.assert_allclose(P.D, D, rtol=1e-12)


def test_sampled_model_matches_ode_integration():
    P = load_plant(CASE)
    s = P.sampled(0.3)
    x0, u = np.array([0.2, -0.1]), np.array([0.03])
    sol = solve_ivp(lambda t, x: P.A @ x + P.B @ u, (0, 0.3), x0, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(s.A_m @ x0 + s.B_m @ u, sol.y[:, -1], rtol=1e-8, atol=1e-11)


def test_incremental_model_structure():
    P = load_plant(CASE)
    s = P.sampled(0.3)
    mdl = s.incremental()
    x = np.array([0.1, 0.05, 0.02])
    du = np.array([0.004])
    xn = mdl.A @ x + mdl.B @ du
    np.testing.assert_allclose(xn[:2], s.A_m @ x[:2] + s.B_m @ (x[2:] + du))
    np.testing.assert_allclose(xn[2:], x[2:] + du)
    np.testing.assert_array_equal(mdl.B_w, [[1, 0], [0, 1], [0, 0]])


def test_equilibrium():
    mdl = load_plant(CASE).sampled(0.3).incremental()
    xe = mdl.equilibrium(1, 0.2)
    assert xe[1] == pytest.approx(0.2)
    np.testing.assert_allclose(mdl.A @ xe, xe, atol=1e-12)


def test_case_loads_reference_and_units():
    c = load_case(CASE)
    assert c.reference(0.0) == 0.0 and c.reference(0.6) == 0.1 and c.reference(3.0) == 0.3
    assert c.reference(9.9) == -0.2
    np.testing.assert_allclose(c.du_max_list[2], [np.deg2rad(0.3)])
    assert c.horizon == 10 and c.ts == 0.3


@pytest.mark.parametrize(
    "edit, field",
    [
        (("ts = 0.3", "ts = 0.0"), "controller.ts"),
        (("horizon = 10", "horizon = 0"), "controller.horizon"),
        (("R = [100.0]", "R = [-1.0]"), "controller.R"),
        (("y_max = [1.0, 0.05, 0.05]", "y_max = [1.0, 0.05]"), "constraints.y_max"),
        (("y_max = [1.0, 0.05, 0.05]", "y_max = [1.0, nan, 0.05]"), "constraints.y_max"),
        (("D = [[0.0], [1.0], [0.0]]", "D = [[0.0], [1.0]]"), "plant.D"),
        (("du_max_deg = [0.1, 0.2, 0.3, 0.4, 0.5]", "du_max_deg = [0.1, -0.2]"), "du_max_deg"),
        (("t = [0.0, 0.5, 3.0, 6.0]", "t = [0.0, 3.0, 0.5, 6.0]"), "reference.t"),
    ],
)
def test_bad_case_file_names_field(tmp_path, edit, field):
    text = CASE.read_text()
    assert edit[0] in text
    p = tmp_path / "case.toml"
    p.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_case(p)
