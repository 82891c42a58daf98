"""Plots of a single run (matplotlib, Agg backend; PNG files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_run"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_run(result, path=None, title: str | None = None) -> dict:
    """Tracking, error, command and chamber-pressure plots of one run.

    Parameters
    ----------
    result : Result
        A single-run result.
    path : str or Path, optional
        Folder to write ``tracking.png``, ``error.png``, ``command.png`` and
        ``pressures.png`` into. Without it the figures are returned only.
    title : str, optional

    Returns
    -------
    dict
        name -> matplotlib Figure (or -> written Path when ``path`` is given).
    """
    if result.batched:
        raise ValueError("plot_run takes a single-run Result; index the batch first (result[i])")
    plt = _plt()
    s = result.signals
    t = s["t"]
    label = title or f"{result.meta.get('controller', '')} on {result.meta.get('plant', '')}"
    figs = {}

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, s["ref"], "k-", lw=1.0, label="reference")
    ax.plot(t, s["theta"], "r--", lw=1.0, label="angle")
    ax.set(xlabel="time [s]", ylabel="angle [rad]", title=f"Tracking - {label}")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    figs["tracking"] = fig

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, 1e3 * (s["ref"] - s["theta"]), "r-", lw=0.8)
    ax.set(xlabel="time [s]", ylabel="tracking error [mrad]", title=f"Tracking error - {label}")
    ax.grid(alpha=0.3)
    figs["error"] = fig

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, s["u"], "b-", lw=0.8, label="pump speed command")
    ax.plot(t, s["motor_speed"], "g--", lw=0.8, label="motor speed")
    ax.set(xlabel="time [s]", ylabel="pump speed [rad/s]", title=f"Control signal - {label}")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    figs["command"] = fig

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, 1e-6 * s["p1"], "r-", lw=0.8, label="P1")
    ax.plot(t, 1e-6 * s["p2"], "b-", lw=0.8, label="P2")
    ax.set(xlabel="time [s]", ylabel="pressure [MPa]", title=f"Chamber pressures - {label}")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    figs["pressures"] = fig

    if path is None:
        return figs
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, f in figs.items():
        f.tight_layout()
        p = out / f"{name}.png"
        f.savefig(p, dpi=110)
        plt.close(f)
        written[name] = p
    return written
