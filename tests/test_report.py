"""report.html / report.pdf, checked as a person would: in headless Chromium (every image
loaded, the tables there) and as rasterised PDF pages (not blank)."""
from __future__ import annotations

import html as _html
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from report_helpers import truth_result
from spinereport.report import write_report

TABLES = ("clinical-table", "summary-table", "levels-table", "relative-table", "change-table", "angles-table",
          "table1", "errors-table")

PROBE = """<script>
window.addEventListener('load', function () {
  var bad = [];
  for (var i = 0; i < document.images.length; i++) {
    var im = document.images[i];
    if (!(im.complete && im.naturalWidth > 0)) bad.push(im.getAttribute('src'));
  }
  document.body.setAttribute('data-images', String(document.images.length));
  document.body.setAttribute('data-broken', bad.join('|'));
  document.body.setAttribute('data-probed', 'yes');
});
</script>"""


def chromium_dom(page: Path, tmp: Path) -> str:
    """The DOM of ``page`` after loading in headless Chromium, with the image probe run."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is not installed: run `make setup` (it installs the chromium package)")
    probe = page.with_name(f".probe-{page.name}")
    probe.write_text(page.read_text(encoding="utf-8").replace("</body>", PROBE + "</body>"), encoding="utf-8")
    profile = tmp / f"chromium-profile-{page.stem}"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--virtual-time-budget=15000",
           "--dump-dom", probe.as_uri()]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    finally:
        probe.unlink()
    assert res.returncode == 0, f"chromium failed: {res.stderr[-2000:]}"
    assert 'data-probed="yes"' in res.stdout, "the probe script did not run"
    return res.stdout


def probe_result(dom: str):
    n = int(re.search(r'data-images="(\d+)"', dom).group(1))
    broken = _html.unescape(re.search(r'data-broken="([^"]*)"', dom).group(1))
    return n, [b for b in broken.split("|") if b]


def pdf_pages(pdf: Path, tmp: Path, *, dpi: int = 30):
    """Rasterised pages (pdftoppm) as grey arrays."""
    import cv2

    prefix = tmp / f"page-{pdf.parent.name}"
    subprocess.run(["pdftoppm", "-r", str(dpi), "-gray", "-png", str(pdf), str(prefix)], check=True)
    files = sorted(tmp.glob(f"{prefix.name}-*.png"))
    return [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]


def pdf_text(pdf: Path) -> str:
    return subprocess.run(["pdftotext", "-layout", str(pdf), "-"], check=True, capture_output=True,
                          text=True).stdout


@pytest.fixture(scope="module")
def eos_report(lumbar_eos_case, tmp_path_factory):
    case, acq = lumbar_eos_case
    res = truth_result(case, acq, doubtful=("L3",))
    out = tmp_path_factory.mktemp("eos-report")
    paths = write_report(case, acq, res, out)
    return case, res, out, paths


def test_report_files_and_links(eos_report):
    case, res, out, paths = eos_report
    assert paths["html"] == out / "report.html" and paths["pdf"] == out / "report.pdf"
    assert all(p.is_file() and p.stat().st_size > 1000 for p in paths["figures"])
    text = paths["html"].read_text()
    srcs = re.findall(r'<img src="([^"]+)"', text)
    # a drawing and a sheet of crops per view, the per-level angles
    assert len(srcs) == 2 + 2 + 1
    for s in srcs:
        assert not re.match(r"[a-z]+:", s) and not s.startswith("/"), s
        assert (out / s).is_file(), s
    assert not re.search(r'(src|href)="(https?:|file:|//)', text)
    for t in TABLES:
        assert f'id="{t}"' in text
    # the doubtful level is flagged; Table 1 layout rows
    assert re.search(r'<tr class="doubtful">\s*<td class="l">L3</td>', text)
    assert text.count("<td class=\"l\">RMSE</td>") == len(res.regions) == 1
    assert "lumbar-eos" in text and "EOS slot scanner" in text and "987.0" in text


def test_report_table1_values(eos_report):
    case, res, out, paths = eos_report
    text = paths["html"].read_text()
    row = re.search(r'<td class="l">RMSE</td>(.*?)</tr>', text, re.S).group(1)
    vals = [float(v) for v in re.findall(r"<td>(-?[\d.]+)</td>", row)]
    np.testing.assert_allclose(vals, np.round(res.regions["lumbar"].rmse, 1), atol=0.051)


def test_report_in_chromium(eos_report, tmp_path):
    _, _, out, paths = eos_report
    dom = chromium_dom(paths["html"], tmp_path)
    n, broken = probe_result(dom)
    assert n == 5 and broken == []
    for t in TABLES:
        assert f'id="{t}"' in dom
    assert dom.count("<tr") > 20


def test_chromium_probe_sees_a_missing_image(tmp_path):
    page = tmp_path / "page.html"
    page.write_text('<html><body><img src="there.png"><img src="missing.png"></body></html>')
    import cv2

    cv2.imwrite(str(tmp_path / "there.png"), np.full((4, 4), 200, np.uint8))
    n, broken = probe_result(chromium_dom(page, tmp_path))
    assert n == 2 and broken == ["missing.png"]


def test_pdf_pages_not_blank_with_header_and_page_numbers(eos_report, tmp_path):
    _, _, out, paths = eos_report
    pdf = paths["pdf"]
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size < 15e6
    pages = pdf_pages(pdf, tmp_path)
    assert len(pages) >= 2
    for i, p in enumerate(pages):
        assert p.shape[0] > p.shape[1], "A4 portrait"
        ink = (p < 200).mean()
        assert ink > 0.005, f"page {i + 1} is blank"
    text = pdf_text(pdf)
    assert f"page 1 of {len(pages)}" in text and f"page {len(pages)} of {len(pages)}" in text
    assert text.count("lumbar-eos") >= len(pages)       # the header of every page
    assert "RMSE" in text


def test_conventional_report_shows_calibration_and_failures(lumbar_conv_case, tmp_path):
    case, acq = lumbar_conv_case
    res = truth_result(case, acq, failed={"L2": "lateral contour has 2 points; need at least 6"})
    paths = write_report(case, acq, res, tmp_path)
    text = paths["html"].read_text()
    rms = re.search(r'id="calibration-table".*?</table>', text, re.S).group(0)
    for view in ("frontal", "lateral"):
        assert f"{acq.calibration[view].rms_px:.3f}" in rms
    assert "lateral contour has 2 points; need at least 6" in text
    assert re.search(r'<tr class="failed">\s*<td class="l">L2</td>', text)
    assert (tmp_path / "figures" / "frontal-levels.jpg").is_file()     # its picks are still shown
    assert len(pdf_pages(paths["pdf"], tmp_path)) >= 2


@pytest.mark.slow
def test_end_to_end_batch_with_the_pipeline(tmp_path):
    """The real pipeline (a short search) through the batch, then the index and the
    report in Chromium."""
    from spinereport import batch
    from spinereport.fitting import FitOptions
    from spinereport.pipeline import RunOptions
    from synthetic import write_case

    write_case(tmp_path / "cases" / "e2e", levels=("L4", "L5"), seed=3, contour_noise_px=0.5)
    # a short search
    short = FitOptions(max_evaluations=300, max_restarts=1, use_contour_angles=False)
    opts = RunOptions(fit=short, reference_fit=short)
    s = batch.run_batch(tmp_path / "cases", tmp_path / "out", jobs=1, options=opts, progress=False)
    assert s.exit_code == 0, s.rows
    d = tmp_path / "out" / "e2e"
    res = json.loads((d / "results.json").read_text())
    assert res["format"] == "spinereport-results/1" and res["levels"]["L4"]["status"] == "ok"
    assert set(res["regions"]) == {"lumbar"}
    for f in ("report.html", "report.pdf", "case.log", "batch.json"):
        assert (d / f).is_file(), f
    for page in (tmp_path / "out" / "index.html", d / "report.html"):
        n, broken = probe_result(chromium_dom(page, tmp_path))
        assert broken == [], (page, broken)
    dom = chromium_dom(tmp_path / "out" / "index.html", tmp_path)
    assert 'id="cases"' in dom and 'href="e2e/report.html"' in dom
    assert all(p.mean() < 254 for p in pdf_pages(d / "report.pdf", tmp_path))


def test_report_when_nothing_was_fitted(lumbar_eos_case, tmp_path):
    case, acq = lumbar_eos_case
    res = truth_result(case, acq, failed={lv: "the body centres picked in the two views do not correspond"
                                           for lv in case.levels})
    res.truth_source, res.errors, res.regions = "", {}, {}
    paths = write_report(case, acq, res, tmp_path)
    text = paths["html"].read_text()
    assert "0 of 4 levels fitted" in text and text.count('<tr class="failed">') == 4
    assert 'id="table1"' not in text and "No region has its reference" in text
    for s in re.findall(r'<img src="([^"]+)"', text):
        assert (tmp_path / s).is_file()
    assert len(pdf_pages(paths["pdf"], tmp_path)) >= 1
