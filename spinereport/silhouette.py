"""Outer outlines of projected meshes and the paper's D_mean (equation 1). The hot path.

The outer boundary of the union of a closed mesh's projected triangles is made of
pieces of its *silhouette edges*: the edges whose two triangles project with opposite
orientation (one front-, one back-facing). This holds for any smooth projection,
pinhole or EOS, because orientation is read from the signed area of each projected
triangle. :func:`outer_segments` therefore

1. projects nothing itself: it takes pixel coordinates ``uv`` of the vertices;
2. finds the silhouette edges from the signed areas and the edge → face table
   (computed once per mesh, :func:`spinereport.models.mesh_edges`);
3. separates the *outer* parts from those inside the shadow. A small raster of the
   vertebra's own region only (never the whole radiograph) holds the silhouette edges
   drawn as lines at ``up`` times the detector resolution, and the outside flood-filled
   from the region's border. Each edge is cut into pieces of at most ``PIECE_PX`` raster pixels;
   a piece is outer when, stepping outward from it (away from its two faces), the
   outside is reached and no other silhouette edge is crossed on the way — the crossing
   is tested exactly, so of several lines closer together than the raster resolves
   only the outermost counts.

The result is a set of exact 2D segments, so distances to it are sub-pixel; the raster
only decides, per piece of ``PIECE_PX / up`` pixel, which segments count.

The loops are compiled (:mod:`spinereport._kernels`, numba); OpenCV flood-fills.

Distances (:func:`d_mean_view`) are point-to-segment, in mm at the detector (column
differences × ``s_col``, row differences × ``s_row``).
"""
from __future__ import annotations

import cv2
import numpy as np

from . import _kernels as K

__all__ = ["silhouette_edges", "outer_segments", "point_segment_distances", "d_mean_view"]

#: Length of the pieces classified, raster pixels.
PIECE_PX = 2.0
#: Outward probe distances, raster pixels; the last is also the length of the exact
#: "is anything in the way" ray.
PROBE_STEPS = np.array([1.5, 2.5, 3.5])


def silhouette_edges(uv: np.ndarray, faces: np.ndarray, edges: np.ndarray,
                     edge_faces: np.ndarray) -> np.ndarray:
    """Silhouette edges' end points, ``(s, 2, 2)`` pixels (see the module docstring).

    Parameters
    ----------
    uv : (n, 2) float64
        Projected vertices, pixels ``[column, row]``.
    faces : (m, 3) int
    edges, edge_faces : (k, 2) int
        From :func:`spinereport.models.mesh_edges`.
    """
    return K.silhouette_segments(np.ascontiguousarray(uv, dtype=np.float64), faces, edges, edge_faces)[0]


def outer_segments(uv, faces, edges, edge_faces, *, up: int = 4, margin_px: int = 3) -> np.ndarray:
    """Segments of the outer boundary of the union of the projected triangles.

    Parameters
    ----------
    uv : (n, 2) array
        Projected vertices, pixels ``[column, row]``.
    faces : (m, 3) int
    edges, edge_faces : (k, 2) int
        Edge table of the (closed) mesh.
    up : int
        Raster resolution of the outer/inner classification, per detector pixel.
    margin_px : int
        Border of the raster around the silhouette, raster pixels.

    Returns
    -------
    (s, 2, 2) float64
        Parts of silhouette edges on the outline, pixels ``[column, row]``, resolved to
        ``PIECE_PX / up`` pixel along each edge; empty when nothing projects.
    """
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    seg, third = K.silhouette_segments(uv, faces, edges, edge_faces)
    if len(seg) == 0:
        return np.zeros((0, 2, 2))
    lo, hi = K.bounds(seg)
    q = (seg - lo) * up + margin_px                          # raster coordinates
    size = np.ceil((hi - lo) * up).astype(int) + 2 * margin_px + 1
    w, h = int(size[0]), int(size[1])
    if w * h > 60_000_000:
        raise ValueError(f"projected model spans {w // up}x{h // up} pixels; is the pose sensible?")
    img = np.zeros((h, w), np.uint8)
    K.draw_segments(img, q)
    # Outside = what the border reaches without crossing a silhouette line.
    cv2.floodFill(img, None, (0, 0), 128, flags=4)
    outside = img == 128
    # A long edge can be outer over part of its length only (where another part of the
    # shadow crosses it), so pieces of at most PIECE_PX raster pixels are classified. A piece is
    # outer when the outside lies just beyond it on its outward side and nothing is in the
    # way: near-coincident silhouette lines stack up along flat end plates, closer than
    # the raster resolves, and the exact crossing test tells the outermost one.
    return K.classify_pieces(seg, third, q, (third - lo) * up + margin_px, outside, PIECE_PX, PROBE_STEPS)


def point_segment_distances(points, segments, scale=(1.0, 1.0)) -> np.ndarray:
    """Distance from each point to its nearest segment.

    Parameters
    ----------
    points : (p, 2) array
        Pixels ``[column, row]``.
    segments : (s, 2, 2) array
        Pixels ``[column, row]``.
    scale : (float, float)
        ``(s_col, s_row)``: mm per pixel along columns and rows; the distance is measured
        after scaling.

    Returns
    -------
    (p,) float64, in the scaled units (mm); ``inf`` when there are no segments.
    """
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    S = np.ascontiguousarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    return K.min_distances(P, S, float(scale[0]), float(scale[1]))


def d_mean_view(points, segments, spacing_mm) -> float:
    """One view's term of equation 1: the mean over the picked ``points`` of the distance
    to the nearest point of the outer outline, mm at the detector.

    ``spacing_mm`` is ``(s_row, s_col)`` as everywhere else.
    """
    return float(point_segment_distances(points, segments, (spacing_mm[1], spacing_mm[0])).mean())
