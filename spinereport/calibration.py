"""The cameras of a case: EOS from its parameters, the rotating-table system by DLT.

:func:`build_cameras` is the acquisition-geometry stage of the pipeline: it takes a
:class:`~spinereport.case.Case` and returns an :class:`Acquisition` holding one camera per
view (objects with ``project`` and ``depth``, see :mod:`spinereport.geometry`) and, for
the conventional system, the calibration quality of each view.

Where calibration.json has no detections for a view, the markers are found in that
radiograph by :func:`spinereport.markers.find_markers`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .case import VIEWS, Case, CaseError
from .geometry import EOSView, dlt
from .results import ViewCalibration

__all__ = ["Acquisition", "build_cameras", "MAX_RMS_PX"]

#: A DLT whose reprojection RMS exceeds this (pixels) is not trusted.
MAX_RMS_PX = 3.0


@dataclass
class Acquisition:
    """Cameras by view, and how each was calibrated (empty for EOS)."""

    cameras: dict
    calibration: dict = field(default_factory=dict)   # view -> ViewCalibration
    detections: dict = field(default_factory=dict)    # view -> {id: (2,) px} used


def build_cameras(case: Case, *, max_rms_px: float = MAX_RMS_PX) -> Acquisition:
    """Cameras of both views of ``case``.

    Raises
    ------
    CaseError
        When a view cannot be calibrated (too few or coplanar markers, markers not
        found, a reprojection error above ``max_rms_px``).
    """
    if case.modality == "eos":
        e = case.eos
        cams = {
            view: EOSView(view, e["source_to_detector_mm"], e["source_to_isocenter_mm"],
                          e[f"{view}_center_column"], case.images[view].shape[0], case.spacing_mm)
            for view in VIEWS
        }
        return Acquisition(cams)

    cams, cal, used = {}, {}, {}
    for view in VIEWS:
        det = case.detections.get(view) or {}
        source = "case"
        if not det:
            from .markers import MarkerError, find_markers

            try:
                det = find_markers(case.images[view], case.markers, spacing_mm=case.spacing_mm,
                                   view=view, hints=case.calibration_hints)
            except MarkerError as exc:
                raise CaseError(f"{case.image_files[view].name}: markers not found for the {view} view "
                                f"calibration ({exc})") from None
            source = "detected"
        ids = sorted(det)
        where = "calibration.json" if source == "case" else case.image_files[view].name
        try:
            res = dlt(np.array([case.markers[i] for i in ids]).reshape(-1, 3),
                      np.array([det[i] for i in ids]).reshape(-1, 2), ids=ids)
        except ValueError as exc:
            raise CaseError(f"{where}: {view} view cannot be calibrated: {exc}") from None
        if res.rms_px > max_rms_px:
            raise CaseError(
                f"{where}: {view} view DLT reprojection RMS is {res.rms_px:.2f} px "
                f"(limit {max_rms_px:.1f} px); check the marker coordinates and detections "
                f"(worst: {ids[int(np.argmax(res.residuals_px))]} at {res.residuals_px.max():.1f} px)")
        cams[view] = res.camera
        cal[view] = ViewCalibration(view, res.rms_px, len(ids), source, float(res.residuals_px.max()))
        used[view] = det
    return Acquisition(cams, cal, used)
