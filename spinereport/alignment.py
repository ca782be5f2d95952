"""Relative poses, errors and regional statistics (``CASE_FORMAT.md``, "Relative poses").

* ``T_rel = inverse(T_ref) @ T_i``; rotation as intrinsic XYZ Euler angles in degrees
  (``Rotation.from_matrix(R).as_euler("XYZ", degrees=True)``), translation the
  translation column of ``T_rel``, mm.
* Error of a component: estimate minus truth, angles wrapped to (−180°, 180°].
* Per region and component: mean, SD (n − 1) and RMSE, in the order
  rx, ry, rz (deg), tx, ty, tz (mm). NaN where undefined (no level, or one level for SD).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .levels import REGIONS, region_members
from .results import RegionStats, RelativePose

__all__ = ["relative_pose", "relative_poses", "wrap_deg", "pose_errors", "region_stats"]


def relative_pose(T_ref: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rotation_deg (3,), translation_mm (3,))`` of ``T`` in the frame of ``T_ref``."""
    rel = np.linalg.solve(np.asarray(T_ref, float), np.asarray(T, float))
    rot = Rotation.from_matrix(rel[:3, :3]).as_euler("XYZ", degrees=True)
    return rot, rel[:3, 3].copy()


def relative_poses(poses: dict, references: dict) -> dict:
    """Relative pose of every level of a region whose reference has a pose.

    Parameters
    ----------
    poses : dict level -> (4, 4)
        Poses (local → world) of the levels that have one.
    references : dict region -> level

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
            out[lv] = RelativePose(lv, ref, rot, tr)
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
