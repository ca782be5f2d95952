"""Spine assembly: stacking vertebrae into a posture.

A posture gives each level an orientation (sagittal inclination, lateral bend, axial
turn) and stacks the bodies with their discs as gaps, from L5 (or the lowest level
asked for) upward. Poses are anatomical local -> posture space (RAS, mm), 4×4, with the
L5 body centre at the origin (whichever levels are asked for).

Sagittal shape: the cranial axis of each body leans anteriorly by an inclination that
changes by a constant step per level within each region, so that the lumbar (L1-L5)
lordosis, thoracic (T1-T12) kyphosis and cervical (C3-C7) lordosis have the asked-for
totals (angles between the end vertebrae of each region). Scoliosis: a lateral bend
whose inclination follows a cosine over T5-L3 and returns to
zero over a few levels beyond,, with Cobb angle ``scoliosis_deg`` between
the end vertebrae, and an axial rotation peaking at the apex (``axial_rotation_deg``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..levels import LEVELS, level_index, parse_levels

__all__ = ["Posture", "STANDING", "SUPINE", "spine_poses", "parse_levels"]


@dataclass(frozen=True)
class Posture:
    """Shape of a spine, degrees.

    Attributes
    ----------
    lumbar_lordosis_deg, thoracic_kyphosis_deg, cervical_lordosis_deg : float
        Region totals (positive = the usual direction).
    l5_inclination_deg : float
        Anterior lean of L5's cranial axis from vertical.
    scoliosis_deg : float
        Cobb angle of a right thoracolumbar curve (0 = none).
    axial_rotation_deg : float
        Axial turn of the apical vertebra (0 = none).
    """

    lumbar_lordosis_deg: float = 45.0
    thoracic_kyphosis_deg: float = 40.0
    cervical_lordosis_deg: float = 25.0
    l5_inclination_deg: float = 22.0
    scoliosis_deg: float = 0.0
    axial_rotation_deg: float = 0.0


STANDING = Posture()
#: The flatter shape of a supine CT.
SUPINE = Posture(lumbar_lordosis_deg=35.0, thoracic_kyphosis_deg=30.0,
                 cervical_lordosis_deg=15.0, l5_inclination_deg=18.0)


def _inclinations(posture: Posture):
    """Per level (C1..L5): anterior inclination, lateral bend, axial turn (deg)."""
    inc = np.zeros(len(LEVELS))
    i = {lv: level_index(lv) for lv in LEVELS}
    inc[i["L5"]] = posture.l5_inclination_deg
    step_l = posture.lumbar_lordosis_deg / 4.0
    for k in range(i["L4"], i["L1"] - 1, -1):
        inc[k] = inc[k + 1] - step_l
    step_t = posture.thoracic_kyphosis_deg / 11.0
    inc[i["T12"]] = inc[i["L1"]] - 3.0
    for k in range(i["T11"], i["T1"] - 1, -1):
        inc[k] = inc[k + 1] + step_t
    step_c = posture.cervical_lordosis_deg / 4.0
    inc[i["C7"]] = inc[i["T1"]] - 3.0
    for k in range(i["C6"], -1, -1):
        inc[k] = inc[k + 1] - step_c
    lat = np.zeros(len(LEVELS))
    axial = np.zeros(len(LEVELS))
    a, b = i["T5"], i["L3"]
    for k in range(a, b + 1):
        u = (k - a) / (b - a)                  # 0 .. 1 over the curve
        lat[k] = 0.5 * posture.scoliosis_deg * np.cos(np.pi * u)
        axial[k] = posture.axial_rotation_deg * np.sin(np.pi * u)
    for k in range(0, a):                      # compensating return above the curve
        lat[k] = lat[a] * max(0.0, 1.0 - (a - k) / 4.0)
    for k in range(b + 1, len(LEVELS)):        # and below it
        lat[k] = lat[b] * max(0.0, 1.0 - (k - b) / 2.0)
    return inc, lat, axial


def spine_poses(vertebrae: dict, posture: Posture) -> dict:
    """Anatomical local -> posture-space poses of the given vertebrae.

    Parameters
    ----------
    vertebrae : dict level -> :class:`~spinereport.sim.anatomy.Vertebra`
        Contiguous or not; gaps are filled with the heights of the missing levels'
        morphometry.
    posture : Posture

    Returns
    -------
    dict level -> (4, 4) float64
    """
    from .anatomy import morphometry

    if not vertebrae:
        raise ValueError("no vertebrae to assemble")
    names = sorted(vertebrae, key=level_index)
    inc, lat, axial = _inclinations(posture)
    top, bottom = level_index(names[0]), level_index("L5")

    def rot(k):
        # anterior lean: rotation about +X by -inc (turns +Z toward +Y); lateral bend
        # about +Y; axial turn about the body's own Z.
        return Rotation.from_euler("XYZ", [-inc[k], lat[k], axial[k]], degrees=True).as_matrix()

    def dims(k):
        lv = LEVELS[k]
        if lv in vertebrae:
            return vertebrae[lv].height_mm, vertebrae[lv].disc_below_mm
        m = morphometry(lv)
        return m.vbh, m.disc

    poses = {}
    p = np.zeros(3)
    for k in range(bottom, top - 1, -1):
        if k < bottom:
            h_lo, disc = dims(k + 1)
            h_up, _ = dims(k)
            R_lo, R_up = rot(k + 1), rot(k)
            mid = Rotation.from_matrix(np.stack([R_lo, R_up])).mean().as_matrix()
            p = p + R_lo @ [0, 0, h_lo / 2] + mid @ [0, 0, disc] + R_up @ [0, 0, h_up / 2]
        T = np.eye(4)
        T[:3, :3] = rot(k)
        T[:3, 3] = p
        if LEVELS[k] in vertebrae:
            poses[LEVELS[k]] = T
    return poses
