"""Image contours: the radiograph's own edges along each fitted outline.

An extension of the paper. Its D_mean uses only the ~20 points per view an operator
picked; with 0.5 mm picking noise those points leave the pose uncertain by a few tenths
of a degree, and a reference vertebra's orientation error is multiplied by the distance
to every level of its region. The radiograph shows the whole outline. This stage finds
it, at every half millimetre of the fitted model's outer outline, by matching the image
against the model's own projection:

1. **Samples.** Points ``P`` on the outer outline of the model projected at its fitted
   pose (:func:`spinereport.silhouette.outer_segments`), every ``step_mm``, with their
   outward unit normals ``N`` (towards the side the model's shadow does not cover).
2. **Model profiles.** The model's *thickness image*: per detector position, the length
   of the ray inside the mesh (:func:`spinereport._kernels.thickness`, on a raster of at
   most ``raster_mm`` and at most a detector pixel, the vertices projected by the case's
   own camera model), summed with the neighbouring levels' at their fitted poses, since
   their shadows overlap.
3. **Matching.** Along each normal, the image profile ``I(s)`` (averaged over five
   parallel lines 0.25 mm apart, smoothed by a Gaussian of ``sigma_mm``) is regressed on
   ``a + c s + b M(s - δ)`` where ``M`` is the model profile with this level's part
   shifted by ``δ`` (smoothed by ``sigma_mm`` and a detector blur of ``blur_mm``); the
   shift with the best fit (``R²``, ``b > 0``: bone brighter) is the distance from the
   model's outline to the image's, along ``N``, in mm. Sub-step by a parabola.
4. **Offset.** A radiograph's edges need not lie on the anatomical surface the operator
   picks on (the CT model's threshold, the radiograph's blur and scatter move them
   alike everywhere). The median shift over every level of a view, against the fits to
   the picked points alone (which are unbiased), is that view's offset; it is
   subtracted. Shifts further than ``trim_mm`` from it are dropped as outliers (another
   bone, a marker, a soft-tissue edge). A view, or a level in it, whose shifts spread
   widely about the offset, or fit poorly, shows no outline to follow (noise, a
   radiograph that is not of this subject) and is not used (:class:`EdgeOptions`).

The image contour points ``P + (δ - offset) N`` then join the picked points in D_mean
(equation 1, unchanged: the mean distance of the points to the outer outline). The
reported ``d_mean_mm`` stays the paper's, over the picked points only.

Pixels ``[column, row]``; ``spacing_mm`` ``(s_row, s_col)``; distances along a normal
in mm at the detector.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _kernels as K
from .geometry import posed_rational
from .silhouette import outer_segments

__all__ = ["EdgeOptions", "Raster", "ViewEdges", "outline_samples", "thickness_raster",
           "profile_shifts", "detect_view", "spread_mm", "contour_points"]


@dataclass(frozen=True)
class EdgeOptions:
    """Settings of the image contour stage (mm at the detector unless stated)."""

    #: Spacing of the samples along the outline.
    step_mm: float = 0.5
    #: Half width of the profile window compared around each sample.
    half_window_mm: float = 2.0
    #: Largest shift searched either way.
    max_shift_mm: float = 1.2
    #: Profile sampling step.
    profile_step_mm: float = 0.1
    #: Gaussian smoothing of both profiles (SD).
    sigma_mm: float = 0.35
    #: Detector blur assumed for the model's profile (SD).
    blur_mm: float = 0.3
    #: Offsets of the parallel profile lines averaged, along the outline.
    tangential_mm: tuple = (-0.5, -0.25, 0.0, 0.25, 0.5)
    #: Least R² of the profile fit for a sample to count.
    min_r2: float = 0.5
    #: Shifts further than this from the view's offset are outliers.
    trim_mm: float = 0.8
    #: A view's edges are used only if the robust SD (1.4826 × median absolute
    #: deviation) of all its shifts about the offset is at most ``max_spread_mm`` and
    #: their median R² at least ``min_median_r2``; a level's in it are not used when its own
    #: shifts' robust SD exceeds ``max_level_spread_mm`` *and* their median R² is below
    #: ``min_median_r2`` (a real outline crossed by other bones or markers spreads its
    #: shifts but still fits well). Measured about the fits to the picked
    #: points: radiographs of the vertebrae give 0.3-0.5 mm and R² 0.9-0.95; shifts found
    #: in noise spread 0.75-0.9 mm with R² about 0.78.
    max_spread_mm: float = 0.6
    min_median_r2: float = 0.85
    max_level_spread_mm: float = 0.75
    #: Levels either side whose shadows are added to the model's profile.
    neighbours: int = 2
    #: Largest step of the thickness raster (mm at the detector); never coarser than the
    #: detector's pixel. Its profile is smoothed by ``hypot(sigma_mm, blur_mm)``, so a
    #: finer raster changes no shift.
    raster_mm: float = 0.18
    #: Most image contour points used per level and view (evenly thinned).
    max_points: int = 150
    #: Most outline samples matched per level and view (evenly thinned first), and for
    #: the levels ``detect_view`` is asked to sample densely (the reference vertebrae).
    max_samples: int = 250
    max_samples_dense: int = 500


@dataclass(frozen=True)
class Raster:
    """A thickness image: raster coordinate = ``(pixel - lo) * up``, pixel centres at
    ``+ 0.5``; values in mm (along the ray, up to the camera's depth scale)."""

    lo: np.ndarray
    up: float
    image: np.ndarray

    def covers(self, p: np.ndarray) -> np.ndarray:
        """Whether the model's shadow covers each pixel position ``p (k, 2)``: the raster
        pixel there has a ray inside the mesh."""
        q = np.floor((np.asarray(p, dtype=np.float64) - self.lo) * self.up).astype(np.int64)
        h, w = self.image.shape
        ok = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w) & (q[:, 1] < h)
        out = np.zeros(len(q), bool)
        out[ok] = self.image[q[ok, 1], q[ok, 0]] > 1e-9
        return out


@dataclass(frozen=True)
class ViewEdges:
    """One level's matched samples in one view: outline points ``P (k, 2)`` px, outward
    unit normals ``N (k, 2)`` px, ``mm_per_px (k,)`` along ``N``, shifts ``delta (k,)``
    mm (image outline minus model outline, along ``N``) and fit quality ``r2 (k,)``."""

    P: np.ndarray
    N: np.ndarray
    mm_per_px: np.ndarray
    delta: np.ndarray
    r2: np.ndarray

    @staticmethod
    def empty() -> "ViewEdges":
        z = np.zeros((0, 2))
        return ViewEdges(z, z, np.zeros(0), np.zeros(0), np.zeros(0))


def outline_samples(segments: np.ndarray, own, spacing_mm, step_mm: float = 0.5):
    """Points every ``step_mm`` along outline ``segments (s, 2, 2)`` px, with outward unit
    normals: ``(P (k, 2), N (k, 2), mm_per_px (k,))``. Samples where both sides or neither
    side 1.5 px away is covered by ``own`` (the model's :class:`Raster`: thin parts,
    corners) are left out."""
    s_row, s_col = spacing_mm
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if len(seg) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    d = seg[:, 1] - seg[:, 0]
    L_mm = np.hypot(d[:, 0] * s_col, d[:, 1] * s_row)
    k = np.maximum(1, np.round(L_mm / step_mm).astype(np.int64))
    idx = np.repeat(np.arange(len(seg)), k)
    start = np.cumsum(k) - k
    t = (np.arange(k.sum()) - np.repeat(start, k) + 0.5) / np.repeat(k, k)
    P = seg[idx, 0] + t[:, None] * d[idx]
    u = d[idx] / np.maximum(np.hypot(d[idx, 0], d[idx, 1]), 1e-12)[:, None]
    N = np.column_stack([-u[:, 1], u[:, 0]])
    plus, minus = own.covers(P + 1.5 * N), own.covers(P - 1.5 * N)
    keep = plus ^ minus
    N[plus & ~minus] *= -1.0
    P, N = P[keep], N[keep]
    return P, N, np.hypot(N[:, 0] * s_col, N[:, 1] * s_row)


def thickness_raster(uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, up: float = 2.0,
                     pad_px: float = 4.0) -> Raster:
    """The model's thickness image over its own region, ``up`` raster pixels per detector
    pixel. ``depth`` is :meth:`Camera.depth` of the posed vertices (affine along a ray)."""
    lo = uv.min(0) - pad_px
    hi = uv.max(0) + pad_px
    W = int(np.ceil((hi[0] - lo[0]) * up)) + 1
    H = int(np.ceil((hi[1] - lo[1]) * up)) + 1
    if W * H > 40_000_000:
        raise ValueError(f"projected model spans {W / up:.0f}x{H / up:.0f} pixels; is the pose sensible?")
    t = K.thickness(np.ascontiguousarray((uv - lo) * up), np.ascontiguousarray(depth, dtype=np.float64),
                    np.ascontiguousarray(faces), H, W)
    if t.sum() < 0:
        t = -t
    return Raster(lo, float(up), t)


def profile_shifts(image: np.ndarray, P, N, mm_per_px, own: Raster, others=(), *,
                   options: EdgeOptions = EdgeOptions()):
    """Shift of the image's outline against the model's at each sample (step 3 of the
    module docstring): ``(delta (k,) mm, r2 (k,), ok (k,) bool)``; ``ok`` is False where
    the best shift is at the end of the searched range. ``image`` float32 or float64,
    pixel centres at integer ``[column, row]``."""
    o = options
    k = len(P)
    if k == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, bool)
    ds = o.profile_step_mm
    nwin = int(round(o.half_window_mm / ds))
    nsh = int(round(o.max_shift_mm / ds))
    s = np.arange(-(nwin + nsh), nwin + nsh + 1) * ds
    P = np.ascontiguousarray(P, dtype=np.float64)
    N = np.ascontiguousarray(N, dtype=np.float64)
    scale = np.ascontiguousarray(1.0 / np.asarray(mm_per_px, dtype=np.float64))
    I = K.line_profiles(image, P, N, scale, s, np.asarray(o.tangential_mm, dtype=np.float64))
    line = np.ascontiguousarray(P[:, None, :] + (s[None, :, None] * scale[:, None, None]) * N[:, None, :])
    M = np.zeros((k, len(s)))
    MO = np.zeros((k, len(s)))
    K.raster_sample(own.image, float(own.lo[0]), float(own.lo[1]), own.up, line, M)
    for r in others:
        K.raster_sample(r.image, float(r.lo[0]), float(r.lo[1]), r.up, line, MO)
    steps, r2, ok = K.profile_match(I, M, MO, nwin, nsh, o.sigma_mm / ds, np.hypot(o.sigma_mm, o.blur_mm) / ds)
    return steps * ds, r2, ok


def detect_view(image: np.ndarray, camera, models: dict, poses: dict, spacing_mm, *,
                levels=None, order=None, dense=(), options: EdgeOptions = EdgeOptions()) -> dict:
    """Matched samples (:class:`ViewEdges`) of ``levels`` (default every posed level) in
    one view.

    ``models`` level -> :class:`~spinereport.models.VertebraModel`, ``poses`` level -> 4×4
    local → world (the fitted ones), ``order`` level -> position along the spine (for the
    neighbours whose shadows join the model profile; default: the order of ``poses``).
    Levels in ``dense`` keep up to ``options.max_samples_dense`` samples.
    """
    # float32 radiographs (as the case reader gives them) are sampled as they are: each
    # value is widened to float64 as it is read, the same numbers without a float64 copy
    img = np.ascontiguousarray(image if image.dtype in (np.float32, np.float64) else image.astype(np.float64))
    order = order or {lv: i for i, lv in enumerate(poses)}
    levels = list(poses) if levels is None else list(levels)
    needed = [lv for lv in poses
              if any(abs(order[lv] - order[q]) <= options.neighbours for q in levels)]
    uv, rasters = {}, {}
    up = max(1.0, min(spacing_mm) / options.raster_mm)
    for lv in needed:
        T = poses[lv]
        m = models[lv]
        A, B = posed_rational(camera, T)
        uv[lv] = K.project_rational(np.ascontiguousarray(m.vertices, dtype=np.float64), A, B)
        V = m.vertices @ T[:3, :3].T + T[:3, 3]
        rasters[lv] = thickness_raster(uv[lv], camera.depth(V), m.faces, up)
    out = {}
    for lv in levels:
        m = models[lv]
        own = rasters[lv]
        seg = outer_segments(uv[lv], m.faces, *m.edges, up=4)
        P, N, mmpp = outline_samples(seg, own, spacing_mm, options.step_mm)
        cap = options.max_samples_dense if lv in dense else options.max_samples
        if len(P) > cap:
            keep = np.round(np.linspace(0, len(P) - 1, cap)).astype(np.int64)
            P, N, mmpp = P[keep], N[keep], mmpp[keep]
        if len(P) == 0:
            out[lv] = ViewEdges.empty()
            continue
        near = [rasters[o] for o in needed if o != lv and abs(order[o] - order[lv]) <= options.neighbours]
        delta, r2, ok = profile_shifts(img, P, N, mmpp, rasters[lv], near, options=options)
        good = ok & (r2 >= options.min_r2)
        out[lv] = ViewEdges(P[good], N[good], mmpp[good], delta[good], r2[good])
    return out


def spread_mm(delta: np.ndarray, offset_mm: float) -> float:
    """Robust SD of shifts about ``offset_mm``: 1.4826 × their median absolute deviation
    from it (mm; ``inf`` for none)."""
    d = np.asarray(delta, dtype=np.float64)
    return float(1.4826 * np.median(np.abs(d - offset_mm))) if len(d) else float("inf")


def contour_points(edges: ViewEdges, offset_mm: float, *, trim_mm: float, max_points: int) -> np.ndarray:
    """Image contour points ``P + (δ - offset) N`` (px) of the samples within ``trim_mm``
    of ``offset_mm``, evenly thinned to at most ``max_points``."""
    keep = np.flatnonzero(np.abs(edges.delta - offset_mm) <= trim_mm)
    if len(keep) > max_points:
        keep = keep[np.round(np.linspace(0, len(keep) - 1, max_points)).astype(np.int64)]
    d = (edges.delta[keep] - offset_mm) / edges.mm_per_px[keep]
    return edges.P[keep] + d[:, None] * edges.N[keep]
