"""Outputs of ``ehra identify`` and ``ehra excite``: ``rig.toml``, JSON, PNG and HTML."""

from __future__ import annotations

import html
from pathlib import Path

from .model import SIGNAL_UNITS

__all__ = ["write_identify", "write_excite", "plot_traces", "plot_correlation"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_traces(result, path) -> list[str]:
    """``fit_<i>.png``: measured against simulated for every record (fit and held out),
    one panel per signal plus the residuals; returns the file names."""
    plt = _plt()
    names = []
    scale = {"theta": (1.0, "rad"), "dp": (1e-6, "MPa"), "p1": (1e-6, "MPa"), "p2": (1e-6, "MPa"),
             "motor_speed": (1.0, "rad/s")}
    for i, (label, t, meas, sim, _u) in enumerate(result.traces):
        n_s = meas.shape[1]
        fig, axes = plt.subplots(2 * n_s, 1, figsize=(9, 2.2 * 2 * n_s), sharex=True)
        for k, s in enumerate(result.signals):
            f, unit = scale[s]
            ax = axes[2 * k]
            ax.plot(t, f * meas[:, k], lw=0.8, label="measured")
            ax.plot(t, f * sim[:, k], lw=0.8, ls="--", label="simulated")
            ax.set_ylabel(f"{s} [{unit}]")
            ax.legend(loc="upper right", fontsize=7)
            ax2 = axes[2 * k + 1]
            ax2.plot(t, f * (meas[:, k] - sim[:, k]), lw=0.5, color="C3")
            ax2.set_ylabel(f"residual [{unit}]")
        axes[-1].set_xlabel("time [s]")
        fig.suptitle(f"{label}: {result.plant} plant, identified parameters")
        fig.tight_layout()
        name = f"fit_{i}.png"
        fig.savefig(Path(path) / name, dpi=90)
        plt.close(fig)
        names.append(name)
    return names


def plot_correlation(result, path) -> str:
    plt = _plt()
    n = len(result.names)
    fig, ax = plt.subplots(figsize=(1.2 * n + 3, 1.0 * n + 2))
    im = ax.imshow(result.correlation, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n), [s.rpartition(".")[2] for s in result.names], rotation=45, ha="right")
    ax.set_yticks(range(n), [s.rpartition(".")[2] for s in result.names])
    for i in range(n):
        for j in range(n):
            ax.text(j, i, f"{result.correlation[i, j]:+.2f}", ha="center", va="center", fontsize=8)
    fig.colorbar(im, ax=ax)
    ax.set_title("parameter correlations")
    fig.tight_layout()
    fig.savefig(Path(path) / "correlation.png", dpi=90)
    plt.close(fig)
    return "correlation.png"


def _scores_rows(scores):
    rows = []
    for sc in scores:
        for s, v in sc["signals"].items():
            rows.append(
                f"<tr><td>{html.escape(sc['record'])}</td><td>{s}</td><td>{v['fit_percent']:.2f}</td>"
                f"<td>{v['nrmse']:.4f}</td><td>{v['rms_error']:.4g} {v['unit']}</td>"
                f"<td>{'yes' if v['white'] else 'no'} ({v['autocorr_outside']}/25 lags outside, max "
                f"{v['autocorr_max']:.3f} vs {sc['band_99']:.3f})</td>"
                f"<td>{'yes' if v['independent_of_input'] else 'no'} (max {v['xcorr_input_max']:.3f})</td></tr>")
    return "\n".join(rows)


def write_html(result, path, images, command: str = "") -> None:
    valid = result.intervals_valid
    bound = set(result.info.get("at_bound", []))
    params = "\n".join(
        f"<tr><td>{html.escape(n)}</td><td>{i:.5g}</td><td>{e:.5g}{' (at a bound)' if n in bound else ''}</td>"
        f"<td>{f'[{c[0]:.5g}, {c[1]:.5g}]' if valid else f'withheld (if the model were right: [{c[0]:.5g}, {c[1]:.5g}])'}"
        f"</td><td>{100 * s / abs(e) if e else float('inf'):.2f} %</td><td>{html.escape(u)}</td></tr>"
        for n, u, i, e, s, c in zip(result.names, result.units, result.initial, result.estimate, result.std,
                                    result.ci95))
    adeq = result.adequacy
    problems = "\n".join(f"<li>{html.escape(t)}</li>" for t in adeq.get("problems", []))
    assumptions = "\n".join(f"<li>{html.escape(t)}</li>" for t in result.info.get("assumptions", []))
    passes = "\n".join(f"<li>{html.escape(t)}</li>" for t in result.convergence_lines())
    conv = "converged" if result.converged else "did not converge (a pass over the whole records stopped at its cap)"
    notes = "\n".join(f"<li>{html.escape(t)}</li>" for t in result.identifiability["notes"])
    head = "<tr><th>record</th><th>signal</th><th>fit %</th><th>NRMSE</th><th>RMS error</th><th>residual white</th>" \
           "<th>independent of input</th></tr>"
    imgs = "\n".join(f'<p><img src="{n}" style="max-width:100%"></p>' for n in images)
    text = f"""<!doctype html><html><head><meta charset="utf-8"><title>ehra identify</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto}}td,th{{padding:2px 8px;border-bottom:1px solid #ddd}}
table{{border-collapse:collapse}}</style></head><body>
<h1>ehra identify: {result.plant} plant on base rig {html.escape(result.base_preset)}</h1>
<p><code>{html.escape(command)}</code></p>
<h2>Verdict</h2>
<p><b>{html.escape(adeq.get("verdict", ""))}</b></p>
<ul>{problems}</ul>
<h2>Convergence: {conv}</h2>
<ul>{passes}</ul>
{"<h2>Assumptions</h2><ul>" + assumptions + "</ul>" if assumptions else ""}
<h2>Estimates</h2>
<table><tr><th>parameter</th><th>initial</th><th>estimate</th><th>95 % interval</th><th>rel. sd</th><th>unit</th></tr>
{params}</table>
<p>Noise levels at the optimum: {", ".join(f"{k} {v:.4g} {SIGNAL_UNITS[k]}" for k, v in result.sigma.items())};
{result.info['samples_fitted']} samples fitted, {result.info['unknowns']} unknowns
({len(result.names)} parameters + segment initial states), {result.info['nfev']} evaluations,
{result.info['wall_s']:.1f} s.</p>
<h2>Identifiability</h2><ul>{notes}</ul>
<p>Singular values (scaled parameters): {", ".join(f"{v:.3g}" for v in result.identifiability['singular_values'])};
condition number {result.identifiability['condition_number']:.3g}.</p>
<h2>Fit data</h2><table>{head}{_scores_rows(result.fit_scores)}</table>
<h2>Validation (held out)</h2>
{"<table>" + head + _scores_rows(result.validation) + "</table>" if result.validation else "<p>none</p>"}
<h2>Plots</h2>{imgs}
</body></html>
"""
    from .._atomic import write_text

    write_text(Path(path) / "report.html", text)


IDENTIFY_FILES = ("rig.toml", "identify.json", "report.html", "*.png", "manifest.json")
EXCITE_FILES = ("excitation.csv", "excitation.units.json", "excite.json", "excitation.png", "run.toml",
                "manifest.json")


def rig_toml_text(result, base_table: dict | None = None, header: str = "") -> str:
    """``rig.toml``: the base configuration's rig table with the estimates on top."""
    from ..config import dump_toml

    table = result.rig_table()
    if base_table:
        merged = {k: dict(v) for k, v in (base_table.get("rig") or {}).items()}
        for comp, vals in table["rig"].items():
            merged.setdefault(comp, {}).update(vals)
        table["rig"] = merged
    return dump_toml(table, header=header)


def write_identify(result, out, base_table=None, command: str = "", plots: bool = True) -> Path:
    """Write ``rig.toml``, ``identify.json``, the PNG plots, ``report.html`` and
    ``manifest.json`` into ``out`` atomically (:func:`ehra._atomic.atomic_dir`)."""
    from .. import __version__
    from .._atomic import atomic_dir, write_json, write_manifest, write_text

    with atomic_dir(out, "--out", owned=IDENTIFY_FILES) as tmp:
        write_text(tmp / "rig.toml", rig_toml_text(
            result, base_table,
            header=(f"ehra {__version__} identified rig ({result.plant} plant); use: ehra run --config THIS, "
                    f"ehra tune --config THIS\n{command}")))
        data = result.to_dict()
        data["ehra_version"] = __version__
        data["command"] = command
        write_json(tmp / "identify.json", data)
        images = []
        if plots:
            images = plot_traces(result, tmp) + [plot_correlation(result, tmp)]
        write_html(result, tmp, images, command)
        write_manifest(tmp, {"ehra_output": "identify", "ehra_version": __version__})
    return Path(out)


def write_excite(exc, out, preset: str, plant: str = "hifi", controller: str = "pid", command: str = "",
                 rig_table: dict | None = None) -> Path:
    """Write ``excitation.csv`` (``time`` [s], ``reference`` [rad] or ``pump_speed``
    [rad/s]), its units, ``excite.json``, ``excitation.png``, ``run.toml`` (reference
    target: ``ehra run --config run.toml`` plays it in closed loop) and the manifest."""
    from .. import __version__
    from .._atomic import atomic_dir, write_json, write_manifest, write_text
    from ..config import dump_toml

    out = Path(out)
    final = out.resolve()
    with atomic_dir(out, "--out", owned=EXCITE_FILES) as tmp:
        col = exc.column
        lines = [f"time,{col}"] + [f"{a:.9g},{b:.12g}" for a, b in zip(exc.t, exc.value)]
        write_text(tmp / "excitation.csv", "\n".join(lines) + "\n")
        write_json(tmp / "excitation.units.json", {"time": "s", col: exc.unit})
        write_json(tmp / "excite.json", {"ehra_version": __version__, "preset": preset, "command": command,
                                         **exc.summary()})
        plt = _plt()
        fig, ax = plt.subplots(figsize=(9, 3))
        ax.plot(exc.t, exc.value, lw=0.7)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{col} [{exc.unit}]")
        ax.set_title(f"{exc.spec.kind}, amplitude {exc.amplitude:.4g} {exc.unit} (limit: {exc.limits['binding']}), "
                     f"crest factor {exc.crest_factor:.2f}")
        fig.tight_layout()
        fig.savefig(tmp / "excitation.png", dpi=90)
        plt.close(fig)
        if exc.spec.target == "reference":
            table = {"preset": preset, "plant": plant, "controller": controller,
                     "duration": float(exc.t[-1]), "disturbance": "none",
                     "reference": {"kind": "csv", "path": str(final / "excitation.csv"), "smoothing": 1e-12}}
            if rig_table:
                table["rig"] = rig_table
            write_text(tmp / "run.toml", dump_toml(table, header=(
                f"ehra {__version__}: the excitation played by a position controller in closed loop\n"
                "simulate: ehra run --config THIS --out DIR (DIR/timeseries.csv is a record for ehra identify)")))
        write_manifest(tmp, {"ehra_output": "excite", "ehra_version": __version__})
    return out
