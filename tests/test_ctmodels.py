"""``spinereport models``: CT + labels -> per-level STL models and frames.json."""
import argparse
import json

import nibabel as nib
import numpy as np
import pytest

from spinereport import ctmodels
from spinereport.models import load_mesh
from spinereport.sim.anatomy import procedural_vertebra
from spinereport.sim.volume import vertebra_subvolume

SPACING = np.array([0.8, 0.8, 1.0])
ORIGIN = np.array([-34.0, -95.0, -40.0])
SHAPE = (85, 130, 80)
CENTRES = {"T11": np.array([0.0, -20.0, 14.0]), "T12": np.array([1.0, -21.0, -13.5])}


@pytest.fixture(scope="module")
def ct(tmp_path_factory):
    root = tmp_path_factory.mktemp("ct")
    hu = np.full(SHAPE, 40.0, np.float32)
    lab = np.zeros(SHAPE, np.uint8)
    for lv, c in CENTRES.items():
        v = procedural_vertebra(lv)
        sv = vertebra_subvolume(lv, v.vertices + c, v.faces, spacing=SPACING, origin=ORIGIN)
        lo = np.round((sv.affine[:3, 3] - ORIGIN) / SPACING).astype(int)
        sl = tuple(slice(a, a + n) for a, n in zip(lo, sv.hu.shape))
        hu[sl] = np.maximum(hu[sl], sv.hu)
        lab[sl][sv.hu > 150.0] = ctmodels.TOTALSEGMENTATOR_V2_INV[lv]
    A = np.eye(4)
    A[:3, :3] = np.diag(SPACING)
    A[:3, 3] = ORIGIN
    nib.save(nib.Nifti1Image(hu, A), root / "ct.nii.gz")
    nib.save(nib.Nifti1Image(lab, A), root / "labels.nii.gz")
    masks = root / "masks"
    masks.mkdir()
    for lv in CENTRES:
        nib.save(nib.Nifti1Image((lab == ctmodels.TOTALSEGMENTATOR_V2_INV[lv]).astype(np.uint8), A),
                 masks / f"vertebrae_{lv}.nii.gz")
    return root, hu, A


def _check(built, out):
    assert list(built) == ["T11", "T12"]
    frames = json.loads((out / "frames.json").read_text())
    assert set(frames) == {"T11", "T12"}
    for lv, b in built.items():
        V, F = load_mesh(out / f"{lv}.stl")          # closed and readable
        assert len(F) == b.n_faces
        Fr = np.asarray(frames[lv])
        assert np.allclose(Fr[:3, :3], np.eye(3))
        # origin at the body centroid (the procedural origin), within body_frame's accuracy
        assert np.linalg.norm(Fr[:3, 3] - CENTRES[lv]) < 1.5


def test_multilabel_nifti(ct, tmp_path):
    root, _, _ = ct
    built = ctmodels.build_models(root / "ct.nii.gz", root / "labels.nii.gz", tmp_path / "m")
    _check(built, tmp_path / "m")


def test_mask_directory_and_cli(ct, tmp_path):
    root, _, _ = ct
    ap = argparse.ArgumentParser()
    ctmodels.add_arguments(ap)
    args = ap.parse_args([str(root / "ct.nii.gz"), str(root / "masks"), "--out", str(tmp_path / "m")])
    assert ctmodels.run(args) == 0
    frames = json.loads((tmp_path / "m" / "frames.json").read_text())
    assert set(frames) == {"T11", "T12"}


def test_dicom_series_is_lps(ct, tmp_path):
    import pydicom
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    root, hu, A = ct
    d = tmp_path / "dcm"
    d.mkdir()
    nx, ny, nz = hu.shape
    # DICOM column index runs along LPS +x (RAS -x), row index along LPS +y (RAS -y)
    x_max = ORIGIN[0] + (nx - 1) * SPACING[0]
    y_max = ORIGIN[1] + (ny - 1) * SPACING[1]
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
        ds.ImagePositionPatient = [-x_max, -y_max, ORIGIN[2] + k * SPACING[2]]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.PixelSpacing = [SPACING[1], SPACING[0]]
        ds.SliceThickness = SPACING[2]
        ds.Rows, ds.Columns = ny, nx
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleIntercept, ds.RescaleSlope = 0, 1
        img = hu[::-1, ::-1, k].T                      # (rows = LPS y, columns = LPS x)
        ds.PixelData = np.ascontiguousarray(np.rint(img).astype(np.int16)).tobytes()
        ds.save_as(d / f"{nz - k:04d}.dcm", enforce_file_format=True)
    vol, Ad = ctmodels.read_ct(d)
    assert vol.shape == hu.shape
    # the same voxel lands at the same RAS point
    p_nii = A @ [10, 20, 30, 1]
    idx = np.linalg.solve(Ad, p_nii)
    assert np.allclose(idx[:3], np.round(idx[:3]), atol=1e-6)
    assert vol[tuple(np.round(idx[:3]).astype(int))] == pytest.approx(np.rint(hu[10, 20, 30]))


def test_bad_inputs(ct, tmp_path):
    root, _, _ = ct
    with pytest.raises(ValueError):
        ctmodels.build_models(root / "missing.nii.gz", root / "labels.nii.gz", tmp_path / "m")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError):
        ctmodels.build_models(root / "ct.nii.gz", empty, tmp_path / "m")
