"""Finding and identifying the calibration markers of the rotating-table system.

``CASE_FORMAT.md`` ("Conventional system with rotating table"): where calibration.json
has no detections for a view, the program finds the steel balls of the marker panels in
that radiograph itself. :func:`find_markers` does so in two stages.

Detection
    The background is removed with a white top-hat (a grey opening by a disk larger than
    a ball), the result is smoothed at the scale of a ball and its local maxima above a
    robust noise threshold are the candidate blobs. Each candidate gets a sub-pixel
    centroid: the intensity-weighted centroid of the raw image over a disk, after a
    plane fitted to a ring around the ball is subtracted, re-centred until it settles,
    pixels nearer another candidate left out. Candidates that are not round, or whose
    size is far from the median, are dropped.

Identification
    Which blob is which ball, against the 3D layout of ``markers``. Candidate cameras are
    built from the nominal geometry (source ``SDD - table_axis_to_detector_mm`` before
    the table axis, beam along world +Y in the frontal view and -X in the lateral view,
    column along +X resp. +Y, rows down), for both beam senses, both image senses
    (mirrored or not) and several source distances; for each, the magnification, a
    small in-plane rotation and the image offset are found by voting over all
    blob/marker pairs. The best few are refined by alternating a gated one-to-one
    assignment (Hungarian) and a least-squares fit of a 9-parameter pinhole (pose,
    focal length, principal point), then by the same alternation with the DLT of
    :func:`spinereport.geometry.dlt`. The identification with the most markers and a
    DLT reprojection RMS below ``max_rms_px`` wins.

Pixel coordinates are ``[column, row]``, 0-based, pixel centres at integers, row 0 the
top row of the image as stored; world coordinates are millimetres in the table frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares, linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .geometry import DLTResult, PinholeView, dlt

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
    contrast : (n,) float64
        Peak height above the local background, in image units.
    radius_px : float
        Median half-maximum radius of the blobs, pixels.
    """

    xy: np.ndarray
    contrast: np.ndarray
    radius_px: float


# ---------------------------------------------------------------- detection

def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _robust_sigma(x: np.ndarray) -> float:
    med = np.median(x)
    return float(1.4826 * np.median(np.abs(x - med)))


def _refine_centroid(image, c0, r0, *, r_in, r_out, others, n_iter=8):
    """Intensity-weighted centroid of one blob after local plane background removal.

    Returns ``(column, row, peak contrast, moment ratio)`` or None when the window
    leaves the image or holds no signal.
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
        inside = own & (d < r_in)
        bg = coef[0] * (xx - c) + coef[1] * (yy - r) + coef[2]
        wgt = np.where(inside, np.clip(win - bg, 0.0, None), 0.0)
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
    return c, r, float(wgt.max()), ratio


def detect_blobs(image, *, spacing_mm, max_ball_diameter_mm: float = 8.0,
                 threshold_sigma: float = 6.0, max_candidates: int = 2000) -> Blob:
    """Find small, round, bright blobs (candidate steel balls) in a radiograph.

    Parameters
    ----------
    image : (H, W) array
        Radiograph, steel and bone brighter than soft tissue.
    spacing_mm : (float, float)
        ``[s_row, s_col]``, mm per pixel at the detector.
    max_ball_diameter_mm : float
        The largest ball image expected, mm at the detector; the top-hat disk is larger.
    threshold_sigma : float
        A candidate's smoothed peak must exceed this many robust noise SDs.
    max_candidates : int
        Keep at most this many of the strongest peaks.

    Returns
    -------
    Blob
        Centroids ``[column, row]`` in pixels, strongest first.
    """
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {img.shape}")
    s = float(min(spacing_mm))
    if not np.isfinite(img).all():
        img = np.nan_to_num(img, nan=float(np.nanmedian(img)))
    r_se = int(np.clip(np.ceil(0.75 * max_ball_diameter_mm / s), 4, 60))
    opened = cv2.morphologyEx(img, cv2.MORPH_OPEN, _disk(r_se))
    tophat = img - opened
    sigma_s = max(0.4 / s, 0.8)
    smooth = cv2.GaussianBlur(tophat, (0, 0), sigma_s)
    noise = _robust_sigma(smooth[::2, ::2])
    if noise <= 0:
        noise = float(np.std(smooth)) or 1.0
    nms = max(int(round(0.8 / s)), 2)
    peaks = (smooth == ndimage.maximum_filter(smooth, size=2 * nms + 1)) & (smooth > threshold_sigma * noise)
    rr, cc = np.nonzero(peaks)
    empty = Blob(np.zeros((0, 2)), np.zeros(0), float("nan"))
    if len(rr) == 0:
        return empty
    order = np.argsort(-smooth[rr, cc])[:max_candidates]
    rr, cc = rr[order], cc[order]
    # Half-maximum radius of each candidate in the top-hat image.
    half_r = np.empty(len(rr))
    win = r_se
    for k, (r, c) in enumerate(zip(rr, cc)):
        r0, r1 = max(r - win, 0), min(r + win + 1, img.shape[0])
        c0, c1 = max(c - win, 0), min(c + win + 1, img.shape[1])
        patch = tophat[r0:r1, c0:c1]
        peak = tophat[r, c]
        lab, _ = ndimage.label(patch >= 0.5 * peak)
        half_r[k] = np.sqrt((lab == lab[r - r0, c - c0]).sum() / np.pi) if peak > 0 else 0.0
    ref = np.median(half_r[: max(10, len(half_r) // 2)])
    ref = max(ref, 0.7)
    r_in = 2.2 * ref + 1.0
    r_out = r_in + max(2.0, ref)
    pts = np.c_[cc, rr].astype(np.float64)
    tree = cKDTree(pts)
    out_xy, out_c, out_r = [], [], []
    for k in range(len(pts)):
        if not (0.45 * ref <= half_r[k] <= 2.2 * ref):
            continue
        nb = [j for j in tree.query_ball_point(pts[k], r_out + 1.0) if j != k]
        got = _refine_centroid(img, pts[k, 0], pts[k, 1], r_in=r_in, r_out=r_out,
                               others=[tuple(pts[j]) for j in nb])
        if got is None:
            continue
        c, r, contrast, ratio = got
        if ratio > 2.0:
            continue
        out_xy.append((c, r))
        out_c.append(contrast)
        out_r.append(half_r[k])
    if not out_xy:
        return empty
    return Blob(np.array(out_xy), np.array(out_c), float(np.median(out_r)))
