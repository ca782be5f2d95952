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
   a piece is outer when the point just beyond it (away from its two faces) is not
   covered by the shadow — counted exactly, from the silhouette edges a ray from there
   crosses, so of several lines closer together than any raster resolves only the
   outermost counts — and the raster's outside is reached stepping outward from it
   (a notch opens to the border; a hole does not).

The result is a set of exact 2D segments, so distances to it are sub-pixel; the raster
only decides, per piece of ``PIECE_PX / up`` pixel, which segments count.
:func:`outline_distances` gives D_mean's distances without classifying the whole outline:
only the pieces that could be nearest to a picked point are judged.

The loops are compiled (:mod:`spinereport._kernels`, numba); OpenCV flood-fills.

Distances (:func:`d_mean_view`) are point-to-segment, in mm at the detector (column
differences × ``s_col``, row differences × ``s_row``).
"""
from __future__ import annotations

import cv2
import numpy as np

from . import _kernels as K

__all__ = ["silhouette_edges", "outer_segments", "outline_distances", "outline_nearest", "projected_outline_distances",
           "outline_signed_distances", "point_segment_distances", "d_mean_view"]

#: Length of the pieces classified, raster pixels.
PIECE_PX = 2.0
#: Outward probe distances, raster pixels.
PROBE_STEPS = np.array([1.5, 2.5, 3.5])
#: Border of the rasters around the silhouette, raster pixels.
MARGIN_PX = 3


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


def outer_segments(uv, faces, edges, edge_faces, *, up: int = 4, margin_px: int = MARGIN_PX,
                   connect_up: int | None = None) -> np.ndarray:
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
    connect_up : int, optional
        Resolution of the flood-filled raster, which only tells a notch (open to the
        outside) from a hole; ``up`` when not given.

    Returns
    -------
    (s, 2, 2) float64
        Parts of silhouette edges on the outline, pixels ``[column, row]``, resolved to
        ``PIECE_PX / up`` pixel along each edge; empty when nothing projects.
    """
    prep = _prepare(uv, faces, edges, edge_faces, up, margin_px, connect_up)
    if prep is None:
        return np.zeros((0, 2, 2))
    seg, q, qt, lo, img, ratio, _ = prep
    return K.outer_pieces(seg, q, qt, PIECE_PX, img, PROBE_STEPS, ratio, float(margin_px))


def _prepare(uv, faces, edges, edge_faces, up, margin_px, connect_up, holes=True):
    """Silhouette segments in pixels and in raster coordinates, and the flood-filled
    raster of the lines at ``connect_up`` per pixel (an empty one without ``holes``)."""
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    seg, third, eid = K.silhouette_segments(uv, faces, edges, edge_faces)
    if len(seg) == 0:
        return None
    lo, hi = K.bounds(seg)
    q, qt = K.to_raster(seg, third, lo, float(up), float(margin_px))   # raster coordinates
    cu = up if connect_up is None else connect_up
    if not holes:
        return seg, q, qt, lo, _NO_RASTER, 1.0, eid
    qc = q if cu == up else K.to_raster(seg, third, lo, float(cu), float(margin_px))[0]
    w = int(np.ceil((hi[0] - lo[0]) * cu)) + 2 * margin_px + 1
    h = int(np.ceil((hi[1] - lo[1]) * cu)) + 2 * margin_px + 1
    if w * h > 60_000_000:
        raise ValueError(f"projected model spans {w // cu}x{h // cu} pixels; is the pose sensible?")
    img = np.zeros((h, w), np.uint8)
    K.draw_segments(img, qc)
    # Outside = what the border reaches without crossing a silhouette line.
    cv2.floodFill(img, None, (0, 0), 128, flags=4)
    return seg, q, qt, lo, img, cu / up, eid


_NO_RASTER = np.zeros((0, 0), np.uint8)


def outline_distances(uv, faces, edges, edge_faces, points, scale=(1.0, 1.0), *, up: int = 4,
                      margin_px: int = MARGIN_PX, connect_up: int | None = None, holes: bool = True) -> np.ndarray:
    """Distance from each picked point to the nearest point of the outer outline.

    The same value as ``point_segment_distances(points, outer_segments(...), scale)``
    without classifying the whole outline: the segments near each point are walked
    nearest first and only pieces that could beat the best found are classified. The hot
    path of D_mean.

    Parameters
    ----------
    uv : (n, 2) array
        Projected vertices, pixels ``[column, row]``.
    faces, edges, edge_faces, up, margin_px, connect_up
        As :func:`outer_segments`.
    points : (p, 2) array
        Picked points, pixels ``[column, row]``.
    scale : (float, float)
        ``(s_col, s_row)``, mm per pixel.
    holes : bool
        With False, no raster is drawn and every uncovered piece counts, the rims of
        holes in the shadow too: an approximation for searches (a vertebra's projection
        has holes in about one view in six; the difference is up to 0.03 mm).

    Returns
    -------
    (p,) float64, mm; ``inf`` when nothing projects.
    """
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    prep = _prepare(uv, faces, edges, edge_faces, up, margin_px, connect_up, holes)
    if prep is None:
        return np.full(len(P), np.inf)
    seg, q, qt, lo, img, ratio, _ = prep
    return K.outer_distances(q, qt, (P - lo) * up + margin_px, float(scale[0]) / up, float(scale[1]) / up,
                             PIECE_PX, img, PROBE_STEPS, ratio, float(margin_px))[0]


def projected_outline_distances(V, A, B, faces, edges, edge_faces, points, scale=(1.0, 1.0), *,
                                up: int = 4, margin_px: int = MARGIN_PX) -> np.ndarray:
    """``outline_distances(uv, ..., holes=False)`` for ``uv`` the projection of the
    vertices ``V (n, 3)`` by the rational camera ``(A, B)`` (each ``(2, 4)``: pixel ``k`` is
    ``A[k]·[v, 1] / B[k]·[v, 1]``, see :meth:`spinereport.geometry.Camera.rational`), in
    one compiled call. The search stages' evaluation; mm, ``inf`` when nothing projects."""
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    return K.projected_distances(V, A, B, faces, edges, edge_faces, P, float(scale[0]), float(scale[1]),
                                 float(up), float(margin_px), PIECE_PX, PROBE_STEPS)


def outline_nearest(uv, faces, edges, edge_faces, points, scale=(1.0, 1.0), *, up: int = 4,
                    margin_px: int = MARGIN_PX, connect_up: int | None = None, holes: bool = True):
    """:func:`outline_distances`, and where each nearest point is: ``(d (p,) mm,
    vertices (p, 2) int, t (p,))`` — the nearest outline point of point ``i`` lies on the
    edge between vertices ``vertices[i]``, at ``t[i]`` from the first (``-1`` and 0 when
    nothing projects). What a derivative of D_mean with respect to the pose needs."""
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    prep = _prepare(uv, faces, edges, edge_faces, up, margin_px, connect_up, holes)
    if prep is None:
        return np.full(len(P), np.inf), np.full((len(P), 2), -1), np.zeros(len(P))
    seg, q, qt, lo, img, ratio, eid = prep
    d, near, t = K.outer_distances(q, qt, (P - lo) * up + margin_px, float(scale[0]) / up, float(scale[1]) / up,
                                   PIECE_PX, img, PROBE_STEPS, ratio, float(margin_px))
    vert = np.where(near[:, None] >= 0, edges[eid[np.maximum(near, 0)]], -1)
    return d, vert, t


def outline_signed_distances(uv, faces, edges, edge_faces, points, scale=(1.0, 1.0), *, up: int = 4,
                             margin_px: int = MARGIN_PX, holes: bool = True) -> np.ndarray:
    """:func:`outline_distances` with a sign: positive where the point lies outside the
    shadow, beyond its nearest outline piece, negative where inside it.

    The side is read from the nearest silhouette edge: both of its faces fold to the
    shadow's side, so a point on the side of their third vertex is inside. mm, ``nan``
    when nothing projects.
    """
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    prep = _prepare(uv, faces, edges, edge_faces, up, margin_px, None, holes)
    if prep is None:
        return np.full(len(P), np.nan)
    seg, q, qt, lo, img, ratio, _ = prep
    pr = (P - lo) * up + margin_px
    d, near, _t = K.outer_distances(q, qt, pr, float(scale[0]) / up, float(scale[1]) / up,
                                    PIECE_PX, img, PROBE_STEPS, ratio, float(margin_px))
    k = np.maximum(near, 0)
    a, e = q[k, 0], q[k, 1] - q[k, 0]
    third = (e[:, 0] * (qt[k, 1] - a[:, 1]) - e[:, 1] * (qt[k, 0] - a[:, 0]))
    here = (e[:, 0] * (pr[:, 1] - a[:, 1]) - e[:, 1] * (pr[:, 0] - a[:, 0]))
    out = np.where(here * third > 0, -d, d)
    return np.where(near >= 0, out, np.nan)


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
