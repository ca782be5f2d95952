"""The simulated operator: picks on the radiographs, with noise.

* Contour points: about ``n_points`` per view per vertebra on the outer boundary of the
  projection of the **true** surface at its true standing pose (from
  :func:`spinereport.silhouette.outer_segments`), spread along the outline by
  farthest-point sampling, then moved by isotropic Gaussian noise in the image plane
  whose RMS displacement is ``noise_mm`` (mm at the detector; SD ``noise_mm / sqrt(2)``
  along each image axis, so the error across the edge has SD ``noise_mm / sqrt(2)``).
* Body centres: the projection of the true body centroid, with Gaussian noise of SD
  ``noise_mm`` per image axis (mm at the detector).
* Marker detections: the projection of each ball centre, with Gaussian noise of SD
  ``noise_px`` per image axis (pixels).

All pixel coordinates are ``[column, row]``.
"""
from __future__ import annotations

import numpy as np

from ..models import mesh_edges
from ..silhouette import outer_segments

__all__ = ["outline_points", "pick_contour", "pick_centre", "detect_markers"]


def outline_points(uv, faces, *, edges=None, step_px: float = 0.5) -> np.ndarray:
    """Dense points along the outer outline of a projected closed mesh.

    Parameters
    ----------
    uv : (n, 2) array
        Projected vertices, pixels.
    faces : (m, 3) int array
    edges : (edges, edge_faces), optional
        From :func:`spinereport.models.mesh_edges` (computed when not given).
    step_px : float
        Spacing of the points along the outline, pixels.

    Returns
    -------
    (k, 2) float64
    """
    if edges is None:
        edges = mesh_edges(faces)
    seg = outer_segments(np.asarray(uv, float), faces, edges[0], edges[1])
    if len(seg) == 0:
        return np.zeros((0, 2))
    a, b = seg[:, 0], seg[:, 1]
    L = np.linalg.norm(b - a, axis=1)
    n = np.maximum(1, np.ceil(L / step_px).astype(int))
    idx = np.repeat(np.arange(len(seg)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 0.5) / np.repeat(n, n)
    return a[idx] + (b - a)[idx] * frac[:, None]


def pick_contour(uv, faces, spacing_mm, *, rng, n_points: int = 20, noise_mm: float = 0.5,
                 edges=None) -> np.ndarray:
    """About ``n_points`` noisy picks around the outline of a projected true surface.

    Parameters
    ----------
    uv : (n, 2) array
        Projected vertices of the true surface at its true pose, pixels.
    faces : (m, 3) int array
    spacing_mm : (float, float)
        ``[s_row, s_col]``.
    rng : numpy.random.Generator
    n_points : int
    noise_mm : float
        RMS displacement of the isotropic 2-D pick noise, mm at the detector (SD
        ``noise_mm / sqrt(2)`` per image axis).

    Returns
    -------
    (n_points, 2) float64 pixels
    """
    if n_points < 1:
        raise ValueError("n_points must be at least 1")
    dense = outline_points(uv, faces, edges=edges)
    if len(dense) < n_points:
        raise ValueError("the outline is too short to pick on")
    # farthest-point sampling from a random start: evenly spread picks
    chosen = [int(rng.integers(len(dense)))]
    d = np.linalg.norm(dense - dense[chosen[0]], axis=1)
    for _ in range(n_points - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(dense - dense[k], axis=1))
    pts = dense[chosen]
    scale = np.array([spacing_mm[1], spacing_mm[0]], float)
    return pts + rng.normal(0.0, noise_mm / np.sqrt(2.0), pts.shape) / scale


def pick_centre(camera, centre_world, spacing_mm, *, rng, noise_mm: float = 2.0) -> np.ndarray:
    """A body centre picked by eye: the projected true centroid plus noise, pixels."""
    uv = camera.project(np.asarray(centre_world, float)[None])[0]
    scale = np.array([spacing_mm[1], spacing_mm[0]], float)
    return uv + rng.normal(0.0, noise_mm, 2) / scale


def detect_markers(camera, markers: dict, *, rng, noise_px: float = 0.3) -> dict:
    """Detections ``{id: [column, row]}`` of the ball centres, with noise (pixels)."""
    ids = list(markers)
    X = np.array([markers[i] for i in ids], float)
    uv = camera.project(X) + rng.normal(0.0, noise_px, (len(ids), 2))
    return {i: [float(a), float(b)] for i, (a, b) in zip(ids, uv)}
