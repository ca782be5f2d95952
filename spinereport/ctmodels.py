"""Vertebral models from a CT and its labels: ``spinereport models CT LABELS --out DIR``.

For each labelled level (or those of ``--levels``):

1. the label's largest piece is kept, its cavities filled; stray pieces are dropped and
   reported, and a piece too large to be a stray fragment fails the level
   (:mod:`spinereport.ctchecks`);
2. one closed, manifold surface is built by :func:`spinereport.ctsurface.label_surface`
   (``--surface auto``, the default: the label's boundary moved to the bone's edge where
   the CT shows it; ``label``: the label's boundary; ``threshold``: the paper's bone
   threshold, 226 HU);
3. its frames: the RAS-aligned frame of :func:`spinereport.models.body_frame` (origin at
   the body centroid) and the anatomical one of :func:`spinereport.axes.anatomical_axes`
   (with ``auto``, its Z from the endplates fitted to the CT:
   :func:`spinereport.ctendplates.axes_from_ct`);
4. checks: the model's volume against the label's, the label touching the CT's border
   (cut by the field of view: a warning), two vertebral bodies or a bone beyond any
   vertebra's reach (an error for the level).

Output directory (a case's ``models/`` as it stands): ``<LEVEL>.stl`` (CT space, RAS
mm), ``frames.json`` (level -> 4×4 local → model, RAS-aligned, as the case format says,
plus ``"anatomical"``: level -> 4×4 local-anatomical → model) and ``models.json`` (the
options and every level's checks, :class:`LevelModel`). A failed level gets no STL (a
stale one is removed).

Inputs
------
CT
    A NIfTI volume (its affine gives RAS mm) or a directory of DICOM slices (patient
    coordinates are LPS; converted to RAS with ``diag(-1, -1, 1)``).
Labels
    Either a multilabel NIfTI on the CT's grid, read with :data:`TOTALSEGMENTATOR_V2`
    (TotalSegmentator v2 "total" task: vertebrae_S1 = 26, vertebrae_L5 = 27 ... L1 = 31,
    T12 = 32 ... T1 = 43, C7 = 44 ... C1 = 50; every other non-zero value is another
    structure, which no model grows into), or a directory of one binary mask per level
    named ``vertebrae_<LEVEL>.nii.gz`` (or ``.nii``), as TotalSegmentator writes them
    without ``--ml`` (the other bones' masks beside them, :data:`OTHER_BONE_MASKS`, are
    read as other structures).

The simulator makes its threshold models with :func:`surface_from_volume`, and its
clinical-CT models with :func:`build_level`.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from .axes import anatomical_axes
from .ctchecks import border_sides, box_border_sides, separate_piece_problem, shape_problem
from .ctendplates import axes_from_ct, fit_quality, retilt_endplates
from .ctsurface import BONE_THRESHOLD_HU, SURFACE_MODES, SurfaceOptions, clean_label, label_surface, \
    surface_from_volume
from .levels import LEVELS, parse_levels, sort_levels
from .models import LPS_TO_RAS, body_part

__all__ = ["TOTALSEGMENTATOR_V2", "TOTALSEGMENTATOR_V2_INV", "BONE_THRESHOLD_HU", "OTHER_BONE_MASKS", "OTHER_VALUE",
           "MODELS_FORMAT", "ModelsOptions", "LabelChecks", "LevelModel", "Segmentation",
           "surface_from_volume", "read_ct", "read_labels", "read_segmentation", "build_level",
           "build_models", "models_document", "add_arguments", "run"]

#: TotalSegmentator v2 ("total" task) label value -> level.
TOTALSEGMENTATOR_V2: dict[int, str] = {
    **{27 + i: f"L{5 - i}" for i in range(5)},          # 27 L5 .. 31 L1
    **{32 + i: f"T{12 - i}" for i in range(12)},        # 32 T12 .. 43 T1
    **{44 + i: f"C{7 - i}" for i in range(7)},          # 44 C7 .. 50 C1
}

#: level -> TotalSegmentator v2 label value.
TOTALSEGMENTATOR_V2_INV: dict[str, int] = {lv: k for k, lv in TOTALSEGMENTATOR_V2.items()}

#: Masks of other bones a TotalSegmentator output directory holds beside the vertebrae.
OTHER_BONE_MASKS = re.compile(r"(rib_(left|right)_\d+|sacrum|vertebrae_S1|hip_(left|right)|sternum|"
                              r"costal_cartilages|scapula_(left|right)|clavicula_(left|right)|skull|"
                              r"humerus_(left|right)|femur_(left|right))\.nii(\.gz)?")

MODELS_FORMAT = "spinereport-models/1"
NAN = float("nan")

#: The model's volume against its label's beyond which a level gets a warning.
VOLUME_RATIO_WARN = (0.8, 1.2)


@dataclass(frozen=True)
class ModelsOptions:
    """What ``spinereport models`` does (saved in models.json).

    Attributes
    ----------
    surface : {"auto", "label", "threshold"}
        How each surface is made (:mod:`spinereport.ctsurface`).
    threshold_hu : float
        Bone threshold of ``surface="threshold"``, HU.
    target_faces : int
        At most this many triangles per model (0: as meshed).
    levels : tuple of str, optional
        Only these levels (default: every labelled one).
    retilt_endplates : bool
        With ``surface="auto"`` on thick slices, turn the surface's endplates to the tilt
        of their planes fitted to the CT (:func:`spinereport.ctendplates.retilt_endplates`).
    """

    surface: str = "auto"
    threshold_hu: float = BONE_THRESHOLD_HU
    target_faces: int = 40000
    levels: tuple | None = None
    retilt_endplates: bool = True

    def __post_init__(self):
        if self.surface not in SURFACE_MODES:
            raise ValueError(f"surface must be one of {SURFACE_MODES}, got {self.surface!r}")
        if self.target_faces < 0:
            raise ValueError(f"target_faces must be >= 0, got {self.target_faces}")
        if self.levels is not None:
            object.__setattr__(self, "levels", tuple(parse_levels(list(self.levels))))

    def surface_options(self) -> SurfaceOptions:
        return SurfaceOptions(mode=self.surface, threshold_hu=self.threshold_hu,
                              target_faces=self.target_faces)


@dataclass
class LabelChecks:
    """What was measured on one level's label and model (NaN where not measured).

    Attributes
    ----------
    label_voxels : int
    label_volume_mm3 : float
    label_pieces : int
        26-connected pieces in the label.
    dropped_pieces : int
        Pieces dropped (all but the largest).
    dropped_volume_mm3 : float
    touches_border : list of str
        Sides of the CT the label touches (cut by the field of view), e.g. ["inferior"].
    model_pieces : int
        Pieces of the surface written (1), or 0 when none was.
    surface_pieces_dropped : int
        Pieces of the meshed surface dropped for the largest (a broken shell in
        ``threshold`` mode; none otherwise).
    model_volume_mm3 : float
    volume_ratio : float
        Model volume / label volume.
    refined_fraction : float
        ``auto``: share of the surface where the CT showed the bone's edge.
    median_shift_mm : float
        ``auto``: median move of the label boundary there, mm.
    body_centre_mm : (3,) float
        Body centroid, model mm.
    axes_quality : dict
        :meth:`spinereport.axes.AnatomicalAxes.quality` (NaN values when not found).
    """

    label_voxels: int = 0
    label_volume_mm3: float = NAN
    label_pieces: int = 0
    dropped_pieces: int = 0
    dropped_volume_mm3: float = NAN
    touches_border: list = field(default_factory=list)
    model_pieces: int = 0
    surface_pieces_dropped: int = 0
    model_volume_mm3: float = NAN
    volume_ratio: float = NAN
    refined_fraction: float = NAN
    median_shift_mm: float = NAN
    body_centre_mm: np.ndarray = field(default_factory=lambda: np.full(3, NAN))
    axes_quality: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = {k: v for k, v in asdict(self).items()}
        d["body_centre_mm"] = [_num(x) for x in self.body_centre_mm]
        d["axes_quality"] = {k: v if isinstance(v, str) else _num(v) for k, v in self.axes_quality.items()}
        for k in ("label_volume_mm3", "dropped_volume_mm3", "model_volume_mm3", "volume_ratio",
                  "refined_fraction", "median_shift_mm"):
            d[k] = _num(d[k])
        return d


@dataclass
class LevelModel:
    """One level's outcome.

    Attributes
    ----------
    level : str
    status : {"ok", "failed"}
    reason : str
        Why the level failed ("" when ok).
    warnings : list of str
    vertices : (n, 3) float64 or None
        The model, CT RAS mm (None when failed).
    faces : (m, 3) int64 or None
    frame : (4, 4) float64
        RAS-aligned local frame (local → model), origin at the body centroid; NaN when
        failed.
    anatomical : (4, 4) float64
        Anatomical local frame (local → model); NaN when not found.
    checks : LabelChecks
    surface : str
        The surface mode used.
    path : Path or None
        The STL written (by :func:`build_models`).
    seconds : float
    """

    level: str
    status: str
    reason: str = ""
    warnings: list = field(default_factory=list)
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    frame: np.ndarray = field(default_factory=lambda: np.full((4, 4), NAN))
    anatomical: np.ndarray = field(default_factory=lambda: np.full((4, 4), NAN))
    checks: LabelChecks = field(default_factory=LabelChecks)
    surface: str = ""
    path: Path | None = None
    seconds: float = NAN

    @property
    def n_faces(self) -> int:
        return 0 if self.faces is None else len(self.faces)

    def to_json(self) -> dict:
        return {"status": self.status, "reason": self.reason, "warnings": list(self.warnings),
                "file": self.path.name if self.path is not None else None, "surface": self.surface,
                "triangles": self.n_faces, "checks": self.checks.to_json(), "seconds": _num(self.seconds)}


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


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


@dataclass(frozen=True)
class Segmentation:
    """The labels read for ``spinereport models``: one label map, kept once.

    Attributes
    ----------
    labels : (nx, ny, nz) integer array
        The label map on the CT grid, 0 = nothing (a directory of masks is merged into one:
        each level gets its TotalSegmentator value, the other bones :data:`OTHER_VALUE`).
    values : dict level -> int
        Each labelled level's value, cranial first; every other non-zero value is another
        structure (ribs, sacrum, ...).
    """

    labels: np.ndarray
    values: dict

    def mask(self, level: str) -> np.ndarray:
        """``level``'s label, (nx, ny, nz) bool."""
        return self.labels == self.values[level]

    @property
    def vertebrae(self) -> dict:
        """Every level's mask, level -> (nx, ny, nz) bool (for small volumes)."""
        return {lv: self.mask(lv) for lv in self.values}

    @property
    def others(self) -> np.ndarray:
        """Every labelled structure that is not a vertebra, (nx, ny, nz) bool."""
        return (self.labels != 0) & ~np.isin(self.labels, list(self.values.values()))


#: The value a directory's other bones get in the merged label map.
OTHER_VALUE = 255


def read_segmentation(path, shape, affine, *, label_table=None) -> Segmentation:
    """The vertebrae's and the other structures' labels, on the CT grid.

    Parameters
    ----------
    path : path
        Multilabel NIfTI, or a directory of ``vertebrae_<LEVEL>.nii[.gz]`` masks (and of
        other bones' masks, :data:`OTHER_BONE_MASKS`).
    shape, affine
        The CT grid, to check the labels against.
    label_table : dict int -> level, optional
        Default :data:`TOTALSEGMENTATOR_V2`.

    Returns
    -------
    Segmentation

    Raises
    ------
    ValueError
        Missing labels, labels off the CT's grid, or no vertebra labelled.
    """
    import nibabel as nib

    p = Path(path)
    table = TOTALSEGMENTATOR_V2 if label_table is None else dict(label_table)

    def load(f):
        try:
            img = nib.load(str(f))
            a = np.asanyarray(img.dataobj)
        except Exception as exc:
            raise ValueError(f"{f.name}: cannot read the labels ({exc})") from None
        if a.shape[:3] != tuple(shape):
            raise ValueError(f"{f.name}: shape {a.shape} differs from the CT's {tuple(shape)}")
        if not np.allclose(img.affine, affine, atol=1e-3):
            raise ValueError(f"{f.name}: its affine differs from the CT's (not on the CT grid)")
        a = a.reshape(tuple(shape))
        a = a if np.issubdtype(a.dtype, np.integer) else np.rint(a).astype(np.int32)
        return np.maximum(a, 0) if a.min() < 0 else a

    if p.is_dir():
        inv = {lv: v for v, lv in TOTALSEGMENTATOR_V2.items()}
        labels = np.zeros(tuple(shape), np.uint8)
        others = []
        values = {}
        for f in sorted(p.iterdir()):
            m = re.fullmatch(r"vertebrae_([CTL]\d+)\.nii(\.gz)?", f.name)
            if m and m.group(1) in LEVELS:
                mask = load(f) > 0
                if mask.any():
                    labels[mask] = inv[m.group(1)]
                    values[m.group(1)] = inv[m.group(1)]
            elif OTHER_BONE_MASKS.fullmatch(f.name):
                others.append(f)
        for f in others:                          # where a bone overlaps a vertebra, the vertebra wins
            labels[(load(f) > 0) & (labels == 0)] = OTHER_VALUE
    elif p.is_file():
        labels = load(p)
        present = np.unique(labels)
        values = {lv: v for v, lv in table.items() if v in present}
    else:
        raise ValueError(f"labels not found: {p}")
    if not values:
        raise ValueError(f"no vertebra labels found in {p}")
    return Segmentation(labels, {lv: values[lv] for lv in sort_levels(values)})


def read_labels(path, shape, affine, *, label_table=None) -> dict:
    """Per-level boolean masks on the CT grid (:func:`read_segmentation`'s vertebrae).

    Returns
    -------
    dict level -> (nx, ny, nz) bool
    """
    return read_segmentation(path, shape, affine, label_table=label_table).vertebrae


# ------------------------------------------------------------------ building

def build_level(hu, affine, mask, level: str, *, others=None, options: ModelsOptions = ModelsOptions(),
                border=None) -> LevelModel:
    """One level's model, frames and checks (no file is written).

    Parameters
    ----------
    hu : (nx, ny, nz) array
        The CT, HU.
    affine : (4, 4) array
        Voxel index -> RAS mm.
    mask : (nx, ny, nz) bool array
        This level's label.
    level : str
    others : (nx, ny, nz) bool array, optional
        Every other labelled structure (other vertebrae, ribs, ...).
    options : ModelsOptions
    border : list of str, optional
        The sides of the whole CT that the label touches, when ``hu`` is a cut of it
        (default: :func:`~spinereport.ctchecks.border_sides` of ``mask``).

    Returns
    -------
    LevelModel
        ``status == "failed"`` with a reason a person can act on when the label cannot make
        this vertebra's model; the checks measured so far are kept.
    """
    t0 = time.perf_counter()
    A = np.asarray(affine, float)
    mask = np.asarray(mask, bool)
    spacing = np.sqrt((A[:3, :3] ** 2).sum(axis=0))
    voxel_mm3 = float(np.prod(spacing))
    out = LevelModel(level, "failed", surface=options.surface)
    ch = out.checks
    ch.label_voxels = int(mask.sum())
    ch.label_volume_mm3 = ch.label_voxels * voxel_mm3

    def done(reason=""):
        out.status = "failed" if reason else "ok"
        out.reason = reason
        out.seconds = time.perf_counter() - t0
        return out

    if ch.label_voxels == 0:
        return done("the label is empty")
    ch.touches_border = list(border) if border is not None else border_sides(mask, A)
    if ch.touches_border:
        out.warnings.append(f"the label touches the CT's {'/'.join(ch.touches_border)} border: the vertebra "
                            "is cut by the field of view, and its model lacks what lies outside")
    kept, dropped = clean_label(mask)
    ch.label_pieces = 1 + len(dropped)
    ch.dropped_pieces = len(dropped)
    ch.dropped_volume_mm3 = float(dropped.sum()) * voxel_mm3
    problem = separate_piece_problem(dropped, int(kept.sum()), voxel_mm3)
    if problem:
        return done(problem)
    if len(dropped):
        out.warnings.append(f"{len(dropped)} stray piece(s) of the label ({ch.dropped_volume_mm3:.0f} mm³) "
                            "dropped")
    if others is not None:
        others = np.asarray(others, bool) & ~mask
    try:
        surf = label_surface(hu, A, kept, others=others, options=options.surface_options())
    except ValueError as exc:
        return done(f"no surface: {exc}")
    import trimesh

    ch.model_pieces = 1
    ch.surface_pieces_dropped = surf.pieces_dropped
    if surf.pieces_dropped:
        out.warnings.append(f"the surface came in {1 + surf.pieces_dropped} pieces; only the largest is kept")
    ch.refined_fraction, ch.median_shift_mm = surf.refined_fraction, surf.median_shift_mm
    body = body_part(surf.vertices, surf.faces)
    ch.body_centre_mm = body.centre.copy()
    axes = anatomical_axes(surf.vertices, surf.faces, body=body)
    z_source, fits = "surface", ()
    vertices = surf.vertices
    if axes and options.surface == "auto":
        # the endplates' tilt is the CT's to tell: a surface on thick slices is terraced there
        surface_planes = axes.endplates
        try:
            axes, z_source, fits = axes_from_ct(
                hu, A, kept, others, surf.vertices, surf.faces, body, axes,
                blur_mm=surf.blur_mm[0] if np.isfinite(surf.blur_mm[0]) else 0.5 * spacing[0])
        except (ValueError, np.linalg.LinAlgError) as exc:       # the surface's axes stand
            z_source = f"surface: the endplates' fit to the CT failed ({exc})"
        if z_source == "ct" and options.retilt_endplates:      # and the outline takes that tilt
            vertices = retilt_endplates(surf.vertices, body, surface_planes, fits)
    ch.axes_quality = {**axes.quality(), "z_source": z_source, **fit_quality(fits)}
    ch.model_volume_mm3 = float(trimesh.Trimesh(vertices, surf.faces, process=False).volume)
    ch.volume_ratio = ch.model_volume_mm3 / ch.label_volume_mm3
    lo, hi = VOLUME_RATIO_WARN
    if not lo <= ch.volume_ratio <= hi:
        out.warnings.append(f"the model encloses {100 * ch.volume_ratio:.0f} % of the label's volume")
    if not axes:
        out.warnings.append(f"no anatomical axes: {axes.reason}")
    problem = shape_problem(vertices, body, axes.frame if axes else np.eye(4))
    if problem:
        return done(problem)
    out.vertices, out.faces = vertices, surf.faces
    out.frame = np.eye(4)
    out.frame[:3, 3] = body.centre
    if axes:
        out.anatomical = axes.frame
    return done()


def build_models(ct_path, labels_path, out_dir, *, options: ModelsOptions = ModelsOptions(),
                 label_table=None, progress=None) -> dict:
    """Per-level STL models, ``frames.json`` and ``models.json`` from a CT and its labels.

    Parameters
    ----------
    ct_path : path
        NIfTI file or DICOM series directory.
    labels_path : path
        Multilabel NIfTI or a directory of per-level masks (see the module docstring).
    out_dir : path
        Created if needed; receives ``<LEVEL>.stl``, ``frames.json`` and ``models.json``.
    options : ModelsOptions
    label_table : dict int -> level, optional
    progress : callable, optional
        ``progress(message)`` after each level (the command line prints it).

    Returns
    -------
    dict level -> LevelModel
        Every level asked for (and labelled), cranial first; failed ones included.

    Raises
    ------
    ValueError
        Unusable input: an unreadable CT or labels, labels off the CT's grid, no vertebra
        labelled, or none of ``options.levels`` labelled.
    """
    import trimesh

    hu, A = read_ct(ct_path)
    seg = read_segmentation(labels_path, hu.shape, A, label_table=label_table)
    levels = list(seg.values)
    if options.levels is not None:
        missing = [lv for lv in options.levels if lv not in seg.values]
        levels = [lv for lv in levels if lv in options.levels]
        if not levels:
            raise ValueError(f"none of the levels asked for ({', '.join(options.levels)}) is labelled; "
                             f"labelled: {', '.join(seg.values)}")
    else:
        missing = []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    boxes = ndimage.find_objects(seg.labels)
    spacing = np.sqrt((A[:3, :3] ** 2).sum(axis=0))
    pad = np.ceil(20.0 / spacing).astype(int)         # room for the surface and its checks
    built = {}
    for k, lv in enumerate(levels, 1):
        box = boxes[seg.values[lv] - 1]
        lo = np.array([b.start for b in box])
        hi = np.array([b.stop for b in box])
        sides = box_border_sides(lo, hi, hu.shape, A)
        lo, hi = np.maximum(lo - pad, 0), np.minimum(hi + pad, hu.shape)
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        Ac = A.copy()
        Ac[:3, 3] = A[:3, :3] @ lo + A[:3, 3]
        sub = seg.labels[sl]
        mask = sub == seg.values[lv]
        res = build_level(hu[sl], Ac, mask, lv, others=(sub != 0) & ~mask, options=options, border=sides)
        path = out / f"{lv}.stl"
        if res.status == "ok":
            _export_stl_atomic(trimesh.Trimesh(res.vertices, res.faces, process=False), path)
            res.path = path
        elif path.exists():
            path.unlink()                 # a stale model of a level that now fails
        built[lv] = res
        if progress is not None:
            what = (f"{res.n_faces} triangles, {100 * res.checks.volume_ratio:.0f} % of the label's volume"
                    if res.status == "ok" else f"FAILED: {res.reason}")
            progress(f"[{k}/{len(levels)}] {lv}: {what} ({res.seconds:.1f} s)"
                     + "".join(f"\n    warning: {w}" for w in res.warnings))
    for lv in missing:
        built[lv] = LevelModel(lv, "failed", reason="not labelled", surface=options.surface)
    built = {lv: built[lv] for lv in sort_levels(built)}
    ok = {lv: b for lv, b in built.items() if b.status == "ok"}
    frames = {lv: b.frame.tolist() for lv, b in ok.items()}
    frames["anatomical"] = {lv: b.anatomical.tolist() for lv, b in ok.items() if np.isfinite(b.anatomical).all()}
    _write_text_atomic(out / "frames.json", json.dumps(frames, indent=1))
    doc = models_document(built, ct=str(ct_path), labels=str(labels_path), shape=hu.shape, affine=A,
                          options=options)
    _write_text_atomic(out / "models.json", json.dumps(doc, indent=1, allow_nan=False))
    return built


def models_document(built: dict, *, ct: str, labels: str, shape, affine, options: ModelsOptions) -> dict:
    """The content of ``models.json``: where the models came from (the CT's and labels'
    paths, the CT's grid), the options, and every level's :meth:`LevelModel.to_json`."""
    from . import __version__

    A = np.asarray(affine, float)
    return {"format": MODELS_FORMAT, "software": {"name": "spinereport", "version": __version__},
            "ct": ct, "labels": labels,
            "ct_grid": {"shape": [int(n) for n in shape], "spacing_mm": np.sqrt((A[:3, :3] ** 2).sum(0)).tolist()},
            "options": {**asdict(options), "levels": list(options.levels) if options.levels else None},
            "levels": {lv: b.to_json() for lv, b in built.items()}}


def _export_stl_atomic(mesh, path: Path):
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".stl")
    os.close(fd)
    try:
        mesh.export(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
    parser.add_argument("--out", required=True,
                        help="output directory for <LEVEL>.stl, frames.json and models.json")
    parser.add_argument("--surface", choices=SURFACE_MODES, default="auto",
                        help="auto (default): the label's boundary moved to the bone's edge where the CT "
                             "shows it; label: the label's boundary; threshold: the bone threshold alone")
    parser.add_argument("--levels", default=None, help="only these levels, e.g. T1-T12 or T11,T12")
    parser.add_argument("--threshold", type=float, default=BONE_THRESHOLD_HU,
                        help="bone threshold of --surface threshold, HU")
    parser.add_argument("--target-faces", type=int, default=40000,
                        help="at most this many triangles per model (0: as meshed)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    """Run ``spinereport models``: 0 every level built, 1 some level failed (the others are
    written), 2 unusable input."""
    try:
        levels = None if args.levels is None else tuple(parse_levels(args.levels))
        options = ModelsOptions(surface=args.surface, threshold_hu=args.threshold,
                                target_faces=args.target_faces, levels=levels)
    except ValueError as exc:
        print(f"spinereport models: {exc}", file=sys.stderr)
        return 2

    def say(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    try:
        built = build_models(args.ct, args.labels, args.out, options=options, progress=say)
    except (ValueError, OSError) as exc:
        print(f"spinereport models: {exc}", file=sys.stderr)
        return 2
    failed = [lv for lv, b in built.items() if b.status != "ok"]
    for lv in failed:
        print(f"spinereport models: {lv} failed: {built[lv].reason}", file=sys.stderr)
    print(os.path.join(args.out, "models.json"))
    return 1 if failed else 0
