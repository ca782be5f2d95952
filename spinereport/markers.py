"""Finding and identifying the calibration markers of the rotating-table system.

``CASE_FORMAT.md`` ("Conventional system with rotating table"): where calibration.json
has no detections for a view, the program finds the steel balls of the marker panels in
that radiograph itself. :func:`find_markers` does so in four stages.

Detection (:func:`detect_blobs`)
    Peaks of a difference of Gaussians at a few scales (0.35-1.4 mm) are candidates;
    a candidate is kept when a Gaussian blob plus a plane fitted to its patch stands out
    of the fit residual (``min_snr``), at the scale where most do. Each gets a sub-pixel
    centroid: the intensity-weighted centroid of the raw image over a soft-edged disk,
    after a plane fitted (with outlier rejection) to a ring around it is subtracted,
    re-centred until it settles, pixels nearer another candidate left out. The disk's
    size comes from the balls' measured second moments. Blobs that are not round, or
    far from the median size, are dropped.

Identification
    Which blob is which ball, against the 3D layout of ``markers``. Starting cameras
    come from the nominal geometry: the source ``SDD - table_axis_to_detector_mm``
    before the markers' centroid, the middle of their extent or the table frame's
    vertical axis (× 0.5-2, since the hints may be wrong), the beam along world
    +Y in the frontal view and -X in the lateral view (the table turned 90°), columns
    along +X resp. +Y, rows down; also the opposite beam sense and a mirrored image.
    For each, with rolls up to ±6°, the magnification (1-2.2) and image offset are
    found by voting over all blob/marker pairs; and, with the central ray at the
    image's centre, the source's place across the beam (which puts panels far apart
    along the beam in their places together). The best starts are refined by
    alternating a gated one-to-one assignment (Hungarian) with a least-squares fit of
    a 9-parameter pinhole (pose, source-detector distance, principal point), then by
    the same alternation with the DLT of :func:`spinereport.geometry.dlt`, dropping
    outliers. An identification is acceptable when its DLT reprojection RMS is below
    ``max_rms_px``, it has at least ``min_markers`` markers, 4 or more of them off the
    plane of the rest, and at least half the markers its camera puts in the image.

Choice
    A sub-pixel DLT does not make a labelling right. Panels of balls on a regular grid
    map onto themselves, in part, under the grid's steps (rows 100 mm apart on every
    panel: a labelling one row off fits the balls of five rows as exactly as the true
    one fits six, with a camera 100 mm higher). So every acceptable identification is
    also tried shifted by the layout's own translations, each gets the second look
    below, and the labellings are weighed by their evidence: the markers found, less
    those the camera puts in the image where no ball is. Among those within a margin
    of the best, the one whose image is stored as the contract says (columns along +X
    in the frontal view, +Y in the lateral, rows down) wins, then one whose focal
    length and source distance agree with the geometry hints (when case.toml gives
    them). When another labelling of the same kind comes within the margin
    (``max(3, 10 %)`` of the markers), the view is refused (:class:`MarkerError`)
    rather than calibrated with a camera that may be a grid step off.

Second look
    Markers the accepted camera puts in the image but no blob matched (a ball on
    dense bone can be too faint to detect) are measured at their predicted place and
    kept where the centroid agrees with the prediction.

Pixel coordinates are ``[column, row]``, 0-based, pixel centres at integers, row 0 the
top row of the image as stored; world coordinates are millimetres in the table frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares, linear_sum_assignment
from scipy.spatial import cKDTree

from .geometry import DLTResult, dlt, project_in_front

__all__ = ["MarkerError", "Blob", "detect_blobs", "find_markers"]

VIEWS = ("frontal", "lateral")
DEFAULT_SOURCE_TO_DETECTOR_MM = 2000.0
DEFAULT_TABLE_AXIS_TO_DETECTOR_MM = 250.0


class MarkerError(ValueError):
    """The markers cannot be found or identified in a radiograph; the message says why."""


@dataclass(frozen=True)
class Blob:
    """Candidate balls found in one radiograph.

    Attributes
    ----------
    xy : (n, 2) float64
        Sub-pixel centroids ``[column, row]`` (0-based, pixel centres at integers).
    snr : (n,) float64
        Salience: fitted blob amplitude over the SD of the fit residual in its patch.
    sigma_px : float
        Median second-moment sigma (RMS of the two principal axes) of the blobs'
        background-subtracted images, pixels; NaN when there are none.
    """

    xy: np.ndarray
    snr: np.ndarray
    sigma_px: float


# ---------------------------------------------------------------- detection

def _robust_sigma(x: np.ndarray) -> float:
    med = np.median(x)
    return float(1.4826 * np.median(np.abs(x - med)))


def _refine_centroid(image, c0, r0, *, r_in, r_out, others, n_iter=12):
    """Intensity-weighted centroid of one blob after local plane background removal.

    Returns ``(column, row, moment ratio, moment sigma)`` or None when the window
    leaves the image or holds no signal; the ratio is that of the principal second
    moments' square roots (1 for a round blob), the sigma their RMS (pixels).
    """
    h, w = image.shape
    half = int(np.ceil(r_out)) + 1
    ci, ri = int(round(c0)), int(round(r0))
    if ci - half < 0 or ri - half < 0 or ci + half >= w or ri + half >= h:
        return None
    win = image[ri - half:ri + half + 1, ci - half:ci + half + 1].astype(np.float64)
    yy, xx = np.mgrid[ri - half:ri + half + 1, ci - half:ci + half + 1].astype(np.float64)
    # Pixels nearer another candidate than this one belong to that one.
    own = np.ones(win.shape, bool)
    d_self = np.hypot(xx - c0, yy - r0)
    for oc, orow in others:
        own &= d_self <= np.hypot(xx - oc, yy - orow)
    c, r = float(c0), float(r0)
    for _ in range(n_iter):
        d = np.hypot(xx - c, yy - r)
        ring = own & (d >= r_in) & (d <= r_out)
        if ring.sum() < 6:
            return None
        A = np.c_[xx[ring] - c, yy[ring] - r, np.ones(ring.sum())]
        vals = win[ring]
        coef = np.linalg.lstsq(A, vals, rcond=None)[0]
        res = vals - A @ coef
        keep = np.abs(res) <= 3.0 * max(_robust_sigma(res), 1e-12)
        if keep.sum() >= 6:
            coef = np.linalg.lstsq(A[keep], vals[keep], rcond=None)[0]
        # the disk's edge is soft (pixel-area weights) so the centroid moves smoothly
        inside = own * np.clip(r_in + 0.5 - d, 0.0, 1.0)
        bg = coef[0] * (xx - c) + coef[1] * (yy - r) + coef[2]
        wgt = inside * np.clip(win - bg, 0.0, None)
        total = wgt.sum()
        if total <= 0:
            return None
        c_new = float((wgt * xx).sum() / total)
        r_new = float((wgt * yy).sum() / total)
        moved = np.hypot(c_new - c, r_new - r)
        c, r = c_new, r_new
        if np.hypot(c - c0, r - r0) > r_in:
            return None
        if moved < 1e-3:
            break
    dx, dy = xx - c, yy - r
    cov = np.array([[(wgt * dx * dx).sum(), (wgt * dx * dy).sum()],
                    [(wgt * dx * dy).sum(), (wgt * dy * dy).sum()]]) / total
    ev = np.linalg.eigvalsh(cov)
    ratio = float(np.sqrt(ev[1] / max(ev[0], 1e-12)))
    return c, r, ratio, float(np.sqrt(max(ev.mean(), 0.0)))


def _windows(sigma_px: float) -> tuple[float, float]:
    """Centroid disk radius and background ring's outer radius for blobs of moment ``sigma_px``.

    A sphere's thickness image of radius R has a moment sigma of 0.45 R (more with
    blur), so the disk, of radius 2 sigma + 0.5 px, holds nearly all of a ball's signal
    while keeping out as much of the surrounding anatomy (bone edges) as it can; the
    ring beyond it gives the background plane.
    """
    r_in = 2.0 * sigma_px + 0.5
    return r_in, r_in + max(2.0, sigma_px)


def _template_snr(image, rr, cc, sigma):
    """Fit ``a * gaussian(sigma) + plane`` to the patch around each peak.

    Returns ``(amplitude, amplitude / residual SD)``, both ``(n,)``.
    """
    h = int(np.ceil(3.0 * sigma))
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    g = np.exp(-(xx ** 2 + yy ** 2) / (2.0 * sigma ** 2)).ravel()
    A = np.c_[g, np.ones(g.size), xx.ravel(), yy.ravel()]
    pad = cv2.copyMakeBorder(np.asarray(image, dtype=np.float32), h, h, h, h, cv2.BORDER_REPLICATE)
    windows = np.lib.stride_tricks.sliding_window_view(pad, (2 * h + 1, 2 * h + 1))
    amp = np.empty(len(rr))
    snr = np.empty(len(rr))
    pinv = np.linalg.pinv(A)
    for start in range(0, len(rr), 4096):
        sl = slice(start, start + 4096)
        P = windows[rr[sl], cc[sl]].reshape(len(rr[sl]), -1).astype(np.float64)
        coef = P @ pinv.T
        res = P - coef @ A.T
        e = np.maximum(res.std(axis=1), 1e-9 * (np.abs(P).max(axis=1) + 1.0))
        amp[sl] = coef[:, 0]
        snr[sl] = coef[:, 0] / e
    return amp, snr


def detect_blobs(image, *, spacing_mm, ball_sigma_mm=None, min_snr: float = 5.0,
                 max_candidates: int = 400) -> Blob:
    """Find small, round, bright blobs (candidate steel balls) in a radiograph.

    Parameters
    ----------
    image : (H, W) array
        Radiograph, steel and bone brighter than soft tissue.
    spacing_mm : (float, float)
        ``[s_row, s_col]``, mm per pixel at the detector.
    ball_sigma_mm : float, optional
        Gaussian scale of a ball's image at the detector, mm (about a third of its
        diameter). Default: chosen among 0.35-1.4 mm as the scale at which most
        blobs stand out.
    min_snr : float
        A candidate's fitted blob amplitude must exceed this many times the SD of the
        fit residual in its patch.
    max_candidates : int
        Keep at most this many of the strongest candidates.

    Returns
    -------
    Blob
        Centroids ``[column, row]`` in pixels, most salient first.
    """
    img = _as_image(image)
    s = float(min(spacing_mm))
    scales = [ball_sigma_mm] if ball_sigma_mm is not None else list(BLOB_SCALES_MM)
    cands = _scale_candidates(img, s, scales, min_snr=min_snr, max_candidates=max_candidates)
    if not cands or cands[0][0] == 0:
        return Blob(np.zeros((0, 2)), np.zeros(0), float("nan"))
    return _blobs_at(img, *cands[0][1:], max_candidates=max_candidates)


#: The Gaussian scales (mm at the detector) among which the balls' is sought.
BLOB_SCALES_MM = (0.35, 0.5, 0.7, 1.0, 1.4)


def _as_image(image) -> np.ndarray:
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {img.shape}")
    if min(img.shape) < 16:
        raise ValueError(f"image is too small to hold markers: {img.shape}")
    if not np.isfinite(img).all():
        img = np.nan_to_num(img, nan=float(np.nanmedian(img)), posinf=0.0, neginf=0.0)
    return img


def _scale_candidates(img, s, scales, *, min_snr, max_candidates):
    """Per scale (mm), the peaks of a difference of Gaussians that stand out of a
    Gaussian-plus-plane fit: ``[(count, sigma px, rows, columns, snr)]``, most first."""
    out = []
    for sig_mm in scales:
        sig = max(sig_mm / s, 0.7)
        dog = cv2.GaussianBlur(img, (0, 0), sig) - cv2.GaussianBlur(img, (0, 0), 3.0 * sig)
        noise = _robust_sigma(dog[::2, ::2]) or float(np.std(dog)) or 1.0
        nms = max(int(round(1.2 * sig)), 1)
        local_max = cv2.dilate(dog, np.ones((2 * nms + 1, 2 * nms + 1), np.uint8))
        peak = (dog >= local_max) & (dog > 3.0 * noise)
        peak[:2], peak[-2:], peak[:, :2], peak[:, -2:] = False, False, False, False
        rr, cc = np.nonzero(peak)
        if len(rr) == 0:
            continue
        if len(rr) > 20 * max_candidates:  # noise peaks by the thousand: keep the strongest
            keep = np.argsort(-dog[rr, cc])[:20 * max_candidates]
            rr, cc = rr[keep], cc[keep]
        amp, snr = _template_snr(img, rr, cc, sig)
        good = (snr > min_snr) & (amp > 0)
        out.append((int(good.sum()), sig, rr[good], cc[good], snr[good]))
    out.sort(key=lambda c: -c[0])        # stable: between equal counts the smaller scale
    return out


def _blobs_at(img, sig, rr, cc, snr, *, max_candidates) -> Blob:
    """Sub-pixel, round, alike blobs from the candidates of one scale (see detect_blobs)."""
    empty = Blob(np.zeros((0, 2)), np.zeros(0), float("nan"))
    order = np.argsort(-snr)[:max_candidates]
    rr, cc, snr = rr[order], cc[order], snr[order]
    pts = np.c_[cc, rr].astype(np.float64)
    tree = cKDTree(pts)

    def refine(k, r_in, r_out):
        nb = [j for j in tree.query_ball_point(pts[k], 2.0 * r_out + 1.0) if j != k]
        return _refine_centroid(img, pts[k, 0], pts[k, 1], r_in=r_in, r_out=r_out,
                                others=[tuple(pts[j]) for j in nb])

    # The balls' size: the median moment sigma of the most salient round blobs, twice.
    sigma_m = 1.5 * sig
    for _ in range(2):
        got = [refine(k, *_windows(sigma_m)) for k in range(min(len(pts), 30))]
        sizes = [g[3] for g in got if g is not None and g[2] <= 1.5]
        if not sizes:
            break
        sigma_m = float(np.median(sizes))
    r_in, r_out = _windows(sigma_m)
    out_xy, out_s = [], []
    for k in range(len(pts)):
        got = refine(k, r_in, r_out)
        if got is None:
            continue
        c, r, ratio, size = got
        if ratio > 2.0 or not 0.5 * sigma_m <= size <= 1.6 * sigma_m:
            continue
        out_xy.append((c, r))
        out_s.append(snr[k])
    if not out_xy:
        return empty
    return Blob(np.array(out_xy), np.array(out_s), sigma_m)


# ---------------------------------------------------------------- identification

@dataclass(frozen=True)
class _Hypothesis:
    """A discrete guess of the acquisition's layout: beam direction and image sense."""

    R0: np.ndarray      # (3, 3) rows: camera column, row and beam axes in world
    mirror: float       # +1, or -1 when the image columns run the other way
    nominal: bool       # the layout the contract describes for this view


def _hypotheses(view: str) -> list[_Hypothesis]:
    """Beam along the view's axis either way, the image either way round.

    Frontal: beam +Y (tube to detector), column +X. Lateral (table turned 90°): beam
    -X in the table frame, column +Y. Rows grow with -Z.
    """
    nominal = np.array([0.0, 1.0, 0.0]) if view == "frontal" else np.array([-1.0, 0.0, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    out = []
    for beam_sign in (1.0, -1.0):
        z = beam_sign * nominal
        R0 = np.vstack([np.cross(down, z), down, z])
        for mirror in (1.0, -1.0):
            out.append(_Hypothesis(R0, mirror, beam_sign > 0 and mirror > 0))
    return out


def _rodrigues(rotvec) -> np.ndarray:
    """Rotation matrix of a rotation vector (radians)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(rotvec, dtype=np.float64) / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def _project(theta, hyp: _Hypothesis, spacing_mm, X):
    """9-parameter pinhole: ``theta = [rotvec (camera frame) 3, source mm 3, SDD mm, c0, r0]``."""
    R = _rodrigues(theta[:3]) @ hyp.R0
    p = (X - theta[3:6]) @ R.T
    z = np.where(np.abs(p[:, 2]) < 1e-9, 1e-9, p[:, 2])
    s_row, s_col = spacing_mm
    return np.column_stack([theta[7] + hyp.mirror * theta[6] / s_col * p[:, 0] / z,
                            theta[8] + theta[6] / s_row * p[:, 1] / z])


def _assign(pred, blobs, gate):
    """One-to-one marker -> blob assignment minimising squared distance, within ``gate`` px.

    Returns ``(marker indices, blob indices)``.
    """
    d2 = ((pred[:, None, :] - blobs[None, :, :]) ** 2).sum(axis=2)
    big = 1e12
    cost = np.where(d2 < gate ** 2, d2, big)
    rows = np.nonzero((cost < big).any(axis=1))[0]
    cols = np.nonzero((cost < big).any(axis=0))[0]
    if len(rows) == 0 or len(cols) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    sub = cost[np.ix_(rows, cols)]
    i, j = linear_sum_assignment(sub)
    ok = sub[i, j] < big
    return rows[i[ok]], cols[j[ok]]


def _fit_pinhole(theta, hyp, spacing_mm, X, x, theta_prior):
    """Least-squares pinhole parameters from matched markers, with weak priors."""
    prior_scale = np.r_[0.3, 0.3, 0.3, 400.0, 400.0, 400.0, 0.5 * theta_prior[6], 1e4, 1e4]

    def resid(t):
        r = (_project(t, hyp, spacing_mm, X) - x).ravel()
        return np.r_[r, (t - theta_prior) / prior_scale]

    sol = least_squares(resid, theta, loss="soft_l1", f_scale=1.0, x_scale="jac", max_nfev=200)
    return sol.x


@dataclass(eq=False)
class _Identification:
    marker_idx: np.ndarray
    xy: np.ndarray
    result: DLTResult | None
    ok: bool = False          # passes every acceptance test
    summary: str = ""         # for messages
    oriented: bool = False    # the image is stored as the contract says (_oriented)
    plausible: bool = True    # agrees with the geometry hints, if any (_plausible)
    excellent: bool = False   # ok, half the RMS limit, 90 % of the markers in the image
    score: int = 0            # markers found less markers missed where the camera puts them

    @property
    def n(self) -> int:
        return len(self.marker_idx)

    @property
    def rms(self) -> float:
        return self.result.rms_px if self.result is not None else float("inf")


def _dlt_or_none(X, x):
    try:
        return dlt(X, x)
    except ValueError:
        return None


def _refine_dlt(X, blobs, marker_idx, blob_idx, *, gate_px, max_rms_px, inside):
    """Alternate DLT and gated assignment; drop outliers. Returns an _Identification."""
    res = _dlt_or_none(X[marker_idx], blobs[blob_idx])
    for _ in range(8):
        if res is None:
            return _Identification(marker_idx, blobs[blob_idx], None)
        pred = project_in_front(res.camera, X)
        cand = np.nonzero(inside(pred))[0]
        mi, bj = _assign(pred[cand], blobs, max(gate_px, 4.0 * res.rms_px))
        mi = cand[mi]
        if np.array_equal(np.sort(mi), np.sort(marker_idx)):
            break
        marker_idx, blob_idx = mi, bj
        res = _dlt_or_none(X[marker_idx], blobs[blob_idx])
    # Outliers: drop the worst, and any far over the limit, while one stands out.
    for _ in range(8):
        if res is None:
            return _Identification(marker_idx, blobs[blob_idx], None)
        r = res.residuals_px
        limit = max(0.5 * max_rms_px, 4.0 * 1.4826 * np.median(r))
        drop = (r >= r.max()) | (r > 3.0 * limit)
        if r.max() <= limit or len(marker_idx) - drop.sum() < 6:
            break
        marker_idx, blob_idx = marker_idx[~drop], blob_idx[~drop]
        res = _dlt_or_none(X[marker_idx], blobs[blob_idx])
    return _Identification(marker_idx, blobs[blob_idx], res)


def _peaks(t, bin_size):
    """The two bins most voted for at each magnification (at least 4 votes each).

    ``t`` is ``(k, n, 2)``: ``n`` two-dimensional votes at each of ``k`` magnifications.
    Returns ``(magnification index (p,), mean vote of the bin (p, 2))``.
    """
    big = np.int64(1 << 20)
    k = t.shape[0]
    key = np.floor(t / bin_size).astype(np.int64) + big // 2
    lin = ((np.arange(k, dtype=np.int64)[:, None] * big + key[..., 0]) * big + key[..., 1]).ravel()
    srt = np.sort(lin)
    starts = np.r_[0, np.nonzero(srt[1:] != srt[:-1])[0] + 1]
    vals = srt[starts]
    counts = np.diff(np.r_[starts, len(srt)])
    mag_of = vals // (big * big)
    order = np.lexsort((-counts, mag_of))        # by magnification, most votes first
    first = np.r_[True, mag_of[order][1:] != mag_of[order][:-1]]
    second = np.r_[False, first[:-1]] & ~first
    pick = order[(first | second) & (counts[order] >= 4)]
    if len(pick) == 0:
        return np.zeros(0, int), np.zeros((0, 2))
    member = np.isin(lin, vals[pick])
    which = np.searchsorted(vals[pick], lin[member], sorter=np.argsort(vals[pick]))
    which = np.argsort(vals[pick])[which]
    flat_t = t.reshape(-1, 2)[member]
    sx = np.bincount(which, weights=flat_t[:, 0], minlength=len(pick))
    sy = np.bincount(which, weights=flat_t[:, 1], minlength=len(pick))
    return mag_of[pick].astype(int), np.c_[sx, sy] / counts[pick, None]


def _scored(thetas, hyp, spacing_mm, X, tree, gate, inside):
    """``(score, theta)`` per start: how many projected markers have a blob within ``gate``."""
    out = []
    for theta in thetas:
        pred = _project(theta, hyp, spacing_mm, X)
        dd, _ = tree.query(pred, distance_upper_bound=gate)
        out.append((int((np.isfinite(dd) & inside(pred)).sum()), theta))
    return out


def _vote(X, blobs, tree, hyp, *, spacing_mm, dist0, mags, bin_px, gate, inside,
          dist_factors=(1.0, 0.7, 0.5, 1.4, 2.0), rolls_deg=(0.0, -3.0, 3.0, -6.0, 6.0)):
    """Starting cameras for one hypothesis, by voting for the image offset.

    For each line of the central ray (:func:`_central_lines`), source distance
    (``dist_factors`` × ``dist0``), roll about the beam and magnification, every
    blob/marker pair votes for the image offset (the principal point) that would put
    that marker on that blob; the two offsets most voted for at each magnification are
    scored by how many projected markers then have a blob within ``gate``. Returns a
    list of ``(score, theta)``.
    """
    beam = hyp.R0[2]
    nm, nb = len(X), len(blobs)
    out = []
    for centre, factor in ((c, f) for c in _central_lines(X, beam) for f in dist_factors):
        dist = factor * dist0
        source = centre - (centre @ beam) * beam - dist * beam
        for roll_deg in rolls_deg:
            omega = np.array([0.0, 0.0, np.deg2rad(roll_deg)])
            u = _project(np.r_[omega, source, 1.0, 0.0, 0.0], hyp, spacing_mm, X)  # px per mm of SDD
            if not np.isfinite(u).all():
                continue
            f = mags * dist                                               # (k,)
            t = (blobs[None, :, None, :] - f[:, None, None, None] * u[None, None, :, :]).reshape(len(f), nb * nm, 2)
            mag_idx, t_hat = _peaks(t, bin_px)
            out += _scored([np.r_[omega, source, f[m], th] for m, th in zip(mag_idx, t_hat)],
                           hyp, spacing_mm, X, tree, gate, inside)
    return out


def _vote_source(X, blobs, tree, hyp, *, spacing_mm, dist0, mags, bin_px, gate, inside, principal,
                 dist_factors=(1.0, 0.7, 1.4)):
    """Starting cameras for one hypothesis whose central ray meets the image at
    ``principal`` (the detector's centre), by voting for the source's sideways place.

    With the principal point fixed, a source moved across the beam by ``(a, b)`` (mm,
    along the camera's column and row axes) moves each marker's image by an amount
    that falls with its depth: panels far apart along the beam (one near the source,
    one near the detector) then fit together, which no offset of the whole image can
    make them do. Every blob/marker pair votes for the ``(a, b)`` that puts that
    marker on that blob, at each source distance and magnification.
    """
    beam = hyp.R0[2]
    nm, nb = len(X), len(blobs)
    s_row, s_col = spacing_mm
    pc, pr = principal
    out = []
    centre = _central_lines(X, beam)[-1]          # the table frame's axis (or a line within 20 mm of it)
    for factor in dist_factors:
        dist = factor * dist0
        S0 = centre - (centre @ beam) * beam - dist * beam
        q = (X - S0) @ hyp.R0.T                   # (m, 3) camera coordinates
        if (q[:, 2] <= 0).any():
            continue
        f = mags * dist                           # SDD per magnification (k,)
        a = q[None, None, :, 0] - (blobs[None, :, None, 0] - pc) * q[None, None, :, 2] * s_col / (
            hyp.mirror * f[:, None, None])
        b = q[None, None, :, 1] - (blobs[None, :, None, 1] - pr) * q[None, None, :, 2] * s_row / f[:, None, None]
        t = np.stack([a, b], axis=-1).reshape(len(f), nb * nm, 2)
        bin_mm = bin_px * s_col * float(np.median(q[:, 2])) / float(np.median(f))
        mag_idx, ab = _peaks(t, bin_mm)
        thetas = [np.r_[0.0, 0.0, 0.0, S0 + ab_[0] * hyp.R0[0] + ab_[1] * hyp.R0[1], f[m], pc, pr]
                  for m, ab_ in zip(mag_idx, ab)]
        out += _scored(thetas, hyp, spacing_mm, X, tree, gate, inside)
    return out


def _central_lines(X, beam, *, apart_mm: float = 20.0):
    """Points the central ray may pass through, at the markers' mean height: their
    centroid, the middle of their extent and the table frame's vertical axis (where
    rigs are usually measured from). Panels far apart along the beam make the source's
    sideways place matter: through the wrong one, the perspective puts a near and a far
    panel tens of pixels apart from where the offset that fits one puts the other."""
    z = float(X[:, 2].mean())
    cands = [X.mean(axis=0), 0.5 * (X.min(axis=0) + X.max(axis=0)), np.array([0.0, 0.0, z])]
    out = []
    for c in cands:
        c = np.array([c[0], c[1], z])
        perp = c - (c @ beam) * beam
        if all(np.linalg.norm(perp - (o - (o @ beam) * beam)) > apart_mm for o in out):
            out.append(c)
    return out


def _off_plane(X, *, tol_mm: float) -> int:
    """How many of the points ``X`` (n, 3) lie off the plane that holds most of them.

    The plane is searched among those through three of the points (all triples up to
    about 3000, otherwise a fixed pseudo-random sample), so the count is the same for
    the same points.
    """
    n = len(X)
    if n < 4:
        return 0
    idx = np.array(np.triu_indices(n, 1)).T
    triples = np.array([(i, j, k) for i, j in idx for k in range(j + 1, n)]) if n <= 28 else \
        np.sort(np.random.default_rng(0).integers(0, n, (3000, 3)), axis=1)
    a, b, c = X[triples[:, 0]], X[triples[:, 1]], X[triples[:, 2]]
    normal = np.cross(b - a, c - a)
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-6 * (np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - a, axis=1) + 1e-12)
    if not ok.any():
        return 0
    normal = normal[ok] / norm[ok, None]
    dist = np.abs(np.einsum("pk,pnk->pn", normal, X[None] - a[ok][:, None]))
    on = (dist <= tol_mm).sum(axis=1)
    return int(n - on.max())


class _Judge:
    """What an identification of one view is worth: the tests every candidate passes
    or fails, in one place for the search, its hops and the final choice."""

    def __init__(self, X, shape, *, spacing_mm, view, max_rms_px, min_markers, hints_given,
                 sdd, table_to_det):
        self.X = X
        self.h, self.w = shape
        self.spacing_mm = spacing_mm
        self.view = view
        self.max_rms_px = max_rms_px
        self.min_markers = min_markers
        self.hints_given = hints_given
        self.sdd = sdd
        self.table_to_det = table_to_det
        self.plane_tol = max(1.0, 0.01 * float(np.ptp(X, axis=0).max()))

    def inside(self, p):
        return (p[:, 0] > -0.5) & (p[:, 0] < self.w - 0.5) & (p[:, 1] > -0.5) & (p[:, 1] < self.h - 0.5)

    def n_visible(self, camera) -> int:
        return int(self.inside(project_in_front(camera, self.X)).sum())

    def judge(self, ident) -> "_Identification":
        """Set ``ok``, ``oriented``, ``plausible`` and ``summary`` of ``ident`` (in place)."""
        cam = ident.result.camera
        n_vis = self.n_visible(cam)
        off = _off_plane(self.X[ident.marker_idx], tol_mm=self.plane_tol)
        ident.summary = (f"{ident.n} markers ({off} off the plane of the others; "
                         f"{n_vis} would be in the image) with a DLT reprojection RMS of "
                         f"{ident.rms:.2f} px")
        # Sub-pixel RMS alone is not enough: the markers must also reach beyond one plane
        # (4 or more off it) and cover half of those the camera puts in the image.
        ident.ok = bool(ident.rms < self.max_rms_px and ident.n >= self.min_markers
                        and ident.n >= 0.5 * n_vis and off >= 4)
        ident.oriented = _oriented(cam, self.X, self.view)
        ident.plausible = (not self.hints_given) or _plausible(cam, self.X, self.spacing_mm,
                                                               sdd=self.sdd, table_to_det=self.table_to_det)
        ident.excellent = bool(ident.ok and ident.rms < 0.5 * self.max_rms_px and ident.n >= 0.9 * n_vis)
        # Each marker the camera puts in the image counts for it where a ball was found
        # there and against it where none was.
        ident.score = 2 * ident.n - n_vis
        return ident


def _oriented(camera, X, view: str) -> bool:
    """Whether ``camera`` stores its image as the contract says, at the markers.

    ``CASE_FORMAT.md``: the column grows with world +X in the frontal view and with +Y in
    the lateral view, rows grow downward (with -Z). Tested on the derivatives of the
    projection at the markers' centroid: the column's largest world derivative must be
    the view's axis, positive, and the row's derivative along Z negative.
    """
    c = X.mean(axis=0)
    e = 1.0
    J = np.stack([(camera.project(c + e * d)[0] - camera.project(c - e * d)[0]) / (2 * e) for d in np.eye(3)],
                 axis=1)                                   # (2, 3): d(column, row) / d(X, Y, Z)
    axis = 0 if view == "frontal" else 1
    col = J[0]
    return bool(np.argmax(np.abs(col[:2])) == axis and col[axis] > 0 and J[1, 2] < 0)


def _plausible(camera, X, spacing_mm, *, sdd: float, table_to_det: float, tol: float = 0.15) -> bool:
    """Whether a camera agrees with the geometry hints (case.toml ``[conventional]``).

    Its focal length (pixels × column spacing) must be the source-detector distance, and
    the source's distance to the markers' centroid along the beam the source-to-axis
    distance, each within ``tol`` (the markers stand around the table axis).
    """
    from scipy.linalg import rq

    K, _ = rq(camera.P[:, :3])
    f_mm = abs(K[0, 0] / K[2, 2]) * float(spacing_mm[1])
    depth = float(camera.depth(X.mean(axis=0)[None])[0] / np.linalg.norm(camera.P[2, :3]))
    axis_dist = sdd - table_to_det
    return bool(abs(f_mm / sdd - 1.0) <= tol and abs(depth / axis_dist - 1.0) <= 2 * tol)


def _identify(X, blobs, judge: _Judge, *, sdd, table_to_det, refine_per_hypothesis=3):
    """Every identification of ``blobs`` (n, 2) against markers ``X`` (m, 3) that the
    search refines (judged by ``judge``), in the order found.

    The search runs in two stages: first every hypothesis with no roll and the source
    distance from the hints (× 0.7, 1, 1.4), then, unless that found an excellent
    identification, every hypothesis over the full grid of :func:`_vote`. Within a stage
    the nominal hypothesis comes first, and up to ``refine_per_hypothesis`` distinct
    starts of each are refined. An identification is excellent when it is acceptable,
    has an RMS below half ``max_rms_px`` and explains at least 90 % of the markers its
    camera puts in the image; the search stops at the first excellent one whose image
    is stored as the contract says (:func:`_oriented`). Which of the identifications is
    the answer is for :func:`_choose`.
    """
    spacing_mm = judge.spacing_mm
    s = float(min(spacing_mm))
    dist0 = max(sdd - table_to_det, 0.3 * sdd)
    mags = np.geomspace(1.0, 2.2, 41)
    bin_px = max(3.0, 1.2 / s)
    gate0 = 2.0 * bin_px
    tree = cKDTree(blobs)
    found = []
    hyps = sorted(_hypotheses(judge.view), key=lambda hp: not hp.nominal)
    stages = [dict(dist_factors=(1.0, 0.7, 1.4), rolls_deg=(0.0,)), {}]
    for stage, hyp in ((st, hp) for st in stages for hp in hyps):
        if stage is stages[1] and any(f.excellent for f in found):
            break  # the wider search is for when the first found nothing good
        cands = _vote(X, blobs, tree, hyp, spacing_mm=spacing_mm, dist0=dist0, mags=mags,
                      bin_px=bin_px, gate=gate0, inside=judge.inside, **stage)
        if stage is stages[0]:
            cands += _vote_source(X, blobs, tree, hyp, spacing_mm=spacing_mm, dist0=dist0, mags=mags,
                                  bin_px=bin_px, gate=gate0, inside=judge.inside,
                                  principal=((judge.w - 1) / 2, (judge.h - 1) / 2))
        cands.sort(key=lambda c: -c[0])
        tried = []
        for score, theta0 in cands:
            if len(tried) >= refine_per_hypothesis or score < judge.min_markers:
                break
            pred0 = _project(theta0, hyp, spacing_mm, X)
            if any(np.median(np.linalg.norm(pred0 - p0, axis=1)) < gate0 for p0 in tried):
                continue
            tried.append(pred0)
            theta = theta0.copy()
            mi = bj = np.zeros(0, int)
            for gate in (gate0, gate0, 0.6 * gate0, 0.4 * gate0, 0.4 * gate0):
                pred = _project(theta, hyp, spacing_mm, X)
                vis = np.nonzero(judge.inside(pred))[0]
                mi, bj = _assign(pred[vis], blobs, gate)
                mi = vis[mi]
                if len(mi) < 4:
                    break
                theta = _fit_pinhole(theta, hyp, spacing_mm, X[mi], blobs[bj], theta0)
            if len(mi) < judge.min_markers:
                continue
            fit_px = np.linalg.norm(_project(theta, hyp, spacing_mm, X[mi]) - blobs[bj], axis=1)
            if np.sqrt(np.mean(fit_px ** 2)) > 3.0 * judge.max_rms_px:
                continue  # the pinhole explains these matches badly: a wrong start
            ident = _refine_dlt(X, blobs, mi, bj, gate_px=max(2.0, 0.8 / s),
                                max_rms_px=judge.max_rms_px, inside=judge.inside)
            if ident.result is None:
                continue
            found.append(judge.judge(ident))
            if ident.excellent and ident.oriented:
                return found
    return found


def _translations(X, *, tol_mm: float, min_support: int, most: int = 24) -> np.ndarray:
    """Translations that carry many of the markers ``X`` (m, 3) onto other markers.

    A regular layout (panels of balls on a grid, rows the same distance apart on every
    panel) maps onto itself, in part, under the grid's steps: a labelling shifted by a
    step is as consistent a DLT (of a camera moved by that step) as the true one, and
    differs from it only in the markers it leaves unexplained. Returns up to ``most``
    vectors ``(k, 3)`` mm, each carrying at least ``min_support`` markers onto others
    within ``tol_mm``, most support first.
    """
    m = len(X)
    if m < 2:
        return np.zeros((0, 3))
    D = (X[None, :, :] - X[:, None, :]).reshape(-1, 3)
    D = D[np.linalg.norm(D, axis=1) > 2 * tol_mm]
    keys = np.round(D / tol_mm).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    V = D[np.sort(first)]
    tree = cKDTree(X)
    d, _ = tree.query((X[None, :, :] + V[:, None, :]).reshape(-1, 3), distance_upper_bound=tol_mm)
    support = np.isfinite(d).reshape(len(V), m).sum(axis=1)
    keep = np.nonzero(support >= min_support)[0]
    keep = keep[np.argsort(-support[keep], kind="stable")][:most]
    return V[keep]


def _hops(ident, X, blobs, judge: _Judge, shifts, *, tol_mm: float = 0.5):
    """The labellings next to ``ident`` under the layout's translations ``shifts``.

    For a translation ``v``, each matched marker ``m`` whose ``m + v`` is a matched
    marker takes the blob of ``m + v``; the markers that ``v`` does not move (no marker
    at ``m + v``, none at ``m - v``) keep theirs. So a panel of its own (a column of an
    edge-on panel one step along) moves while the others stay, and a step of the whole
    layout moves it all. From those pairs a DLT, then the assignment and refinement
    every identification has.
    """
    from scipy.spatial import cKDTree as _Tree

    s = float(min(judge.spacing_mm))
    tree = _Tree(X)
    blob_of = {int(m): xy for m, xy in zip(ident.marker_idx, ident.xy)}
    out = []
    for v in shifts:
        d_next, j_next = tree.query(X + v)
        d_prev, _ = tree.query(X - v)
        mi, xy = [], []
        for m in range(len(X)):
            if d_next[m] < tol_mm:
                if int(j_next[m]) in blob_of:
                    mi.append(m)
                    xy.append(blob_of[int(j_next[m])])
            elif d_prev[m] >= tol_mm and m in blob_of:
                mi.append(m)
                xy.append(blob_of[m])
        if len(mi) < judge.min_markers:
            continue
        res = _dlt_or_none(X[mi], np.array(xy))
        if res is None:
            continue
        pred = project_in_front(res.camera, X)
        vis = np.nonzero(judge.inside(pred))[0]
        a, b = _assign(pred[vis], blobs, max(2.0, 0.8 / s, 4.0 * res.rms_px))
        if len(a) < judge.min_markers:
            continue
        alt = _refine_dlt(X, blobs, vis[a], b, gate_px=max(2.0, 0.8 / s), max_rms_px=judge.max_rms_px,
                          inside=judge.inside)
        if alt.result is not None:
            out.append(judge.judge(alt))
    return out


def _same_labelling(a, b, judge: _Judge, gate_px: float) -> bool:
    """Whether two identifications label the balls alike: each camera puts most of the
    other's matched markers on the blobs the other matched them to."""
    def agrees(p, q):
        pred = project_in_front(q.result.camera, judge.X[p.marker_idx])
        return np.mean(np.linalg.norm(pred - p.xy, axis=1) < gate_px) >= 0.8

    return bool(agrees(a, b) or agrees(b, a))


def _margin(n: int) -> int:
    """How much more evidence (:attr:`_Identification.score`) the chosen labelling of
    ``n`` markers needs than any rival."""
    return max(3, int(np.ceil(0.1 * n)))


def _choose(img, X, found, blobs: Blob, blobs_used, judge: _Judge):
    """The identification to return and its nearest rival, after hops and second looks.

    Every acceptable identification of the search, and its neighbours under the
    layout's translations (:func:`_hops`), gets its second look (:func:`_recover_missed`).
    Distinct labellings are ranked by their evidence (``score``: the markers found less
    those the camera puts in the image where no ball was found): first those within the
    uniqueness margin of the best, then an image stored as the contract says
    (:func:`_oriented`), a camera that agrees with the geometry hints when there are any
    (:func:`_plausible`), the evidence and the RMS. Returns ``(chosen, rival)``: the
    rival is the best other labelling of the chosen one's kind (the same orientation and
    plausibility), or None; ``(None, None)`` when no identification is acceptable.
    """
    s = float(min(judge.spacing_mm))
    ok = sorted([f for f in found if f.ok], key=lambda f: (f.score, -f.rms), reverse=True)
    if not ok:
        return None, None
    shifts = _translations(X, tol_mm=0.5, min_support=judge.min_markers)
    pool = list(ok)
    for base in ok[:3]:
        pool += [h for h in _hops(base, X, blobs_used, judge, shifts) if h.ok]
    gate = max(2.0, 0.8 / s)
    distinct = []
    for f in sorted(pool, key=lambda f: (f.score, -f.rms), reverse=True):
        if not any(_same_labelling(f, d, judge, gate) for d in distinct):
            distinct.append(f)
    looked = []
    for f in distinct[:8]:
        g = _recover_missed(img, X, f, blobs, max_rms_px=judge.max_rms_px)
        looked.append(judge.judge(g) if g is not f else f)
    best = max(f.score for f in looked)
    near = [f for f in looked if f.score >= best - _margin(best)]

    def rank(f):
        return (f.oriented, f.plausible, f.score, -f.rms)

    near.sort(key=rank, reverse=True)
    chosen = near[0]
    kind = (chosen.oriented, chosen.plausible)
    rivals = [f for f in looked if f is not chosen and (f.oriented, f.plausible) == kind]
    rival = max(rivals, key=lambda f: (f.score, -f.rms)) if rivals else None
    return chosen, rival


def _recover_missed(img, X, ident: _Identification, blobs: Blob, *, max_rms_px, min_snr=2.5):
    """Look again, at the positions the identified camera predicts, for markers no blob matched.

    A ball on bright bone can fall below the detection threshold; found from its
    predicted position it is kept only when its centroid agrees with the prediction and
    the DLT with it still explains every marker.
    """
    h, w = img.shape
    r_in, r_out = _windows(blobs.sigma_px)
    pred = project_in_front(ident.result.camera, X)
    have = set(int(k) for k in ident.marker_idx)
    margin = r_out + 2
    todo = [k for k in range(len(X)) if k not in have
            and margin <= pred[k, 0] < w - margin and margin <= pred[k, 1] < h - margin]
    if not todo:
        return ident
    anchors = np.vstack([blobs.xy, pred[np.isfinite(pred).all(axis=1)]])
    tree = cKDTree(anchors)
    gate = max(1.0, 3.0 * ident.rms)
    add_idx, add_xy = [], []
    for k in todo:
        others = [tuple(anchors[j]) for j in tree.query_ball_point(pred[k], 2.0 * r_out + 1.0)
                  if np.hypot(*(anchors[j] - pred[k])) > 0.5 * r_in]
        got = _refine_centroid(img, pred[k, 0], pred[k, 1], r_in=r_in, r_out=r_out, others=others)
        if (got is None or got[2] > 2.0 or not 0.5 <= got[3] / blobs.sigma_px <= 1.6
                or np.hypot(got[0] - pred[k, 0], got[1] - pred[k, 1]) > gate):
            continue
        amp, snr = _template_snr(img, np.array([int(round(got[1]))]), np.array([int(round(got[0]))]),
                                 max(blobs.sigma_px, 0.7))
        if amp[0] <= 0 or snr[0] < min_snr:
            continue
        add_idx.append(k)
        add_xy.append(got[:2])
    if not add_idx:
        return ident
    mi = np.r_[ident.marker_idx, add_idx].astype(int)
    xy = np.vstack([ident.xy, add_xy])
    res = _dlt_or_none(X[mi], xy)
    if res is None:
        return ident
    # Keep an added marker only where its residual is in line with the others.
    n0 = ident.n
    base = res.residuals_px[:n0]
    limit = max(0.5 * max_rms_px, 4.0 * 1.4826 * np.median(base))
    keep = np.r_[np.ones(n0, bool), res.residuals_px[n0:] <= limit]
    if not keep.all():
        mi, xy = mi[keep], xy[keep]
        res = _dlt_or_none(X[mi], xy)
        if res is None:
            return ident
    if res.rms_px >= max_rms_px:
        return ident
    return _Identification(mi, xy, res)


def find_markers(image, markers, *, spacing_mm, view, hints=None,
                 max_rms_px: float = 1.0, min_markers: int = 8) -> dict[str, np.ndarray]:
    """Find and identify the steel balls of the marker panels in one radiograph.

    Parameters
    ----------
    image : (H, W) array
        The radiograph, steel and bone brighter than soft tissue.
    markers : dict of str -> (3,) array
        World coordinates (table frame, mm) of every ball, from calibration.json.
    spacing_mm : (float, float)
        ``[s_row, s_col]``, mm per pixel at the detector.
    view : {"frontal", "lateral"}
        The table at 0° or at 90°; sets the nominal beam direction (world +Y,
        resp. -X) from which identification starts. Mirrored images, the opposite beam
        sense, unknown magnification and distances are also tried.
    hints : dict, optional
        ``source_to_detector_mm`` (default 2000) and ``table_axis_to_detector_mm``
        (default 250), as in case.toml ``[conventional]``; only starting values.
    max_rms_px : float
        An identification is accepted when the DLT of its markers reprojects them with
        an RMS below this (pixels).
    min_markers : int
        ... and when it holds at least this many markers (at least 6). The default, 8,
        leaves the 11-parameter DLT enough redundancy that a chance match of unrelated
        blobs cannot pass for a calibration.

    Returns
    -------
    dict of str -> (2,) float64 array
        For each identified marker, the sub-pixel centroid of its image,
        ``[column, row]``, 0-based, pixel centres at integers; at least ``min_markers``
        of them, not coplanar. Ids are in sorted order.

    Raises
    ------
    ValueError
        A malformed call: image not 2D, bad spacing, view or ``min_markers``, markers
        not ``[x, y, z]``.
    MarkerError
        The case's data do not allow it: fewer than ``min_markers`` markers, hints
        that contradict each other, no or too few ball-like blobs, no
        identification reaching ``max_rms_px``, or two labellings that explain the
        balls almost equally well (a regular layout only partly in the image); the
        message gives the number of blobs and the best identifications reached, and
        what to check.

    Notes
    -----
    A marker layout symmetric under a mirror (for example panels at x = ±170 mm with
    the same grid, as in the shared lumbar-conv example) fits a mirrored radiograph as
    well with mirrored labels as with the true ones: either may be returned (both give
    a sub-pixel DLT), and where both are found with as many markers, the contract's
    orientation (the column growing with +X in the frontal view, +Y in the lateral) is
    preferred. Only for a layout without such a symmetry is the labelling of a
    mirrored radiograph certain. Radiographs stored as the contract says are not
    affected.
    """
    if view not in VIEWS:
        raise ValueError(f"view must be 'frontal' or 'lateral', got {view!r}")
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {img.shape}")
    sp = np.asarray(spacing_mm, dtype=np.float64).ravel()
    if sp.shape != (2,) or not (np.isfinite(sp).all() and (sp > 0).all()):
        raise ValueError(f"spacing_mm must be two positive numbers [s_row, s_col], got {spacing_mm!r}")
    ids = sorted(markers)
    if min_markers < 6:
        raise ValueError(f"min_markers must be at least 6 (the DLT's minimum), got {min_markers}")
    try:
        X = np.array([np.asarray(markers[i], dtype=np.float64).reshape(3) for i in ids]).reshape(-1, 3)
    except (TypeError, ValueError):
        raise ValueError("markers must map ids to [x, y, z] in mm") from None
    if not np.isfinite(X).all():
        raise ValueError("marker coordinates must be finite")
    # What follows is about the case's data, not the call: a MarkerError.
    if len(ids) < min_markers:
        raise MarkerError(f"calibration.json lists {len(ids)} markers; finding them in the {view} "
                          f"radiograph needs at least {min_markers}. Give the {view} detections "
                          "in calibration.json")
    hints = dict(hints or {})
    sdd = float(hints.get("source_to_detector_mm", DEFAULT_SOURCE_TO_DETECTOR_MM))
    t2d = float(hints.get("table_axis_to_detector_mm", DEFAULT_TABLE_AXIS_TO_DETECTOR_MM))
    if not (np.isfinite(sdd) and sdd > 0 and np.isfinite(t2d) and 0 <= t2d < sdd):
        raise MarkerError(f"the hints need 0 <= table_axis_to_detector_mm ({t2d:g}) < "
                          f"source_to_detector_mm ({sdd:g}); check case.toml [conventional]")
    spacing = (float(sp[0]), float(sp[1]))

    # The balls' scale is the one at which most blobs stand out; where anatomy and noise
    # outnumber the balls there, the other scales are tried too, in that order.
    cands = _scale_candidates(_as_image(img), float(min(spacing)), BLOB_SCALES_MM, min_snr=5.0, max_candidates=400)
    first_error = None
    for cand in [c for c in cands if c[0] > 0] or [None]:
        blobs = (_blobs_at(img, *cand[1:], max_candidates=400) if cand is not None
                 else Blob(np.zeros((0, 2)), np.zeros(0), float("nan")))
        try:
            return _find_in(img, X, ids, blobs, view=view, spacing=spacing, hints=hints, sdd=sdd, t2d=t2d,
                            max_rms_px=max_rms_px, min_markers=min_markers)
        except _Ambiguous as exc:          # the layout's doing, not the scale's
            raise MarkerError(str(exc)) from None
        except MarkerError as exc:
            first_error = first_error or exc
    raise first_error


class _Ambiguous(MarkerError):
    """Two labellings explain the balls almost equally well."""


def _find_in(img, X, ids, blobs: Blob, *, view, spacing, hints, sdd, t2d, max_rms_px, min_markers):
    """The identified markers among ``blobs`` (see :func:`find_markers`), or a MarkerError."""
    nb = len(blobs.xy)
    if nb == 0:
        raise MarkerError(f"no ball-like blobs found in the {view} radiograph; check that it shows "
                          "the marker panels and that the pixel spacing is right, or give the "
                          f"{view} detections in calibration.json")
    if nb < min_markers:
        raise MarkerError(f"only {nb} ball-like blob{'s' if nb != 1 else ''} found in the {view} "
                          f"radiograph; identification needs at least {min_markers} non-coplanar "
                          f"markers. Check the image and the pixel spacing, or give the {view} "
                          "detections in calibration.json")
    # The most salient blobs are enough to identify the balls (and keep the vote small).
    n_use = max(150, int(1.5 * len(ids)))
    used = blobs.xy[:n_use]
    judge = _Judge(X, img.shape, spacing_mm=spacing, view=view, max_rms_px=max_rms_px,
                   min_markers=min_markers, hints_given=bool(hints), sdd=sdd, table_to_det=t2d)
    found = _identify(X, used, judge, sdd=sdd, table_to_det=t2d)
    best, rival = _choose(img, X, found, blobs, used, judge)
    if best is None:
        closest = max(found, key=lambda f: (f.ok, f.n, -f.rms), default=None)
        what = (f"no candidate camera matched {min_markers} or more of them in more than one plane"
                if closest is None else
                f"the best identification matched {closest.summary}; it needs at least "
                f"{min_markers} markers, 4 of them off the plane of the others, half of those in "
                f"the image, and an RMS below {max_rms_px:.2f} px")
        raise MarkerError(f"{nb} ball-like blobs found in the {view} radiograph for {len(ids)} "
                          f"markers, but {what}. Check that calibration.json's markers belong "
                          "to this acquisition, the pixel spacing and the hints "
                          "(source_to_detector_mm, table_axis_to_detector_mm), or give the "
                          f"{view} detections in calibration.json")
    if rival is not None and best.score - rival.score < _margin(best.n):
        raise _Ambiguous(f"{nb} ball-like blobs found in the {view} radiograph for {len(ids)} "
                         f"markers, and two labellings of them fit almost equally well: "
                         f"{best.summary}, and {rival.summary}, their cameras "
                         f"{_apart(best, rival, judge):.0f} px apart. The marker layout repeats "
                         "itself where this image shows it, so which ball is which cannot be "
                         f"told; give the {view} detections in calibration.json (or make the "
                         "panels' layout irregular)")
    return {ids[k]: best.xy[n].copy() for n, k in sorted(enumerate(best.marker_idx), key=lambda t: ids[t[1]])}


def _apart(a, b, judge: _Judge) -> float:
    """Median distance (px) between two identifications' predictions of the markers."""
    pa, pb = project_in_front(a.result.camera, judge.X), project_in_front(b.result.camera, judge.X)
    d = np.linalg.norm(pa - pb, axis=1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else float("inf")
