"""Outer outlines of projected meshes and the paper's D_mean (equation 1). The hot path.

The outer boundary of the union of a closed mesh's projected triangles is made of
pieces of its *silhouette edges*: the edges whose two triangles project with opposite
orientation (one front-, one back-facing). This holds for any smooth projection,
pinhole or EOS, because orientation is read from the signed area of each projected
triangle. :func:`outer_segments` therefore

1. projects nothing itself: it takes pixel coordinates ``uv`` of the vertices;
2. finds the silhouette edges from the signed areas and the edge → face table
   (computed once per mesh, :func:`spinereport.models.mesh_edges`);
3. separates the *outer* ones from those inside the shadow with a small raster of the
   vertebra's own region only (never the whole radiograph): the silhouette edges are
   drawn as lines at ``up`` times the detector resolution, the outside flood-filled
   from the region's border, and an edge is outer when the outside touches it.

The result is a set of exact 2D segments, so distances to it are sub-pixel: the raster
only decides which segments count, to within ``1/up`` pixel.

Distances (:func:`d_mean_view`) are point-to-segment, in mm at the detector (column
differences × ``s_col``, row differences × ``s_row``).
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["silhouette_edges", "outer_segments", "point_segment_distances", "d_mean_view"]


def silhouette_edges(uv: np.ndarray, faces: np.ndarray, edges: np.ndarray,
                     edge_faces: np.ndarray) -> np.ndarray:
    """Indices of the edges whose two faces project with opposite orientation.

    Parameters
    ----------
    uv : (n, 2) float64
        Projected vertices, pixels ``[column, row]``.
    faces : (m, 3) int
    edges, edge_faces : (k, 2) int
        From :func:`spinereport.models.mesh_edges`.
    """
    a = uv[faces[:, 0]]
    ab = uv[faces[:, 1]] - a
    ac = uv[faces[:, 2]] - a
    front = (ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]) > 0
    return np.flatnonzero(front[edge_faces[:, 0]] != front[edge_faces[:, 1]])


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
        Segment end points, pixels ``[column, row]``; empty when nothing projects.
    """
    uv = np.asarray(uv, dtype=np.float64)
    sil = silhouette_edges(uv, faces, edges, edge_faces)
    if len(sil) == 0:
        return np.zeros((0, 2, 2))
    e = edges[sil]
    seg = uv[e]                                             # (s, 2, 2)
    # The side of each silhouette edge its two faces lie on (they fold over each other
    # in projection): away from it is "outward".
    f0 = faces[edge_faces[sil, 0]]
    third = uv[f0.sum(axis=1) - e[:, 0] - e[:, 1]]
    lo = seg.reshape(-1, 2).min(axis=0)
    q = (seg - lo) * up + margin_px                          # raster coordinates
    size = np.ceil(q.reshape(-1, 2).max(axis=0)).astype(int) + margin_px + 1
    w, h = int(size[0]), int(size[1])
    if w * h > 60_000_000:
        raise ValueError(f"projected model spans {w // up}x{h // up} pixels; is the pose sensible?")
    # Lines through the rounded end points; probes are rounded the same way below.
    qi = np.round(q).astype(np.int32)
    img = np.zeros((h, w), np.uint8)
    cv2.polylines(img, list(qi), False, 255, 1, cv2.LINE_8)
    # Outside = what the border reaches without crossing a silhouette line.
    cv2.floodFill(img, np.zeros((h + 2, w + 2), np.uint8), (0, 0), 128, flags=4)
    outside = img == 128
    near = cv2.dilate(outside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # A long edge can be outer over part of its length only (where another part of the
    # shadow crosses it), so classify pieces of at most one raster pixel. A piece is outer
    # when the outside touches its middle, or lies just beyond it on its outward side
    # (several near-coincident silhouette lines can stack up along flat end plates).
    pieces, qm, idx = _split(seg, q, max_len=1.0)
    d = q[:, 1] - q[:, 0]
    nrm = np.column_stack([-d[:, 1], d[:, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    toward = ((third - lo) * up + margin_px - q[:, 0])
    nrm *= -np.sign((nrm * toward).sum(axis=1, keepdims=True))
    nrm = nrm[idx]
    keep = _lookup(near, qm, w, h)
    for step in (1.5, 2.5):
        keep |= _lookup(outside, qm + step * nrm, w, h)
    return pieces[keep]


def _lookup(mask, pts, w, h):
    c = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, w - 1)
    r = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, h - 1)
    return mask[r, c]


def _split(seg: np.ndarray, q: np.ndarray, *, max_len: float):
    """Cut segments into equal pieces no longer than ``max_len`` in raster units.

    Returns the pieces (pixels, ``(p, 2, 2)``), their middles in raster units ``(p, 2)``
    and the index of the segment each piece comes from ``(p,)``.
    """
    L = np.sqrt(((q[:, 1] - q[:, 0]) ** 2).sum(axis=1))
    n = np.maximum(1, np.ceil(L / max_len).astype(np.int64))
    idx = np.repeat(np.arange(len(seg)), n)
    start = np.cumsum(n) - n
    k = np.arange(len(idx)) - np.repeat(start, n)
    t0 = (k / n[idx])[:, None]
    t1 = ((k + 1) / n[idx])[:, None]
    a, d = seg[idx, 0], seg[idx, 1] - seg[idx, 0]
    pieces = np.stack([a + t0 * d, a + t1 * d], axis=1)
    qa, qd = q[idx, 0], q[idx, 1] - q[idx, 0]
    return pieces, qa + 0.5 * (t0 + t1) * qd, idx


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
    P = np.asarray(points, dtype=np.float64) * scale
    if len(segments) == 0:
        return np.full(len(P), np.inf)
    S = np.asarray(segments, dtype=np.float64) * scale
    a = S[:, 0]
    d = S[:, 1] - a
    dd = (d ** 2).sum(axis=1)
    dd[dd == 0] = 1.0
    # (p, s) projections of each point on each segment
    ap = P[:, None, :] - a[None]
    t = np.clip((ap * d[None]).sum(axis=2) / dd[None], 0.0, 1.0)
    diff = ap - t[..., None] * d[None]
    return np.sqrt((diff ** 2).sum(axis=2).min(axis=1))


def d_mean_view(points, segments, spacing_mm) -> float:
    """One view's term of equation 1: the mean over the picked ``points`` of the distance
    to the nearest point of the outer outline, mm at the detector.

    ``spacing_mm`` is ``(s_row, s_col)`` as everywhere else.
    """
    return float(point_segment_distances(points, segments, (spacing_mm[1], spacing_mm[0])).mean())
