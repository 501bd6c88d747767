"""``make reproduce``: the paper's case study in one process (negotiation, sets, MPC, truth).

For every Delta u_max of the case (0.1 ... 0.5 degree) the robust design runs Algorithm 1 against
the actuator's model through an in-process port, builds C with the declared W_x, W_u, and drives
the true cascade (bench) with the MPC; the nominal design (control invariant set, no error sets,
Delta u_max = 0.3 degree) is driven with the same true actuator; the robust-intersample design
(every contract) keeps the constraints at every time t, not only at the sampling instants
(docs/math.md, "Constraints between samples"). Writes Figs. 2-5 and summary.json to --out.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from actuator_node.bench import Bench, TruthMonitor, load_bench_case
from actuator_node.model import ActuatorModel, load_actuator
from actuator_node.port import LocalActuatorPort
from controller_node.case import CaseConfig, load_case
from controller_node.design import DESIGNS, build_controller, negotiate_design
from controller_node.loop import Observation, drive
from controller_node.negotiation import NegotiationError
from controller_node.report import print_table, run_record, write_figures, write_summary
from protocol.config import ConfigError

log = logging.getLogger("reproduce")

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CASE = ROOT / "cases" / "vehicle_steering.toml"
DEFAULT_ACTUATOR = ROOT / "cases" / "steering_actuator.toml"


class LocalBench:
    """The bench in the same process, as a :class:`controller_node.loop.PlantPort`; it also keeps
    the truth (fine-grid plant input and outputs) for the figures."""

    def __init__(self, case: CaseConfig, actuator: ActuatorModel, substeps: int):
        self.bc = load_bench_case(case.path)
        self.actuator, self.substeps = actuator, substeps

    def reset(self, loop_id: str) -> Observation:
        self.bench = Bench(self.bc.plant, self.actuator, self.bc.ts, substeps=self.substeps)
        self.monitor = TruthMonitor(self.bc.check)
        self.out: list[dict] = []
        return Observation(0, self.bench.x_p, self.bench.u_prev.copy())

    def apply(self, loop_id: str, k: int, u) -> Observation:
        out = self.bench.apply(u)
        self.monitor.update(out)
        self.out.append(out)
        return Observation(self.bench.k, self.bench.x_p, self.bench.u_prev.copy())

    def truth(self) -> dict:
        m = self.monitor
        return {"violations": m.violations, "max_constraint_ratio": float(m.max_ratio.max()),
                "intersample_max_ratio": float(m.inter_ratio.max()), "names": list(self.bc.names),
                "max_ratio_by_quantity": m.max_ratio.tolist(), "intersample_ratio_by_quantity": m.inter_ratio.tolist()}

    def truth_trace(self, t: np.ndarray) -> dict:
        sub, ts = self.substeps, self.bc.ts
        y0, u0 = self.out[0]["y_p"], self.out[0]["u_p"]
        return {
            "view": "truth",
            "y_p": np.array([o["y_p"] for o in self.out]),
            "t_fine": np.concatenate([[0.0], (t[:, None] + ts * np.arange(1, sub + 1)[None, :] / sub).ravel()]),
            "y_p_fine": np.vstack([y0[None, :]] + [o["y_p_fine"] for o in self.out]),
            "u_p_fine": np.vstack([u0[None, :]] + [o["u_p_fine"] for o in self.out]),
        }


def loop_name(case: CaseConfig, design: str, du_max: np.ndarray) -> str:
    if case.contracts_unit == "deg":
        return f"{design}-{np.rad2deg(du_max[0]):.2f}deg"
    return f"{design}-" + "-".join(f"{v:.4g}" for v in du_max)


def run_design(case: CaseConfig, actuator: ActuatorModel, du_max: np.ndarray, design: str, substeps: int = 30,
               port=None) -> dict:
    """Negotiate, build C and the MPC, and simulate one design; returns a run record."""
    port = LocalActuatorPort(actuator) if port is None else port   # a composite case brings its own
    model, neg = negotiate_design(case, port, du_max, design)
    d = build_controller(case, model, neg, design)
    bench = LocalBench(case, actuator, substeps)
    trace = drive(d.loop, bench, loop_name(case, design, du_max), case.steps)
    trace.update(bench.truth_trace(trace["t"]))
    return run_record(design, neg, d.mpc, d.loop, trace, bench.truth(), case, d.mpc_setup_seconds)


def reproduce(out: Path, case_path: Path = DEFAULT_CASE, actuator_path: Path | None = DEFAULT_ACTUATOR,
              substeps: int = 30, designs=("robust", "nominal", "robust-intersample", "switching")) -> dict:
    case = load_case(case_path)
    if actuator_path is None:       # a composite case: the suppliers' files (casestudy.composition)
        from casestudy.composition import local_parts

        actuator, make_port = local_parts(case_path)
    else:
        actuator, make_port = load_actuator(actuator_path), None
    out.mkdir(parents=True, exist_ok=True)
    plan = ([("robust", du) for du in case.du_max_list] if "robust" in designs else []) + \
           ([("nominal", case.nominal_du_max)] if "nominal" in designs and case.nominal_du_max is not None else []) + \
           ([("robust-intersample", du) for du in case.du_max_list] if "robust-intersample" in designs else [])
    runs: list[dict] = []
    for design, du in plan:
        log.info("%s design, Delta u_max = %s", design, _du_text(case, du))
        runs.append(run_design(case, actuator, du, design, substeps, None if make_port is None else make_port()))
        write_summary(out / "summary.json", case.name, "in-process", runs, complete=False)
    if "switching" in designs and case.switching is not None and make_port is None:
        runs.append(run_switching_design(case, actuator, substeps))
        write_summary(out / "summary.json", case.name, "in-process", runs, complete=False)
    elif "switching" in designs and designs == ("switching",):
        raise ConfigError(f"--designs switching: {case.path} has no [switching] table (docs/cases.md)")
    write_figures(out, runs, case)
    from controller_node.switch_figure import write_switching_figures

    write_switching_figures(out, runs, case)
    return write_summary(out / "summary.json", case.name, "in-process", runs)


def run_switching_design(case: CaseConfig, actuator: ActuatorModel, substeps: int = 30) -> dict:
    """The case's switching design ([switching], issue 9) against the true cascade, with its two
    fixed contracts on the same reference (controller_node.switch_loop.run_switching)."""
    from controller_node.switch_loop import run_switching

    sw = case.switching
    log.info("switching design, Delta u_max = %s <-> %s", _du_text(case, sw.du_fast), _du_text(case, sw.du_slow))
    bench = LocalBench(case, actuator, substeps)
    rec, _ = run_switching(case, LocalActuatorPort(actuator), bench, lambda _: bench.truth(), "switching")
    return rec


def _du_text(case: CaseConfig, du) -> str:
    if case.contracts_unit == "deg":
        return f"{np.rad2deg(du[0]):.2f} deg"
    units = case.plant.input_units
    return ", ".join(f"{v:g}{(' ' + units[j]) if units and units[j] else ''}" for j, v in enumerate(du))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m casestudy.reproduce", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results"), help="output folder (default: results)")
    ap.add_argument("--case", type=Path, default=DEFAULT_CASE,
                    help="controller's case file (TOML), or a shipped case's name (e.g. maglev)")
    ap.add_argument("--actuator", type=Path, default=None,
                    help="actuator model (TOML); default: the case's cases/<name>_actuator.toml")
    ap.add_argument("--substeps", type=int, default=30, help="fine-grid points per period (default 30)")
    ap.add_argument("--designs", default="robust,nominal,robust-intersample,switching",
                    help="any of robust, nominal, robust-intersample (the robust design with the constraints "
                         "at every t, not only at the sampling instants), switching (the case's [switching] "
                         "design, if it has one); default all")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    try:
        if args.substeps < 1:
            raise ConfigError(f"--substeps: must be >= 1, got {args.substeps}")
        case_path, act_path = resolve_case(args.case, args.actuator)
        designs = tuple(d.strip() for d in args.designs.split(",") if d.strip())
        if not designs or any(d not in DESIGNS + ("switching",) for d in designs):
            raise ConfigError(f"--designs: expected any of {', '.join(DESIGNS + ('switching',))}, got {args.designs!r}")
        doc = reproduce(args.out, case_path, act_path, args.substeps, designs)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except NegotiationError as exc:   # no contract: what finished is in summary.json already
        print(f"error: negotiation failed: {exc}", file=sys.stderr)
        return 4
    print_table(doc)
    print(f"wrote {args.out}/summary.json and the figures")
    return 0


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
    from casestudy.composition import composition_of, supplier_files

    if composition_of(p) is not None:   # several suppliers: their files (checked here), no single one
        supplier_files(p)
        return p, None
    raise ConfigError(f"{p}: no supplier file {p.stem}_actuator.toml beside it; give --actuator")


if __name__ == "__main__":
    sys.exit(main())
