"""Table 1, the claims and the honesty notes of a reproduction, from its cells.

Below both :mod:`ehra.studies.reproduce` (which runs the cells and writes
``table1.csv``, ``table1.md`` and ``claims.json``) and :mod:`ehra.studies.fair` (the
equal-budget table ``table1_tuned.*`` and the statistics over seeds), so that neither
imports the other.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from .._atomic import write_json
from ..analysis import ESTIMATED_STATES
from .study import ReproductionStudy

__all__ = ["TABLE_COLUMNS", "table_rows", "write_csv", "table_markdown", "build_claims", "honesty_notes", "rank_order",
           "write_json"]

#: columns of table1.csv, in order (after ``case, controller``)
TABLE_COLUMNS = (
    "rmse_rad",
    "are_pct",
    "are_excluded_frac",
    "nare_pct",
    "max_abs_err_rad",
    "mean_abs_err_rad",
    "std_err_rad",
    "rmse_final_window_rad",
    "are_final_window_pct",
    "nare_final_window_pct",
    "max_abs_err_final_window_rad",
    "effort_rms_rad_s",
    "chatter_p99_rad_s",
    "saturated_frac",
    "pump_energy_J",
)



def rank_order(values: list[float]) -> list[int]:
    """Rank 1 = smallest; non-finite values rank last."""
    keyed = [(v if math.isfinite(v) else math.inf, i) for i, v in enumerate(values)]
    order = sorted(keyed)
    ranks = [0] * len(values)
    for r, (_, i) in enumerate(order, start=1):
        ranks[i] = r
    return ranks


def table_rows(study: ReproductionStudy, cells: list) -> list[dict]:
    """Rows of table1.csv (study order) with ``rank`` by RMSE within each case."""
    rows = []
    for case in study.case_names:
        group = [c for c in cells if c.case == case]
        ranks = rank_order([c.metrics["rmse_rad"] for c in group])
        for c, r in zip(group, ranks):
            row = {"case": case, "controller": c.controller}
            for k in TABLE_COLUMNS:
                row[k] = c.metrics[k]
            row["rank_rmse"] = r
            row["success"] = c.success
            row["status"] = c.status
            rows.append(row)
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts with the same keys) as CSV; floats with ``repr`` (exact round trip)."""
    cols = list(rows[0].keys())
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for row in rows:
            w.writerow([repr(v) if isinstance(v, float) else v for v in row.values()])


def table_markdown(study: ReproductionStudy, rows: list[dict]) -> str:
    """The paper's Table 1 layout: per case a row of ours and a row of the paper's."""
    ctrls = list(study.controllers)
    head = "| case | source | " + " | ".join(c.upper() for c in ctrls) + " | best |"
    sep = "|---|---|" + "---|" * (len(ctrls) + 1)
    lines = [
        f"# Table 1: RMSE [rad] / ARE [%] (rank by RMSE) -- study {study.id}, {study.duration:g} s runs",
        "",
        "Ours: ehra, plant `" + study.plant + "`, rig `" + study.rig().preset + "`, seed "
        + str(study.seed) + ". Paper: Table 1 of the paper (AMESim co-simulation, a different rig: "
        "absolute values do not carry over, ranks do).",
        "",
        head,
        sep,
    ]
    for case in study.case_names:
        group = {r["controller"]: r for r in rows if r["case"] == case}
        cells = []
        for c in ctrls:
            r = group.get(c)
            mark = "" if r is None or r.get("status", "ok") == "ok" else f" **{r['status'].upper()}**"
            cells.append("n/a" if r is None else f"{r['rmse_rad']:.6f} / {r['are_pct']:.4f} (#{r['rank_rmse']}){mark}")
        best = min(group.values(), key=lambda r: r["rank_rmse"])["controller"].upper() if group else "n/a"
        lines.append(f"| {case} | ours | " + " | ".join(cells) + f" | {best} |")
        paper = study.paper_table1.get(case, {})
        if paper:
            vals = [paper.get(c, (math.nan, math.nan)) for c in ctrls]
            pr = rank_order([v[0] for v in vals])
            pcells = [
                "n/a" if not math.isfinite(v[0]) else f"{v[0]:.6f} / {v[1]:.6f} (#{r})" for v, r in zip(vals, pr)
            ]
            pbest = ctrls[pr.index(1)].upper()
            lines.append(f"| {case} | paper | " + " | ".join(pcells) + f" | {pbest} |")
    lines += [
        "",
        "ARE (paper eq. 45) excludes samples where |r| < 1 % of the peak reference; the fraction "
        "excluded is `are_excluded_frac` in table1.csv. The paper's ARE column is reproduced as printed.",
        "A cell marked **UNSTABLE**, **OVERPRESSURE**, **SATURATED** (or another failed verdict, `status` in "
        "table1.csv; ehra.verdict) is not a valid result: its RMSE is shown but does not rank a working controller.",
        "",
    ]
    return "\n".join(lines)


def build_claims(study: ReproductionStudy, cells: list, rows: list[dict]) -> dict:
    """claims.json: the paper's two claims for the featured controller, per case."""
    cl = study.claims
    feat = study.featured
    by = {(c.case, c.controller): c for c in cells}
    row_by = {(r["case"], r["controller"]): r for r in rows}
    c1_cases, c2_cases = {}, {}
    for case in study.case_names:
        cell = by[(case, feat)]
        p = cell.claim1
        strict_met = p["strict_pct"] is not None and p["strict_pct"] < cl.position_error_pct
        excl_met = p["excluding_load_steps_pct"] is not None and p["excluding_load_steps_pct"] < cl.position_error_pct
        c1_cases[case] = {
            **p,
            "met_strict": bool(strict_met),
            "met_excluding_load_steps": bool(excl_met),
            "table": {k: row_by[(case, feat)][k] for k in ("rmse_rad", "max_abs_err_rad", "max_abs_err_final_window_rad")},
            "all_controllers_strict_pct": {k: by[(case, k)].claim1["strict_pct"] for k in study.controllers},
        }
        states = cell.claim2
        c2_cases[case] = {
            "states": {s: {**v, "met": bool(v["pct"] < cl.estimation_error_pct)} for s, v in states.items()},
            "met": bool(states) and all(v["pct"] < cl.estimation_error_pct for v in states.values()),
        }
    expected_states = sorted(ESTIMATED_STATES)
    missing_states = {
        case: [s for s in expected_states if s not in c2_cases[case]["states"]] for case in study.case_names
    }
    notes = []
    if study.duration <= cl.position_skip_s:
        notes.append(
            f"the runs ({study.duration:g} s) end before the {cl.position_skip_s:g} s that claim 1 skips: "
            "claim 1 has no samples and counts as not met"
        )
    return {
        "study": study.id,
        "controller": feat,
        "duration_s": study.duration,
        "notes": notes,
        "claim_1": {
            "text": "position error below 0.5 %",
            "definition": (
                f"max |r - theta| over t >= {cl.position_skip_s:g} s divided by the peak |r|, in %; "
                f"strictly, and excluding {cl.load_step_exclusion_s:g} s after each load step"
            ),
            "threshold_pct": cl.position_error_pct,
            "cases": c1_cases,
            "met_strict": all(v["met_strict"] for v in c1_cases.values()),
            "met_excluding_load_steps": all(v["met_excluding_load_steps"] for v in c1_cases.values()),
            "met": all(v["met_strict"] for v in c1_cases.values()),
        },
        "claim_2": {
            "text": "state estimation errors within 1 % after 0.2 s",
            "definition": (
                f"for each estimated state (theta, omega, a34 = (D_a/J)(P1 - P2)), max |estimate - true| "
                f"over t > {cl.estimation_skip_s:g} s divided by max |true| over the same samples, in %"
            ),
            "threshold_pct": cl.estimation_error_pct,
            "cases": c2_cases,
            "missing_estimates": {k: v for k, v in missing_states.items() if v},
            "met": all(v["met"] for v in c2_cases.values()) and not any(missing_states.values()),
        },
    }


def honesty_notes(study: ReproductionStudy, rows: list[dict], cells: list | None = None, gains_note: str | None = None) -> list[str]:
    """Sentences on who wins each case, with the figures that bear on why (``gains_note``
    replaces the sentence on which gains ran)."""
    feat = study.featured
    share = {(c.case, c.controller): c.err_share_disturbance_freq for c in (cells or [])}
    fdist = float(study.disturbance_obj().sine_frequency)
    notes = []
    msg = {(c.case, c.controller): c.message for c in (cells or [])}
    for r in rows:  # the diagnostics come first: a failed verdict explains a cell before any ranking does
        if r.get("status", "ok") != "ok":
            notes.append(f"{r['case']}/{r['controller'].upper()}: verdict {r['status']} -- "
                         f"{msg.get((r['case'], r['controller'])) or r['status']}.")
    for case in study.case_names:
        group = {r["controller"]: r for r in rows if r["case"] == case}
        win = min(group.values(), key=lambda r: r["rank_rmse"])
        f = group[feat]
        paper = study.paper_table1.get(case, {})
        ks = [k for k in group if k in paper]  # the paper's controllers (pidff is ours)
        if paper and len(ks) >= 2:
            pr = dict(zip(ks, rank_order([paper[k][0] for k in ks])))
            notes.append(
                f"{case} ranks by RMSE, ours (paper): "
                + ", ".join(f"{k.upper()} {group[k]['rank_rmse']} ({pr[k]})" for k in ks)
                + "."
            )
        if win["controller"] == feat:
            second = sorted(group.values(), key=lambda r: r["rank_rmse"])[1:2]
            extra = f"; next {second[0]['controller'].upper()} {second[0]['rmse_rad']:.4g} rad" if second else ""
            notes.append(f"{case}: {feat.upper()} has the lowest RMSE ({f['rmse_rad']:.4g} rad{extra}).")
            continue
        why = [
            f"{case}: {feat.upper()} does not win -- {win['controller'].upper()} has the lowest RMSE "
            f"({win['rmse_rad']:.4g} rad against {f['rmse_rad']:.4g} rad, rank {f['rank_rmse']})."
        ]
        facts = []
        if f["rmse_final_window_rad"] < f["rmse_rad"] * 0.8:
            facts.append(
                f"its error is still falling (last-window RMSE {f['rmse_final_window_rad']:.4g} rad vs "
                f"{f['rmse_rad']:.4g} rad over the whole run), so learning had not converged"
            )
        if win["rmse_final_window_rad"] < f["rmse_final_window_rad"]:
            facts.append(
                f"over the last window {win['controller'].upper()} is still better "
                f"({win['rmse_final_window_rad']:.4g} vs {f['rmse_final_window_rad']:.4g} rad)"
            )
        else:
            facts.append(
                f"over the last window {feat.upper()} is better ({f['rmse_final_window_rad']:.4g} vs "
                f"{win['rmse_final_window_rad']:.4g} rad): the whole-run figure is set by the early iterations"
            )
        sf, sw = share.get((case, feat)), share.get((case, win["controller"]))
        if sf is not None and sw is not None:
            facts.append(
                f"{100 * sf:.0f} % of {feat.upper()}'s error variance ({100 * sw:.0f} % of "
                f"{win['controller'].upper()}'s) lies within 10 % of the {fdist:g} Hz disturbance torque, which is "
                "not periodic with the reference, so learning cannot remove it: the case is decided by "
                "disturbance rejection"
            )
        if f["saturated_frac"] > 0.01:
            facts.append(f"its command is saturated {100 * f['saturated_frac']:.2g} % of the time")
        if f["chatter_p99_rad_s"] > 2 * max(win["chatter_p99_rad_s"], 1e-12):
            facts.append(
                f"its command is noisier (p99 |du| {f['chatter_p99_rad_s']:.3g} vs "
                f"{win['chatter_p99_rad_s']:.3g} rad/s per step): sensor noise reaches it through the observer"
            )
        why.append(
            "Measured facts: " + "; ".join(facts) + ". " + (gains_note or "Every controller runs with its documented "
            "default gains, the same for every case,") + " on a rig with sensor noise, quantisation, friction, valves "
            "and a motor lag that the paper's models do not share; the study was not tuned to reproduce the paper's "
            "ranking."
        )
        notes.append(" ".join(why))
    return notes
