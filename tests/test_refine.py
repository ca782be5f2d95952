"""The image-refinement stage (spinereport.refine) end to end: contour levels refined by
the intensity match, centre-only levels, undecidable levels, and the case's CT."""
import json
import shutil

import nibabel as nib
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinereport.case import CaseError, read_case
from spinereport.calibration import build_cameras
from spinereport.pipeline import RunOptions, run_case, run_to_dir
from spinereport.refine import HELD_SD_DEG, IntensityStage, MatchOptions, StageContext


def _copy(src, dst, *, ct=False):
    shutil.copytree(src, dst, symlinks=True)
    if ct:
        p = dst / "case.toml"
        p.write_text(p.read_text() + '\n[ct]\nvolume = "ct/ct.nii.gz"\nlabels = "ct/labels.nii.gz"\n')
    return dst


def _keep_levels(case_dir, levels):
    """Cut a copied case down to ``levels`` (a faster case)."""
    for name in ("points.json", "truth.json", "frames.json"):
        p = case_dir / name
        d = json.loads(p.read_text())
        p.write_text(json.dumps({k: v for k, v in d.items() if k in levels}))
    for f in (case_dir / "models").iterdir():
        if f.stem not in levels:
            f.unlink()


def test_a_case_of_centres_only_is_fitted_from_the_images(lumbar_eos_dir, tmp_path):
    case_dir = _copy(lumbar_eos_dir, tmp_path / "centres")
    pts = json.loads((case_dir / "points.json").read_text())
    for lv in pts:
        for v in pts[lv].values():
            v["contour"] = []
    # one view of one level keeps three points: they join its cost, and give a D_mean
    pts["L4"]["frontal"]["contour"] = json.loads((lumbar_eos_dir / "points.json").read_text())["L4"]["frontal"]["contour"][:3]
    pts["L4"]["lateral"]["contour"] = json.loads((lumbar_eos_dir / "points.json").read_text())["L4"]["lateral"]["contour"][:2]
    (case_dir / "points.json").write_text(json.dumps(pts))
    case = read_case(case_dir)
    assert case.centre_only == {"L2", "L3", "L4", "L5"} and not case.level_problems
    out = tmp_path / "out"
    assert run_to_dir(case_dir, out, options=RunOptions(report=False, image_method="intensity")) == 0
    data = json.loads((out / "results.json").read_text())
    for lv, r in data["levels"].items():
        assert r["status"] == "ok" and r["fit_mode"] == "centre-only" and r["image_method"] == "intensity"
        m = r["image_match"]
        assert m["refined"] and m["source"] == "mesh" and m["similarity"] > 0.4
        assert len(m["sd"]["rotation_deg"]) == 3 and m["centre_offset_mm"] < 4.0
        assert (r["d_mean_mm"] is None) == (lv != "L4")
        # the match's own curvature gives the pose its covariance, and the clinical
        # parameters their SDs
        assert all(s is not None and 0 < s < 5 for s in r["pose_sd"]), (lv, r["pose_sd"])
        assert data["clinical"]["levels"][lv]["axial"]["sd"] > 0
    for lv in data["levels"]:
        P, T = np.array(data["levels"][lv]["pose"]), case.truth[lv]
        rot = Rotation.from_matrix(P[:3, :3] @ T[:3, :3].T).as_rotvec(degrees=True)
        assert np.abs(rot).max() < 1.0 and np.abs(P[:3, 3] - T[:3, 3]).max() < 1.0, lv
    # the paper's method alone cannot fit them, and says why
    plain = run_case(case_dir, options=RunOptions(report=False, image_contours=False)).result
    assert all(r.status == "failed" and "centre" in r.reason and "--no-image-contours" in r.reason
               for r in plain.levels.values())


def test_a_level_the_images_cannot_decide_keeps_its_click_fit(lumbar_eos_dir, tmp_path):
    import cv2

    case_dir = _copy(lumbar_eos_dir, tmp_path / "blank")
    _keep_levels(case_dir, ("L3", "L4"))
    # a lateral radiograph of nothing but noise
    img = cv2.imread(str(lumbar_eos_dir / "lateral.png"), cv2.IMREAD_UNCHANGED)
    rng = np.random.default_rng(3)
    (case_dir / "lateral.png").unlink()
    cv2.imwrite(str(case_dir / "lateral.png"), rng.normal(30000, 800, img.shape).clip(0, 65535).astype(np.uint16))
    plain = run_case(case_dir, options=RunOptions(report=False, image_contours=False)).result
    res = run_case(case_dir, options=RunOptions(report=False, image_method="intensity")).result
    for lv, r in res.levels.items():
        m = r.image_match
        assert r.status == "ok" and not r.image_refined and not m.refined
        assert "not used" in m.note and "similarity" in m.note
        # the click fit, finished on the picked points alone: as the paper's method
        assert r.d_mean_mm <= plain.levels[lv].d_mean_mm + 0.005
        assert np.allclose(r.pose[:3, 3], plain.levels[lv].pose[:3, 3], atol=0.3)
    js = res.levels["L4"].to_json()
    assert js["image_match"]["refined"] is False and js["image_refined"] is False


def test_contour_levels_are_refined_and_stay_with_their_clicks(lumbar_eos_dir, tmp_path):
    res = run_case(lumbar_eos_dir, options=RunOptions(report=False, image_method="intensity")).result
    for lv, r in res.levels.items():
        m = r.image_match
        assert r.image_refined and r.image_method == "intensity" and m.refined, (lv, m.note)
        assert m.click_chi2_rise < m.click_chi2_limit and m.click_points == 40
        assert np.isfinite(r.d_mean_picked_fit_mm) and r.d_mean_mm < r.d_mean_picked_fit_mm + 0.3
        assert m.seconds < 10.0
        # its covariance: the picked points' and the match's curvature (no edge points)
        assert r.picked_pose is not None and not r.image_contour_px
        assert np.isfinite(r.uncertainty.cov).all() and (r.pose_sd > 0).all()


def test_the_case_ct_makes_the_drr(lumbar_eos_ct_dir, tmp_path):
    case_dir = _copy(lumbar_eos_ct_dir, tmp_path / "ct", ct=True)
    case = read_case(case_dir)
    assert sorted(case.ct) == ["L3", "L4", "L5"] and case.ct_files["labels"] == "ct/labels.nii.gz"
    res = run_case(case_dir, options=RunOptions(report=False, image_method="intensity",
                                                match=MatchOptions(ct_drr="ct"))).result
    truth_rel = {k: v for k, v in res.errors.items()}
    for lv, r in res.levels.items():
        assert r.image_match.source == "ct" and r.image_refined, (lv, r.image_match.note)
    for lv, e in truth_rel.items():
        assert np.abs(e[:3]).max() < 0.5 and np.abs(e[3:]).max() < 0.5, (lv, e)
    # by default each level is matched with both DRRs, and the one that matches better stands
    both = run_case(case_dir, options=RunOptions(report=False, image_method="intensity")).result
    for lv, r in both.levels.items():
        assert r.image_refined and r.image_match.source in ("ct", "mesh"), (lv, r.image_match.note)
    for lv, e in both.errors.items():
        assert np.abs(e[:3]).max() < 0.5 and np.abs(e[3:]).max() < 0.5, (lv, e)


def test_ct_input_is_checked(lumbar_eos_ct_dir, tmp_path):
    case_dir = _copy(lumbar_eos_ct_dir, tmp_path / "bad", ct=True)
    toml = (case_dir / "case.toml").read_text()
    (case_dir / "case.toml").write_text(toml.replace('volume = "ct/ct.nii.gz"', 'volume = "ct/nothere.nii.gz"'))
    with pytest.raises(CaseError, match="ct.volume: not found"):
        read_case(case_dir)
    (case_dir / "case.toml").write_text(toml.replace('labels = "ct/labels.nii.gz"\n', ""))
    with pytest.raises(CaseError, match="ct.labels: missing"):
        read_case(case_dir)
    (case_dir / "case.toml").write_text(toml + 'colour = "blue"\n'.replace("colour", "[ct]\ncolour")
                                        if False else toml.replace("[ct]\n", "[ct]\ncolour = 1\n"))
    with pytest.raises(CaseError, match="ct.colour"):
        read_case(case_dir)
    # a CT written in the other space (x and y flipped): no model lies on its label
    (case_dir / "case.toml").write_text(toml)
    for name in ("ct.nii.gz", "labels.nii.gz"):
        src = nib.load(str(lumbar_eos_ct_dir / "ct" / name))
        A = np.diag([-1.0, -1.0, 1.0, 1.0]) @ src.affine
        (case_dir / "ct" / name).unlink()
        nib.save(nib.Nifti1Image(np.asarray(src.dataobj), A), str(case_dir / "ct" / name))
    with pytest.raises(CaseError, match='not in one space; they would be if models.space were "LPS"'):
        read_case(case_dir)


def test_a_level_without_a_label_takes_its_mesh(lumbar_eos_ct_dir, tmp_path):
    case_dir = _copy(lumbar_eos_ct_dir, tmp_path / "nolabel", ct=True)
    lab = nib.load(str(lumbar_eos_ct_dir / "ct" / "labels.nii.gz"))
    a = np.asarray(lab.dataobj).copy()
    from spinereport.ctmodels import TOTALSEGMENTATOR_V2_INV

    a[a == TOTALSEGMENTATOR_V2_INV["L4"]] = 0
    (case_dir / "ct" / "labels.nii.gz").unlink()
    nib.save(nib.Nifti1Image(a, lab.affine), str(case_dir / "ct" / "labels.nii.gz"))
    case = read_case(case_dir)
    assert sorted(case.ct) == ["L3", "L5"]
    assert any("no label" in w and "L4" in w for w in case.warnings)


def test_the_report_marks_centre_only_and_unmatched_levels():
    from spinereport.report import _image_note
    from spinereport.results import ImageMatch, LevelResult

    c = LevelResult("T7", "ok", pose=np.eye(4), fit_mode="centre-only", image_refined=True,
                    image_method="intensity", image_match=ImageMatch(source="mesh", refined=True, similarity=0.71))
    assert _image_note(c).startswith("centre-only") and "0.71" in _image_note(c)
    r = LevelResult("T8", "ok", pose=np.eye(4), image_match=ImageMatch(
        source="ct", note="image match not used: the lateral radiograph does not show this vertebra clearly"))
    assert "not used" in _image_note(r)
    js = c.to_json()
    assert js["fit_mode"] == "centre-only" and js["image_match"]["source"] == "mesh"
    assert js["d_mean_mm"] is None


@pytest.mark.parametrize("setting, want", [("compare", ["mesh", "ct"]), ("ct", ["ct"]), ("mesh", ["mesh"])])
def test_which_drrs_a_level_is_matched_with(lumbar_eos_ct_dir, tmp_path, setting, want):
    case = read_case(_copy(lumbar_eos_ct_dir, tmp_path / "ct", ct=True))
    options = RunOptions(match=MatchOptions(ct_drr=setting))
    stage = IntensityStage(StageContext(case, build_cameras(case), options, lambda lv: options.fit,
                                        lambda msg: None, {}))
    assert stage.sources("L4") == want
    assert stage.volume("L4", want[-1])[1] == want[-1]
    # without the CT, the mesh alone
    case.ct.pop("L4")
    assert stage.sources("L4") == ["mesh"]


@pytest.fixture(scope="module")
def auto_fit(lumbar_eos_dir):
    """The simulated lumbar EOS case and its fit under ``auto`` with no reference matched:
    the edges' refits alone (every level's edges hold here)."""
    from spinereport.pipeline import fit_case

    case = read_case(lumbar_eos_dir)
    acq = build_cameras(case)
    return case, acq, fit_case(case, acq, options=RunOptions(report=False, image_match_references=False))


def test_edge_refined_levels_take_the_edge_stage_variance_factor(auto_fit):
    from spinereport.uncertainty import IMAGE_VARIANCE_FACTOR

    case, _, base = auto_fit
    factor = np.maximum(IMAGE_VARIANCE_FACTOR["edges", case.modality], 1.0)
    for lv, r in base.levels.items():
        assert r.image_method == "edges", lv
        np.testing.assert_allclose(r.uncertainty.image_scale, factor)
        np.testing.assert_allclose(r.pose_sd ** 2, np.diag(r.uncertainty.cov), rtol=1e-9)


def test_under_auto_the_references_alone_can_be_matched_after_their_edges(auto_fit):
    from spinereport.pipeline import fit_case

    case, acq, base = auto_fit
    res = fit_case(case, acq, options=RunOptions(report=False, image_match_references=True))
    refs = set(case.references.values()) & set(case.levels)
    assert refs == {"L5"}
    for lv, r in res.levels.items():
        assert r.status == "ok" and r.image_refined, (lv, r.reason)
        if lv in refs:
            assert r.image_method == "intensity" and r.image_match.refined, r.image_match.note
            # matched from where the edges left it, so not where they left it
            assert base.levels[lv].image_method == "edges"
            assert not np.allclose(r.pose, base.levels[lv].pose)
        else:
            assert r.image_method == "edges" and np.allclose(r.pose, base.levels[lv].pose), lv


def _world_turn_deg(P, Q):
    """The turn (deg) about the world axes from pose ``Q`` to pose ``P``, as a rotation vector."""
    return Rotation.from_matrix(P[:3, :3] @ Q[:3, :3].T).as_rotvec(degrees=True)


def test_a_matched_reference_keeps_the_edges_sagittal_tilt_and_its_uncertainty(auto_fit):
    from spinereport.pipeline import fit_case

    case, acq, base = auto_fit
    edges = base.levels["L5"]
    held = fit_case(case, acq, options=RunOptions(report=False)).levels["L5"]      # the default
    free = fit_case(case, acq, options=RunOptions(report=False, match=MatchOptions(reference_held_axes=()))
                    ).levels["L5"]
    assert held.image_method == free.image_method == "intensity"
    turn_held, turn_free = _world_turn_deg(held.pose, edges.pose), _world_turn_deg(free.pose, edges.pose)
    # held within the hold's SD, where the free match turns it further
    assert abs(turn_held[0]) < HELD_SD_DEG and abs(turn_free[0]) > 5 * abs(turn_held[0]), (turn_held, turn_free)
    assert np.abs(turn_held[1:]).max() > 5 * HELD_SD_DEG          # the other turns are the match's
    assert held.image_match.held_axes == ("x",) and free.image_match.held_axes == ()
    assert held.to_json()["image_match"]["held_axes"] == ["x"]
    # the held tilt's variance is the edges' fit's, scaled by the matched references' own
    # factor instead of the edges'; the free components' are the match's
    from spinereport.uncertainty import IMAGE_VARIANCE_FACTOR

    ref_f = np.maximum(IMAGE_VARIANCE_FACTOR["reference", case.modality], 1.0)
    edges_f = np.maximum(IMAGE_VARIANCE_FACTOR["edges", case.modality], 1.0)
    np.testing.assert_allclose(held.uncertainty.cov[0, 0], edges.uncertainty.cov[0, 0] * ref_f[0] / edges_f[0],
                               rtol=1e-9)
    np.testing.assert_allclose(held.uncertainty.image_scale, ref_f)
    assert not np.isclose(free.uncertainty.cov[0, 0], edges.uncertainty.cov[0, 0], rtol=1e-3)
    assert np.all(np.linalg.eigvalsh(held.uncertainty.cov) > 0)


def test_only_the_references_named_are_matched(auto_fit):
    from spinereport.pipeline import fit_case

    case, acq, base = auto_fit
    res = fit_case(case, acq, options=RunOptions(report=False, image_match_references=("T12", "L4")))
    for lv, r in res.levels.items():        # L5, the one reference here, is not named; L4 is no reference
        assert r.image_method == "edges" and np.allclose(r.pose, base.levels[lv].pose), lv


@pytest.mark.parametrize("spacing, thick", [([0.7, 0.7, 2.5], True), ([0.7, 0.7, 0.8], False)])
def test_models_from_a_thick_sliced_ct_are_matched_not_edge_refined(lumbar_eos_dir, tmp_path, spacing, thick):
    """Under ``auto``, the models.json of ``spinereport models`` saying the models come from
    2.5 mm slices sends every level to the intensity match, with the reason in each
    level's note; from 0.8 mm slices the edges refine as on any models."""
    from spinereport.uncertainty import IMAGE_VARIANCE_FACTOR, THICK_CT_MODELS_FACTOR

    d = _copy(lumbar_eos_dir, tmp_path / "case")
    _keep_levels(d, ["L3", "L4", "L5"])
    (d / "models" / "models.json").write_text(json.dumps(
        {"format": "spinereport-models/1", "ct_grid": {"shape": [200, 200, 80], "spacing_mm": spacing},
         "levels": {}}))
    case = read_case(d)
    assert case.models_ct_spacing_mm == tuple(spacing)
    res = run_case(d, options=RunOptions(report=False, image_match_references=False)).result
    for lv, r in res.levels.items():
        assert r.status == "ok" and r.image_refined, lv
        assert r.image_method == ("intensity" if thick else "edges"), lv
        assert ("not tried: the models come from a CT of 2.5 mm slices" in r.image_note) == thick, r.image_note
        # the thick slices' shape error widens the SDs by the models' own factor
        stage = np.maximum(IMAGE_VARIANCE_FACTOR[r.image_method, case.modality], 1.0)
        kind = "reference" if lv == "L5" else "clicks"                # L5: the lumbar reference
        models = np.maximum(THICK_CT_MODELS_FACTOR[case.modality, kind], 1.0) if thick else 1.0
        np.testing.assert_allclose(r.uncertainty.image_scale, stage * models)


def test_a_models_json_without_a_usable_ct_grid_is_ignored(lumbar_eos_dir, tmp_path):
    d = _copy(lumbar_eos_dir, tmp_path / "case")
    for grid in ({"spacing_mm": [0.7, 0.7]}, {"spacing_mm": [0.7, 0.7, -2.5]}, {"spacing_mm": "2.5"}, "x"):
        (d / "models" / "models.json").write_text(json.dumps(
            {"format": "spinereport-models/1", "ct_grid": grid, "levels": {}}))
        assert read_case(d).models_ct_spacing_mm is None, grid
