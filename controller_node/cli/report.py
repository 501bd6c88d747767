"""``summary.json`` and the table the command lines print, from the run records
(:class:`controller_node.design.records.RunRecord`). :func:`write_summary` is called after every
run, so a run stopped half-way leaves its completed contracts in ``summary.json``
(``"complete": false``).
"""

from __future__ import annotations

import json
from pathlib import Path

from ..design.case import StepUnit
from ..design.records import RunRecord, jsonable

__all__ = ["write_summary", "print_table"]


def write_summary(path: Path, case: str, transport: str, runs: list[RunRecord], extra: dict | None = None,
                  complete: bool = True) -> dict:
    """Write ``summary.json`` atomically (a run stopped half-way keeps what it had); returns it."""
    doc = {"case": case, "transport": transport, "complete": complete, "runs": [r.to_json() for r in runs]}
    if extra:
        doc.update(extra)
    doc = jsonable(doc)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)
    return doc


def print_table(doc: dict, file=None) -> None:
    """One line per run: contract, error sets, C, reachable range of the first reference, verdicts."""
    runs = doc["runs"]
    if not runs:
        return
    ref = next(iter(runs[0].get("reachable_setpoints", {})), None)
    key = "holdable_setpoints" if runs[0].get("targets") == "holdable" else "reachable_setpoints"
    dw = max([8] + [len(r["design"]) for r in runs])
    print(f"{'design':{dw}} {'du_max':>14} {'W_x':>22} {'W_u':>14} {'C':>9} {'C ms':>7} "
          f"{(ref or 'ref') + (' holdable' if key.startswith('hold') else ' range'):>20} {'viol':>4} {'max ratio':>9} {'inter':>6} {'infeas':>6}", file=file)
    for r in runs:
        unit = StepUnit(degrees=r.get("du_max_deg") is not None)
        du = unit.compact(r["du_max"])
        if r.get("contracts"):      # the switching design: fast/far-reaching (W, C: the latter's)
            du = unit.compact_pair([c["du_max"] for c in r["contracts"]])
        wx = ", ".join(f"{w:.4g}" for w in r["W_x"])
        wu = ", ".join(f"{w:.4g}" for w in r["W_u"])
        kind = "" if r["rci_method"] == "exact" else "i"
        rs = r.get(key, {}).get(ref, {})
        lo, hi = rs.get("min"), rs.get("max")
        rng = "-" if lo is None or hi is None else f"[{lo:.4g}, {hi:.4g}]"
        print(f"{r['design']:{dw}} {du:>14} {wx:>22} {wu:>14} {r['rci_facets']:>8d}{kind or ' '} "
              f"{1e3 * r['rci_seconds']:7.1f} {rng:>20} {r['violations']:4d} {_ratio(r['max_constraint_ratio']):>9} "
              f"{_ratio(r['intersample_max_ratio'], 3):>6} {r['infeasible_steps']:6d}", file=file)


def _ratio(x: float, digits: int = 4) -> str:
    return f"{x:.{digits}f}" if x < 100 else f"{x:.2g}"
