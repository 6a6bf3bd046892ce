"""``tatd report``: results store -> tidy tables -> statistics -> figures -> ``report.html`` and ``report.pdf``.

The HTML is self-contained (figures embedded as base64 PNG). The PDF is the same document: headless
Chromium prints the HTML (A4 landscape, by the page's print CSS: sections on their own pages, no table row or
figure split across pages). Where no Chromium is installed, or it fails, the PDF is a plain-text version
(matplotlib's ``PdfPages``) whose first line says why, and ``tatd report`` prints that line. Both files are
written atomically. A store with unfinished or failed trials, or a budget below the ``paper`` protocol's,
gets a banner that says so.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure

from protocols import store
from protocols.runner_cli import DIRTY_SUFFIX
from protocols.spec import load_protocol
from report import figures
from report.claims import Claim, check_claims
from report.filmstrip import Filmstrip, stored
from report.load import final_scores, load_store
from report.stats import REPS, aggregates, median_steps, probability_of_improvement, steps_to_threshold

REFERENCE = "tatd_her"
"""The method every other is compared with."""
THRESHOLDS = (0.5, 0.9)
"""Success levels for the steps-to-threshold columns."""
MEAN_COLUMN = "mean final success [95% CI]"
"""The table's column of each method's mean final success."""
REFERENCE_COLUMN = "reference mean final success [95% CI]"
"""The column that ``--reference`` adds after :data:`MEAN_COLUMN`: the same method in the reference store."""


@dataclass
class Report:
    """Everything the report shows (also what the tests inspect)."""

    root: Path
    """The results folder."""
    methods: list[str]
    """Methods in figure order."""
    table: pd.DataFrame
    """The table of numbers, one row per method."""
    claims: list[Claim]
    """The paper's claims, checked."""
    banners: list[str]
    """Warnings shown at the top (unfinished trials, short budget)."""
    provenance: pd.DataFrame
    """One row per trial: protocol, commit, versions, hardware, wall time."""
    figures: dict[str, Figure] = field(default_factory=dict)
    """Title -> figure, in display order."""
    notes: list[str] = field(default_factory=list)
    """Remarks (e.g. why the filmstrip was skipped)."""
    reference_root: Path | None = None
    """The results folder set beside this one (``tatd report --reference``), or ``None``."""
    pdf_note: str | None = None
    """Set by :func:`write`: why ``report.pdf`` is the plain-text version; ``None`` when Chromium printed it."""


def _fmt_ci(value: float, low: float, high: float, pct: bool = True) -> str:
    if pct:
        return f"{100 * value:.1f}% [{100 * low:.1f}, {100 * high:.1f}]"
    return f"{value:.2f} [{low:.2f}, {high:.2f}]"


def _fmt_steps(values: np.ndarray) -> str:
    reached = int(np.isfinite(values).sum())
    if not reached:
        return f"not reached (0/{values.size})"
    return f"{median_steps(values):,.0f} ({reached}/{values.size})"


def summary_table(
    trials: pd.DataFrame, evals: pd.DataFrame, methods: list[str], reps: int = REPS
) -> tuple[pd.DataFrame, dict, dict, dict[str, np.ndarray]]:
    """The table of numbers and the statistics behind it: ``(table, aggregates, improvement, scores)``."""
    scores = final_scores(trials, evals)
    aggs = aggregates(scores, reps)
    improvement = probability_of_improvement(scores, REFERENCE, reps)
    rows = []
    for method in methods:
        mine = trials[trials["method"] == method]
        agg = aggs.get(method)
        modules = sorted({m for m in mine["method_module"] if isinstance(m, str) and m})
        row: dict[str, str | float] = {
            "method": method,
            "name": figures.label(method) + (f" ({', '.join(modules)})" if modules else ""),
            "seeds done": f"{int((mine['status'] == 'done').sum())}/{len(mine)}",
            MEAN_COLUMN: _fmt_ci(agg.mean.value, agg.mean.low, agg.mean.high) if agg else "",
            "IQM final success [95% CI]": _fmt_ci(agg.iqm.value, agg.iqm.low, agg.iqm.high) if agg else "",
            f"P({figures.label(REFERENCE)} > method) [95% CI]": (
                _fmt_ci(improvement[method].value, improvement[method].low, improvement[method].high, pct=False)
                if method in improvement
                else ""
            ),
        }
        done = evals[(evals["method"] == method) & (evals["status"] == "done")]
        for threshold in THRESHOLDS:
            values = np.zeros(0)
            if not done.empty:
                table = done.pivot_table(index="seed", columns="step", values="success", aggfunc="last")
                values = steps_to_threshold(table.columns.to_numpy(float), table.to_numpy(float), threshold)
            row[f"steps to {int(100 * threshold)}% (median, seeds)"] = _fmt_steps(values) if values.size else ""
        row["mean_final_success"] = agg.mean.value if agg else math.nan
        row["iqm_final_success"] = agg.iqm.value if agg else math.nan
        rows.append(row)
    return pd.DataFrame(rows), aggs, improvement, scores


def _unfinished(row: Any) -> str:
    """``METHOD seed S (STATUS)``, with the first line of a failed trial's error."""
    lines = row.error.splitlines() if row.status == "failed" and isinstance(row.error, str) else []
    reason = f": {lines[0]}" if lines else ""
    return f"{row.method} seed {row.seed} ({row.status}{reason})"


def dirty_tree(trials: pd.DataFrame, where: str = "") -> list[str]:
    """A warning naming the trials whose recorded commit ends in ``+dirty`` (run from a tree with uncommitted
    changes, so the commit does not say what code they ran); ``where`` names a store other than the report's."""
    dirty = trials[trials["git_commit"].map(lambda c: isinstance(c, str) and c.endswith(DIRTY_SUFFIX))]
    if dirty.empty:
        return []
    listed = ", ".join(f"{m} seed {s}" for m, s in dirty[["method", "seed"]].values)
    return [
        f"DIRTY TREE{where}: {len(dirty)} of {len(trials)} trials ran from a working tree with uncommitted "
        f"changes ({listed}); their recorded commit does not pin the code they ran."
    ]


def banners(trials: pd.DataFrame) -> list[str]:
    """Warnings: unfinished or failed trials; a budget below the paper protocol's; trials from a dirty tree."""
    out = []
    unfinished = trials[trials["status"] != "done"]
    if not unfinished.empty:
        listed = ", ".join(_unfinished(row) for row in unfinished.itertuples())
        out.append(
            f"UNFINISHED: {len(unfinished)} of {len(trials)} trials are not done ({listed}); "
            "their numbers are left out of the statistics."
        )
    try:
        paper = load_protocol("paper")
        paper_steps, paper_seeds = paper.budget.total_steps, len(paper.seeds)
    except (OSError, ValueError):
        paper_steps, paper_seeds = 0, 0
    budgets = pd.to_numeric(trials["total_steps"], errors="coerce")
    smallest = budgets.min()
    if paper_steps and (not np.isfinite(smallest) or smallest < paper_steps):
        out.append(
            f"SHORT BUDGET: trials trained for {int(smallest) if np.isfinite(smallest) else '?'} environment "
            f"steps, below the paper protocol's {paper_steps:,} per trial; these numbers do not test the "
            "paper's claims."
        )
    seeds = trials.groupby("method", observed=True)["seed"].nunique()
    if paper_seeds and not seeds.empty and int(seeds.min()) < paper_seeds:
        out.append(
            f"FEW SEEDS: {int(seeds.min())} seed(s) per method (the paper protocol runs {paper_seeds}); "
            "intervals from so few runs are not meaningful."
        )
    return out + dirty_tree(trials)


def outside_methods(trials: pd.DataFrame) -> tuple[list[str], list[str]]:
    """``(notes, banners)`` on the methods from outside the suite (``tatd run --methods-module``): where each
    came from, and a warning where the trials of one method ran more than one version of its module's file."""
    notes, warnings = [], []
    outside = trials[trials["method_module"].map(lambda m: isinstance(m, str) and bool(m))]
    for method, rows in outside.groupby("method", observed=True):
        pairs = rows[["method_module", "method_sha256"]].values
        versions = sorted({f"{m} (sha256 {h[:12] if isinstance(h, str) else '?'})" for m, h in pairs})
        notes.append(f"{method}: a method from outside the suite, from {', '.join(versions)}.")
        if len(versions) > 1:
            warnings.append(
                f"MIXED CODE: the {len(rows)} trials of {method} ran {len(versions)} versions of its code "
                f"({', '.join(versions)}); they are not one experiment."
            )
    return notes, warnings


def provenance_table(trials: pd.DataFrame) -> pd.DataFrame:
    """Who ran what where: one row per trial."""
    columns = [
        "method",
        "seed",
        "status",
        "protocol",
        "id",
        "git_commit",
        "host",
        "cpu",
        "threads",
        "wall_time_s",
        "env_steps",
        "versions",
        "command",
        "method_module",
        "method_sha256",
    ]
    table = trials[columns].copy()
    table["method"] = table["method"].astype(str)
    return table


def _filmstrip(root: Path) -> Filmstrip:
    best = store.filmed_trial(root, REFERENCE)
    return Filmstrip([], f"filmstrip skipped: {best}") if isinstance(best, str) else stored(best.path, root)


BAR_TITLE = "Fig. 1(d): final success per method"
DIAGNOSTIC_TITLE = "Goals met within 5 cm during training (a diagnostic)"


def set_beside(report: Report, trials: pd.DataFrame, reference: Path, reps: int = REPS) -> None:
    """Add the reference store's mean final success of each method as :data:`REFERENCE_COLUMN`, and warn
    about its trials run from a dirty tree or with other settings than this store's (another trial id)."""
    ref_trials, ref_evals = load_store(reference)
    aggs = aggregates(final_scores(ref_trials, ref_evals), reps)
    column = [
        f"{_fmt_ci(a.mean.value, a.mean.low, a.mean.high)} ({a.runs} seed{'s' * (a.runs != 1)})"
        if (a := aggs.get(m))
        else ""
        for m in report.methods
    ]
    report.table.insert(int(report.table.columns.get_loc(MEAN_COLUMN)) + 1, REFERENCE_COLUMN, column)
    report.reference_root = reference
    report.banners += dirty_tree(ref_trials, f" (reference {reference})")
    keys = ["method", "seed"]
    both = trials.astype({"method": str}).merge(ref_trials.astype({"method": str}), on=keys, suffixes=("", "_ref"))
    other = both[both["id"] != both["id_ref"]]
    if not other.empty:
        listed = ", ".join(f"{m} seed {s} ({i}; reference {r})" for m, s, i, r in other[[*keys, "id", "id_ref"]].values)
        report.banners.append(
            f"REFERENCE DIFFERS: {len(other)} of {len(both)} trials ran with other settings than the same method "
            f"and seed in {reference} ({listed}); those pairs are not the same experiment."
        )


def build(root: Path, reps: int = REPS, with_filmstrip: bool = True, reference: Path | None = None) -> Report:
    """Read ``root`` (and ``reference``, a results folder to set beside it) and compute everything the report
    shows (writes nothing)."""
    trials, evals = load_store(root)
    methods = [str(m) for m in trials["method"].cat.categories]
    table, aggs, _improvement, scores = summary_table(trials, evals, methods, reps)
    configs = {str(m): dict(trials[trials["method"] == m]["config"].iloc[0] or {}) for m in methods}
    claims = check_claims(aggs, _improvement, configs, REFERENCE, compared=methods)
    report = Report(root, methods, table, claims, banners(trials), provenance_table(trials))
    outside_notes, outside_banners = outside_methods(trials)
    report.notes += outside_notes
    report.banners += outside_banners
    if reference is not None:
        set_beside(report, trials, reference, reps)
    report.figures[BAR_TITLE] = figures.bar_chart(methods, scores, aggs)
    report.figures["Success during training"] = figures.success_curves(methods, evals, reps)
    if figures.DIAGNOSTIC_5CM in evals and evals[figures.DIAGNOSTIC_5CM].notna().any():  # goal tasks
        report.figures[DIAGNOSTIC_TITLE] = figures.success_curves(methods, evals, reps, figures.DIAGNOSTIC_5CM)
    report.figures["TATD-HER curriculum timeline"] = figures.curriculum_timeline(evals, REFERENCE)
    strip = _filmstrip(root) if with_filmstrip else Filmstrip([], "filmstrip skipped: --no-filmstrip")
    if strip.frames:
        report.figures["Final TATD-HER policy on T (cf. Fig. 1(b))"] = figures.filmstrip(
            strip.frames, strip.note, strip.steps
        )
    else:
        report.notes.append(strip.note)
    return report


def _png(fig: Figure) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


STATUS_CLASS = {"reproduced": "ok", "not reproduced": "bad", "not checkable": "na"}

CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }
.banner { background: #fff3cd; border: 1px solid #e0b000; padding: .6em 1em; margin: .5em 0; }
table { border-collapse: collapse; font-size: 13px; margin: 1em 0; }
td, th { border: 1px solid #ccc; padding: 3px 6px; text-align: left; vertical-align: top; }
.ok { color: #137333; font-weight: bold; } .bad { color: #b3261e; font-weight: bold; }
.na { color: #666; font-weight: bold; } img { max-width: 100%; } .small { font-size: 11px; }
@page { size: A4 landscape; margin: 10mm; }
@media print {
  body { max-width: none; margin: 0; }
  * { print-color-adjust: exact; -webkit-print-color-adjust: exact; }
  section.figures, section.provenance { break-before: page; }
  h1, h2 { break-after: avoid; }
  tr, figure, .banner { break-inside: avoid; }
  thead { display: table-header-group; }
  td, th { overflow-wrap: break-word; }
  figure { margin: 0 0 6mm; }
  img { max-height: 160mm; }
  table.small { font-size: 9px; }
}
"""


def to_html(report: Report) -> str:
    """The self-contained HTML page."""
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>TATD-HER reproduction: {esc(report.root.name)}</title><style>{CSS}</style></head><body>",
        f"<h1>TATD-HER reproduction report: <code>{esc(str(report.root))}</code></h1>",
        *[f"<div class='banner'>{esc(b)}</div>" for b in report.banners],
        "<section class='results'><h2>Results</h2>",
        report.table.drop(columns=["mean_final_success", "iqm_final_success"]).to_html(index=False, escape=True),
        "<p class='small'>Final success: success at 0.5 cm on T of the last evaluation of each finished trial. "
        "Intervals: rliable stratified bootstrap, 95%. Steps to X%: first evaluation at or above X%."
        + (
            f" Reference: the same method's finished trials in <code>{esc(str(report.reference_root))}</code>."
            if report.reference_root is not None
            else ""
        )
        + "</p></section>",
        "<section class='claims'><h2>The paper's claims</h2>",
        "<table><thead><tr><th>claim</th><th>verdict</th><th>evidence</th></tr></thead><tbody>",
    ]
    for claim in report.claims:
        parts.append(
            f"<tr><td>{esc(claim.text)}</td><td class='{STATUS_CLASS[claim.status]}'>{esc(claim.status)}</td>"
            f"<td>{esc(claim.evidence)}</td></tr>"
        )
    parts.append("</tbody></table></section><section class='figures'><h2>Figures</h2>")
    for title, fig in report.figures.items():
        parts.append(f"<figure><img alt='{esc(title)}' src='data:image/png;base64,{_png(fig)}'>")
        parts.append(f"<figcaption>{esc(title)}</figcaption></figure>")
    parts += [f"<p class='note'>{esc(n)}</p>" for n in report.notes]
    parts.append("</section><section class='provenance'><h2>Provenance</h2>")
    parts.append(report.provenance.to_html(index=False, escape=True, classes="small", na_rep=""))
    parts.append("</section></body></html>")
    return "\n".join(parts)


BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
"""Names of the headless Chromium that prints ``report.pdf``, looked up on ``PATH`` in this order."""
PRINT_TIMEOUT_S = 120
"""Seconds Chromium may take to print the PDF before the plain-text version is written instead."""


def find_browser() -> str | None:
    """The first of :data:`BROWSERS` on ``PATH``, or ``None``."""
    return next((path for name in BROWSERS if (path := shutil.which(name))), None)


def print_pdf(browser: str, html_path: Path, pdf_path: Path, timeout: float = PRINT_TIMEOUT_S) -> None:
    """Print ``html_path`` to ``pdf_path`` with headless Chromium (page size and breaks from the page's print
    CSS, no header or footer); raises ``RuntimeError`` with one line on why it failed."""
    with tempfile.TemporaryDirectory(prefix="tatd-chromium-") as profile:
        command = [
            browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-dev-shm-usage",
            f"--user-data-dir={profile}", "--no-pdf-header-footer", "--print-to-pdf-no-header",
            f"--print-to-pdf={pdf_path.resolve()}", html_path.resolve().as_uri(),
        ]  # fmt: skip
        try:
            done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{browser} did not finish within {timeout:g} s") from None
        except OSError as exc:
            raise RuntimeError(f"{browser}: {exc.strerror or exc}") from None
    with open(pdf_path, "rb") as f:
        printed = f.read(5) == b"%PDF-"
    if done.returncode != 0 or not printed:
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        raise RuntimeError(f"{browser} exited {done.returncode}" + (f": {lines[-1].strip()}" if lines else ""))


def _text_page(pdf: PdfPages, title: str, lines: list[str]) -> None:
    fig = Figure(figsize=(11.7, 8.3))
    fig.text(0.04, 0.95, title, fontsize=14, weight="bold", va="top")
    y = 0.9
    for line in lines:
        for chunk in [line[i : i + 150] for i in range(0, max(1, len(line)), 150)]:
            fig.text(0.04, y, chunk, fontsize=7.5, family="monospace", va="top")
            y -= 0.022
            if y < 0.04:
                pdf.savefig(fig)
                fig, y = Figure(figsize=(11.7, 8.3)), 0.95
    pdf.savefig(fig)


def write_text_pdf(report: Report, path: Path, note: str = "") -> None:
    """The plain-text PDF, where Chromium cannot print the HTML: ``note`` (why), banners, table, claims, then
    the figures, then provenance."""
    columns = [c for c in report.table.columns if c not in ("mean_final_success", "iqm_final_success", "name")]
    summary = report.table[columns].to_string(index=False).splitlines()
    claims = [f"[{c.status}] {c.text} -- {c.evidence}" for c in report.claims]
    with PdfPages(path) as pdf:
        _text_page(
            pdf,
            f"TATD-HER reproduction report: {report.root}",
            [*([note, ""] if note else []), *report.banners, "", *summary, "", "Claims:", *claims, "", *report.notes],
        )
        for fig in report.figures.values():
            pdf.savefig(fig)
        _text_page(pdf, "Provenance", report.provenance.to_string(index=False).splitlines())


def write_pdf(report: Report, html_path: Path, path: Path) -> str | None:
    """Write the PDF to ``path``: ``html_path`` (this report's page) printed by headless Chromium, else the
    plain-text version. Returns ``None``, or the line that says why it is the plain-text version."""
    browser = find_browser()
    if browser is None:
        note = (
            "report.pdf is the plain-text version: headless Chromium was not found (apt-get install chromium, "
            "then rerun tatd report for the PDF printed from report.html)"
        )
    else:
        try:
            print_pdf(browser, html_path, path)
            return None
        except RuntimeError as exc:
            note = f"report.pdf is the plain-text version: printing report.html failed ({exc})"
    write_text_pdf(report, path, note)
    return note


def write(report: Report, out: Path | None = None) -> tuple[Path, Path]:
    """Write ``report.html``, ``report.pdf`` (see :func:`write_pdf`; :attr:`Report.pdf_note` says which),
    ``summary.csv`` and the bar chart as ``fig1d.png`` (small, for a README) into ``out`` (made if missing;
    default: the results folder itself), atomically. Nothing is written into the results folder when ``out``
    is elsewhere, so a store on a read-only or shared mount renders too."""
    out = report.root if out is None else out
    out.mkdir(parents=True, exist_ok=True)
    html_path, pdf_path = out / "report.html", out / "report.pdf"
    store.atomic_write_text(html_path, to_html(report))
    fd, tmp = tempfile.mkstemp(prefix=".report.pdf.", suffix=".tmp", dir=out)
    os.close(fd)
    try:
        report.pdf_note = write_pdf(report, html_path, Path(tmp))
        os.chmod(tmp, 0o644)
        os.replace(tmp, pdf_path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    store.atomic_write_text(out / "summary.csv", report.table.to_csv(index=False))
    fd, tmp = tempfile.mkstemp(prefix=".fig1d.", suffix=".png", dir=out)
    os.close(fd)
    report.figures[BAR_TITLE].savefig(tmp, format="png", dpi=90)
    os.chmod(tmp, 0o644)
    os.replace(tmp, out / "fig1d.png")
    return html_path, pdf_path
