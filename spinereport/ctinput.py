"""The case's CT, an optional input (``case.toml`` ``[ct]``): the volume and its vertebra
labels, cropped to each level.

Part of case reading (:mod:`spinereport.case` calls :func:`read_ct_levels`). The CT is
the one the models were made from: its header places it in patient space (a NIfTI
affine in RAS; DICOM patient coordinates in LPS, turned into RAS), the space the models
are in once ``[models] space`` is applied. Labels are a TotalSegmentator multilabel map
on the CT's grid (v2 "total" values, :data:`spinereport.ctmodels.TOTALSEGMENTATOR_V2`)
or a directory of per-level masks ``vertebrae_<LEVEL>.nii[.gz]``.

Each labelled level keeps only its own box (the label's bounding box and a margin), so a
whole-spine CT costs its crops' memory, not its own.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CTLevel", "read_ct_levels", "model_overlap"]


@dataclass(frozen=True)
class CTLevel:
    """One level's crop of the CT: ``hu (nx, ny, nz)`` float32 HU, ``mask`` bool of the
    same shape (its label), ``affine`` (4×4) index -> RAS mm."""

    hu: np.ndarray
    mask: np.ndarray
    affine: np.ndarray


def _nifti(path: Path):
    import nibabel as nib

    img = nib.load(str(path))
    return img, np.asarray(img.affine, float)


def _crop_box(mask_box, shape, margin):
    lo = np.maximum(np.array([s.start for s in mask_box]) - margin, 0)
    hi = np.minimum(np.array([s.stop for s in mask_box]) + margin, shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def _shifted(affine, box):
    S = np.eye(4)
    S[:3, 3] = [s.start for s in box]
    return affine @ S


def read_ct_levels(volume, labels, *, levels=None, margin_vox: int = 3, label_table=None) -> dict:
    """Per-level crops of a CT and its labels.

    Parameters
    ----------
    volume : path
        NIfTI file, or a directory of one DICOM series.
    labels : path
        Multilabel NIfTI on the CT's grid, or a directory of ``vertebrae_<LEVEL>.nii[.gz]``.
    levels : iterable of str, optional
        Only these levels (default every labelled one).

    Returns
    -------
    dict level -> CTLevel

    Raises
    ------
    ValueError
        Unreadable files, labels not on the CT's grid, no vertebra labelled.
    """
    from scipy import ndimage

    from .ctmodels import TOTALSEGMENTATOR_V2
    from .levels import LEVELS, sort_levels

    table = TOTALSEGMENTATOR_V2 if label_table is None else dict(label_table)
    vp, lp = Path(volume), Path(labels)
    want = None if levels is None else set(levels)
    if vp.is_dir():
        from .ctmodels import read_ct

        hu_all, affine = read_ct(vp)
        shape = hu_all.shape

        def crop_hu(box):
            return np.asarray(hu_all[box], dtype=np.float32)
    else:
        if not vp.is_file():
            raise ValueError(f"{vp.name}: not found")
        try:
            img, affine = _nifti(vp)
        except Exception as exc:
            raise ValueError(f"{vp.name}: not a readable NIfTI volume ({exc})") from None
        shape = tuple(img.shape[:3])
        if len(img.shape) < 3:
            raise ValueError(f"{vp.name}: not a 3-D volume (shape {img.shape})")

        def crop_hu(box):
            return np.asarray(img.dataobj[box], dtype=np.float32)

    def check_grid(f, lab_img, lab_aff):
        if tuple(lab_img.shape[:3]) != tuple(shape):
            raise ValueError(f"{f.name}: shape {tuple(lab_img.shape[:3])} differs from the CT's {tuple(shape)}")
        if not np.allclose(lab_aff, affine, atol=1e-3):
            raise ValueError(f"{f.name}: its affine differs from the CT's (the labels are not on the CT's grid)")

    masks = {}                    # level -> (box, mask crop)
    if lp.is_dir():
        for f in sorted(lp.iterdir()):
            m = re.fullmatch(r"vertebrae_([CTL]\d+)\.nii(\.gz)?", f.name)
            if not m or m.group(1) not in LEVELS or (want is not None and m.group(1) not in want):
                continue
            try:
                lab_img, lab_aff = _nifti(f)
            except Exception as exc:
                raise ValueError(f"{f.name}: not a readable NIfTI mask ({exc})") from None
            check_grid(f, lab_img, lab_aff)
            a = np.asarray(lab_img.dataobj) > 0
            boxes = ndimage.find_objects(a.astype(np.uint8))
            if boxes and boxes[0] is not None:
                box = _crop_box(boxes[0], shape, margin_vox)
                masks[m.group(1)] = (box, a[box])
    elif lp.is_file():
        try:
            lab_img, lab_aff = _nifti(lp)
        except Exception as exc:
            raise ValueError(f"{lp.name}: not a readable NIfTI label map ({exc})") from None
        check_grid(lp, lab_img, lab_aff)
        a = np.rint(np.asarray(lab_img.dataobj)).astype(np.int64)
        if a.max(initial=0) > 0:
            boxes = ndimage.find_objects(np.clip(a, 0, None))
            for value, lv in table.items():
                if value - 1 < len(boxes) and boxes[value - 1] is not None and (want is None or lv in want):
                    box = _crop_box(boxes[value - 1], shape, margin_vox)
                    masks[lv] = (box, a[box] == value)
    else:
        raise ValueError(f"{lp.name}: not found")
    if not masks:
        raise ValueError(f"{lp.name}: no vertebra labelled" + ("" if want is None else " among the case's levels"))
    return {lv: CTLevel(crop_hu(masks[lv][0]), masks[lv][1], _shifted(affine, masks[lv][0]))
            for lv in sort_levels(masks)}


def model_overlap(ct: CTLevel, vertices_ras) -> float:
    """The share of a model's vertices (RAS mm, model space) that lie within 3 mm of
    its label: about 1 when the CT and the model are in one space."""
    from scipy import ndimage

    V = np.asarray(vertices_ras, float)
    sub = V[:: max(1, len(V) // 2000)]
    inv = np.linalg.inv(ct.affine)
    idx = sub @ inv[:3, :3].T + inv[:3, 3]
    spacing = np.linalg.norm(ct.affine[:3, :3], axis=0)
    near = ndimage.distance_transform_edt(~ct.mask, sampling=spacing) <= 3.0
    q = np.rint(idx).astype(np.int64)
    inside = np.all((q >= 0) & (q < np.array(ct.mask.shape)), axis=1)
    ok = np.zeros(len(q), bool)
    ok[inside] = near[tuple(q[inside].T)]
    return float(ok.mean()) if len(ok) else 0.0
