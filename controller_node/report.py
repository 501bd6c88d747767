"""Figures, tables and ``summary.json`` of a case study, with the case's own names and units.

A run record (:func:`run_record`) is a dict with the summary keys plus ``trace``: arrays over the
sampling instants (``t``, ``x_p``, ``u``, ``du``, ``reference``, ``target``, and the plant input
and outputs on a fine grid, ``t_fine``, ``u_p_fine``, ``y_p_fine``: the truth in one process, the
controller's own view over Zenoh) and ``rai_section`` (vertices of the C_Delta_u section for the
section figure). :func:`write_summary` is called after every run, so a run stopped half-way leaves
its completed contracts in ``summary.json`` (``"complete": false``).

Figures (file names from ``[report]`` in the case file, else the defaults below):
``fig2_states.png`` the states with references and bounds; ``fig3_inputs.png`` every input and its
step change with the contract's bound; ``fig4_outputs.png`` the constrained outputs that are not
states, with the nominal design in gray; ``fig5_rai_section.png`` sections of C_Delta_u in the
plane (equilibrium of the first reference, Delta u_1).
"""

from __future__ import annotations

import json
import math
from collections import deque
from pathlib import Path

import numpy as np

from protocol.messages import VIOLATION_TOL

__all__ = ["run_record", "write_summary", "write_figures", "rai_section", "VIOLATION_TOL",
           "print_table", "controller_view", "FIGURES", "figure_names"]

#: default figure file names (``[report]`` in a case file overrides them)
FIGURES = {"states_figure": "fig2_states.png", "inputs_figure": "fig3_inputs.png",
           "outputs_figure": "fig4_outputs.png", "section_figure": "fig5_rai_section.png"}


def figure_names(case) -> dict[str, str]:
    return {**FIGURES, **(getattr(case, "report", None) or {})}


def rai_section(L_A: np.ndarray, L_b: np.ndarray, e_dir: np.ndarray, n: int) -> np.ndarray:
    """Vertices of {(s, Delta u_1) : (s e_dir, Delta u_1, 0, ...) in C_Delta_u} (section figure)."""
    from .polytope import Polytope  # local: plotting helpers only

    A2 = np.column_stack([L_A[:, :n] @ e_dir, L_A[:, n]])
    P = Polytope.from_halfspaces(A2, L_b)
    if P.is_empty():
        return np.zeros((0, 2))
    try:
        V = P.vertices()
    except Exception:   # an unbounded or degenerate section is only not drawn
        return np.zeros((0, 2))
    c = V.mean(axis=0)
    order = np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))
    return V[order]


def c_section(neg, model, e_dir: np.ndarray) -> np.ndarray:
    """The section figure's vertices of the contract's C_Delta_u along the equilibrium direction
    ``e_dir`` (:func:`rai_section`; an explicit C only). Shared with the live view."""
    from .invariance import admissible_inputs

    L = admissible_inputs(neg.constraints, neg.rci.C)
    return rai_section(L.A, L.b, e_dir, model.n)


def _by(names, values) -> dict:
    return {str(k): float(v) for k, v in zip(names, np.asarray(values, float).ravel())}


def _unit_dir(target) -> np.ndarray | None:
    """An equilibrium direction along which the first referenced signal grows by 1."""
    if target._line is not None:
        return target._line[0]
    N, c = target.N, target.Cs[0]
    g = c @ N
    if np.linalg.norm(g) < 1e-12:
        return None
    th = g / (g @ g)
    return N @ th


def run_record(design: str, neg, mpc, loop, trace: dict, truth: dict, case, mpc_setup: float,
               target=None) -> dict:
    """One entry of ``summary.json`` (plus the trace and the section, kept out of the JSON).

    ``truth`` holds the true constraint checks (from the bench): ``violations``,
    ``max_constraint_ratio``, ``intersample_max_ratio``, ``max_ratio_by_quantity``,
    ``intersample_ratio_by_quantity`` (outputs, inputs, bounded states, general rows), and
    optionally ``names`` of those quantities.
    """
    c, rci, model = neg.contract, neg.rci, loop.model
    target = target if target is not None else loop.target
    P = case.plant
    method = getattr(rci, "method", "exact")
    names = list(truth.get("names") or (list(P.output_names) + list(P.input_names)))
    robust = design.startswith("robust")
    in_deg = case.contracts_unit == "deg"
    rec = {"design": design}
    spec = getattr(neg.constraints, "intersample", None)
    # the constraints hold at every t (issue 9): only the intersample design says so
    rec["intersample_guarantee"] = spec is not None
    if spec is not None:
        rec["W_x_inter"], rec["W_u_inter"] = spec.W_x_inter, spec.W_u_inter
        rec["intersample_grid"], rec["intersample_margin"] = spec.grid, spec.margin
    if in_deg:
        rec["du_max_deg"] = float(np.rad2deg(c.du_max[0]))
        rec["du_max_rad"] = c.du_max
    else:
        rec["du_max_deg"] = None
    rec.update({
        "du_max": c.du_max,
        "du_max_by_input": _by(P.input_names, c.du_max),
        "input_units": list(P.input_units),
        "W_x": c.W_x if robust else np.zeros_like(c.W_x),
        "W_u": c.W_u if robust else np.zeros_like(c.W_u),
        "W_x_by_state": _by(P.state_names, c.W_x if robust else np.zeros_like(c.W_x)),
        "W_u_by_input": _by(P.input_names, c.W_u if robust else np.zeros_like(c.W_u)),
        "W_x_declared": c.W_x,
        "W_u_declared": c.W_u,
        "W_x_paper": c.W_x_paper,
        "dc_gain": None if model.sampled.plant.input_gain is None else model.sampled.plant.input_gain,
        "rci_method": method,
        "rci_note": getattr(rci, "note", ""),
        "certified": bool(rci.certified),
        "rci_margin": rci.margin,
        "rci_facets": int(rci.C.n_rows),
        "rci_seconds": rci.seconds,
        "rci_iterations": rci.iterations,
    })
    from .target import TargetCalculator

    in_C = TargetCalculator(model, rci.C, case.references).reachable_ranges()
    held = TargetCalculator(model, rci.C, case.references, hold=neg.constraints).reachable_ranges()
    # reachable: equilibria in C; holdable: equilibria the loop can keep robustly (x_e in C ~ W_x,
    # Delta u = 0 admissible), the targets when the case says [reference] targets = "holdable"
    rec["reachable_setpoints"] = {
        s.name: {"min": lo, "max": hi, "unit": case.unit(s.name), "kind": s.kind}
        for s, (lo, hi) in zip(case.references, in_C)}
    rec["holdable_setpoints"] = {s.name: {"min": lo, "max": hi} for s, (lo, hi) in zip(case.references, held)}
    rec["targets"] = "holdable" if getattr(target, "hold", False) else "in_C"
    for s, (lo, hi) in zip(case.references, in_C):
        rec[f"max_equilibrium_{s.name}"] = hi
    rec["unreachable_requests"] = [
        {"t": float(t), "requested": _by(case.signal_names(), r), "nearest_reachable": _by(case.signal_names(), v)}
        for t, r, v in loop.unreachable]
    rec.update({
        "violations": int(truth["violations"]),
        "max_constraint_ratio": float(truth["max_constraint_ratio"]),
        "max_constraint_ratio_by_quantity": _by(names, truth["max_ratio_by_quantity"]),
        "intersample_max_ratio": float(truth["intersample_max_ratio"]),
        "intersample_max_ratio_by_quantity": _by(names, truth["intersample_ratio_by_quantity"]),
        "infeasible_steps": loop.infeasible_steps,
        "steps_outside_C": loop.left_C_steps,
        "mpc_rows": mpc.rows,
        "mpc_rows_unpruned": mpc.rows_full,
        "mpc_solver": getattr(mpc, "solver", "piqp"),
        "mpc_setup_seconds": mpc_setup,
        "mpc_prune_seconds": getattr(mpc, "prune_seconds", None),
        "negotiation_rounds": len(neg.attempts),
        "negotiation_seconds": neg.seconds,
    })
    if hasattr(rci.C, "lifted") and method == "implicit":
        A_x, A_z, b = rci.C.lifted()
        rec["rci"] = {"A_x": A_x, "A_z": A_z, "b": b}
    else:
        rec["rci"] = {"A": rci.C.A, "b": rci.C.b}
    rec["trace"] = trace
    e = _unit_dir(target)
    sec = np.zeros((0, 2))
    if e is not None and method != "implicit":
        sec = c_section(neg, model, e)
    rec["rai_section"] = sec
    return rec


def controller_view(trace: dict, C_p: np.ndarray, D_p: np.ndarray) -> dict:
    """Figure data from what the controller knows: its commands and the measured x_p. At a
    sampling instant it models the plant input as the previous command v(k) (the true actuator
    output never crosses the wire). ``C_p``, ``D_p`` of the model in command units."""
    t, x, v = trace["t"], trace["x_p"], trace["v"]
    y = x @ C_p.T + v @ D_p.T
    return {"t_fine": t, "u_p_fine": trace["u"], "y_p_fine": y, "y_p": y, "view": "controller"}


def _jsonable(x):
    """x as plain JSON values: arrays to lists, NaN and infinity to None (JSON has neither).
    Shared by ``summary.json`` and the live view (:func:`controller_node.view.strict`)."""
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return _jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, deque)):
        return [_jsonable(v) for v in x]
    return x


def write_summary(path: Path, case: str, transport: str, runs: list[dict], extra: dict | None = None,
                  complete: bool = True) -> dict:
    """Write ``summary.json`` atomically (a run stopped half-way keeps what it had)."""
    doc = {"case": case, "transport": transport, "complete": complete,
           "runs": [{k: v for k, v in r.items() if k not in ("trace", "rai_section")} for r in runs]}
    if extra:
        doc.update(extra)
    doc = _jsonable(doc)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)
    return doc


def _clip(ax, lo: float, hi: float) -> None:
    """Keep a diverging trajectory (a nominal design that lost the plant) from flattening the
    axes: at most twice the constraint's span beyond it, when the bounds are finite."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return
    span = hi - lo
    y0, y1 = ax.get_ylim()
    if y0 < lo - 2 * span or y1 > hi + 2 * span:
        ax.set_ylim(max(y0, lo - 2 * span), min(y1, hi + 2 * span))


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def write_figures(out: Path, runs: list[dict], case, *_legacy) -> list[Path]:
    """The four figures of the case (see the module docstring); ``case`` is a CaseConfig."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    fig_names = figure_names(case)
    P = case.plant
    robust = [r for r in runs if r["design"] == "robust"]
    nominal = [r for r in runs if r["design"] == "nominal"]
    shown = robust or nominal
    if not shown:
        return []
    cmap = plt.get_cmap("viridis")
    colors = {id(r): cmap(i / max(1, len(robust) - 1) * 0.9) for i, r in enumerate(robust)}
    in_deg = case.contracts_unit == "deg"
    files = []

    def du_show(x):
        return np.rad2deg(x) if in_deg else np.asarray(x)

    du_unit = "deg" if in_deg else None

    def label(r):
        d = r["du_max"]
        txt = f"{r['du_max_deg']:.1f} deg" if in_deg else ", ".join(f"{v:.3g}" for v in np.ravel(d))
        return txt + (" (nominal)" if r["design"] == "nominal" else "")

    def style(r):
        if r["design"] == "nominal":
            return dict(color="0.55", lw=1.2, ls="-")
        return dict(color=colors[id(r)], lw=1.3)

    view = shown[0]["trace"].get("view", "truth")
    ref_of = {s.name: j for j, s in enumerate(case.references)}

    # states, with references and bounds
    n = P.n
    fig, ax = plt.subplots(n, 1, figsize=(7, 1.9 * n + 1.5), sharex=True, squeeze=False)
    ax = ax[:, 0]
    for r in robust or nominal:
        tr = r["trace"]
        for i in range(n):
            ax[i].step(tr["t"], tr["x_p"][:, i], where="post", label=label(r) if i == 0 else None, **style(r))
    tr0 = shown[0]["trace"]
    for i, nm in enumerate(P.state_names):
        if nm in ref_of:
            ref = np.atleast_2d(np.asarray(tr0["reference"], float).T).T
            ax[i].step(tr0["t"], ref[:, ref_of[nm]], where="post", color="k", ls="--", lw=1, label="reference")
            ax[i].legend(fontsize=7)
        for lim in (case.x_lo[i], case.x_hi[i]):
            if np.isfinite(lim):
                ax[i].axhline(lim, color="r", ls="--", lw=0.8)
        if nm in P.output_names:
            j = P.output_names.index(nm)
            for lim in (case.y_lo[j], case.y_hi[j]):
                if np.isfinite(lim) and np.allclose(P.C[j], np.eye(n)[i]) and not np.any(P.D[j]):
                    ax[i].axhline(lim, color="r", ls="--", lw=0.8)
        _clip(ax[i], case.x_lo[i], case.x_hi[i])
        ax[i].set_ylabel(_label(nm, P.state_units[i] if P.state_units else ""))
    ax[-1].set_xlabel("t [s]")
    ax[0].legend(fontsize=7, ncol=3)
    fig.suptitle(f"{case.name}: states for each contract" + (" (robust design)" if robust else ""))
    fig.tight_layout()
    files.append(out / fig_names["states_figure"])
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    # inputs and their step changes
    m = P.m
    fig, ax = plt.subplots(2 * m, 1, figsize=(7, 2.4 * m + 1.5 + 1.2 * m), sharex=True, squeeze=False)
    ax = ax[:, 0]
    gain = next((np.asarray(r["dc_gain"], float) for r in shown if r.get("dc_gain") is not None), None)
    for r in shown:
        tr = r["trace"]
        # with a declared dc gain K_a the true plant input is in the plant's unit: shown as u_p / K_a,
        # in the command's unit, like the commands and their bounds
        k = np.ones(m) if r.get("dc_gain") is None else np.asarray(r["dc_gain"], float)
        for j in range(m):
            if tr.get("view", "truth") == "truth":
                ax[2 * j].plot(tr["t_fine"], tr["u_p_fine"][:, j] / k[j], label=label(r) if j == 0 else None,
                               **style(r))
            else:
                ax[2 * j].step(tr["t_fine"], tr["u_p_fine"][:, j], where="post",
                               label=label(r) if j == 0 else None, **style(r))
            ax[2 * j + 1].step(tr["t"], du_show(tr["du"][:, j]), where="post", **style(r))
            bound = du_show(np.ravel(r["du_max"])[j])
            ax[2 * j + 1].axhline(bound, color=style(r)["color"], ls="--", lw=0.7)
            ax[2 * j + 1].axhline(-bound, color=style(r)["color"], ls="--", lw=0.7)
    u_lo, u_hi = case.input_range(gain)
    for j, nm in enumerate(P.input_names):
        unit = P.input_units[j] if P.input_units else ""
        for lim in (u_lo[j], u_hi[j]):
            if np.isfinite(lim):
                ax[2 * j].axhline(lim, color="r", ls="--", lw=0.8)
        _clip(ax[2 * j], u_lo[j], u_hi[j])
        ax[2 * j].set_ylabel(_label(nm if gain is None else f"{nm} (u_p / K_a)", unit))
        ax[2 * j + 1].set_ylabel(_label(f"Delta {nm}", du_unit or unit))
    ax[-1].set_xlabel("t [s]")
    ax[0].legend(fontsize=7, ncol=3)
    fig.suptitle("inputs (true plant input, fine grid) and command step changes" if view == "truth" else
                 "commands (the true plant input stays with the actuator) and step changes")
    fig.tight_layout()
    files.append(out / fig_names["inputs_figure"])
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    # constrained outputs that are not states (all outputs if each is a state)
    outs = [j for j, nm in enumerate(P.output_names) if nm not in P.state_names] or list(range(P.p))
    fig, ax = plt.subplots(len(outs), 1, figsize=(7, 2.2 * len(outs) + 1.2), sharex=True, squeeze=False)
    ax = ax[:, 0]
    for r in robust + nominal:
        tr = r["trace"]
        for i, j in enumerate(outs):
            ax[i].plot(tr["t_fine"], tr["y_p_fine"][:, j], label=label(r) if i == 0 else None, **style(r))
            lo, hi = case.y_lo[j], case.y_hi[j]
            y = tr["y_p"][:, j]
            with np.errstate(invalid="ignore", divide="ignore"):
                bad = ((np.isfinite(hi) & (y > hi + VIOLATION_TOL * abs(hi))) |
                       (np.isfinite(lo) & (y < lo - VIOLATION_TOL * abs(lo))))
            if np.any(bad) and tr.get("view", "truth") == "truth":
                ax[i].plot(tr["t"][bad], y[bad], "x", color="r", ms=7, mew=2)
    for i, j in enumerate(outs):
        for lim in (case.y_lo[j], case.y_hi[j]):
            if np.isfinite(lim):
                ax[i].axhline(lim, color="r", ls="--", lw=0.8)
        _clip(ax[i], case.y_lo[j], case.y_hi[j])
        ax[i].set_ylabel(_label(P.output_names[j], P.output_units[j] if P.output_units else ""))
    ax[-1].set_xlabel("t [s]")
    ax[0].legend(fontsize=7, ncol=3)
    fig.suptitle("constrained outputs; gray: nominal design (no error sets), x: violation at a sample"
                 if view == "truth" else "constrained outputs as the controller models them (input = v(k)); gray: nominal")
    fig.tight_layout()
    files.append(out / fig_names["outputs_figure"])
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    # sections of C_Delta_u at the equilibria
    fig, ax = plt.subplots(figsize=(7, 4.5))
    first = case.references[0]
    drawn = 0
    for r in robust:
        V = r["rai_section"]
        if len(V):
            drawn += 1
            ax.fill(V[:, 0], du_show(V[:, 1]), alpha=0.25, color=colors[id(r)])
            ax.plot(np.r_[V[:, 0], V[0, 0]], du_show(np.r_[V[:, 1], V[0, 1]]), color=colors[id(r)], label=label(r))
    if not drawn:
        ax.text(0.5, 0.5, "no explicit section (implicit C or no equilibrium direction)", ha="center",
                transform=ax.transAxes)
    ax.set_xlabel(_label(f"equilibrium {first.name}", case.unit(first.name)))
    ax.set_ylabel(_label(f"Delta {P.input_names[0]}", du_unit or (P.input_units[0] if P.input_units else "")))
    if drawn:
        ax.legend(fontsize=7)
    ax.set_title("sections of C_Delta_u at the equilibria" + (" (other inputs' steps 0)" if m > 1 else ""))
    fig.tight_layout()
    files.append(out / fig_names["section_figure"])
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)
    return files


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
        du = f"{r['du_max_deg']:.2f}d" if r.get("du_max_deg") is not None else \
            ",".join(f"{v:.3g}" for v in r["du_max"])
        if r.get("contracts"):      # the switching design: fast/far-reaching (W, C: the latter's)
            du = "/".join((f"{np.rad2deg(c['du_max'][0]):.2f}" if r.get("du_max_deg") is not None else
                           ",".join(f"{v:.3g}" for v in c["du_max"])) for c in r["contracts"]) + \
                ("d" if r.get("du_max_deg") is not None else "")
        wx = ", ".join(f"{w:.4g}" for w in r["W_x"])
        wu = ", ".join(f"{w:.4g}" for w in r["W_u"])
        kind = "" if r.get("rci_method", "exact") == "exact" else "i"
        rs = r.get(key, {}).get(ref, {})
        lo, hi = rs.get("min"), rs.get("max")
        rng = "-" if lo is None or hi is None else f"[{lo:.4g}, {hi:.4g}]"
        print(f"{r['design']:{dw}} {du:>14} {wx:>22} {wu:>14} {r['rci_facets']:>8d}{kind or ' '} "
              f"{1e3 * r['rci_seconds']:7.1f} {rng:>20} {r['violations']:4d} {_ratio(r['max_constraint_ratio']):>9} "
              f"{_ratio(r['intersample_max_ratio'], 3):>6} {r['infeasible_steps']:6d}", file=file)


def _ratio(x: float, digits: int = 4) -> str:
    return f"{x:.{digits}f}" if x < 100 else f"{x:.2g}"
