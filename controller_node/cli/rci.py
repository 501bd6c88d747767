"""``controller-node rci``: the RCI set C for a contract whose error sets the supplier declared,
printed as JSON (the facets of an explicit C, or the lifted rows of an implicit one, and the
reachable setpoints).

    controller-node rci --case CASE.toml --du-max-deg 0.3 --wx 0.0178 0.0240 --wu 0.0041
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np

from protocol.cli import ExitCode
from protocol.config import ConfigError

from ..core.constraints import NoRoomError, constraint_set
from ..core.mpc.target import TargetCalculator, TargetError
from ..core.negotiation import Declaration
from ..core.rci.result import RCIError
from ..design.build import model_for, rci_for, signal_widths
from ..design.case import load_case
from .run import du_arg

__all__ = ["cmd_rci"]


def cmd_rci(args) -> int:
    """``controller-node rci`` (the module docstring); returns the exit status."""
    case = load_case(args.case)
    n_p, m = case.plant.n, case.plant.m

    def vec(v, name, k, default=None):
        if v is None:
            return default
        if len(v) != k:
            raise ConfigError(f"{name}: expected {k} value(s), got {len(v)}")
        return np.array(v, float)

    if args.du_max is not None:
        du = du_arg(args.du_max, m, "--du-max", False)
    else:
        if any(u and u.lower() not in ("rad", "radian", "radians") for u in case.plant.input_units):
            raise ConfigError("--du-max-deg: degrees are for angle commands; use --du-max in the command's unit")
        du = du_arg(args.du_max_deg, m, "--du-max-deg", True)
    wx = vec(args.wx, "--wx", n_p, np.zeros(n_p))
    wu = vec(args.wu, "--wu", m, np.zeros(m))
    gain = vec(args.dc_gain, "--dc-gain", m)
    if gain is not None and np.any(gain == 0):
        raise ConfigError("--dc-gain: every entry must be nonzero")
    if (args.ua_min is None) != (args.ua_max is None):
        raise ConfigError("--ua-min and --ua-max: give both (the actuator's declared range U_a) or neither")
    ua_lo, ua_hi = vec(args.ua_min, "--ua-min", m), vec(args.ua_max, "--ua-max", m)
    if ua_lo is not None and np.any(ua_lo >= ua_hi):
        raise ConfigError("--ua-min: must be < --ua-max in every entry")
    if args.method:
        case = replace(case, rci_method=args.method)
    model = model_for(case, Declaration(ua_lo, ua_hi, gain))
    lim = case.limits(gain, None if ua_lo is None else (ua_lo, ua_hi))
    try:
        cs = constraint_set(model, lim, du, wx, wu)
        res = rci_for(case, progress=args.verbose)(cs)
    except NoRoomError as exc:
        raise ConfigError(f"--wu: {exc}") from None
    except RCIError as exc:
        print(json.dumps({"outcome": exc.code.lower(), "certified": False, "message": str(exc)}, indent=1))
        return ExitCode.NEGOTIATION
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    lifted = res.C.is_lifted
    # "empty": the set computed is empty; "proven_empty": C itself is (the exact set), otherwise
    # the outcome is "no_certificate" (an empty inner approximation proves nothing about C)
    doc = {"outcome": ("empty" if res.proven_empty else "no_certificate") if res.empty else "certified",
           "rci_method": res.method, "note": res.note, "empty": res.empty, "proven_empty": res.proven_empty, "certified": bool(res.certified), "iterations": res.iterations,
           # JSON has no infinity: the margin of an empty set (-inf) is written as null
           "margin": res.margin if math.isfinite(res.margin) else None, "seconds": res.seconds,
           "state": list(case.plant.state_names) + [f"v_{u}" for u in case.plant.input_names]}
    if not lifted:
        doc["facets"] = res.C.n_rows
    if not res.empty:
        try:
            tc = TargetCalculator(model, res.C, case.references, case.weights, signal_widths(case))
        except TargetError as exc:
            raise ConfigError(f"{args.case}: {exc}") from None
        doc["reachable_setpoints"] = {s.name: {"min": _num(lo), "max": _num(hi)}
                                      for s, (lo, hi) in zip(case.references, tc.reachable_ranges())}
        first = case.references[0]
        doc["max_equilibrium"] = doc["reachable_setpoints"][first.name]["max"]
        if lifted:
            A_x, A_z, b = res.C.lifted()
            doc["rows"] = int(b.size)
            doc.update({"A_x": A_x.tolist(), "A_z": A_z.tolist(), "b": b.tolist()})
        else:
            doc["A"] = res.C.A.tolist()
            doc["b"] = res.C.b.tolist()
    print(json.dumps(doc, indent=1))
    return 0


def _num(x):
    return float(x) if math.isfinite(x) else None
