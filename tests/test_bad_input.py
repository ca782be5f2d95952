"""Every kind of broken input ends in a clear message and the contract's exit status."""
import json
import shutil

import cv2
import numpy as np
import pytest

from spinereport.case import CaseError, read_case
from spinereport.cli import main
from synthetic import write_case


@pytest.fixture(scope="module")
def good_eos(tmp_path_factory):
    root, truth, _ = write_case(tmp_path_factory.mktemp("eos") / "good", levels=("L4", "L5"), seed=2)
    return root


@pytest.fixture(scope="module")
def good_conv(tmp_path_factory):
    root, truth, _ = write_case(tmp_path_factory.mktemp("conv") / "good", modality="conventional",
                                levels=("L4", "L5"), seed=2)
    return root


@pytest.fixture
def case(tmp_path, good_eos):
    dst = tmp_path / "case"
    shutil.copytree(good_eos, dst)
    return dst


@pytest.fixture
def conv(tmp_path, good_conv):
    dst = tmp_path / "conv"
    shutil.copytree(good_conv, dst)
    return dst


def run(case, tmp_path, capsys):
    code = main(["run", str(case), "--out", str(tmp_path / "out"), "--no-report"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def edit_toml(case, old, new):
    p = case / "case.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new))


def edit_json(case, name, fn):
    p = case / name
    data = json.loads(p.read_text())
    fn(data)
    p.write_text(json.dumps(data))


def results(tmp_path):
    return json.loads((tmp_path / "out" / "results.json").read_text())


# ------------------------------------------------------------ whole-case problems: exit 2

def test_missing_case_toml(case, tmp_path, capsys):
    (case / "case.toml").unlink()
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "no case.toml" in err
    assert not (tmp_path / "out").exists()


def test_invalid_toml(case, tmp_path, capsys):
    (case / "case.toml").write_text("modality = [eos\n")
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "case.toml" in err and "TOML" in err


def test_unknown_modality(case, tmp_path, capsys):
    edit_toml(case, 'modality = "eos"', 'modality = "ct"')
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "modality" in err and "'ct'" in err


def test_missing_radiograph(case, tmp_path, capsys):
    (case / "lateral.png").unlink()
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "lateral.png" in err and "not found" in err


def test_corrupt_radiograph(case, tmp_path, capsys):
    (case / "frontal.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "frontal.png" in err and "cannot read" in err


def test_colour_radiograph(case, tmp_path, capsys):
    rgb = np.random.default_rng(0).integers(0, 255, (640, 400, 3), dtype=np.uint8)
    cv2.imwrite(str(case / "frontal.png"), rgb)
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "single-channel" in err


def test_eos_views_of_different_heights(case, tmp_path, capsys):
    cv2.imwrite(str(case / "lateral.png"), np.zeros((600, 400), np.uint8))
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "same number of rows" in err and "640" in err and "600" in err


def test_no_pixel_spacing(case, tmp_path, capsys):
    edit_toml(case, "pixel_spacing_mm = [0.5, 0.5]", "")
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "pixel_spacing_mm" in err


def test_bad_pixel_spacing(case, tmp_path, capsys):
    edit_toml(case, "pixel_spacing_mm = [0.5, 0.5]", "pixel_spacing_mm = [0.5, -1]")
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "pixel_spacing_mm" in err and "positive" in err


def test_missing_eos_section(case, tmp_path, capsys):
    edit_toml(case, "source_to_isocenter_mm = 987.0", "")
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "eos.source_to_isocenter_mm" in err


def test_points_json_garbage(case, tmp_path, capsys):
    (case / "points.json").write_text("{not json")
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "points.json" in err


def test_bad_level_name(case, tmp_path, capsys):
    edit_json(case, "points.json", lambda d: d.update({"L9": d["L4"]}))
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "'L9'" in err


def test_too_few_markers(conv, tmp_path, capsys):
    def keep5(d):
        ids = sorted(d["markers"])[:5]
        d["markers"] = {k: d["markers"][k] for k in ids}
        for v in ("frontal", "lateral"):
            d[v] = {k: d[v][k] for k in ids}
    edit_json(conv, "calibration.json", keep5)
    code, err = run(conv, tmp_path, capsys)
    assert code == 2 and "calibration.json" in err and "at least 6" in err


def test_coplanar_markers(conv, tmp_path, capsys):
    def panel_a(d):
        ids = [k for k in d["markers"] if k.startswith("A")]
        d["markers"] = {k: d["markers"][k] for k in ids}
        for v in ("frontal", "lateral"):
            d[v] = {k: d[v][k] for k in ids}
    edit_json(conv, "calibration.json", panel_a)
    code, err = run(conv, tmp_path, capsys)
    assert code == 2 and "coplanar" in err


def test_dlt_error_too_large(conv, tmp_path, capsys):
    rng = np.random.default_rng(0)

    def noisy(d):
        for k in d["frontal"]:
            d["frontal"][k] = (np.asarray(d["frontal"][k]) + rng.normal(0, 8, 2)).tolist()
    edit_json(conv, "calibration.json", noisy)
    code, err = run(conv, tmp_path, capsys)
    assert code == 2 and "reprojection RMS" in err and "frontal" in err


def test_marker_detection_of_unknown_marker(conv, tmp_path, capsys):
    edit_json(conv, "calibration.json", lambda d: d["frontal"].update({"Z99": [1.0, 2.0]}))
    code, err = run(conv, tmp_path, capsys)
    assert code == 2 and "Z99" in err


# ------------------------------------------------------------ one level broken: exit 1

def level_failed(tmp_path, level):
    data = results(tmp_path)
    assert data["levels"][level]["status"] == "failed"
    others = [v for k, v in data["levels"].items() if k != level]
    assert others and all(v["status"] == "ok" for v in others)
    return data["levels"][level]["reason"]


def test_missing_mesh(case, tmp_path, capsys):
    (case / "models" / "L4.stl").unlink()
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    assert "no model" in level_failed(tmp_path, "L4")


def test_garbage_mesh(case, tmp_path, capsys):
    (case / "models" / "L4.stl").write_bytes(b"solid nonsense\nthis is not an stl\n")
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    reason = level_failed(tmp_path, "L4")
    assert "L4.stl" in reason


def test_open_mesh(case, tmp_path, capsys):
    import trimesh

    m = trimesh.load(case / "models" / "L4.stl")
    m.update_faces(np.arange(len(m.faces)) > 10)   # punch a hole
    m.export(case / "models" / "L4.stl")
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    assert "not closed" in level_failed(tmp_path, "L4")


def test_nan_point(case, tmp_path, capsys):
    p = json.loads((case / "points.json").read_text())
    p["L4"]["frontal"]["contour"][3] = [None, 12.0]
    (case / "points.json").write_text(json.dumps(p).replace("null", "NaN"))
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    reason = level_failed(tmp_path, "L4")
    assert "frontal" in reason and "non-finite" in reason


def test_point_outside_image(case, tmp_path, capsys):
    edit_json(case, "points.json", lambda d: d["L4"]["lateral"]["contour"].__setitem__(0, [5000.0, 10.0]))
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    reason = level_failed(tmp_path, "L4")
    assert "lateral" in reason and "outside" in reason


def test_too_few_contour_points(case, tmp_path, capsys):
    # the paper's method alone cannot fit it; the image stage fits it from its centres
    edit_json(case, "points.json", lambda d: d["L4"]["lateral"].__setitem__("contour", d["L4"]["lateral"]["contour"][:2]))
    code = main(["run", str(case), "--out", str(tmp_path / "out"), "--no-report", "--no-image-contours"])
    assert code == 1
    reason = level_failed(tmp_path, "L4")
    assert "lateral contour has 2 points; need at least 6" in reason and "--no-image-contours" in reason
    # nor the edge stage alone: the reason names the stage that can
    shutil.rmtree(tmp_path / "out")
    assert main(["run", str(case), "--out", str(tmp_path / "out"), "--no-report", "--image-method", "edges"]) == 1
    reason = level_failed(tmp_path, "L4")
    assert "image_method 'edges' has no intensity stage" in reason and "--image-method intensity" in reason
    # the default image stage (auto) ends with the match, which fits it from its centres
    shutil.rmtree(tmp_path / "out")
    main(["run", str(case), "--out", str(tmp_path / "out"), "--no-report"])
    r = json.loads((tmp_path / "out" / "results.json").read_text())["levels"]["L4"]
    assert r["fit_mode"] == "centre-only" and r["image_method"] == "intensity", r


def test_too_few_contour_points_and_no_centre(case, tmp_path, capsys):
    def cut(d):
        d["L4"]["lateral"]["contour"] = d["L4"]["lateral"]["contour"][:2]
        del d["L4"]["frontal"]["center"]
    edit_json(case, "points.json", cut)
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    reason = level_failed(tmp_path, "L4")
    assert "frontal body centre is missing" in reason and "lateral contour has 2 points" in reason


def test_centre_rays_do_not_meet(case, tmp_path, capsys):
    def move(d):
        c = d["L4"]["lateral"]["center"]
        d["L4"]["lateral"]["center"] = [c[0], c[1] - 80]      # 40 mm higher than the frontal
    edit_json(case, "points.json", move)
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    assert "do not correspond" in level_failed(tmp_path, "L4")


def test_truth_for_level_without_model(case, tmp_path, capsys):
    edit_json(case, "truth.json", lambda d: d.update({"T12": d["L4"]}))
    code, _ = run(case, tmp_path, capsys)
    assert code == 1
    data = results(tmp_path)
    assert data["levels"]["T12"]["status"] == "failed"
    assert "truth.json" in data["levels"]["T12"]["reason"] and "no model" in data["levels"]["T12"]["reason"]
    assert data["levels"]["L4"]["status"] == "ok"


def test_case_directory_is_never_written(case, tmp_path, capsys):
    before = {p: p.stat().st_mtime_ns for p in case.rglob("*")}
    code, _ = run(case, tmp_path, capsys)
    assert code == 0
    assert {p: p.stat().st_mtime_ns for p in case.rglob("*")} == before


def test_usage_error_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["run"])
    assert e.value.code == 2


def test_read_case_error_names_the_field(case):
    edit_toml(case, 'source_to_detector_mm = 1300.0', 'source_to_detector_mm = "far"')
    with pytest.raises(CaseError, match="eos.source_to_detector_mm"):
        read_case(case)


def test_case_without_levels(case, tmp_path, capsys):
    (case / "points.json").write_text("{}")
    for f in (case / "models").iterdir():
        f.unlink()
    code, err = run(case, tmp_path, capsys)
    assert code == 2 and "no levels" in err
