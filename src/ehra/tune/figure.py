"""Convergence figure of a tuning."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_convergence"]


def plot_convergence(history, path, title: str = ""):
    """Objective of every candidate and the best so far, per generation (PNG).

    Parameters
    ----------
    history : pandas.DataFrame
        The tuning history (columns ``generation``, ``objective``, ``feasible``).
    path : path-like
        Where to write the PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    h = history
    default = h[h.generation < 0]
    cand = h[h.generation >= 0]
    feas = cand[cand.feasible]
    infeas = cand[~cand.feasible]
    ax.semilogy(feas.evaluation, feas.objective, ".", color="C0", ms=4, label="candidate (feasible)")
    if len(infeas):
        y = infeas.objective.where(np.isfinite(infeas.objective), np.nan)
        ax.semilogy(infeas.evaluation, y, "x", color="C3", ms=4, label="candidate (infeasible)")
    fit = np.where(cand.feasible, cand.objective, np.inf)
    best = np.minimum.accumulate(np.concatenate([default.objective.where(default.feasible, np.inf).to_numpy(), fit]))
    xs = np.concatenate([default.evaluation.to_numpy(), cand.evaluation.to_numpy()])
    ax.semilogy(xs, np.where(np.isfinite(best), best, np.nan), "-", color="k", label="best feasible so far")
    if len(default):
        ax.axhline(float(default.objective.iloc[0]), color="C2", ls="--", lw=1, label="default gains")
    ax.set_xlabel("closed-loop evaluation (candidate gain set)")
    ax.set_ylabel("mean training RMSE [rad]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
