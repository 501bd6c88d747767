"""Where a case's files are: a shipped case by its name, its supplier's file beside it, the
suppliers' files of a composite case (several suppliers, ``[composition]``), and the in-process
parts of a composite case for ``make reproduce``.

A composite case ``cases/NAME.toml`` has one supplier file per supplier id beside it,
``NAME_<id>_actuator.toml`` (the supplier's private model).
"""

from __future__ import annotations

from pathlib import Path

from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from actuator_node.sim.composite import compose_actuators
from controller_node.node.composition import CompositePort
from protocol.casefile import read_case_file
from protocol.composition import Composition
from protocol.config import ConfigError

__all__ = ["ROOT", "DEFAULT_CASE", "DEFAULT_ACTUATOR", "resolve_case", "composition_of", "supplier_files",
           "local_parts"]

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CASE = ROOT / "cases" / "vehicle_steering.toml"
DEFAULT_ACTUATOR = ROOT / "cases" / "steering_actuator.toml"


def resolve_case(case: Path | str, actuator: Path | str | None) -> tuple[Path, Path]:
    """A case file and its supplier file: ``maglev`` means cases/maglev.toml and
    cases/maglev_actuator.toml; the vehicle case's supplier file is cases/steering_actuator.toml."""
    p = Path(case)
    if not p.suffix and not p.exists():
        p = ROOT / "cases" / f"{case}.toml"
        if not p.exists():
            names = sorted(q.stem for q in (ROOT / "cases").glob("*.toml") if not q.stem.endswith("_actuator")
                           and q.stem != "steering_actuator")
            raise ConfigError(f"no shipped case {str(case)!r}; shipped: {', '.join(names)}")
    if actuator is not None:
        return p, Path(actuator)
    for cand in (p.with_name(f"{p.stem}_actuator.toml"), ROOT / "cases" / f"{p.stem}_actuator.toml"):
        if cand.exists():
            return p, cand
    if p.resolve() == DEFAULT_CASE.resolve():
        return p, DEFAULT_ACTUATOR
    if composition_of(p) is not None:   # several suppliers: their files (checked here), no single one
        supplier_files(p)
        return p, None
    raise ConfigError(f"{p}: no supplier file {p.stem}_actuator.toml beside it; give --actuator")


def composition_of(case_path) -> Composition | None:
    """The case's [composition] (None for a plant with one actuator)."""
    return read_case_file(case_path).composition


def supplier_files(case_path, composition: Composition | None = None) -> dict[str, Path]:
    """Each supplier's file, ``<case stem>_<id>_actuator.toml`` beside the case; a ConfigError
    naming the first one missing."""
    p = Path(case_path)
    comp = composition or composition_of(p)
    out = {}
    for s in comp.suppliers:
        f = p.with_name(f"{p.stem}_{s.id}_actuator.toml")
        if not f.exists():
            raise ConfigError(f"{p}: no file {f.name} beside it for supplier {s.id!r} ([composition])")
        out[s.id] = f
    return out


def local_parts(case_path, files: dict | None = None):
    """In process: (the composed true actuator for the bench, a function that makes a fresh
    :class:`~controller_node.node.composition.CompositePort` over one LocalActuatorPort per supplier)."""
    cf = read_case_file(case_path)
    comp = cf.composition
    models = {sid: load_actuator(f) for sid, f in (files or supplier_files(case_path, comp)).items()}
    truth = compose_actuators(comp, models)

    def port():
        return CompositePort(comp, {sid: LocalActuatorPort(a) for sid, a in models.items()}, cf.A.shape[0],
                             cf.input_names)

    return truth, port
