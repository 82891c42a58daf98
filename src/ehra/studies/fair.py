"""A fair comparison: default against equal-budget tuned gains, every study cell over seeds.

``ehra reproduce`` runs each (case, controller) once, at the study's seed, with the
documented defaults (``table1.csv``) and with the equal-budget tuned gains
(``table1_tuned.csv``; :mod:`ehra.tune.shipped`). ``ehra reproduce --seeds N`` adds the
statistics of this module: every (case, controller, gain set) over ``N`` seeds (seed
index 0 is the study's seed of that case, so the single-run tables are one draw of it;
the others come from the same ``SeedSequence`` stream, :func:`seed_grid`), each cell one
:func:`ehra.sim.simulate_batch` over gain sets x seeds with no stored signals. The
statistics reuse :mod:`ehra.studies.summary`: percentile-bootstrap CIs of the mean over
seeds, and paired comparisons over the same seeds (win rates with CIs, mean
differences with CIs).

Scores: RMSE [rad], and nARE [%] (``nare_pct``: mean |e| over the mean |r|, the primary
relative score: it is defined on every sample); the paper's ARE (eq. 45, ``are_pct``) is
kept, computed over the samples with |r| >= 1 % of the peak reference only (the excluded
share is ``are_excluded_frac``), since it divides by |r| sample by sample.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from .._atomic import write_json
from ..verdict import HEALTHY_STATUSES
from .tables import build_claims, honesty_notes, table_markdown, table_rows, write_csv

__all__ = ["STAT_SCORES", "seed_grid", "run_batch_rows", "run_seeds", "cell_stats", "fmt_ci", "tuned_vs_default",
           "paired_against", "stats_markdown", "table_rows_from_cells"]

#: scores summarised over seeds (nARE first among the relative ones)
STAT_SCORES = ("rmse_rad", "nare_pct", "are_pct", "are_excluded_frac", "rmse_final_window_rad", "chatter_p99_rad_s")


def seed_grid(study, n_seeds: int) -> dict:
    """``{case: [seed_0, ..., seed_{n-1}]}``; ``seed_0`` is the study's seed of the case.

    Seed ``j`` of case ``i`` is word ``j * n_cases + i`` of
    :func:`ehra.sim.scenario_seeds` ``(study.seed, n_cases * n_seeds)`` (its first
    ``n_cases`` words are :meth:`Study.case_seeds`).
    """
    from ..errors import ConfigError
    from ..sim import scenario_seeds

    if not isinstance(n_seeds, int) or n_seeds < 1:
        raise ConfigError(f"seeds = {n_seeds!r}: expected a positive integer")
    names = list(study.case_names)
    words = scenario_seeds(study.seed, len(names) * n_seeds)
    grid = {c: [int(words[j * len(names) + i]) for j in range(n_seeds)] for i, c in enumerate(names)}
    assert all(grid[c][0] == s for c, s in study.case_seeds().items())
    return grid


def run_batch_rows(rig, controller, reference, disturbance, seeds, gain_list, study, *, case, labels,
                   label_key="gains", extra=None) -> list:
    """Run every gain set of ``gain_list`` on every seed as one batch; one row per run.

    Rows: ``case, controller, <label_key>, scenario`` (seed index), ``seed, status`` and
    the scores of :data:`STAT_SCORES` (plus every metric of the run).
    """
    from ..sim import simulate_batch

    n, k = len(seeds), len(gain_list)
    res = simulate_batch(
        rig, controller, reference, disturbance, seeds=list(seeds) * k, plant=study.plant,
        gains=[g or {} for g in gain_list for _ in range(n)], duration=float(study.duration), signals=(),
    )
    status = np.atleast_1d(np.asarray(res.status, dtype=object)).astype(str)
    rows = []
    for j, lab in enumerate(labels):
        for i, s in enumerate(seeds):
            m = j * n + i
            row = {"case": case, "controller": controller, label_key: lab, "scenario": i, "seed": int(s),
                   "status": str(status[m]), "reason": "" if status[m] == "ok" else str(status[m])}
            if label_key == "controller":
                row["controller"] = lab
            row.update({key: float(np.asarray(v)[m]) for key, v in res.metrics.items()})
            row.update(extra or {})
            rows.append(row)
    return rows


def run_seeds(study, gain_sets: dict, n_seeds: int = 10, progress: bool = True):
    """Every (case, controller, gain set) of ``study`` over ``n_seeds`` seeds.

    Parameters
    ----------
    study : Study
    gain_sets : dict of str -> dict
        ``{label: {controller: {gain: value}}}``, e.g. ``{"default": {}, "tuned": sets}``
        (a controller missing from a set runs with its defaults).
    n_seeds : int

    Returns
    -------
    pandas.DataFrame
        One row per run (see :func:`run_batch_rows`).
    """
    import pandas as pd

    grid = seed_grid(study, n_seeds)
    rig, dist = study.rig(), study.disturbance_obj()
    labels = list(gain_sets)
    rows = []
    for case in study.case_names:
        ref = study.case(case).reference()
        for ctrl in study.controllers:
            t0 = time.perf_counter()
            gl = [dict(gain_sets[lab].get(ctrl) or study.gains.get(ctrl) or {}) for lab in labels]
            rows += run_batch_rows(rig, ctrl, ref, dist, grid[case], gl, study, case=case, labels=labels)
            if progress:
                print(f"  seeds {case}/{ctrl}: {len(labels)} x {n_seeds} runs in {time.perf_counter() - t0:.1f} s",
                      file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def cell_stats(df, group=("case", "controller", "gains"), scores=STAT_SCORES, n_boot: int = 1000, seed: int = 0):
    """Mean of each score per group over the seeds with its 95 % bootstrap CI
    (:func:`ehra.studies.summary.bootstrap_ci`), over the healthy runs (verdict ``ok`` or
    ``poor_tracking``: :data:`ehra.verdict.HEALTHY_STATUSES`; ``failed`` counts the others).

    Returns
    -------
    pandas.DataFrame
        ``*group, n, failed`` and ``<score>, <score>_lo, <score>_hi``, plus ``<score>_sd``.
    """
    import pandas as pd

    from .summary import bootstrap_ci

    rows = []
    for gi, (key, sub) in enumerate(df.groupby(list(group), sort=False)):
        ok = sub[sub["status"].isin(HEALTHY_STATUSES)]
        row = dict(zip(group, key if isinstance(key, tuple) else (key,)))
        row["n"], row["failed"] = int(len(ok)), int(len(sub) - len(ok))
        for si, s in enumerate(scores):
            if s not in sub:
                continue
            x = ok[s].to_numpy(float)
            x = x[np.isfinite(x)]
            row[s] = float(np.mean(x)) if x.size else math.nan
            row[f"{s}_sd"] = float(np.std(x, ddof=1)) if x.size > 1 else math.nan
            row[f"{s}_lo"], row[f"{s}_hi"] = bootstrap_ci(x, np.mean, n_boot, seed + 1000 * gi + si)
        rows.append(row)
    return pd.DataFrame(rows)


def fmt_ci(row, score, scale=1.0, digits=3) -> str:
    """``mean [lo, hi]`` of ``score`` in a :func:`cell_stats` row, times ``scale``."""
    v, lo, hi = (row[score] * scale, row[f"{score}_lo"] * scale, row[f"{score}_hi"] * scale)
    if not math.isfinite(v):
        return "–"
    return f"{v:.{digits}g} [{lo:.{digits}g}, {hi:.{digits}g}]"


def tuned_vs_default(df, score: str = "rmse_rad", tuned: str = "tuned", default: str = "default",
                     n_boot: int = 1000, seed: int = 0):
    """Per (case, controller): tuned against default gains over the same seeds.

    Returns
    -------
    pandas.DataFrame
        ``case, controller, score, n_pairs, win_rate`` (share of seeds where the tuned
        gains score lower), ``win_lo, win_hi``, ``mean_diff, diff_lo, diff_hi``
        (default - tuned), ``ratio_median`` (default / tuned).
    """
    import pandas as pd

    from .summary import paired_comparison

    out = []
    for (case, ctrl), sub in df.groupby(["case", "controller"], sort=False):
        d = sub[sub["gains"].isin([tuned, default])].copy()
        d["controller"] = d["gains"]
        pc = paired_comparison(d, reference=tuned, score=score, n_boot=n_boot, seed=seed)
        for r in pc.to_dict("records"):
            out.append({"case": case, "controller": ctrl, "score": score, **{k: v for k, v in r.items()
                                                                             if k != "controller"}})
    return pd.DataFrame(out)


def paired_against(df, reference: str, score: str = "rmse_rad", n_boot: int = 1000, seed: int = 0):
    """Per (case, gain set): every controller against ``reference`` over the same seeds
    (:func:`ehra.studies.summary.paired_comparison`; ``win_rate`` is the reference's)."""
    import pandas as pd

    from .summary import paired_comparison

    out = []
    for (case, lab), sub in df.groupby(["case", "gains"], sort=False):
        if reference not in set(sub["controller"]):
            continue
        pc = paired_comparison(sub, reference=reference, score=score, n_boot=n_boot, seed=seed)
        for r in pc.to_dict("records"):
            out.append({"case": case, "gains": lab, "score": score, **r})
    return pd.DataFrame(out)


def stats_markdown(study, df, n_seeds: int) -> str:
    """``stats.md``: per case and controller the mean RMSE and nARE with CIs, defaults
    beside tuned; the tuned-vs-default paired comparison; the featured controller against
    each other one."""
    stats = cell_stats(df)
    labels = list(dict.fromkeys(df["gains"]))
    ctrls = list(study.controllers)
    lines = [f"# Study {study.id} over {n_seeds} seeds ({study.duration:g} s runs)", "",
             "Mean over the seeds [95 % percentile-bootstrap CI, resampling seeds]; seed 0 is the single run of "
             "table1.csv / table1_tuned.csv. nARE = mean|e| / mean|r| (every sample); ARE = paper eq. 45 (samples "
             "with |r| < 1 % of the peak excluded, share in stats.csv). A cell with failed runs says how many.", ""]
    for score, scale, unit in (("rmse_rad", 1e3, "mrad"), ("nare_pct", 1.0, "%"), ("are_pct", 1.0, "%")):
        lines += [f"## {score} [{unit}]", "", "| case | gains | " + " | ".join(c.upper() for c in ctrls) + " |",
                  "|---|---|" + "---|" * len(ctrls)]
        for case in study.case_names:
            for lab in labels:
                cells = []
                for c in ctrls:
                    r = stats[(stats["case"] == case) & (stats["controller"] == c) & (stats["gains"] == lab)]
                    if r.empty:
                        cells.append("–")
                        continue
                    r = r.iloc[0]
                    cells.append(fmt_ci(r, score, scale) + ("" if r["failed"] == 0 else f" ({r['failed']} failed)"))
                lines.append(f"| {case} | {lab} | " + " | ".join(cells) + " |")
        lines.append("")
    if {"default", "tuned"} <= set(labels):
        tv = tuned_vs_default(df)
        lines += ["## Tuned against default gains (RMSE, paired over the seeds)", "",
                  "win = share of seeds where the tuned gains have the lower RMSE; diff = default - tuned [mrad]; "
                  "ratio = median of default / tuned.", "",
                  "| case | " + " | ".join(c.upper() for c in ctrls) + " |", "|---|" + "---|" * len(ctrls)]
        for case in study.case_names:
            cells = []
            for c in ctrls:
                r = tv[(tv["case"] == case) & (tv["controller"] == c)]
                if r.empty:
                    cells.append("–")
                    continue
                r = r.iloc[0]
                cells.append(f"win {r['win_rate']:.2f}, diff {1e3 * r['mean_diff']:+.3g} [{1e3 * r['diff_lo']:+.3g}, "
                             f"{1e3 * r['diff_hi']:+.3g}], x{r['ratio_median']:.3g}")
            lines.append(f"| {case} | " + " | ".join(cells) + " |")
        lines.append("")
    feat = study.featured
    for score in ("rmse_rad", "nare_pct"):
        pa = paired_against(df, feat, score)
        if pa.empty:
            continue
        others = [c for c in ctrls if c != feat]
        lines += [f"## {feat.upper()} against each controller ({score}, paired over the seeds)", "",
                  f"Cells: share of seeds where {feat.upper()} scores lower [95 % CI] (median ratio controller / "
                  f"{feat.upper()}).", "",
                  "| case | gains | " + " | ".join(c.upper() for c in others) + " |",
                  "|---|---|" + "---|" * len(others)]
        for case in study.case_names:
            for lab in labels:
                sub = pa[(pa["case"] == case) & (pa["gains"] == lab)]
                cells = []
                for c in others:
                    r = sub[sub["controller"] == c]
                    cells.append("–" if r.empty else f"{r.iloc[0]['win_rate']:.2f} [{r.iloc[0]['win_lo']:.2f}, "
                                 f"{r.iloc[0]['win_hi']:.2f}] (x{r.iloc[0]['ratio_median']:.3g})")
                lines.append(f"| {case} | {lab} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def table_rows_from_cells(study, cells):
    """table1 rows of a run (:func:`ehra.studies.tables.table_rows`)."""
    return table_rows(study, cells)


# ---------------------------------------------------------------------------
# ehra reproduce hooks: the equal-budget table and the statistics over seeds
# ---------------------------------------------------------------------------


def tuned_study(study, gains):
    """``(gain sets, study with them)`` for ``ehra reproduce --gains`` (``(None, None)``: none).

    ``gains``: ``"tuned"`` (the shipped gains of the study's rig preset; skipped, with a
    warning, when the study overrides rig parameters or none are shipped for the
    preset: they were tuned on the preset rig, not on the user's), a folder of gains
    files, or ``None`` / ``"none"``.
    """
    import warnings

    from ..tune.shipped import load_gain_sets, shipped_dir

    if gains is None or str(gains) == "none":
        return None, None
    if str(gains) == "tuned":
        if study.rig_overrides or not shipped_dir(study.rig_preset).is_dir():
            why = ("the study overrides rig parameters" if study.rig_overrides
                   else f"no tuned gains are shipped for rig {study.rig_preset!r}")
            warnings.warn(f"equal-budget table skipped: {why} (the shipped gains were tuned on the preset rig); "
                          "tune for this rig with `ehra tune` and pass --gains DIR", stacklevel=2)
            return None, None
    sets = load_gain_sets(gains, study.controllers, preset=study.rig_preset)
    merged = {c: {**(study.gains.get(c) or {}), **sets[c]} for c in study.controllers}
    return sets, study.replace(gains=merged)


def _source(gains) -> str:
    return "tuned" if str(gains) == "tuned" else str(gains)


def side_by_side_markdown(study, rows, rows_t, source: str) -> str:
    """Defaults against equal-budget tuned gains, per case and controller (RMSE, nARE, rank)."""
    ctrls = list(study.controllers)
    d = {(r["case"], r["controller"]): r for r in rows}
    t = {(r["case"], r["controller"]): r for r in rows_t}
    lines = [f"# Table 1, defaults and equal-budget tuned gains -- study {study.id}, {study.duration:g} s runs, seed "
             f"{study.seed}", "",
             f"Tuned gains: `{source}` (each controller tuned by `ehra tune` with the same budget of closed-loop "
             "evaluations on training scenarios disjoint from these cases: docs/tuning.md). Cells: RMSE [mrad] / "
             "nARE [%] (rank by RMSE within the case and gain set); a failed verdict is marked.", "",
             "| case | gains | " + " | ".join(c.upper() for c in ctrls) + " | best |",
             "|---|---|" + "---|" * (len(ctrls) + 1)]
    for case in study.case_names:
        for lab, src in (("defaults", d), ("tuned", t)):
            cells, best = [], None
            for c in ctrls:
                r = src.get((case, c))
                if r is None:
                    cells.append("n/a")
                    continue
                mark = "" if r.get("status", "ok") == "ok" else f" **{r['status'].upper()}**"
                cells.append(f"{1e3 * r['rmse_rad']:.3f} / {r['nare_pct']:.3f} (#{r['rank_rmse']}){mark}")
                if r["rank_rmse"] == 1:
                    best = c.upper()
            lines.append(f"| {case} | {lab} | " + " | ".join(cells) + f" | {best} |")
        ratio = [f"x{d[(case, c)]['rmse_rad'] / t[(case, c)]['rmse_rad']:.2f}" if (case, c) in d and (case, c) in t
                 else "n/a" for c in ctrls]
        lines.append(f"| {case} | defaults / tuned | " + " | ".join(ratio) + " | |")
    lines += ["", "One run per cell at the study's seed; `ehra reproduce --seeds 10` gives CIs over seeds (stats.md).",
              "nARE = mean|e| / mean|r| in % (every sample); the paper's ARE (eq. 45, samples with |r| < 1 % of the "
              "peak excluded) is in table1_tuned.csv.", ""]
    return "\n".join(lines)


def write_tuned(tmp, study, study_t, cells, cells_t, gains) -> dict:
    """Write ``table1_tuned.csv``, ``table1_tuned.md`` and ``claims_tuned.json``."""
    rows = table_rows(study, cells)
    rows_t = table_rows(study_t, cells_t)
    write_csv(tmp / "table1_tuned.csv", rows_t)
    source = _source(gains)
    md = side_by_side_markdown(study, rows, rows_t, source) + "\n" + table_markdown(study_t, rows_t).replace(
        "# Table 1:", "# Table 1 with the tuned gains:", 1)
    (tmp / "table1_tuned.md").write_text(md)
    claims = build_claims(study_t, cells_t, rows_t)
    write_json(tmp / "claims_tuned.json", claims)
    notes = honesty_notes(study_t, rows_t, cells_t, gains_note=f"Every controller runs with its equal-budget tuned "
                                                               f"gains ({source}), the same for every case,")
    return {"files": ["table1_tuned.csv", "table1_tuned.md", "claims_tuned.json"], "source": source, "rows": rows_t,
            "study": study_t, "claims": claims, "notes": notes, "md": md}


def write_seed_stats(tmp, study, df, n_seeds: int) -> list:
    """Write ``seeds.csv`` (every run), ``stats.csv`` (cell means with CIs) and ``stats.md``."""
    df.to_csv(tmp / "seeds.csv", index=False)
    cell_stats(df).to_csv(tmp / "stats.csv", index=False)
    (tmp / "stats.md").write_text(stats_markdown(study, df, n_seeds))
    return ["seeds.csv", "stats.csv", "stats.md"]
