"""The case file (the OEM's side of a case study): one strict schema, read by both nodes.

The controller reads all of it; the bench (the actuator supplier's simulation of the true plant)
reads the plant, the limits and T_s from the same file, through the same reader, so both sides
refuse the same mistakes. Every key is documented in ``docs/cases.md``. Unknown keys are errors
that name the key and list the known ones; signal names used in a reference must be declared.

Units: the plant's own (SI or the case's units, consistently). Step bounds ``du_max`` are in the
command's unit; ``du_max_deg`` (the vehicle case's form) is accepted for angle commands and
converted to radians once, here.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .composition import parse_composition
from .config import (
    ConfigError,
    load_toml,
    matrix,
    number,
    positive,
    state_space,
    vector,
)

__all__ = ["CaseFile", "read_case_file", "parse_case", "bounds_vector", "check_keys", "plant_names", "plant_units",
           "TOP_LEVEL_KEYS", "PLANT_KEYS"]

NAME_PATTERN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

#: Top-level keys of a case file. ``parameters`` (and ``vehicle``, the vehicle case's name for it)
#: is free-form documentation of the physical parameters; nothing reads it.
TOP_LEVEL_KEYS = ("case", "description", "source", "plant", "constraints", "controller", "negotiation",
                  "reference", "report", "parameters", "vehicle", "composition", "switching")
PLANT_KEYS = ("A", "B", "C", "D", "state_names", "input_names", "output_names", "state_units",
              "input_units", "output_units")
CONSTRAINT_KEYS = ("u_min", "u_max", "y_min", "y_max", "x_min", "x_max", "H_y", "h_y")
CONTROLLER_KEYS = ("ts", "horizon", "Q", "R", "rci_method", "rci_max_facets", "rci_max_seconds",
                   "mpc_solver", "prune", "prune_max_seconds")
NEGOTIATION_KEYS = ("du_max", "du_max_deg", "nominal_du_max", "nominal_du_max_deg")
REPORT_KEYS = ("states_figure", "inputs_figure", "outputs_figure", "section_figure")
RCI_METHODS = ("auto", "exact", "implicit")
MPC_SOLVERS = ("daqp", "piqp")
ANGLE_UNITS = ("rad", "radian", "radians")
#: which equilibria the target calculator may pick (docs/cases.md, [reference] targets)
TARGET_SETS = ("in_C", "holdable")


def check_keys(t: dict, known, where: str) -> None:
    extra = sorted(set(t) - set(known))
    if extra:
        near = _closest(extra[0], known)
        hint = f" (did you mean {near!r}?)" if near else ""
        raise ConfigError(f"unknown key {where}{extra[0]}{hint}; known: {', '.join(known)}")


def _closest(word: str, candidates) -> str | None:
    m = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return m[0] if m else None


def _table(doc: dict, name: str, required: bool = True) -> dict:
    t = doc.get(name)
    if t is None and not required:
        return {}
    if not isinstance(t, dict):
        raise ConfigError(f"missing table [{name}]" if t is None else f"{name}: expected a table [{name}]")
    return t


def bounds_vector(value: Any, field: str, length: int) -> np.ndarray:
    """A bound vector: numbers, where +inf / -inf mean "no bound on this side" (NaN refused)."""
    return vector(value, field, length, allow_inf=True)


def plant_names(t: dict, key: str, size: int, prefix: str) -> tuple[str, ...]:
    v = t.get(key)
    if v is None:
        return tuple(f"{prefix}{i}" for i in range(size))
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        raise ConfigError(f"plant.{key}: expected a list of strings")
    if len(v) != size:
        raise ConfigError(f"plant.{key}: expected {size} names, got {len(v)}")
    for s in v:
        if not NAME_PATTERN.match(s):
            raise ConfigError(f"plant.{key}: {s!r} is not a valid name (letters, digits, _; not starting "
                              "with a digit): names are used as keys in [reference]")
    if len(set(v)) != len(v):
        dup = sorted({s for s in v if v.count(s) > 1})[0]
        raise ConfigError(f"plant.{key}: name {dup!r} appears twice")
    return tuple(v)


def plant_units(t: dict, key: str, size: int) -> tuple[str, ...]:
    v = t.get(key)
    if v is None:
        return ("",) * size
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v) or len(v) != size:
        raise ConfigError(f"plant.{key}: expected a list of {size} strings (unit labels)")
    return tuple(v)


def _box(c: dict, lo_key: str, hi_key: str, size: int, required: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) from ``*_min``/``*_max``; ``*_max`` alone means the symmetric box |z| <= max (> 0)."""
    lo_v, hi_v = c.get(lo_key), c.get(hi_key)
    if lo_v is None and hi_v is None:
        if required:
            raise ConfigError(f"constraints.{hi_key}: missing")
        return None
    if hi_v is None:
        raise ConfigError(f"constraints.{lo_key}: given without constraints.{hi_key} (use inf for no upper bound)")
    hi = bounds_vector(hi_v, f"constraints.{hi_key}", size)
    if lo_v is None:
        if np.any(hi <= 0):
            raise ConfigError(f"constraints.{hi_key}: every bound must be > 0 for the symmetric box "
                              f"|z| <= {hi_key} (or give {lo_key} too), got {hi.tolist()}")
        return -hi, hi
    lo = bounds_vector(lo_v, f"constraints.{lo_key}", size)
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        j = int(bad[0])
        raise ConfigError(f"constraints.{lo_key}[{j}] = {lo[j]:g} must be < {hi_key}[{j}] = {hi[j]:g}")
    return lo, hi


def _contracts(g: dict, m: int, input_units: tuple[str, ...]) -> tuple[tuple[np.ndarray, ...], str]:
    has_u, has_d = "du_max" in g, "du_max_deg" in g
    if has_u and has_d:
        raise ConfigError("negotiation: give du_max (command units) or du_max_deg (degrees), not both")
    if not (has_u or has_d):
        raise ConfigError("negotiation.du_max: missing (one bound per input, in the command's unit)")
    if has_d:
        _angle_only(input_units, "du_max_deg")
        deg = g["du_max_deg"]
        if not isinstance(deg, list) or not deg:
            raise ConfigError("negotiation.du_max_deg: expected a non-empty list of numbers (degrees)")
        out = []
        for i, d in enumerate(deg):
            v = vector(d, f"negotiation.du_max_deg[{i}]", m if isinstance(d, list) else None)
            if np.any(v <= 0):
                raise ConfigError(f"negotiation.du_max_deg[{i}]: must be > 0, got {v.tolist()}")
            out.append(np.deg2rad(np.broadcast_to(v, (m,)).copy()))
        return tuple(out), "deg"
    v = g["du_max"]
    if isinstance(v, list) and v and all(isinstance(x, list) for x in v):
        items = [(f"negotiation.du_max[{i}]", x) for i, x in enumerate(v)]
    elif isinstance(v, list) and any(isinstance(x, list) for x in v):
        raise ConfigError("negotiation.du_max: mix of numbers and lists; write one contract as [d1, ..., dm] "
                          "or several as [[...], [...]]")
    else:
        if isinstance(v, list) and len(v) != m:
            several = f"; for several contracts of a single-input plant write [[{v[0]}], [{v[1]}], ...]" \
                if m == 1 and len(v) > 1 else ""
            raise ConfigError(f"negotiation.du_max: expected {m} value(s), one per input, or a list of "
                              f"contracts [[...], ...], got {len(v)} values{several}")
        items = [("negotiation.du_max", v)]
    out = []
    for where, x in items:
        arr = vector(x, where, m if isinstance(x, list) else None)
        if np.any(arr <= 0):
            raise ConfigError(f"{where}: every bound must be > 0, got {arr.tolist()}")
        out.append(np.broadcast_to(arr, (m,)).copy())
    return tuple(out), "command"


def _nominal(g: dict, m: int, input_units) -> np.ndarray | None:
    if "nominal_du_max" in g and "nominal_du_max_deg" in g:
        raise ConfigError("negotiation: give nominal_du_max or nominal_du_max_deg, not both")
    if "nominal_du_max_deg" in g:
        _angle_only(input_units, "nominal_du_max_deg")
        v = vector(g["nominal_du_max_deg"], "negotiation.nominal_du_max_deg")
        if np.any(v <= 0):
            raise ConfigError("negotiation.nominal_du_max_deg: must be > 0")
        if v.size not in (1, m):
            raise ConfigError(f"negotiation.nominal_du_max_deg: expected 1 or {m} value(s)")
        return np.deg2rad(np.broadcast_to(v, (m,)).copy())
    if "nominal_du_max" in g:
        v = vector(g["nominal_du_max"], "negotiation.nominal_du_max")
        if v.size not in (1, m):
            raise ConfigError(f"negotiation.nominal_du_max: expected 1 or {m} value(s), one per input")
        if np.any(v <= 0):
            raise ConfigError("negotiation.nominal_du_max: must be > 0")
        return np.broadcast_to(v, (m,)).copy()
    return None


def _angle_only(input_units, key: str) -> None:
    for u in input_units:
        if u and u.lower() not in ANGLE_UNITS:
            raise ConfigError(f"negotiation.{key}: degrees are for angle commands, but an input is in {u!r}; "
                              f"write the bound in the command's unit with {key.replace('_deg', '')}")


@dataclass(frozen=True, eq=False)
class Signal:
    """A referenced signal: a plant state or a constrained output, by name."""

    name: str
    kind: str      # "state" or "output"
    index: int
    values: np.ndarray


@dataclass(frozen=True, eq=False)
class CaseFile:
    """A checked case file: plain arrays and names (the nodes build their models from it)."""

    path: str
    name: str
    description: str
    source: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_units: tuple[str, ...]
    output_units: tuple[str, ...]
    u_lo: np.ndarray
    u_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    H_y: np.ndarray            # general output rows (0 x p when absent)
    h_y: np.ndarray
    ts: float
    horizon: int
    Q: np.ndarray
    R: np.ndarray
    rci_method: str
    rci_max_facets: int
    rci_max_seconds: float
    mpc_solver: str | None
    prune: object              # "auto", True or False
    prune_max_seconds: float
    contracts: tuple[np.ndarray, ...]
    contracts_unit: str        # "command" or "deg" (given in degrees, stored in radians)
    nominal: np.ndarray | None
    ref_t: np.ndarray
    t_end: float
    references: tuple[Signal, ...]
    weights: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)
    targets: str = "in_C"      # equilibria the target calculator may pick: "in_C" or "holdable"
    #: which supplier drives which input channel (protocol.composition; None: one actuator)
    composition: object = None
    #: [switching] (optional, issue 9): the contracts of the switching design and its reference
    switching: object = None


def read_case_file(path: str | Path) -> CaseFile:
    """Read and check a case file; every error is a one-line :class:`ConfigError` naming file and key."""
    doc = load_toml(path)
    try:
        return parse_case(doc, str(path))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _text(doc: dict, key: str, default: str) -> str:
    v = doc.get(key, default)
    if not isinstance(v, str):
        raise ConfigError(f"{key}: expected a string")
    return v


def parse_case(doc: dict, path: str = "") -> CaseFile:
    """Check a parsed TOML document against the case schema (see ``docs/cases.md``)."""
    missing = [t for t in ("plant", "constraints", "controller", "negotiation", "reference") if t not in doc]
    if missing:
        extra = sorted(set(doc) - set(TOP_LEVEL_KEYS))
        raise ConfigError(f"missing table [{missing[0]}]" + (f" (unknown key {extra[0]} instead?)" if extra else ""))
    check_keys(doc, TOP_LEVEL_KEYS, "")
    p = _table(doc, "plant")
    check_keys(p, PLANT_KEYS, "plant.")
    A, B, C, D = state_space(p.get("A"), p.get("B"), p.get("C"), p.get("D"), "plant.",
                             D_default_zero="D" not in p)
    n, m, q = A.shape[0], B.shape[1], C.shape[0]
    for j in range(m):
        if not np.any(B[:, j]) and not np.any(D[:, j]):
            raise ConfigError(f"plant.B: column {j} is all zeros (and D's too): input {j} does not act on the plant")
    state_names = plant_names(p, "state_names", n, "x")
    input_names = plant_names(p, "input_names", m, "u")
    output_names = plant_names(p, "output_names", q, "y")
    state_units = plant_units(p, "state_units", n)
    input_units = plant_units(p, "input_units", m)
    output_units = plant_units(p, "output_units", q)

    c = _table(doc, "constraints")
    check_keys(c, CONSTRAINT_KEYS, "constraints.")
    u_lo, u_hi = _box(c, "u_min", "u_max", m, required=True)
    yb = _box(c, "y_min", "y_max", q, required="H_y" not in c)
    y_lo, y_hi = yb if yb is not None else (np.full(q, -np.inf), np.full(q, np.inf))
    xb = _box(c, "x_min", "x_max", n, required=False)
    x_lo, x_hi = xb if xb is not None else (np.full(n, -np.inf), np.full(n, np.inf))
    if ("H_y" in c) != ("h_y" in c):
        raise ConfigError("constraints.H_y and constraints.h_y: give both (rows H_y y <= h_y) or neither")
    if "H_y" in c:
        H_y = matrix(c["H_y"], "constraints.H_y", (None, q))
        h_y = vector(c["h_y"], "constraints.h_y", H_y.shape[0])
        if np.any(np.linalg.norm(H_y, axis=1) == 0):
            raise ConfigError("constraints.H_y: a row is all zeros")
    else:
        H_y, h_y = np.zeros((0, q)), np.zeros(0)

    k = _table(doc, "controller")
    check_keys(k, CONTROLLER_KEYS, "controller.")
    ts = positive(k.get("ts"), "controller.ts")
    N = k.get("horizon")
    if isinstance(N, bool) or not isinstance(N, int) or N < 1 or N > 200:
        raise ConfigError(f"controller.horizon: expected an integer in 1..200, got {N!r}")
    Q = vector(k.get("Q"), "controller.Q", n + m)
    R = vector(k.get("R"), "controller.R", m)
    if np.any(Q < 0):
        raise ConfigError("controller.Q: diagonal must be >= 0")
    if np.any(R <= 0):
        raise ConfigError("controller.R: diagonal must be > 0")
    rci_method = k.get("rci_method", "auto")
    if rci_method not in RCI_METHODS:
        raise ConfigError(f"controller.rci_method: expected one of {', '.join(RCI_METHODS)}, got {rci_method!r}")
    facets = k.get("rci_max_facets", 2000)
    if isinstance(facets, bool) or not isinstance(facets, int) or facets < 4:
        raise ConfigError(f"controller.rci_max_facets: expected an integer >= 4, got {facets!r}")
    rci_s = positive(k.get("rci_max_seconds", 8.0), "controller.rci_max_seconds")
    solver = k.get("mpc_solver")
    if solver is not None and solver not in MPC_SOLVERS:
        raise ConfigError(f"controller.mpc_solver: expected one of {', '.join(MPC_SOLVERS)}, got {solver!r}")
    prune = k.get("prune", "auto")
    if prune not in ("auto", True, False):
        raise ConfigError(f"controller.prune: expected true, false or \"auto\", got {prune!r}")
    prune_s = positive(k.get("prune_max_seconds", 2.0), "controller.prune_max_seconds")

    g = _table(doc, "negotiation")
    check_keys(g, NEGOTIATION_KEYS, "negotiation.")
    contracts, unit = _contracts(g, m, input_units)
    nominal = _nominal(g, m, input_units)

    r = _table(doc, "reference")
    ref_t, t_end, refs, weights = _reference(r, state_names, output_names, input_names)
    targets = r.get("targets", "in_C")
    if targets not in TARGET_SETS:
        raise ConfigError(f"reference.targets: expected one of {', '.join(TARGET_SETS)}, got {targets!r}")

    rep = _table(doc, "report", required=False)
    check_keys(rep, REPORT_KEYS, "report.")
    for key, v in rep.items():
        if not isinstance(v, str) or not v.endswith(".png") or "/" in v:
            raise ConfigError(f"report.{key}: expected a file name ending in .png, got {v!r}")

    name = _text(doc, "case", Path(path).stem if path else "case")
    if not NAME_PATTERN.match(name.replace("-", "_")):
        raise ConfigError(f"case: {name!r} is not a valid name (letters, digits, _ and -)")
    return CaseFile(
        path=path, name=name, description=_text(doc, "description", ""), source=_text(doc, "source", ""),
        A=A, B=B, C=C, D=D, state_names=state_names, input_names=input_names, output_names=output_names,
        state_units=state_units, input_units=input_units, output_units=output_units,
        u_lo=u_lo, u_hi=u_hi, y_lo=y_lo, y_hi=y_hi, x_lo=x_lo, x_hi=x_hi, H_y=H_y, h_y=h_y,
        ts=ts, horizon=N, Q=Q, R=R, rci_method=rci_method, rci_max_facets=facets, rci_max_seconds=rci_s,
        mpc_solver=solver, prune=prune, prune_max_seconds=prune_s, contracts=contracts, contracts_unit=unit,
        nominal=nominal, ref_t=ref_t, t_end=t_end, references=refs, weights=weights, report=dict(rep),
        targets=targets, composition=_composition(doc, input_names, m),
        switching=_switching(doc, m, input_units, refs, state_names, output_names, input_names),
    )


@dataclass(frozen=True, eq=False)
class SwitchingSpec:
    """[switching]: the fast contract (larger Delta U) and the far-reaching one (smaller), and the
    reference of the switching run (``ref_t``, ``t_end``, ``references``; the case's own if the
    table gives none)."""

    du_fast: np.ndarray
    du_slow: np.ndarray
    ref_t: np.ndarray | None
    t_end: float | None
    references: tuple | None


def _switching(doc: dict, m: int, input_units, refs, states, outputs, inputs) -> SwitchingSpec | None:
    """[switching] (optional, issue 9; docs/cases.md): ``du_max`` or ``du_max_deg`` = [fast, far-reaching]
    (two contracts, like [negotiation]), and optionally its own reference: ``t``, ``t_end`` and one
    list per signal of [reference]."""
    if "switching" not in doc:
        return None
    w = _table(doc, "switching")
    names = [s.name for s in refs]
    check_keys(w, ("du_max", "du_max_deg", "t", "t_end", *names), "switching.")
    try:
        contracts, _ = _contracts({k: w[k] for k in ("du_max", "du_max_deg") if k in w}, m, input_units)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("negotiation.", "switching.").replace("negotiation:", "switching:")) from None
    if len(contracts) != 2:
        raise ConfigError(f"switching.du_max: expected two contracts, [fast, far-reaching], got {len(contracts)}")
    fast, slow = contracts
    if np.any(slow > fast) or np.all(slow == fast):
        raise ConfigError("switching.du_max: the second (far-reaching) contract must be smaller than the first (fast) "
                          "one in every input, and not equal to it")
    own = [k for k in ("t", "t_end", *names) if k in w]
    if not own:
        return SwitchingSpec(fast, slow, None, None, None)
    missing = [k for k in ("t", "t_end", *names) if k not in w]
    if missing:
        raise ConfigError(f"switching.{missing[0]}: missing; a reference of its own needs t, t_end and "
                          f"{', '.join(names)}")
    try:
        ref_t, t_end, srefs, _ = _reference({k: w[k] for k in ("t", "t_end", *names)}, states, outputs, inputs)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("reference.", "switching.")) from None
    return SwitchingSpec(fast, slow, ref_t, t_end, tuple(srefs))


def _composition(doc: dict, input_names, m: int):
    """[composition] (optional): the suppliers of a composite plant, checked (protocol.composition)."""
    return parse_composition(doc.get("composition"), input_names, m)


def _reference(r: dict, states, outputs, inputs):
    """[reference]: ``t``, ``t_end``, one list per referenced signal (by name), optional weights.

    The vehicle case's ``value`` + ``state`` form is accepted. A name that is both a state and an
    output (e.g. the vehicle's v_y) refers to the state."""
    rt = vector(r.get("t"), "reference.t")
    if rt[0] != 0.0 or np.any(np.diff(rt) <= 0):
        raise ConfigError("reference.t: must start at 0 and increase strictly")
    t_end = positive(r.get("t_end"), "reference.t_end")
    if t_end <= rt[-1]:
        raise ConfigError(f"reference.t_end: must be after the last start time {rt[-1]:g}")
    known = {s: ("output", i) for i, s in enumerate(outputs)}
    known.update({s: ("state", i) for i, s in enumerate(states)})
    refs: list[Signal] = []
    if "value" in r or "state" in r:
        if "state" not in r:
            raise ConfigError("reference.value: name the referenced signal with reference.state = \"<name>\" "
                              "(or write <name> = [...] instead)")
        if "value" not in r:
            raise ConfigError("reference.state: given without reference.value")
        nm = r["state"]
        if not isinstance(nm, str) or nm not in known:
            near = _closest(str(nm), known)
            raise ConfigError(f"reference.state: {nm!r} is not a state or output name"
                              + (f" (did you mean {near!r}?)" if near else "")
                              + f"; known: {', '.join(known)}")
        kind, idx = known[nm]
        refs.append(Signal(nm, kind, idx, vector(r["value"], "reference.value", rt.shape[0])))
    weights: dict[str, float] = {}
    for key, v in r.items():
        if key in ("t", "t_end", "value", "state", "targets"):
            continue
        if key == "weights":
            if not isinstance(v, dict):
                raise ConfigError("reference.weights: expected a table of name = weight")
            for wn, wv in v.items():
                if wn not in known and wn not in inputs:
                    near = _closest(wn, list(known) + list(inputs))
                    raise ConfigError(f"reference.weights.{wn}: not a state, output or input name"
                                      + (f" (did you mean {near!r}?)" if near else ""))
                w = number(wv, f"reference.weights.{wn}")
                if w < 0:
                    raise ConfigError(f"reference.weights.{wn}: must be >= 0")
                weights[wn] = w
            continue
        if key not in known:
            near = _closest(key, list(known) + ["t", "t_end", "weights", "targets"])
            raise ConfigError(f"unknown key reference.{key}: not a state or output name"
                              + (f" (did you mean {near!r}?)" if near else "")
                              + f"; states: {', '.join(states)}; outputs: {', '.join(outputs)}")
        kind, idx = known[key]
        refs.append(Signal(key, kind, idx, vector(v, f"reference.{key}", rt.shape[0])))
    if not refs:
        raise ConfigError("reference: no referenced signal; add e.g. "
                          f"{states[0]} = [{', '.join(['0.0'] * rt.shape[0])}]")
    for s in refs:
        if s.name in weights and weights[s.name] == 0:
            raise ConfigError(f"reference.weights.{s.name}: a referenced signal needs a weight > 0")
    if len({s.name for s in refs}) != len(refs):
        raise ConfigError("reference: a signal is referenced twice")
    return rt, t_end, tuple(refs), weights


@dataclass(frozen=True, eq=False)
class LimitCheck:
    """The true constraints of a case as rows a'z <= b over z = (y_p, u_p, x_p), grouped by quantity
    (outputs, then inputs, then bounded states, then general output rows ``H_y[i]``).

    The ratio of a row is a'z / b when b > 0 (|y| / y_max for a symmetric box) and 1 + (a'z - b)
    when the limit is at or behind the operating point (b <= 0); a value violates its limit when
    the ratio exceeds 1 + VIOLATION_TOL. Both nodes use this measure: the bench on the truth, the
    controller's figures on its own model."""

    names: tuple[str, ...]
    A: np.ndarray
    b: np.ndarray
    owner: np.ndarray   # quantity index of each row

    @classmethod
    def for_case(cls, f: CaseFile) -> "LimitCheck":
        p, m, n = f.C.shape[0], f.B.shape[1], f.A.shape[0]
        dim = p + m + n
        names, rows, rhs, owner = [], [], [], []

        def box(offset, lo, hi, labels, only_bounded=False):
            for j in range(lo.size):
                if only_bounded and not (np.isfinite(lo[j]) or np.isfinite(hi[j])):
                    continue
                q = len(names)
                names.append(labels[j])
                for sgn, lim in ((1.0, hi[j]), (-1.0, -lo[j])):
                    if np.isfinite(lim):
                        a = np.zeros(dim)
                        a[offset + j] = sgn
                        rows.append(a), rhs.append(lim), owner.append(q)

        box(0, f.y_lo, f.y_hi, f.output_names)
        box(p, f.u_lo, f.u_hi, f.input_names)
        box(p + m, f.x_lo, f.x_hi, f.state_names, only_bounded=True)
        for i in range(f.H_y.shape[0]):
            names.append(f"H_y[{i}]")
            a = np.zeros(dim)
            a[:p] = f.H_y[i]
            rows.append(a), rhs.append(f.h_y[i]), owner.append(len(names) - 1)
        A = np.array(rows).reshape(len(rows), dim)
        return cls(tuple(names), A, np.array(rhs, float), np.array(owner, int))

    def ratios(self, Z: np.ndarray) -> np.ndarray:
        """Per-quantity ratio for each row of Z = [y_p, u_p, x_p] (k x dim): returns k x quantities."""
        Z = np.atleast_2d(Z)
        v = Z @ self.A.T
        pos = self.b > 0
        r = np.where(pos[None, :], v / np.where(pos, self.b, 1.0)[None, :], 1.0 + (v - self.b[None, :]))
        out = np.full((Z.shape[0], len(self.names)), -np.inf)
        for q in range(len(self.names)):
            sel = self.owner == q
            if np.any(sel):
                out[:, q] = r[:, sel].max(axis=1)
        return np.maximum(out, 0.0)
