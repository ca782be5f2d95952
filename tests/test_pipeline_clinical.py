"""results.json's uncertainty and clinical extensions, end to end on small synthetic cases."""
import json

import numpy as np
import pytest

from spinereport.case import CaseError, read_case
from spinereport.pipeline import RunOptions, run_to_dir
from synthetic import write_case


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("clin")
    case_dir, truth, _ = write_case(root / "syn", levels=("L3", "L4", "L5"), seed=8, contour_noise_px=0.5)
    out = root / "out"
    code = run_to_dir(case_dir, out, options=RunOptions(report=False))
    return case_dir, truth, json.loads((out / "results.json").read_text()), code


def test_pose_and_relative_sds(run):
    _, _, res, code = run
    assert code == 0
    for lv in ("L3", "L4", "L5"):
        r = res["levels"][lv]
        assert len(r["pose_sd"]) == 6 and all(s > 0 for s in r["pose_sd"])
        cov = np.array(r["uncertainty"]["pose_covariance"])
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), r["pose_sd"], rtol=1e-9)
        assert r["uncertainty"]["points"]["picked"] == 48
        # the synthetic case's frames.json has no "anatomical": the axes come from the shape
        assert r["anatomical_frame_source"] == "computed"
        A = np.array(r["anatomical_frame"])
        np.testing.assert_allclose(A[:3, :3] @ A[:3, :3].T, np.eye(3), atol=1e-9)
    rel = res["relative"]["L3"]
    assert len(rel["rotation_sd_deg"]) == 3 and len(rel["translation_sd_mm"]) == 3
    # the reference's uncertainty is in the relative pose's: its SD exceeds the level's own turn
    assert rel["rotation_sd_deg"][0] > res["levels"]["L3"]["pose_sd"][0]


def test_clinical_block(run):
    _, _, res, _ = run
    c = res["clinical"]
    for k in ("cobb", "kyphosis_T4_T12", "kyphosis_T1_T12", "lordosis_L1_L5", "apical_axial_rotation",
              "plane_of_maximum_curvature", "levels", "intervertebral", "supine", "change", "truth", "errors",
              "patient_world"):
        assert k in c, k
    assert set(c["cobb"]) >= {"deg", "sd", "upper", "lower", "apex", "side", "curves"}
    assert c["kyphosis_T4_T12"] == {"deg": None, "sd": None}
    assert set(c["levels"]) == {"L3", "L4", "L5"} and set(c["intervertebral"]) == {"L3", "L4"}
    assert c["intervertebral"]["L3"]["lower"] == "L4"
    assert c["levels"]["L4"]["axial"]["sd"] > 0
    assert set(c["change"]) == {"L3", "L4"} and c["change"]["L3"]["reference"] == "L5"
    assert c["supine"]["levels"]["L3"]["coronal"]["sd"] is None        # the CT's frames have no SD
    assert abs(c["errors"]["cobb"]) < 2.0


def test_same_ct_false_leaves_out_the_supine_spine(tmp_path):
    case_dir, _, _ = write_case(tmp_path / "syn", levels=("L4", "L5"), seed=3, contour_noise_px=0.5)
    toml = (case_dir / "case.toml").read_text().replace('[models]\n', '[models]\nsame_ct = false\n')
    (case_dir / "case.toml").write_text(toml)
    assert read_case(case_dir).same_ct is False
    run_to_dir(case_dir, tmp_path / "out", options=RunOptions(report=False, image_contours=False))
    c = json.loads((tmp_path / "out" / "results.json").read_text())["clinical"]
    assert c["supine"] is None and c["change"] == {}


@pytest.mark.parametrize("value", ['"no"', "0", "1"])
def test_same_ct_must_be_a_boolean(tmp_path, value):
    case_dir, _, _ = write_case(tmp_path / "syn", levels=("L5",), seed=3)
    toml = (case_dir / "case.toml").read_text().replace('[models]\n', f'[models]\nsame_ct = {value}\n')
    (case_dir / "case.toml").write_text(toml)
    with pytest.raises(CaseError, match="models.same_ct"):
        read_case(case_dir)
