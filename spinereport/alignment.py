"""Relative poses, errors and regional statistics (``CASE_FORMAT.md``, "Relative poses").

* ``T_rel = inverse(T_ref) @ T_i``; rotation as intrinsic XYZ Euler angles in degrees
  (``Rotation.from_matrix(R).as_euler("XYZ", degrees=True)``), translation the
  translation column of ``T_rel``, mm.
* Error of a component: estimate minus truth, angles wrapped to (−180°, 180°].
* Per region and component: mean, SD (n − 1) and RMSE, in the order
  rx, ry, rz (deg), tx, ty, tz (mm). NaN where undefined (no level, or one level for SD).
* With the poses' covariances, each relative pose's SD per component, propagated
  linearly from both the level's and its reference's fit
  (:func:`spinereport.uncertainty.propagate`); NaN without.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .levels import REGIONS, region_members
from .results import RegionStats, RelativePose
from .uncertainty import linear_cov, perturbed, sd_of

__all__ = ["relative_pose", "relative_poses", "relative_pose_cov", "wrap_deg", "pose_errors", "region_stats"]


def relative_pose(T_ref: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rotation_deg (3,), translation_mm (3,))`` of ``T`` in the frame of ``T_ref``."""
    rel = np.linalg.solve(np.asarray(T_ref, float), np.asarray(T, float))
    rot = Rotation.from_matrix(rel[:3, :3]).as_euler("XYZ", degrees=True)
    return rot, rel[:3, 3].copy()


def _relative_batch(T_ref, T) -> np.ndarray:
    """``(k, 6)`` relative-pose components of ``T (k, 4, 4)`` in ``T_ref (k, 4, 4)``."""
    rel = np.linalg.solve(T_ref, T)
    return np.c_[Rotation.from_matrix(rel[:, :3, :3]).as_euler("XYZ", degrees=True), rel[:, :3, 3]]


def relative_pose_cov(T_ref, cov_ref, T, cov) -> np.ndarray:
    """Covariance ``(6, 6)`` of the relative-pose components of ``T`` against ``T_ref``
    from both poses' covariances (independent fits), linearised; NaN where either is
    missing."""
    if cov_ref is None or cov is None:
        return np.full((6, 6), np.nan)
    T_ref, T = np.asarray(T_ref, dtype=np.float64), np.asarray(T, dtype=np.float64)
    per = [360.0, 360.0, 360.0, 0.0, 0.0, 0.0]
    moved_ref = _relative_batch(perturbed(T_ref), np.broadcast_to(T, (12, 4, 4)))
    moved = _relative_batch(np.broadcast_to(T_ref, (12, 4, 4)), perturbed(T))
    return linear_cov(moved_ref, cov_ref, periods=per) + linear_cov(moved, cov, periods=per)


def relative_poses(poses: dict, references: dict, *, covariances: dict | None = None) -> dict:
    """Relative pose of every level of a region whose reference has a pose.

    Parameters
    ----------
    poses : dict level -> (4, 4)
        Poses (local → world) of the levels that have one.
    references : dict region -> level
    covariances : dict level -> (6, 6), optional
        The poses' covariances (fit parameters about each pose); gives the SDs.

    Returns
    -------
    dict level -> RelativePose, cranial first within each region.
    """
    out = {}
    for region in REGIONS:
        ref = references[region]
        if ref not in poses:
            continue
        for lv in region_members(region, ref, poses):
            rot, tr = relative_pose(poses[ref], poses[lv])
            rp = RelativePose(lv, ref, rot, tr)
            if covariances:
                sd = sd_of(relative_pose_cov(poses[ref], covariances.get(ref), poses[lv], covariances.get(lv)))
                rp.rotation_sd_deg, rp.translation_sd_mm = sd[:3], sd[3:]
            out[lv] = rp
    return out


def wrap_deg(a):
    """Angles wrapped to (−180, 180]."""
    a = np.asarray(a, float)
    w = np.mod(a + 180.0, 360.0) - 180.0
    return np.where(w == -180.0, 180.0, w)


def pose_errors(estimated: dict, truth: dict) -> dict:
    """Estimate − truth per level present in both, ``(6,)`` arrays (angles wrapped)."""
    out = {}
    for lv, est in estimated.items():
        if lv in truth:
            e = est.components - truth[lv].components
            e[:3] = wrap_deg(e[:3])
            out[lv] = e
    return out


def region_stats(errors: dict, references: dict, relative: dict) -> dict:
    """Mean, SD (n − 1) and RMSE of the errors per region (see the module docstring)."""
    out = {}
    for region in REGIONS:
        ref = references[region]
        lvs = [lv for lv in region_members(region, ref, errors) if relative.get(lv) is not None
               and relative[lv].reference == ref]
        if not lvs:
            continue
        E = np.array([errors[lv] for lv in lvs])
        n = len(E)
        mean = E.mean(axis=0)
        sd = E.std(axis=0, ddof=1) if n > 1 else np.full(6, np.nan)
        rmse = np.sqrt((E ** 2).mean(axis=0))
        out[region] = RegionStats(region, ref, lvs, mean, sd, rmse)
    return out
