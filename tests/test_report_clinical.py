"""The report's clinical summary, on a small simulated scoliotic spine (no shared data):
the first page's parameters, drawings and plot, the one-word notes, the figure functions."""
from __future__ import annotations

import re
import subprocess
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest

from report_helpers import truth_result
from spinereport import figures, render
from spinereport.report import NOTE_WORDS, level_notes, write_report
from spinereport.results import CaseResult, LevelResult


@pytest.fixture(scope="module")
def sim_report(tmp_path_factory):
    from spinereport.calibration import build_cameras
    from spinereport.case import read_case
    from spinereport.sim.redraw import true_anatomical_frames
    from spinereport.sim.simulate import simulate_case

    root = tmp_path_factory.mktemp("sim-scoliosis")
    d = simulate_case(root / "case", modality="eos", levels="T11-L3", seed=4, mode="posture", scoliosis_deg=20.0,
                      axial_rotation_deg=10.0, pixel_mm=1.0)
    case = read_case(d)
    case.anatomical = true_anatomical_frames(d)
    acq = build_cameras(case)
    res = truth_result(case, acq, failed={"L3": "lateral contour has 2 points; need at least 6"})
    out = root / "out"
    out.mkdir()
    paths = write_report(case, acq, res, out)
    return case, res, out, paths


def test_first_page_is_the_clinical_summary(sim_report):
    case, res, out, paths = sim_report
    text = paths["html"].read_text()
    c = res.clinical
    assert c is not None and c.truth is not None and c.supine is not None
    row = re.search(r'<tr id="param-cobb">(.*?)</tr>', text, re.S).group(1)
    assert f"{c.standing.cobb.deg:.1f} ± {c.standing.cobb.sd:.1f}" in row
    assert f"{c.truth.cobb.deg:.1f}" in row and f"{c.errors['cobb']:.2f}" in row
    assert f"{c.standing.cobb.upper}–{c.standing.cobb.lower}" in row
    assert 'id="param-lordosis_L1_L5"' in text and "no S1 in the models" in text
    # the drawings, the per-level angles and the crop sheets are linked and exist
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert srcs[:3] == ["figures/frontal-drawing.jpg", "figures/lateral-drawing.jpg", "figures/angles.svg"]
    for s in srcs:
        assert (out / s).is_file()
    page1 = subprocess.run(["pdftotext", "-f", "1", "-l", "1", "-layout", str(paths["pdf"]), "-"], check=True,
                           capture_output=True, text=True).stdout
    assert "Clinical summary" in page1 and "Cobb, main curve" in page1 and "Apical axial rotation" in page1
    assert "Levels" not in page1.split("Clinical summary")[0]


def test_one_word_notes_with_footnotes(sim_report):
    case, res, out, paths = sim_report
    text = paths["html"].read_text()
    table = re.search(r'<table id="levels-table">(.*?)</table>', text, re.S).group(1)
    words = re.findall(r'<span class="word-[a-z-]+">([a-z ]+)</span>', table)
    assert len(words) == len(case.levels) and set(words) <= set(NOTE_WORDS)
    assert words[-1] == "failed"
    assert "<sup>1</sup>" in table
    foot = re.search(r'<ol class="footnotes">(.*?)</ol>', text, re.S).group(1)
    assert "lateral contour has 2 points; need at least 6" in foot
    assert len(table) < 20000          # one word a row, not a sentence


def test_level_notes_words_and_shared_footnotes():
    T = np.eye(4)
    levels = {
        "L1": LevelResult("L1", "ok", pose=T, image_refined=True),
        "L2": LevelResult("L2", "ok", pose=T, image_note="too few image contour points"),
        "L3": LevelResult("L3", "ok", pose=T, image_note="too few image contour points"),
        "L4": LevelResult("L4", "ok", pose=T, doubtful=True, doubt_reason="D_mean high", image_refined=True),
        "L5": LevelResult("L5", "failed", reason="no model"),
    }
    notes, foot = level_notes(CaseResult("c", "eos", levels))
    assert [notes[lv]["word"] for lv in levels] == ["refined", "clicks only", "clicks only", "doubtful", "failed"]
    assert foot == ["too few image contour points", "D_mean high", "no model"]
    assert notes["L2"]["marks"] == notes["L3"]["marks"] == [1] and notes["L1"]["marks"] == []


def test_radiograph_drawing_and_crop_sheet(tmp_path):
    img = np.full((400, 200), 1000.0, np.float32)
    img[100:300, 60:140] = 3000.0
    roi = render.ROI.whole(img.shape)
    seg = np.array([[[60, 100], [140, 100]], [[140, 100], [140, 300]]], float)
    d = figures.Drawing(outlines={"L1": seg}, colours={"L1": (1.0, 0.5, 0.1)})
    d.angles.append(((70, 120), (130, 110), (70, 280), (130, 290), (40, 200), "Cobb 20.0°", (1.0, 0.5, 0.1)))
    d.angles.append(((70, 120), (130, 120), (70, 280), (130, 280), None, "0.0°", (0.3, 0.7, 1.0)))  # parallel
    d.marks.append(((100, 200), "apex L1", (1.0, 0.2, 0.2)))
    p = figures.radiograph_drawing(img, roi, (100, 200), d, tmp_path / "d.jpg", window=(0, 4000))
    out = cv2.imread(str(p))
    assert out.shape == (200, 100, 3)
    assert (np.abs(out[..., 2].astype(int) - out[..., 0].astype(int)) > 60).any()      # coloured lines
    marks = figures.ViewMarks(outlines={"L1": seg}, contours={"L1": np.array([[60.0, 150.0]])},
                              centres={"L1": np.array([100.0, 200.0])})
    rois = {lv: render.ROI(40, 80, 160, 320) for lv in ("L1", "L2", "L3")}
    p = figures.crop_sheet(img, rois, 50, marks, tmp_path / "s.jpg", window=(0, 4000), columns=2)
    assert cv2.imread(str(p)).shape == (2 * 50 + 4, 2 * 50 + 4, 3)


def test_level_angles_svg_is_valid_and_marks_every_level(tmp_path):
    levels = ["T12", "L1", "L2"]
    panels = [{"title": "axial rotation", "value": np.array([1.0, 5.0, np.nan]), "sd": np.array([0.2, 0.3, np.nan]),
               "supine": np.array([0.5, 3.0, 1.0]), "truth": None},
              {"title": "coronal <tilt>", "value": np.array([2.0, -1.0, 0.0]), "sd": np.full(3, np.nan),
               "supine": None, "truth": np.array([2.1, -1.1, 0.1])}]
    p = figures.level_angles_svg(levels, panels, tmp_path / "a.svg")
    root = ET.parse(p).getroot()
    text = " ".join(t.text or "" for t in root.iter("{http://www.w3.org/2000/svg}text"))
    assert all(lv in text for lv in levels) and "coronal <tilt>" in text
    circles = list(root.iter("{http://www.w3.org/2000/svg}circle"))
    assert len(circles) == 2 + 3 + 3           # standing dots (a NaN has none), supine rings, panel 2 dots
