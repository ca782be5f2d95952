"""The bone's edge along a surface's normals in a CT (for :mod:`spinereport.ctsurface`).

Stage: CT → models; numerics only.

Along each vertex's outward normal the CT is sampled (trilinear) and matched to a
blurred model of a bone edge at offset ``e``:

    I(t) = s + (c - s) Φ((e - t) / σ) + A φ((t - e + τ/2) / σ) / σ

a step from the bone inside (``c``) to the soft tissue outside (``s``) and a thin
cortical layer (``A``: excess density × thickness, its centre ``τ/2`` inside the edge;
``τ`` = :data:`CORTEX_MM`), blurred by a Gaussian of ``σ`` — the CT's resolution along
that normal. This is the model of cortical-bone mapping (Treece GM, Gee AH, Mayhew PM,
Poole KES. High resolution cortical bone thickness measurement from clinical CT data.
Med Image Anal 2010;14:276-290, doi:10.1016/j.media.2010.01.003) reduced to what a
position needs. Given ``e`` and ``σ`` it is linear in ``(s, c - s, A)``, so each
candidate offset costs one weighted 3×3 least-squares solve; the best offset on a
0.1 mm grid, refined by a parabola, is the edge. Where the cortex is thinner than the
blur — always so along the slices of a thick-slice CT — the half-maximum of the
profile lies outside the bone (by 0.2-0.6 mm at 1-3 mm slices on the simulator), this
model's edge does not.

``σ`` is not taken from the CT's header: it is estimated from the profiles themselves
(the best-fitting ``σ`` of each of a few hundred profiles, their median over normals
across the slices and over normals along them), and modelled as
``σ(n)² = σ_xy² (1 - n_z²) + σ_z² n_z²`` with ``n_z`` the normal's component along the
slice axis.

Thick slices (thicker than 1.5 pixels) hold an edge and its cortex in one slice, and a
Gaussian describes neither the slice's box nor the interpolation between slices. There,
for normals within 32° of the slice axis, the profile is sampled on the slice planes
themselves and each slice is modelled as a box of ``W n_z`` along the normal
(``W`` the slice thickness) blurred by the in-plane ``σ``; oblique normals (``n_z`` 0.3-0.85)
keep the interpolated profile with the same box; and in both the layer's ``A``, which
there trades off against the edge's position, is the median ``A`` fitted across the
slices, where the CT resolves the cortex. The step and layer responses of a box ``b``
blurred by ``σ`` are ``σ/b [ψ((e - t + b/2)/σ) - ψ((e - t - b/2)/σ)]`` (``ψ(x) = xΦ(x) + φ(x)``)
and ``[Φ((t - m + b/2)/σ) - Φ((t - m - b/2)/σ)] / b`` (``m`` the layer's centre).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.special import ndtr

__all__ = ["CORTEX_MM", "THICK_SLICE_PIXELS", "EdgeFit", "sample_profiles", "fit_edges", "estimate_blur",
           "edge_offsets", "thick_slices"]

#: Assumed cortical thickness (mm) that places the layer inside the edge: the vertebral
#: shell's mean (0.38 mm, Silva et al., Bone 1994;15:409-414); a shell of 0.2-0.8 mm moves
#: the edge found by at most 0.2 mm.
CORTEX_MM = 0.4
#: Weight of a prior on the soft tissue's value (:func:`fit_edges`' ``outside``), as a
#: share of a profile's own weights: a tie-breaker, too weak to move an edge that the
#: samples place (100 HU away from the prior cost what a 10 HU residual does).
OUTSIDE_PRIOR_WEIGHT = 0.01
#: Slices thicker than this many pixels are thick: an edge and its cortex fit in one
#: slice, and the profiles along the slices are modelled slice by slice.
THICK_SLICE_PIXELS = 1.5
_SIGMA_GRID = (0.3, 0.45, 0.6, 0.8, 1.0, 1.3, 1.7, 2.2)


class EdgeFit:
    """Edge offsets along a set of profiles.

    Attributes
    ----------
    offset : (n,) float64
        Edge position along the outward normal from the profile's origin, mm (NaN where
        no candidate fitted).
    r2 : (n,) float64
        Windowed coefficient of determination of the best fit.
    inside, outside, layer : (n,) float64
        ``c``, ``s`` (HU) and ``A`` (HU·mm) of the best fit.
    """

    __slots__ = ("offset", "r2", "inside", "outside", "layer")

    def __init__(self, offset, r2, inside, outside, layer):
        self.offset, self.r2, self.inside, self.outside, self.layer = offset, r2, inside, outside, layer


def sample_profiles(hu, affine, points, normals, t):
    """CT values along the normals: ``hu`` at ``points + t * normals`` (trilinear).

    Parameters
    ----------
    hu : (nx, ny, nz) array, HU
    affine : (4, 4) voxel index -> model mm
    points, normals : (n, 3) arrays, model mm and unit vectors
    t : (k,) offsets, mm

    Returns
    -------
    (n, k) float64
    """
    Ainv = np.linalg.inv(np.asarray(affine, float))
    P = points[:, None, :] + t[None, :, None] * normals[:, None, :]
    idx = P.reshape(-1, 3) @ Ainv[:3, :3].T + Ainv[:3, 3]
    return ndimage.map_coordinates(np.asarray(hu, np.float32), idx.T, order=1, mode="nearest"
                                   ).reshape(len(points), len(t)).astype(np.float64)


def _psi(x):
    """Integral of the standard normal CDF: ∫ Φ = x Φ(x) + φ(x)."""
    return x * ndtr(x) + np.exp(-0.5 * x * x) / np.sqrt(2.0 * np.pi)


def _responses(e, t, sig, box):
    """The model's step (bone inside ``t < e``) and unit-layer responses at ``t``, for a blur
    of a box of width ``box`` convolved with a Gaussian of ``sig`` (all (n, 1) or (n, k))."""
    mid = e - CORTEX_MM / 2
    wide = box > 1e-3
    b = np.where(wide, box, 1.0)
    step_box = sig / b * (_psi((e - t + b / 2) / sig) - _psi((e - t - b / 2) / sig))
    layer_box = (ndtr((t - mid + b / 2) / sig) - ndtr((t - mid - b / 2) / sig)) / b
    step = np.where(wide, step_box, ndtr((e - t) / sig))
    layer = np.where(wide, layer_box, np.exp(-0.5 * ((t - mid) / sig) ** 2) / (sig * np.sqrt(2 * np.pi)))
    return step, layer


def fit_edges(profiles, t, sigma, limit, *, layer=None, box=None, valid=None, centre=None,
              outside=None, outside_weight: float = OUTSIDE_PRIOR_WEIGHT, n_grid: int = 21) -> EdgeFit:
    """The blurred-edge model (module docstring) fitted to each profile.

    Parameters
    ----------
    profiles : (n, k) array
        CT values at offsets ``t`` along each normal, HU.
    t : (k,) or (n, k) array, mm
    sigma : (n,) array
        Gaussian blur along each normal, mm.
    limit : (n,) array
        The offset is searched within ``centre ± limit`` mm, on ``n_grid`` even steps (then
        refined by a parabola through the best and its neighbours).
    layer : (n,) array, optional
        The cortical layer's ``A`` (HU·mm) where it is known; NaN or absent: fitted.
    box : (n,) array, optional
        Width (mm) of a box blur along each normal, before the Gaussian (a thick slice
        seen along the normal); default none.
    valid : (n, k) bool array, optional
        Samples to use (default all).
    centre : (n,) array, optional
        Centre of each search window, mm (default 0).
    outside : (n,) array, optional
        A prior on the soft tissue's value ``s`` (HU), where it is known from elsewhere
        (NaN or absent: none). It enters as one more observation of ``s`` whose weight is
        ``outside_weight`` times the profile's own weights' sum, so it decides only where
        the samples leave ``s`` and the edge's position trading off against each other (a
        few thick slices across the edge fit exactly at many offsets).

    Returns
    -------
    EdgeFit
    """
    p = np.asarray(profiles, float)
    n, k = p.shape
    sig = np.asarray(sigma, float)[:, None]
    lim = np.asarray(limit, float)
    mid = np.zeros(len(lim)) if centre is None else np.asarray(centre, float)
    u = np.linspace(-1.0, 1.0, n_grid)
    cost = np.full((n_grid, n), np.inf)
    pars = np.zeros((n_grid, n, 3))
    r2 = np.zeros((n_grid, n))
    tt = np.asarray(t, float)
    tt = tt[None, :] if tt.ndim == 1 else tt
    bx = np.zeros((n, 1)) if box is None else np.asarray(box, float)[:, None]
    ok_s = np.ones((n, k), bool) if valid is None else np.asarray(valid, bool)
    p = np.where(ok_s, p, 0.0)
    known = np.zeros(n, bool) if layer is None else np.isfinite(np.asarray(layer, float))
    A_known = np.where(known, np.nan_to_num(np.asarray(layer, float) if layer is not None else 0.0), 0.0)
    s_prior = np.full(n, np.nan) if outside is None else np.broadcast_to(np.asarray(outside, float), (n,))
    has_prior = np.isfinite(s_prior)
    s_prior = np.where(has_prior, s_prior, 0.0)
    for g, ug in enumerate(u):
        e = (mid + ug * lim)[:, None]
        w = np.exp(-0.5 * ((tt - e) / (2.5 * sig + 0.5 * bx + 1.0)) ** 2) * ok_s
        X1, X2 = _responses(e, tt, sig, bx)
        # where the layer is known, fit (1, X1) to the profile less the layer
        q = p - A_known[:, None] * X2
        kX2 = np.where(known[:, None], 0.0, X2)
        wX1, wX2 = w * X1, w * kX2
        # the weighted normal equations of (1, X1, X2), solved in closed form
        g00, g01, g02 = w.sum(1), wX1.sum(1), wX2.sum(1)
        g11, g12, g22 = (wX1 * X1).sum(1), (wX1 * kX2).sum(1), (wX2 * kX2).sum(1)
        b0, b1, b2 = (w * q).sum(1), (wX1 * q).sum(1), (wX2 * q).sum(1)
        lam = np.where(has_prior, outside_weight * g00, 0.0)     # the prior on s: one more observation
        n00 = g00
        g00, b0 = g00 + lam, b0 + lam * s_prior
        G = np.stack([np.stack([g00, g01, g02], -1), np.stack([g01, g11, g12], -1),
                      np.stack([g02, g12, g22], -1)], -2) + 1e-6 * np.eye(3)
        b = np.stack([b0, b1, b2], -1)
        beta = np.linalg.solve(G, b[..., None])[..., 0]
        beta[:, 2] = np.where(known, A_known, beta[:, 2])
        spp = (w * q * q).sum(1) + lam * s_prior ** 2
        ssr = np.maximum(spp - (np.where(known[:, None], beta * [1, 1, 0], beta) * b).sum(1), 0.0)
        b0p = (w * p).sum(1)
        wsum = np.maximum(n00, 1e-12)                 # no sample left: the candidate fails below
        sst = np.maximum((w * p * p).sum(1) - b0p * b0p / wsum, 1e-9)
        ok = (beta[:, 2] >= 0.0) & (n00 > 1e-6)
        cost[g] = np.where(ok, ssr / wsum, np.inf)
        pars[g] = beta
        # r2 of the samples alone (the prior's own residual left out)
        own = np.maximum(ssr - lam * (beta[:, 0] - s_prior) ** 2, 0.0)
        r2[g] = 1.0 - own / sst
    best = np.argmin(cost, axis=0)
    cols = np.arange(n)
    found = np.isfinite(cost[best, cols])
    off = mid + u[best] * lim
    # parabolic refinement between the neighbours on the grid
    b0 = np.clip(best, 1, n_grid - 2)
    c_m, c_0, c_p = cost[b0 - 1, cols], cost[b0, cols], cost[b0 + 1, cols]
    inner = (best == b0) & np.isfinite(c_m) & np.isfinite(c_0) & np.isfinite(c_p)
    c_m, c_0, c_p = (np.where(inner, c, 0.0) for c in (c_m, c_0, c_p))
    den = c_m - 2 * c_0 + c_p
    inner &= den > 0
    frac = np.where(inner, 0.5 * (c_m - c_p) / np.where(inner, den, 1.0), 0.0)
    off = off + frac * (u[1] - u[0]) * lim
    off = np.where(found, off, np.nan)
    P = pars[best, cols]
    return EdgeFit(off, np.where(found, r2[best, cols], np.nan), P[:, 0] + P[:, 1], P[:, 0], P[:, 2])


def sample_profiles_at(hu, affine, points, normals, t):
    """:func:`sample_profiles` at offsets ``t`` of each point's own, ``(n, k)`` mm."""
    Ainv = np.linalg.inv(np.asarray(affine, float))
    P = points[:, None, :] + t[..., None] * normals[:, None, :]
    idx = P.reshape(-1, 3) @ Ainv[:3, :3].T + Ainv[:3, 3]
    return ndimage.map_coordinates(np.asarray(hu, np.float32), idx.T, order=1, mode="nearest"
                                   ).reshape(t.shape).astype(np.float64)


def _slice_plane_offsets(affine, points, normals, reach):
    """Offsets along each normal (``(n, k)`` mm, ascending along each row, as
    :func:`_clear_of` takes them) where it crosses the slice planes (the planes of the
    third index's voxel centres) within ``±reach``, and which are in range."""
    A = np.asarray(affine, float)
    a3 = A[:3, 2] / np.linalg.norm(A[:3, 2])
    W = float(np.linalg.norm(A[:3, 2]))
    # slice index (fractional) of each point, and how fast it changes along the normal
    Ainv = np.linalg.inv(A)
    k0 = points @ Ainv[2, :3] + Ainv[2, 3]
    rate = (normals @ a3) / W                           # slices per mm along the normal
    K = int(np.ceil(reach * np.abs(rate).max())) + 1
    ks = np.floor(k0)[:, None] + np.arange(-K, K + 2)[None, :]
    # a normal pointing down the slice axis meets the planes in descending order
    t = np.sort((ks - k0[:, None]) / np.where(np.abs(rate) > 1e-9, rate, 1e-9)[:, None], axis=1)
    return t, np.abs(t) <= reach


def estimate_blur(profiles, t, limit, slice_cos, *, valid=None, min_profiles: int = 30):
    """The CT's blur across and along the slices, from the profiles.

    Parameters
    ----------
    profiles : (n, k) array, HU
    t : (k,) offsets, mm
    limit : (n,) search range of each profile's offset, mm
    slice_cos : (n,) array
        ``|n_z|``: the normal's component along the slice axis.
    valid : (n, k) bool array, optional
        Samples to use (default all).

    Returns
    -------
    sigma_xy, sigma_z : float
        mm; NaN where too few good profiles of that kind.
    """
    best_r2 = np.full(len(profiles), -np.inf)
    best_s = np.full(len(profiles), np.nan)
    for s in _SIGMA_GRID:
        fit = fit_edges(profiles, t, np.full(len(profiles), s), limit, valid=valid, n_grid=11)
        r2 = np.nan_to_num(fit.r2, nan=-np.inf)
        better = r2 > best_r2
        best_r2[better] = r2[better]
        best_s[better] = s
    good = best_r2 > 0.8
    out = []
    for sel in (good & (slice_cos < 0.3), good & (slice_cos > 0.85)):
        out.append(float(np.median(best_s[sel])) if sel.sum() >= min_profiles else float("nan"))
    return out[0], out[1]


def edge_offsets(hu, affine, points, normals, *, max_shift_voxels: float = 1.0, others=None,
                 joint_reach_voxels: float = 2.0, max_profiles: int = 3000, rng_seed: int = 0):
    """Where the bone's edge lies along each normal, and how far to trust it.

    Parameters
    ----------
    hu : (nx, ny, nz) array, HU
    affine : (4, 4) voxel index -> model mm
    points, normals : (n, 3) arrays
        Surface points (model mm) and outward unit normals.
    max_shift_voxels : float
        The edge is searched within this many voxels (along the normal) of each point.
    others : (nx, ny, nz) bool array, optional
        Other structures' labels: a profile is cut where it runs into one (a joint), and
        trusted only if it still sees the soft tissue beyond the edge.
    joint_reach_voxels : float
        Where another structure's label begins within ``max_shift_voxels`` beyond a point,
        the two labels touch across a joint (a facet joint, a disc one slice thick) and
        this one may hold part of the joint's space: the edge is searched from this many
        voxels inside the point up to where the other label begins.
    max_profiles : int
        At most this many points are fitted (an even subset); the others get NaN.

    Returns
    -------
    offset : (n,) float64
        Edge offset along the normal, mm (NaN where not fitted).
    weight : (n,) float64
        Trust in ``offset``, 0-1 (0 where the CT shows no edge).
    sigma : (float, float)
        The blur (across, along the slices) used, mm.
    """
    A = np.asarray(affine, float)
    V = np.asarray(points, float)
    N = np.asarray(normals, float)
    spacing = np.sqrt((A[:3, :3] ** 2).sum(axis=0))
    axes = A[:3, :3] / spacing
    cosines = N @ axes                                   # the normal in voxel axes
    h = np.sqrt(((cosines * spacing) ** 2).sum(1))       # a voxel's size along the normal
    limit = max_shift_voxels * h
    nz = np.abs(cosines[:, 2])
    n = len(V)
    sel = np.arange(n)
    if n > max_profiles:
        sel = np.sort(np.random.default_rng(rng_seed).choice(n, max_profiles, replace=False))
    reach = float(limit.max()) + 3.0
    t = np.arange(-reach, reach + 1e-9, 0.15)
    prof = sample_profiles(hu, A, V[sel], N[sel], t)
    valid = _clear_of(others, A, V[sel], N[sel], np.broadcast_to(t, prof.shape))
    sub = sel[:: max(1, len(sel) // 600)]
    pos = np.searchsorted(sel, sub)
    sxy, sz = estimate_blur(prof[pos], t, limit[sub], nz[sub], valid=valid[pos])
    default = 0.5 * spacing
    if not np.isfinite(sxy):
        sxy = float(max(default[0], default[1]))
    if not np.isfinite(sz):
        sz = float(max(sxy, default[2]))
    sig = np.sqrt(sxy ** 2 * (1 - nz[sel] ** 2) + sz ** 2 * nz[sel] ** 2)
    # the search window [lo, hi] of each profile; at a joint it reaches further inside and
    # ends where the other label begins, its samples moved with it
    lim = limit[sel]
    t_end = np.where(valid, t[None, :], -np.inf).max(1)          # the last sample used
    joint = t_end < lim
    lo = np.where(joint, -float(joint_reach_voxels) * lim, -lim)
    hi = np.where(joint, np.clip(t_end, lo + 0.2, lim), lim)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    T = np.array(np.broadcast_to(t, prof.shape))
    if joint.any():
        T[joint] = t[None, :] + mid[joint, None]
        prof[joint] = sample_profiles_at(hu, A, V[sel][joint], N[sel][joint], T[joint])
        valid[joint] = _clear_of(others, A, V[sel][joint], N[sel][joint], T[joint])
    fit = fit_edges(prof, T, sig, half, centre=mid, valid=valid)
    t_end = np.where(valid, T, -np.inf).max(1)
    # Along the slices of a thick-slice CT, a slice holds the edge and the cortex together:
    # those profiles are sampled on the slice planes themselves (no interpolation between
    # slices), each slice seen as a box of its thickness along the normal, and the layer's
    # strength, which there trades off against the edge's position, is taken from the
    # profiles across the slices, where the CT resolves it.
    W = float(spacing[2])
    across = (nz[sel] < 0.3) & (np.nan_to_num(fit.r2) > 0.9)
    along = nz[sel] > 0.85
    oblique = (nz[sel] > 0.3) & ~along
    if across.sum() >= 30 and thick_slices(spacing):
        A_ref = float(np.median(fit.layer[across]))
        S_ref = float(np.median(fit.outside[across]))
    else:
        along &= False
        oblique &= False
    if oblique.any():
        # oblique normals: the interpolated profile, a slice's box along the normal and the
        # in-plane blur (adding the interpolation's mean variance, W² n_z² / 6, moved the edge
        # 0.1-0.2 mm outward on the simulator: along these normals it is smaller)
        no = nz[sel][oblique]
        sig_o = sxy * np.sqrt(1 - no ** 2)
        refit = fit_edges(prof[oblique], T[oblique], sig_o, half[oblique], layer=np.full(oblique.sum(), A_ref),
                          box=W * no, valid=valid[oblique], centre=mid[oblique])
        sig[oblique] = np.sqrt(sig_o ** 2 + (W * no) ** 2 / 12.0)
        for name in ("offset", "r2", "inside", "outside", "layer"):
            getattr(fit, name)[oblique] = getattr(refit, name)
    if along.any():
        idx = sel[along]
        m_k = mid[along][:, None]
        tk, ok_k = _slice_plane_offsets(A, V[idx], N[idx], reach + float(np.abs(m_k).max()))
        ok_k &= np.abs(tk - m_k) <= reach
        pk = sample_profiles_at(hu, A, V[idx], N[idx], tk)
        ok_k &= _clear_of(others, A, V[idx], N[idx], tk)
        nzs = nz[idx]
        sig_k = np.sqrt(sxy ** 2 * (1 - nzs ** 2) + (0.1 * W * nzs) ** 2)
        refit = fit_edges(pk, tk, sig_k, half[along], layer=np.full(len(idx), A_ref), box=W * nzs, valid=ok_k,
                          centre=mid[along], outside=np.full(len(idx), S_ref))
        t_end[along] = np.where(ok_k, tk, -np.inf).max(1)
        sig[along] = np.sqrt(sig_k ** 2 + (W * nzs) ** 2 / 12.0)
        for name in ("offset", "r2", "inside", "outside", "layer"):
            getattr(fit, name)[along] = getattr(refit, name)
    contrast = (fit.inside - fit.outside) + fit.layer / (np.sqrt(2 * np.pi) * sig)
    noise = _noise_sd(hu)
    w = np.clip((np.nan_to_num(fit.r2, nan=0.0) - 0.7) / 0.2, 0.0, 1.0)
    w *= contrast > max(80.0, 5.0 * noise)
    o = np.nan_to_num(fit.offset, nan=1e9)
    w *= (o > lo + 0.05) & (o < hi - 0.05)
    # the soft tissue outside must be seen: enough samples beyond the edge before another
    # structure's label begins (a joint). Along the slices, where the soft tissue's value is
    # known from across them, a last slice three quarters outside the edge shows it.
    seen = np.maximum(1.0, 1.5 * sig)
    seen[along] = 0.25 * W * nz[sel][along]
    w *= t_end - np.nan_to_num(fit.offset, nan=np.inf) >= seen
    offset = np.full(n, np.nan)
    weight = np.zeros(n)
    offset[sel] = fit.offset
    weight[sel] = w
    return offset, weight, (float(sxy), float(sz))


def thick_slices(spacing) -> bool:
    """Whether a CT of voxel size ``spacing`` (x, y, z; mm) has thick slices
    (:data:`THICK_SLICE_PIXELS`)."""
    return float(spacing[2]) > THICK_SLICE_PIXELS * max(float(spacing[0]), float(spacing[1]))


def _clear_of(others, affine, points, normals, t):
    """Which samples (``points + t * normals``, ``t`` (n, k) ascending along each row) come
    before the first one inside ``others`` (nearest voxel); all of them when ``others`` is
    None. A profile running into a neighbour's label (a joint) is cut there."""
    if others is None:
        return np.ones(np.shape(t), bool)
    o = np.asarray(others, bool)
    Ainv = np.linalg.inv(np.asarray(affine, float))
    P = points[:, None, :] + np.asarray(t)[..., None] * normals[:, None, :]
    idx = np.rint(P.reshape(-1, 3) @ Ainv[:3, :3].T + Ainv[:3, 3]).astype(int)
    inside = ((idx >= 0) & (idx < np.array(o.shape))).all(1)
    hit = np.zeros(len(idx), bool)
    hit[inside] = o[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
    return ~np.maximum.accumulate(hit.reshape(np.shape(t)), axis=1)


def _noise_sd(hu) -> float:
    """Robust SD of the CT's noise (HU) from the differences of neighbouring voxels."""
    a = np.asarray(hu, np.float32)
    d = np.diff(a, axis=0).ravel()
    if len(d) > 200000:
        d = d[:: len(d) // 200000]
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))
