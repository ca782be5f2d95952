"""Per-level checks of a vertebra's label and model (stage: CT → models; numerics only).

What ``spinereport models`` reports for each level, so that a user can act on it:

* :func:`border_sides` — the label touches the CT's border: the vertebra is cut by the
  field of view (a warning: its model lacks what lies outside);
* :func:`separate_piece_problem` — the label holds, apart from the vertebra, a piece
  too large to be a stray fragment (another bone in the label: an error);
* :func:`shape_problem` — the model holds two vertebral bodies, or a body far taller
  than deep (two vertebrae merged), or reaches far beyond any vertebra's processes
  (another bone joined to it): an error.

The limits come from the simulator's procedural anatomy (C1-L5, sized from Panjabi's
morphometry): a body is at most 1.2 times as tall as deep, and no point of a vertebra
lies farther from its body centre than 3.9 times the body's mean size (the cube root of
its three extents); the limits below leave a margin over these.
"""
from __future__ import annotations

import numpy as np

__all__ = ["MAX_SEPARATE_FRACTION", "MAX_BODY_ASPECT", "MAX_REACH", "border_sides", "box_border_sides",
           "separate_piece_problem", "shape_problem"]

#: A separate piece of a label larger than this fraction of the vertebra is another object.
MAX_SEPARATE_FRACTION = 0.1
#: Body height / depth beyond which the body is two bodies.
MAX_BODY_ASPECT = 1.6
#: Farthest point from the body centre, in units of the body's mean size.
MAX_REACH = 5.0


_SIDES = ("right", "left", "anterior", "posterior", "superior", "inferior")


def _side_name(affine, axis: int, high: bool) -> str:
    """The patient side (from the volume's centre) of the border face at the low or high
    end of index ``axis``."""
    names = (("left", "right"), ("posterior", "anterior"), ("inferior", "superior"))
    col = np.asarray(affine, float)[:3, axis]
    k = int(np.argmax(np.abs(col)))             # the patient axis this index axis runs along
    return names[k][int(high == (col[k] > 0))]


def border_sides(mask, affine) -> list[str]:
    """The sides of the volume that a mask touches, named in patient terms.

    Parameters
    ----------
    mask : (nx, ny, nz) bool array
    affine : (4, 4) array
        Voxel index -> RAS mm (gives each index axis's patient direction).

    Returns
    -------
    list of str
        Among "right", "left", "anterior", "posterior", "superior", "inferior" (the
        direction, from the volume's centre, of each border face the mask touches).
    """
    mask = np.asarray(mask, dtype=bool)
    A = np.asarray(affine, float)
    if mask.ndim != 3 or A.shape != (4, 4):
        raise ValueError("mask must be 3-D and affine 4x4")
    out = {_side_name(A, ax, high) for ax in range(3) for high in (False, True)
           if np.take(mask, mask.shape[ax] - 1 if high else 0, axis=ax).any()}
    return sorted(out, key=_SIDES.index)


def box_border_sides(lo, hi, shape, affine) -> list[str]:
    """:func:`border_sides` of a mask whose bounding box is voxel ``lo`` to ``hi``
    (exclusive) in a volume of ``shape``: the border faces the box reaches."""
    A = np.asarray(affine, float)
    out = set()
    for ax in range(3):
        if lo[ax] <= 0:
            out.add(_side_name(A, ax, False))
        if hi[ax] >= shape[ax]:
            out.add(_side_name(A, ax, True))
    return sorted(out, key=_SIDES.index)


def separate_piece_problem(dropped_voxels, kept_voxels, voxel_mm3: float) -> str:
    """An error when a label's largest dropped piece is too large to be a stray fragment.

    Parameters
    ----------
    dropped_voxels : sequence of int
        Voxel counts of the pieces dropped from the label (largest first).
    kept_voxels : int
        Voxel count of the piece kept.
    voxel_mm3 : float

    Returns
    -------
    str
        The reason, or "" when every dropped piece is small.
    """
    if len(dropped_voxels) == 0 or kept_voxels <= 0:
        return ""
    big = int(max(dropped_voxels))
    if big > MAX_SEPARATE_FRACTION * kept_voxels:
        return (f"the label holds a separate piece of {big * voxel_mm3:.0f} mm³ "
                f"({100.0 * big / kept_voxels:.0f} % of the vertebra): another bone in the label? "
                "Correct the label so that it holds this vertebra only")
    return ""


def shape_problem(vertices, body, frame) -> str:
    """An error when a model cannot be one vertebra.

    Parameters
    ----------
    vertices : (n, 3) array
        The model's surface, model mm.
    body : BodyPart
        Its body part (:func:`spinereport.models.body_part`).
    frame : (4, 4) array
        Its anatomical frame (local → model; only the rotation is used), or the identity
        when none was found (the CT's axes then stand for the vertebra's).

    Returns
    -------
    str
        The reason, or "" when nothing is wrong.
    """
    V = np.asarray(vertices, float)
    R = np.asarray(frame, float)[:3, :3]
    if not np.isfinite(R).all():
        R = np.eye(3)
    z = R[:, 2]
    if len(body.pieces) >= 2:
        (v0, c0), (v1, c1) = body.pieces[0], body.pieces[1]
        d = c1 - c0
        along = abs(float(d @ z))
        idx = np.argwhere(body.part)
        P = idx @ body.index_to_model[:3, :3].T + body.index_to_model[:3, 3]
        height = float(np.ptp(P @ z)) if len(P) else 0.0
        if v1 >= 0.4 * v0 and along > 0.8 * np.linalg.norm(d) and along > 0.6 * height:
            return (f"the label holds two vertebral bodies {along:.0f} mm apart along the spine "
                    "(two vertebrae merged?); correct the label so that it holds this vertebra only")
    idx = np.argwhere(body.part)
    if len(idx) == 0:
        return "no vertebral body found in the model"
    P = idx @ body.index_to_model[:3, :3].T + body.index_to_model[:3, 3]
    ext = np.ptp(P @ R, axis=0) + np.linalg.norm(body.index_to_model[:3, 0])
    if ext[2] > MAX_BODY_ASPECT * ext[1]:
        return (f"its vertebral body is {ext[2]:.0f} mm tall but {ext[1]:.0f} mm deep (two vertebrae "
                "merged?); correct the label so that it holds this vertebra only")
    size = float(np.cbrt(np.prod(ext)))
    reach = float(np.linalg.norm(V - body.centre, axis=1).max())
    if reach > MAX_REACH * size:
        return (f"the model reaches {reach:.0f} mm from its body centre, {reach / size:.1f} times the "
                f"body's size (at most {MAX_REACH:g} for a vertebra): another bone in the label? "
                "Correct the label so that it holds this vertebra only")
    return ""
