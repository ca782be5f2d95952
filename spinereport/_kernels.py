"""Compiled loops of the silhouette hot path (numba, no Python objects inside).

Each kernel is the loop form of a step that :mod:`spinereport.silhouette` documents;
they share its conventions: pixels ``[column, row]``, raster coordinates
``(pixel - lo) * up + margin``.
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["silhouette_segments", "bounds", "draw_segments", "classify_pieces", "min_distances"]


@njit(cache=True, nogil=True)
def silhouette_segments(uv, faces, edges, edge_faces):
    """Silhouette edges of a projected closed mesh.

    Returns ``seg (s, 2, 2)`` end points (pixels) and ``third (s, 2)``: the projected third
    vertex of the first face beside each edge (both faces fold to that side).
    """
    m = faces.shape[0]
    front = np.empty(m, np.bool_)
    for f in range(m):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        abx = uv[b, 0] - uv[a, 0]
        aby = uv[b, 1] - uv[a, 1]
        acx = uv[c, 0] - uv[a, 0]
        acy = uv[c, 1] - uv[a, 1]
        front[f] = abx * acy - aby * acx > 0.0
    k = edges.shape[0]
    count = 0
    for e in range(k):
        if front[edge_faces[e, 0]] != front[edge_faces[e, 1]]:
            count += 1
    seg = np.empty((count, 2, 2))
    third = np.empty((count, 2))
    j = 0
    for e in range(k):
        f0 = edge_faces[e, 0]
        if front[f0] != front[edge_faces[e, 1]]:
            i0, i1 = edges[e, 0], edges[e, 1]
            seg[j, 0, 0] = uv[i0, 0]
            seg[j, 0, 1] = uv[i0, 1]
            seg[j, 1, 0] = uv[i1, 0]
            seg[j, 1, 1] = uv[i1, 1]
            t = faces[f0, 0] + faces[f0, 1] + faces[f0, 2] - i0 - i1
            third[j, 0] = uv[t, 0]
            third[j, 1] = uv[t, 1]
            j += 1
    return seg, third


@njit(cache=True, nogil=True)
def bounds(seg):
    """``(lo (2,), hi (2,))``: the smallest and largest column and row of ``seg``."""
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    for s in range(seg.shape[0]):
        for e in range(2):
            for c in range(2):
                v = seg[s, e, c]
                if v < lo[c]:
                    lo[c] = v
                if v > hi[c]:
                    hi[c] = v
    return lo, hi


@njit(cache=True, nogil=True)
def draw_segments(img, q):
    """Draw 8-connected lines (value 255) between the rounded end points of ``q (s, 2, 2)``
    (raster coordinates) into ``img (h, w) uint8``."""
    h, w = img.shape
    for s in range(q.shape[0]):
        x0 = int(np.floor(q[s, 0, 0] + 0.5))
        y0 = int(np.floor(q[s, 0, 1] + 0.5))
        x1 = int(np.floor(q[s, 1, 0] + 0.5))
        y1 = int(np.floor(q[s, 1, 1] + 0.5))
        dx = abs(x1 - x0)
        dy = -abs(y1 - y0)
        sx = 1 if x0 < x1 else -1
        sy = 1 if y0 < y1 else -1
        err = dx + dy
        while True:
            if 0 <= x0 < w and 0 <= y0 < h:
                img[y0, x0] = 255
            if x0 == x1 and y0 == y1:
                break
            e2 = 2 * err
            if e2 >= dy:
                err += dy
                x0 += sx
            if e2 <= dx:
                err += dx
                y0 += sy


@njit(cache=True, nogil=True)
def _at(mask, x, y):
    h, w = mask.shape
    c = min(max(int(np.floor(x + 0.5)), 0), w - 1)
    r = min(max(int(np.floor(y + 0.5)), 0), h - 1)
    return mask[r, c]


@njit(cache=True, nogil=True)
def _grid(q, cell):
    """Bucket the segments ``q (s, 2, 2)`` (raster coordinates) by the grid cells their
    bounding boxes touch: CSR ``(start, items)`` over ``gw * gh`` cells."""
    s_n = q.shape[0]
    gw = int(np.ceil((max(q[:, :, 0].max(), 1.0) + 1) / cell))
    gh = int(np.ceil((max(q[:, :, 1].max(), 1.0) + 1) / cell))
    counts = np.zeros(gw * gh + 1, np.int64)
    for s in range(s_n):
        x0, x1, y0, y1 = _cells(q, s, cell, gw, gh)
        for gy in range(y0, y1 + 1):
            for gx in range(x0, x1 + 1):
                counts[gy * gw + gx + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for s in range(s_n):
        x0, x1, y0, y1 = _cells(q, s, cell, gw, gh)
        for gy in range(y0, y1 + 1):
            for gx in range(x0, x1 + 1):
                c = gy * gw + gx
                items[fill[c]] = s
                fill[c] += 1
    return start, items, gw, gh


@njit(cache=True, nogil=True)
def _cells(q, s, cell, gw, gh):
    """Grid cell range ``(x0, x1, y0, y1)`` of segment ``s``'s bounding box (raster
    coordinates are non-negative, so truncation is the floor)."""
    inv = 1.0 / cell
    x0 = max(int(min(q[s, 0, 0], q[s, 1, 0]) * inv), 0)
    x1 = min(int(max(q[s, 0, 0], q[s, 1, 0]) * inv), gw - 1)
    y0 = max(int(min(q[s, 0, 1], q[s, 1, 1]) * inv), 0)
    y1 = min(int(max(q[s, 0, 1], q[s, 1, 1]) * inv), gh - 1)
    return x0, x1, y0, y1


@njit(cache=True, nogil=True)
def _blocked(ax, ay, bx, by, own, q, nrm, start, items, gw, gh, cell):
    """Does the ray ``a -> b`` cross a silhouette segment other than ``own`` from the side
    of that segment's faces (leaving it along its outward normal ``nrm``)? Crossing a
    line from its outer side (the far wall of a notch) does not count."""
    inv = 1.0 / cell
    x0 = max(int(max(min(ax, bx), 0.0) * inv), 0)
    x1 = min(int(max(max(ax, bx), 0.0) * inv), gw - 1)
    y0 = max(int(max(min(ay, by), 0.0) * inv), 0)
    y1 = min(int(max(max(ay, by), 0.0) * inv), gh - 1)
    rx, ry = bx - ax, by - ay
    for gy in range(y0, y1 + 1):
        for gx in range(x0, x1 + 1):
            c = gy * gw + gx
            for k in range(start[c], start[c + 1]):
                s = items[k]
                if s == own:
                    continue
                cx, cy = q[s, 0, 0], q[s, 0, 1]
                dx, dy = q[s, 1, 0] - cx, q[s, 1, 1] - cy
                den = rx * dy - ry * dx
                if den == 0.0:
                    continue
                t = ((cx - ax) * dy - (cy - ay) * dx) / den
                u = ((cx - ax) * ry - (cy - ay) * rx) / den
                if 1e-9 < t <= 1.0 and 0.0 <= u <= 1.0 and rx * nrm[s, 0] + ry * nrm[s, 1] > 0.0:
                    return True
    return False


@njit(cache=True, nogil=True)
def classify_pieces(seg, third, q, qthird, outside, max_len, steps):
    """Outer parts of the silhouette segments (see :func:`spinereport.silhouette.outer_segments`).

    Each segment is cut into equal pieces no longer than ``max_len`` raster pixels. A piece
    is outer when a short ray from its middle along the segment's outward normal (away
    from its faces' third vertex) reaches the flood-filled ``outside`` at one of the
    distances ``steps`` (raster pixels) and crosses, exactly, no other silhouette segment
    from that segment's inner side. Returns the kept parts, pixels ``(p, 2, 2)``: runs of consecutive kept pieces
    of a segment joined into one.
    """
    n_seg = seg.shape[0]
    reach = steps[-1]
    cell = max(8.0, reach)
    start, items, gw, gh = _grid(q, cell)
    nrm = np.zeros((n_seg, 2))
    for s in range(n_seg):
        dx = q[s, 1, 0] - q[s, 0, 0]
        dy = q[s, 1, 1] - q[s, 0, 1]
        L = np.sqrt(dx * dx + dy * dy)
        if L > 0:
            nx, ny = -dy / L, dx / L
            if nx * (qthird[s, 0] - q[s, 0, 0]) + ny * (qthird[s, 1] - q[s, 0, 1]) > 0:
                nx, ny = -nx, -ny
            nrm[s, 0], nrm[s, 1] = nx, ny
    total = 0
    counts = np.empty(n_seg, np.int64)
    for s in range(n_seg):
        dx = q[s, 1, 0] - q[s, 0, 0]
        dy = q[s, 1, 1] - q[s, 0, 1]
        L = np.sqrt(dx * dx + dy * dy)
        n = max(1, int(np.ceil(L / max_len)))
        counts[s] = n
        total += n
    out = np.empty((total, 2, 2))
    j = 0
    for s in range(n_seg):
        dx = q[s, 1, 0] - q[s, 0, 0]
        dy = q[s, 1, 1] - q[s, 0, 1]
        L = np.sqrt(dx * dx + dy * dy)
        nx, ny = nrm[s, 0], nrm[s, 1]
        n = counts[s]
        run = -1                       # first piece of the current run of kept pieces
        for k in range(n + 1):
            keep = False
            if k < n and L > 0:
                tm = (k + 0.5) / n
                mx = q[s, 0, 0] + tm * dx
                my = q[s, 0, 1] + tm * dy
                for st in steps:
                    if _at(outside, mx + st * nx, my + st * ny):
                        keep = True
                        break
                if keep:
                    keep = not _blocked(mx, my, mx + reach * nx, my + reach * ny, s, q, nrm, start,
                                        items, gw, gh, cell)
            if keep and run < 0:
                run = k
            elif not keep and run >= 0:
                # consecutive kept pieces of one segment are emitted as one piece
                t0 = run / n
                t1 = k / n
                for c in range(2):
                    d = seg[s, 1, c] - seg[s, 0, c]
                    out[j, 0, c] = seg[s, 0, c] + t0 * d
                    out[j, 1, c] = seg[s, 0, c] + t1 * d
                j += 1
                run = -1
    return out[:j]


@njit(cache=True, nogil=True)
def min_distances(points, segments, sx, sy):
    """Distance from each point to its nearest segment after scaling columns by ``sx``
    and rows by ``sy``; ``inf`` when there are no segments."""
    p = points.shape[0]
    out = np.full(p, np.inf)
    for i in range(p):
        px = points[i, 0] * sx
        py = points[i, 1] * sy
        best = np.inf
        for s in range(segments.shape[0]):
            ax = segments[s, 0, 0] * sx
            ay = segments[s, 0, 1] * sy
            dx = segments[s, 1, 0] * sx - ax
            dy = segments[s, 1, 1] * sy - ay
            dd = dx * dx + dy * dy
            t = 0.0
            if dd > 0:
                t = ((px - ax) * dx + (py - ay) * dy) / dd
                t = min(max(t, 0.0), 1.0)
            ex = px - ax - t * dx
            ey = py - ay - t * dy
            d2 = ex * ex + ey * ey
            if d2 < best:
                best = d2
        out[i] = np.sqrt(best)
    return out
