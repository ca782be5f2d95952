"""Result records and ``results.json`` (``CASE_FORMAT.md``, "Output contract").

Records are dataclasses with a fixed set of fields; a value that does not apply is NaN
(numbers), None (matrices) or empty (collections), never a missing key. JSON keys follow
the contract, and add to it (``d_mean_views_mm``, ``evaluations``, ``seconds``, ...).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["FORMAT", "FIT_MODES", "ImageMatch", "LevelResult", "RelativePose", "RegionStats", "ViewCalibration",
           "CaseResult", "write_json_atomic", "public_mode"]

FORMAT = "spinereport-results/1"
NAN = float("nan")
#: How a level was fitted: to its picked contours (the paper's method, perhaps refined
#: by the images), or from its picked body centres and the images alone.
FIT_MODES = ("contours", "centre-only")


def _num(x):
    """JSON number or null for NaN/inf."""
    x = float(x)
    return x if math.isfinite(x) else None


def _mat(M):
    return None if M is None else [[float(v) for v in row] for row in np.asarray(M)]


def _vec(v):
    return [_num(x) for x in v]


@dataclass
class ImageMatch:
    """How one level's intensity match went (:mod:`spinereport.intensity`).

    ``source``: what its DRR was made from, ``"ct"`` (the case's CT, label-masked) or
    ``"mesh"`` (the model's thickness); ``refined``: whether the reported pose is the
    match's. ``similarity`` and ``similarity_start``: the robust correlation of the
    normalised gradient fields at the end and at the start (1: identical); ``sd``: the
    standard deviations of the pose's rx, ry, rz (degrees), tx, ty, tz (mm) that the
    image term's curvature alone allows (large: the images do not decide that
    component). ``click_chi2_rise``: how much the match raised the picked points' χ²
    (their squared distances to the outline over their noise ``click_sigma_mm``) from
    the fit to them alone, against ``click_chi2_limit``; ``click_points`` how many;
    ``centre_offset_mm``: the RMS distance, over both views, from the picked body
    centres to the projection of the fitted frame's origin. ``seconds``: CPU time of the
    match. ``note``: why the match was not used, or why the level is doubtful.
    ``curvature``: ``(6, 6)`` the image term's information matrix about the matched pose
    (the inverse covariance behind ``sd``, per degree and mm squared), for the pose's
    covariance (:func:`spinereport.uncertainty.level_uncertainties`); not written to
    results.json. ``held_axes``: the world axes ("x", "y", "z") about which the match
    kept the edges' turn (a reference vertebra, :attr:`spinereport.refine.MatchOptions.reference_held_axes`);
    ``held_pose`` and ``held_contour_px`` (view -> pixels): the edges' pose and image
    contour points, for the held turns' uncertainty (not written to results.json)."""

    source: str = ""
    refined: bool = False
    similarity: float = NAN
    similarity_start: float = NAN
    view_similarity: dict = field(default_factory=dict)
    sd: tuple = (NAN,) * 6
    click_chi2_rise: float = NAN
    click_chi2_limit: float = NAN
    click_sigma_mm: float = NAN
    click_points: int = 0
    centre_offset_mm: float = NAN
    seconds: float = NAN
    note: str = ""
    curvature: np.ndarray | None = None
    held_axes: tuple = ()
    held_pose: np.ndarray | None = None
    held_contour_px: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"source": self.source, "refined": bool(self.refined), "similarity": _num(self.similarity),
                "similarity_start": _num(self.similarity_start),
                "view_similarity": {v: _num(x) for v, x in self.view_similarity.items()},
                "sd": {"rotation_deg": _vec(self.sd[:3]), "translation_mm": _vec(self.sd[3:])},
                "click_chi2_rise": _num(self.click_chi2_rise), "click_chi2_limit": _num(self.click_chi2_limit),
                "click_sigma_mm": _num(self.click_sigma_mm), "click_points": int(self.click_points),
                "centre_offset_mm": _num(self.centre_offset_mm), "seconds": _num(self.seconds),
                "held_axes": list(self.held_axes), "note": self.note}


@dataclass
class LevelResult:
    """One level's fit.

    ``pose`` is the fitted local → world 4×4 (None when failed); ``d_mean_mm`` the
    paper's D_mean at the optimum (sum of both views' means, mm at the detector);
    ``doubtful`` marks an optimum whose D_mean is well above its neighbours', or a
    centre-only fit the images could not decide. ``fit_mode`` is one of
    :data:`FIT_MODES`; a centre-only level's ``d_mean_mm`` is the D_mean of the few
    contour points picked on it (NaN when a view has none).
    """

    level: str
    status: str                       # "ok" or "failed"
    reason: str = ""
    pose: np.ndarray | None = None
    d_mean_mm: float = NAN
    d_mean_views_mm: tuple[float, float] = (NAN, NAN)   # frontal, lateral
    evaluations: int = 0
    seconds: float = NAN
    start_pose: np.ndarray | None = None
    start_residual_mm: float = NAN    # triangulation residual of the body centres
    doubtful: bool = False
    doubt_reason: str = ""
    #: Whether an image stage refined the pose (``image_method`` says which: "edges" or
    #: "intensity").
    image_refined: bool = False
    #: Image contours (:mod:`spinereport.edges`): how many points each view gave, the
    #: views' offsets (mm), the picked points' D_mean at their own optimum, and why the
    #: stage did not refine the level when it did not.
    image_points: dict = field(default_factory=dict)
    image_offsets_mm: dict = field(default_factory=dict)
    d_mean_picked_fit_mm: float = NAN
    image_note: str = ""
    fit_mode: str = "contours"
    image_method: str = ""
    #: The intensity match (:mod:`spinereport.intensity`), when it ran for the level.
    image_match: ImageMatch | None = None
    #: view -> ``(n, 2)`` pixels: the image contour points of the refit that gave the
    #: pose (refined levels only; not written to results.json).
    image_contour_px: dict = field(default_factory=dict)
    #: The pose of the fit to the picked points alone, where an image stage refined it
    #: (not written to results.json).
    picked_pose: np.ndarray | None = None
    #: The pose's covariance (:class:`spinereport.uncertainty.PoseUncertainty`), or None.
    uncertainty: object = None
    #: The anatomical frame, local-anatomical → model (4×4), and where it came from
    #: (``"frames.json"``, ``"computed"`` or ``"local frame"``).
    anatomical_frame: np.ndarray | None = None
    anatomical_source: str = ""

    @property
    def pose_sd(self) -> np.ndarray:
        """``(6,)`` SD of rx, ry, rz (deg), tx, ty, tz (mm); NaN when not estimated."""
        return self.uncertainty.sd if self.uncertainty is not None else np.full(6, NAN)

    def to_json(self) -> dict:
        d = {"status": self.status}
        if self.status == "ok":
            d.update({
                "pose": _mat(self.pose),
                "d_mean_mm": _num(self.d_mean_mm),
                "d_mean_views_mm": {"frontal": _num(self.d_mean_views_mm[0]),
                                    "lateral": _num(self.d_mean_views_mm[1])},
                "evaluations": int(self.evaluations),
                "seconds": _num(self.seconds),
                "start_pose": _mat(self.start_pose),
                "centre_triangulation_residual_mm": _num(self.start_residual_mm),
                "doubtful": bool(self.doubtful),
                "fit_mode": self.fit_mode,
                "image_refined": bool(self.image_refined),
                "image_method": self.image_method,
                "pose_sd": _vec(self.pose_sd),
            })
            if self.uncertainty is not None:
                u = self.uncertainty
                d["uncertainty"] = {"pose_covariance": [_vec(row) for row in u.cov],
                                    "image_scale": _vec(u.image_scale),
                                    "residual_sd_mm": {k: _num(x) for k, x in u.residual_sd_mm.items()},
                                    "points": {k: int(n) for k, n in u.points.items()},
                                    "design_effect": {k: _num(x) for k, x in u.design_effect.items()},
                                    "parameters": {k: _num(x) for k, x in u.parameters.items()}}
            if self.anatomical_frame is not None:
                d["anatomical_frame"] = _mat(self.anatomical_frame)
                d["anatomical_frame_source"] = self.anatomical_source
            if self.doubtful:
                d["doubt_reason"] = self.doubt_reason
            if self.image_points or self.image_note:
                ic = {"refined": bool(self.image_refined),
                      "points": {k: int(n) for k, n in self.image_points.items()},
                      "offsets_mm": {k: _num(x) for k, x in self.image_offsets_mm.items()},
                      "d_mean_picked_only_fit_mm": _num(self.d_mean_picked_fit_mm)}
                if self.image_note:
                    ic["note"] = self.image_note
                d["image_contours"] = ic
            if self.image_match is not None:
                d["image_match"] = self.image_match.to_json()
        else:
            d["fit_mode"] = self.fit_mode
            d["reason"] = self.reason
        return d


@dataclass
class RelativePose:
    """Pose of ``level`` in its region's ``reference`` frame: rotation (intrinsic XYZ
    Euler, degrees) and translation (mm)."""

    level: str
    reference: str
    rotation_deg: np.ndarray
    translation_mm: np.ndarray
    #: SDs of the components (NaN when not estimated).
    rotation_sd_deg: np.ndarray = field(default_factory=lambda: np.full(3, NAN))
    translation_sd_mm: np.ndarray = field(default_factory=lambda: np.full(3, NAN))

    @property
    def components(self) -> np.ndarray:
        """``(6,)``: rx, ry, rz (deg), tx, ty, tz (mm)."""
        return np.r_[self.rotation_deg, self.translation_mm]

    def to_json(self) -> dict:
        return {"reference": self.reference, "rotation_deg": _vec(self.rotation_deg),
                "translation_mm": _vec(self.translation_mm), "rotation_sd_deg": _vec(self.rotation_sd_deg),
                "translation_sd_mm": _vec(self.translation_sd_mm)}

    @property
    def sd(self) -> np.ndarray:
        """``(6,)`` SDs in the order of :attr:`components`."""
        return np.r_[self.rotation_sd_deg, self.translation_sd_mm]


@dataclass
class RegionStats:
    """Error statistics of one region: ``mean``, ``sd`` (n − 1) and ``rmse``, each
    ``(6,)`` in the order rx, ry, rz (deg), tx, ty, tz (mm); NaN where undefined."""

    region: str
    reference: str
    levels: list[str]
    mean: np.ndarray
    sd: np.ndarray
    rmse: np.ndarray

    def to_json(self) -> dict:
        return {"reference": self.reference, "levels": list(self.levels),
                "mean": _vec(self.mean), "sd": _vec(self.sd), "rmse": _vec(self.rmse)}


@dataclass
class ViewCalibration:
    """How one view's camera was obtained (conventional system)."""

    view: str
    rms_px: float
    n_markers: int
    source: str             # "case" (detections in calibration.json) or "detected"
    max_px: float = NAN

    def to_json(self) -> dict:
        return {"reprojection_rms_px": _num(self.rms_px), "reprojection_max_px": _num(self.max_px),
                "markers": int(self.n_markers), "detections": self.source}


@dataclass
class CaseResult:
    """Everything ``results.json`` holds for one case."""

    case: str
    modality: str
    levels: dict                          # level -> LevelResult, cranial first
    relative: dict = field(default_factory=dict)      # level -> RelativePose
    errors: dict = field(default_factory=dict)        # level -> (6,) estimate − truth
    regions: dict = field(default_factory=dict)       # region -> RegionStats
    calibration: dict = field(default_factory=dict)   # view -> ViewCalibration
    geometry: dict = field(default_factory=dict)      # modality parameters, image sizes, spacing
    truth_source: str = ""                            # "truth.json", "ct", or ""
    software_version: str = ""
    created: str = ""                                 # ISO 8601, UTC
    seconds: float = NAN
    warnings: list = field(default_factory=list)
    #: The clinical parameters (:class:`spinereport.clinical.ClinicalResult`), or None.
    clinical: object = None

    @property
    def all_ok(self) -> bool:
        return all(r.status == "ok" for r in self.levels.values())

    def to_json(self) -> dict:
        d = {
            "format": FORMAT,
            "case": self.case,
            "modality": self.modality,
            "software": {"name": "spinereport", "version": self.software_version},
            "created": self.created,
            "seconds": _num(self.seconds),
            "geometry": self.geometry,
            "levels": {lv: r.to_json() for lv, r in self.levels.items()},
            "relative": {lv: r.to_json() for lv, r in self.relative.items()},
            "warnings": list(self.warnings),
        }
        if self.calibration:
            d["calibration"] = {v: c.to_json() for v, c in self.calibration.items()}
        if self.clinical is not None:
            d["clinical"] = self.clinical.to_json()
        if self.truth_source:
            d["truth"] = self.truth_source
            d["errors"] = {lv: {"rotation_deg": _vec(e[:3]), "translation_mm": _vec(e[3:])}
                           for lv, e in self.errors.items()}
            d["regions"] = {k: r.to_json() for k, r in self.regions.items()}
        return d


def public_mode(path, *, directory: bool) -> None:
    """Give a file or directory made by ``tempfile`` (0600/0700) the permissions an
    ordinary one would have under the process umask, so reports are readable by the
    people and web servers they are for."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if directory else 0o666) & ~umask)


def write_json_atomic(path, data) -> Path:
    """Write JSON to ``path`` through a temporary file in the same directory and a rename,
    so a reader never sees a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
            fh.write("\n")
        public_mode(tmp, directory=False)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
