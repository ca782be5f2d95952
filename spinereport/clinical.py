"""Clinical parameters of a spine from its vertebrae's poses: Cobb, kyphosis, lordosis,
axial rotation, intervertebral angles, the plane of maximum curvature; the change from
the supine CT to standing.

Stage: after the relative poses (:mod:`spinereport.alignment`), before the report. Pure
numerics: poses in, result records out; no I/O.

Inputs
------
``poses``: level -> 4×4, local → world (the fitted standing poses, or the CT frames for
the supine spine). ``anatomical``: level -> 4×4, **local-anatomical → local** (the
anatomical frame of the level in its own local frame; a level without one takes the
identity, i.e. the local frame's axes). A level's anatomical axes in the world are the
columns of ``R = (pose @ anatomical)[:3, :3]``: X lateral (right +), Y anterior,
Z cranial. Its body centre is the pose's translation (the local origin).

Definitions (degrees; ``wrap`` puts a difference into (−180°, 180°])
-------------------------------------------------------------------
* **Patient's world**: the world axes turned about Z by the quarter turn ``q`` (0, 90,
  180 or 270°) that brings the mean of the levels' anatomical Y axes, projected on the
  horizontal plane, nearest to +Y: with ``θ = atan2(Ȳ_y, Ȳ_x)``,
  ``q = 90 · round((θ − 90) / 90) mod 360``; axes and centres are expressed in it by
  ``Rz(q)ᵀ``.
* **Per level** (axes in the patient's world): ``coronal = atan2(X_z, X_x)``;
  ``sagittal = atan2(−Y_z, Y_y)`` (positive when tilted forward); ``axial = atan2(Y_x,
  Y_y)`` (positive when the anterior axis turns toward the patient's right, clockwise
  seen from above).
* **Cobb** (main curve): over all pairs of levels ``u`` above ``l``, the largest
  ``|wrap(coronal(u) − coronal(l))|`` (the first such pair, cranial first, on a tie);
  ``upper``, ``lower`` = ``u``, ``l``. ``apex``: of the levels strictly between them, the
  one whose body centre lies furthest (perpendicular distance, patient X–Z plane) from
  the line through the end vertebrae's centres; ``side``: ``right`` when the apex lies
  on the +X side of that line, else ``left``. **Secondary curves**: the largest Cobb
  among the levels from the top down to ``upper`` (inclusive), and from ``lower``
  (inclusive) down to the bottom, each listed when at least 10°. With covariances, each
  curve also gives the share of the pose draws (below) that choose its ends and apex,
  and the other ends they choose in at least :data:`MIN_OTHER_ENDS_SHARE` of them.
* ``kyphosis_T4_T12 = wrap(sagittal(T4) − sagittal(T12))``, ``kyphosis_T1_T12``
  likewise; ``lordosis_L1_L5 = wrap(sagittal(L5) − sagittal(L1))``.
* ``apical_axial_rotation = (wrap(axial(apex) − axial(upper)) + wrap(axial(apex) −
  axial(lower))) / 2`` for the main curve.
* **Intervertebral**, keyed by the upper level ``u`` of each pair of adjacent levels
  (``l`` the next level down, both present): ``Rotation.from_matrix(R_lᵀ R_u)
  .as_euler("XYZ", degrees=True)`` = ``flexion`` (about the lower level's X axis,
  right-handed: positive turns the upper level's cranial axis backward, i.e.
  extension), ``lateral_bending`` (about Y: positive turns it toward the right, +X) and
  ``axial`` (about Z: positive counter-clockwise seen from above, the anterior axis
  toward the left; the opposite sense of the per-level ``axial``).
* **Plane of maximum curvature** of the main curve: for a vertical plane at orientation
  ``α`` (its horizontal direction ``h = (sin α, cos α, 0)`` in the patient's world: ``α``
  measured about Z from the sagittal plane toward the patient's right, so 90° is the
  frontal plane), each end vertebra's tilt in it is ``atan2(a·ẑ, a·h)`` with
  ``a = sin α X + cos α Y`` (its own horizontal axis in that direction); the Cobb in it
  is ``|wrap(tilt_u − tilt_l)|``. The plane is the ``α`` in [0°, 180°) where that is
  largest (0.5° grid, refined by a bounded scalar search); at 90° it is the coronal
  Cobb, so it is never smaller.

Uncertainty: with ``covariances`` (level -> 6×6, the fit's parameters about each pose,
:mod:`spinereport.uncertainty`; the levels' fits independent), the per-level angles, the
sagittal curves and the intervertebral angles get their SD by linear propagation through
their formulas; the parameters that depend on which levels are the ends and the apex
(the Cobb angles, the apical axial rotation, the plane of maximum curvature) get theirs
from :data:`CURVE_DRAWS` draws of all the poses from their covariances, each draw
choosing its own ends and apex (a seeded stream: the same case gives the same SDs), so
that two near-equal candidates for an end vertebra show in the SD. Their SDs are taken
about the estimate. The apical rotation's and the plane's (orientation and Cobb) are the
95th percentile of the draws' absolute difference from it, over 1.96: the SD of the
normal error with the same 95 % interval. A change of end vertebra or apex moves these
by a step (a neighbour's axial rotation, another plane), so their draws are a narrow
peak with steps beside it; an RMS would spread those steps over every case where the
draws switch at all, while the quantile counts them only where the draws take them often
enough to matter. (The plane's Cobb is a maximum over orientations of the end
vertebrae's relative tilt, which the kyphosis between them keeps far from zero, so it is
not biased as a maximum over noisy pairs is.) A coronal Cobb angle's SD is
``sqrt(SD_draws² + (k b)²)``, ``b`` the draws' mean excess over the estimate and ``k``
:data:`MAXIMUM_BIAS_FACTOR`. A maximum over pairs of noisy tilts is biased upward (most
on a straight spine), and the draws repeat only part of that bias on top of an estimate
that has already taken its largest noisy pair. On simulated tilts (5–24 levels, noise
0.1–1°) that covers the error 90–95 % of the time on straight spines and 93–97.5 % on
curved or naturally uneven ones, against 50–89 % for the draws' spread alone. The
quarter turn is held. Without covariances, SDs are NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .alignment import relative_pose, relative_pose_cov
from .levels import REGIONS, level_index, region_members, sort_levels
from .uncertainty import linear_cov, perturbed, sd_of

__all__ = ["Angle", "LevelAngles", "OtherEnds", "Curve", "Intervertebral", "PlaneOfMaximumCurvature", "SpineParameters",
           "LevelChange", "ClinicalResult", "quarter_turn", "patient_rotations", "level_angles", "cobb_curve",
           "plane_of_maximum_curvature", "spine_parameters", "scalar_parameters", "posture_change",
           "parameter_errors", "wrap", "anatomical_frames", "clinical_result", "ANATOMICAL_SOURCES",
           "MIN_SECONDARY_DEG", "MIN_OTHER_ENDS_SHARE", "HEADLINE"]

NAN = float("nan")
#: Secondary curves are listed from this Cobb angle up (degrees).
MIN_SECONDARY_DEG = 10.0
#: The headline parameters (batch index, summary.json), as attribute names of SpineParameters.
HEADLINE = ("cobb", "kyphosis_T4_T12", "lordosis_L1_L5", "apical_axial_rotation")


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def wrap(a):
    """Angles (deg) wrapped into (−180, 180]."""
    w = np.mod(np.asarray(a, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(w == -180.0, 180.0, w)


# ---------------------------------------------------------------- records

@dataclass(frozen=True)
class Angle:
    """A value in degrees and its SD (NaN where not estimated)."""

    deg: float = NAN
    sd: float = NAN

    def to_json(self) -> dict:
        return {"deg": _num(self.deg), "sd": _num(self.sd)}


@dataclass(frozen=True)
class LevelAngles:
    """A level's coronal and sagittal tilt and axial rotation in the patient's world."""

    coronal: Angle = Angle()
    sagittal: Angle = Angle()
    axial: Angle = Angle()

    def to_json(self) -> dict:
        return {"coronal": self.coronal.to_json(), "sagittal": self.sagittal.to_json(),
                "axial": self.axial.to_json()}


@dataclass(frozen=True)
class OtherEnds:
    """End vertebrae and apex that the pose draws choose instead of the estimate's, in
    ``share`` of the draws; ``apical_deg`` the apical axial rotation (degrees) at the
    estimated poses with those ends (main curve only, else NaN)."""

    upper: str
    lower: str
    apex: str
    share: float
    apical_deg: float = NAN

    def to_json(self) -> dict:
        return {"upper": self.upper, "lower": self.lower, "apex": self.apex, "share": _num(self.share),
                "apical_axial_rotation_deg": _num(self.apical_deg)}


@dataclass(frozen=True)
class Curve:
    """A coronal curve: its Cobb angle (``deg``, ``sd``), end vertebrae, apex and convex
    side (``"right"``/``"left"``; empty strings where undefined). ``ends_share``: the
    share of the pose draws that choose the same ends and apex (NaN without covariances);
    ``other_ends``: the others they choose in at least :data:`MIN_OTHER_ENDS_SHARE` of
    them, most frequent first."""

    deg: float = NAN
    sd: float = NAN
    upper: str = ""
    lower: str = ""
    apex: str = ""
    side: str = ""
    ends_share: float = NAN
    other_ends: tuple = ()

    def to_json(self) -> dict:
        return {"deg": _num(self.deg), "sd": _num(self.sd), "upper": self.upper, "lower": self.lower,
                "apex": self.apex, "side": self.side, "ends_share": _num(self.ends_share),
                "other_ends": [o.to_json() for o in self.other_ends]}


@dataclass(frozen=True)
class Intervertebral:
    """Rotation of ``upper`` in the anatomical frame of ``lower`` (intrinsic X-Y-Z)."""

    upper: str
    lower: str
    flexion: Angle = Angle()
    lateral_bending: Angle = Angle()
    axial: Angle = Angle()

    def to_json(self) -> dict:
        return {"lower": self.lower, "flexion": self.flexion.to_json(),
                "lateral_bending": self.lateral_bending.to_json(), "axial": self.axial.to_json()}


@dataclass(frozen=True)
class PlaneOfMaximumCurvature:
    """Orientation ``α`` of the main curve's plane of maximum curvature (deg from the
    sagittal plane about Z toward the patient's right, [0, 180)) and its Cobb angle."""

    orientation: Angle = Angle()
    cobb: Angle = Angle()

    def to_json(self) -> dict:
        return {"orientation": self.orientation.to_json(), "cobb": self.cobb.to_json()}


@dataclass(frozen=True)
class SpineParameters:
    """The clinical parameters of one posture (standing, supine or truth)."""

    quarter_turn_deg: float = NAN
    levels: dict = field(default_factory=dict)            # level -> LevelAngles, cranial first
    cobb: Curve = Curve()
    curves: tuple = ()                                     # secondary Curves: above, below
    kyphosis_T4_T12: Angle = Angle()
    kyphosis_T1_T12: Angle = Angle()
    lordosis_L1_L5: Angle = Angle()
    apical_axial_rotation: Angle = Angle()
    intervertebral: dict = field(default_factory=dict)    # upper level -> Intervertebral
    plane_of_maximum_curvature: PlaneOfMaximumCurvature = PlaneOfMaximumCurvature()

    def to_json(self) -> dict:
        cobb = self.cobb.to_json()
        cobb["curves"] = [c.to_json() for c in self.curves]
        return {
            "patient_world": {"quarter_turn_deg": _num(self.quarter_turn_deg)},
            "levels": {lv: a.to_json() for lv, a in self.levels.items()},
            "cobb": cobb,
            "kyphosis_T4_T12": self.kyphosis_T4_T12.to_json(),
            "kyphosis_T1_T12": self.kyphosis_T1_T12.to_json(),
            "lordosis_L1_L5": self.lordosis_L1_L5.to_json(),
            "apical_axial_rotation": self.apical_axial_rotation.to_json(),
            "intervertebral": {lv: iv.to_json() for lv, iv in self.intervertebral.items()},
            "plane_of_maximum_curvature": self.plane_of_maximum_curvature.to_json(),
        }


@dataclass(frozen=True)
class LevelChange:
    """A level's change from the supine CT to standing.

    ``standing`` and ``supine``: its pose relative to its region's ``reference``
    (``(6,)``: intrinsic XYZ rotation deg, translation mm, as ``results.json``
    ``relative``); ``change`` = standing − supine (angles wrapped), ``change_sd`` its SD
    (the standing pose's; the CT frames are taken as exact). ``intervertebral``: the
    change of the level's intervertebral angles (flexion, lateral bending, axial), when
    it has them in both postures. NaN where missing.
    """

    level: str
    reference: str = ""
    standing: np.ndarray = field(default_factory=lambda: np.full(6, NAN))
    supine: np.ndarray = field(default_factory=lambda: np.full(6, NAN))
    change: np.ndarray = field(default_factory=lambda: np.full(6, NAN))
    change_sd: np.ndarray = field(default_factory=lambda: np.full(6, NAN))
    intervertebral: Intervertebral | None = None

    def to_json(self) -> dict:
        v = lambda a: [_num(x) for x in a]  # noqa: E731
        d = {"reference": self.reference,
             "standing": {"rotation_deg": v(self.standing[:3]), "translation_mm": v(self.standing[3:])},
             "supine": {"rotation_deg": v(self.supine[:3]), "translation_mm": v(self.supine[3:])},
             "rotation_deg": v(self.change[:3]), "translation_mm": v(self.change[3:]),
             "rotation_sd_deg": v(self.change_sd[:3]), "translation_sd_mm": v(self.change_sd[3:])}
        if self.intervertebral is not None:
            iv = self.intervertebral
            d["intervertebral"] = {"lower": iv.lower, "flexion": iv.flexion.to_json(),
                                   "lateral_bending": iv.lateral_bending.to_json(), "axial": iv.axial.to_json()}
        return d


@dataclass
class ClinicalResult:
    """Everything of ``results.json`` ``clinical``.

    ``standing`` the fitted spine's parameters; ``supine`` the CT's (None when the
    models do not share one CT space); ``truth`` those of the true standing poses
    (None without a truth.json); ``errors`` estimate − truth of the headline and every
    other scalar parameter (name -> deg, :func:`parameter_errors`); ``change`` level ->
    LevelChange.
    """

    standing: SpineParameters
    supine: SpineParameters | None = None
    truth: SpineParameters | None = None
    errors: dict = field(default_factory=dict)
    change: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = self.standing.to_json()
        d["supine"] = self.supine.to_json() if self.supine is not None else None
        d["change"] = {lv: c.to_json() for lv, c in self.change.items()}
        if self.truth is not None:
            d["truth"] = self.truth.to_json()
            d["errors"] = {k: _num(v) for k, v in self.errors.items()}
        return d


# ---------------------------------------------------------------- geometry

def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _anatomical_poses(poses: dict, anatomical: dict) -> dict:
    out = {}
    for lv, T in poses.items():
        A = anatomical.get(lv)
        out[lv] = np.asarray(T, dtype=np.float64) @ (np.eye(4) if A is None else np.asarray(A, dtype=np.float64))
    return out


def quarter_turn(rotations) -> float:
    """The quarter turn (0, 90, 180 or 270°) about Z that brings the mean anatomical Y
    axis of ``rotations`` ``(n, 3, 3)`` (anatomical → world), projected on the horizontal
    plane, nearest to +Y."""
    R = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    y = R[:, :, 1].mean(axis=0)
    theta = math.degrees(math.atan2(y[1], y[0]))
    return float((90.0 * math.floor((theta - 90.0) / 90.0 + 0.5)) % 360.0)


def patient_rotations(rotations, turn_deg: float) -> np.ndarray:
    """Rotations (anatomical → world) expressed in the patient's world: ``Rz(q)ᵀ R``."""
    return _rz(turn_deg).T @ np.asarray(rotations, dtype=np.float64)


def level_angles(R) -> np.ndarray:
    """``(..., 3)`` coronal, sagittal, axial (deg) of anatomical axes ``R (..., 3, 3)``
    given in the patient's world (module docstring)."""
    R = np.asarray(R, dtype=np.float64)
    X, Y = R[..., :, 0], R[..., :, 1]
    return np.degrees(np.stack([np.arctan2(X[..., 2], X[..., 0]),
                                np.arctan2(-Y[..., 2], Y[..., 1]),
                                np.arctan2(Y[..., 0], Y[..., 1])], axis=-1))


def _pairs_best(D, allowed):
    """Per sample, the largest ``D (S, n, n)`` over the allowed pairs ``u < l``
    (``allowed`` broadcastable to D), the first in cranial order on a tie: ``(value,
    u, l)``, value −1 where no pair is allowed."""
    S, n = D.shape[:2]
    iu = np.triu(np.ones((n, n), bool), 1)
    M = np.where(allowed & iu, D, -1.0).reshape(S, n * n)
    k = M.argmax(axis=1)
    return M[np.arange(S), k], k // n, k % n


def _apical(apex, upper, lower):
    """The apical axial rotation from the axial rotations (deg) of the apex and the ends."""
    return 0.5 * (wrap(apex - upper) + wrap(apex - lower))


def _curve_set(ang, cen, R):
    """The coronal curves of ``S`` spines at once (the module docstring's definitions).

    ``ang (S, n, 3)`` per-level angles, ``cen (S, n, 3)`` body centres and ``R (S, n, 3,
    3)`` anatomical axes, all in the patient's world, levels cranial first. Returns a
    dict of ``(S,)`` arrays: ``cobb``, ``u``, ``l``, ``apex`` (−1: none), ``side`` (+1
    right, −1 left, 0 none), ``apical``, ``pmc_alpha``, ``pmc_cobb``, and for the curves
    above and below the main one ``above``, ``above_u``, ``above_l``, ``below``, ...
    (value −1 where there is none)."""
    S, n = ang.shape[:2]
    rows = np.arange(S)
    cor = ang[..., 0]
    D = np.abs(wrap(cor[:, :, None] - cor[:, None, :]))
    cobb, u, lo = _pairs_best(D, np.ones((1, n, n), bool))
    k = np.arange(n)

    def apex_of(u, lo):
        a, b = cen[rows, u][:, [0, 2]], cen[rows, lo][:, [0, 2]]
        d = b - a
        norm = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
        p = cen[..., [0, 2]] - a[:, None, :]
        perp = np.abs(p[..., 0] * d[:, None, 1] - p[..., 1] * d[:, None, 0]) / norm[:, None]
        between = (k[None, :] > u[:, None]) & (k[None, :] < lo[:, None])
        ap = np.where(between, perp, -1.0).argmax(axis=1)
        has = between.any(axis=1)
        c = cen[rows, ap]
        t = np.divide(c[:, 2] - a[:, 1], d[:, 1], out=np.zeros(S), where=d[:, 1] != 0)
        dx = c[:, 0] - (a[:, 0] + t * d[:, 0])
        return np.where(has, ap, -1), np.where(has, np.where(dx > 0, 1, -1), 0)

    apex, side = apex_of(u, lo)
    ax = ang[..., 2]
    am = np.maximum(apex, 0)
    apical = _apical(ax[rows, am], ax[rows, u], ax[rows, lo])
    apical = np.where(apex >= 0, apical, np.nan)
    alpha, pmc = _pmc(R[rows, u], R[rows, lo])
    out = {"cobb": cobb, "u": u, "l": lo, "apex": apex, "side": side, "apical": apical,
           "pmc_alpha": alpha, "pmc_cobb": pmc}
    for name, allowed in (("above", k[None, None, :] <= u[:, None, None]),
                          ("below", k[None, :, None] >= lo[:, None, None])):
        val, a, b = _pairs_best(D, allowed)
        ap, sd = apex_of(a, b)
        out.update({name: val, f"{name}_u": a, f"{name}_l": b, f"{name}_apex": ap, f"{name}_side": sd})
    return out


def cobb_curve(names, coronal, centres, *, i0: int = 0, i1: int | None = None):
    """The largest coronal curve among the levels ``names[i0..i1]`` (cranial first):
    ``(deg, u, l, apex, side)`` with indices into ``names`` (apex None and side ""
    without a level between the ends); None with fewer than two levels."""
    n = len(names)
    i1 = n - 1 if i1 is None else i1
    if i1 - i0 < 1:
        return None
    m = i1 - i0 + 1
    ang = np.zeros((1, m, 3))
    ang[0, :, 0] = np.asarray(coronal, dtype=np.float64)[i0:i1 + 1]
    cen = np.asarray(centres, dtype=np.float64)[i0:i1 + 1][None]
    c = _curve_set(ang, cen, np.broadcast_to(np.eye(3), (1, m, 3, 3)))
    apex = int(c["apex"][0])
    return (float(c["cobb"][0]), int(c["u"][0]) + i0, int(c["l"][0]) + i0, apex + i0 if apex >= 0 else None,
            {1: "right", -1: "left"}.get(int(c["side"][0]), ""))


#: The plane of maximum curvature is searched on this grid of orientations (deg), then
#: refined by a parabola through the best point and its neighbours.
PMC_GRID_DEG = 0.25


def _tilts(R, alpha):
    """``(S, G)`` tilt (deg) in the vertical plane at each orientation ``alpha (G,)`` of
    the axes ``R (S, 3, 3)``."""
    a = np.radians(alpha)
    s, c = np.sin(a), np.cos(a)
    X, Y = R[:, :, 0], R[:, :, 1]                            # (S, 3)
    ax = s[None, :, None] * X[:, None, :] + c[None, :, None] * Y[:, None, :]
    return np.degrees(np.arctan2(ax[..., 2], ax[..., 0] * s[None] + ax[..., 1] * c[None]))


def _tilt_at(R, alpha):
    """``(S,)`` tilt (deg) of the axes ``R (S, 3, 3)`` in the plane at ``alpha (S,)``."""
    a = np.radians(alpha)
    s, c = np.sin(a), np.cos(a)
    ax = s[:, None] * R[:, :, 0] + c[:, None] * R[:, :, 1]
    return np.degrees(np.arctan2(ax[:, 2], ax[:, 0] * s + ax[:, 1] * c))


def _pmc(Ru, Rl):
    """Orientation and Cobb angle of the plane of maximum curvature of ``S`` pairs of
    end vertebrae ``Ru``, ``Rl (S, 3, 3)``: ``(alpha (S,), cobb (S,))``."""
    grid = np.arange(0.0, 180.0, PMC_GRID_DEG)
    v = np.abs(wrap(_tilts(Ru, grid) - _tilts(Rl, grid)))             # (S, G); alpha has period 180
    k = v.argmax(axis=1)
    r = np.arange(len(k))
    y0, y1, y2 = v[r, (k - 1) % len(grid)], v[r, k], v[r, (k + 1) % len(grid)]
    den = y0 - 2 * y1 + y2
    off = np.clip(np.divide(0.5 * (y0 - y2), den, out=np.zeros(len(k)), where=den < 0), -0.5, 0.5)
    alpha = np.mod(grid[k] + off * PMC_GRID_DEG, 180.0)
    best = np.abs(wrap(_tilt_at(Ru, alpha) - _tilt_at(Rl, alpha)))
    worse = best < y1                                      # keep the grid's point then
    return np.where(worse, grid[k], alpha), np.where(worse, y1, best)


def plane_of_maximum_curvature(Ru, Rl) -> tuple[float, float]:
    """``(α, Cobb)`` of the plane of maximum curvature between two end vertebrae whose
    anatomical axes ``Ru``, ``Rl`` (3, 3) are given in the patient's world."""
    a, c = _pmc(np.asarray(Ru, dtype=np.float64)[None], np.asarray(Rl, dtype=np.float64)[None])
    return float(a[0]), float(c[0])


# ---------------------------------------------------------------- parameters

#: Draws of the poses from their covariances for the SDs of the parameters that depend
#: on the choice of end vertebrae (Cobb angles, apical rotation, plane of maximum
#: curvature); the stream is seeded, so a case always gives the same SDs.
CURVE_DRAWS = 400

#: Other end vertebrae are listed (at most two) from this share of the draws up.
MIN_OTHER_ENDS_SHARE = 0.05

#: The bias of a maximum over noisy pairs (a Cobb angle) per unit of the draws' mean
#: excess over the estimate. On a straight spine the estimate is the range of tilts
#: with errors of SD σ and the draws' the range of errors of SD σ√2, so the draws exceed
#: the estimate by (√2 − 1) times the estimate's own bias: the factor is 1/(√2 − 1).
MAXIMUM_BIAS_FACTOR = 1.0 / (np.sqrt(2.0) - 1.0)


def _draw_rotations(R, cov, rng, draws):
    """``(draws, 3, 3)`` rotations ``R`` turned by draws of the fit parameters' rotation
    part (turns about the world axes, x first), and ``(draws, 3)`` translations."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    z = rng.standard_normal((draws, 6)) @ (V * np.sqrt(np.clip(w, 0.0, None))).T
    dR = Rotation.from_euler("xyz", z[:, :3], degrees=True).as_matrix()
    return dR @ R, z[:, 3:]


def spine_parameters(poses: dict, anatomical: dict | None = None, *, covariances: dict | None = None
                     ) -> SpineParameters:
    """The clinical parameters of a spine (module docstring).

    Parameters
    ----------
    poses : dict level -> (4, 4)
        Local → world poses of the levels present.
    anatomical : dict level -> (4, 4), optional
        Local-anatomical → local frames (identity where absent).
    covariances : dict level -> (6, 6), optional
        Pose covariances (fit parameters about each pose); without them SDs are NaN.

    Returns
    -------
    SpineParameters

    Notes
    -----
    SDs: the per-level angles, sagittal curves and intervertebral angles are propagated
    linearly (central differences, :func:`spinereport.uncertainty.linear_cov`); the
    parameters that depend on
    which levels are the ends and the apex (Cobb angles, apical axial rotation, plane of
    maximum curvature) from :data:`CURVE_DRAWS` draws of the poses from their
    covariances, each draw choosing its own ends, so that two near-equal candidates for
    an end vertebra show in the SD.
    """
    anatomical = anatomical or {}
    names = sort_levels(poses)
    if not names:
        return SpineParameters()
    poses = {lv: np.asarray(poses[lv], dtype=np.float64) for lv in names}
    cov = covariances or {}
    A = _anatomical_poses(poses, anatomical)
    turn = quarter_turn(np.array([A[lv][:3, :3] for lv in names]))
    Q = _rz(turn).T

    def rot(ps, lv):
        return Q @ (ps[lv] @ (np.eye(4) if anatomical.get(lv) is None else anatomical[lv]))[:3, :3]

    Rp = np.array([rot(poses, lv) for lv in names])
    ang = level_angles(Rp)
    centres = np.array([Q @ poses[lv][:3, 3] for lv in names])

    def has_cov(lv):
        return lv in cov and np.isfinite(cov[lv]).all()

    def moved_rotations(lv):
        """``(12, 3, 3)`` the level's anatomical axes at the moves of ``perturbed``."""
        Ai = np.eye(3) if anatomical.get(lv) is None else np.asarray(anatomical[lv], dtype=np.float64)[:3, :3]
        return Q @ perturbed(poses[lv])[:, :3, :3] @ Ai

    # per-level angles: their covariances (3×3), linearised
    ang_cov = {lv: linear_cov(level_angles(moved_rotations(lv)), cov[lv], periods=360.0) if has_cov(lv)
               else np.full((3, 3), NAN) for lv in names}
    levels = {}
    for i, lv in enumerate(names):
        s = sd_of(ang_cov[lv])
        levels[lv] = LevelAngles(*(Angle(float(ang[i, k]), float(s[k])) for k in range(3)))
    idx = {lv: i for i, lv in enumerate(names)}

    # the curves: the estimate, and draws of them for their SDs
    n = len(names)
    est = _curve_set(ang[None], centres[None], Rp[None])
    spread = {}
    sampled = cov and all(lv in cov and np.isfinite(cov[lv]).all() for lv in names) and n >= 2
    if sampled:
        rng = np.random.default_rng(0)
        Rs = np.empty((CURVE_DRAWS, n, 3, 3))
        Cs = np.empty((CURVE_DRAWS, n, 3))
        for i, lv in enumerate(names):
            Ai = np.eye(3) if anatomical.get(lv) is None else np.asarray(anatomical[lv], dtype=np.float64)[:3, :3]
            Rw, dt = _draw_rotations(poses[lv][:3, :3], cov[lv], rng, CURVE_DRAWS)
            Rs[:, i] = Q @ Rw @ Ai
            Cs[:, i] = (poses[lv][:3, 3] + dt) @ Q.T
        draws = _curve_set(level_angles(Rs), Cs, Rs)

        def spread_of(key, period=360.0, maximum=False):
            # about the estimate, not about the draws' mean (module docstring)
            x = draws[key] - est[key][0]
            x = np.mod(x + period / 2, period) - period / 2
            x = x[np.isfinite(x)]
            if len(x) < 2:
                return NAN
            if maximum:
                return float(np.sqrt(np.var(x, ddof=1) + (MAXIMUM_BIAS_FACTOR * np.mean(x)) ** 2))
            return float(np.quantile(np.abs(x), 0.95) / 1.96)

        spread = {k: spread_of(k, maximum=True) for k in ("cobb", "above", "below")}
        spread["pmc_cobb"] = spread_of("pmc_cobb")
        spread["apical"] = spread_of("apical")
        spread["pmc_alpha"] = spread_of("pmc_alpha", 180.0)

    def apical_with(u, lo, ap):
        ax = ang[:, 2]
        return float(_apical(ax[ap], ax[u], ax[lo])) if ap >= 0 else NAN

    def ends_in_draws(key_u, key_l, key_apex, mine, with_apical):
        """The share of the draws choosing the ends ``mine`` and the others they choose."""
        if not sampled:
            return NAN, ()
        picks = np.stack([draws[key_u], draws[key_l], draws[key_apex]], axis=1).astype(int)
        picks = picks[picks[:, 0] >= 0]
        found, count = np.unique(picks, axis=0, return_counts=True)
        share = count / CURVE_DRAWS
        same = (found == np.asarray(mine)).all(axis=1)
        others = [OtherEnds(names[u], names[lo], names[ap] if ap >= 0 else "", float(sh),
                            apical_with(u, lo, ap) if with_apical else NAN)
                  for (u, lo, ap), sh, me in sorted(zip(found.tolist(), share, same), key=lambda t: -t[1])
                  if not me and sh >= MIN_OTHER_ENDS_SHARE][:2]
        return float(share[same].sum()), tuple(others)

    def curve(prefix, key_u, key_l, key_apex, key_side):
        val = float(est[prefix][0])
        if val < 0:
            return Curve()
        ap = int(est[key_apex][0])
        mine = (int(est[key_u][0]), int(est[key_l][0]), ap)
        share, others = ends_in_draws(key_u, key_l, key_apex, mine, with_apical=prefix == "cobb")
        return Curve(val, spread.get(prefix, NAN), names[mine[0]], names[mine[1]],
                     names[ap] if ap >= 0 else "", {1: "right", -1: "left"}.get(int(est[key_side][0]), ""),
                     share, others)

    if n < 2:
        cobb, curves = Curve(), []
    else:
        cobb = curve("cobb", "u", "l", "apex", "side")
        curves = [c for c in (curve("above", "above_u", "above_l", "above_apex", "above_side"),
                              curve("below", "below_u", "below_l", "below_apex", "below_side"))
                  if c.deg >= MIN_SECONDARY_DEG]

    def sagittal_diff(top, bottom):
        if top not in idx or bottom not in idx:
            return Angle()
        v = wrap(ang[idx[top], 1] - ang[idx[bottom], 1])
        return Angle(float(v), float(np.sqrt(ang_cov[top][1, 1] + ang_cov[bottom][1, 1])))

    kyph4 = sagittal_diff("T4", "T12")
    kyph1 = sagittal_diff("T1", "T12")
    lord = sagittal_diff("L5", "L1")
    apical = Angle(float(est["apical"][0]), spread.get("apical", NAN)) if cobb.apex else Angle()

    inter = {}
    for lv in names:
        below = [x for x in names if level_index(x) == level_index(lv) + 1]
        if not below:
            continue
        lo = below[0]
        Ru, Rl = Rp[idx[lv]], Rp[idx[lo]]
        v = Rotation.from_matrix(Rl.T @ Ru).as_euler("XYZ", degrees=True)
        if has_cov(lv) and has_cov(lo):
            per = 360.0
            C = (linear_cov(Rotation.from_matrix(Rl.T @ moved_rotations(lv)).as_euler("XYZ", degrees=True),
                            cov[lv], periods=per)
                 + linear_cov(Rotation.from_matrix(np.swapaxes(moved_rotations(lo), 1, 2) @ Ru).as_euler(
                     "XYZ", degrees=True), cov[lo], periods=per))
            s = sd_of(C)
        else:
            s = np.full(3, NAN)
        inter[lv] = Intervertebral(lv, lo, Angle(float(v[0]), float(s[0])), Angle(float(v[1]), float(s[1])),
                                   Angle(float(v[2]), float(s[2])))

    pmc = PlaneOfMaximumCurvature()
    if cobb.upper:
        pmc = PlaneOfMaximumCurvature(Angle(float(est["pmc_alpha"][0]), spread.get("pmc_alpha", NAN)),
                                      Angle(float(est["pmc_cobb"][0]), spread.get("pmc_cobb", NAN)))
    return SpineParameters(turn, levels, cobb, tuple(curves), kyph4, kyph1, lord, apical, inter, pmc)


def scalar_parameters(p: SpineParameters) -> dict:
    """Every scalar parameter of ``p`` by a flat name (``cobb``, ``kyphosis_T4_T12``, ...,
    ``levels.T5.coronal``, ``intervertebral.T5.flexion``, ...) -> Angle."""
    out = {"cobb": Angle(p.cobb.deg, p.cobb.sd), "kyphosis_T4_T12": p.kyphosis_T4_T12,
           "kyphosis_T1_T12": p.kyphosis_T1_T12, "lordosis_L1_L5": p.lordosis_L1_L5,
           "apical_axial_rotation": p.apical_axial_rotation,
           "plane_of_maximum_curvature.orientation": p.plane_of_maximum_curvature.orientation,
           "plane_of_maximum_curvature.cobb": p.plane_of_maximum_curvature.cobb}
    for lv, a in p.levels.items():
        for k in ("coronal", "sagittal", "axial"):
            out[f"levels.{lv}.{k}"] = getattr(a, k)
    for lv, iv in p.intervertebral.items():
        for k in ("flexion", "lateral_bending", "axial"):
            out[f"intervertebral.{lv}.{k}"] = getattr(iv, k)
    return out


def parameter_errors(estimate: SpineParameters, truth: SpineParameters) -> dict:
    """Estimate − truth of every scalar parameter both have (name -> deg; angles wrapped,
    the plane's orientation into (−90°, 90°])."""
    e, t = scalar_parameters(estimate), scalar_parameters(truth)
    out = {}
    for k, a in e.items():
        if k in t and np.isfinite(a.deg) and np.isfinite(t[k].deg):
            d = a.deg - t[k].deg
            if k == "plane_of_maximum_curvature.orientation":
                d = float(np.mod(d + 90.0, 180.0) - 90.0)
            else:
                d = float(wrap(d))
            out[k] = d
    return out


def posture_change(standing: dict, supine: dict, references: dict, *, covariances: dict | None = None,
                   standing_parameters: SpineParameters | None = None,
                   supine_parameters: SpineParameters | None = None) -> dict:
    """Each level's change from supine to standing (:class:`LevelChange`).

    Parameters
    ----------
    standing, supine : dict level -> (4, 4)
        Local → world standing poses, and local → CT frames.
    references : dict region -> level
    covariances : dict level -> (6, 6), optional
        Of the standing poses.
    standing_parameters, supine_parameters : SpineParameters, optional
        For the change of the intervertebral angles.

    Returns
    -------
    dict level -> LevelChange, cranial first
    """
    out = {}
    cov = covariances or {}
    for region in REGIONS:
        ref = references[region]
        if ref not in standing or ref not in supine:
            continue
        for lv in region_members(region, ref, [x for x in standing if x in supine]):
            st = np.r_[relative_pose(standing[ref], standing[lv])]
            su = np.r_[relative_pose(supine[ref], supine[lv])]
            ch = st - su
            ch[:3] = wrap(ch[:3])
            s = sd_of(relative_pose_cov(standing[ref], cov.get(ref), standing[lv], cov.get(lv)))
            out[lv] = LevelChange(lv, ref, st, su, ch, s)
    if standing_parameters is not None and supine_parameters is not None:
        for lv, iv in standing_parameters.intervertebral.items():
            sv = supine_parameters.intervertebral.get(lv)
            if sv is None or sv.lower != iv.lower:
                continue
            d = Intervertebral(lv, iv.lower, *(Angle(float(wrap(getattr(iv, k).deg - getattr(sv, k).deg)),
                                                     getattr(iv, k).sd)
                                               for k in ("flexion", "lateral_bending", "axial")))
            base = out.get(lv) or LevelChange(lv)
            out[lv] = LevelChange(base.level, base.reference, base.standing, base.supine, base.change,
                                  base.change_sd, d)
    return {lv: out[lv] for lv in sort_levels(out)}


# ---------------------------------------------------------------- the case's parameters

#: Where each level's anatomical frame came from.
ANATOMICAL_SOURCES = ("frames.json", "computed", "local frame")


def anatomical_frames(models: dict, given: dict, *, compute=None) -> tuple[dict, dict]:
    """Each model's anatomical frame, local-anatomical → local, and its source.

    Parameters
    ----------
    models : dict level -> spinereport.models.VertebraModel
        ``frame_ct`` is each model's local → model (RAS) frame.
    given : dict level -> (4, 4)
        Anatomical frames given with the case, local-anatomical → model (RAS)
        (``Case.anatomical``).
    compute : callable, optional
        ``VertebraModel -> (4, 4) or None`` local-anatomical → model (RAS): axes computed
        from the vertebra's shape (:func:`spinereport.axes.model_anatomical_frame`), for
        the levels the case gives none. Where it gives None, or without it, those levels
        keep their local frame's axes (the contract's RAS axes).

    Returns
    -------
    frames : dict level -> (4, 4), local-anatomical → local
    sources : dict level -> str, one of :data:`ANATOMICAL_SOURCES`
    """
    frames, sources = {}, {}
    for lv, m in models.items():
        F = np.asarray(m.frame_ct, dtype=np.float64)
        if lv in given:
            A, src = np.asarray(given[lv], dtype=np.float64), "frames.json"
        else:
            A = compute(m) if compute is not None else None
            A, src = (F, "local frame") if A is None else (np.asarray(A, dtype=np.float64), "computed")
        frames[lv] = np.linalg.solve(F, A)
        sources[lv] = src
    return frames, sources


def clinical_result(standing: dict, anatomical: dict, references: dict, *, covariances: dict | None = None,
                    supine: dict | None = None, truth: dict | None = None) -> ClinicalResult:
    """The clinical parameters of a case: standing, supine, truth, errors and change.

    Parameters
    ----------
    standing : dict level -> (4, 4)
        The fitted local → world poses.
    anatomical : dict level -> (4, 4)
        Local-anatomical → local (:func:`anatomical_frames`).
    references : dict region -> level
    covariances : dict level -> (6, 6), optional
        Of the standing poses.
    supine : dict level -> (4, 4), optional
        Local → CT frames of the same levels (when the models share one CT space).
    truth : dict level -> (4, 4), optional
        True standing poses (local → world).
    """
    st = spine_parameters(standing, anatomical, covariances=covariances)
    su = spine_parameters(supine, anatomical) if supine else None
    tr = spine_parameters(truth, anatomical) if truth else None
    out = ClinicalResult(st, su, tr)
    if tr is not None:
        out.errors = parameter_errors(st, tr)
    if supine:
        out.change = posture_change(standing, supine, references, covariances=covariances,
                                    standing_parameters=st, supine_parameters=su)
    return out
