"""The supplier's files, read strictly: the private actuator file (:func:`load_actuator`) and the
menu of disclosure control (:func:`load_menu`). Every error is a one-line ConfigError naming the
file and the field; unknown keys are refused (a misspelt ``dc_gain`` must not silently mean unit
gain). The model's own checks (Hurwitz, the dc gain) are :meth:`ActuatorModel.from_matrices`'."""

from __future__ import annotations

import math
from pathlib import Path

from protocol.config import ConfigError, load_toml, state_space, table, vector
from protocol.constants import MAX_OFFERS

from .core.errors import ModelError
from .core.model import KNOWN_KEYS, ActuatorModel

__all__ = ["load_actuator", "load_menu"]


def load_actuator(path: str | Path) -> ActuatorModel:
    """Load ``[actuator]`` (``A``, ``B``, ``C``, optional ``D``, ``u_min``, ``u_max``, optional
    ``dc_gain``, ``description``, ``source``) from TOML; unknown keys are refused."""
    doc = load_toml(path)
    t = table(doc, "actuator", f"{path}: ")
    extra = sorted(set(t) - KNOWN_KEYS)
    if extra:
        raise ConfigError(f"{path}: unknown field actuator.{extra[0]} (known: {', '.join(sorted(KNOWN_KEYS))})")
    for key in ("description", "source"):
        if key in t and not isinstance(t[key], str):
            raise ConfigError(f"{path}: actuator.{key}: expected a string (free text), got {type(t[key]).__name__}")
    try:
        # the TOML values as numbers first (no booleans, strings or ragged rows), then the model
        A, B, C, D = state_space(t.get("A"), t.get("B"), t.get("C"), t.get("D"), "actuator.", D_default_zero=True)
        lo, hi, k = (None if t.get(key) is None else vector(t[key], f"actuator.{key}", B.shape[1])
                     for key in ("u_min", "u_max", "dc_gain"))
        return ActuatorModel.from_matrices(A, B, C, D, lo, hi, dc_gain=k)
    except (ConfigError, ModelError) as exc:
        raise ConfigError(f"{path}: {exc}") from None


def load_menu(path: str | Path, m: int) -> tuple[tuple[float, tuple[float, ...]], ...]:
    """Read a menu file: ``[[offer]]`` tables with ``ts`` (s, > 0) and ``du_max`` (m entries > 0,
    command units). Unknown keys are refused."""
    doc = load_toml(path)
    extra = sorted(set(doc) - {"offer"})
    if extra:
        raise ConfigError(f"{path}: unknown table {extra[0]!r} (a menu has [[offer]] entries only)")
    offers = doc.get("offer")
    if not isinstance(offers, list) or not offers:
        raise ConfigError(f"{path}: no [[offer]] entries (each has ts = seconds and du_max = [one per input])")
    if len(offers) > MAX_OFFERS:
        raise ConfigError(f"{path}: {len(offers)} offers, at most {MAX_OFFERS}")
    out = []
    for i, o in enumerate(offers):
        where = f"{path}: offer {i + 1}"
        if not isinstance(o, dict) or set(o) - {"ts", "du_max"} or not {"ts", "du_max"} <= set(o):
            raise ConfigError(f"{where}: expected exactly the keys ts and du_max, got "
                              f"{sorted(o) if isinstance(o, dict) else o!r}")
        ts, du = o["ts"], o["du_max"]
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not (math.isfinite(ts) and ts > 0):
            raise ConfigError(f"{where}: ts must be a number of seconds > 0, got {ts!r}")
        if (not isinstance(du, list) or len(du) != m
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
                           for v in du)):
            raise ConfigError(f"{where}: du_max must be {m} number(s) > 0 (one per input), got {du!r}")
        out.append((float(ts), tuple(float(v) for v in du)))
    return tuple(out)
