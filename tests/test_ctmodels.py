"""``spinereport models``: CT + labels -> per-level STL models, frames.json, models.json."""
import argparse
import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import trimesh

from spinereport import ctmodels
from spinereport.axes import axis_angles_deg
from spinereport.case import read_case
from spinereport.models import body_part, load_mesh
from spinereport.sim.anatomy import procedural_vertebra, rib_capsules
from spinereport.sim.spine import STANDING, spine_poses
from spinereport.sim.volume import BONE_DENSITIES, CT_PROTOCOLS, clinical_ct

REAL = Path(__file__).resolve().parent / "data" / "real-ct-t12"
LEVELS = ("T11", "T12")


def _surface_distance(V, Vt, Ft):
    """Signed distance (mm, + outside) of points to a true surface, from a dense sample."""
    from scipy.spatial import cKDTree

    m = trimesh.Trimesh(Vt, Ft, process=False)
    pts, fi = trimesh.sample.sample_surface(m, 200000, seed=0)
    d, i = cKDTree(pts).query(V)
    return np.where(d < 1.0, ((V - pts[i]) * m.face_normals[fi][i]).sum(1), d)


@pytest.fixture(scope="module")
def ct(tmp_path_factory):
    """A simulated clinical CT (1.5 mm, osteoporotic bone) of T11-T12 with rib heads, its
    multilabel map and a mask directory; and the true surfaces and anatomical poses."""
    root = tmp_path_factory.mktemp("ct")
    verts = {lv: procedural_vertebra(lv) for lv in LEVELS}
    S = spine_poses(verts, STANDING)
    true, ribs = {}, {}
    for lv in LEVELS:
        R, t = S[lv][:3, :3], S[lv][:3, 3]
        true[lv] = (verts[lv].vertices @ R.T + t, verts[lv].faces)
        ribs[lv] = [(R @ a + t, R @ b + t, r) for a, b, r in rib_capsules(lv)]
    c = clinical_ct(true, protocol=CT_PROTOCOLS["iso-1.5"], density=BONE_DENSITIES["osteoporotic"],
                    rng=np.random.default_rng(4), ribs=ribs, fine_mm=0.5,
                    label_values={lv: ctmodels.TOTALSEGMENTATOR_V2_INV[lv] for lv in LEVELS})
    nib.save(nib.Nifti1Image(np.rint(c.hu).astype(np.int16), c.affine), root / "ct.nii.gz")
    nib.save(nib.Nifti1Image(c.labels, c.affine), root / "labels.nii.gz")
    masks = root / "masks"
    masks.mkdir()
    for lv in LEVELS:
        nib.save(nib.Nifti1Image((c.labels == ctmodels.TOTALSEGMENTATOR_V2_INV[lv]).astype(np.uint8), c.affine),
                 masks / f"vertebrae_{lv}.nii.gz")
    nib.save(nib.Nifti1Image(np.isin(c.labels, [103, 115]).astype(np.uint8), c.affine),
             masks / "rib_left_12.nii.gz")
    return root, c, true, S


@pytest.fixture(scope="module")
def built(ct, tmp_path_factory):
    root, *_ = ct
    out = tmp_path_factory.mktemp("models")
    return ctmodels.build_models(root / "ct.nii.gz", root / "labels.nii.gz", out), out


def test_models_are_one_closed_piece_near_the_true_surface(ct, built):
    _, c, true, S = ct
    models, out = built
    assert list(models) == list(LEVELS)
    frames = json.loads((out / "frames.json").read_text())
    assert set(frames) == set(LEVELS) | {"anatomical"}
    for lv, b in models.items():
        assert b.status == "ok", b.reason
        V, F = load_mesh(out / f"{lv}.stl")              # closed and readable
        mesh = trimesh.Trimesh(V, F)
        assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
        assert len(F) == b.n_faces <= 40000
        d = _surface_distance(V, *true[lv])
        assert np.median(np.abs(d)) < 0.3, lv
        # frames: RAS-aligned at the body centroid, anatomical axes of the vertebra itself
        Fr = np.asarray(frames[lv])
        assert np.allclose(Fr[:3, :3], np.eye(3))
        assert np.linalg.norm(Fr[:3, 3] - S[lv][:3, 3]) < 1.0
        Fa = np.asarray(frames["anatomical"][lv])
        assert axis_angles_deg(Fa[:3, :3], S[lv][:3, :3]).max() < 2.0
        assert np.allclose(Fa[:3, 3], Fr[:3, 3])


def test_models_json_holds_the_checks(built):
    models, out = built
    doc = json.loads((out / "models.json").read_text())
    assert doc["format"] == ctmodels.MODELS_FORMAT
    assert doc["options"]["surface"] == "auto"
    for lv in LEVELS:
        e = doc["levels"][lv]
        assert e["status"] == "ok" and e["file"] == f"{lv}.stl"
        ch = e["checks"]
        assert ch["model_pieces"] == 1 and ch["touches_border"] == []
        assert 0.8 < ch["volume_ratio"] < 1.05
        assert set(ch["axes_quality"]) == {"z_wedge_deg", "z_spread_deg", "x_symmetry_mm", "x_tilt_deg",
                                           "y_body_deg", "z_source", "z_ct_contrast_hu", "z_ct_rms_hu",
                                           "z_ct_turn_deg"}
        assert ch["axes_quality"]["z_ct_rms_hu"] is None           # not fitted on 1.5 mm voxels
        assert ch["axes_quality"]["z_source"].startswith("surface: the slices (1.50 mm) are not thicker")
        assert ch["label_pieces"] == 1 + ch["dropped_pieces"]


def test_mask_directory_cli_levels_and_progress(ct, tmp_path, capsys):
    root, *_ = ct
    ap = argparse.ArgumentParser()
    ctmodels.add_arguments(ap)
    args = ap.parse_args([str(root / "ct.nii.gz"), str(root / "masks"), "--out", str(tmp_path / "m"),
                          "--levels", "T12", "--surface", "label"])
    assert ctmodels.run(args) == 0
    err = capsys.readouterr().err
    assert "[1/1] T12:" in err
    frames = json.loads((tmp_path / "m" / "frames.json").read_text())
    assert set(frames) == {"T12", "anatomical"}
    assert json.loads((tmp_path / "m" / "models.json").read_text())["options"]["surface"] == "label"
    # the ribs' masks beside the vertebrae are other structures
    img = nib.load(root / "ct.nii.gz")
    seg = ctmodels.read_segmentation(root / "masks", img.shape, img.affine)
    assert seg.others.any() and not (seg.others & seg.vertebrae["T12"]).any()


def test_a_cut_level_warns_in_models_and_in_the_run(ct, tmp_path):
    """A CT cropped through T12: its label touches the border; models.json and a case
    reading that models directory both say so."""
    root, c, *_ = ct
    # cut the CT just below T11's lowest point, through T12
    k = int(np.argwhere(c.labels == ctmodels.TOTALSEGMENTATOR_V2_INV["T11"])[:, 2].min()) - 1
    A = c.affine.copy()
    hu, lab = c.hu[:, :, k:], c.labels[:, :, k:]
    A[:3, 3] = c.affine[:3, :3] @ [0, 0, k] + c.affine[:3, 3]
    nib.save(nib.Nifti1Image(np.rint(hu).astype(np.int16), A), tmp_path / "ct.nii.gz")
    nib.save(nib.Nifti1Image(lab, A), tmp_path / "labels.nii.gz")
    case = tmp_path / "case"
    models = ctmodels.build_models(tmp_path / "ct.nii.gz", tmp_path / "labels.nii.gz", case / "models",
                                   options=ctmodels.ModelsOptions(levels=("T12",)))
    assert models["T12"].checks.touches_border == ["inferior"]
    assert any("field of view" in w for w in models["T12"].warnings)
    assert ctmodels.border_sides(lab == ctmodels.TOTALSEGMENTATOR_V2_INV["T11"], A) == []
    _write_case(case, ["T12"])
    cs = read_case(case)
    assert any(w.startswith("T12:") and "field of view" in w for w in cs.warnings)
    assert set(cs.anatomical) == {"T12"}
    assert cs.frames_given == {"T12"}                      # models/frames.json, as written
    assert np.allclose(cs.models["T12"].frame_ct, models["T12"].frame)


def test_a_failed_level_does_not_stop_the_others(ct, tmp_path, capsys):
    """T12's label with a large separate piece: T12 fails (exit 1, models.json, stderr, no
    STL, a stale one removed), T11 is written; a case reading the directory reports why."""
    root, c, *_ = ct
    lab = c.labels.copy()
    t12 = ctmodels.TOTALSEGMENTATOR_V2_INV["T12"]
    lo = np.argwhere(lab == t12).min(0)
    lab[lo[0] - 12:lo[0] - 2, lo[1]:lo[1] + 10, lo[2]:lo[2] + 10][lab[lo[0] - 12:lo[0] - 2, lo[1]:lo[1] + 10,
                                                                      lo[2]:lo[2] + 10] == 0] = t12
    nib.save(nib.Nifti1Image(lab, c.affine), tmp_path / "labels.nii.gz")
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "T12.stl").write_text("stale")
    ap = argparse.ArgumentParser()
    ctmodels.add_arguments(ap)
    args = ap.parse_args([str(root / "ct.nii.gz"), str(tmp_path / "labels.nii.gz"), "--out", str(tmp_path / "m"),
                          "--quiet"])
    assert ctmodels.run(args) == 1
    err = capsys.readouterr().err
    assert "T12 failed" in err and "separate piece" in err
    doc = json.loads((tmp_path / "m" / "models.json").read_text())
    assert doc["levels"]["T12"]["status"] == "failed" and doc["levels"]["T12"]["file"] is None
    assert doc["levels"]["T11"]["status"] == "ok"
    assert not (tmp_path / "m" / "T12.stl").exists()           # the stale model is gone
    assert (tmp_path / "m" / "T11.stl").exists()
    _write_case(tmp_path, ["T11", "T12"], models_dir=tmp_path / "m")
    cs = read_case(tmp_path)
    assert "separate piece" in cs.level_problems["T12"]
    assert "T11" in cs.models and "T11" not in cs.level_problems


def test_merged_vertebrae_fail(ct):
    _, c, *_ = ct
    both = np.isin(c.labels, [ctmodels.TOTALSEGMENTATOR_V2_INV[lv] for lv in LEVELS])
    r = ctmodels.build_level(c.hu, c.affine, both, "T12", others=(c.labels > 0) & ~both)
    assert r.status == "failed" and "two vertebrae merged" in r.reason, r.reason


def test_another_bone_in_the_label_fails(ct):
    """T12's label holding a long bone joined to it (a rib shaft, 150 mm, as dense in the
    CT as a rib): the level fails."""
    _, c, _, S = ct
    pad = ((80, 0), (0, 0), (0, 0))                   # room for the rib: 120 mm more on the right
    hu = np.pad(c.hu, pad, constant_values=40.0)
    labels = np.pad(c.labels, pad)
    A = c.affine.copy()
    A[:3, 3] -= 80 * A[:3, 0]
    t12 = ctmodels.TOTALSEGMENTATOR_V2_INV["T12"]
    R, t = S["T12"][:3, :3], S["T12"][:3, 3]
    P = (np.indices(labels.shape).reshape(3, -1).T @ A[:3, :3].T + A[:3, 3]).reshape(labels.shape + (3,))

    def capsule(a, b, r):
        a, b = R @ np.asarray(a, float) + t, R @ np.asarray(b, float) + t
        u = np.clip((P - a) @ (b - a) / max((b - a) @ (b - a), 1e-9), 0, 1)
        return np.linalg.norm(P - (a + u[..., None] * (b - a)), axis=-1) < r

    lab = labels.copy()
    rib = capsule([-12.0, -10.0, 6.0], [-170.0, -10.0, 6.0], 4.0) & (lab == 0)
    lab[rib] = t12
    hu[rib] = 400.0
    r = ctmodels.build_level(hu, A, lab == t12, "T12", others=(lab > 0) & (lab != t12))
    assert r.status == "failed" and "reaches" in r.reason and "another bone" in r.reason, r.reason
    assert r.vertices is None


def test_real_ct_t12(tmp_path):
    """A real T12 (1.5 mm) with TotalSegmentator's label: most of its cancellous bone lies
    below 226 HU. The model is one solid a little inside the label (which lies outside the
    bone's edge), its body centre in the body, in front of the label's centroid; the label
    is cut by the field of view."""
    models = ctmodels.build_models(REAL / "ct.nii.gz", REAL, tmp_path)
    b = models["T12"]
    assert b.status == "ok", b.reason
    mesh = trimesh.Trimesh(b.vertices, b.faces)
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    assert 0.8 <= b.checks.volume_ratio <= 1.0
    assert b.checks.touches_border == ["posterior", "inferior"]
    img = nib.load(REAL / "vertebrae_T12.nii.gz")
    label = np.asarray(img.dataobj) > 0
    centroid = img.affine[:3, :3] @ np.argwhere(label).mean(0) + img.affine[:3, 3]
    centre = b.frame[:3, 3]
    assert centre[1] - centroid[1] > 5.0                   # RAS +Y: in front
    assert (centre - centroid) @ b.anatomical[:3, 1] > 5.0
    body = body_part(b.vertices, b.faces)
    k = np.rint(np.linalg.solve(body.index_to_model, np.r_[centre, 1.0])[:3]).astype(int)
    assert body.part[tuple(k)]
    assert np.isfinite(b.anatomical).all() and b.anatomical[2, 2] > 0.9
    thr = ctmodels.build_level(*ctmodels.read_ct(REAL / "ct.nii.gz"), label, "T12",
                               options=ctmodels.ModelsOptions(surface="threshold"))
    assert thr.checks.volume_ratio < 0.5                   # what the threshold alone gives


def test_dicom_series_is_lps(ct, tmp_path):
    import pydicom  # noqa: F401
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    _, c, *_ = ct
    hu, A = np.rint(c.hu[:60, :50, :20]), c.affine
    spacing, origin = np.diag(A)[:3], A[:3, 3]
    d = tmp_path / "dcm"
    d.mkdir()
    nx, ny, nz = hu.shape
    # DICOM column index runs along LPS +x (RAS -x), row index along LPS +y (RAS -y)
    x_max = origin[0] + (nx - 1) * spacing[0]
    y_max = origin[1] + (ny - 1) * spacing[1]
    series = generate_uid()
    for k in range(nz):
        ds = Dataset()
        ds.file_meta = FileMetaDataset()
        ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
        ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
        ds.SeriesInstanceUID = series
        ds.Modality = "CT"
        ds.ImagePositionPatient = [-x_max, -y_max, origin[2] + k * spacing[2]]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.PixelSpacing = [spacing[1], spacing[0]]
        ds.SliceThickness = spacing[2]
        ds.Rows, ds.Columns = ny, nx
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleIntercept, ds.RescaleSlope = 0, 1
        img = hu[::-1, ::-1, k].T                      # (rows = LPS y, columns = LPS x)
        ds.PixelData = np.ascontiguousarray(img.astype(np.int16)).tobytes()
        ds.save_as(d / f"{nz - k:04d}.dcm", enforce_file_format=True)
    vol, Ad = ctmodels.read_ct(d)
    assert vol.shape == hu.shape
    # the same voxel lands at the same RAS point
    p = A @ [10, 20, 5, 1]
    idx = np.linalg.solve(Ad, p)
    assert np.allclose(idx[:3], np.round(idx[:3]), atol=1e-6)
    assert vol[tuple(np.round(idx[:3]).astype(int))] == pytest.approx(hu[10, 20, 5])


def test_unusable_input_exits_2_with_one_line(ct, tmp_path, capsys):
    root, *_ = ct
    ap = argparse.ArgumentParser()
    ctmodels.add_arguments(ap)
    empty = tmp_path / "empty"
    empty.mkdir()
    for argv in ([str(root / "missing.nii.gz"), str(root / "labels.nii.gz")],
                 [str(root / "ct.nii.gz"), str(empty)],
                 [str(root / "ct.nii.gz"), str(root / "labels.nii.gz"), "--levels", "L9"],
                 [str(root / "ct.nii.gz"), str(root / "labels.nii.gz"), "--levels", "L4"]):
        args = ap.parse_args(argv + ["--out", str(tmp_path / "m"), "--quiet"])
        assert ctmodels.run(args) == 2
        err = capsys.readouterr().err
        assert err.startswith("spinereport models: ") and err.count("\n") == 1, err
    with pytest.raises(ValueError, match="surface"):
        ctmodels.ModelsOptions(surface="otsu")


def _write_case(root: Path, levels, *, models_dir=None):
    """A minimal EOS case around a models directory (images and picks are placeholders)."""
    import cv2

    root.mkdir(exist_ok=True)
    img = np.zeros((50, 40), np.uint16)
    for v in ("frontal", "lateral"):
        cv2.imwrite(str(root / f"{v}.png"), img)
    pts = {lv: {v: {"center": [20, 25], "contour": [[10 + i, 10] for i in range(6)]}
                for v in ("frontal", "lateral")} for lv in levels}
    (root / "points.json").write_text(json.dumps(pts))
    mdir = "models" if models_dir is None else str(Path(models_dir).relative_to(root))
    (root / "case.toml").write_text(
        'modality = "eos"\n[images]\nfrontal = "frontal.png"\nlateral = "lateral.png"\n'
        f'pixel_spacing_mm = [1.0, 1.0]\n[models]\ndir = "{mdir}"\n'
        "[eos]\nsource_to_detector_mm = 1300.0\nsource_to_isocenter_mm = 987.0\n")
