"""The self-contained HTML report of a study.

One file, no external resources: styles inline, every figure embedded as a
``data:image/png;base64`` URI, no scripts, no links. It opens offline in any browser.
Sections: summary; Table 1 with the default gains (ours beside the paper's) and the
paper's claims with them; with tuned gains: the default-vs-tuned table and figure, Table 1
and the claims with the tuned gains; statistics over seeds; who wins and why; figures;
every score; rig and study parameters; provenance. Every table is an HTML table (the
Markdown files beside the report are converted, :func:`markdown_html`) that scrolls in
itself, so the page fits its window (``scripts/check_report.py`` checks it in headless
Chromium at 1400 px).
"""

from __future__ import annotations

import base64
import math
import re
from html import escape
from pathlib import Path

from .figures import display_name, tuned_comparison_png

__all__ = ["render", "data_uri", "markdown_html"]

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1100px;
color:#222;line-height:1.45;padding:0 1em}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.8em 0;font-size:.88em;display:block;overflow-x:auto;max-width:100%}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}
tr.paper td{color:#666;background:#fafafa}
.met{color:#0a7d2c;font-weight:600}.notmet{color:#b00020;font-weight:600}
.best{font-weight:700}
figure{margin:1.2em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.88em;color:#444}
pre{background:#f6f6f6;padding:.8em;overflow:auto;font-size:.8em;max-height:30em}
.scroll{overflow-x:auto;max-width:100%}
h3.sub{margin-top:1.4em}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.5em .8em;margin:.5em 0}
"""


def data_uri(path: Path) -> str:
    """``data:image/png;base64,...`` of a PNG file."""
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def _fmt(v, digits=4):
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "n/a"
        return f"{v:.{digits}g}"
    return escape(str(v))


def _met(flag: bool) -> str:
    return '<span class="met">met</span>' if flag else '<span class="notmet">not met</span>'


def _table1(study, rows) -> str:
    ctrls = list(study.controllers)
    h = ['<table><tr><th class="l">case</th><th class="l">source</th>']
    h += [f"<th>{escape(display_name(c))}</th>" for c in ctrls] + ["<th>best</th></tr>"]
    for case in study.case_names:
        group = {r["controller"]: r for r in rows if r["case"] == case}
        best = min(group.values(), key=lambda r: r["rank_rmse"])["controller"]
        h.append(f'<tr><td class="l">{escape(case)}</td><td class="l">ours</td>')
        for c in ctrls:
            r = group[c]
            cls = ' class="best"' if c == best else ""
            h.append(f"<td{cls}>{r['rmse_rad']:.5f} / {r['are_pct']:.4f} (#{r['rank_rmse']})</td>")
        h.append(f"<td>{escape(best.upper())}</td></tr>")
        paper = study.paper_table1.get(case)
        if paper:
            vals = [paper.get(c) for c in ctrls]
            finite = [(v[0], c) for v, c in zip(vals, ctrls) if v is not None]
            pbest = min(finite)[1] if finite else ""
            order = sorted(v[0] for v in vals if v is not None)
            h.append('<tr class="paper"><td class="l"></td><td class="l">paper</td>')
            for v in vals:
                h.append("<td>n/a</td>" if v is None else f"<td>{v[0]:.5f} / {v[1]:.5f} (#{order.index(v[0]) + 1})</td>")
            h.append(f"<td>{escape(pbest.upper())}</td></tr>")
    h.append("</table>")
    return "".join(h)


def _all_scores(rows) -> str:
    cols = [k for k in rows[0] if k not in ("case", "controller")]
    h = ['<table><tr><th class="l">case</th><th class="l">controller</th>']
    h += [f"<th>{escape(c)}</th>" for c in cols] + ["</tr>"]
    for r in rows:
        h.append(f'<tr><td class="l">{escape(r["case"])}</td><td class="l">{escape(r["controller"])}</td>')
        h += [f"<td>{_fmt(r[c])}</td>" for c in cols]
        h.append("</tr>")
    h.append("</table>")
    return '<div class="scroll">' + "".join(h) + "</div>"


def _plain(x) -> str:
    """``x`` (nested dicts and lists) in words: ``key: value; ...``, lists comma-joined."""
    if isinstance(x, dict):
        return "; ".join(f"{k}: {_plain(v)}" for k, v in x.items())
    if isinstance(x, (list, tuple)):
        return ", ".join(_plain(v) for v in x)
    return str(x)


def _claims(claims) -> str:
    c1, c2 = claims["claim_1"], claims["claim_2"]
    feat = escape(claims["controller"].upper())
    h = [f'<p class="note">{escape(n)}</p>' for n in claims.get("notes", [])]
    h += [
        f"<h3>Claim 1: &ldquo;{escape(c1['text'])}&rdquo; ({feat})</h3>",
        f"<p>{escape(c1['definition'])}. Threshold {c1['threshold_pct']:g} %. Overall: strictly "
        f"{_met(c1['met_strict'])}; excluding load steps {_met(c1['met_excluding_load_steps'])}.</p>",
        '<table><tr><th class="l">case</th><th>peak |r| [rad]</th><th>max |e| strict [rad]</th>'
        "<th>strict [%]</th><th></th><th>max |e| excl. [rad]</th><th>excl. load steps [%]</th><th></th></tr>",
    ]
    for case, v in c1["cases"].items():
        h.append(
            f'<tr><td class="l">{escape(case)}</td><td>{_fmt(v["peak_ref_rad"])}</td>'
            f"<td>{_fmt(v['strict_max_abs_err_rad'])}</td><td>{_fmt(v['strict_pct'])}</td><td>{_met(v['met_strict'])}</td>"
            f"<td>{_fmt(v['excluding_max_abs_err_rad'])}</td><td>{_fmt(v['excluding_load_steps_pct'])}</td>"
            f"<td>{_met(v['met_excluding_load_steps'])}</td></tr>"
        )
    h.append("</table>")
    any_case = next(iter(c1["cases"].values()))
    ctrls = list(any_case["all_controllers_strict_pct"])
    h.append('<p>Claim-1 figure (strict, %) of every controller, for comparison:</p><table><tr><th class="l">case</th>')
    h += [f"<th>{escape(k.upper())}</th>" for k in ctrls] + ["</tr>"]
    for case, v in c1["cases"].items():
        h.append(f'<tr><td class="l">{escape(case)}</td>')
        h += [f"<td>{_fmt(v['all_controllers_strict_pct'][k])}</td>" for k in ctrls]
        h.append("</tr>")
    h.append("</table>")
    h += [
        f"<h3>Claim 2: &ldquo;{escape(c2['text'])}&rdquo; ({feat})</h3>",
        f"<p>{escape(c2['definition'])}. Threshold {c2['threshold_pct']:g} %. Overall: {_met(c2['met'])}.</p>",
    ]
    if c2.get("missing_estimates"):
        h.append(
            '<p class="note">Estimates not recorded by the controller: '
            + escape(_plain(c2["missing_estimates"]))
            + " (counted as not met).</p>"
        )
    states = sorted({s for v in c2["cases"].values() for s in v["states"]})
    h.append('<table><tr><th class="l">case</th>')
    for s in states:
        h.append(f"<th>{escape(s)}: max err</th><th>max |true|</th><th>[%]</th><th></th>")
    h.append("</tr>")
    for case, v in c2["cases"].items():
        h.append(f'<tr><td class="l">{escape(case)}</td>')
        for s in states:
            sv = v["states"].get(s)
            if sv is None:
                h.append("<td>n/a</td>" * 4)
            else:
                h.append(
                    f"<td>{_fmt(sv['max_abs_err'])} {escape(sv['unit'])}</td><td>{_fmt(sv['max_abs_true'])}</td>"
                    f"<td>{_fmt(sv['pct'])}</td><td>{_met(sv['met'])}</td>"
                )
        h.append("</tr>")
    h.append("</table>")
    return "".join(h)


def _figures(figures, out: Path) -> str:
    h = []
    current = object()
    for f in figures:
        if f["case"] != current:
            current = f["case"]
            h.append(f"<h3>{escape(current) if current else 'Study-wide figures'}</h3>")
        h.append(
            f'<figure><img alt="{escape(f["title"])}" src="{data_uri(out / f["file"])}">'
            f"<figcaption><b>{escape(f['title'])}.</b> {escape(f['caption'])} ({escape(f['file'])})</figcaption></figure>"
        )
    return "".join(h)


def _kv(d: dict) -> str:
    """A key / value table; a nested table is a table in its cell, a list of scalars its
    values joined by commas (no JSON text in the page)."""
    h = ["<table>"]
    for k, v in d.items():
        if isinstance(v, dict):
            cell = _kv(v) if v else "none"
        elif isinstance(v, (list, tuple)):
            if all(not isinstance(x, (dict, list, tuple)) for x in v):
                cell = ", ".join(_fmt(x) for x in v) if v else "none"
            else:
                cell = "".join(_kv(x) if isinstance(x, dict) else f"<div>{_fmt(x)}</div>" for x in v)
        else:
            cell = _fmt(v)
        h.append(f'<tr><th class="l">{escape(str(k))}</th><td class="l">{cell}</td></tr>')
    h.append("</table>")
    return "".join(h)


def _inline(text: str) -> str:
    """Escaped text with Markdown's ``**bold**`` and `` `code` `` as HTML."""
    out = escape(text)
    out = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", out)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", out)


def markdown_html(md: str, heading: str = "h3") -> str:
    """The Markdown ehra writes (``table1_tuned.md``, ``stats.md``, ``table1.md``: ``#``
    headings, pipe tables, paragraphs) as HTML: tables as ``<table>`` in a scrolling
    container, never raw Markdown in the page."""
    h, table = [], []

    def flush():
        if table:
            rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table
                    if not re.fullmatch(r"\|?[\s:|-]+\|?", line.strip())]
            head, body = rows[0], rows[1:]
            cells = ["<tr>" + "".join(f'<th class="l">{_inline(c)}</th>' for c in head) + "</tr>"]
            cells += ["<tr>" + "".join(('<td class="l">' if j < 2 else "<td>") + f"{_inline(c)}</td>" for j, c in enumerate(r))
                      + "</tr>" for r in body]
            h.append('<div class="scroll"><table>' + "".join(cells) + "</table></div>")
            table.clear()

    for line in md.splitlines():
        if line.strip().startswith("|"):
            table.append(line)
            continue
        flush()
        if line.startswith("#"):
            h.append(f'<{heading} class="sub">{_inline(line.lstrip("#").strip())}</{heading}>')
        elif line.strip():
            h.append(f"<p>{_inline(line.strip())}</p>")
    flush()
    return "\n".join(h)


def render(*, study, rows, claims, figures, notes, provenance, out, table_md="", tuned=None, stats_md="") -> str:
    """The report page as a string.

    Parameters
    ----------
    study : ehra.studies.Study
    rows : list of dict
        Rows of table1.csv.
    claims : dict
        Content of claims.json.
    figures : list of dict
        From :func:`ehra.report.figures.study_figures` (files under ``out``).
    notes : list of str
        Who wins each case and why.
    provenance : dict
    out : path
        Folder holding the figure files.
    table_md : str
        ``table1.md``: not shown (Table 1 above has its numbers; the file is beside the
        report, and its header's ``ARE [%]`` would mislabel the paper's row).
    tuned : dict, optional
        The equal-budget table (:func:`ehra.studies.fair.write_tuned`): shown beside Table 1.
    stats_md : str
        ``stats.md`` (statistics over seeds), shown when given.
    """
    out = Path(out)
    resolved = study.resolved()
    rig = resolved["resolved"]["rig"]
    prov = dict(provenance)
    per_run = prov.pop("per_run_wall_s", {})
    study_params = {
        "id": study.id,
        "version": study.version,
        "title": study.title,
        "source": study.source,
        "rig preset": study.rig_preset,
        "rig overrides": study.rig_overrides or "none",
        "plant": study.plant,
        "duration [s]": study.duration,
        "master seed": study.seed,
        "case seeds": study.case_seeds(),
        "controllers": list(study.controllers),
        "gain overrides": study.gains or "none (documented defaults)",
        "featured controller": study.featured,
    }
    refs = resolved["resolved"]["references"]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{escape(study.title or study.id)} (ehra reproduce)</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{escape(study.title or study.id)}</h1>",
        f"<p>Study <b>{escape(study.id)}</b> (version {study.version}): {len(study.controllers)} controllers x "
        f"{len(study.cases)} references, {study.duration:g} s each, plant <code>{escape(study.plant)}</code>, rig "
        f"<code>{escape(rig.get('preset', study.rig_preset))}</code>, the same seeded disturbances and sensor noise "
        f"for every controller. ehra {escape(str(prov.get('ehra_version')))}, run time {prov.get('run_time_s', 0):.1f} s.</p>",
    ]
    if prov.get("failed_runs"):
        parts.append('<p class="note">Failed runs: ' + escape("; ".join(prov["failed_runs"])) + "</p>")
    are_note = (
        "<p>Ours beside the paper's values (the paper's rig is different: absolute values do not carry over, "
        "ranks do). Our ARE (eq. 45) is in % and excludes samples where |r| is below 1 % of the peak (the "
        "fraction excluded is in the full score table); the paper's row gives its ARE as printed, whose scale "
        "the paper does not state (<code>docs/results.md</code>), so the two ARE columns do not compare.</p>"
    )
    parts += [
        "<h2>Table 1 with the default gains: RMSE [rad] / ARE (rank by RMSE)</h2>",
        are_note,
        _table1(study, rows),
        "<h2>The paper's claims with the default gains</h2>",
        _claims(claims),
    ]
    if tuned is not None:
        side = tuned["md"].split("\n\n# Table 1 with")[0]
        parts += [
            "<h2>Default against equal-budget tuned gains</h2>",
            f"<p>Every controller with its gains tuned by <code>ehra tune</code> (same budget, same training "
            f"scenarios, disjoint from these cases; source <code>{escape(tuned['source'])}</code>).</p>",
            markdown_html(side),
            f'<figure><img alt="RMSE with the default and the tuned gains" '
            f'src="data:image/png;base64,{base64.b64encode(tuned_comparison_png(rows, tuned["rows"])).decode("ascii")}">'
            "<figcaption><b>RMSE with the default and with the tuned gains</b>, every controller and case "
            "(logarithmic scale).</figcaption></figure>",
            "<h2>Table 1 with the tuned gains: RMSE [rad] / ARE (rank by RMSE)</h2>",
            are_note,
            _table1(tuned["study"], tuned["rows"]),
            "<h2>The paper's claims with the tuned gains</h2>",
            _claims(tuned["claims"]),
        ]
    if stats_md:
        parts += ["<h2>Over seeds: means with bootstrap CIs, paired win rates</h2>", markdown_html(stats_md)]
    parts += ["<h2>Who wins, and why</h2><ul>"]
    parts += [f"<li>{escape(n)}</li>" for n in notes]
    if tuned is not None:
        parts += [f"<li>(tuned gains) {escape(n)}</li>" for n in tuned["notes"]]
    parts += [
        "</ul>",
        "<h2>Figures</h2>",
        _figures(figures, out),
        "<h2>Every score</h2>",
        "<p>Definitions: <code>ehra.metrics</code>; <code>_final_window</code>: the final window (last 20 s, or the "
        "last fifth of a run shorter than 100 s).</p>",
        _all_scores(rows),
        "<h2>Study parameters</h2>",
        _kv(study_params),
        "<h3>References</h3>",
        _kv(refs),
        "<h3>Disturbance</h3>",
        _kv(resolved["resolved"]["disturbance"]),
        "<h3>Claim settings</h3>",
        _kv(resolved["claims"]),
        "<h2>Rig parameters</h2>",
        "".join(f"<h3>{escape(k)}</h3>" + (_kv(v) if isinstance(v, dict) else f"<p>{_fmt(v)}</p>") for k, v in rig.items()),
        "<h2>Provenance</h2>",
        _kv(prov),
        "<h3>Wall time per run [s] (compile + simulate, in its worker)</h3>",
        _kv(per_run),
    ]
    parts.append("</body></html>")
    return "\n".join(parts)
