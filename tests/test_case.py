"""Reading cases: image formats, spacing from DICOM, LPS models, levels and references."""
import json
import shutil

import cv2
import numpy as np
import pytest

from spinereport.case import CaseError, read_case, read_image
from synthetic import write_case


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root, truth, _ = write_case(tmp_path_factory.mktemp("c") / "base", levels=("L4", "L5"), seed=7)
    return root


@pytest.fixture
def case(tmp_path, base):
    shutil.copytree(base, tmp_path / "case")
    return tmp_path / "case"


def test_reads_levels_points_truth(case):
    c = read_case(case)
    assert c.name == "base" and c.modality == "eos"   # case.toml name, not the directory
    assert c.levels == ["L4", "L5"] and c.fittable == ["L4", "L5"]
    assert c.points["L4"]["frontal"].contour.shape == (24, 2)
    assert set(c.truth) == {"L4", "L5"}
    assert c.references == {"cervical": "C7", "thoracic": "T12", "lumbar": "L5"}
    assert c.eos["frontal_center_column"] == pytest.approx((400 - 1) / 2)


def test_16_bit_png_and_tiff(case):
    img = (np.arange(640 * 400, dtype=np.uint32).reshape(640, 400) % 65535).astype(np.uint16)
    cv2.imwrite(str(case / "frontal.png"), img)
    cv2.imwrite(str(case / "lateral.tiff"), img)
    text = (case / "case.toml").read_text().replace('lateral = "lateral.png"', 'lateral = "lateral.tiff"')
    (case / "case.toml").write_text(text)
    c = read_case(case)
    assert c.images["frontal"].dtype == np.float32 and c.images["frontal"].max() == img.max()
    np.testing.assert_array_equal(c.images["lateral"], img.astype(np.float32))


def _write_dicom(path, img, spacing, tag="PixelSpacing"):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, SecondaryCaptureImageStorage, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = SecondaryCaptureImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "DX"
    ds.Rows, ds.Columns = img.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    setattr(ds, tag, [str(spacing[0]), str(spacing[1])])
    ds.PixelData = img.astype(np.uint16).tobytes()
    ds.save_as(str(path), enforce_file_format=True)


@pytest.mark.parametrize("tag", ["PixelSpacing", "ImagerPixelSpacing"])
def test_dicom_spacing_from_the_header(case, tag):
    img = np.random.default_rng(0).integers(0, 4000, (640, 400)).astype(np.uint16)
    for v in ("frontal", "lateral"):
        _write_dicom(case / f"{v}.dcm", img, (0.5, 0.5), tag)
    text = (case / "case.toml").read_text().replace(".png", ".dcm").replace("pixel_spacing_mm = [0.5, 0.5]", "")
    (case / "case.toml").write_text(text)
    c = read_case(case)
    assert c.spacing_mm == (0.5, 0.5)
    np.testing.assert_array_equal(c.images["frontal"], img.astype(np.float32))
    im, sp = read_image(case / "frontal.dcm")
    assert sp == (0.5, 0.5)


def test_case_toml_spacing_wins_over_dicom(case):
    img = np.zeros((640, 400), np.uint16)
    for v in ("frontal", "lateral"):
        _write_dicom(case / f"{v}.dcm", img, (0.3, 0.3))
    text = (case / "case.toml").read_text().replace(".png", ".dcm")
    (case / "case.toml").write_text(text)
    assert read_case(case).spacing_mm == (0.5, 0.5)


def test_lps_models_are_turned_to_ras(tmp_path):
    ras, _, _ = write_case(tmp_path / "ras", levels=("L4",), seed=9)
    lps, _, _ = write_case(tmp_path / "lps", levels=("L4",), seed=9, space="LPS")
    a, b = read_case(ras).models["L4"], read_case(lps).models["L4"]
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-4)      # same local coordinates
    np.testing.assert_allclose(a.frame_ct, b.frame_ct, atol=1e-9)       # frames in RAS


def test_missing_frames_are_computed(case):
    (case / "frames.json").unlink()
    (case / "truth.json").unlink()
    text = (case / "case.toml").read_text().replace('truth = "truth.json"', "")
    (case / "case.toml").write_text(text)
    c = read_case(case)
    assert c.frames_given == set()
    # the blob's body is centred on its frame origin in CT space within a few mm
    assert np.linalg.norm(c.models["L4"].frame_ct[:3, 3] - [0, -3, 200]) < 5


def test_levels_of_points_without_model(case):
    p = json.loads((case / "points.json").read_text())
    p["T12"] = p["L4"]
    (case / "points.json").write_text(json.dumps(p))
    c = read_case(case)
    assert "T12" in c.levels and "T12" not in c.fittable
    assert "no model" in c.level_problems["T12"]


def test_reference_override(case):
    with open(case / "case.toml", "a") as fh:
        fh.write('\n[reference]\nlumbar = "L4"\n')
    c = read_case(case)
    assert c.references["lumbar"] == "L4"


def test_bad_reference(case):
    with open(case / "case.toml", "a") as fh:
        fh.write('\n[reference]\nlumbar = "T3"\n')
    with pytest.raises(CaseError, match="reference.lumbar"):
        read_case(case)


def test_bad_frame_matrix_fails_only_that_level(case):
    f = json.loads((case / "frames.json").read_text())
    f["L4"][0][0] = 2.0
    (case / "frames.json").write_text(json.dumps(f))
    c = read_case(case)
    assert "frames.json: L4" in c.level_problems["L4"] and "rotation" in c.level_problems["L4"]
    assert "L5" in c.fittable


def _turned(F, deg=10.0):
    """A frame turned by ``deg`` about its X axis (an anatomical frame of that level)."""
    from scipy.spatial.transform import Rotation

    M = np.asarray(F, float).copy()
    M[:3, :3] = M[:3, :3] @ Rotation.from_euler("x", deg, degrees=True).as_matrix()
    return M


def test_anatomical_frames_are_read(case):
    f = json.loads((case / "frames.json").read_text())
    f["anatomical"] = {"L4": _turned(f["L4"]).tolist()}
    (case / "frames.json").write_text(json.dumps(f))
    c = read_case(case)
    assert set(c.anatomical) == {"L4"}
    np.testing.assert_allclose(c.anatomical["L4"], _turned(f["L4"]))
    assert c.levels == ["L4", "L5"] and c.frames_given == {"L4", "L5"}


def test_anatomical_frames_of_lps_models_are_turned_to_ras(tmp_path):
    ras, _, _ = write_case(tmp_path / "ras", levels=("L4",), seed=9)
    lps, _, _ = write_case(tmp_path / "lps", levels=("L4",), seed=9, space="LPS")
    for root in (ras, lps):
        f = json.loads((root / "frames.json").read_text())
        f["anatomical"] = {"L4": _turned(f["L4"]).tolist()}
        (root / "frames.json").write_text(json.dumps(f))
    np.testing.assert_allclose(read_case(ras).anatomical["L4"], read_case(lps).anatomical["L4"], atol=1e-9)


@pytest.mark.parametrize("value, words", [
    ([1, 2], "anatomical.*object"),
    ({"L9": np.eye(4).tolist()}, "'L9' is not a level"),
    ({"L4": [[1, 0, 0], [0, 1, 0]]}, "anatomical.L4.*4x4"),
    ({"L4": (2 * np.eye(4)).tolist()}, "anatomical.L4"),
    ({"L4": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()}, "anatomical.L4.*rotation"),
])
def test_bad_anatomical_frames_are_refused(case, value, words):
    f = json.loads((case / "frames.json").read_text())
    f["anatomical"] = value
    (case / "frames.json").write_text(json.dumps(f))
    with pytest.raises(CaseError, match=words):
        read_case(case)


def test_frames_beside_the_models_serve_a_case_without_frames(case):
    """A models directory as ``spinereport models`` writes it (frames.json inside)."""
    f = json.loads((case / "frames.json").read_text())
    f["anatomical"] = {"L5": _turned(f["L5"]).tolist()}
    (case / "models" / "frames.json").write_text(json.dumps(f))
    (case / "frames.json").unlink()
    c = read_case(case)
    assert c.frames_given == {"L4", "L5"} and set(c.anatomical) == {"L5"}
