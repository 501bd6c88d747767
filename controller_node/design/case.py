"""A case study as the controller knows it: plant, limits, tuning, contracts, references.

The file format (every key, with examples) is in ``docs/cases.md``; the strict reader that both
nodes share is :mod:`protocol.casefile`. This module turns it into the controller's objects:

* :attr:`CaseConfig.plant`, the plant (1) in its own units, with signal names and units;
* :attr:`CaseConfig.step_unit`, how the case writes its step bounds (degrees or the command's
  unit), for every table, figure and loop id;
* :meth:`CaseConfig.model_plant`, the plant in the command's unit once the actuator has declared
  its dc gain (:meth:`Plant.commanded`);
* :meth:`CaseConfig.limits`, the constraints (2) in the model's units, intersected with the
  actuator's range U_a (Algorithm 1, step 2: U = U_p n U_a).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.casefile import PLANT_KEYS, CaseFile, Signal, check_keys, plant_names, plant_units, read_case_file
from protocol.config import ConfigError, load_toml, table

from ..core.constraints import Limits
from ..core.model import ModelError, Plant

__all__ = ["CaseConfig", "StepUnit", "load_case", "load_plant", "from_case_file", "Signal"]


@dataclass(frozen=True)
class StepUnit:
    """How a case writes its step bounds Delta u_max: in degrees (``du_max_deg``, angle commands;
    stored in radians) or in the command's own unit. Every table, figure and loop id formats a
    Delta u_max through this, so the conversion lives in one place."""

    degrees: bool

    def show(self, du) -> np.ndarray:
        """Values for an axis or a record: degrees, or the command's unit as they are."""
        return np.rad2deg(du) if self.degrees else np.asarray(du)

    @property
    def axis_unit(self) -> str | None:
        """The unit label of a step axis ("deg"), or None for the command's own unit."""
        return "deg" if self.degrees else None

    def text(self, du, fmt_deg: str = ".1f", fmt: str = ".3g", sep: str = ", ") -> str:
        """One contract for a label: ``0.3 deg`` (the first input) or ``0.25, 0.25``."""
        if self.degrees:
            return f"{np.rad2deg(np.ravel(du)[0]):{fmt_deg}} deg"
        return sep.join(f"{v:{fmt}}" for v in np.ravel(du))

    def text_pair(self, dus, fmt_deg: str = ".1f", fmt: str = ".3g") -> str:
        """Several contracts (the switching design's) for a label: ``0.5/0.1 deg`` or ``5/20``."""
        if self.degrees:
            return "/".join(f"{np.rad2deg(np.ravel(d)[0]):{fmt_deg}}" for d in dus) + " deg"
        return "/".join(", ".join(f"{v:{fmt}}" for v in np.ravel(d)) for d in dus)

    def compact(self, du) -> str:
        """One contract for a table column: ``0.30d`` or ``0.25,0.25``."""
        if self.degrees:
            return f"{np.rad2deg(np.ravel(du)[0]):.2f}d"
        return ",".join(f"{v:.3g}" for v in np.ravel(du))

    def compact_pair(self, dus) -> str:
        """Several contracts (the switching design's): ``0.50/0.10d`` or ``5/20``."""
        if self.degrees:
            return "/".join(f"{np.rad2deg(np.ravel(d)[0]):.2f}" for d in dus) + "d"
        return "/".join(",".join(f"{v:.3g}" for v in np.ravel(d)) for d in dus)

    def tag(self, du) -> str:
        """A key-safe tag for a loop id: ``300mdeg`` or ``0p25-0p25``."""
        if self.degrees:
            return f"{int(round(np.rad2deg(np.ravel(du)[0]) * 1000))}mdeg"
        return "-".join(f"{v:.4g}".replace(".", "p").replace("-", "m").replace("+", "") for v in np.ravel(du))


@dataclass(frozen=True, eq=False)
class CaseConfig:
    """A checked case file (see :func:`load_case`). Arrays are float64; inputs in plant units here."""

    name: str
    path: str
    description: str
    source: str
    plant: Plant
    u_lo: np.ndarray          # U_p (plant input units)
    u_hi: np.ndarray
    y_lo: np.ndarray          # output box (inf: no bound)
    y_hi: np.ndarray
    x_lo: np.ndarray          # state box (inf: no bound)
    x_hi: np.ndarray
    H_y: np.ndarray           # general output rows H_y y <= h_y (0 rows if none)
    h_y: np.ndarray
    ts: float
    horizon: int
    Q: np.ndarray
    R: np.ndarray
    du_max_list: tuple[np.ndarray, ...]   # contracts, command units (radians for du_max_deg)
    contracts_unit: str                    # "command" or "deg" (how the file wrote them)
    nominal_du_max: np.ndarray | None
    ref_t: np.ndarray
    t_end: float
    references: tuple[Signal, ...]
    weights: dict = field(default_factory=dict)
    rci_method: str = "auto"
    rci_max_facets: int = 2000
    rci_max_seconds: float = 8.0
    mpc_solver: str | None = None
    prune: object = "auto"
    prune_max_seconds: float = 2.0
    report: dict = field(default_factory=dict)
    targets: str = "in_C"
    switching: object = None    # protocol.casefile.SwitchingSpec ([switching], issue 9)

    @property
    def holdable_targets(self) -> bool:
        """Whether the targets are the robustly holdable equilibria ([reference] targets =
        "holdable"), not every equilibrium in C."""
        return self.targets == "holdable"

    @property
    def step_unit(self) -> StepUnit:
        """How the case writes its step bounds (:class:`StepUnit`)."""
        return StepUnit(self.contracts_unit == "deg")

    # conveniences for cases with symmetric boxes and one state reference ----------------------
    @property
    def y_max(self) -> np.ndarray:
        """|y| <= y_max (only for symmetric output boxes; general cases use :meth:`limits`)."""
        if not np.all(self.y_lo == -self.y_hi):
            raise ConfigError(f"{self.path}: the output bounds are not symmetric; use case.limits()")
        return self.y_hi

    @property
    def u_max(self) -> np.ndarray:
        """|u| <= u_max (only for symmetric U_p)."""
        if not np.all(self.u_lo == -self.u_hi):
            raise ConfigError(f"{self.path}: the input bounds are not symmetric; use case.limits()")
        return self.u_hi

    @property
    def ref_index(self) -> int:
        """State index of the first referenced signal (a case with one state reference)."""
        s = self.references[0]
        if s.kind != "state":
            raise ConfigError(f"{self.path}: the first reference {s.name!r} is an output, not a state")
        return s.index

    @property
    def steps(self) -> int:
        """Sampling instants 0 .. floor(t_end / T_s)."""
        return int(np.floor(self.t_end / self.ts + 1e-9)) + 1

    def reference(self, t: float) -> float:
        """The first referenced signal's piecewise-constant value at time t."""
        return float(self.reference_values(t)[0])

    def reference_values(self, t: float) -> np.ndarray:
        """All referenced signals at time t (the value whose start time is the last <= t)."""
        i = max(int(np.searchsorted(self.ref_t, t + 1e-12, side="right")) - 1, 0)
        return np.array([s.values[i] for s in self.references])

    # the controller's model and limits -------------------------------------------------------
    def model_plant(self, dc_gain=None) -> Plant:
        """The plant in command units for the actuator's declared dc gain (None: unit gain)."""
        return self.plant.commanded(dc_gain)

    def input_range(self, dc_gain=None) -> tuple[np.ndarray, np.ndarray]:
        """U_p in command units: {u : K_a u in U_p} for K_a = diag(dc_gain)."""
        if dc_gain is None:
            return self.u_lo.copy(), self.u_hi.copy()
        k = np.asarray(dc_gain, float).reshape(self.plant.m)
        with np.errstate(invalid="ignore"):
            a, b = self.u_lo / k, self.u_hi / k
        return np.minimum(a, b), np.maximum(a, b)

    def limits(self, dc_gain=None, u_a=None) -> Limits:
        """The constraints in the model's units, with U = U_p n U_a if ``u_a = (lo, hi)`` is given."""
        lo, hi = self.input_range(dc_gain)
        if u_a is not None:
            lo, hi = np.maximum(lo, np.asarray(u_a[0], float)), np.minimum(hi, np.asarray(u_a[1], float))
        P = self.plant
        return Limits.from_bounds(P.p, P.n, P.m, y_min=self.y_lo, y_max=self.y_hi, u_min=lo, u_max=hi,
                                  x_min=self.x_lo, x_max=self.x_hi,
                                  H_y=self.H_y if self.H_y.shape[0] else None,
                                  h_y=self.h_y if self.H_y.shape[0] else None)

    def signal_names(self) -> list[str]:
        return [s.name for s in self.references]

    def unit(self, name: str) -> str:
        """The unit label of a state, output or input name ('' if none)."""
        P = self.plant
        for names, units in ((P.state_names, P.state_units), (P.output_names, P.output_units),
                             (P.input_names, P.input_units)):
            if name in names and units:
                return units[names.index(name)]
        return ""


def from_case_file(f: CaseFile) -> CaseConfig:
    """The controller's case from the strict reader's :class:`protocol.casefile.CaseFile`."""
    plant = Plant.from_matrices(f.A, f.B, f.C, f.D, state_names=f.state_names, input_names=f.input_names,
                                output_names=f.output_names, state_units=f.state_units,
                                input_units=f.input_units, output_units=f.output_units)
    return CaseConfig(
        name=f.name, path=f.path, description=f.description, source=f.source, plant=plant,
        u_lo=f.u_lo, u_hi=f.u_hi, y_lo=f.y_lo, y_hi=f.y_hi, x_lo=f.x_lo, x_hi=f.x_hi, H_y=f.H_y, h_y=f.h_y,
        ts=f.ts, horizon=f.horizon, Q=f.Q, R=f.R, du_max_list=f.contracts, contracts_unit=f.contracts_unit,
        nominal_du_max=f.nominal, ref_t=f.ref_t, t_end=f.t_end, references=f.references, weights=f.weights,
        rci_method=f.rci_method, rci_max_facets=f.rci_max_facets, rci_max_seconds=f.rci_max_seconds,
        mpc_solver=f.mpc_solver, prune=f.prune, prune_max_seconds=f.prune_max_seconds, report=f.report,
        targets=f.targets, switching=f.switching,
    )


def load_case(path: str | Path) -> CaseConfig:
    """Read a case file (``docs/cases.md``); every error is a one-line ConfigError naming the key."""
    return from_case_file(read_case_file(path))


def load_plant(path: str | Path) -> Plant:
    """Read ``[plant]`` (A, B, C, D, continuous time, optional signal names) from a TOML file;
    every error is a one-line ConfigError naming the file and the key."""
    t = table(load_toml(path), "plant", f"{path}: ")
    try:
        check_keys(t, PLANT_KEYS, "plant.")
        P = Plant.from_matrices(t.get("A"), t.get("B"), t.get("C"), t.get("D"))
        return Plant(P.A, P.B, P.C, P.D, plant_names(t, "state_names", P.n, "x"),
                     plant_names(t, "input_names", P.m, "u"), plant_names(t, "output_names", P.p, "y"),
                     plant_units(t, "state_units", P.n), plant_units(t, "input_units", P.m),
                     plant_units(t, "output_units", P.p))
    except (ConfigError, ModelError) as exc:
        raise ConfigError(f"{path}: {exc}") from None
