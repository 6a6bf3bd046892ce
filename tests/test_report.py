"""Aggregation on hand-built arrays with known answers; the report from a fixture store; the browser check
(the page in headless Chromium, and the PDF it prints)."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import unicodedata
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from report_store import FINAL, make_store

from protocols import cli, store
from protocols.worker import package_versions
from report import build as report_build
from report import stats
from report.build import MEAN_COLUMN, REFERENCE_COLUMN, build, find_browser, to_html, write
from report.claims import check_claims
from report.figures import LABELS
from report.stats import Aggregate, Estimate

FIXTURES = Path(__file__).parent / "fixtures"

REPS = 200


# --- statistics on known arrays ---------------------------------------------------------------------


def test_mean_and_iqm_with_intervals() -> None:
    eight = (np.arange(8) / 10 + 0.1)[:, None]  # 0.1 ... 0.8
    result = stats.aggregates({"a": eight, "const": np.full((5, 1), 0.3), "one": np.array([[0.7]])}, REPS)
    assert result["a"].mean.value == pytest.approx(0.45)
    assert result["a"].iqm.value == pytest.approx(0.45)  # mean of 0.3, 0.4, 0.5, 0.6
    assert result["a"].mean.low < 0.45 < result["a"].mean.high
    assert 0.1 <= result["a"].mean.low and result["a"].mean.high <= 0.8
    assert result["const"].mean == Estimate(0.3, 0.3, 0.3) and result["const"].runs == 5
    assert result["one"].iqm == Estimate(0.7, 0.7, 0.7)  # one run: a zero-width interval
    skewed = np.array([[0.0]] * 6 + [[1.0]] * 2)  # two of eight runs solve it: mean 0.25, the middle half all 0
    s = stats.aggregates({"s": skewed}, REPS)["s"]
    assert s.mean.value == pytest.approx(0.25) and s.iqm.value == pytest.approx(0.0)
    tail = np.array([[0.0], [0.2], [0.3], [0.4], [0.5], [0.6], [0.7], [1.0]])  # middle half 0.3..0.6
    t = stats.aggregates({"t": tail}, REPS)["t"]
    assert t.iqm.value == pytest.approx(0.45) and t.mean.value == pytest.approx(0.4625)
    # deterministic: the same report twice gives the same intervals
    assert stats.aggregates({"a": eight}, REPS) == stats.aggregates({"a": eight}, REPS)


def test_probability_of_improvement() -> None:
    scores = {
        "ref": np.ones((4, 1)),
        "worse": np.zeros((4, 1)),
        "same": np.ones((4, 1)),
        "half": np.array([[0.0], [2.0]]),
    }
    result = stats.probability_of_improvement(scores, "ref", REPS)
    assert result["worse"] == Estimate(1.0, 1.0, 1.0)
    assert result["same"].value == pytest.approx(0.5)
    assert result["half"].value == pytest.approx(0.5)  # ref=1 beats 0, loses to 2
    assert "ref" not in result
    assert stats.probability_of_improvement({"x": np.ones((2, 1))}, "ref") == {}


def test_steps_to_threshold() -> None:
    steps = np.array([10, 20, 30, 40])
    runs = np.array([[0.0, 0.5, 0.9, 1.0], [0.6, 0.2, 0.95, 0.9], [0.0, 0.1, 0.2, np.nan]])
    assert stats.steps_to_threshold(steps, runs, 0.5).tolist()[:2] == [20.0, 10.0]
    assert np.isnan(stats.steps_to_threshold(steps, runs, 0.5)[2])
    assert stats.steps_to_threshold(steps, runs, 0.9)[:2].tolist() == [30.0, 30.0]
    assert stats.median_steps(np.array([10.0, 30.0, np.nan])) == 20.0
    assert np.isnan(stats.median_steps(np.array([np.nan])))


def test_curve_estimates() -> None:
    same = np.tile(np.array([0.0, 0.5, 1.0]), (3, 1))
    iqm, low, high = stats.curve_estimates(same, REPS)
    assert iqm.tolist() == low.tolist() == high.tolist() == [0.0, 0.5, 1.0]
    spread = np.array([[0.0, 0.2], [0.4, 0.6], [0.8, np.nan]])
    iqm, low, high = stats.curve_estimates(spread, REPS)
    assert iqm[0] == pytest.approx(0.4) and low[0] < 0.4 < high[0]
    assert np.isnan(iqm[1])  # a run has no value there: no estimate
    skewed = np.array([[0.0, 0.0], [0.0, 0.1], [0.0, 0.2], [1.0, 0.9]])  # IQM: the middle two runs
    iqm, _, _ = stats.curve_estimates(skewed, REPS)
    assert iqm.tolist() == pytest.approx([0.0, 0.15])  # the means would be 0.25 and 0.3


def agg(value: float) -> Aggregate:
    return Aggregate(Estimate(value, value, value), Estimate(value, value, value), 5)


def test_claims() -> None:
    good = {"tatd_her": agg(0.9), "overcoming": agg(0.6), "tatd_her_no_tatd": agg(0.0), "tatd_her_no_her": agg(0.05)}
    p = {m: Estimate(0.9, 0.8, 1.0) for m in good if m != "tatd_her"}
    configs = {"tatd_her": {"demos": 0}, "overcoming": {"demos": 100}}
    assert [c.status for c in check_claims(good, p, configs)] == ["reproduced"] * 3
    bad = {**good, "tatd_her_no_her": agg(0.5), "overcoming": agg(0.95)}
    p_bad = {**p, "overcoming": Estimate(0.3, 0.1, 0.5)}
    assert [c.status for c in check_claims(bad, p_bad, configs)] == ["not reproduced"] * 3
    assert "0.30" in check_claims(bad, p_bad, configs)[0].evidence
    demos = check_claims(good, p, {"tatd_her": {"demos": 10}, "overcoming": {"demos": 100}})[2]
    assert demos.status == "not reproduced" and "10 demonstrations" in demos.evidence
    assert [c.status for c in check_claims({"tatd_her": agg(0.9)}, {}, {})] == ["not checkable"] * 3
    unfinished = check_claims(good, p, configs, compared=[*good, "her"])  # a compared method still running
    assert [c.status for c in unfinished] == ["not checkable", "reproduced", "reproduced"]
    assert "her" in unfinished[0].evidence


# --- the report -------------------------------------------------------------------------------------


@pytest.fixture
def fixture_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """The filmstrip child imports the fake policy."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(FIXTURES), str(Path.cwd())]))


def images(text: str) -> list[str]:
    return re.findall(r"<img alt='([^']+)' src='data:image/png;base64,[A-Za-z0-9+/=]{100,}'>", text)


def test_the_report_orders_methods_as_their_protocol_lists_them_and_imports_no_method() -> None:
    from report.load import method_order

    methods = ["zeta", "her", "mine", "tatd_her"]
    mine: list[dict[str, Any]] = [
        {"protocol_methods": ["mine", "her"]},
        {"protocol": "paper"},  # a record of before it was kept
    ]
    assert method_order(methods, mine) == ["mine", "her", "tatd_her", "zeta"]
    assert method_order(methods, [{"protocol": "paper"}]) == ["tatd_her", "her", "mine", "zeta"]
    assert method_order(methods, [{"protocol": "no_such"}]) == sorted(methods)
    pushes = ["push_w8_bf16", "push_fp32", "push_idle"]  # a reference protocol, in protocols/reference/
    assert method_order(sorted(pushes), [{"protocol": "her_fetchpush"}]) == ["push_w8_bf16", "push_idle", "push_fp32"]
    code = (
        "import sys; from pathlib import Path; from report import build, cli, load;"
        "load.load_store(Path('results/quick'));"
        "print(sorted(m for m in ('torch', 'stable_baselines3', 'methods') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr  # the report reads stores, it runs nothing


def test_report_from_a_fixture_store(tmp_path: Path, fixture_env: None) -> None:
    root = make_store(tmp_path / "res", running=("her", 2), policy=True)
    assert build(root, reps=REPS).notes == [
        f"filmstrip skipped: none stored for tatd_her seed-0 (tatd probe film {root})"
    ]  # the report runs no policy: a probe renders the frames into the store, the report reads them
    assert cli.main(["probe", "film", str(root)]) == 0
    report = build(root, reps=REPS)
    html_path, pdf_path = write(report)
    text = html_path.read_text()
    for method in FINAL:
        assert f"<td>{method}</td>" in text and LABELS[method] in text
    assert images(text) == [
        "Fig. 1(d): final success per method",
        "Success during training",
        "TATD-HER curriculum timeline",
        "Final TATD-HER policy on T (cf. Fig. 1(b))",
    ]
    for claim in report.claims:
        assert claim.text in text
    assert [c.status for c in report.claims] == ["reproduced"] * 3  # the fixture's numbers support them
    assert "UNFINISHED: 1 of 30 trials are not done (her seed 2 (running))" in text
    assert "SHORT BUDGET" in text and "FEW SEEDS" in text
    assert "0123abc" in text and "Fixture CPU" in text  # provenance
    row = report.table.set_index("method").loc["tatd_her"]
    assert row["mean_final_success"] == pytest.approx(0.9)
    assert row["seeds done"] == "3/3"
    assert report.table.set_index("method").loc["her", "seeds done"] == "2/3"
    assert row["steps to 50% (median, seeds)"] == "3,000 (3/3)"
    assert report.table.set_index("method").loc["ddpg", "steps to 50% (median, seeds)"] == "not reached (0/3)"
    assert pdf_path.read_bytes().startswith(b"%PDF")
    assert (report.pdf_note is None) == (find_browser() is not None)  # printed by Chromium where installed
    assert (root / "summary.csv").read_text().startswith("method,name,seeds done")
    assert (root / "fig1d.png").read_bytes().startswith(b"\x89PNG")


def test_report_without_policy_or_renderer_says_why(tmp_path: Path) -> None:
    root = make_store(tmp_path / "res", seeds=(0,), total_steps=10**9)
    assert cli.main(["probe", "film", str(root)]) == 2  # nothing to render: one line, and nothing written
    assert not list(root.rglob("filmstrip.npz"))
    report = build(root, reps=REPS)
    assert report.notes == ["filmstrip skipped: no finished tatd_her trial recorded a policy file"]
    assert "Final TATD-HER policy on T (cf. Fig. 1(b))" not in report.figures
    assert not any(b.startswith(("SHORT BUDGET", "UNFINISHED", "DIRTY TREE")) for b in report.banners)


def test_a_goal_task_store_gets_the_5cm_diagnostic_curves_and_a_store_without_none(tmp_path: Path) -> None:
    from report.build import DIAGNOSTIC_TITLE

    plain = build(make_store(tmp_path / "plain", seeds=(0, 1)), reps=REPS)
    assert DIAGNOSTIC_TITLE not in plain.figures
    report = build(make_store(tmp_path / "two_cube", seeds=(0, 1), diagnostic=True), reps=REPS)
    assert list(report.figures).index(DIAGNOSTIC_TITLE) == list(report.figures).index("Success during training") + 1
    axes = report.figures[DIAGNOSTIC_TITLE].axes[0]
    assert "not a score" in axes.get_title()
    tatd = next(line for line in axes.get_lines() if cast(str, line.get_label()).startswith(LABELS["tatd_her"]))
    score = next(
        line
        for line in report.figures["Success during training"].axes[0].get_lines()
        if line.get_label() == tatd.get_label()
    )
    np.testing.assert_allclose(  # its column
        cast(np.ndarray, tatd.get_ydata()), np.minimum(100, 2 * cast(np.ndarray, score.get_ydata())), atol=1e-6
    )
    assert images(to_html(report)).count(DIAGNOSTIC_TITLE) == 1


def test_report_lists_a_failed_trial_with_its_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_store(tmp_path / "res", failed=("her", 1))
    report = build(root, reps=REPS, with_filmstrip=False)
    assert report.table.set_index("method").loc["her", "seeds done"] == "2/3"
    text = to_html(report)
    assert (
        "<div class='banner'>UNFINISHED: 1 of 30 trials are not done (her seed 1 (failed: RuntimeError: fake "
        "failure at step 2000)); their numbers are left out of the statistics.</div>"
    ) in text  # the error's first line only
    # the report is built from whatever finished: what `make` runs after a run with a failed trial
    assert cli.main(["report", str(root), "--reps", str(REPS), "--no-filmstrip"]) == 0
    assert "her seed 1 (failed: RuntimeError" in capsys.readouterr().out
    assert "her seed 1 (failed: RuntimeError" in (root / "report.html").read_text()


def test_report_out_writes_elsewhere_and_leaves_the_store_as_it_was(tmp_path: Path) -> None:
    root = make_store(tmp_path / "res", seeds=(0,))

    def tree() -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    before = tree()
    out = tmp_path / "rendered" / "res"
    assert cli.main(["report", str(root), "--reps", str(REPS), "--no-filmstrip", "--out", str(out)]) == 0
    assert tree() == before
    assert sorted(p.name for p in out.iterdir()) == ["fig1d.png", "report.html", "report.pdf", "summary.csv"]
    assert "<code>" + str(root) + "</code>" in (out / "report.html").read_text()


@pytest.mark.parametrize("where", ["a_file", "a_file/below"])
def test_report_out_that_is_no_folder_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    root = make_store(tmp_path / "res", seeds=(0,))
    (tmp_path / "a_file").write_text("mine")
    before = sorted(tmp_path.rglob("*"))
    args = ["report", str(root), "--reps", str(REPS), "--no-filmstrip", "--out", str(tmp_path / where)]
    assert cli.main(args) == 2
    assert capsys.readouterr().err == f"tatd report: error: --out: {tmp_path / 'a_file'} is not a folder\n"
    assert sorted(tmp_path.rglob("*")) == before and (tmp_path / "a_file").read_text() == "mine"


def test_report_names_the_trials_run_from_a_dirty_tree(tmp_path: Path) -> None:
    root = make_store(tmp_path / "res", dirty=(("ppo", 2), ("her", 0)))
    text = to_html(build(root, reps=REPS, with_filmstrip=False))
    assert (
        "<div class='banner'>DIRTY TREE: 2 of 30 trials ran from a working tree with uncommitted changes "
        "(her seed 0, ppo seed 2); their recorded commit does not pin the code they ran.</div>"
    ) in text


def test_report_sets_a_reference_store_beside_its_own(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    local = make_store(tmp_path / "local", seeds=(0,))  # seed 0 ends 0.05 below the method's mean
    reference = make_store(tmp_path / "ref", dirty=(("her", 1),))
    shutil.rmtree(reference / "ppo")
    report = build(local, reps=REPS, with_filmstrip=False, reference=reference)
    columns = list(report.table.columns)
    assert columns[columns.index(MEAN_COLUMN) + 1] == REFERENCE_COLUMN
    table = report.table.set_index("method")
    assert table.loc["tatd_her", MEAN_COLUMN] == "85.0% [85.0, 85.0]"
    assert re.fullmatch(r"90\.0% \[\d+\.\d, \d+\.\d\] \(3 seeds\)", table.loc["tatd_her", REFERENCE_COLUMN])
    assert table.loc["ppo", REFERENCE_COLUMN] == ""  # not in the reference
    text = to_html(report)
    assert f"Reference: the same method's finished trials in <code>{reference}</code>." in text
    assert f"DIRTY TREE (reference {reference}): 1 of 27 trials ran from a working tree" in text
    assert "REFERENCE DIFFERS" not in text  # same trial ids
    record = json.loads((local / "her/seed-0/trial.json").read_text())
    (local / "her/seed-0/trial.json").write_text(json.dumps({**record, "id": "otherid"}))
    assert (
        f"REFERENCE DIFFERS: 1 of 9 trials ran with other settings than the same method and seed in {reference} "
        "(her seed 0 (otherid; reference her000000)); those pairs are not the same experiment."
    ) in build(local, reps=REPS, with_filmstrip=False, reference=reference).banners
    # the command line: the column in summary.csv; a missing reference is one line, exit 2, nothing written
    args = ["report", str(local), "--reps", str(REPS), "--no-filmstrip", "--reference"]
    assert cli.main([*args, str(reference)]) == 0
    assert REFERENCE_COLUMN in (local / "summary.csv").read_text().splitlines()[0]
    (local / "summary.csv").unlink()
    assert cli.main([*args, str(tmp_path / "nope")]) == 2
    assert capsys.readouterr().err.strip() == f"tatd report: error: {tmp_path / 'nope'}: no such results folder"
    assert not (local / "summary.csv").exists()


def test_report_cli_bad_input_exits_2_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    assert "no such results folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["report", str(tmp_path / "empty")]) == 2
    assert (
        capsys.readouterr().err.strip()
        == f"tatd report: error: {tmp_path / 'empty'}: no trial in this folder (expected METHOD/seed-S/trial.json)"
    )
    assert list((tmp_path / "empty").iterdir()) == []


def pdf_pages(pdf: bytes) -> int:
    return pdf.count(b"/Type /Page\n") + pdf.count(b"/Type /Page ")


def test_report_pdf_without_chromium_is_the_text_version_and_says_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    root = make_store(tmp_path / "res", seeds=(0,))
    args = ["report", str(root), "--reps", str(REPS), "--no-filmstrip"]
    monkeypatch.setattr(report_build, "find_browser", lambda: None)
    assert cli.main(args) == 0
    note = (
        "report.pdf is the plain-text version: headless Chromium was not found (apt-get install chromium, "
        "then rerun tatd report for the PDF printed from report.html)"
    )
    assert note in capsys.readouterr().out.splitlines()
    pdf = (root / "report.pdf").read_bytes()
    assert pdf.startswith(b"%PDF") and pdf_pages(pdf) >= 5  # summary, 3 figures, provenance
    assert note not in (root / "report.html").read_text()  # the page is the same either way
    # a browser that fails: the text version, with the browser's last line
    browser = tmp_path / "chromium"
    browser.write_text("#!/bin/sh\necho 'noise' >&2\necho 'fake crash' >&2\nexit 3\n")
    browser.chmod(0o755)
    monkeypatch.setattr(report_build, "find_browser", lambda: str(browser))
    report = build(root, reps=REPS, with_filmstrip=False)
    _, pdf_path = write(report)
    assert report.pdf_note == (
        f"report.pdf is the plain-text version: printing report.html failed ({browser} exited 3: fake crash)"
    )
    assert pdf_pages(pdf_path.read_bytes()) >= 5
    assert not list(root.glob(".report.pdf.*"))  # no temporary file left


CHROMIUM = find_browser()

CHECK_SCRIPT = """<script>
window.addEventListener('load', () => {
  const states = [...document.images].map(i => i.complete && i.naturalWidth > 0 ? 'ok' : 'broken');
  document.title = 'IMAGES:' + states.join(',');
});
</script>"""


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (apt-get install -y chromium)")
def test_report_renders_in_headless_chromium(tmp_path: Path) -> None:
    root = make_store(tmp_path / "res", seeds=(0, 1))
    html_path, _ = write(build(root, reps=REPS, with_filmstrip=False))
    page = tmp_path / "check.html"
    page.write_text(html_path.read_text().replace("</body>", CHECK_SCRIPT + "</body>"))
    assert CHROMIUM is not None
    done = subprocess.run(
        [
            CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )  # fmt: skip
    match = re.search(r"<title>IMAGES:([^<]*)</title>", done.stdout)
    assert match, done.stderr[-2000:]
    assert match.group(1).split(",") == ["ok", "ok", "ok"]


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (apt-get install -y chromium)")
def test_report_pdf_is_the_page_printed_by_chromium(tmp_path: Path) -> None:
    pypdf = pytest.importorskip("pypdf")  # in the dev extra
    root = make_store(tmp_path / "res", seeds=(0, 1))
    tall = {  # provenance rows as tall as a real store's or taller, which page breaks would split without the CSS
        "versions": package_versions(),
        "git_commit": "0123abc" + "0" * 33,
        "command": "tatd run fixture " + " ".join(f"--set lever{i}=value{i}" for i in range(12)),
    }
    for path in root.glob("*/seed-*/trial.json"):
        path.write_text(json.dumps({**json.loads(path.read_text()), **tall}))
    report = build(root, reps=REPS, with_filmstrip=False)
    _, pdf_path = write(report)
    assert report.pdf_note is None
    pages = pypdf.PdfReader(pdf_path).pages
    assert [round(float(x)) for x in pages[0].mediabox[2:]] == [842, 595]  # A4 landscape
    texts = [re.sub(r"\s+", " ", unicodedata.normalize("NFKC", page.extract_text())) for page in pages]  # ligatures
    # the results and the claims first; the figures, then the provenance, each from a new page
    assert texts[0].startswith("TATD-HER reproduction report: /") and " Results " in texts[0]
    table = report.table.set_index("method")
    for method in FINAL:
        assert LABELS[method] in texts[0] and table.loc[method, MEAN_COLUMN] in texts[0], method
    claims = " ".join(texts)
    assert all(claim.text in claims for claim in report.claims)
    first = {name: next(i for i, t in enumerate(texts) if t.startswith(name)) for name in ("Figures", "Provenance")}
    assert 0 < first["Figures"] < first["Provenance"] < len(pages)
    # each figure whole on a page, its caption with it
    assert sum(len(page.images) for page in pages) == len(report.figures) == 3
    for title in report.figures:
        assert any(title in texts[i] and pages[i].images for i in range(first["Figures"], first["Provenance"])), title
    # the provenance: every trial's row once, none split across pages (each page's header, then a whole row)
    assert sum(t.count("0123abc") for t in texts[first["Provenance"] :]) == 2 * len(FINAL)
    for text in texts[first["Provenance"] :]:
        after_header = re.search(r"\bcommand(?: method_module method_sha256)? (\S+) (\d) done ", text)
        assert after_header and after_header.group(1) in FINAL, text[:300]


def test_the_filmed_trial_is_the_best_finished_one_with_a_policy(tmp_path: Path) -> None:
    """`tatd probe film` and the report pick the filmstrip's trial by one rule (store.filmed_trial)."""
    trials = {  # seed: (status, last success, policy recorded)
        0: ("done", 0.4, True),
        1: ("done", 0.8, True),
        2: ("done", 0.8, True),
        3: ("done", 1.0, False),
        4: ("running", 1.0, True),
    }
    for seed, (status, success, policy) in trials.items():
        folder = tmp_path / "tatd_her" / f"seed-{seed}"
        folder.mkdir(parents=True)
        record = {
            "method": "tatd_her",
            "seed": seed,
            "status": status,
            "pid": os.getpid(),
            "host": socket.gethostname(),
        }
        if policy:
            record |= {"policy_file": "policy.zip", "policy_class": "methods.policy:SB3Policy"}
        store.atomic_write_json(folder / store.TRIAL_FILE, record)
        store.atomic_write_text(folder / store.EVALS_FILE, store.evals_csv([{"step": 100, "success": success}]))
    best = store.filmed_trial(tmp_path, "tatd_her")
    assert not isinstance(best, str) and best.seed == 1  # the highest success, then the lowest seed
    assert store.filmed_trial(tmp_path, "her") == "no finished her trial"
    assert build(tmp_path, reps=REPS).notes == [
        f"filmstrip skipped: none stored for tatd_her seed-1 (tatd probe film {tmp_path})"
    ]
