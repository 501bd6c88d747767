"""The figures of a case study, with the case's own names and units.

Figures (file names from ``[report]`` in the case file, else the defaults below):
``fig2_states.png`` the states with references and bounds; ``fig3_inputs.png`` every input and its
step change with the contract's bound; ``fig4_outputs.png`` the constrained outputs that are not
states, with the nominal design in gray; ``fig5_rai_section.png`` sections of C_Delta_u in the
plane (equilibrium of the first reference, Delta u_1); ``fig6_switching.png`` the switching
design beside the two fixed contracts: the referenced signal under each, with the request, the
periods run on the far-reaching contract shaded and the switch instants marked; below, the
command steps with the two contracts' bounds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol.constants import VIOLATION_TOL

from ..design.case import CaseConfig
from ..design.kinds import DesignKind
from ..design.records import RunRecord
from ..design.switching import Role, switching_case

__all__ = ["write_figures", "write_switching_figures", "figure_names", "FIGURES", "SWITCHING_FIGURE"]

#: default figure file names (``[report]`` in a case file overrides them)
FIGURES = {"states_figure": "fig2_states.png", "inputs_figure": "fig3_inputs.png",
           "outputs_figure": "fig4_outputs.png", "section_figure": "fig5_rai_section.png"}
#: the switching design's figure
SWITCHING_FIGURE = "fig6_switching.png"


def figure_names(case: CaseConfig) -> dict[str, str]:
    """The case's figure file names ([report] overrides the defaults)."""
    return {**FIGURES, **(case.report or {})}


def _pyplot():
    """matplotlib's pyplot on the Agg backend (no display; loaded only when a figure is drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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


def write_figures(out: Path, runs: list[RunRecord], case: CaseConfig) -> list[Path]:
    """The four figures of the case (see the module docstring)."""
    plt = _pyplot()
    out = Path(out)
    fig_names = figure_names(case)
    P = case.plant
    robust = [r for r in runs if r.design is DesignKind.ROBUST]
    nominal = [r for r in runs if r.design is DesignKind.NOMINAL]
    shown = robust or nominal
    if not shown:
        return []
    cmap = plt.get_cmap("viridis")
    colors = {id(r): cmap(i / max(1, len(robust) - 1) * 0.9) for i, r in enumerate(robust)}
    step_unit = case.step_unit
    files = []
    du_show, du_unit = step_unit.show, step_unit.axis_unit

    def label(r):
        return step_unit.text(r.du_max) + (" (nominal)" if r.design is DesignKind.NOMINAL else "")

    def style(r):
        if r.design is DesignKind.NOMINAL:
            return dict(color="0.55", lw=1.2, ls="-")
        return dict(color=colors[id(r)], lw=1.3)

    truth = shown[0].trace.from_truth
    ref_of = {s.name: j for j, s in enumerate(case.references)}

    # states, with references and bounds
    n = P.n
    fig, ax = plt.subplots(n, 1, figsize=(7, 1.9 * n + 1.5), sharex=True, squeeze=False)
    ax = ax[:, 0]
    for r in robust or nominal:
        tr = r.trace
        for i in range(n):
            ax[i].step(tr.t, tr.x_p[:, i], where="post", label=label(r) if i == 0 else None, **style(r))
    tr0 = shown[0].trace
    for i, nm in enumerate(P.state_names):
        if nm in ref_of:
            ref = np.atleast_2d(np.asarray(tr0.reference, float).T).T
            ax[i].step(tr0.t, ref[:, ref_of[nm]], where="post", color="k", ls="--", lw=1, label="reference")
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
    gain = next((np.asarray(r.dc_gain, float) for r in shown if r.dc_gain is not None), None)
    for r in shown:
        tr = r.trace
        # with a declared dc gain K_a the true plant input is in the plant's unit: shown as u_p / K_a,
        # in the command's unit, like the commands and their bounds
        k = np.ones(m) if r.dc_gain is None else np.asarray(r.dc_gain, float)
        for j in range(m):
            if tr.from_truth:
                ax[2 * j].plot(tr.t_fine, tr.u_p_fine[:, j] / k[j], label=label(r) if j == 0 else None,
                               **style(r))
            else:
                ax[2 * j].step(tr.t_fine, tr.u_p_fine[:, j], where="post",
                               label=label(r) if j == 0 else None, **style(r))
            ax[2 * j + 1].step(tr.t, du_show(tr.du[:, j]), where="post", **style(r))
            bound = du_show(np.ravel(r.du_max)[j])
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
    fig.suptitle("inputs (true plant input, fine grid) and command step changes" if truth else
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
        tr = r.trace
        for i, j in enumerate(outs):
            ax[i].plot(tr.t_fine, tr.y_p_fine[:, j], label=label(r) if i == 0 else None, **style(r))
            lo, hi = case.y_lo[j], case.y_hi[j]
            y = tr.y_p[:, j]
            with np.errstate(invalid="ignore", divide="ignore"):
                bad = ((np.isfinite(hi) & (y > hi + VIOLATION_TOL * abs(hi))) |
                       (np.isfinite(lo) & (y < lo - VIOLATION_TOL * abs(lo))))
            if np.any(bad) and tr.from_truth:
                ax[i].plot(tr.t[bad], y[bad], "x", color="r", ms=7, mew=2)
    for i, j in enumerate(outs):
        for lim in (case.y_lo[j], case.y_hi[j]):
            if np.isfinite(lim):
                ax[i].axhline(lim, color="r", ls="--", lw=0.8)
        _clip(ax[i], case.y_lo[j], case.y_hi[j])
        ax[i].set_ylabel(_label(P.output_names[j], P.output_units[j] if P.output_units else ""))
    ax[-1].set_xlabel("t [s]")
    ax[0].legend(fontsize=7, ncol=3)
    fig.suptitle("constrained outputs; gray: nominal design (no error sets), x: violation at a sample"
                 if truth else "constrained outputs as the controller models them (input = v(k)); gray: nominal")
    fig.tight_layout()
    files.append(out / fig_names["outputs_figure"])
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    # sections of C_Delta_u at the equilibria
    fig, ax = plt.subplots(figsize=(7, 4.5))
    first = case.references[0]
    drawn = 0
    for r in robust:
        V = r.rai_section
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


def write_switching_figure(out: Path, rec: RunRecord, case: CaseConfig) -> Path:
    """``fig6_switching.png`` (the module docstring) of one switching run."""
    plt = _pyplot()
    tr, sw = rec.trace, rec.switching
    t, y = tr.t, sw.switching_y
    name = next(iter(sw.reference.keys() - {"t", "t_end"}))
    unit = case.unit(name)
    step_unit = case.step_unit

    def du_text(du) -> str:
        return step_unit.text(du, fmt="g")

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    modes = np.array(sw.contract_by_step)
    slow = modes == Role.SLOW
    for k in np.flatnonzero(slow):
        ax.axvspan(t[k], t[k] + case.ts, color="tab:orange", alpha=0.12, lw=0)
    colors = {Role.FAST: "tab:blue", Role.SLOW: "tab:green"}
    for c in sw.compared_traces:
        ax.plot(c["t"], c["y"], color=colors[c["role"]], lw=1.2, alpha=0.8,
                label=f"{c['role']} contract alone ({du_text(c['du_max'])})")
    ax.plot(t, y, color="black", lw=1.8, label="switching")
    rt = np.append(np.asarray(sw.reference["t"], float), sw.reference["t_end"])
    rv = np.asarray(sw.reference[name], float)
    ax.step(rt, np.append(rv, rv[-1]), where="post", color="gray", ls="--", lw=1, label="request")
    for s in sw.switches:
        ax.axvline(s["t"], color="tab:red", lw=0.8, ls=":")
    ax.set_ylabel(f"{name} [{unit}]" if unit else name)
    ax.set_title(f"{case.name}: switching between contracts, {rec.violations} violations\n"
                 "(shaded: the slow, far-reaching contract; dotted: switches)", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    du = np.abs(np.asarray(tr.du, float)[:, 0])
    scale = step_unit.show
    ax2.step(t, scale(du), where="post", color="black", lw=1.2, label="|step| (switching)")
    for c, col in zip(sw.contracts, ("tab:blue", "tab:green")):
        ax2.axhline(scale(np.asarray(c["du_max"], float)[0]), color=col, ls="--", lw=1,
                    label=f"{c['role']} Delta U ({du_text(c['du_max'])})")
    u_unit = step_unit.axis_unit or (case.plant.input_units[0] if case.plant.input_units else "")
    ax2.set_ylabel(f"|Delta u| [{u_unit}]" if u_unit else "|Delta u|")
    ax2.set_xlabel("t [s]")
    ax2.legend(fontsize=8, loc="upper right")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(out) / SWITCHING_FIGURE
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_switching_figures(out: Path, runs: list[RunRecord], case: CaseConfig) -> list[Path]:
    """The figure of every switching run in ``runs`` (on its own reference, [switching])."""
    return [write_switching_figure(out, r, switching_case(case)) for r in runs if r.switching is not None]
