"""The report folder of ``ehra compare`` (:func:`ehra.tune.compare.compare`).

Files: ``report.md`` and ``report.html`` (the same content), ``ranking.csv`` (tuned and
default rankings with intervals and resolved/tie), ``runs.csv`` (every held-out run),
``cells.csv`` (one row per tuning), ``budget_curve.csv`` and ``budget.png`` (best
feasible training objective against evaluations, per controller, over the repeats),
``margins.csv`` (margins of the tuned winners' linearised loops), ``gains/`` (one gains
file per tuning, bound to the rig), ``replay/`` (one run configuration per
(controller, gains, case): ``ehra run --config replay/X.toml --seed S --out DIR`` redoes
that held-out run), ``summary.json`` and ``manifest.json`` (last).
"""

from __future__ import annotations

import html
import json
import math
import shutil

import numpy as np

from .scenarios import load_step_note

__all__ = ["write_report"]

WINNERS = 2
"""Margins are computed for this many controllers at the top of the tuned ranking."""


def _fmt(v, scale=1e3, nd=3):
    return "n/a" if v is None or not np.isfinite(v) else f"{v * scale:.{nd}g}"


def _table(df) -> list[str]:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(str(r[c]) for c in cols) + " |")
    return lines


def _replay_table(rig, controller, gains: dict, scen, duration, plant) -> dict:
    from ..params import to_dict

    return {
        "preset": rig.preset, "plant": plant, "controller": controller, "duration": float(duration),
        "seed": int(scen.seed), "delay_steps": int(scen.delay_steps), "rig": to_dict(rig), "gains": gains,
        "reference": {"kind": type(scen.reference).__name__, **to_dict(scen.reference)},
        "disturbance": {"base": "none", **to_dict(scen.disturbance)},
    }


def _curves(infos, settings):
    import pandas as pd

    rows = []
    for info in infos.values():
        for k, v in enumerate(info["curve"]):
            rows.append({"controller": info["controller"], "repeat": info["repeat"], "evaluations": k + 1,
                         "best_train_rad": np.nan if v is None else v})
    df = pd.DataFrame(rows)
    g = df.groupby(["controller", "evaluations"]).best_train_rad
    return pd.DataFrame({"mean_rad": g.mean(), "min_rad": g.min(), "max_rad": g.max()}).reset_index()


def _plot(curves, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for c, g in curves.groupby("controller"):
        ax.plot(g.evaluations, g.mean_rad * 1e3, label=c)
        ax.fill_between(g.evaluations, g.min_rad * 1e3, g.max_rad * 1e3, alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("evaluations (budget spent)")
    ax.set_ylabel("best feasible training RMSE [mrad]")
    ax.set_title(title)
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(out, work, settings, rig, plant, runs, infos, evaluation, left_out, config_path, wall, *,
                 ranking, ranking_default, owned):
    """Write the report folder atomically; returns the tuned ranking (DataFrame)."""
    import pandas as pd

    from .. import __version__
    from .._atomic import atomic_dir, write_manifest, write_text
    from ..config import dump_toml

    cells = pd.DataFrame([{k: v for k, v in i.items() if k not in ("curve", "gains", "default_gains", "bounds")}
                          for i in infos.values()])
    curves = _curves(infos, settings)
    status = (runs[runs.gains == "tuned"].groupby("controller").status
              .apply(lambda s: ", ".join(f"{k} {v}" for k, v in s.value_counts().items())))
    margins_rows = []
    from ..margins import margins

    for c in list(ranking.controller[:WINNERS]):
        info = infos[f"{c}-r0"]
        try:
            m = margins(rig, c, info["gains"], plant="design+drive", delay_steps=settings.delay_steps)
            margins_rows.append({"controller": c, "gm_db": m["gm_db"], "pm_deg": m["pm_deg"], "dm_s": m["dm_s"],
                                 "stable": m["stable"], "note": ""})
        except Exception as exc:  # noqa: BLE001 - a controller the linearisation does not cover
            margins_rows.append({"controller": c, "gm_db": math.nan, "pm_deg": math.nan, "dm_s": math.nan,
                                 "stable": None, "note": f"{type(exc).__name__}: {exc}"})
    margins_df = pd.DataFrame(margins_rows)
    cfg = config_path or ""
    with atomic_dir(out, "--out", owned=owned) as tmp:
        (tmp / "gains").mkdir()
        (tmp / "replay").mkdir()
        for name in infos:
            shutil.copyfile(work / "cells" / f"{name}.toml", tmp / "gains" / f"{name}.toml")
        replay_cmds = []
        for (c, kind), g in runs[runs.repeat == 0].groupby(["controller", "gains"]):
            gains = infos[f"{c}-r0"]["gains" if kind == "tuned" else "default_gains"]
            from ..controllers import get_controller, make_gains
            from ..params import to_dict
            from .optimise import resolved_gains

            spec = get_controller(c)
            full = to_dict(make_gains(spec, gains, base=resolved_gains(spec, rig, make_gains(spec), None)))
            for case, scen in evaluation.items():
                name = f"{c}-{kind}-{case}.toml"
                write_text(tmp / "replay" / name, dump_toml(
                    _replay_table(rig, c, full, scen[0], settings.eval_duration, plant),
                    header=f"ehra compare replay: {c}, {kind} gains (repeat 0), case {case}; "
                           f"seeds {[s.seed for s in scen]}"))
                replay_cmds.append(f"ehra run --config replay/{name} --seed {scen[0].seed} --out DIR")
        runs.to_csv(tmp / "runs.csv", index=False)
        cells.to_csv(tmp / "cells.csv", index=False)
        both = pd.concat([ranking.assign(gains="tuned"), ranking_default.assign(gains="default")])
        both.to_csv(tmp / "ranking.csv", index=False)
        curves.to_csv(tmp / "budget_curve.csv", index=False)
        margins_df.to_csv(tmp / "margins.csv", index=False)
        _plot(curves, tmp / "budget.png", f"budget {settings.budget}, {settings.repeats} repeat(s)")
        md = _markdown(settings, rig, ranking, ranking_default, cells, status, margins_df, left_out, evaluation,
                       cfg, replay_cmds, wall)
        write_text(tmp / "report.md", md)
        write_text(tmp / "report.html", _html(md))
        summary = {"ehra_version": __version__, "settings": json.loads(json.dumps(vars_of(settings), default=str)),
                   "ranking": json.loads(ranking.to_json(orient="records")), "wall_s": wall,
                   "left_out_cases": [list(x) for x in left_out], "load_step_note": load_step_note(rig)}
        write_text(tmp / "summary.json", json.dumps(summary, indent=2, allow_nan=False, default=str)
                   .replace("NaN", "null"))
        write_manifest(tmp, {"ehra_output": "compare", "ehra_version": __version__})
    return ranking


def vars_of(settings) -> dict:
    import dataclasses

    return dataclasses.asdict(settings)


def _markdown(settings, rig, ranking, ranking_default, cells, status, margins_df, left_out, evaluation, cfg,
              replay_cmds, wall) -> str:
    r = ranking.copy()
    rows = []
    for _, x in r.iterrows():
        rows.append({"rank": x["rank"], "controller": x.controller, "mean [mrad]": _fmt(x.mean_rad),
                     "95 % interval [mrad]": f"{_fmt(x.lo_rad)} - {_fmt(x.hi_rad)}", "n": x.n,
                     "vs next": x.vs_next or "-",
                     "verdicts (tuned runs)": status.get(x.controller, "")})
    import pandas as pd

    d = {x.controller: x for _, x in ranking_default.iterrows()}
    inv = cells.groupby("controller").invalid.sum()
    per = []
    for _, x in r.iterrows():
        c = x.controller
        dd = d.get(c)
        per.append({"controller": c, "default [mrad]": _fmt(dd.mean_rad) if dd is not None else "n/a",
                    "tuned [mrad]": _fmt(x.mean_rad),
                    "ratio": "n/a" if dd is None else f"{dd.mean_rad / x.mean_rad:.3g}",
                    "invalid candidates": int(inv.get(c, 0))})
    lines = [
        f"# ehra compare: {', '.join(settings.controllers)} on rig `{rig.preset}`{' (' + cfg + ')' if cfg else ''}",
        "",
        f"Every controller tuned with the same budget ({settings.budget} evaluations), optimiser "
        f"`{settings.optimiser}`, search space `{settings.space}`, constraints and training scenarios; "
        f"{settings.repeats} tuning repeat(s) (seeds {settings.seed}..{settings.seed + settings.repeats - 1}); "
        f"held-out cases {', '.join(evaluation)} x {settings.eval_seeds} seed(s) of {settings.eval_duration:g} s. "
        f"Wall time of this call: {wall:.0f} s.",
        "",
        "## Ranking (tuned gains)",
        "",
        "Score: mean held-out RMSE over the cases; interval: 95 % Student t over (tuning repeat, evaluation seed); "
        "`vs next`: `resolved` when the 95 % interval of the paired differences to the next one excludes 0, "
        "else `tie`.",
        "",
        *_table(pd.DataFrame(rows)),
        "",
        "## Defaults and tuned",
        "",
        *_table(pd.DataFrame(per)),
        "",
    ]
    if left_out:
        lines += ["Cases left out (infeasible on this rig): " + "; ".join(f"`{c}`: {w}" for c, w in left_out), ""]
    note = load_step_note(rig)
    if note:
        lines += [f"Load: {note}.", ""]
    lines += ["## Margins of the winners (tuned, repeat 0; design model with drive lag)", "",
              *_table(margins_df.round(4)), "",
              "## Budget curves", "", "![budget](budget.png)", "",
              "Best feasible training RMSE against evaluations (`budget_curve.csv`: mean, min, max over repeats).", "",
              "## Replay", "", "Each held-out run (repeat 0): run from this folder",
              "", "```text", *replay_cmds[:60], "```", "",
              "(other seeds: the `--seed` values listed in each replay file's header; the gains files of every "
              "tuning are in `gains/`, usable with `ehra run --config RIG --gains gains/X.toml`).", ""]
    return "\n".join(lines)


def _html(md: str) -> str:
    """A simple HTML rendering of the Markdown report (tables as tables)."""
    out, in_code, table = [], False, []

    def flush():
        if table:
            head, body = table[0], table[2:]
            cells = lambda row, tag: "".join(f"<{tag}>{html.escape(c.strip())}</{tag}>" for c in row.strip("|").split("|"))
            out.append("<table><tr>" + cells(head, "th") + "</tr>" + "".join(f"<tr>{cells(r, 'td')}</tr>" for r in body)
                       + "</table>")
            table.clear()

    for line in md.splitlines():
        if line.startswith("```"):
            flush()
            out.append("</pre>" if in_code else "<pre>")
            in_code = not in_code
            continue
        if in_code:
            out.append(html.escape(line))
        elif line.startswith("|"):
            table.append(line)
        else:
            flush()
            if line.startswith("## "):
                out.append(f"<h2>{html.escape(line[3:])}</h2>")
            elif line.startswith("# "):
                out.append(f"<h1>{html.escape(line[2:])}</h1>")
            elif line.startswith("!["):
                src = line[line.index("(") + 1:line.rindex(")")]
                out.append(f'<img src="{html.escape(src)}" alt="budget curves">')
            elif line:
                out.append(f"<p>{html.escape(line)}</p>")
    flush()
    style = "body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse}" \
            "td,th{border:1px solid #ccc;padding:3px 8px}"
    return f"<!doctype html><html><head><meta charset='utf-8'><title>ehra compare</title><style>{style}</style></head>" \
           f"<body>{''.join(out)}</body></html>\n"
