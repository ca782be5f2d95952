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
  (inclusive) down to the bottom, each listed when at least 10°.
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
:mod:`spinereport.uncertainty`), each value's SD is propagated linearly through its own
formula, the discrete choices (quarter turn, end vertebrae, apex, plane) held where the
estimate put them. Without, SDs are NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from .levels import level_index, sort_levels
from .uncertainty import propagate, sd_of

__all__ = ["Angle", "LevelAngles", "Curve", "Intervertebral", "PlaneOfMaximumCurvature", "SpineParameters",
           "LevelChange", "ClinicalResult", "quarter_turn", "patient_rotations", "level_angles", "cobb_curve",
           "plane_of_maximum_curvature", "spine_parameters", "scalar_parameters", "posture_change",
           "parameter_errors", "wrap",
           "MIN_SECONDARY_DEG", "HEADLINE"]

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
class Curve:
    """A coronal curve: its Cobb angle (``deg``, ``sd``), end vertebrae, apex and convex
    side (``"right"``/``"left"``; empty strings where undefined)."""

    deg: float = NAN
    sd: float = NAN
    upper: str = ""
    lower: str = ""
    apex: str = ""
    side: str = ""

    def to_json(self) -> dict:
        return {"deg": _num(self.deg), "sd": _num(self.sd), "upper": self.upper, "lower": self.lower,
                "apex": self.apex, "side": self.side}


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


def _largest_pair(names, coronal, i0=0, i1=None):
    """Indices (u, l), u < l within [i0, i1], of the largest |wrap(coronal difference)|."""
    i1 = len(names) - 1 if i1 is None else i1
    best, pair = -1.0, None
    for u in range(i0, i1 + 1):
        for lo in range(u + 1, i1 + 1):
            c = abs(float(wrap(coronal[u] - coronal[lo])))
            if c > best:
                best, pair = c, (u, lo)
    return pair


def _apex(names, centres, u, lo):
    """Index of the level between u and lo furthest from the line through their centres
    (patient X–Z plane), and its side; (None, "") with none between."""
    if lo - u < 2:
        return None, ""
    a, b = centres[u][[0, 2]], centres[lo][[0, 2]]
    d = b - a
    n = np.hypot(*d)
    if n == 0:
        return None, ""
    k = np.arange(u + 1, lo)
    p = centres[k][:, [0, 2]] - a
    perp = (p[:, 0] * d[1] - p[:, 1] * d[0]) / n          # signed: + on the +X side when d points down
    i = int(np.argmax(np.abs(perp)))
    # horizontal offset from the line at the apex's height says the side
    ap = centres[k[i]]
    t = (ap[2] - a[1]) / d[1] if d[1] != 0 else 0.0
    dx = ap[0] - (a[0] + t * d[0])
    return int(k[i]), ("right" if dx > 0 else "left")


def cobb_curve(names, coronal, centres, *, i0: int = 0, i1: int | None = None):
    """The largest coronal curve among the levels ``names[i0..i1]`` (cranial first):
    ``(deg, u, l, apex, side)`` with indices into ``names`` (apex None without a level
    between the ends); None with fewer than two levels."""
    i1 = len(names) - 1 if i1 is None else i1
    if i1 - i0 < 1:
        return None
    u, lo = _largest_pair(names, coronal, i0, i1)
    apex, side = _apex(names, np.asarray(centres, dtype=np.float64), u, lo)
    return abs(float(wrap(coronal[u] - coronal[lo]))), u, lo, apex, side


def _plane_cobb(Ru, Rl, alpha_deg):
    a = np.radians(np.asarray(alpha_deg, dtype=np.float64))
    s, c = np.sin(a), np.cos(a)

    def tilt(R):
        ax = s[..., None] * R[:, 0] + c[..., None] * R[:, 1]        # a = sin α X + cos α Y
        return np.degrees(np.arctan2(ax[..., 2], ax[..., 0] * s + ax[..., 1] * c))

    return np.abs(wrap(tilt(Ru) - tilt(Rl)))


def plane_of_maximum_curvature(Ru, Rl) -> tuple[float, float]:
    """``(α, Cobb)`` of the plane of maximum curvature between two end vertebrae whose
    anatomical axes ``Ru``, ``Rl`` (3, 3) are given in the patient's world."""
    grid = np.arange(0.0, 180.0, 0.5)
    vals = _plane_cobb(Ru, Rl, grid)
    k = int(np.argmax(vals))
    r = minimize_scalar(lambda x: -float(_plane_cobb(Ru, Rl, x)), bounds=(grid[k] - 0.5, grid[k] + 0.5),
                        method="bounded", options={"xatol": 1e-6})
    alpha, best = (float(r.x), -float(r.fun)) if -r.fun >= vals[k] else (float(grid[k]), float(vals[k]))
    return alpha % 180.0, best


# ---------------------------------------------------------------- parameters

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

    def angles_of(ps, lv):
        return level_angles(rot(ps, lv))

    ang = np.array([angles_of(poses, lv) for lv in names])
    centres = np.array([Q @ poses[lv][:3, 3] for lv in names])

    def sd(fun, lvs, period=360.0):
        if not cov:
            return np.full(np.size(fun(poses)), NAN)
        return sd_of(propagate(fun, poses, cov, levels=lvs, periods=period))

    levels = {}
    for i, lv in enumerate(names):
        s = sd(lambda ps, lv=lv: angles_of(ps, lv), [lv])
        levels[lv] = LevelAngles(*(Angle(float(ang[i, k]), float(s[k])) for k in range(3)))
    idx = {lv: i for i, lv in enumerate(names)}

    def curve(found):
        if found is None:
            return Curve()
        deg, u, lo, apex, side = found
        sign = 1.0 if wrap(ang[u, 0] - ang[lo, 0]) >= 0 else -1.0
        s = sd(lambda ps: sign * wrap(angles_of(ps, names[u])[0] - angles_of(ps, names[lo])[0]),
               [names[u], names[lo]])
        return Curve(deg, float(s[0]), names[u], names[lo], names[apex] if apex is not None else "", side)

    main = cobb_curve(names, ang[:, 0], centres)
    cobb = curve(main)
    curves = []
    if main is not None:
        for found in (cobb_curve(names, ang[:, 0], centres, i0=0, i1=main[1]),
                      cobb_curve(names, ang[:, 0], centres, i0=main[2], i1=len(names) - 1)):
            if found is not None and found[0] >= MIN_SECONDARY_DEG:
                curves.append(curve(found))

    def sagittal_diff(top, bottom, sign=1.0):
        if top not in idx or bottom not in idx:
            return Angle()
        f = lambda ps: sign * wrap(angles_of(ps, top)[1] - angles_of(ps, bottom)[1])  # noqa: E731
        return Angle(float(f(poses)), float(sd(f, [top, bottom])[0]))

    kyph4 = sagittal_diff("T4", "T12")
    kyph1 = sagittal_diff("T1", "T12")
    lord = sagittal_diff("L5", "L1")

    apical = Angle()
    if cobb.apex:
        u, lo, ap = cobb.upper, cobb.lower, cobb.apex

        def f_apical(ps):
            a = angles_of(ps, ap)[2]
            return 0.5 * (wrap(a - angles_of(ps, u)[2]) + wrap(a - angles_of(ps, lo)[2]))

        apical = Angle(float(f_apical(poses)), float(sd(f_apical, [u, lo, ap])[0]))

    inter = {}
    for lv in names:
        k = level_index(lv)
        below = [x for x in names if level_index(x) == k + 1]
        if not below:
            continue
        lo = below[0]

        def f_iv(ps, up=lv, lo=lo):
            R = rot(ps, lo).T @ rot(ps, up)
            return Rotation.from_matrix(R).as_euler("XYZ", degrees=True)

        v = f_iv(poses)
        s = sd(f_iv, [lv, lo])
        inter[lv] = Intervertebral(lv, lo, Angle(float(v[0]), float(s[0])), Angle(float(v[1]), float(s[1])),
                                   Angle(float(v[2]), float(s[2])))

    pmc = PlaneOfMaximumCurvature()
    if cobb.upper:
        u, lo = cobb.upper, cobb.lower
        alpha, best = plane_of_maximum_curvature(rot(poses, u), rot(poses, lo))

        def f_pmc(ps):
            a, c = plane_of_maximum_curvature(rot(ps, u), rot(ps, lo))
            return np.array([a, c])

        if cov:
            C = propagate(f_pmc, poses, cov, levels=[u, lo], periods=[180.0, 0.0])
            s = sd_of(C)
        else:
            s = np.full(2, NAN)
        pmc = PlaneOfMaximumCurvature(Angle(alpha, float(s[0])), Angle(best, float(s[1])))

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
    from .alignment import relative_pose
    from .levels import REGIONS, region_members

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
            if cov:
                f = lambda ps, lv=lv, ref=ref: np.r_[relative_pose(ps[ref], ps[lv])]  # noqa: E731
                s = sd_of(propagate(f, standing, cov, levels=[ref, lv], periods=[360, 360, 360, 0, 0, 0]))
            else:
                s = np.full(6, NAN)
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
