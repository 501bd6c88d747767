"""The short tables the demos print from a ``summary.json`` (the controller's own table is
:func:`controller_node.cli.report.print_table`)."""

from __future__ import annotations

from controller_node.design.case import StepUnit

__all__ = ["print_short_table", "switching_line"]


def print_short_table(doc: dict) -> None:
    """contract, size of C, reachable range of the first reference, violations, max ratio."""
    runs = doc["runs"]
    if not runs:
        return
    ref = next(iter(runs[0]["reachable_setpoints"]))
    unit = runs[0]["reachable_setpoints"][ref].get("unit") or ""
    key = "holdable_setpoints" if runs[0].get("targets") == "holdable" else "reachable_setpoints"
    head = f"{ref} {key.split('_')[0]}" + (f" [{unit}]" if unit else "")
    print(f"\n{'contract':>26} {'C':>12} {head:>24} {'violations':>10} {'max ratio':>9}")
    for r in runs:
        unit = StepUnit(degrees=r.get("du_max_deg") is not None)
        du = unit.text(r["du_max"], fmt="g")
        if r.get("contracts"):   # the switching design: its two contracts
            du = unit.text_pair([c["du_max"] for c in r["contracts"]], fmt="g")
        size = f"{r['rci_facets']} facets" if r["rci_method"] == "exact" else f"{r['rci_facets']} rows (i)"
        rs = r[key][ref]
        rng = "-" if rs["min"] is None or rs["max"] is None else f"[{rs['min']:.4g}, {rs['max']:.4g}]"
        ratio = r["max_constraint_ratio"]
        print(f"{r['design'] + ' ' + du:>26} {size:>12} {rng:>24} {r['violations']:10d} "
              f"{(f'{ratio:9.4f}' if ratio < 100 else f'{ratio:9.2g}')}")


def switching_line(r: dict) -> str:
    """One line on the switching run: switch instants, and its response beside the fixed contracts'."""
    sw = ", ".join(f"{s['from']}->{s['to']} at {s['t']:g} s" for s in r["switches"]) or "none"
    first = r["response"][0] if r["response"] else None
    parts = []
    for c in r["compared"]:
        rt = c["response"][0]["response_time"] if c["response"] else None
        parts.append(f"{c['role']} alone {'never' if rt is None else f'{rt:.1f} s'}")
    mine = "never" if first is None or first["response_time"] is None else f"{first['response_time']:.1f} s"
    req = "" if first is None else f" to {first['requested']:g}"
    return (f"\nswitching: switches {sw}; {r['violations']} violations; response{req}: {mine} "
            f"({', '.join(parts)}); fig6_switching.png")
