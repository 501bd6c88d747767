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

from actuator_node.core.model import ActuatorModel
from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from actuator_node.sim.bench import BenchPort, load_bench_case
from controller_node.cli.figures import write_figures, write_switching_figures
from controller_node.cli.report import print_table, write_summary
from controller_node.core.loop import Trace, drive
from controller_node.core.negotiation import NegotiationError
from controller_node.design.build import build_controller, negotiate_design
from controller_node.design.case import CaseConfig, load_case
from controller_node.design.kinds import DesignKind
from controller_node.design.records import RunRecord, Truth, run_record
from controller_node.design.switching import run_switching
from protocol.cli import ExitCode
from protocol.config import ConfigError

from .cases import DEFAULT_ACTUATOR, DEFAULT_CASE, local_parts, resolve_case

log = logging.getLogger("reproduce")



class LocalBench(BenchPort):
    """The bench in the same process (:class:`actuator_node.sim.bench.BenchPort`) for a case, with
    its truth as the controller's records take it (the verdict, and the fine-grid plant input and
    outputs for the figures)."""

    def __init__(self, case: CaseConfig, actuator: ActuatorModel, substeps: int):
        super().__init__(load_bench_case(case.path), actuator, substeps)
        self.bc = self.case

    def truth(self) -> Truth:
        """The monitor's verdict on the true cascade of the last loop."""
        m = self.monitor
        return Truth(m.violations, float(m.max_ratio.max()), float(m.inter_ratio.max()), tuple(m.max_ratio.tolist()),
                     tuple(m.inter_ratio.tolist()), tuple(self.bc.names))

    def truth_trace(self, trace: Trace) -> Trace:
        """The trace with the true plant input and outputs on the fine grid (``from_truth``)."""
        sub, ts = self.substeps, self.bc.ts
        y0, u0 = self.out[0]["y_p"], self.out[0]["u_p"]
        return trace.with_truth(
            t_fine=np.concatenate([[0.0], (trace.t[:, None] + ts * np.arange(1, sub + 1)[None, :] / sub).ravel()]),
            u_p_fine=np.vstack([u0[None, :]] + [o["u_p_fine"] for o in self.out]),
            y_p_fine=np.vstack([y0[None, :]] + [o["y_p_fine"] for o in self.out]),
            y_p=np.array([o["y_p"] for o in self.out]))


def loop_name(case: CaseConfig, design: DesignKind, du_max: np.ndarray) -> str:
    return f"{design}-{case.step_unit.tag(du_max)}"


def run_design(case: CaseConfig, actuator: ActuatorModel, du_max: np.ndarray, design: DesignKind, substeps: int = 30,
               port=None) -> RunRecord:
    """Negotiate, build C and the MPC, and simulate one design; returns its record."""
    port = LocalActuatorPort(actuator) if port is None else port   # a composite case brings its own
    model, neg = negotiate_design(case, port, du_max, design)
    d = build_controller(case, model, neg, design)
    bench = LocalBench(case, actuator, substeps)
    trace = bench.truth_trace(drive(d.loop, bench, loop_name(case, design, du_max), case.steps))
    return run_record(design, neg, d.mpc, d.loop, trace, bench.truth(), case, d.mpc_setup_seconds)


#: every design make reproduce runs (the switching design where the case has one)
ALL_DESIGNS = tuple(DesignKind)


def reproduce(out: Path, case_path: Path = DEFAULT_CASE, actuator_path: Path | None = DEFAULT_ACTUATOR,
              substeps: int = 30, designs=ALL_DESIGNS) -> dict:
    """The designs of a case against the true cascade in one process; writes the figures and
    summary.json to ``out`` and returns the summary."""
    designs = tuple(DesignKind(d) for d in designs)
    case = load_case(case_path)
    if actuator_path is None:       # a composite case: the suppliers' files (casestudy.cases)
        actuator, make_port = local_parts(case_path)
    else:
        actuator, make_port = load_actuator(actuator_path), None
    out.mkdir(parents=True, exist_ok=True)
    K = DesignKind
    plan = ([(K.ROBUST, du) for du in case.du_max_list] if K.ROBUST in designs else []) + \
           ([(K.NOMINAL, case.nominal_du_max)] if K.NOMINAL in designs and case.nominal_du_max is not None else []) + \
           ([(K.ROBUST_INTERSAMPLE, du) for du in case.du_max_list] if K.ROBUST_INTERSAMPLE in designs else [])
    runs: list[RunRecord] = []
    for design, du in plan:
        log.info("%s design, Delta u_max = %s", design, _du_text(case, du))
        runs.append(run_design(case, actuator, du, design, substeps, None if make_port is None else make_port()))
        write_summary(out / "summary.json", case.name, "in-process", runs, complete=False)
    if K.SWITCHING in designs and case.switching is not None and make_port is None:
        runs.append(run_switching_design(case, actuator, substeps))
        write_summary(out / "summary.json", case.name, "in-process", runs, complete=False)
    elif K.SWITCHING in designs and designs == (K.SWITCHING,):
        raise ConfigError(f"--designs switching: {case.path} has no [switching] table (docs/cases.md)")
    write_figures(out, runs, case)
    write_switching_figures(out, runs, case)
    return write_summary(out / "summary.json", case.name, "in-process", runs)


def run_switching_design(case: CaseConfig, actuator: ActuatorModel, substeps: int = 30) -> RunRecord:
    """The case's switching design ([switching]) against the true cascade, with its two fixed
    contracts on the same reference (:func:`controller_node.design.switching.run_switching`)."""
    sw = case.switching
    log.info("switching design, Delta u_max = %s <-> %s", _du_text(case, sw.du_fast), _du_text(case, sw.du_slow))
    bench = LocalBench(case, actuator, substeps)
    rec, _ = run_switching(case, LocalActuatorPort(actuator), bench, lambda _: bench.truth(), "switching")
    return rec


def _du_text(case: CaseConfig, du) -> str:
    if case.step_unit.degrees:
        return case.step_unit.text(du, fmt_deg=".2f")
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
        try:
            designs = tuple(DesignKind.parse_list(args.designs))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        doc = reproduce(args.out, case_path, act_path, args.substeps, designs)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    except NegotiationError as exc:   # no contract: what finished is in summary.json already
        print(f"error: negotiation failed: {exc}", file=sys.stderr)
        return ExitCode.NEGOTIATION
    print_table(doc)
    print(f"wrote {args.out}/summary.json and the figures")
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
