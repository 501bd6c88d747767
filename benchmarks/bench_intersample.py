"""What the constraints between samples cost in reachable setpoints (docs/math.md, "Constraints
between samples"): for every shipped case and contract, the range of the first reference's
equilibria (the column ``make reproduce`` prints: holdable targets where the case says so, else
equilibria in C) for the paper's robust design and for ``robust-intersample``.

Both designs get the same RCI budget (twice ``rci_max_seconds``, what the intersample design
gets), so that the comparison is not one of RCI methods: with the case's own budget the maglev's
robust design falls back to the implicit inner approximation for 0.03 and 0.05 A.

    .venv/bin/python -m benchmarks.bench_intersample            # all shipped cases
    .venv/bin/python -m benchmarks.bench_intersample servo      # one
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from actuator_node.core.port import LocalActuatorPort
from actuator_node.files import load_actuator
from controller_node.core.mpc.target import TargetCalculator
from controller_node.core.negotiation import negotiate
from controller_node.design.build import model_for, rci_for
from controller_node.design.case import load_case
from controller_node.design.kinds import INTERSAMPLE_GRID

ROOT = Path(__file__).resolve().parent.parent
CASES = {"vehicle_steering": "steering_actuator", "servo": "servo_actuator",
         "quadruple_tank": "quadruple_tank_actuator", "maglev": "maglev_actuator"}


def reference_range(case, model, neg) -> tuple[float, float]:
    hold = neg.constraints if case.targets == "holdable" else None
    return TargetCalculator(model, neg.rci.C, case.references, hold=hold).reachable_ranges()[0]


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING)
    names = (argv if argv is not None else sys.argv[1:]) or list(CASES)
    print(f"{'case':16} {'du_max':>10} {'ref':>9} {'robust':>20} {'robust-intersample':>20} {'cost':>7} {'s':>6}")
    for name in names:
        case = load_case(ROOT / "cases" / f"{name}.toml")
        port = LocalActuatorPort(load_actuator(ROOT / "cases" / f"{CASES[name]}.toml"))
        decl = port.declare()
        model = model_for(case, decl)
        ref = case.references[0].name
        for du in case.du_max_list:
            out, t0 = [], time.perf_counter()
            for inter in (None, INTERSAMPLE_GRID):
                neg = negotiate(port, model, du_bar=du, limits=case.limits(decl.dc_gain), declaration=decl,
                                rci=rci_for(case, False, 2.0), intersample=inter)
                lo, hi = reference_range(case, model, neg)
                out.append((lo, hi, "i" if neg.rci.method == "implicit" else " "))
            (lo0, hi0, m0), (lo1, hi1, m1) = out
            cost = 1.0 - (hi1 - lo1) / (hi0 - lo0)
            du_txt = ",".join(f"{v:.4g}" for v in du)
            print(f"{name:16} {du_txt:>10} {ref:>9} {f'[{lo0:.4g}, {hi0:.4g}]{m0}':>20} "
                  f"{f'[{lo1:.4g}, {hi1:.4g}]{m1}':>20} {100 * cost:6.1f}% {time.perf_counter() - t0:6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
