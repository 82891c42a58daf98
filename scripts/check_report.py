"""Render an ``ehra reproduce`` report in headless Chromium and check what a reader sees.

    python scripts/check_report.py out/reproduce/report.html [--screenshot report.png] [--width 1400]

Checks, on the page as Chromium lays it out at ``--width`` px: the page is no wider than
the window (``document.documentElement.scrollWidth``: wide tables scroll in their own
container), no raw Markdown (no ``|---|`` table rule or ``**bold**`` in the visible
text, no ``<pre>`` holding a pipe table), no JSON text (``{"``) in the visible text. A
PNG screenshot of the first screen is written with ``--screenshot``. Exits 0 when every check passes, 1 with one line per
failure, 2 when no Chromium is found (``chromium``, ``chromium-browser``, ``google-chrome``
on PATH, or ``$CHROMIUM``). ``tests/test_report_render.py`` runs it, and skips without
Chromium.
"""

from __future__ import annotations

import argparse
import html
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

# Appended to a copy of the page (the report itself has no scripts): after layout, writes
# what is measured into the DOM that --dump-dom prints.
_PROBE = """<script>
window.addEventListener("load", () => {
  const d = document.documentElement;
  const pre = [...document.querySelectorAll("pre")].filter(p => /\\|\\s*-{3}/.test(p.textContent)).length;
  const out = document.createElement("div");
  out.id = "ehra-probe";
  out.textContent = JSON.stringify({scrollWidth: d.scrollWidth, clientWidth: d.clientWidth,
                                    preTables: pre, text: document.body.innerText});
  document.body.appendChild(out);
});
</script>"""


def chromium() -> str | None:
    """The Chromium executable: ``$CHROMIUM`` or the first of the usual names on PATH."""
    if os.environ.get("CHROMIUM"):
        return os.environ["CHROMIUM"]
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _run(exe: str, page: Path, width: int, extra: list[str]) -> str:
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", f"--window-size={width},1000",
           "--virtual-time-budget=10000", *extra, page.as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    if proc.returncode != 0:
        raise RuntimeError(f"{exe} exited {proc.returncode}: {proc.stderr[-1000:]}")
    return proc.stdout


def check(report: Path, width: int = 1400, screenshot: Path | None = None) -> list[str]:
    """Every failed check of ``report`` rendered at ``width`` px (empty: all pass)."""
    exe = chromium()
    if exe is None:
        raise FileNotFoundError("no Chromium found (chromium, chromium-browser, google-chrome, $CHROMIUM)")
    source = report.read_text(encoding="utf-8")
    with tempfile.TemporaryDirectory(prefix="ehra-report-") as tmp:
        probe = Path(tmp) / "probe.html"
        probe.write_text(source.replace("</body>", _PROBE + "</body>"), encoding="utf-8")
        dom = _run(exe, probe, width, ["--dump-dom"])
        if screenshot is not None:
            _run(exe, report.resolve(), width, [f"--screenshot={Path(screenshot).resolve()}"])
    m = re.search(r'<div id="ehra-probe">(.*?)</div>', dom, flags=re.S)
    if m is None:
        return ["the probe did not run (no layout measured)"]
    got = json.loads(html.unescape(m.group(1)))
    problems = []
    if got["scrollWidth"] > width:
        problems.append(f"page is {got['scrollWidth']} px wide at a {width}-px window: something does not fit or scroll")
    if got["preTables"]:
        problems.append(f"{got['preTables']} <pre> block(s) hold a Markdown table")
    text = got["text"]
    for needle, what in (("|---", "a Markdown table rule"), ("**", "Markdown bold"), ('{"', "JSON text")):
        if needle in text:
            i = text.index(needle)
            problems.append(f"visible text has {what}: ...{text[max(0, i - 40):i + 40]!r}...")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--screenshot", type=Path)
    args = ap.parse_args(argv)
    try:
        problems = check(args.report, args.width, args.screenshot)
    except FileNotFoundError as exc:
        print(f"check_report: {exc}", file=sys.stderr)
        return 2
    for p in problems:
        print(f"{args.report}: {p}")
    if not problems:
        print(f"{args.report}: ok at {args.width} px")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
