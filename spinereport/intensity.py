"""Intensity-based 2D/3D registration of one vertebra: its DRR against the radiographs.

The numerical core of the image-matching stage (:mod:`spinereport.refine` drives it per
level; no I/O here). As the 2D/3D registration field does it (xreg, DiffDRR,
Autoscoper): the vertebra's own DRR (:mod:`spinereport.drr`), with its neighbours'
shadows added, is compared with each radiograph over a region of interest, and the pose
moved until they agree — coarse to fine, the operator's picked points staying in the
cost.

Similarity
----------
Over the region of interest of each view (the vertebra's projection at the current
pose, widened by ``pad_mm``), sampled every ``spacing_mm`` at the detector (the
radiograph's pixels averaged in blocks; the DRR splatted into the same cells), both
images are smoothed by a Gaussian of ``sigma`` samples and differentiated. Each gradient
field ``g`` is normalised pointwise, ``ĝ = g / sqrt(|g|² + ε²)``, with ``ε`` a fraction
``eps_fraction`` of a high percentile of ``|g|`` in the region: a weak gradient counts by
its size, a strong one by its direction only, so neither the contrast of the bone nor a
strong foreign edge (a rib, the diaphragm, a lung border, the skin) weighs more than the
vertebra's own edges, and an affine change of either image's intensities changes
nothing. The residual of a sample is ``ĝ_I − s ĝ_P`` (``s`` the least-squares scale of
the prediction), and the cost a Cauchy loss of it (scale ``cauchy``): where the
radiograph shows what the prediction does not (ribs, organs, markers, another level's
unmodelled part), the samples count little. The *similarity* reported is the robustly
weighted correlation of the two normalised fields (1 when they agree everywhere).

Cost and optimiser
------------------
The optimiser (:func:`levenberg_marquardt`) is handed *terms*, each giving its value and
whitened residuals with their Jacobian with respect to the six parameters of
:func:`spinereport.fitting.pose_from_params` about a pose; it knows none of them:

* :class:`ImageTerm` — the similarity above, the DRR's derivatives computed with it
  (:func:`spinereport.drr.render`), weighted by ``image_weight``;
* :class:`ClickTerm` — the picked contour points' distances to the model's outer
  outline (:class:`spinereport.fitting.PoseCost`) over their noise: the operator's
  statement, which the image cannot override beyond what that noise allows;
* :class:`CentreTerm` — the picked body centres (centre-only levels);
* :class:`PriorTerm` — a Gaussian prior on the orientation (centre-only levels: the
  neighbours').

:func:`register` runs the levels of the pyramid (``spacings_mm``), each from the last
one's optimum with its own region and samples; terms that can (the clicks') are
linearised once per level (:class:`LinearisedTerm`). With several starts, all are
optimised at the coarsest level on common samples, and the best and the best that ended
elsewhere go on to the second, where the lower cost wins. It returns a
:class:`Registration` with the quality of the match: the similarity before and after
(overall and per view), the image term's curvature (as standard deviations of each pose
component from the image alone) and the runner-up's similarity (an ambiguity measure).

Pixels ``[column, row]``; mm at the detector; poses local → world 4×4.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .fitting import pose_from_params

# The DRR renderer, and scipy.ndimage, are imported where a match runs: the pipeline
# imports this module for its options, and a run whose levels the edges all refine
# never matches.
if TYPE_CHECKING:
    from .drr import BoneVolume, Grid

__all__ = ["IntensityOptions", "VolumePyramid", "ViewImage", "Neighbour", "ViewPatch", "ImageTerm",
           "ClickTerm", "LinearisedTerm", "CentreTerm", "PriorTerm", "Registration", "levenberg_marquardt", "register",
           "build_patches", "block_means", "gradient_field", "normalised_gradients"]


@dataclass(frozen=True)
class IntensityOptions:
    """Settings of the intensity registration (mm at the detector unless stated)."""

    #: Sample spacing of each level of the coarse-to-fine pyramid, and the most
    #: Levenberg–Marquardt iterations there.
    spacings_mm: tuple = (2.8, 1.4, 0.7)
    iterations: tuple = (6, 4, 3)
    #: Gaussian smoothing before differentiation, samples.
    sigma: float = 1.0
    #: Margin of the region of interest about the vertebra's projection.
    pad_mm: float = 5.0
    #: ``ε`` of the pointwise normalisation: this fraction of the ``eps_percentile``-th
    #: percentile of the gradient magnitude over the region.
    eps_fraction: float = 0.5
    eps_percentile: float = 90.0
    #: Cauchy scale of the residuals (normalised gradient units).
    cauchy: float = 0.5
    #: Weight of the image term against the whitened clicks (χ²/2 of their distances
    #: over their noise).
    image_weight: float = 1.0
    #: A level stops when a step moves less than this (degrees and mm).
    tol: float = 0.003
    #: With several starts, the coarsest level's region is widened by this, so that the
    #: same samples serve every start; and at most this many of its distinct ends go on
    #: to the next level.
    start_pad_mm: float = 5.0
    coarse_candidates: int = 3
    #: The match's quality (similarity, curvature) is taken on the finest level whose
    #: samples are at least this far apart, so that it compares between pyramids.
    quality_mm: float = 0.7
    #: The volume is averaged down (by 2, 4) while its voxels, as seen at the detector,
    #: stay below this many samples.
    voxel_samples: float = 1.0


def block_means(image: np.ndarray, grid: Grid) -> np.ndarray:
    """Mean of the ``step × step`` pixels about each sample of ``grid`` (``step`` a whole
    number of pixels, samples at block centres), ``(h, w)`` float64; beyond the image,
    its edge repeats."""
    s = int(round(grid.step))
    h, w = grid.shape
    half = (s - 1) / 2.0
    c_lo = int(round(grid.c0 - half))
    r_lo = int(round(grid.r0 - half))
    H, W = image.shape
    cols = np.clip(np.arange(c_lo, c_lo + w * s), 0, W - 1)
    rows = np.clip(np.arange(r_lo, r_lo + h * s), 0, H - 1)
    block = np.asarray(image[np.ix_(rows, cols)], dtype=np.float64)
    return block.reshape(h, s, w, s).mean(axis=(1, 3))


@functools.lru_cache(maxsize=16)
def _gauss_kernels(sigma: float):
    """The Gaussian of ``sigma`` samples and its derivative, truncated at 3 SD (as
    ``scipy.ndimage.gaussian_filter(..., truncate=3.0)`` makes them), reversed for
    ``correlate1d``."""
    r = int(3.0 * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * x * x / (sigma * sigma))
    g /= g.sum()
    dg = -x / (sigma * sigma) * g
    return g[::-1].copy(), dg[::-1].copy()


def gradient_field(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-derivative gradient (d/dcolumn, d/drow) of the last two axes of ``img``,
    stacked first: ``(2, ...)``, per sample (``scipy.ndimage.gaussian_filter`` with
    ``order`` (0, 1) and (1, 0), edges repeated, truncated at 3 SD)."""
    from scipy import ndimage

    g, dg = _gauss_kernels(float(sigma))
    rows, cols = img.ndim - 2, img.ndim - 1
    sr = ndimage.correlate1d(img, g, axis=rows, mode="nearest")
    sc = ndimage.correlate1d(img, g, axis=cols, mode="nearest")
    gx = ndimage.correlate1d(sr, dg, axis=cols, mode="nearest")
    gy = ndimage.correlate1d(sc, dg, axis=rows, mode="nearest")
    return np.stack([gx, gy])


def _eps(g: np.ndarray, fraction: float, percentile: float) -> float:
    mag = np.sqrt((g ** 2).sum(axis=0)).ravel()
    e = fraction * float(np.percentile(mag, percentile)) if mag.size else 0.0
    return max(e, 1e-12)


def normalised_gradients(g: np.ndarray, eps: float, jac: np.ndarray | None = None):
    """``ĝ = g / sqrt(|g|² + ε²)`` of a field ``g (2, h, w)`` and, given ``jac (6, 2, h,
    w)`` (the derivatives of ``g``), those of ``ĝ``: ``(ĝ, dĝ or None)``."""
    n2 = (g ** 2).sum(axis=0) + eps * eps
    n = np.sqrt(n2)
    gh = g / n
    if jac is None:
        return gh, None
    dot = (g[None] * jac).sum(axis=1)                       # (6, h, w)
    return jac / n - g[None] * (dot / (n2 * n))[:, None], gh


class VolumePyramid:
    """A :class:`~spinereport.drr.BoneVolume` and its block averages (by 2 and 4), made
    when first asked for."""

    def __init__(self, base: BoneVolume):
        self.base = base
        self._levels = {1: base}

    def at(self, factor: int) -> BoneVolume:
        f = int(factor)
        if f not in self._levels:
            self._levels[f] = self.base.downsampled(f)
        return self._levels[f]

    def factor_for(self, sample_mm: float, magnification: float, voxel_samples: float) -> int:
        """The largest factor (1, 2, 4) whose voxels, magnified, span at most
        ``voxel_samples`` samples of ``sample_mm``."""
        f = 1
        while f < 4 and 2 * f * self.base.voxel_mm * magnification <= voxel_samples * sample_mm:
            f *= 2
        return f


@dataclass(frozen=True)
class ViewImage:
    """One view's radiograph ``image (H, W)`` (bone brighter), camera and pixel spacing
    ``(s_row, s_col)``."""

    name: str
    camera: object
    image: np.ndarray
    spacing_mm: tuple


@dataclass(frozen=True)
class Neighbour:
    """A neighbouring level's volume and pose: its shadow joins the prediction."""

    volume: VolumePyramid
    pose: np.ndarray


@dataclass
class ViewPatch:
    """One view's fixed data at one pyramid level: the sample grid, the radiograph's
    normalised gradients ``(2, h, w)``, the neighbours' line integrals ``(h, w)``, the
    prediction's ``ε``, the sample weights ``(h, w)`` and the volume to splat."""

    name: str
    camera: object
    grid: Grid
    g_image: np.ndarray
    background: np.ndarray
    eps_pred: float
    weight: np.ndarray
    volume: BoneVolume


def _magnification(camera, point) -> float:
    """Pixels per mm across the beam at ``point``, from the camera's own projection."""
    p = np.asarray(point, float)
    u0 = camera.project(p[None])[0]
    d = camera.ray_direction(p[None])[0]
    e = np.cross(d, [0.0, 0.0, 1.0])
    if np.linalg.norm(e) < 1e-6:
        e = np.cross(d, [1.0, 0.0, 0.0])
    e /= np.linalg.norm(e)
    u1 = camera.project((p + e)[None])[0]
    return float(np.linalg.norm(u1 - u0))


def build_patches(volume: VolumePyramid, views, pose, *, spacing_mm: float, neighbours=(),
                  options: IntensityOptions = IntensityOptions(), extra_pad_mm: float = 0.0) -> list[ViewPatch]:
    """The :class:`ViewPatch` of each view at ``pose`` for one pyramid level (the region
    widened by ``extra_pad_mm`` beyond ``options.pad_mm``)."""
    from .drr import Grid, render

    pose = np.asarray(pose, dtype=np.float64)
    P, _ = volume.base.points
    sub = P[:: max(1, len(P) // 4000)]
    world = sub @ pose[:3, :3].T + pose[:3, 3]
    out = []
    for v in views:
        px = min(v.spacing_mm)
        s = max(1, int(round(spacing_mm / px)))
        uv = v.camera.project(world)
        pad = (options.pad_mm + extra_pad_mm) / px
        H, W = v.image.shape
        lo = np.maximum(np.floor(uv.min(0) - pad), 0)
        hi = np.minimum(np.ceil(uv.max(0) + pad), [W - 1, H - 1])
        if (hi - lo < 4 * s).any():
            raise ValueError(f"the vertebra's projection lies outside the {v.name} radiograph")
        w = int((hi[0] - lo[0]) // s) + 1
        h = int((hi[1] - lo[1]) // s) + 1
        grid = Grid(float(lo[0] + (s - 1) / 2.0), float(lo[1] + (s - 1) / 2.0), float(s), (h, w))
        sample_mm = s * px
        mag = _magnification(v.camera, pose[:3, 3]) * px              # detector mm per mm
        f = volume.factor_for(sample_mm, mag, options.voxel_samples)
        vol = volume.at(f)
        gi = gradient_field(block_means(v.image, grid), options.sigma)
        gi, _ = normalised_gradients(gi, _eps(gi, options.eps_fraction, options.eps_percentile))
        bg = np.zeros((h, w))
        for nb in neighbours:
            bg += render(nb.volume.at(f), v.camera, nb.pose, grid)[0]
        D = render(vol, v.camera, pose, grid)[0] + bg
        eps_p = _eps(gradient_field(D, options.sigma), options.eps_fraction, options.eps_percentile)
        out.append(ViewPatch(v.name, v.camera, grid, gi, bg, eps_p, np.ones((h, w)), vol))
    return out


class ImageTerm:
    """The image half of the cost over a set of :class:`ViewPatch` (see the module
    docstring): ``weight`` × the Cauchy loss of ``ĝ_I − s ĝ_P`` summed over the samples."""

    def __init__(self, patches, options: IntensityOptions, *, weight: float | None = None):
        self.patches = list(patches)
        self.options = options
        self.weight = options.image_weight if weight is None else float(weight)
        self.renders = 0
        self.n_samples = sum(p.weight.size for p in self.patches)

    def _predicted(self, patch: ViewPatch, pose, jacobian: bool):
        from .drr import render

        D, J = render(patch.volume, patch.camera, pose, patch.grid, jacobian=jacobian)
        self.renders += 1
        g = gradient_field(D + patch.background, self.options.sigma)
        if not jacobian:
            return normalised_gradients(g, patch.eps_pred)[0], None
        Jg = gradient_field(J, self.options.sigma).transpose(1, 0, 2, 3)   # (6, 2, h, w)
        Jh, gh = normalised_gradients(g, patch.eps_pred, Jg)
        return gh, Jh

    @staticmethod
    def _scaled(patch, gh):
        num = float((patch.weight * (patch.g_image * gh).sum(axis=0)).sum())
        den = float((patch.weight * (gh * gh).sum(axis=0)).sum()) + 1e-12
        return max(num / den, 1e-3)

    def evaluate(self, pose, jacobian: bool = True):
        """``(value, r (n,), J (n, 6))``: the cost and, with ``jacobian``, its whitened
        IRLS residuals and their derivatives (else ``r`` and ``J`` are None)."""
        c = self.options.cauchy
        total = 0.0
        rs, Js = [], []
        parts = {}
        for p in self.patches:
            gh, Jh = self._predicted(p, pose, jacobian)
            s = self._scaled(p, gh)
            r = p.g_image - s * gh
            r2 = (r ** 2).sum(axis=0)
            total += float((p.weight * 0.5 * c * c * np.log1p(r2 / (c * c))).sum())
            parts[p.name] = self._parts(p, gh, r2)
            if jacobian:
                sw = np.sqrt(self.weight * p.weight / (1.0 + r2 / (c * c)))
                rs.append((sw[None] * r).reshape(-1))
                Js.append((sw[None, None] * (-s * Jh)).reshape(6, -1).T)
        self._last = (np.array(pose, dtype=np.float64), parts)
        if not jacobian:
            return self.weight * total, None, None
        return self.weight * total, np.concatenate(rs), np.vstack(Js)

    def _parts(self, p, gh, r2):
        c = self.options.cauchy
        w = p.weight / (1.0 + r2 / (c * c))
        return (float((w * (p.g_image * gh).sum(axis=0)).sum()), float((w * (p.g_image ** 2).sum(axis=0)).sum()),
                float((w * (gh ** 2).sum(axis=0)).sum()))

    def similarity(self, pose) -> float:
        """The robustly weighted correlation of the normalised gradient fields over all
        views (1: the same fields)."""
        parts = self._similarity_parts(pose)
        num, den_i, den_p = (sum(p[k] for p in parts.values()) for k in range(3))
        return num / math.sqrt(max(den_i * den_p, 1e-24))

    def similarities(self, pose) -> dict:
        """:meth:`similarity` of each view alone: view name -> value."""
        return {v: num / math.sqrt(max(di * dp, 1e-24)) for v, (num, di, dp) in self._similarity_parts(pose).items()}

    def _similarity_parts(self, pose) -> dict:
        last = getattr(self, "_last", None)
        if last is not None and np.array_equal(last[0], np.asarray(pose, dtype=np.float64)):
            return last[1]
        out = {}
        for p in self.patches:
            gh, _ = self._predicted(p, pose, False)
            r = p.g_image - self._scaled(p, gh) * gh
            out[p.name] = self._parts(p, gh, (r ** 2).sum(axis=0))
        return out


class ClickTerm:
    """The picked contour points: ``PoseCost`` distances over their noise ``sigma_mm``,
    least squares (Huber beyond ``huber`` noise units, for the occasional slip)."""

    def __init__(self, cost, sigma_mm: float, *, huber: float = 3.0):
        self.cost = cost
        self.sigma = float(sigma_mm)
        self.huber = float(huber)

    def distances(self, pose):
        self.cost.set_base(pose)
        d, J, _ = self.cost.linearised(np.zeros(6))
        return d, J

    def evaluate(self, pose, jacobian: bool = True):
        d, J = self.distances(pose)
        z = np.abs(d) / self.sigma
        k = self.huber
        value = float(np.where(z <= k, 0.5 * z * z, k * z - 0.5 * k * k).sum())
        if not jacobian:
            return value, None, None
        sw = np.sqrt(np.where(z <= k, 1.0, k / np.maximum(z, 1e-12))) / self.sigma
        return value, sw * d, sw[:, None] * J

    def chi2(self, pose) -> float:
        """``Σ (d / sigma)²`` at ``pose``."""
        return float(((self.distances(pose)[0] / self.sigma) ** 2).sum())

    def frozen(self, pose) -> "LinearisedTerm":
        """This term linearised at ``pose`` (its residuals' first-order model: a pyramid
        level moves the pose little, and the outline's distances are smooth there)."""
        _, r, J = self.evaluate(pose, True)
        return LinearisedTerm(pose, r, J)


def _rotvec_deg(R) -> np.ndarray:
    """The rotation vector of ``R`` (3×3) in degrees (angles below 179°)."""
    c = min(max((np.trace(R) - 1.0) / 2.0, -1.0), 1.0)
    angle = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = math.sin(angle)
    k = 0.5 if angle < 1e-6 else angle / (2.0 * s)
    return np.degrees(v * k)


class LinearisedTerm:
    """``½ |r0 + J0 δ|²``, ``δ`` the parameters of a pose about ``pose0`` (the rotation
    vector in degrees and the translation in mm: :func:`pose_from_params`'s to first
    order)."""

    def __init__(self, pose0, r0, J0):
        self.pose0 = np.array(pose0, dtype=np.float64)
        self.r0 = np.asarray(r0, dtype=np.float64)
        self.J0 = np.asarray(J0, dtype=np.float64)

    def evaluate(self, pose, jacobian: bool = True):
        P = np.asarray(pose, dtype=np.float64)
        delta = np.r_[_rotvec_deg(P[:3, :3] @ self.pose0[:3, :3].T), P[:3, 3] - self.pose0[:3, 3]]
        r = self.r0 + self.J0 @ delta
        return 0.5 * float(r @ r), (r if jacobian else None), (self.J0 if jacobian else None)


class CentreTerm:
    """Picked body centres: the projection of the vertebra's origin against the centre
    picked in each view, ``(camera, [column, row], (s_row, s_col))``, SD ``sigma_mm``
    per image axis."""

    def __init__(self, picks, sigma_mm: float):
        from .geometry import posed_rational

        self.picks = [(posed_rational(cam, np.eye(4)), np.asarray(c, float), np.array([sp[1], sp[0]], float))
                      for cam, c, sp in picks]
        self.sigma = float(sigma_mm)

    def evaluate(self, pose, jacobian: bool = True):
        x = np.r_[np.asarray(pose, float)[:3, 3], 1.0]
        rs, Js = [], []
        for (A, B), c, mm in self.picks:
            w = B @ x
            uv = (A @ x) / w
            rs.append((uv - c) * mm / self.sigma)
            # the camera's rational form differentiated: d(pixel)/d(origin)
            Js.append(((A[:, :3] - uv[:, None] * B[:, :3]) / w[:, None]) * (mm / self.sigma)[:, None])
        r = np.concatenate(rs)
        if not jacobian:
            return 0.5 * float(r @ r), None, None
        J = np.zeros((len(r), 6))
        J[:, 3:] = np.vstack(Js)
        return 0.5 * float(r @ r), r, J


class PriorTerm:
    """A Gaussian prior on the pose about ``centre`` (4×4): SDs ``sd`` (6,: the rotation
    vector's components in degrees, the translation in mm; ``inf`` for none)."""

    def __init__(self, centre, sd):
        self.centre = np.asarray(centre, dtype=np.float64)
        self.sd = np.asarray(sd, dtype=np.float64)

    def _params(self, pose):
        P = np.asarray(pose, dtype=np.float64)
        return np.r_[_rotvec_deg(P[:3, :3] @ self.centre[:3, :3].T), P[:3, 3] - self.centre[:3, 3]]

    def evaluate(self, pose, jacobian: bool = True):
        r = self._params(pose) / self.sd
        if not jacobian:
            return 0.5 * float(r @ r), None, None
        return 0.5 * float(r @ r), r, np.diag(1.0 / self.sd)


@dataclass
class LMResult:
    """Where :func:`levenberg_marquardt` ended: pose, cost, steps taken, the
    Gauss–Newton curvature ``JᵀJ`` of each term at the end (in the order given), and
    each term's ``(value, r, J)`` there."""

    pose: np.ndarray
    value: float
    iterations: int
    curvatures: list = field(default_factory=list)
    evaluations: list = field(default_factory=list)


def levenberg_marquardt(terms, pose, *, iterations: int = 10, tol: float = 0.003, mu: float = 1e-3) -> LMResult:
    """Minimise the sum of the terms from ``pose``.

    Each term has ``evaluate(pose, jacobian) -> (value, r (n,), J (n, 6))``: its value and
    whitened residuals (``½ Σ r²`` its local quadratic model) with their derivatives
    with respect to the parameters of :func:`~spinereport.fitting.pose_from_params` about
    ``pose``. A step is linearised where it lands and kept only if the sum falls; the
    damping grows on a refusal and shrinks on a success. Stops after ``iterations``
    kept steps, when a step moves less than ``tol`` (degrees, mm), or when no damping
    finds a lower value.
    """
    pose = np.array(pose, dtype=np.float64)
    evals = [t.evaluate(pose, True) for t in terms]
    f = sum(e[0] for e in evals)
    it = 0
    while it < iterations:
        r = np.concatenate([e[1] for e in evals])
        J = np.vstack([e[2] for e in evals])
        H = J.T @ J
        g = J.T @ r
        kept = False
        for _ in range(6):
            try:
                delta = -np.linalg.solve(H + mu * np.diag(np.diag(H) + 1e-9), g)
            except np.linalg.LinAlgError:
                break
            trial = pose_from_params(delta, pose)
            tev = [t.evaluate(trial, True) for t in terms]
            ft = sum(e[0] for e in tev)
            if ft < f:
                pose, f, evals = trial, ft, tev
                mu = max(mu / 4.0, 1e-7)
                kept = True
                break
            mu *= 8.0
        if not kept:
            break
        it += 1
        if np.abs(delta).max() < tol:
            break
    curv = [e[2].T @ e[2] for e in evals]
    return LMResult(pose, f, it, curv, evals)


@dataclass
class Registration:
    """The outcome of :func:`register`.

    ``pose`` (4×4); ``similarity`` and ``similarity_start`` at the end and at the
    start, on the finest level whose samples are ``quality_mm`` apart or more; ``sd`` (6,) the standard deviations of the pose parameters
    (degrees, mm) from the image term's curvature alone, its residuals' variance and one
    independent sample per smoothing area; ``curvature`` (6, 6) that curvature (per
    degree, mm, squared); ``value`` the total cost; ``start`` the label of the start
    that won, and with several starts ``start_similarity`` its similarity at the
    second level and ``runner_up`` that of the best other start, where it ended more
    than 2° or 2 mm away (NaN for none), at ``runner_up_pose``; ``iterations`` per pyramid
    level; ``renders``; ``seconds``; ``view_similarity`` each view's similarity at the
    end.
    """

    pose: np.ndarray
    similarity: float
    similarity_start: float
    sd: np.ndarray
    curvature: np.ndarray
    value: float
    start: str = ""
    start_similarity: float = float("nan")
    runner_up: float = float("nan")
    runner_up_pose: np.ndarray | None = None
    iterations: list = field(default_factory=list)
    renders: int = 0
    seconds: float = float("nan")
    view_similarity: dict = field(default_factory=dict)


def register(volume: VolumePyramid, views, pose, *, neighbours=(), terms=(), starts=None,
             options: IntensityOptions = IntensityOptions()) -> Registration:
    """Register one vertebra's DRR to its radiographs, coarse to fine.

    Parameters
    ----------
    volume : VolumePyramid
        The vertebra.
    views : sequence of ViewImage
        Its radiographs (both views).
    pose : (4, 4)
        Start (local → world).
    neighbours : sequence of Neighbour
        Levels whose shadows join the prediction, at their poses.
    terms : sequence
        Other cost terms (:class:`ClickTerm`, :class:`CentreTerm`, :class:`PriorTerm`).
    starts : sequence of (label, (4, 4)), optional
        Starts tried at the coarsest level (default ``pose`` alone). Its distinct ends
        of lowest cost (at most ``coarse_candidates``) are taken to the next level, with
        the first start as it was when every start ended away from it; the lowest cost
        there wins, and the best of the others that ended elsewhere gives the
        ``runner_up`` (its similarity there: an ambiguity measure).
    """
    t0 = time.perf_counter()
    o = options
    terms = list(terms)
    starts = list(starts) if starts else [("start", np.asarray(pose, float))]
    many = len(starts) > 1
    pad = o.start_pad_mm if many else 0.0
    renders = 0
    iters = []
    label, best_sim, runner, runner_pose = starts[0][0], float("nan"), float("nan"), None
    # Terms that can be linearised are, once per level, at the pose the level starts from.
    def level_terms(P):
        return [t.frozen(P) if hasattr(t, "frozen") else t for t in terms]

    # Coarsest level: every start scored on the same samples (those about the first one,
    # widened to hold the others), so that their costs compare.
    img = ImageTerm(build_patches(volume, views, starts[0][1], spacing_mm=o.spacings_mm[0], neighbours=neighbours,
                                  options=o, extra_pad_mm=pad), o)
    ends = sorted(((r.value, lbl, r) for lbl, P in starts
                   for r in [levenberg_marquardt([img] + level_terms(P), P, iterations=o.iterations[0],
                                                 tol=o.tol)]),
                  key=lambda x: x[0])
    renders += img.renders
    best = ends[0][2]
    label = ends[0][1]
    iters.append(best.iterations)
    levels = list(zip(o.spacings_mm, o.iterations))[1:]
    if many:
        # The coarsest level's distinct ends (more than 2° or 2 mm apart), the best
        # ``coarse_candidates`` of them, go on to the next level, and so does the first
        # start as it was when the coarsest level moved every start away from it: blurred
        # samples can hold optima that a neighbouring bone made (a scapula, a rib), where
        # finer ones do not. There, on common samples, the lowest cost wins.
        goes_on = [(label, best.pose)]
        for e in ends[1:]:
            if len(goes_on) < o.coarse_candidates and all(_apart(e[2].pose, P) for _, P in goes_on):
                goes_on.append((e[1], e[2].pose))
        if not any(not _apart(e[2].pose, starts[0][1]) for e in ends):
            goes_on.append(starts[0])
        if len(goes_on) > 1 and levels:
            sp, n_it = levels[0]
            img = ImageTerm(build_patches(volume, views, best.pose, spacing_mm=sp, neighbours=neighbours,
                                          options=o, extra_pad_mm=pad), o)
            fits = sorted(((r.value, lbl, r) for lbl, P in goes_on
                           for r in [levenberg_marquardt([img] + level_terms(P), P, iterations=n_it, tol=o.tol)]),
                          key=lambda x: x[0])
            renders += img.renders
            _, label, best = fits[0]
            best_sim = img.similarity(best.pose)
            rival = next((f[2] for f in fits[1:] if _apart(f[2].pose, best.pose)), None)
            if rival is not None:
                runner, runner_pose = img.similarity(rival.pose), rival.pose
            iters.append(best.iterations)
            levels = levels[1:]
        else:
            best_sim = img.similarity(best.pose)
    quality = None
    for sp, n_it in levels:
        img = ImageTerm(build_patches(volume, views, best.pose, spacing_mm=sp, neighbours=neighbours, options=o), o)
        best = levenberg_marquardt([img] + level_terms(best.pose), best.pose, iterations=n_it, tol=o.tol)
        renders += img.renders
        iters.append(best.iterations)
        if sp >= o.quality_mm - 1e-9:
            quality = img
    # quality, on the samples of the finest level at least quality_mm apart (finer
    # samples hold more of the radiograph's noise: their similarity is not comparable)
    if quality is None or quality is img:
        quality = img
        _, r, J = best.evaluations[0] if best.evaluations else img.evaluate(best.pose, True)
    else:
        _, r, J = quality.evaluate(best.pose, True)
    renders += len(views)
    sim = quality.similarity(best.pose)               # from the last evaluation's parts
    per_view = quality.similarities(best.pose)
    finest_start = quality.similarity(np.asarray(pose, float))
    renders += len(views)
    Hn = (J.T @ J) / quality.weight                   # the image term's curvature, unweighted
    res2 = float(r @ r) / quality.weight / max(len(r), 1)
    area = 4.0 * math.pi * o.sigma ** 2               # samples per independent one
    cov_scale = res2 * area
    try:
        cov = np.linalg.inv(Hn) * cov_scale
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(6, np.inf)
    return Registration(best.pose, sim, finest_start, sd, Hn / cov_scale, best.value, label, best_sim, runner,
                        runner_pose, iters, renders, time.perf_counter() - t0, per_view)


def _apart(A, B, deg: float = 2.0, mm: float = 2.0) -> bool:
    """Whether two poses differ by more than ``deg`` or ``mm``."""
    dR = np.asarray(A)[:3, :3] @ np.asarray(B)[:3, :3].T
    turn = math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return turn > deg or float(np.linalg.norm(np.asarray(A)[:3, 3] - np.asarray(B)[:3, 3])) > mm
