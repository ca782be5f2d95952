"""Uncertainty of the fitted poses, and its propagation to what is computed from them.

Stage: after the fits (:mod:`spinereport.fitting`) and the image stage
(:mod:`spinereport.refine`), before the relative poses and the clinical parameters, which
take the covariances made here through :func:`propagate`.

**A fit's covariance** (:func:`fit_covariance`). D_mean is a weighted sum of distances,
``Σ w_i |r_i(p)|`` (``w_i`` one over the number of points of the view, ``r_i`` the
signed distance of point ``i`` to the outline): the estimate is a weighted least
absolute deviations (L1) fit, an M-estimator whose sandwich covariance is

    ``Cov = A⁻¹ B A⁻¹``,  ``A = Σ_i w_i 2 f_i(0) J_i J_iᵀ``,  ``B = Σ_g D_g Σ_{i∈g} w_i² J_i J_iᵀ``,

with ``J_i`` the derivative of ``|r_i|`` with respect to the pose parameters (from
:meth:`spinereport.fitting.PoseCost.linearised`, at the fitted pose, without the hole
test as the fit's Gauss–Newton steps), ``f_i(0)`` the
density of the point's error at zero and ``D_g`` the design effect of the point's
group (1 for independent errors). For Gaussian errors of SD ``σ``, ``2 f(0) =
sqrt(2/π) / σ``; with equal weights the sandwich is ``(π/2) σ² (JᵀJ)⁻¹``, the L1 fit's
asymptotic covariance. The points fall into groups of one kind of error each:

* ``picked``: the operator's contour points of both views; independent (``D = 1``);
* ``image frontal`` / ``image lateral``: the image contour points of each view.

``σ_g`` comes from the residuals of the group at the fit, as D_mean measures them:
``sqrt(π/2) Σ|r_i| / (n_g − h_g)``, where ``h_g = trace(A⁻¹ A_g)`` is the number of
parameters the group carries (the degrees of freedom the fit takes from it: an L1 fit
passes exactly through as many points as it has parameters). On a linear L1 problem
with 40 points and 6 parameters this gives 1.04 σ and 95.7 % coverage of ±1.96 SD (1500
trials); 1.4826 × the median residual gives 0.83 σ (1.03 σ without the 6 smallest, but
half again as variable: 94.6 %).

Image contour points are 0.5–1 mm apart and their errors are not
independent: the radiograph's edge and the model's surface disagree smoothly over
several millimetres. The L1 fit's score is ``Σ w_i sign(r_i) ∇r_i``, so what matters is
the correlation of the residuals' *signs*: ``D_g = 1 + Σ_b N_b ρ_b``, where ``ρ_b`` is
the mean product of the signs of two points of the group whose distance (mm at the
detector) falls in bin ``b`` (1 mm wide) and ``N_b`` the mean number of such neighbours
per point, summed over the bins up to the first whose ``ρ_b`` is not positive (the
initial positive sequence, Geyer 1992, Statistical Science 7:473, doi:10.1214/ss/1177011137).
It is the ratio of the points to the independent ones they are worth. ``ρ_b`` is a
property of the radiograph and the edge detector: :func:`level_uncertainties` pools it
per view over the case's refined levels (:func:`sign_pairs`), each level's ``N_b`` its
own; :func:`fit_covariance` alone uses the fit's own points.

The image term also carries errors that no residual shows as noise, the same at every
click draw (the model's surface against the radiograph's edge). They are a calibrated
variance factor per component, image stage and system (:data:`IMAGE_VARIANCE_FACTOR`),
measured against the truth on simulated patients. One case cannot measure them: the
fit to the picked points alone is an unbiased measurement of the same pose, but the
refined fit's difference from it (of variance ``(a − r)²/a + s² r (a − r)/a`` when the
image term's errors have ``s²`` times their nominal variance, ``a`` and ``r`` the
picked-only and refined variances) is mostly the picked points' own noise: ``r`` is a
tenth of ``a``, so 17 levels leave ``s²`` an SD of about 4, and a picked-only variance a
tenth too small reads as an ``s²`` two larger.

**Intensity-matched levels** (:func:`with_image_match`): the pose of a level refined by
the intensity match (:mod:`spinereport.intensity`) minimises the picked points' term
plus the image term, so its information is the picked points' (their covariance at the
matched pose, as above) plus the image term's Gauss–Newton curvature
(``ImageMatch.curvature``, its residuals' variance over one independent sample per
smoothing area); a centre-only level has the curvature alone. Their covariance is then
scaled by the match's own :data:`IMAGE_VARIANCE_FACTOR`. A reference whose match kept
the edges' turns about some axes (:func:`with_held_turns`) takes the edges' covariance
for those turns, and the match's for the rest given them.

The models' own shape error enters only through those factors, and through
:data:`THICK_CT_MODELS_FACTOR` for models made from a CT of thick slices. Not in the covariance
at all: the calibration's error (conventional system), and the errors all levels share
(the image contours' offsets per view).

**Propagation** (:func:`propagate`): linearised. A function of several levels' poses is
differentiated by central differences, each level's pose moved along its own fit
parameters (turns about the world axes through its local origin, then translations),
and the levels' covariances (independent fits) summed through the Jacobian.

Parameters and units throughout: ``(rx, ry, rz, tx, ty, tz)``, degrees and mm, the
parameterisation of :func:`spinereport.fitting.pose_from_params` about the pose.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .fitting import PoseCost, pose_from_params
from .silhouette import outline_signed_distances

__all__ = ["PoseUncertainty", "Linearisation", "fit_covariance", "linearise", "covariance_from",
           "level_uncertainties", "centre_only", "fit_kind", "models_factor", "with_image_match",
           "with_held_turns", "residual_sd", "robust_sd", "sign_pairs", "sign_correlation", "design_effect",
           "sign_design_effect", "propagate", "perturbed", "linear_cov", "sd_of",
           "GAUSS_DENSITY"]

#: ``2 f(0) σ`` for Gaussian errors: ``sqrt(2 / π)``.
GAUSS_DENSITY = math.sqrt(2.0 / math.pi)
NAN = float("nan")


@dataclass
class PoseUncertainty:
    """A fitted pose's covariance and how it was estimated.

    Attributes
    ----------
    cov : (6, 6) float64
        Covariance of ``(rx, ry, rz, tx, ty, tz)`` (deg, mm) about the fitted pose.
    residual_sd_mm : dict group -> float
        SD of the group's errors from its residuals (:func:`residual_sd`), mm at the
        detector.
    points : dict group -> int
    design_effect : dict group -> float
        How many correlated points count as one independent point (1: independent).
    parameters : dict group -> float
        ``h_g``: the share of the six parameters the group determines.
    """

    cov: np.ndarray
    residual_sd_mm: dict = field(default_factory=dict)
    points: dict = field(default_factory=dict)
    design_effect: dict = field(default_factory=dict)
    parameters: dict = field(default_factory=dict)
    #: ``(6,)`` the factor each component's variance was scaled by for the image term's
    #: systematic error (:data:`IMAGE_VARIANCE_FACTOR`); ones for a fit to the picked points alone.
    image_scale: np.ndarray = field(default_factory=lambda: np.ones(6))

    def scaled(self, factors) -> "PoseUncertainty":
        """A copy whose component ``k``'s variance is ``factors[k]`` times larger (the
        correlations kept)."""
        f = np.sqrt(np.asarray(factors, dtype=np.float64))
        return PoseUncertainty(self.cov * f[:, None] * f[None, :], dict(self.residual_sd_mm), dict(self.points),
                               dict(self.design_effect), dict(self.parameters), self.image_scale * f ** 2)

    @property
    def sd(self) -> np.ndarray:
        """``(6,)`` standard deviations (deg, mm)."""
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))

    @staticmethod
    def unknown() -> "PoseUncertainty":
        return PoseUncertainty(np.full((6, 6), NAN))


def residual_sd(distances, *, parameters: float = 0.0) -> float:
    """SD of zero-centred Gaussian errors from a fit's absolute residuals:
    ``sqrt(π/2) Σ|r_i| / (n − parameters)`` (the mean absolute residual, D_mean's own
    measure, over the degrees of freedom the fit leaves). NaN for none."""
    d = np.abs(np.asarray(distances, dtype=np.float64))
    d = d[np.isfinite(d)]
    dof = len(d) - float(parameters)
    return float(math.sqrt(math.pi / 2.0) * d.sum() / dof) if len(d) and dof > 0 else NAN


def robust_sd(distances, *, drop: int = 0) -> float:
    """Robust SD of zero-centred errors from their absolute values: 1.4826 × the median
    of ``distances`` after leaving out the ``drop`` smallest. NaN for none."""
    d = np.sort(np.abs(np.asarray(distances, dtype=np.float64)))
    d = d[np.isfinite(d)][max(0, int(drop)):]
    return float(1.4826 * np.median(d)) if len(d) else NAN


#: Distance bins of the sign correlation (mm at the detector): width and extent.
SIGN_BIN_MM = 1.0
SIGN_MAX_MM = 40.0


def sign_pairs(points_mm, signs, *, bin_mm: float = SIGN_BIN_MM, max_mm: float = SIGN_MAX_MM):
    """Pairs of points by distance and the sum of their signs' products.

    Parameters
    ----------
    points_mm : (n, 2) array
        Where the points are, mm (at the detector).
    signs : (n,) array
        Sign (or any value; only its sign is used) of each point's residual.

    Returns
    -------
    count, total : (nb,) float64
        Per distance bin ``[k bin_mm, (k + 1) bin_mm)`` up to ``max_mm``: the number of
        pairs of distinct points, and the sum of the products of their signs.
    n : int
        The points counted (finite, with a sign).
    """
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 2)
    s = np.sign(np.asarray(signs, dtype=np.float64).reshape(-1))
    ok = np.isfinite(P).all(axis=1) & np.isfinite(s) & (s != 0)
    P, s = P[ok], s[ok]
    n = len(s)
    nb = int(np.ceil(max_mm / bin_mm))
    if n < 2:
        return np.zeros(nb), np.zeros(nb), n
    d2 = (P[:, None, 0] - P[None, :, 0]) ** 2 + (P[:, None, 1] - P[None, :, 1]) ** 2
    b = np.minimum(np.sqrt(d2) * (1.0 / bin_mm), nb).astype(np.int64).ravel()
    prod = (s[:, None] * s[None, :]).ravel()
    # every pair twice and each point with itself (bin 0): take those out
    self_pairs = np.r_[n, np.zeros(nb - 1)]
    count = (np.bincount(b, minlength=nb + 1)[:nb] - self_pairs) / 2
    total = (np.bincount(b, weights=prod, minlength=nb + 1)[:nb] - self_pairs) / 2
    return count, total, n


def sign_correlation(count, total) -> np.ndarray:
    """``(nb,)`` the sign correlation per distance bin over its initial positive sequence
    (0 from the first bin whose correlation is not positive on)."""
    rho = np.divide(total, count, out=np.zeros(len(count)), where=count > 0)
    out = np.zeros(len(count))
    for k in range(len(count)):
        if count[k] == 0:
            continue
        if rho[k] <= 0:
            break
        out[k] = rho[k]
    return out


def design_effect(count, n: int, rho) -> float:
    """``1 + Σ_b N_b ρ_b`` for a group of ``n`` points with ``count`` pairs per bin and the
    sign correlation ``rho`` per bin (:func:`sign_correlation`); at least 1."""
    if n < 1:
        return 1.0
    return float(max(1.0, 1.0 + float(np.sum(2.0 * np.asarray(count) / n * np.asarray(rho)))))


def sign_design_effect(points_mm, signs, *, bin_mm: float = SIGN_BIN_MM, max_mm: float = SIGN_MAX_MM) -> float:
    """Design effect of errors whose signs correlate over distance, from the points
    alone (module docstring): ``1 + Σ_b N_b ρ_b`` over the initial positive sequence."""
    count, total, n = sign_pairs(points_mm, signs, bin_mm=bin_mm, max_mm=max_mm)
    if n < 3:
        return 1.0
    return design_effect(count, n, sign_correlation(count, total))


@dataclass
class Linearisation:
    """A fit's residuals at its pose, what :func:`covariance_from` needs: distances ``d``
    (mm), their derivatives ``J (n, 6)``, weights ``w``, the group of each point, and per
    image group its points (mm) and signed residuals."""

    d: np.ndarray
    J: np.ndarray
    w: np.ndarray
    group: np.ndarray
    image: dict = field(default_factory=dict)      # group -> (points_mm (k, 2), signed (k,))


def linearise(model, views, pose, *, picked, up: int, active_deg: float | None = None,
              active_cache: dict | None = None) -> Linearisation:
    """The residuals of a fit at its pose (the arguments of :func:`fit_covariance`)."""
    views = list(views)
    picked = [int(k) for k in picked]
    if len(picked) != len(views):
        raise ValueError(f"picked must give a count per view ({len(views)}), got {picked}")
    pose = np.asarray(pose, dtype=np.float64)
    # without the hole test, as the fit's Gauss–Newton steps linearise (one compiled call)
    cost = PoseCost(model, views, up=up, active_deg=active_deg, holes=False, active_cache=active_cache)
    cost.set_base(pose)
    d, J, w = cost.linearised(np.zeros(6))
    group = np.empty(len(d), dtype=object)
    start, image = 0, {}
    for v, k in zip(views, picked):
        n = len(v.contour)
        group[start:start + k] = "picked"
        if n > k:
            g = f"image {v.name}"
            group[start + k:start + n] = g
            scale = np.array([v.spacing_mm[1], v.spacing_mm[0]])
            uv = v.camera.project(model.world_vertices(pose))
            r = outline_signed_distances(uv, model.faces, *model.edges, v.contour[k:], tuple(scale), up=up,
                                         holes=False)
            image[g] = (v.contour[k:] * scale, r)
        start += n
    return Linearisation(d, J, w, group, image)


def covariance_from(lin: Linearisation, effects: dict | None = None) -> PoseUncertainty:
    """The sandwich covariance of a :class:`Linearisation` (module docstring). ``effects``
    (group -> design effect) overrides the image groups' own estimate."""
    d, J, w, group = lin.d, lin.J, lin.w, lin.group
    ok = np.isfinite(d) & np.isfinite(J).all(axis=1)
    names = [g for g in ("picked", *lin.image) if (ok & (group == g)).sum() >= 3]
    if not names:
        return PoseUncertainty.unknown()

    def curvature(g, sd):
        m = ok & (group == g)
        return (w[m] * GAUSS_DENSITY / sd)[:, None, None] * (J[m, :, None] * J[m, None, :])

    sd = {g: residual_sd(d[ok & (group == g)]) for g in names}
    parts = {g: curvature(g, sd[g]).sum(0) for g in names}
    try:
        Ainv = np.linalg.inv(sum(parts.values()))
    except np.linalg.LinAlgError:
        return PoseUncertainty.unknown()
    h = {g: float(np.trace(Ainv @ parts[g])) for g in names}
    sd = {g: residual_sd(d[ok & (group == g)], parameters=h[g]) for g in names}
    A = sum(curvature(g, sd[g]).sum(0) for g in names)
    effect = {}
    for g in names:
        if g == "picked":
            effect[g] = 1.0
        elif effects is not None and g in effects:
            effect[g] = float(effects[g])
        else:
            effect[g] = sign_design_effect(*lin.image[g])
    B = np.zeros((6, 6))
    for g in names:
        m = ok & (group == g)
        B += effect[g] * ((w[m] ** 2)[:, None, None] * (J[m, :, None] * J[m, None, :])).sum(0)
    try:
        Ainv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return PoseUncertainty.unknown()
    cov = Ainv @ B @ Ainv
    cov = 0.5 * (cov + cov.T)
    return PoseUncertainty(cov, residual_sd_mm=sd, points={g: int((ok & (group == g)).sum()) for g in names},
                           design_effect=effect, parameters=h)


def fit_covariance(model, views, pose, *, picked, up: int, active_deg: float | None = None,
                   active_cache: dict | None = None) -> PoseUncertainty:
    """Covariance of a fitted pose from its residuals (see the module docstring); the
    image groups' sign correlation from this fit's points alone.

    Parameters
    ----------
    model : spinereport.models.VertebraModel
    views : sequence of spinereport.fitting.ViewData
        The views as fitted; each view's ``contour`` holds its picked points first and
        the image contour points, if any, after them.
    pose : (4, 4)
        The fitted pose (local → world).
    picked : sequence of int
        How many of each view's points are picked (the rest are image contour points).
    up : int
        Raster factor of the outline (:func:`spinereport.fitting.raster_factor`).
    active_deg, active_cache
        As :class:`spinereport.fitting.PoseCost`'s (the values do not depend on them).

    Returns
    -------
    PoseUncertainty
    """
    return covariance_from(linearise(model, views, pose, picked=picked, up=up, active_deg=active_deg,
                                     active_cache=active_cache))


def _steps(step: float):
    """The 12 moves of central differences in the fit parameters: ``(12, 3, 3)`` turns and
    ``(12, 3)`` translations, ``+step`` along each parameter then ``-step``."""
    key = float(step)
    if key not in _STEPS:
        dR, dt = [], []
        for sign in (1.0, -1.0):
            for k in range(6):
                p = np.zeros(6)
                p[k] = sign * step
                T = pose_from_params(p, np.eye(4))
                dR.append(T[:3, :3])
                dt.append(T[:3, 3])
        _STEPS[key] = (np.array(dR), np.array(dt))
    return _STEPS[key]


_STEPS: dict = {}


def perturbed(pose, step: float = 1e-2) -> np.ndarray:
    """``(12, 4, 4)``: ``pose`` moved by ``+step`` along each fit parameter, then by
    ``-step`` (:func:`spinereport.fitting.pose_from_params`), for :func:`linear_cov`."""
    dR, dt = _steps(step)
    T = np.asarray(pose, dtype=np.float64)
    out = np.broadcast_to(T, (12, 4, 4)).copy()
    out[:, :3, :3] = dR @ T[:3, :3]
    out[:, :3, 3] = T[:3, 3] + dt
    return out


def linear_cov(values, cov, *, step: float = 1e-2, periods=None) -> np.ndarray:
    """Covariance ``(m, m)`` of a function of one pose from its values ``(12, m)`` at the
    moves of :func:`perturbed` (same ``step``) and the pose's covariance ``(6, 6)``."""
    v = np.asarray(values, dtype=np.float64).reshape(12, -1)
    diff = v[:6] - v[6:]
    if periods is not None:
        per = np.broadcast_to(np.asarray(periods, dtype=np.float64), (v.shape[1],))
        diff = np.where(per > 0, _wrap(diff, np.where(per > 0, per, 1.0)), diff)
    J = diff.T / (2 * step)
    return J @ np.asarray(cov, dtype=np.float64) @ J.T


def _wrap(x, period):
    return np.mod(x + period / 2.0, period) - period / 2.0


def propagate(fun, poses: dict, covariances: dict, *, levels=None, step: float = 1e-2, periods=None):
    """Covariance of ``fun(poses)`` from the poses' covariances, linearised.

    Parameters
    ----------
    fun : callable
        ``dict level -> (4, 4) -> (m,)`` (or a scalar).
    poses : dict level -> (4, 4)
        Where to linearise.
    covariances : dict level -> (6, 6)
        Each level's covariance in the fit parameters about its pose; levels without one
        (or with NaN) make the result NaN where ``fun`` depends on them.
    levels : iterable of str, optional
        The levels ``fun`` depends on (default: every level of ``poses``).
    step : float
        Central-difference step, deg and mm.
    periods : (m,) array-like, optional
        Period of each output (360 for an angle in degrees, 180 for an orientation, 0 or
        None for none): differences are wrapped into half a period either way.

    Returns
    -------
    (m, m) float64
    """
    levels = list(poses) if levels is None else [lv for lv in levels if lv in poses]
    f0 = np.atleast_1d(np.asarray(fun(poses), dtype=np.float64))
    m = len(f0)
    per = np.zeros(m) if periods is None else np.broadcast_to(np.asarray(periods, dtype=np.float64), (m,))
    cov = np.zeros((m, m))
    for lv in levels:
        C = covariances.get(lv)
        Jl = np.empty((m, 6))
        for k in range(6):
            dp = np.zeros(6)
            dp[k] = step
            hi = dict(poses)
            lo = dict(poses)
            hi[lv] = pose_from_params(dp, poses[lv])
            lo[lv] = pose_from_params(-dp, poses[lv])
            diff = np.atleast_1d(np.asarray(fun(hi), dtype=np.float64)) - np.atleast_1d(
                np.asarray(fun(lo), dtype=np.float64))
            diff = np.where(per > 0, _wrap(diff, np.where(per > 0, per, 1.0)), diff)
            Jl[:, k] = diff / (2 * step)
        if not np.any(Jl):
            continue
        if C is None or not np.isfinite(C).all():
            cov[:] = np.nan
            continue
        cov += Jl @ C @ Jl.T
    return cov


def sd_of(cov) -> np.ndarray:
    """Square roots of a covariance's diagonal (NaN stays NaN)."""
    c = np.diag(np.atleast_2d(cov)).copy()
    return np.sqrt(np.where(c < 0, 0.0, c))


#: Variance factors (rx, ry, rz, tx, ty, tz; at least 1) of the covariance of a level
#: refined by an image stage, per (stage, modality): the image term's systematic error.
#: ``"reference"`` is a reference vertebra matched after its edges with some of their
#: turns held (:func:`with_held_turns`), a fit of its own kind: its factors apply to
#: every component, held or not. Calibrated so that 95 % of the refined poses' errors
#: lie within ±1.96 SD over simulated patients, per system
#: (``benchmarks/uncertainty.py --calibrate`` prints them; ``benchmarks/README.md``).
IMAGE_VARIANCE_FACTOR = {
    ("edges", "eos"): (1.0, 1.2, 1.0, 1.0, 1.0, 1.0),
    ("edges", "conventional"): (1.35, 1.65, 1.3, 1.2, 1.5, 1.15),
    ("intensity", "eos"): (2.3, 1.6, 1.4, 1.35, 1.85, 3.4),
    ("intensity", "conventional"): (3.25, 1.7, 1.6, 1.5, 2.3, 8.0),
    ("reference", "eos"): (1.0, 1.85, 1.0, 1.05, 1.0, 2.15),
    ("reference", "conventional"): (1.0, 2.05, 2.25, 1.95, 2.5, 7.95),
}


#: Variance factors (rx, ry, rz, tx, ty, tz), on top of the stage's, of a level refined
#: by an image stage when the case's models were made by ``spinereport models`` from a CT
#: of thick slices (``models.json``; :func:`spinereport._ctedges.thick_slices`), per
#: (modality, kind): such a model's shape is off the bone by up to a slice's height where
#: a slice cuts a near-horizontal surface, an error the same at every click draw that the
#: factors above, fitted on the simulator's true surfaces, do not hold. Kinds: a region's
#: ``reference`` vertebra (whose error every relative pose of its region carries), and
#: the other levels fitted with their ``clicks`` or from their body ``centres`` alone.
#: Calibrated like the stages' factors, on clinic-world cases whose models came from
#: their 2.5 mm chest CT (``benchmarks/matching.py --ct-protocol chest-2.5 --calibrate``;
#: ``benchmarks/README.md``).
THICK_CT_MODELS_FACTOR = {
    ("eos", "clicks"): (3.05, 1.95, 1.35, 1.4, 1.45, 4.05),
    ("eos", "centres"): (6.7, 2.2, 1.6, 1.3, 3.45, 5.75),
    ("eos", "reference"): (3.9, 1.55, 1.4, 1.55, 1.0, 2.45),
    ("conventional", "clicks"): (2.5, 2.0, 1.75, 1.85, 1.95, 2.85),
    ("conventional", "centres"): (4.9, 3.0, 2.55, 2.4, 10.25, 3.65),
    ("conventional", "reference"): (7.4, 4.15, 2.2, 1.15, 1.0, 3.5),
}


def centre_only(case, level: str) -> bool:
    """Whether ``level`` was picked by its body centres alone (fewer than 3 contour
    points in a view): its covariance is then the intensity match's alone."""
    from .case import VIEWS

    return min(len(case.points[level][v].contour) for v in VIEWS) < 3


def fit_kind(case, level: str) -> str:
    """The kind of fit that chooses ``level``'s :data:`THICK_CT_MODELS_FACTOR`: its
    region's ``reference``, or another level fitted with its ``clicks`` or from its body
    ``centres`` alone."""
    if level in set(case.references.values()):
        return "reference"
    return "centres" if centre_only(case, level) else "clicks"


def models_factor(case, level: str) -> np.ndarray:
    """``(6,)`` the :data:`THICK_CT_MODELS_FACTOR` of ``level`` of ``case`` (ones unless
    the case's models come from a CT of thick slices)."""
    from ._ctedges import thick_slices

    sp = getattr(case, "models_ct_spacing_mm", None)
    if sp is None or not thick_slices(sp):
        return np.ones(6)
    return np.maximum(np.asarray(THICK_CT_MODELS_FACTOR[case.modality, fit_kind(case, level)],
                                 dtype=np.float64), 1.0)


def with_image_match(u: PoseUncertainty, r) -> PoseUncertainty:
    """``u`` (the picked points' covariance at the level's pose, or unknown) joined with
    the information of the intensity match that gave the pose
    (:attr:`spinereport.results.ImageMatch.curvature`): ``(u.cov⁻¹ + C)⁻¹``, or ``C⁻¹``
    alone where the picked points give none (a centre-only level). ``u`` as it is for a
    level the match did not refine, or whose curvature is missing or singular."""
    m = getattr(r, "image_match", None)
    if not (r.image_refined and r.image_method == "intensity" and m is not None and m.refined
            and m.curvature is not None):
        return u
    C = np.asarray(m.curvature, dtype=np.float64)
    if C.shape != (6, 6) or not np.isfinite(C).all():
        return u
    try:
        info = C + (np.linalg.inv(u.cov) if np.isfinite(u.cov).all() else 0.0)
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return u
    if not (np.isfinite(cov).all() and (np.diag(cov) > 0).all()):
        return u
    return PoseUncertainty(0.5 * (cov + cov.T), dict(u.residual_sd_mm), dict(u.points), dict(u.design_effect),
                           dict(u.parameters), u.image_scale.copy())


def with_held_turns(u: PoseUncertainty, held: PoseUncertainty, components, *, factors=1.0,
                    held_factors=1.0) -> PoseUncertainty:
    """The covariance of a matched pose whose ``components`` (indices of ``(rx, ..., tz)``)
    were held at another fit's values (a reference's turns at the edges'; see
    :attr:`spinereport.refine.MatchOptions.reference_held_axes`).

    ``u``: the match's covariance as if nothing were held (unscaled), ``held``: the
    other fit's (unscaled); ``factors`` and ``held_factors``: their
    :data:`IMAGE_VARIANCE_FACTOR`. The match's free components respond to the held ones
    by ``b = Σ_fh Σ_hh⁻¹`` (``Σ`` its unscaled covariance: the weights it minimised with),
    so their error is the match's own error less ``b`` times its held components' error
    (of the scaled covariance ``Σ'``), plus ``b`` times the other fit's error ``V``:
    ``Σ'_ff − b Σ'_hf − Σ'_fh bᵀ + b (Σ'_hh + V) bᵀ``; the held components' covariance is
    ``V``, and their cross-covariance ``b V``. The two fits' errors are taken as
    independent. ``u`` scaled by ``factors`` alone where ``held`` is unknown."""
    h = np.asarray(sorted(set(int(k) for k in components)), dtype=int)
    f = np.setdiff1d(np.arange(6), h)
    scaled = u.scaled(np.maximum(np.broadcast_to(factors, 6), 1.0))
    if not len(h):
        return scaled
    other = held.scaled(np.maximum(np.broadcast_to(held_factors, 6), 1.0))
    if not (np.isfinite(u.cov).all() and np.isfinite(other.cov).all()):
        return scaled
    S, Ss, V = u.cov, scaled.cov, other.cov[np.ix_(h, h)]
    try:
        b = S[np.ix_(f, h)] @ np.linalg.inv(S[np.ix_(h, h)])
    except np.linalg.LinAlgError:
        return scaled
    own = (Ss[np.ix_(f, f)] - b @ Ss[np.ix_(h, f)] - Ss[np.ix_(f, h)] @ b.T + b @ Ss[np.ix_(h, h)] @ b.T)
    cov = np.zeros((6, 6))
    cov[np.ix_(h, h)] = V
    cov[np.ix_(f, h)] = b @ V
    cov[np.ix_(h, f)] = (b @ V).T
    cov[np.ix_(f, f)] = own + b @ V @ b.T
    image_scale = scaled.image_scale.copy()
    image_scale[h] = other.image_scale[h]
    return PoseUncertainty(0.5 * (cov + cov.T), dict(u.residual_sd_mm), dict(u.points), dict(u.design_effect),
                           dict(u.parameters), image_scale)


def level_uncertainties(case, acquisition, results: dict, *, options, caches: dict | None = None) -> dict:
    """The covariance of every fitted level's pose, from the points of its final fit.

    The image contour points' sign correlation is a property of the radiograph and the
    edge detector more than of one vertebra: it is estimated per view from the pairs of
    every refined level together (pairs within a level), so that its tail is not lost
    in one level's noise, and each level's design effect takes its own pairs. The
    covariance of a level an image stage refined is then scaled per component by that
    stage's :data:`IMAGE_VARIANCE_FACTOR` for the case's system, and by
    :data:`THICK_CT_MODELS_FACTOR` where the case's models come from a thick-sliced CT.

    Parameters
    ----------
    case : spinereport.case.Case
    acquisition : spinereport.calibration.Acquisition
    results : dict level -> spinereport.results.LevelResult
        A refined level's image contour points are its ``image_contour_px``.
    options : spinereport.fitting.FitOptions
        Gives the outline's raster (``report_raster_mm``) and ``active_deg``.
    caches : dict level -> dict, optional
        The levels' active-set caches (:class:`spinereport.fitting.PoseCost`).

    Returns
    -------
    dict level -> PoseUncertainty (levels that failed are left out; a level whose
    covariance cannot be estimated gets :meth:`PoseUncertainty.unknown`)
    """
    from .case import VIEWS
    from .fitting import ViewData, raster_factor

    def linearised(lv, pose, image_px):
        picked = [case.points[lv][v].contour for v in VIEWS]
        extra = [image_px.get(v, np.zeros((0, 2))) for v in VIEWS]
        views = [ViewData(v, acquisition.cameras[v], np.vstack([p, e]), case.spacing_mm)
                 for v, p, e in zip(VIEWS, picked, extra)]
        try:
            lin = linearise(case.models[lv], views, pose, picked=[len(p) for p in picked],
                            up=raster_factor(views, options.report_raster_mm), active_deg=options.active_deg,
                            active_cache=(caches or {}).get(lv))
        except (ValueError, np.linalg.LinAlgError):
            return None
        for g, (pts, signed) in lin.image.items():
            pairs.setdefault(lv, {})[g] = sign_pairs(pts, signed)
        return lin

    lins, held, pairs = {}, {}, {}
    for lv, r in results.items():
        if r.status != "ok" or r.pose is None:
            continue
        if centre_only(case, lv):                # its match alone
            lins[lv] = None
            continue
        lins[lv] = linearised(lv, r.pose, r.image_contour_px if r.image_refined else {})
        m = r.image_match
        if lins[lv] is not None and r.image_refined and m is not None and m.refined and m.held_axes:
            # the edges' fit whose turns the match held: its image points pool with the others'
            held[lv] = linearised(lv, m.held_pose, m.held_contour_px)
    pooled = {}
    for by_group in pairs.values():
        for g, (count, total, _n) in by_group.items():
            c, t = pooled.get(g, (0.0, 0.0))
            pooled[g] = (c + count, t + total)
    rho = {g: sign_correlation(c, t) for g, (c, t) in pooled.items()}
    effects = {lv: {g: design_effect(count, n, rho[g]) for g, (count, _t, n) in by_group.items()}
               for lv, by_group in pairs.items()}
    out = {}
    for lv, lin in lins.items():
        out[lv] = PoseUncertainty.unknown() if lin is None else covariance_from(lin, effects.get(lv))
        out[lv] = with_image_match(out[lv], results[lv])
    # the image term's systematic error: its stage's calibrated factor for this system,
    # and the models' where they come from a thick-sliced CT
    for lv, u in out.items():
        r = results[lv]
        if not (r.image_refined and np.isfinite(u.cov).all()):
            continue
        models = models_factor(case, lv)
        if lv in held:
            factors = np.maximum(IMAGE_VARIANCE_FACTOR["reference", case.modality], 1.0) * models
            axes = ["xyz".index(a) for a in r.image_match.held_axes]
            edges = PoseUncertainty.unknown() if held[lv] is None else covariance_from(held[lv], effects.get(lv))
            out[lv] = with_held_turns(u, edges, axes, factors=factors, held_factors=factors)
        else:
            out[lv] = u.scaled(np.maximum(IMAGE_VARIANCE_FACTOR[r.image_method, case.modality], 1.0) * models)
    return out
