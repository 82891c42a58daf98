"""Statistical summary of a sweep / Monte Carlo results directory: ``summary.md`` + figures.

For every controller and score (over the runs that did not fail):

* mean, median and 95th percentile, each with a 95 % percentile-bootstrap confidence
  interval (resampling scenarios with replacement, seeded), and the worst value (the
  maximum: a bootstrap interval of a sample maximum is degenerate, so none is given);
* the fraction of failed runs with a 95 % Wilson score interval and the commonest
  reasons.

Paired comparison against a reference controller (IBSOC by default; the same
scenarios, the same noise): per scenario, the reference *wins* when its score is lower
(a failed run scores +inf; scenarios where both failed are left out; ties count one
half). Reported: the win rate of the reference with a bootstrap interval, the mean and
median of ``score(controller) - score(reference)`` over scenarios where both succeeded,
and the win rate at every value of every grid axis (so "does IBSOC keep its lead at
+50 % load and at 1 Hz?" is one table row).

Figures: box plots of each score per controller; heat maps of the mean score over the
first two grid axes (one panel per controller) and of the reference's win rate; line
plots over a single axis; for Monte Carlo studies, Spearman rank correlations between
every drawn parameter and the score (sensitivity).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..verdict import HEALTHY_STATUSES

__all__ = [
    "DEFAULT_SCORES",
    "bootstrap_ci",
    "wilson_interval",
    "controller_stats",
    "failure_stats",
    "paired_comparison",
    "paired_by_axis",
    "write_summary",
]

DEFAULT_SCORES = (
    "rmse_rad",
    "are_pct",
    "nare_pct",
    "max_abs_err_rad",
    "rmse_final_window_rad",
    "effort_rms_rad_s",
    "chatter_p99_rad_s",
)


def bootstrap_ci(x, stat, n_boot: int = 1000, seed: int = 0, level: float = 0.95):
    """Percentile-bootstrap confidence interval of ``stat`` over a 1-D sample.

    Parameters
    ----------
    x : array_like, shape (n,)
    stat : callable
        ``stat(samples, axis=1) -> (n_boot,)`` (e.g. ``np.mean``, ``np.median``).
    n_boot : int
        Resamples (reduced for very large ``n`` to bound memory at about 2e7 values).
    seed : int
    level : float
        Coverage of the interval.

    Returns
    -------
    (float, float)
        Lower and upper bound; ``(nan, nan)`` for an empty sample.
    """
    x = np.asarray(x, float)
    n = x.size
    if n == 0:
        return (float("nan"), float("nan"))
    if n == 1:
        return (float(x[0]), float(x[0]))
    n_boot = int(max(200, min(n_boot, 2e7 // n)))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_boot, n))
    vals = stat(x[idx], axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(vals, [a, 1.0 - a])
    return (float(lo), float(hi))


def _p95(a, axis=None):
    return np.quantile(a, 0.95, axis=axis)


def wilson_interval(k: int, n: int, z: float = 1.959963984540054):
    """95 % Wilson score interval of a proportion ``k/n``; ``(nan, nan)`` if ``n = 0``."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    den = 1.0 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


def controller_stats(df, scores=DEFAULT_SCORES, n_boot: int = 1000, seed: int = 0):
    """Per controller and score: n, mean, median, p95 (each with CI bounds), worst.

    Returns
    -------
    pandas.DataFrame
        Columns ``controller, score, n, mean, mean_lo, mean_hi, median, median_lo,
        median_hi, p95, p95_lo, p95_hi, worst`` (over healthy rows: ``status`` in :data:`ehra.verdict.HEALTHY_STATUSES`).
    """
    import pandas as pd

    rows = []
    ok = df[df["status"].isin(HEALTHY_STATUSES)]
    for ci, ctrl in enumerate(_controllers(df)):
        sub = ok[ok["controller"] == ctrl]
        for si, score in enumerate(scores):
            if score not in sub:
                continue
            x = sub[score].to_numpy(float)
            x = x[np.isfinite(x)]
            row = {"controller": ctrl, "score": score, "n": int(x.size)}
            for name, fn in (("mean", np.mean), ("median", np.median), ("p95", _p95)):
                row[name] = float(fn(x)) if x.size else float("nan")
                row[f"{name}_lo"], row[f"{name}_hi"] = bootstrap_ci(x, fn, n_boot, seed + 1000 * ci + si)
            row["worst"] = float(np.max(x)) if x.size else float("nan")
            rows.append(row)
    return pd.DataFrame(rows)


def failure_stats(df):
    """Per controller: runs, failed runs, failed fraction with its Wilson interval and
    the three commonest reasons (numbers in reasons masked so that similar ones group)."""
    import re

    import pandas as pd

    rows = []
    for ctrl in _controllers(df):
        sub = df[df["controller"] == ctrl]
        bad = sub[~sub["status"].isin(HEALTHY_STATUSES)]
        lo, hi = wilson_interval(len(bad), len(sub))
        kinds = bad["reason"].map(lambda s: re.sub(r"[-+]?\d[\d.e+-]*", "#", str(s))).value_counts()
        top = "; ".join(f"{k} ({v})" for k, v in kinds.head(3).items())
        rows.append({"controller": ctrl, "runs": len(sub), "failed": len(bad),
                     "failed_frac": len(bad) / max(len(sub), 1), "lo": lo, "hi": hi, "reasons": top})
    return pd.DataFrame(rows)


def _controllers(df):
    seen = []
    for c in df["controller"]:
        if c not in seen:
            seen.append(c)
    return seen


def _paired_frame(df, reference, other, score):
    import pandas as pd

    def side(c):
        s = df[df["controller"] == c].set_index("scenario")
        v = s[score].astype(float).where(s["status"].isin(HEALTHY_STATUSES), np.inf)
        return v

    a, b = side(reference), side(other)
    j = pd.concat({"ref": a, "other": b}, axis=1, join="inner")
    j = j[~(np.isinf(j["ref"]) & np.isinf(j["other"]))]
    return j


def _win(j):
    return np.where(j["ref"].to_numpy() < j["other"].to_numpy(), 1.0,
                    np.where(j["ref"].to_numpy() == j["other"].to_numpy(), 0.5, 0.0))


def paired_comparison(df, reference: str = "ibsoc", score: str = "rmse_rad", n_boot: int = 1000, seed: int = 0):
    """Each controller against ``reference`` on the same scenarios.

    Returns
    -------
    pandas.DataFrame
        Columns ``controller, n_pairs, win_rate`` (of the reference), ``win_lo, win_hi``,
        ``mean_diff`` and ``median_diff`` (``score(controller) - score(reference)`` over
        pairs where both succeeded), ``diff_lo, diff_hi`` (CI of the mean difference),
        ``ratio_median`` (median of controller / reference).
    """
    import pandas as pd

    rows = []
    for k, ctrl in enumerate(c for c in _controllers(df) if c != reference):
        j = _paired_frame(df, reference, ctrl, score)
        w = _win(j)
        both = j[np.isfinite(j["ref"]) & np.isfinite(j["other"])]
        d = (both["other"] - both["ref"]).to_numpy()
        ratio = (both["other"] / both["ref"].where(both["ref"] > 0)).to_numpy()
        ratio = ratio[np.isfinite(ratio)]
        lo, hi = bootstrap_ci(w, np.mean, n_boot, seed + k)
        dlo, dhi = bootstrap_ci(d, np.mean, n_boot, seed + 100 + k)
        rows.append({
            "controller": ctrl, "n_pairs": int(len(j)),
            "win_rate": float(np.mean(w)) if len(w) else float("nan"), "win_lo": lo, "win_hi": hi,
            "mean_diff": float(np.mean(d)) if d.size else float("nan"), "diff_lo": dlo, "diff_hi": dhi,
            "median_diff": float(np.median(d)) if d.size else float("nan"),
            "ratio_median": float(np.median(ratio)) if ratio.size else float("nan"),
        })
    return pd.DataFrame(rows)


def paired_by_axis(df, axes, reference: str = "ibsoc", score: str = "rmse_rad"):
    """Win rate of ``reference`` against each controller at every value of every axis.

    Returns
    -------
    pandas.DataFrame
        Columns ``axis, value, controller, n_pairs, win_rate, ratio_median``.
    """
    import pandas as pd

    rows = []
    for ax in axes:
        for val in sorted(df[ax].dropna().unique()):
            sub = df[df[ax] == val]
            for ctrl in (c for c in _controllers(df) if c != reference):
                j = _paired_frame(sub, reference, ctrl, score)
                w = _win(j)
                both = j[np.isfinite(j["ref"]) & np.isfinite(j["other"]) & (j["ref"] > 0)]
                ratio = (both["other"] / both["ref"]).to_numpy()
                rows.append({"axis": ax, "value": val, "controller": ctrl, "n_pairs": int(len(j)),
                             "win_rate": float(np.mean(w)) if len(w) else float("nan"),
                             "ratio_median": float(np.median(ratio)) if ratio.size else float("nan")})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------


def _fmt(v, digits=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–" if v is None or math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{v:.{digits}g}"


def _md_cell(c) -> str:
    """A Markdown table cell: ``|`` escaped, line breaks as spaces (a reason or a name with
    them must not break the table)."""
    return " ".join(str(c).split()).replace("\\", "\\\\").replace("|", "\\|")


def _md_table(header, rows):
    lines = ["| " + " | ".join(_md_cell(h) for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _figures(df, info, scores, reference, fig_dir: Path, primary: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    ctrls = _controllers(df)
    ok = df[df["status"].isin(HEALTHY_STATUSES)]
    # box plots per controller
    shown = [s for s in scores if s in df][:6]
    if shown:
        ncol = min(3, len(shown))
        nrow = int(math.ceil(len(shown) / ncol))
        fig, axs = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False)
        for ax, s in zip(axs.flat, shown):
            data = [ok[ok["controller"] == c][s].dropna().to_numpy() for c in ctrls]
            ax.boxplot([d if d.size else [np.nan] for d in data], showfliers=True)
            ax.set_xticks(range(1, len(ctrls) + 1), ctrls)
            ax.set_title(s)
            pos = np.concatenate([d for d in data if d.size]) if any(d.size for d in data) else np.array([])
            if pos.size and np.all(pos > 0) and pos.max() / max(pos.min(), 1e-300) > 50:
                ax.set_yscale("log")
        for ax in list(axs.flat)[len(shown):]:
            ax.axis("off")
        fig.suptitle(f"{info['name']}: scores per controller (failed runs left out)")
        fig.tight_layout()
        fig.savefig(fig_dir / "box_scores.png", dpi=110)
        plt.close(fig)
        made.append("box_scores.png")
    axes = list(info.get("axes", []))
    if len(axes) >= 2:
        a1, a2 = axes[0], axes[1]
        v1, v2 = sorted(df[a1].unique()), sorted(df[a2].unique())
        fig, axs = plt.subplots(1, len(ctrls), figsize=(3.6 * len(ctrls) + 1, 3.4), squeeze=False)
        grids = []
        for c in ctrls:
            sub = ok[ok["controller"] == c]
            g = sub.groupby([a1, a2])[primary].mean().unstack(a2).reindex(index=v1, columns=v2)
            grids.append(g.to_numpy(float))
        allv = np.concatenate([g[np.isfinite(g)] for g in grids]) if grids else np.array([])
        vmin, vmax = (float(allv.min()), float(allv.max())) if allv.size else (0, 1)
        from matplotlib.colors import LogNorm, Normalize

        norm = LogNorm(vmin, vmax) if vmin > 0 and vmax / vmin > 20 else Normalize(vmin, vmax)
        for ax, c, g in zip(axs.flat, ctrls, grids):
            im = ax.imshow(g, origin="lower", aspect="auto", norm=norm, cmap="viridis")
            ax.set_xticks(range(len(v2)), [_fmt(float(x), 3) for x in v2], rotation=60, fontsize=7)
            ax.set_yticks(range(len(v1)), [_fmt(float(x), 3) for x in v1], fontsize=7)
            ax.set_xlabel(a2)
            ax.set_ylabel(a1)
            ax.set_title(c)
        fig.colorbar(im, ax=list(axs.flat), label=f"mean {primary}")
        fig.suptitle(f"mean {primary} over {a1} x {a2} (common colour scale)", y=1.04)
        fig.savefig(fig_dir / "heatmap_score.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        made.append("heatmap_score.png")
        others = [c for c in ctrls if c != reference]
        if reference in ctrls and others:
            fig, axs = plt.subplots(1, len(others), figsize=(3.6 * len(others) + 1, 3.4), squeeze=False)
            for ax, c in zip(axs.flat, others):
                g = np.full((len(v1), len(v2)), np.nan)
                for i, x1 in enumerate(v1):
                    for k, x2 in enumerate(v2):
                        sub = df[(df[a1] == x1) & (df[a2] == x2)]
                        w = _win(_paired_frame(sub, reference, c, primary))
                        if len(w):
                            g[i, k] = np.mean(w)
                im = ax.imshow(g, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="RdBu")
                ax.set_xticks(range(len(v2)), [_fmt(float(x), 3) for x in v2], rotation=60, fontsize=7)
                ax.set_yticks(range(len(v1)), [_fmt(float(x), 3) for x in v1], fontsize=7)
                ax.set_xlabel(a2)
                ax.set_ylabel(a1)
                ax.set_title(f"{reference} vs {c}")
            fig.colorbar(im, ax=list(axs.flat), label=f"{reference} win rate ({primary})")
            fig.savefig(fig_dir / "heatmap_winrate.png", dpi=110, bbox_inches="tight")
            plt.close(fig)
            made.append("heatmap_winrate.png")
    if axes:
        fig, axs = plt.subplots(1, len(axes), figsize=(4.2 * len(axes), 3.2), squeeze=False)
        for ax, a in zip(axs.flat, axes):
            for c in ctrls:
                sub = ok[ok["controller"] == c]
                g = sub.groupby(a)[primary].mean()
                ax.plot(g.index.to_numpy(float), g.to_numpy(float), "o-", label=c)
            ax.set_xlabel(a)
            ax.set_ylabel(f"mean {primary}")
        axs.flat[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(fig_dir / "axes_score.png", dpi=110)
        plt.close(fig)
        made.append("axes_score.png")
    return made


def _sensitivity(df, params, primary):
    import pandas as pd

    ok = df[df["status"].isin(HEALTHY_STATUSES)]
    rows = []
    for c in _controllers(df):
        sub = ok[ok["controller"] == c]
        row = {"controller": c}
        for p in params:
            x = sub[p].astype(float)
            y = sub[primary].astype(float)
            if len(sub) > 2 and x.nunique() > 1 and y.nunique() > 1:
                row[p] = float(x.rank().corr(y.rank()))
            else:
                row[p] = float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


def write_summary(out, scores=DEFAULT_SCORES, reference: str = "ibsoc", primary: str = "rmse_rad",
                  n_boot: int = 1000, seed: int = 0) -> Path:
    """Write ``summary.md`` and ``figures/`` in results directory ``out``.

    Parameters
    ----------
    out : path
        A directory written by :func:`ehra.studies.sweep.run_study`.
    scores : sequence of str
        Scores to summarise (columns of the results).
    reference : str
        Controller of the paired comparison (falls back to the last controller of the
        study, with a note, when absent).
    primary : str
        Score of the paired comparison, heat maps and sensitivity.
    n_boot, seed : int
        Bootstrap resamples and seed (the summary is deterministic).

    Returns
    -------
    Path
        Path of ``summary.md``.
    """
    from .sweep import read_results

    out = Path(out)
    info = json.loads((out / "study.json").read_text())
    df = read_results(out)
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    lines = [f"# {info['name']}: {info['kind']} summary", ""]
    if info.get("description"):
        lines += [info["description"].strip(), ""]
    n_expected = info["n_scenarios"] * len(info["controllers"])
    lines += [
        f"- study hash `{info['hash']}`, ehra {info.get('ehra_version', '?')}",
        f"- {info['n_scenarios']} scenarios x {len(info['controllers'])} controllers "
        f"({', '.join(info['controllers'])}) = {n_expected} runs; {len(df)} in the table",
        f"- grid axes: {', '.join(info['axes']) or 'none'}; drawn parameters: {', '.join(info['params']) or 'none'}",
        "",
    ]
    if df.empty:
        lines.append("No finished chunks yet.")
        path = out / "summary.md"
        path.write_text("\n".join(lines) + "\n")
        return path
    if len(df) < n_expected:
        lines += [f"**Incomplete:** {n_expected - len(df)} runs missing (rerun the command to resume).", ""]
    scores = [s for s in scores if s in df.columns]
    fails = failure_stats(df)
    lines += ["## Failed runs", "",
              "Failed: non-finite state, non-finite score, max |e| above `fail_error_rad`, or invalid drawn "
              "parameters. 95 % Wilson intervals.", ""]
    lines.append(_md_table(
        ["controller", "runs", "failed", "fraction [95 % CI]", "commonest reasons"],
        [[r.controller, r.runs, r.failed, f"{r.failed_frac:.3f} [{r.lo:.3f}, {r.hi:.3f}]", r.reasons or "–"]
         for r in fails.itertuples()],
    ))
    lines.append("")
    stats = controller_stats(df, scores, n_boot, seed)
    lines += ["## Scores per controller", "",
              "Over the runs that did not fail; [95 % percentile-bootstrap CI] over scenarios; worst = maximum.", ""]
    for s in scores:
        sub = stats[stats["score"] == s]
        lines += [f"### {s}", ""]
        lines.append(_md_table(
            ["controller", "n", "mean [CI]", "median [CI]", "p95 [CI]", "worst"],
            [[r.controller, r.n, f"{_fmt(r.mean)} [{_fmt(r.mean_lo)}, {_fmt(r.mean_hi)}]",
              f"{_fmt(r.median)} [{_fmt(r.median_lo)}, {_fmt(r.median_hi)}]",
              f"{_fmt(r.p95)} [{_fmt(r.p95_lo)}, {_fmt(r.p95_hi)}]", _fmt(r.worst)] for r in sub.itertuples()],
        ))
        lines.append("")
    ctrls = _controllers(df)
    ref = reference
    if ref not in ctrls:
        ref = ctrls[-1]
        note = f"({reference} is not in this study; compared against {ref} instead.)"
    else:
        note = ""
    if len(ctrls) > 1:
        pc = paired_comparison(df, ref, primary, n_boot, seed)
        lines += [f"## Paired comparison against {ref} ({primary})", "",
                  f"Same scenarios and noise. Win rate = fraction of scenarios where {ref} scores lower "
                  "(failed = +inf, both failed left out, ties 1/2); diff = controller - "
                  f"{ref} over pairs where both succeeded. {note}", ""]
        lines.append(_md_table(
            ["controller", "pairs", f"{ref} win rate [CI]", "mean diff [CI]", "median diff", "median ratio"],
            [[r.controller, r.n_pairs, f"{r.win_rate:.3f} [{r.win_lo:.3f}, {r.win_hi:.3f}]",
              f"{_fmt(r.mean_diff)} [{_fmt(r.diff_lo)}, {_fmt(r.diff_hi)}]", _fmt(r.median_diff),
              _fmt(r.ratio_median)] for r in pc.itertuples()],
        ))
        lines.append("")
        if info["axes"]:
            pa = paired_by_axis(df, info["axes"], ref, primary)
            lines += [f"### {ref} win rate at each axis value", ""]
            others = [c for c in ctrls if c != ref]
            body = []
            for (ax, val), g in pa.groupby(["axis", "value"], sort=False):
                cells = {r.controller: f"{r.win_rate:.2f} (x{_fmt(r.ratio_median, 3)})" for r in g.itertuples()}
                body.append([ax, _fmt(float(val)), *[cells.get(c, "–") for c in others]])
            lines.append(_md_table(["axis", "value", *[f"vs {c}" for c in others]], body))
            lines += ["", "Cells: win rate of " + ref + " (median score ratio controller / " + ref + ").", ""]
    if info["params"]:
        sens = _sensitivity(df, info["params"], primary)
        lines += [f"## Sensitivity (Spearman rank correlation of {primary} with each drawn parameter)", ""]
        lines.append(_md_table(["controller", *info["params"]],
                               [[r["controller"], *[_fmt(r[p], 2) for p in info["params"]]]
                                for r in sens.to_dict("records")]))
        lines.append("")
    made = _figures(df, info, scores, ref, fig_dir, primary)
    if made:
        lines += ["## Figures", ""] + [f"![{m}](figures/{m})" for m in made] + [""]
    path = out / "summary.md"
    tmp = path.with_name(".tmp-summary.md")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path
