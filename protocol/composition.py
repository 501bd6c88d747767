"""Composition: a plant whose input channels are driven by actuators of several suppliers.

With u_p = (u_p^1, ..., u_p^S) and B_p = [B_p^1 ... B_p^S] (the columns of supplier i's channels),
the plant sees the sum of the suppliers' effects, so the one-step prediction error is the sum of
each supplier's own error through its own channel (docs/math.md, "Composition"):

    w_x = w_x^1 + ... + w_x^S,   W_x = W_x^1 + ... + W_x^S   (boxes: half-widths add),
    W_u = W_u^1 x ... x W_u^S,   U_a = U_a^1 x ... x U_a^S,  K_a = diag(K_a^1, ..., K_a^S),

each W^i declared by supplier i from (A_p, B_p^i, T_s, Delta U^i) with the existing error-set
request. This module holds what both nodes need: the case file's ``[composition]`` table (which
supplier drives which input channel; :func:`parse_composition`) and the composition rule itself
(:func:`compose`). The message by which the controller opens its session on the bench of a
composite plant is :class:`protocol.messages.CompositeAcceptance`.

The case file (OEM's side)::

    [composition]
    bench = "tank_rig"               # id of the bench node (true plant and every true actuator)
    [[composition.suppliers]]
    id = "pump_a"                    # the supplier's actuator id (its key expressions)
    inputs = ["v1"]                  # the input channels it drives: names of plant.input_names,
    [[composition.suppliers]]        # or 0-based indices
    id = "pump_b"
    inputs = ["v2"]

Every input channel must be driven by exactly one supplier; ids are distinct valid key chunks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ConfigError
from .constants import MAX_SUPPLIERS
from .keys import check_id

__all__ = ["Supplier", "Composition", "parse_composition", "compose", "COMPOSITION_KEYS", "SUPPLIER_KEYS"]

COMPOSITION_KEYS = ("bench", "suppliers")
SUPPLIER_KEYS = ("id", "inputs", "description")


@dataclass(frozen=True)
class Supplier:
    """One supplier of a composite plant: its actuator id and the plant input channels it drives
    (0-based indices into u_p, in the order of its own actuator's inputs)."""

    id: str
    inputs: tuple[int, ...]
    description: str = ""


@dataclass(frozen=True)
class Composition:
    """The ``[composition]`` table: the bench's id and the suppliers, every channel exactly once."""

    bench: str | None
    suppliers: tuple[Supplier, ...]

    @property
    def m(self) -> int:
        return sum(len(s.inputs) for s in self.suppliers)


def parse_composition(t, input_names: tuple[str, ...], m: int) -> Composition | None:
    """Check the ``[composition]`` table of a case file (None if there is none). Errors name the key."""
    if t is None:
        return None
    if not isinstance(t, dict):
        raise ConfigError("composition: expected a table [composition]")
    extra = sorted(set(t) - set(COMPOSITION_KEYS))
    if extra:
        raise ConfigError(f"unknown key composition.{extra[0]}; known: {', '.join(COMPOSITION_KEYS)}")
    bench = t.get("bench")
    if bench is not None:
        if not isinstance(bench, str):
            raise ConfigError("composition.bench: expected a string (the bench node's id)")
        try:
            check_id(bench, "composition.bench")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    sup = t.get("suppliers")
    if not isinstance(sup, list) or not sup or not all(isinstance(s, dict) for s in sup):
        raise ConfigError("composition.suppliers: expected one or more [[composition.suppliers]] tables, "
                          "each with id and inputs")
    if len(sup) > MAX_SUPPLIERS:
        raise ConfigError(f"composition.suppliers: at most {MAX_SUPPLIERS} suppliers, got {len(sup)}")
    owner: dict[int, str] = {}
    out = []
    for i, s in enumerate(sup):
        where = f"composition.suppliers[{i}]"
        extra = sorted(set(s) - set(SUPPLIER_KEYS))
        if extra:
            raise ConfigError(f"unknown key {where}.{extra[0]}; known: {', '.join(SUPPLIER_KEYS)}")
        sid = s.get("id")
        if not isinstance(sid, str):
            raise ConfigError(f"{where}.id: missing, or not a string (the supplier's actuator id)")
        try:
            check_id(sid, f"{where}.id")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if sid in (x.id for x in out):
            raise ConfigError(f"{where}.id: supplier {sid!r} is listed twice; list each supplier once with all "
                              "its inputs")
        if sid == bench:
            raise ConfigError(f"{where}.id: {sid!r} is also composition.bench; the bench node needs its own id")
        inputs = s.get("inputs")
        if not isinstance(inputs, list) or not inputs:
            raise ConfigError(f"{where}.inputs: expected a non-empty list of input names "
                              f"({', '.join(input_names)}) or 0-based indices")
        idx = []
        for v in inputs:
            if isinstance(v, str):
                if v not in input_names:
                    raise ConfigError(f"{where}.inputs: {v!r} is not an input of the plant; inputs: "
                                      f"{', '.join(input_names)}")
                j = input_names.index(v)
            elif isinstance(v, int) and not isinstance(v, bool):
                if not 0 <= v < m:
                    raise ConfigError(f"{where}.inputs: index {v} is out of range; the plant has {m} input(s), "
                                      f"0..{m - 1}")
                j = v
            else:
                raise ConfigError(f"{where}.inputs: expected input names or 0-based indices, got {v!r}")
            if j in owner:
                raise ConfigError(f"{where}.inputs: input {input_names[j]!r} is already driven by supplier "
                                  f"{owner[j]!r}; every input is driven by exactly one supplier")
            owner[j] = sid
            idx.append(j)
        desc = s.get("description", "")
        if not isinstance(desc, str):
            raise ConfigError(f"{where}.description: expected a string")
        out.append(Supplier(sid, tuple(idx), desc))
    missing = [input_names[j] for j in range(m) if j not in owner]
    if missing:
        raise ConfigError(f"composition.suppliers: input {missing[0]!r} is driven by no supplier; every input "
                          "is driven by exactly one")
    return Composition(bench, tuple(out))


def compose(comp: Composition, n_p: int, parts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(du_max, W_x, W_u) of the composite contract from each supplier's (du_max^i, W_x^i, W_u^i),
    given in the order of ``comp.suppliers``: W_x = sum of the W_x^i (the Minkowski sum of boxes),
    du_max and W_u stacked into the plant's input order."""
    du, wu, wx = np.zeros(comp.m), np.zeros(comp.m), np.zeros(n_p)
    for s, (du_i, wx_i, wu_i) in zip(comp.suppliers, parts, strict=True):
        idx = list(s.inputs)
        du[idx] = np.asarray(du_i, float)
        wu[idx] = np.asarray(wu_i, float)
        wx += np.asarray(wx_i, float)
    return du, wx, wu
