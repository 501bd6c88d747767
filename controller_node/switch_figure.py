"""``fig6_switching.png``: the switching design beside the two fixed contracts (issue 9).

Top: the referenced signal under the switching design, under the fast contract alone and under the
far-reaching contract alone, with the request; the periods run on the far-reaching contract are
shaded and the switch instants marked. Bottom: the command steps with the two contracts' bounds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FIGURE = "fig6_switching.png"


def write_switching_figure(out: Path, rec: dict, case) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = rec["trace"]
    t, y = tr["t"], tr["switching_y"]
    name = next(iter(rec["reference"].keys() - {"t", "t_end"}))
    unit = case.unit(name)
    deg = case.contracts_unit == "deg"

    def du_text(du) -> str:
        du = np.asarray(du, float)
        return f"{np.rad2deg(du[0]):.1f} deg" if deg else ", ".join(f"{v:g}" for v in du)

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    modes = np.array(rec["contract_by_step"])
    slow = modes == "slow"
    for k in np.flatnonzero(slow):
        ax.axvspan(t[k], t[k] + case.ts, color="tab:orange", alpha=0.12, lw=0)
    colors = {"fast": "tab:blue", "slow": "tab:green"}
    for c in tr["compared"]:
        ax.plot(c["t"], c["y"], color=colors[c["role"]], lw=1.2, alpha=0.8,
                label=f"{c['role']} contract alone ({du_text(c['du_max'])})")
    ax.plot(t, y, color="black", lw=1.8, label="switching")
    rt = np.append(np.asarray(rec["reference"]["t"], float), rec["reference"]["t_end"])
    rv = np.asarray(rec["reference"][name], float)
    ax.step(rt, np.append(rv, rv[-1]), where="post", color="gray", ls="--", lw=1, label="request")
    for s in rec["switches"]:
        ax.axvline(s["t"], color="tab:red", lw=0.8, ls=":")
    ax.set_ylabel(f"{name} [{unit}]" if unit else name)
    ax.set_title(f"{case.name}: switching between contracts, {rec['violations']} violations\n"
                 "(shaded: the slow, far-reaching contract; dotted: switches)", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    du = np.abs(np.asarray(tr["du"], float)[:, 0])
    scale = np.rad2deg if deg else (lambda v: v)
    ax2.step(t, scale(du), where="post", color="black", lw=1.2, label="|step| (switching)")
    for c, col in zip(rec["contracts"], ("tab:blue", "tab:green")):
        ax2.axhline(scale(np.asarray(c["du_max"], float)[0]), color=col, ls="--", lw=1,
                    label=f"{c['role']} Delta U ({du_text(c['du_max'])})")
    u_unit = "deg" if deg else (case.plant.input_units[0] if case.plant.input_units else "")
    ax2.set_ylabel(f"|Delta u| [{u_unit}]" if u_unit else "|Delta u|")
    ax2.set_xlabel("t [s]")
    ax2.legend(fontsize=8, loc="upper right")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(out) / FIGURE
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_switching_figures(out: Path, runs: list[dict], case) -> list[Path]:
    """The figure of every switching run in ``runs`` (on its own reference, [switching])."""
    from .switch_loop import switching_case

    return [write_switching_figure(out, r, switching_case(case)) for r in runs if r["design"] == "switching"]
