"""Acquisition geometry: camera models, DLT calibration and triangulation.

Conventions (``CASE_FORMAT.md``, "World frames and projection"):

* World points are ``(n, 3)`` float64 arrays in millimetres.
* Pixel coordinates are ``(n, 2)`` arrays ``[column, row]``, 0-based, pixel centres at
  integers, row 0 the top row of the stored image.
* Every camera maps world points to pixels with :meth:`project`, and gives a depth along
  its beam (larger is farther from the source) with :meth:`depth`, so the rest of the
  pipeline never needs to know which kind of camera it holds.

Two camera models:

``EOSView``
    Slot scanning: parallel vertically (the tube and detector move together), fan-shaped
    horizontally from a focal point on the image's centre column. Not a pinhole camera.
``PinholeView``
    A 3×4 projection matrix ``P``, ``[c*w, r*w, w]^T = P [X, Y, Z, 1]^T``, found by a
    Hartley-normalised DLT from marker correspondences (:func:`dlt`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.optimize import least_squares

__all__ = [
    "Camera",
    "project_in_front",
    "EOSView",
    "PinholeView",
    "posed_rational",
    "DLTResult",
    "dlt",
    "triangulate",
    "Triangulation",
]


def _points3(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got shape {p.shape}")
    return p


class Camera(Protocol):
    """What the pipeline needs of one view's camera."""

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points ``(n, 3)`` mm -> pixels ``(n, 2)`` ``[column, row]``."""

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Distance-like depth along the beam, ``(n,)``; larger is farther from the source."""

    def ray_direction(self, points: np.ndarray) -> np.ndarray:
        """Unit direction of the ray through each point, ``(n, 3)``, source to detector."""

    def ray_affine(self) -> tuple[np.ndarray, np.ndarray]:
        """``(M (3, 3), o (3,))``: the ray through point ``p`` runs along ``M p + o``
        (:meth:`ray_direction` normalised), for both camera models."""

    def rational(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)``, each ``(2, 4)``: pixel ``k`` of world point ``p`` is
        ``(A[k] · [p, 1]) / (B[k] · [p, 1])``. Both camera models are of this form, which
        lets the hot path fold a pose into the camera (:func:`posed_rational`)."""


@dataclass(frozen=True)
class EOSView:
    """One view of a slot-scanning (EOS) acquisition.

    Parameters
    ----------
    view : {"frontal", "lateral"}
        Frontal: beam along world +Y, column grows with +X. Lateral: tube on the -X
        side, beam along +X, column grows with +Y.
    source_to_detector_mm, source_to_isocenter_mm : float
        ``SDD`` and ``d`` of the contract.
    center_column : float
        Column of the horizontal focal point (pixels).
    height : int
        Number of image rows ``H``; world Z = 0 is the bottom row.
    spacing_mm : (float, float)
        ``[s_row, s_col]`` at the detector, mm per pixel.

    Notes
    -----
    frontal: ``column = c + SDD * X / (d + Y) / s_col``; lateral:
    ``column = c + SDD * Y / (d + X) / s_col``; both: ``row = (H - 1) - Z / s_row``.
    """

    view: str
    source_to_detector_mm: float
    source_to_isocenter_mm: float
    center_column: float
    height: int
    spacing_mm: tuple[float, float]

    def __post_init__(self):
        if self.view not in ("frontal", "lateral"):
            raise ValueError(f"view must be 'frontal' or 'lateral', got {self.view!r}")

    def _axes(self):
        # (index of the in-plane horizontal axis, index of the beam axis)
        return (0, 1) if self.view == "frontal" else (1, 0)

    def project(self, points) -> np.ndarray:
        p = _points3(points)
        h, b = self._axes()
        s_row, s_col = self.spacing_mm
        col = self.center_column + self.source_to_detector_mm * p[:, h] / (
            self.source_to_isocenter_mm + p[:, b]) / s_col
        row = (self.height - 1) - p[:, 2] / s_row
        return np.column_stack([col, row])

    def rational(self):
        h, b = self._axes()
        s_row, s_col = self.spacing_mm
        A = np.zeros((2, 4))
        B = np.zeros((2, 4))
        # column: (c0 (d + p_b) + SDD p_h / s_col) / (d + p_b)
        A[0, h] = self.source_to_detector_mm / s_col
        A[0, b] = self.center_column
        A[0, 3] = self.center_column * self.source_to_isocenter_mm
        B[0, b] = 1.0
        B[0, 3] = self.source_to_isocenter_mm
        # row: (height - 1) - z / s_row
        A[1, 2] = -1.0 / s_row
        A[1, 3] = self.height - 1
        B[1, 3] = 1.0
        return A, B

    def depth(self, points) -> np.ndarray:
        p = _points3(points)
        return self.source_to_isocenter_mm + p[:, self._axes()[1]]

    def ray_direction(self, points) -> np.ndarray:
        """Unit direction of the beam through each point, ``(n, 3)``: horizontal, from the
        vertical focal line toward the detector."""
        p = _points3(points)
        h, b = self._axes()
        v = np.zeros_like(p)
        v[:, h] = p[:, h]
        v[:, b] = self.source_to_isocenter_mm + p[:, b]
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    def ray_affine(self):
        h, b = self._axes()
        M = np.zeros((3, 3))
        M[h, h] = M[b, b] = 1.0
        o = np.zeros(3)
        o[b] = self.source_to_isocenter_mm
        return M, o


@dataclass(frozen=True)
class PinholeView:
    """A pinhole (DLT) camera: ``[c*w, r*w, w]^T = P [X, Y, Z, 1]^T``.

    ``P`` is 3×4, world mm to pixels, scaled so that ``w > 0`` in front of the source.
    """

    P: np.ndarray

    def __post_init__(self):
        P = np.asarray(self.P, dtype=np.float64)
        if P.shape != (3, 4):
            raise ValueError(f"P must be 3x4, got {P.shape}")
        object.__setattr__(self, "P", P)

    def project(self, points) -> np.ndarray:
        p = _points3(points)
        h = p @ self.P[:, :3].T + self.P[:, 3]
        return h[:, :2] / h[:, 2:3]

    def rational(self):
        return self.P[:2].copy(), np.vstack([self.P[2], self.P[2]])

    def depth(self, points) -> np.ndarray:
        p = _points3(points)
        return p @ self.P[2, :3] + self.P[2, 3]

    def ray_direction(self, points) -> np.ndarray:
        """Unit direction from the source through each point, ``(n, 3)``."""
        v = _points3(points) - self.center
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    def ray_affine(self):
        return np.eye(3), -self.center

    @property
    def center(self) -> np.ndarray:
        """The source (camera centre) in world mm: the null vector of ``P``."""
        return -np.linalg.solve(self.P[:, :3], self.P[:, 3])


def posed_rational(camera, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Camera.rational` of ``camera`` for points given in a frame at ``pose``
    (4×4, local → world): ``[p, 1]`` of the world point is ``pose @ [x, 1]``. A stack of
    poses ``(..., 4, 4)`` gives the stack of cameras."""
    A, B = _rational_of(camera)
    return A @ pose, B @ pose


def _rational_of(camera):
    """``camera.rational()``, kept (read-only) on the camera after the first call: the
    cameras are immutable, and the hot path asks for it at every evaluation."""
    cached = getattr(camera, "_rational_cache", None)
    if cached is None:
        A, B = camera.rational()
        A, B = np.array(A, dtype=np.float64), np.array(B, dtype=np.float64)
        A.setflags(write=False)
        B.setflags(write=False)
        cached = (A, B)
        try:
            object.__setattr__(camera, "_rational_cache", cached)
        except (AttributeError, TypeError):
            pass                     # a camera without an instance dict: no cache
    return cached


@dataclass(frozen=True)
class DLTResult:
    """A calibrated view: the camera, and how well it explains its markers.

    ``residuals_px`` is ``(n,)``, the reprojection distance of each marker in pixels, in
    the order of ``ids``.
    """

    camera: PinholeView
    ids: tuple[str, ...]
    residuals_px: np.ndarray

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_px ** 2)))


def _similarity_normaliser(x: np.ndarray) -> np.ndarray:
    """Hartley's normalising similarity: centroid to 0, RMS distance sqrt(dim)."""
    dim = x.shape[1]
    mean = x.mean(axis=0)
    rms = np.sqrt(((x - mean) ** 2).sum(axis=1).mean())
    if rms <= 0:
        raise ValueError("points are all identical")
    s = np.sqrt(dim) / rms
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * mean
    return T


def project_in_front(camera, points) -> np.ndarray:
    """``(n, 2)`` pixels of world points (mm) through ``camera``, NaN for a point on or
    behind its source plane (``depth <= 0``), which has no image."""
    p = _points3(points)
    out = np.full((len(p), 2), np.nan)
    front = camera.depth(p) > 0
    out[front] = camera.project(p[front])
    return out


def dlt(world, pixels, *, ids=None, min_points: int = 6, planarity_tol: float = 1e-3) -> DLTResult:
    """Direct linear transform with Hartley normalisation.

    Parameters
    ----------
    world : (n, 3) array
        Marker centres in world mm.
    pixels : (n, 2) array
        Their detections ``[column, row]``.
    ids : sequence of str, optional
        Marker names, kept in the result.
    min_points : int
        At least 6 correspondences are needed for the 11 degrees of freedom.
    planarity_tol : float
        The markers are coplanar (a degenerate DLT) when the smallest principal extent
        of their cloud is below ``planarity_tol`` times the largest.

    Returns
    -------
    DLTResult

    Raises
    ------
    ValueError
        Fewer than ``min_points`` markers, coplanar markers, or mismatched arrays.

    References
    ----------
    Hartley RI. In defense of the eight-point algorithm. IEEE TPAMI 1997;19:580-593.
    doi:10.1109/34.601246
    """
    X = np.asarray(world, dtype=np.float64)
    x = np.asarray(pixels, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or x.ndim != 2 or x.shape[1] != 2 or len(X) != len(x):
        raise ValueError(f"need (n, 3) world and (n, 2) pixel points, got {X.shape} and {x.shape}")
    if not (np.isfinite(X).all() and np.isfinite(x).all()):
        raise ValueError("marker coordinates must be finite")
    n = len(X)
    if n < min_points:
        raise ValueError(f"{n} markers; the DLT needs at least {min_points}")
    sv = np.linalg.svd(X - X.mean(0), compute_uv=False)
    if sv[-1] < planarity_tol * sv[0]:
        raise ValueError("the markers are coplanar; the DLT needs markers in more than one plane")
    T3 = _similarity_normaliser(X)
    T2 = _similarity_normaliser(x)
    Xn = np.c_[X, np.ones(n)] @ T3.T
    xn = np.c_[x, np.ones(n)] @ T2.T
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xn
    A[0::2, 8:12] = -xn[:, 0:1] * Xn
    A[1::2, 4:8] = Xn
    A[1::2, 8:12] = -xn[:, 1:2] * Xn
    Pn = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ Pn @ T3
    # Sign so that w > 0 for the markers (they are in front of the source).
    if np.median(np.c_[X, np.ones(n)] @ P[2]) < 0:
        P = -P
    sv3 = np.linalg.svd(P[:, :3], compute_uv=False)
    if not np.isfinite(P).all() or sv3[-1] <= 1e-9 * sv3[0]:
        raise ValueError("the markers do not determine a pinhole camera (its 3×3 part is singular: "
                         "markers and pixels matched wrongly, or the markers nearly on one line or plane)")
    P = P / np.linalg.norm(P[2, :3])
    cam = PinholeView(P)
    # A marker on or behind the source plane has no image: its residual is infinite.
    res = np.linalg.norm(project_in_front(cam, X) - x, axis=1)
    res[~np.isfinite(res)] = np.inf
    return DLTResult(cam, tuple(ids) if ids is not None else tuple(str(i) for i in range(n)), res)


@dataclass(frozen=True)
class Triangulation:
    """A point triangulated from two views.

    ``point`` is world mm; ``residual_mm`` the RMS over both views of the reprojection
    distance at the detector, in mm (``spacing_mm`` scaled).
    """

    point: np.ndarray
    residual_mm: float


def triangulate(cameras, pixels, spacing_mm=(1.0, 1.0), *, x0=None) -> Triangulation:
    """Least-squares intersection of the rays through one pixel in each view.

    Minimises the reprojection error in mm at the detector through the views' own
    camera models (so it works for the EOS model as well as for pinholes).

    Parameters
    ----------
    cameras : sequence of Camera
        Two or more views.
    pixels : (n_views, 2) array
        ``[column, row]`` in each view.
    spacing_mm : (float, float)
        ``[s_row, s_col]`` to express residuals in mm.
    x0 : (3,) array, optional
        Starting point; default the world origin moved along the first view's beam.
    """
    uv = np.asarray(pixels, dtype=np.float64)
    if uv.shape != (len(cameras), 2) or not np.isfinite(uv).all():
        raise ValueError(f"pixels must be finite, one [column, row] per view; got {uv.tolist()}")
    mm = np.array([spacing_mm[1], spacing_mm[0]], dtype=np.float64)

    def resid(X):
        return np.concatenate([(c.project(X[None])[0] - p) * mm for c, p in zip(cameras, uv)])

    start = np.zeros(3) if x0 is None else np.asarray(x0, dtype=np.float64)
    sol = least_squares(resid, start, method="lm", xtol=1e-12, ftol=1e-12)
    r = resid(sol.x).reshape(len(cameras), 2)
    return Triangulation(sol.x, float(np.sqrt((r ** 2).sum(axis=1).mean())))
