"""Figures of a study (PNG, matplotlib, Agg backend): the counterparts of the paper's
Figures 4-19.

Per case: tracking of all controllers, tracking error of all controllers, the featured
controller's pump-speed command and chamber pressures. Plus: learning convergence (RMSE
per iteration of the reference, per learning controller) and the featured controller's
state-estimation errors against time.

Line styles follow the paper: PID double dot-dashed green, FPID short-dashed green, FSMC
double dot-dashed purple, IBSC dash-dotted blue, IBSOC dashed red; the reference is solid
black. Every axis has a label with its unit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["STYLES", "style_of", "study_figures"]

#: controller -> (colour, dash pattern, label) -- the paper's assignment
STYLES = {
    "pid": ("#1a7f1a", (0, (7, 2, 1.2, 2, 1.2, 2)), "PID"),
    "fpid": ("#5cc95c", (0, (2.5, 1.5)), "FPID"),
    "fsmc": ("#8e44ad", (0, (7, 2, 1.2, 2, 1.2, 2)), "FSMC"),
    "ibsc": ("#1f5fbf", (0, (7, 2, 1.2, 2)), "IBSC"),
    "ibsoc": ("#d62728", (0, (5, 2)), "IBSOC"),
    "pidff": ("#ff7f0e", (0, (1, 1.5)), "PIDFF"),
}
_FALLBACK = ["#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f", "#17becf"]


def display_name(name: str) -> str:
    """The name a controller is shown by in figures and tables (``pidff`` -> ``PIDFF``)."""
    return STYLES[name][2] if name in STYLES else name.upper()


def style_of(name: str, i: int = 0) -> dict:
    """Matplotlib keyword arguments (color, linestyle, label) of controller ``name``."""
    if name in STYLES:
        c, ls, _ = STYLES[name]
    else:
        c, ls = _FALLBACK[i % len(_FALLBACK)], "-"
    return {"color": c, "linestyle": ls, "label": display_name(name), "linewidth": 1.3}


def tuned_comparison_png(rows, rows_tuned) -> bytes:
    """PNG of the RMSE with the default and with the tuned gains: one panel per case,
    a pair of bars per controller (log scale). ``rows``: rows of table1.csv."""
    import io

    plt = _plt()
    cases = list(dict.fromkeys(r["case"] for r in rows))
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    d = {(r["case"], r["controller"]): r["rmse_rad"] for r in rows}
    t = {(r["case"], r["controller"]): r["rmse_rad"] for r in rows_tuned}
    fig, axes = plt.subplots(1, len(cases), figsize=(2.6 * len(cases) + 1, 3.6), layout="constrained", squeeze=False)
    x = np.arange(len(ctrls))
    for ax, case in zip(axes[0], cases):
        colours = [style_of(c, i)["color"] for i, c in enumerate(ctrls)]
        ax.bar(x - 0.2, [d.get((case, c), np.nan) for c in ctrls], 0.4, color=colours, alpha=0.35,
               edgecolor="0.3", label="defaults")
        ax.bar(x + 0.2, [t.get((case, c), np.nan) for c in ctrls], 0.4, color=colours, edgecolor="0.3",
               label="tuned")
        ax.set_yscale("log")
        ax.set_xticks(x, [display_name(c) for c in ctrls], rotation=45, fontsize=8)
        ax.set_title(case, fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0][0].set_ylabel("RMSE [rad]")
    axes[0][0].legend(fontsize=8, title="light: defaults, dark: tuned", title_fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _zoom_window(duration: float, period) -> float:
    p = float(period) if period else 4.0
    return float(min(duration, max(2.0 * p if p < 10 else p, 4.0), 20.0))


def _save(fig, out: Path, name: str) -> str:
    fig.savefig(out / name, dpi=100)
    _plt().close(fig)
    return name


def _by(cells):
    return {(c.case, c.controller): c for c in cells}


def _tracking(study, cells, case, out, kind):
    plt = _plt()
    by = _by(cells)
    ctrls = list(study.controllers)
    ref_cell = by[(case, ctrls[0])].plot
    period = by[(case, ctrls[0])].convergence["period_s"]
    zoom = _zoom_window(study.duration, period)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.4), layout="constrained")
    t = ref_cell.t
    for ax, (lo, hi, title) in zip(
        axes, [(0.0, study.duration, "whole run"), (study.duration - zoom, study.duration, f"last {zoom:g} s")]
    ):
        sel = (t >= lo - 1e-9) & (t <= hi + 1e-9)
        if kind == "tracking":
            ax.plot(t[sel], ref_cell.ref[sel], color="black", linewidth=1.0, label="reference")
        for i, k in enumerate(ctrls):
            p = by[(case, k)].plot
            y = p.theta if kind == "tracking" else p.err
            ax.plot(p.t[sel], y[sel], **style_of(k, i))
        if kind == "error":
            ax.axhline(0.0, color="0.6", linewidth=0.6)
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("angle theta [rad]" if kind == "tracking" else "error r - theta [rad]")
        ax.set_title(f"{case}: {'tracking' if kind == 'tracking' else 'tracking error'}, {title}", fontsize=10)
        ax.grid(True, alpha=0.3)
        for ts in study.disturbance_obj().step_times:
            if lo <= ts <= hi:
                ax.axvline(ts, color="0.5", linewidth=0.8, linestyle=":")
    axes[0].legend(loc="upper right", fontsize=8, ncol=min(6, len(ctrls) + 1))
    name = _save(fig, out, f"fig_{case}_{kind}.png")
    what = "Tracking" if kind == "tracking" else "Tracking error"
    return {
        "file": name,
        "case": case,
        "kind": kind,
        "title": f"{what} of all controllers, {case} reference",
        "caption": f"{what} over the whole run (top) and the last {zoom:g} s (bottom); dotted verticals: load steps.",
    }


def _pump(study, cells, case, out):
    plt = _plt()
    feat = study.featured
    p = _by(cells)[(case, feat)].plot
    rig = study.rig()
    fig, ax = plt.subplots(figsize=(10, 3.6), layout="constrained")
    ax.plot(p.t, p.u, color=style_of(feat)["color"], linewidth=0.9, label=f"{feat.upper()} command u")
    ax.plot(p.t, p.motor_speed, color="0.25", linewidth=0.7, linestyle=(0, (3, 2)), label="motor speed (drive lag)")
    lim = float(rig.drive.speed_limit)
    for s in (-lim, lim):
        ax.axhline(s, color="0.5", linewidth=0.8, linestyle=":")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("pump speed [rad/s]")
    ax.set_title(f"{case}: pump-speed command of {feat.upper()} (dotted: drive limit +-{lim:g} rad/s)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    name = _save(fig, out, f"fig_{case}_{feat}_pump.png")
    return {
        "file": name,
        "case": case,
        "kind": "pump",
        "title": f"Pump-speed command of {feat.upper()}, {case} reference",
        "caption": "Command u and the motor speed that follows it through the drive's speed loop.",
    }


def _load_phrase(rig) -> str:
    """How the rig's nominal load shows in the pressures (sign convention of docs/conventions.md)."""
    load = float(rig.load.torque)
    if load > 0:
        return f"the {load:g} N m load is held with P1 > P2"
    if load < 0:
        return f"the {-load:g} N m load, acting in +theta, is held with P2 > P1"
    return "no nominal load"


def _pressure(study, cells, case, out):
    plt = _plt()
    feat = study.featured
    p = _by(cells)[(case, feat)].plot
    fig, ax = plt.subplots(figsize=(10, 3.6), layout="constrained")
    ax.plot(p.t, 1e-6 * p.p1, color="#c0392b", linewidth=0.8, label="P1 (chamber 1)")
    ax.plot(p.t, 1e-6 * p.p2, color="#2471a3", linewidth=0.8, label="P2 (chamber 2)")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("pressure [MPa] (gauge)")
    ax.set_title(f"{case}: chamber pressures under {feat.upper()}", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    name = _save(fig, out, f"fig_{case}_{feat}_pressure.png")
    return {
        "file": name,
        "case": case,
        "kind": "pressure",
        "title": f"Chamber pressures under {feat.upper()}, {case} reference",
        "caption": f"True chamber pressures of the high-fidelity plant ({_load_phrase(study.rig())}).",
    }


def _convergence(study, cells, out):
    learners = [k for k in study.controllers if any(c.controller == k and c.learns for c in cells)]
    if not learners:
        return None
    plt = _plt()
    by = _by(cells)
    n = len(study.cases)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(10, 3.2 * rows), layout="constrained", squeeze=False)
    for ax, case in zip(axes.flat, study.case_names):
        drawn = 0
        for i, k in enumerate(study.controllers):
            if k not in learners:
                continue
            conv = by[(case, k)].convergence
            y = np.asarray(conv["rmse_rad"], float)
            if y.size:
                st = style_of(k, i)
                ax.plot(np.arange(1, y.size + 1), y, marker="o", markersize=3, **st)
                drawn += 1
        period = by[(case, learners[0])].convergence["period_s"]
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel(f"iteration (period {period:g} s)" if period else "iteration")
        ax.set_ylabel("RMSE per iteration [rad]")
        ax.set_title(case, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        if drawn:
            ax.set_yscale("log")
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no complete period in this run", ha="center", va="center", transform=ax.transAxes)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    name = _save(fig, out, "fig_learning_convergence.png")
    return {
        "file": name,
        "case": None,
        "kind": "convergence",
        "title": "Learning convergence: RMSE per iteration of the reference",
        "caption": "RMSE of each complete period of the reference, for every controller that learns across iterations.",
    }


def _estimation(study, cells, out):
    from ..analysis import ESTIMATED_STATES

    feat = study.featured
    by = _by(cells)
    states = [s for s in ESTIMATED_STATES if any(s in by[(c, feat)].plot.est_err for c in study.case_names)]
    has_d = any(by[(c, feat)].plot.d_hat is not None for c in study.case_names)
    if not states:
        return None
    plt = _plt()
    nrow = len(states) + (1 if has_d else 0)
    fig, axes = plt.subplots(nrow, 1, figsize=(10, 2.4 * nrow + 0.6), layout="constrained", squeeze=False)
    colours = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2"]
    for ax, s in zip(axes[:, 0], states):
        _, truth, unit = ESTIMATED_STATES[s]
        for j, case in enumerate(study.case_names):
            p = by[(case, feat)].plot
            if s in p.est_err:
                ax.plot(p.t, p.est_err[s], color=colours[j % len(colours)], linewidth=0.7, label=case)
        ax.axvline(study.claims.estimation_skip_s, color="0.5", linewidth=0.8, linestyle=":")
        ax.set_ylabel(f"{s} error [{unit}]")
        ax.set_title(f"estimate - true, {s} (true: {truth})", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=len(study.cases), loc="upper right")
    if has_d:
        ax = axes[-1, 0]
        for j, case in enumerate(study.case_names):
            p = by[(case, feat)].plot
            if p.d_hat is not None:
                ax.plot(p.t, p.d_hat, color=colours[j % len(colours)], linewidth=0.7, label=f"{case}: d_hat")
        p0 = by[(study.case_names[0], feat)].plot
        ax.plot(p0.t, p0.d_nominal, color="black", linewidth=0.8, label="-T_L/J (load only)")
        ax.set_ylabel("d [rad/s^2]")
        ax.set_title("lumped disturbance estimate (not a claim: the true d also holds friction and model error)", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1, 0].set_xlabel("time t [s]")
    name = _save(fig, out, f"fig_{feat}_estimation_errors.png")
    return {
        "file": name,
        "case": None,
        "kind": "estimation",
        "title": f"State-estimation errors of {feat.upper()}",
        "caption": (
            f"Estimate minus true state for every case; dotted vertical at {study.claims.estimation_skip_s:g} s, "
            "after which claim 2 is checked."
        ),
    }


def study_figures(study, cells, out) -> list[dict]:
    """Write every figure of a study into ``out``.

    Parameters
    ----------
    study : ehra.studies.Study
    cells : list of dict
        Results of :func:`ehra.studies.reproduce.run_cell` (with decimated ``plot`` signals).
    out : path

    Returns
    -------
    list of dict
        ``file`` (name relative to ``out``), ``case`` (None for study-wide figures),
        ``kind``, ``title``, ``caption``, in report order.
    """
    out = Path(out)
    figs = []
    for case in study.case_names:
        figs.append(_tracking(study, cells, case, out, "tracking"))
        figs.append(_tracking(study, cells, case, out, "error"))
        figs.append(_pump(study, cells, case, out))
        figs.append(_pressure(study, cells, case, out))
    for extra in (_convergence(study, cells, out), _estimation(study, cells, out)):
        if extra is not None:
            figs.append(extra)
    return figs
