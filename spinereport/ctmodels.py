"""Vertebral models from a CT and a label map: ``spinereport models CT LABELS --out DIR``.

As in the paper: the bone is segmented by a threshold (default 226 HU, the usual "bone"
threshold of CT modelling software), restricted to each vertebra's label, its inner
cavities filled, and meshed by marching cubes; the surface is decimated to at most
``target_faces`` triangles and written as ``<LEVEL>.stl`` in CT space, RAS mm. Each
level's frame (local -> model, RAS) goes to ``frames.json``: axes parallel to the RAS
axes, origin at the vertebral-body centroid found by :func:`spinereport.models.body_frame`.

Inputs
------
CT
    A NIfTI volume (its affine gives RAS mm) or a directory of DICOM slices (patient
    coordinates are LPS; converted to RAS with ``diag(-1, -1, 1)``).
Labels
    Either a multilabel NIfTI on the CT's grid, read with :data:`TOTALSEGMENTATOR_V2`
    (TotalSegmentator v2 "total" task: vertebrae_S1 = 26, vertebrae_L5 = 27 ... L1 = 31,
    T12 = 32 ... T1 = 43, C7 = 44 ... C1 = 50), or a directory of one binary mask per
    level named ``vertebrae_<LEVEL>.nii.gz`` (or ``.nii``), as TotalSegmentator writes
    them without ``--ml``.

The simulator makes its models with :func:`surface_from_volume` too.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .levels import LEVELS, sort_levels
from .models import LPS_TO_RAS, MeshError, body_frame, mesh_edges

__all__ = ["TOTALSEGMENTATOR_V2", "TOTALSEGMENTATOR_V2_INV", "BONE_THRESHOLD_HU", "BuiltModel", "surface_from_volume",
           "read_ct", "read_labels", "build_models", "add_arguments", "run"]

#: TotalSegmentator v2 ("total" task) label value -> level.
TOTALSEGMENTATOR_V2: dict[int, str] = {
    **{27 + i: f"L{5 - i}" for i in range(5)},          # 27 L5 .. 31 L1
    **{32 + i: f"T{12 - i}" for i in range(12)},        # 32 T12 .. 43 T1
    **{44 + i: f"C{7 - i}" for i in range(7)},          # 44 C7 .. 50 C1
}

#: level -> TotalSegmentator v2 label value.
TOTALSEGMENTATOR_V2_INV: dict[str, int] = {lv: k for k, lv in TOTALSEGMENTATOR_V2.items()}

BONE_THRESHOLD_HU = 226.0


@dataclass(frozen=True)
class BuiltModel:
    """One model written by :func:`build_models`: its file, its frame (local -> model,
    RAS, 4×4) and its number of triangles."""

    level: str
    path: Path
    frame: np.ndarray
    n_faces: int


def surface_from_volume(hu, affine, *, mask=None, threshold: float = BONE_THRESHOLD_HU,
                        target_faces: int = 40000, min_part_fraction: float = 0.02):
    """Threshold and marching-cubes surface of the bone in a volume.

    Parameters
    ----------
    hu : (nx, ny, nz) array
        CT values (HU).
    affine : (4, 4) array
        Voxel index -> model space (RAS mm).
    mask : (nx, ny, nz) bool array, optional
        Where this vertebra may be (its label); bone outside it is ignored.
    threshold : float
        Bone threshold, HU.
    target_faces : int
        Decimate to at most this many triangles (0: never).
    min_part_fraction : float
        Connected bone parts smaller than this fraction of the largest are dropped.

    Returns
    -------
    vertices (n, 3) float64, faces (m, 3) int64
        A closed, outward-oriented surface in model space.

    Raises
    ------
    ValueError
        No bone above the threshold.
    """
    import trimesh
    from skimage.measure import marching_cubes

    hu = np.asarray(hu, dtype=np.float32)
    A = np.asarray(affine, dtype=np.float64)
    if hu.ndim != 3 or A.shape != (4, 4):
        raise ValueError("hu must be 3-D and affine 4x4")
    bone = hu > threshold
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != hu.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the volume's {hu.shape}")
        bone &= mask
    lab, n = ndimage.label(bone, structure=np.ones((3, 3, 3)))
    if n == 0:
        raise ValueError(f"no voxel above {threshold} HU")
    sizes = ndimage.sum(bone, lab, index=np.arange(1, n + 1))
    keep_ids = 1 + np.flatnonzero(sizes >= min_part_fraction * sizes.max())
    keep = np.isin(lab, keep_ids)
    filled = ndimage.binary_fill_holes(keep)
    low = np.float32(threshold - 500.0)
    vals = np.where(keep, hu, np.minimum(hu, low))
    vals = np.where(filled & ~keep, np.float32(threshold + 200.0), vals)
    if mask is not None:
        vals = np.where(mask | filled, vals, np.minimum(vals, low))
    vals = np.pad(vals, 1, constant_values=low)
    V, F, _, _ = marching_cubes(vals, level=threshold, allow_degenerate=False)
    V = (V - 1.0) @ A[:3, :3].T + A[:3, 3]
    mesh = trimesh.Trimesh(V, F, process=True)
    if mesh.volume < 0:
        mesh.invert()
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    if target_faces and len(F) > target_faces:
        V, F = _decimate(V, F, target_faces)
    return V, F


def _decimate(V, F, target_faces):
    import fast_simplification
    import trimesh

    Vd, Fd = fast_simplification.simplify(V.astype(np.float32), F.astype(np.int32),
                                          target_reduction=1.0 - target_faces / len(F))
    m = trimesh.Trimesh(np.asarray(Vd, float), np.asarray(Fd, np.int64), process=True)
    m.update_faces(m.nondegenerate_faces())
    m.remove_unreferenced_vertices()
    try:
        if not m.is_watertight:
            raise MeshError("open")
        mesh_edges(m.faces)
    except MeshError:
        return V, F
    if m.volume < 0:
        m.invert()
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


# ------------------------------------------------------------------ reading

def read_ct(path):
    """A CT volume and its voxel -> RAS mm affine.

    Parameters
    ----------
    path : path
        NIfTI file, or a directory of DICOM slices of one series.

    Returns
    -------
    hu (nx, ny, nz) float32, affine (4, 4) float64
    """
    p = Path(path)
    if p.is_dir():
        return _read_dicom_series(p)
    if not p.is_file():
        raise ValueError(f"CT not found: {p}")
    import nibabel as nib

    img = nib.load(str(p))
    return np.asarray(img.get_fdata(dtype=np.float32)), np.asarray(img.affine, float)


def _read_dicom_series(d: Path):
    import pydicom

    slices = []
    for f in sorted(d.iterdir()):
        if not f.is_file():
            continue
        try:
            ds = pydicom.dcmread(str(f))
        except Exception:
            continue
        if "PixelData" in ds and "ImagePositionPatient" in ds:
            slices.append(ds)
    if not slices:
        raise ValueError(f"no DICOM image slices in {d}")
    o = np.asarray(slices[0].ImageOrientationPatient, float)
    row_dir, col_dir = o[:3], o[3:]          # direction of increasing column, of increasing row
    normal = np.cross(row_dir, col_dir)
    slices.sort(key=lambda s: float(np.dot(normal, np.asarray(s.ImagePositionPatient, float))))
    pos = np.array([np.asarray(s.ImagePositionPatient, float) for s in slices])
    dr, dc = (float(x) for x in slices[0].PixelSpacing)     # row spacing, column spacing
    step = (pos[-1] - pos[0]) / (len(slices) - 1) if len(slices) > 1 else normal * float(
        getattr(slices[0], "SliceThickness", 1.0))
    vol = np.stack([s.pixel_array.astype(np.float32) * float(getattr(s, "RescaleSlope", 1.0))
                    + float(getattr(s, "RescaleIntercept", 0.0)) for s in slices], axis=-1)
    vol = np.transpose(vol, (1, 0, 2))        # index (column, row, slice)
    A = np.eye(4)                             # index -> LPS
    A[:3, 0] = row_dir * dc
    A[:3, 1] = col_dir * dr
    A[:3, 2] = step
    A[:3, 3] = pos[0]
    return vol, LPS_TO_RAS @ A


def read_labels(path, shape, affine, *, label_table=None) -> dict:
    """Per-level boolean masks on the CT grid.

    Parameters
    ----------
    path : path
        Multilabel NIfTI, or a directory of ``vertebrae_<LEVEL>.nii[.gz]`` masks.
    shape, affine
        The CT grid, to check the labels against.
    label_table : dict int -> level, optional
        Default :data:`TOTALSEGMENTATOR_V2`.

    Returns
    -------
    dict level -> (nx, ny, nz) bool
    """
    import nibabel as nib

    p = Path(path)
    table = TOTALSEGMENTATOR_V2 if label_table is None else dict(label_table)

    def load(f):
        img = nib.load(str(f))
        a = np.asarray(img.dataobj)
        if a.shape[:3] != tuple(shape):
            raise ValueError(f"{f.name}: shape {a.shape} differs from the CT's {tuple(shape)}")
        if not np.allclose(img.affine, affine, atol=1e-3):
            raise ValueError(f"{f.name}: its affine differs from the CT's (not on the CT grid)")
        return a

    out = {}
    if p.is_dir():
        for f in sorted(p.iterdir()):
            m = re.fullmatch(r"vertebrae_([CTL]\d+)\.nii(\.gz)?", f.name)
            if m and m.group(1) in LEVELS:
                mask = load(f) > 0
                if mask.any():
                    out[m.group(1)] = mask
    elif p.is_file():
        a = np.rint(load(p)).astype(np.int64)
        for value, lv in table.items():
            mask = a == value
            if mask.any():
                out[lv] = mask
    else:
        raise ValueError(f"labels not found: {p}")
    if not out:
        raise ValueError(f"no vertebra labels found in {p}")
    return {lv: out[lv] for lv in sort_levels(out)}


def build_models(ct_path, labels_path, out_dir, *, threshold: float = BONE_THRESHOLD_HU,
                 target_faces: int = 40000, label_table=None) -> dict:
    """Per-level STL models and ``frames.json`` from a CT and its vertebra labels.

    Parameters
    ----------
    ct_path : path
        NIfTI file or DICOM series directory.
    labels_path : path
        Multilabel NIfTI or a directory of per-level masks (see the module docstring).
    out_dir : path
        Created if needed; receives ``<LEVEL>.stl`` and ``frames.json``.

    Returns
    -------
    dict level -> BuiltModel
    """
    import trimesh

    hu, A = read_ct(ct_path)
    masks = read_labels(labels_path, hu.shape, A, label_table=label_table)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    built, frames = {}, {}
    others = np.zeros(hu.shape, bool)
    for m in masks.values():
        others |= m
    for lv, mask in masks.items():
        idx = np.argwhere(mask)
        lo = np.maximum(idx.min(0) - 3, 0)
        hi = np.minimum(idx.max(0) + 4, hu.shape)
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        sub = mask[sl]
        # the label grown by 2 voxels, but never into another vertebra's label
        region = ndimage.binary_dilation(sub, iterations=2) & ~(others[sl] & ~sub)
        Asub = A.copy()
        Asub[:3, 3] = A[:3, :3] @ lo + A[:3, 3]
        try:
            V, F = surface_from_volume(hu[sl], Asub, mask=region, threshold=threshold,
                                       target_faces=target_faces)
        except ValueError as exc:
            raise ValueError(f"{lv}: {exc}") from None
        path = out / f"{lv}.stl"
        trimesh.Trimesh(V, F, process=False).export(str(path))
        Fr = body_frame(V, F)
        frames[lv] = Fr.tolist()
        built[lv] = BuiltModel(lv, path, Fr, len(F))
    _write_text_atomic(out / "frames.json", json.dumps(frames, indent=1))
    return built


def _write_text_atomic(path: Path, text: str):
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=path.suffix)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


# ------------------------------------------------------------------ command line

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``spinereport models``."""
    parser.add_argument("ct", help="CT volume: NIfTI file or DICOM series directory")
    parser.add_argument("labels", help="multilabel NIfTI (TotalSegmentator v2 values) or a "
                                       "directory of vertebrae_<LEVEL>.nii.gz masks")
    parser.add_argument("--out", required=True, help="output directory for <LEVEL>.stl and frames.json")
    parser.add_argument("--threshold", type=float, default=BONE_THRESHOLD_HU, help="bone threshold, HU")
    parser.add_argument("--target-faces", type=int, default=40000,
                        help="decimate each model to at most this many triangles (0: never)")


def run(args) -> int:
    """Run ``spinereport models``; exit status 0 on success, 2 for unusable input."""
    import sys

    try:
        built = build_models(args.ct, args.labels, args.out, threshold=args.threshold,
                             target_faces=args.target_faces)
    except (ValueError, OSError) as exc:
        print(f"spinereport models: {exc}", file=sys.stderr)
        return 2
    for lv, b in built.items():
        print(f"{lv}: {b.path} ({b.n_faces} triangles), body centre {np.round(b.frame[:3, 3], 2).tolist()}")
    return 0
