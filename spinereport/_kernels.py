"""Compiled loops of the silhouette hot path (numba, no Python objects inside).

Each kernel is the loop form of a step that :mod:`spinereport.silhouette` documents;
they share its conventions: pixels ``[column, row]``, raster coordinates
``(pixel - lo) * up + margin``.
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["project_rational", "silhouette_segments", "bounds", "draw_segments", "outer_pieces", "outer_distances", "projected_distances",
           "outline_linearised", "nearest_jacobian", "active_subset",
           "min_distances", "thickness", "line_profiles", "raster_sample", "profile_match", "edge_order", "merge_rounded", "face_frames",
           "beam_cosines"]


@njit(cache=True, nogil=True)
def project_rational(V, A, B):
    """Pixels ``(n, 2)`` of the points ``V (n, 3)``: ``(A[k]·[v, 1]) / (B[k]·[v, 1])``
    (see :meth:`spinereport.geometry.Camera.rational`)."""
    n = V.shape[0]
    uv = np.empty((n, 2))
    for i in range(n):
        x, y, z = V[i, 0], V[i, 1], V[i, 2]
        for k in range(2):
            uv[i, k] = ((A[k, 0] * x + A[k, 1] * y + A[k, 2] * z + A[k, 3])
                        / (B[k, 0] * x + B[k, 1] * y + B[k, 2] * z + B[k, 3]))
    return uv


@njit(cache=True, nogil=True)
def silhouette_segments(uv, faces, edges, edge_faces):
    """Silhouette edges of a projected closed mesh.

    Returns ``seg (s, 2, 2)`` end points (pixels), ``third (s, 2)``: the projected third
    vertex of the larger face beside each edge (both faces fold to that side), and
    ``eid (s,)``: the index of each segment's edge in ``edges``.
    """
    m = faces.shape[0]
    area = np.empty(m)
    for f in range(m):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        abx = uv[b, 0] - uv[a, 0]
        aby = uv[b, 1] - uv[a, 1]
        acx = uv[c, 0] - uv[a, 0]
        acy = uv[c, 1] - uv[a, 1]
        area[f] = abx * acy - aby * acx
    # the silhouette edges listed first, branch-free (their signs alternate
    # unpredictably), then copied out
    k = edges.shape[0]
    eid = np.empty(k, np.int64)
    j = 0
    for e in range(k):
        eid[j] = e
        j += (area[edge_faces[e, 0]] > 0.0) != (area[edge_faces[e, 1]] > 0.0)
    seg = np.empty((j, 2, 2))
    third = np.empty((j, 2))
    for r in range(j):
        e = eid[r]
        f0 = edge_faces[e, 0]
        f1 = edge_faces[e, 1]
        i0, i1 = edges[e, 0], edges[e, 1]
        # both faces fold to one side; a face seen edge-on has its third vertex on
        # the edge's line, so the larger one says which side (picked by arithmetic)
        f = f1 + (f0 - f1) * (abs(area[f0]) >= abs(area[f1]))
        t = faces[f, 0] + faces[f, 1] + faces[f, 2] - i0 - i1
        # loads before stores: the compiler cannot tell the arrays apart
        u0, v0, u1, v1, tu, tv = uv[i0, 0], uv[i0, 1], uv[i1, 0], uv[i1, 1], uv[t, 0], uv[t, 1]
        seg[r, 0, 0] = u0
        seg[r, 0, 1] = v0
        seg[r, 1, 0] = u1
        seg[r, 1, 1] = v1
        third[r, 0] = tu
        third[r, 1] = tv
    return seg, third, eid[:j]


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
def to_raster(seg, third, lo, up, margin):
    """``seg (s, 2, 2)`` and ``third (s, 2)`` pixels in raster coordinates,
    ``(pixel - lo) * up + margin``."""
    q = np.empty_like(seg)
    qt = np.empty_like(third)
    for s in range(seg.shape[0]):
        for c in range(2):
            q[s, 0, c] = (seg[s, 0, c] - lo[c]) * up + margin
            q[s, 1, c] = (seg[s, 1, c] - lo[c]) * up + margin
            qt[s, c] = (third[s, c] - lo[c]) * up + margin
    return q, qt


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




# --- Which pieces of silhouette edge are on the outer outline ------------------------
#
# Each silhouette segment is cut into equal pieces of at most ``max_len`` raster pixels and
# a piece is judged at its middle ``m``, just outside it (``m + 1e-4 n``, ``n`` the
# outward normal, away from the segment's faces):
#
# * covered — the number of shadow layers there is counted exactly along a ray to
#   infinity: each silhouette segment crossed changes it by one pair of layers, up or
#   down by the side its faces are on. A covered point is inside the shadow, so the piece
#   is inner. This also tells, of several lines stacked closer than any raster resolves
#   (an end plate seen edge-on), the outermost.
# * uncovered — the piece borders the shadow; it is outer when that empty space reaches
#   the region's border, which the flood-filled raster says: a probe at one of ``steps``
#   raster pixels along ``n`` lands in the filled outside (128).
#
# D_mean needs per picked point only its nearest outer piece, so :func:`outer_distances`
# walks the segments near each point nearest first and classifies only pieces that
# could beat the best found; :func:`outer_pieces` classifies them all (for drawing).

@njit(cache=True, nogil=True, error_model="numpy")
def _normals(q, qthird):
    """Outward unit normal of each segment: away from its faces' third vertex (zero for a
    zero-length one). The side is a factor ±1, not a branch: the sides alternate
    unpredictably, and a product by ±1 is exact (a zero length divides by zero, and that
    quotient is not used)."""
    n_seg = q.shape[0]
    nrm = np.empty((n_seg, 2))
    for s in range(n_seg):
        dx = q[s, 1, 0] - q[s, 0, 0]
        dy = q[s, 1, 1] - q[s, 0, 1]
        L = np.sqrt(dx * dx + dy * dy)
        nx, ny = -dy / L, dx / L
        side = 1.0 - 2.0 * (nx * (qthird[s, 0] - q[s, 0, 0]) + ny * (qthird[s, 1] - q[s, 0, 1]) > 0)
        nrm[s, 0] = nx * side if L > 0 else 0.0
        nrm[s, 1] = ny * side if L > 0 else 0.0
    return nrm


@njit(cache=True, nogil=True)
def _pieces(q, max_len):
    """Number of pieces of each segment and the offset of its first in a flat array."""
    n_seg = q.shape[0]
    counts = np.empty(n_seg, np.int64)
    offset = np.empty(n_seg, np.int64)
    total = 0
    for s in range(n_seg):
        dx = q[s, 1, 0] - q[s, 0, 0]
        dy = q[s, 1, 1] - q[s, 0, 1]
        counts[s] = max(1, int(np.ceil(np.sqrt(dx * dx + dy * dy) / max_len)))
        offset[s] = total
        total += counts[s]
    return counts, offset, total


@njit(cache=True, nogil=True)
def _bands(q, nrm, width):
    """Bucket the segments by horizontal bands of ``width`` rows: CSR ``(start, items, n)``,
    and beside ``items`` the ``pk (5, len(items))`` columns ``(ax, ay, bx, by, nx)`` of each
    segment (end points, column of its normal): a ray walks contiguous memory, one array
    per coordinate, which the compiler vectorises."""
    n_seg = q.shape[0]
    top = 1.0
    for s in range(n_seg):
        top = max(top, q[s, 0, 1], q[s, 1, 1])
    nb = int(top / width) + 1
    # each band's count (at b + 1) as a difference: +1 at its first band, -1 after its
    # last (none when the range is empty); two prefix sums then give the starts
    diff = np.zeros(nb + 2, np.int64)
    first = np.empty(n_seg, np.int64)
    last = np.empty(n_seg, np.int64)
    for s in range(n_seg):
        b0 = max(int(min(q[s, 0, 1], q[s, 1, 1]) / width), 0)
        b1 = min(int(max(q[s, 0, 1], q[s, 1, 1]) / width), nb - 1)
        first[s] = b0
        last[s] = b1
        diff[b0 + 1] += 1
        diff[max(b1 + 2, b0 + 1)] -= 1
    start = np.cumsum(np.cumsum(diff)[:-1])
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    pk = np.empty((5, start[-1]))
    for s in range(n_seg):
        ax, ay, bx, by, nx = q[s, 0, 0], q[s, 0, 1], q[s, 1, 0], q[s, 1, 1], nrm[s, 0]
        for b in range(first[s], last[s] + 1):
            k = fill[b]
            items[k] = s
            pk[0, k] = ax
            pk[1, k] = ay
            pk[2, k] = bx
            pk[3, k] = by
            pk[4, k] = nx
            fill[b] = k + 1
    return start, items, nb, pk


@njit(cache=True, nogil=True, error_model="numpy")
def _coverage(x, y, sign, pk, start, nb, width):
    """Shadow layers at ``(x, y)``, in pairs, counted along the horizontal ray towards
    ``sign`` · columns: +1 for each segment it leaves from its faces' side, −1 for each
    it enters. End points are sided half-open, so a ray through a shared vertex counts
    once."""
    b = int(np.floor(y / width))
    if b < 0 or b >= nb:
        return 0
    cov = 0
    pax, pay, pbx, pby, pnx = pk[0], pk[1], pk[2], pk[3], pk[4]
    # Branch-free, so that it vectorises: a segment the row does not cross may divide by
    # zero (hence numpy's error model), and is then not counted anyway.
    for k in range(start[b], start[b + 1]):
        ay = pay[k]
        by = pby[k]
        ax = pax[k]
        w = ax + (y - ay) / (by - ay) * (pbx[k] - ax)
        hit = ((ay > y) != (by > y)) & ((w - x) * sign > 0.0)
        c = 1 if pnx[k] * sign > 0.0 else -1
        cov += c if hit else 0
    return cov


@njit(cache=True, nogil=True)
def _is_outer(mx, my, s, nrm, start, pk, nb, width, raster, steps, ratio, margin):
    """Is the piece of segment ``s`` with middle ``(mx, my)`` outer? The raster's pixel is
    ``1 / ratio`` of the classification's, both with a border of ``margin``."""
    nx, ny = nrm[s, 0], nrm[s, 1]
    rx = (mx - margin) * ratio + margin
    ry = (my - margin) * ratio + margin
    if raster.shape[0] == 0:
        # no raster: every uncovered piece counts (a hole's rim would too)
        return _coverage(mx + 1e-4 * nx, my + 1e-4 * ny, 1.0 if nx >= 0.0 else -1.0,
                         pk, start, nb, width) <= 0
    # the raster first: it is one look-up, and most inner pieces fail it
    for st in steps:
        if _at(raster, rx + st * nx, ry + st * ny) == 128:
            return _coverage(mx + 1e-4 * nx, my + 1e-4 * ny, 1.0 if nx >= 0.0 else -1.0,
                             pk, start, nb, width) <= 0
    return False


@njit(cache=True, nogil=True)
def _probe_crossings(s, n, q, nrm, start, items, pk, nb, width, seen, stamp, crt, crs, near):
    """The segments that cross the path of the probes of segment ``s``'s ``n`` pieces
    (their middles, moved off ``s`` as :func:`_is_outer` does), from the first probe to
    the last: writes where (``crt``, 0 … 1 along the path) and how the layer count
    changes there (``crs``: +1 into a segment's faces side, −1 out of it) and returns how
    many; −1 when one touches the path, runs along it or crosses it at a probe (the count
    is then taken at each probe). ``seen`` (one slot per segment) must not hold ``stamp``
    beforehand. The layer count changes only across a segment, so one count and these
    changes give the count at every probe. ``near``: scratch (int), as long as the longest
    band."""
    ax, ay, bx, by = q[s, 0, 0], q[s, 0, 1], q[s, 1, 0], q[s, 1, 1]
    ex, ey = 1e-4 * nrm[s, 0], 1e-4 * nrm[s, 1]
    t0, t1 = 0.5 / n, (n - 0.5) / n
    p0x, p0y = ax + t0 * (bx - ax) + ex, ay + t0 * (by - ay) + ey
    p1x, p1y = ax + t1 * (bx - ax) + ex, ay + t1 * (by - ay) + ey
    dx, dy = p1x - p0x, p1y - p0y
    ylo, yhi = min(p0y, p1y), max(p0y, p1y)
    xlo, xhi = min(p0x, p1x), max(p0x, p1x)
    b0 = max(int(np.floor(ylo / width)), 0)
    b1 = min(int(np.floor(yhi / width)), nb - 1)
    m = 0
    seen[s] = stamp
    pax, pay, pbx, pby = pk[0], pk[1], pk[2], pk[3]
    for b in range(b0, b1 + 1):
        k0 = start[b]
        # the few whose bounding boxes overlap listed first, branch-free (a branch per
        # item mispredicts)
        nn = 0
        for k in range(k0, start[b + 1]):
            near[nn] = k
            nn += 1 - ((max(pax[k], pbx[k]) < xlo) | (min(pax[k], pbx[k]) > xhi)
                       | (max(pay[k], pby[k]) < ylo) | (min(pay[k], pby[k]) > yhi))
        for c in range(nn):
            k = near[c]
            r = items[k]
            if seen[r] == stamp:
                continue                       # s itself, or met in another band
            seen[r] = stamp
            cx, cy, gx, gy = pk[0, k], pk[1, k], pk[2, k], pk[3, k]
            o1 = dx * (cy - p0y) - dy * (cx - p0x)
            o2 = dx * (gy - p0y) - dy * (gx - p0x)
            if (o1 > 0.0 and o2 > 0.0) or (o1 < 0.0 and o2 < 0.0):
                continue
            fx, fy = gx - cx, gy - cy
            o3 = fx * (p0y - cy) - fy * (p0x - cx)
            o4 = fx * (p1y - cy) - fy * (p1x - cx)
            if (o3 > 0.0 and o4 > 0.0) or (o3 < 0.0 and o4 < 0.0):
                continue
            if o1 == 0.0 or o2 == 0.0 or o3 == 0.0 or o4 == 0.0:
                return -1                      # touching or collinear
            tc = o3 / (o3 - o4)                # where along the path
            tp = tc * (n - 1)
            if abs(tp - np.floor(tp + 0.5)) < 1e-9:
                return -1                      # through a probe
            crt[m] = tc
            crs[m] = 1 if dx * nrm[r, 0] + dy * nrm[r, 1] < 0.0 else -1
            m += 1
    return m


@njit(cache=True, nogil=True)
def _counts_along(cov, kk, n, m, crt, crs, covs):
    """Layer counts at all ``n`` probes of a segment into ``covs``, from the count
    ``cov`` at probe ``kk`` and the ``m`` changes ``crs`` at ``crt`` along the probes'
    path (:func:`_probe_crossings`)."""
    tk = kk / (n - 1)
    for k3 in range(n):
        t3 = k3 / (n - 1)
        c3 = cov
        for c in range(m):
            # branch-free: at most one of the two holds
            c3 += crs[c] * (((tk < crt[c]) & (crt[c] < t3)) - ((t3 < crt[c]) & (crt[c] < tk)))
        covs[k3] = c3


@njit(cache=True, nogil=True)
def _seg_dist(px, py, ax, ay, bx, by, sx, sy):
    """Distance from ``p`` to segment ``ab`` after scaling columns by ``sx``, rows by ``sy``."""
    ax, ay, bx, by = ax * sx, ay * sy, bx * sx, by * sy
    px, py = px * sx, py * sy
    dx, dy = bx - ax, by - ay
    dd = dx * dx + dy * dy
    t = 0.0
    if dd > 0:
        t = min(max(((px - ax) * dx + (py - ay) * dy) / dd, 0.0), 1.0)
    ex, ey = px - ax - t * dx, py - ay - t * dy
    return np.sqrt(ex * ex + ey * ey)


@njit(cache=True, nogil=True, error_model="numpy")
def _seg_dists(px, py, pk, k0, k1, sx, sy, out):
    """:func:`_seg_dist` from ``p`` to the segments ``pk[:, k0:k1]`` into ``out[:k1 - k0]``,
    the same operations branch-free so that they vectorise (a zero-length segment divides
    by zero, and its quotient is not used)."""
    px, py = px * sx, py * sy
    pax, pay, pbx, pby = pk[0], pk[1], pk[2], pk[3]
    for k in range(k0, k1):
        ax, ay, bx, by = pax[k] * sx, pay[k] * sy, pbx[k] * sx, pby[k] * sy
        dx, dy = bx - ax, by - ay
        dd = dx * dx + dy * dy
        tt = ((px - ax) * dx + (py - ay) * dy) / dd
        t = min(max(tt, 0.0), 1.0) if dd > 0 else 0.0
        ex, ey = px - ax - t * dx, py - ay - t * dy
        out[k - k0] = np.sqrt(ex * ex + ey * ey)


@njit(cache=True, nogil=True, error_model="numpy")
def _piece_dists(px, py, ax, ay, bx, by, n, sx, sy, out):
    """:func:`_seg_dist` from ``p`` to each of the ``n`` equal pieces of segment ``ab``
    into ``out[:n]``, the same operations branch-free (as :func:`_seg_dists`)."""
    px, py = px * sx, py * sy
    for kk in range(n):
        t0 = kk / n
        t1 = (kk + 1) / n
        cx, cy = (ax + t0 * (bx - ax)) * sx, (ay + t0 * (by - ay)) * sy
        gx, gy = (ax + t1 * (bx - ax)) * sx, (ay + t1 * (by - ay)) * sy
        dx, dy = gx - cx, gy - cy
        dd = dx * dx + dy * dy
        tt = ((px - cx) * dx + (py - cy) * dy) / dd
        t = min(max(tt, 0.0), 1.0) if dd > 0 else 0.0
        ex, ey = px - cx - t * dx, py - cy - t * dy
        out[kk] = np.sqrt(ex * ex + ey * ey)


@njit(cache=True, nogil=True)
def _count_in(d, k0, k1, lo, hi):
    """How many of ``d[k0:k1]`` are in ``[lo, hi)``."""
    c = 0
    for k in range(k0, k1):
        c += (d[k] >= lo) & (d[k] < hi)
    return c


@njit(cache=True, nogil=True)
def _sort_stable(d, p, g, n):
    """Sort ``d[:n]`` ascending, ``p`` and ``g`` alongside; equal values keep their order.
    Insertion for the few candidates a round usually has, else a merge sort."""
    if n <= 32:
        for a in range(1, n):
            da, pa, ga = d[a], p[a], g[a]
            c = a
            while c > 0 and d[c - 1] > da:
                d[c], p[c], g[c] = d[c - 1], p[c - 1], g[c - 1]
                c -= 1
            d[c], p[c], g[c] = da, pa, ga
    else:
        o = np.argsort(d[:n], kind="mergesort")
        d[:n] = d[:n][o]
        p[:n] = p[:n][o]
        g[:n] = g[:n][o]


#: Height of the bands, raster pixels.
BAND = 4.0


@njit(cache=True, nogil=True)
def outer_pieces(seg, q, qthird, max_len, raster, steps, ratio, margin):
    """Every outer piece of the silhouette segments (see the block comment). ``seg`` in
    pixels, ``q`` and ``qthird`` the same in raster coordinates; ``ratio`` and ``margin`` as
    :func:`_is_outer`. Returns the kept parts,
    pixels ``(p, 2, 2)``, runs of consecutive kept pieces of a segment joined.

    Where several pieces of a segment pass the raster's test, their layer counts come from
    one count and the crossings along the probes' path (:func:`_probe_crossings`, as
    :func:`outer_distances` takes them), not from a ray each."""
    n_seg = q.shape[0]
    nrm = _normals(q, qthird)
    start, items, nb, pk = _bands(q, nrm, BAND)
    counts, offset, total = _pieces(q, max_len)
    out = np.empty((total, 2, 2))
    nmax = int(counts.max()) if n_seg else 1
    passed = np.empty(nmax, np.bool_)
    keep = np.empty(nmax + 1, np.bool_)
    covs = np.empty(nmax, np.int64)
    seen = np.full(n_seg, -1, np.int64)
    crt = np.empty(n_seg)
    crs = np.empty(n_seg, np.int64)
    near = np.empty(max(int(np.max(start[1:] - start[:-1])), 1), np.int64)
    has_raster = raster.shape[0] > 0
    j = 0
    for s in range(n_seg):
        dx = q[s, 1, 0] - q[s, 0, 0]
        dy = q[s, 1, 1] - q[s, 0, 1]
        n = counts[s]
        nx, ny = nrm[s, 0], nrm[s, 1]
        sign = 1.0 if nx >= 0.0 else -1.0
        for k in range(n + 1):
            keep[k] = False
        if dx != 0.0 or dy != 0.0:
            # the raster's test (as _is_outer takes it), piece by piece
            npass = 0
            for k in range(n):
                tm = (k + 0.5) / n
                ok = not has_raster
                if has_raster:
                    rx = (q[s, 0, 0] + tm * dx - margin) * ratio + margin
                    ry = (q[s, 0, 1] + tm * dy - margin) * ratio + margin
                    for st in steps:
                        if _at(raster, rx + st * nx, ry + st * ny) == 128:
                            ok = True
                            break
                passed[k] = ok
                npass += ok
            m = -1
            if npass >= 3:
                m = _probe_crossings(s, n, q, nrm, start, items, pk, nb, BAND, seen, s, crt, crs, near)
            if m >= 0:
                kk = 0
                while not passed[kk]:
                    kk += 1
                tm = (kk + 0.5) / n
                cov = _coverage(q[s, 0, 0] + tm * dx + 1e-4 * nx, q[s, 0, 1] + tm * dy + 1e-4 * ny, sign,
                                pk, start, nb, BAND)
                _counts_along(cov, kk, n, m, crt, crs, covs)
                for k3 in range(n):
                    keep[k3] = passed[k3] and covs[k3] <= 0
            else:
                for k in range(n):
                    if passed[k]:
                        tm = (k + 0.5) / n
                        keep[k] = _coverage(q[s, 0, 0] + tm * dx + 1e-4 * nx, q[s, 0, 1] + tm * dy + 1e-4 * ny,
                                            sign, pk, start, nb, BAND) <= 0
        run = -1
        for k in range(n + 1):
            if keep[k] and run < 0:
                run = k
            elif not keep[k] and run >= 0:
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
def outer_distances(q, qthird, pts, sx, sy, max_len, raster, steps, ratio, margin):
    """Distance from each point to its nearest outer piece (see the block comment).

    ``q``, ``qthird``, ``pts`` in raster coordinates; ``sx``, ``sy`` mm per raster pixel
    along columns and rows; ``ratio`` and ``margin`` as :func:`_is_outer`. Returns the
    distances ``(p,)`` mm (``inf`` without segments; the same values as
    :func:`min_distances` over :func:`outer_pieces`), the nearest segment of each point
    (``-1`` when none) and where on it the nearest point lies, ``t`` in [0, 1] from its
    first end.
    """
    n_seg = q.shape[0]
    n_pts = pts.shape[0]
    out = np.full(n_pts, np.inf)
    near = np.full(n_pts, -1, np.int64)
    near_t = np.zeros(n_pts)
    if n_seg == 0:
        return out, near, near_t
    nrm = _normals(q, qthird)
    start, items, nb, pk = _bands(q, nrm, BAND)
    counts, offset, total = _pieces(q, max_len)
    state = np.full(total, -1, np.int8)          # -1 not yet judged, 0 inner, 1 outer
    taken = np.full(n_seg, -1, np.int64)         # the last point that took up each segment
    seen = np.full(n_seg, -1, np.int64)
    scanned = np.zeros(n_seg, np.bool_)
    n_scans = 0
    crt = np.empty(n_seg)
    crs = np.empty(n_seg, np.int64)
    covs = np.empty(int(counts.max()), np.int64)
    piece_d = np.empty(int(counts.max()))
    near_band = np.empty(max(int(np.max(start[1:] - start[:-1])), 1), np.int64)
    # a point's gathered bands, in gather order: each one's distances in gd (from
    # g_off[g]), its band and best when gathered
    n_items = start[-1]
    gd = np.empty(n_items)
    g_off = np.empty(nb + 1, np.int64)
    g_band = np.empty(nb, np.int64)
    g_best = np.empty(nb)
    # the candidates of one round: distance, position in gd, gather step
    act_d = np.empty(n_items)
    act_p = np.empty(n_items, np.int64)
    act_g = np.empty(n_items, np.int64)
    for i in range(n_pts):
        px, py = pts[i, 0], pts[i, 1]
        b0 = min(max(int(np.floor(py / BAND)), 0), nb - 1)
        lo_b, hi_b = b0, b0 - 1                    # bands gathered so far: none
        best = np.inf
        ng = 0
        g_off[0] = 0
        lb_prev = -np.inf
        # A point outside the shadow needs no classification: the nearest point of the
        # shadow is on the boundary of the point's own (outside) region, and every
        # silhouette segment lies in the shadow, so the nearest segment is outer.
        free = _coverage(px, py, 1.0, pk, start, nb, BAND) == 0 and (
            raster.shape[0] == 0 or _at(raster, (px - margin) * ratio + margin, (py - margin) * ratio + margin) == 128)
        while True:
            # gather the next band on the nearer open side
            below = lo_b > 0
            above = hi_b < nb - 1
            if hi_b < lo_b:
                b = b0
                hi_b = b0
            elif below and (not above or py - lo_b * BAND <= (hi_b + 1) * BAND - py):
                lo_b -= 1
                b = lo_b
            elif above:
                hi_b += 1
                b = hi_b
            else:
                b = -1
            if b >= 0:
                off = g_off[ng]
                _seg_dists(px, py, pk, start[b], start[b + 1], sx, sy, gd[off:])
                g_band[ng] = b
                g_best[ng] = best
                g_off[ng + 1] = off + start[b + 1] - start[b]
                ng += 1
            # every segment not gathered lies in a band beyond lo_b .. hi_b
            lb = np.inf
            if lo_b > 0:
                lb = min(lb, max(py - lo_b * BAND, 0.0) * sy)
            if hi_b < nb - 1:
                lb = min(lb, max((hi_b + 1) * BAND - py, 0.0) * sy)
            # Judge the gathered segments nearer than that (and than best), nearest
            # first, ties in gather order: listed once per round and sorted, rather than
            # searched for one by one. lb only grows and best only falls, so in the
            # bands gathered before, only distances from the last round's lb on are new.
            dj = min(lb, best)
            na = 0
            for g in range(ng):
                lo_d = -np.inf if (b >= 0 and g == ng - 1) else lb_prev
                if _count_in(gd, g_off[g], g_off[g + 1], lo_d, dj) == 0:
                    continue                       # the usual case, in a pass that vectorises
                for p in range(g_off[g], g_off[g + 1]):
                    d = gd[p]
                    act_d[na] = d                  # listed branch-free
                    act_p[na] = p
                    act_g[na] = g
                    na += (d < dj) & (d >= lo_d)
            lb_prev = lb
            _sort_stable(act_d, act_p, act_g, na)
            for a in range(na):
                if act_d[a] >= best:
                    break
                g = act_g[a]
                k = start[g_band[g]] + act_p[a] - g_off[g]
                s = items[k]
                # A segment in several bands has the same distance in each, so its first
                # gathering comes first; it counts there, unless too far sideways for
                # the best of that time.
                if taken[s] == i:
                    continue
                taken[s] = i
                ax, bx = pk[0, k], pk[2, k]
                if (min(ax, bx) - px) * sx >= g_best[g] or (px - max(ax, bx)) * sx >= g_best[g]:
                    continue
                ax, ay = q[s, 0, 0], q[s, 0, 1]
                bx, by = q[s, 1, 0], q[s, 1, 1]
                n = counts[s]
                _piece_dists(px, py, ax, ay, bx, by, n, sx, sy, piece_d)
                while True:
                    kk = -1
                    dk = best
                    for k2 in range(n):
                        lt = piece_d[k2] < dk      # selects, not branches
                        dk = piece_d[k2] if lt else dk
                        kk = k2 if lt else kk
                    if kk < 0:
                        break
                    piece_d[kk] = np.inf
                    st = 1 if free else state[offset[s] + kk]
                    if st < 0:
                        tm = (kk + 0.5) / n
                        mx, my = ax + tm * (bx - ax), ay + tm * (by - ay)
                        if n > 1 and not scanned[s]:
                            scanned[s] = True
                            n_scans += 1
                            # one ray count and the changes along the probes' path give
                            # every piece's count: covered, inner; uncovered, outer without
                            # a raster, else that piece's raster look-up decides
                            m = _probe_crossings(s, n, q, nrm, start, items, pk, nb, BAND, seen, n_scans, crt, crs, near_band)
                            if m >= 0:
                                nx = nrm[s, 0]
                                cov = _coverage(mx + 1e-4 * nx, my + 1e-4 * nrm[s, 1], 1.0 if nx >= 0.0 else -1.0,
                                                pk, start, nb, BAND)
                                _counts_along(cov, kk, n, m, crt, crs, covs)
                                for k3 in range(n):
                                    if covs[k3] > 0:
                                        state[offset[s] + k3] = 0
                                    elif raster.shape[0] == 0:
                                        state[offset[s] + k3] = 1
                                st = state[offset[s] + kk]
                        if st < 0:
                            st = 1 if _is_outer(mx, my, s, nrm, start, pk, nb,
                                                BAND, raster, steps, ratio, margin) else 0
                        state[offset[s] + kk] = st
                    if st == 1:
                        best = dk
                        near[i] = s
                        # where on the segment the nearest point is
                        t0, t1 = kk / n, (kk + 1) / n
                        ux, uy = (bx - ax) * sx, (by - ay) * sy
                        uu = ux * ux + uy * uy
                        tt = 0.0 if uu == 0.0 else ((px - ax) * sx * ux + (py - ay) * sy * uy) / uu
                        near_t[i] = min(max(tt, t0), t1)
                        break
            if best <= lb:
                break
        out[i] = best
    return out, near, near_t



_EMPTY_RASTER = np.zeros((0, 0), np.uint8)


@njit(cache=True, nogil=True)
def projected_distances(V, A, B, faces, edges, edge_faces, pts, sx, sy, up, margin, max_len, steps):
    """:func:`project_rational`, :func:`silhouette_segments` and :func:`outer_distances`
    without the hole test, in one call: the distances ``(p,)`` mm from the picked points
    ``pts (p, 2)`` (pixels) to the outline of the mesh ``V`` posed into the camera
    ``(A, B)``; ``sx``, ``sy`` mm per pixel; ``inf`` when nothing projects. The search
    stages' evaluation, without the Python between the steps."""
    uv = project_rational(V, A, B)
    seg, third, _ = silhouette_segments(uv, faces, edges, edge_faces)
    if seg.shape[0] == 0:
        return np.full(pts.shape[0], np.inf)
    lo, _ = bounds(seg)
    q, qt = to_raster(seg, third, lo, up, margin)
    P = np.empty_like(pts)
    for i in range(pts.shape[0]):
        P[i, 0] = (pts[i, 0] - lo[0]) * up + margin
        P[i, 1] = (pts[i, 1] - lo[1]) * up + margin
    return outer_distances(q, qt, P, sx / up, sy / up, max_len, _EMPTY_RASTER, steps, 1.0, margin)[0]


@njit(cache=True, nogil=True)
def outline_linearised(V, A, B, As, Bs, faces, edges, edge_faces, pts, sx, sy, up, margin, max_len, steps, step):
    """One view of :meth:`spinereport.fitting.PoseCost.linearised` without the hole test,
    in one call: :func:`project_rational`, :func:`silhouette_segments`,
    :func:`outer_distances` and :func:`nearest_jacobian` as
    :func:`spinereport.silhouette.outline_nearest` chains them. Returns the distances
    ``(p,)`` mm (``inf`` when nothing projects) and their derivatives ``(p, 6)``."""
    uv = project_rational(V, A, B)
    seg, third, eid = silhouette_segments(uv, faces, edges, edge_faces)
    p = pts.shape[0]
    if seg.shape[0] == 0:
        return np.full(p, np.inf), np.zeros((p, 6))
    lo, _ = bounds(seg)
    q, qt = to_raster(seg, third, lo, up, margin)
    P = np.empty_like(pts)
    for i in range(p):
        P[i, 0] = (pts[i, 0] - lo[0]) * up + margin
        P[i, 1] = (pts[i, 1] - lo[1]) * up + margin
    d, near, t = outer_distances(q, qt, P, sx / up, sy / up, max_len, _EMPTY_RASTER, steps, 1.0, margin)
    vert = np.full((p, 2), -1, np.int64)
    for i in range(p):
        if near[i] >= 0:
            e = eid[near[i]]
            vert[i, 0] = edges[e, 0]
            vert[i, 1] = edges[e, 1]
    return d, nearest_jacobian(V, uv, vert, t, As, Bs, pts, sx, sy, step)


@njit(cache=True, nogil=True)
def nearest_jacobian(V, uv, vert, t, As, Bs, pts, sx, sy, step):
    """Derivatives ``(p, 6)`` of each point's distance to its nearest outline point, that
    point held at ``t[i]`` on the edge between vertices ``vert[i]`` (``-1``: none, a zero
    row). ``uv`` are the vertices' pixels at the pose, ``As[k], Bs[k]`` the camera at the
    pose with parameter ``k`` moved by ``step``; ``sx``, ``sy`` mm per pixel."""
    p = pts.shape[0]
    J = np.zeros((p, 6))
    for i in range(p):
        a, b = vert[i, 0], vert[i, 1]
        if a < 0:
            continue
        tt = t[i]
        ex = (pts[i, 0] - ((1.0 - tt) * uv[a, 0] + tt * uv[b, 0])) * sx
        ey = (pts[i, 1] - ((1.0 - tt) * uv[a, 1] + tt * uv[b, 1])) * sy
        L = max(np.sqrt(ex * ex + ey * ey), 1e-12)
        nx, ny = ex / L, ey / L
        for k in range(6):
            A, B = As[k], Bs[k]
            dc0 = 0.0                          # scalars: no array per point and step
            dc1 = 0.0
            for j, w in ((a, 1.0 - tt), (b, tt)):
                x, y, z = V[j, 0], V[j, 1], V[j, 2]
                u = ((A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + A[0, 3])
                     / (B[0, 0] * x + B[0, 1] * y + B[0, 2] * z + B[0, 3]))
                dc0 += w * (u - uv[j, 0]) / step
                u = ((A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + A[1, 3])
                     / (B[1, 0] * x + B[1, 1] * y + B[1, 2] * z + B[1, 3]))
                dc1 += w * (u - uv[j, 1]) / step
            J[i, k] = -(nx * dc0 * sx + ny * dc1 * sy)
    return J


@njit(cache=True, nogil=True)
def active_subset(c, lim, faces, edges, edge_faces, n_vertices):
    """The edges that may be on the silhouette while the faces' cosines to the beam
    ``c (m,)`` move by less than ``lim`` (the two faces' signs differ, or either is within
    ``lim`` of grazing), with their faces and vertices renumbered: ``(vertex ids (v,),
    faces (f, 3), edges (k, 2), edge_faces (k, 2))``, indices into the subset."""
    k_all = edges.shape[0]
    keep_e = np.zeros(k_all, np.bool_)
    keep_f = np.zeros(faces.shape[0], np.bool_)
    ne = 0
    for e in range(k_all):
        c0, c1 = c[edge_faces[e, 0]], c[edge_faces[e, 1]]
        if (c0 > 0.0) != (c1 > 0.0) or abs(c0) < lim or abs(c1) < lim:
            keep_e[e] = True
            keep_f[edge_faces[e, 0]] = True
            keep_f[edge_faces[e, 1]] = True
            ne += 1
    f_new = np.full(faces.shape[0], -1, np.int64)
    keep_v = np.zeros(n_vertices, np.bool_)
    nf = 0
    for f in range(faces.shape[0]):
        if keep_f[f]:
            f_new[f] = nf
            nf += 1
            for j in range(3):
                keep_v[faces[f, j]] = True
    v_new = np.full(n_vertices, -1, np.int64)
    nv = 0
    for v in range(n_vertices):
        if keep_v[v]:
            v_new[v] = nv
            nv += 1
    vid = np.empty(nv, np.int64)
    for v in range(n_vertices):
        if keep_v[v]:
            vid[v_new[v]] = v
    F = np.empty((nf, 3), np.int64)
    for f in range(faces.shape[0]):
        if keep_f[f]:
            for j in range(3):
                F[f_new[f], j] = v_new[faces[f, j]]
    E = np.empty((ne, 2), np.int64)
    EF = np.empty((ne, 2), np.int64)
    j = 0
    for e in range(k_all):
        if keep_e[e]:
            E[j, 0] = v_new[edges[e, 0]]
            E[j, 1] = v_new[edges[e, 1]]
            EF[j, 0] = f_new[edge_faces[e, 0]]
            EF[j, 1] = f_new[edge_faces[e, 1]]
            j += 1
    return vid, F, E, EF


@njit(cache=True, nogil=True)
def _row_span(ax, ay, bx, by, cx, cy, py):
    """Smallest and largest column where the row ``py`` meets the triangle ``abc``'s
    edges (``lo > hi`` when it meets none)."""
    lo = np.inf
    hi = -np.inf
    for e in range(3):
        if e == 0:
            x0, y0, x1, y1 = ax, ay, bx, by
        elif e == 1:
            x0, y0, x1, y1 = bx, by, cx, cy
        else:
            x0, y0, x1, y1 = cx, cy, ax, ay
        if (y0 - py) * (y1 - py) <= 0.0:
            if y0 == y1:
                lo = min(lo, x0, x1)
                hi = max(hi, x0, x1)
            else:
                x = x0 + (py - y0) / (y1 - y0) * (x1 - x0)
                lo = min(lo, x)
                hi = max(hi, x)
    return lo, hi


@njit(cache=True, nogil=True)
def thickness(uv, depth, faces, H, W):
    """Signed sum of the depths of the projected triangles covering each pixel centre.

    ``uv`` (n, 2) raster coordinates (pixel ``(x, y)`` has its centre at ``(x + 0.5, y +
    0.5)``), ``depth`` (n,) a coordinate along each vertex's ray that is affine along the
    ray. For a closed, consistently oriented mesh, triangles facing one way add their
    depth and the others subtract it, so each pixel holds the length (in ``depth`` units)
    of its ray inside the mesh, up to one global sign (the caller fixes it).
    """
    img = np.zeros((H, W))
    for f in range(faces.shape[0]):
        i0 = faces[f, 0]
        i1 = faces[f, 1]
        i2 = faces[f, 2]
        ax, ay = uv[i0, 0], uv[i0, 1]
        bx, by = uv[i1, 0], uv[i1, 1]
        cx, cy = uv[i2, 0], uv[i2, 1]
        s = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(s) < 1e-12:
            continue
        x0 = max(int(np.ceil(min(ax, bx, cx) - 0.5)), 0)
        x1 = min(int(np.floor(max(ax, bx, cx) - 0.5)), W - 1)
        y0 = max(int(np.ceil(min(ay, by, cy) - 0.5)), 0)
        y1 = min(int(np.floor(max(ay, by, cy) - 0.5)), H - 1)
        sign = 1.0 if s > 0 else -1.0
        for y in range(y0, y1 + 1):
            py = y + 0.5
            # Test only the row's span (widened past rounding); the test itself decides.
            xs, xe = x0, x1
            lo, hi = _row_span(ax, ay, bx, by, cx, cy, py)
            if lo <= hi:
                xs = max(x0, int(np.ceil(lo - 0.5 - 1e-6)))
                xe = min(x1, int(np.floor(hi - 0.5 + 1e-6)))
            for x in range(xs, xe + 1):
                px = x + 0.5
                w0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) / s
                w1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) / s
                w2 = 1.0 - w0 - w1
                if w0 >= 0 and w1 >= 0 and w2 >= 0:
                    img[y, x] += sign * (w0 * depth[i0] + w1 * depth[i1] + w2 * depth[i2])
    return img


@njit(cache=True, nogil=True)
def _bilinear_clamped(img, x, y):
    """Bilinear value of ``img`` at column ``x``, row ``y`` (pixel centres at integers),
    positions beyond the edge clamped to it (scipy's ``mode="nearest"``)."""
    H, W = img.shape
    x = min(max(x, 0.0), W - 1.0)
    y = min(max(y, 0.0), H - 1.0)
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    x1 = min(x0 + 1, W - 1)
    y1 = min(y0 + 1, H - 1)
    fx = x - x0
    fy = y - y0
    return ((1.0 - fy) * ((1.0 - fx) * img[y0, x0] + fx * img[y0, x1])
            + fy * ((1.0 - fx) * img[y1, x0] + fx * img[y1, x1]))


@njit(cache=True, nogil=True)
def line_profiles(img, P, N, scale, s, tangential):
    """Image profiles across an outline: ``I[i, j]`` is the mean, over the tangential
    offsets ``t``, of ``img`` (bilinear, edges clamped) at ``P[i] + scale[i] (s[j] N[i] +
    t T[i])``, ``T`` the normal turned by +90°. ``P``, ``N`` ``(k, 2)`` pixels
    ``[column, row]``, ``scale`` ``(k,)`` pixels per mm along ``N``, ``s`` and
    ``tangential`` mm."""
    k = P.shape[0]
    ns = s.shape[0]
    nt = tangential.shape[0]
    out = np.zeros((k, ns))
    for i in range(k):
        nx, ny = N[i, 0], N[i, 1]
        for j in range(ns):
            acc = 0.0
            for m in range(nt):
                x = P[i, 0] + (s[j] * nx - tangential[m] * ny) * scale[i]
                y = P[i, 1] + (s[j] * ny + tangential[m] * nx) * scale[i]
                acc += _bilinear_clamped(img, x, y)
            out[i, j] = acc / nt
    return out


@njit(cache=True, nogil=True)
def raster_sample(img, lo0, lo1, up, X, out):
    """Add to ``out`` the bilinear values of a raster (pixel ``p`` at raster ``(p - lo) *
    up``, pixel centres at ``+ 0.5``) at the pixels ``X (k, n, 2)``; 0 beyond it."""
    H, W = img.shape
    for i in range(X.shape[0]):
        for j in range(X.shape[1]):
            x = (X[i, j, 0] - lo0) * up - 0.5
            y = (X[i, j, 1] - lo1) * up - 0.5
            x0 = int(np.floor(x))
            y0 = int(np.floor(y))
            fx = x - x0
            fy = y - y0
            v = 0.0
            for dy in range(2):
                yy = y0 + dy
                if yy < 0 or yy >= H:
                    continue
                wy = fy if dy == 1 else 1.0 - fy
                for dx in range(2):
                    xx = x0 + dx
                    if xx < 0 or xx >= W:
                        continue
                    v += wy * (fx if dx == 1 else 1.0 - fx) * img[yy, xx]
            out[i, j] += v


@njit(cache=True, nogil=True)
def _gauss_rows(X, sigma):
    """Each row of ``X`` smoothed by a Gaussian of ``sigma`` samples (scipy's
    ``gaussian_filter1d``: truncated at 4 SD, edges reflected)."""
    r = int(4.0 * sigma + 0.5)
    w = np.empty(2 * r + 1)
    for m in range(-r, r + 1):
        w[m + r] = np.exp(-0.5 * m * m / (sigma * sigma))
    w /= w.sum()
    k, n = X.shape
    out = np.zeros((k, n))
    pad = np.empty(n + 2 * r)
    for i in range(k):
        for q in range(-r, n + r):
            j = q
            while j < 0 or j >= n:
                j = -j - 1 if j < 0 else 2 * n - j - 1
            pad[q + r] = X[i, j]
        for j in range(n):
            acc = 0.0
            for m in range(2 * r + 1):
                acc += w[m] * pad[j + m]
            out[i, j] = acc
    return out


@njit(cache=True, nogil=True)
def _detrend(x, sc):
    """``x`` minus its mean and its component along ``sc`` (unit, zero-mean)."""
    x = x - x.mean()
    return x - (x @ sc) * sc


@njit(cache=True, nogil=True)
def profile_match(I, M, MO, nwin, nsh, sigma_i, sigma_m):
    """Best shift of the model profile against the image's, per row (step 3 of
    :mod:`spinereport.edges`). ``I``, ``M`` (this level), ``MO`` (its neighbours) ``(k,
    n)`` on a common grid of ``n = 2 (nwin + nsh) + 1`` steps centred on the outline;
    ``sigma_i``, ``sigma_m`` their Gaussian smoothing, steps. For each shift ``j`` in
    ``-nsh..nsh`` the window of ``2 nwin + 1`` steps about the centre of ``I`` is regressed
    on ``a + c s + b (M(s - j) + MO(s))``. Returns the shift with the best ``R²`` (``b >
    0``), refined by a parabola, in steps; that ``R²``; and whether the best is inside
    the range (not at either end)."""
    k, n = I.shape
    Is = _gauss_rows(I, sigma_i)
    Ms = _gauss_rows(M, sigma_m)
    MOs = _gauss_rows(MO, sigma_m)
    c = n // 2
    nw = 2 * nwin + 1
    sc = np.empty(nw)
    for w in range(nw):
        sc[w] = w - nwin
    sc /= np.sqrt(sc @ sc)
    nshift = 2 * nsh + 1
    delta = np.zeros(k)
    r2 = np.zeros(k)
    ok = np.zeros(k, np.bool_)
    R2 = np.empty(nshift)
    for i in range(k):
        Ir = _detrend(Is[i, c - nwin:c + nwin + 1], sc)
        Inorm = Ir @ Ir + 1e-12
        for js in range(nshift):
            # The window's residual after its mean and trend: Ir is orthogonal to both, so
            # its product with the residual is its product with the window itself.
            a0 = c - nwin - (js - nsh)
            b0 = c - nwin
            s1 = 0.0
            s2 = 0.0
            st = 0.0
            num = 0.0
            for w in range(nw):
                m = Ms[i, a0 + w] + MOs[i, b0 + w]
                s1 += m
                s2 += m * m
                st += m * sc[w]
                num += m * Ir[w]
            mm = s2 - s1 * s1 / nw - st * st
            R2[js] = num * num / ((max(mm, 0.0) + 1e-12) * Inorm) if num > 0 else 0.0
        j = int(np.argmax(R2))
        jj = min(max(j, 1), nshift - 2)
        y0, y1, y2 = R2[jj - 1], R2[jj], R2[jj + 1]
        den = y0 - 2.0 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den < -1e-12 else 0.0
        delta[i] = (jj - nsh) + min(max(frac, -1.0), 1.0)
        r2[i] = R2[j]
        ok[i] = 0 < j < nshift - 1
    return delta, r2, ok


@njit(cache=True, nogil=True)
def merge_rounded(V32, scale):
    """Vertices ``V32 (n, 3)`` float32 merged where their coordinates times ``scale``
    round (half to even) to the same integers: ``(first (k,), inverse (n,))``, ``first``
    the index of each merged vertex's first occurrence, in the order of first
    occurrence, and ``inverse`` each input vertex's merged index. An open-addressing hash
    table of the rounded triples (linear probing)."""
    n = V32.shape[0]
    size = 1
    while size < 2 * n:
        size *= 2
    mask = size - 1
    slot = np.full(size, -1, np.int64)            # merged index held in each slot
    keys = np.empty((n, 3), np.int64)             # the rounded triple of each merged vertex
    first = np.empty(n, np.int64)
    inverse = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        a = np.int64(np.rint(np.float64(V32[i, 0]) * scale))
        b = np.int64(np.rint(np.float64(V32[i, 1]) * scale))
        c = np.int64(np.rint(np.float64(V32[i, 2]) * scale))
        h = (a * np.int64(-7046029254386353131)) ^ (b * np.int64(-4658895280553007687)) ^ (c * np.int64(1609587929392839161))
        h ^= h >> 29
        j = h & mask
        while True:
            m = slot[j]
            if m < 0:
                slot[j] = k
                keys[k, 0] = a
                keys[k, 1] = b
                keys[k, 2] = c
                first[k] = i
                inverse[i] = k
                k += 1
                break
            if keys[m, 0] == a and keys[m, 1] == b and keys[m, 2] == c:
                inverse[i] = m
                break
            j = (j + 1) & mask
    return first[:k].copy(), inverse


@njit(cache=True, nogil=True)
def edge_order(lo, hi, n_vertices):
    """The stable order of the edges ``(lo[i], hi[i])`` by ``lo``, then ``hi``: what
    ``np.argsort(lo * n_vertices + hi, kind="stable")`` gives, by a counting sort on ``lo``
    and an insertion sort of each (small) run on ``hi``."""
    n = lo.shape[0]
    start = np.zeros(n_vertices + 1, np.int64)
    for i in range(n):
        start[lo[i] + 1] += 1
    for v in range(n_vertices):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[lo[i]]] = i
        fill[lo[i]] += 1
    for v in range(n_vertices):
        for j in range(start[v] + 1, start[v + 1]):
            x = order[j]
            k = j - 1
            while k >= start[v] and hi[order[k]] > hi[x]:
                order[k + 1] = order[k]
                k -= 1
            order[k + 1] = x
    return order


@njit(cache=True, nogil=True)
def closed_mesh_edges(F, n_vertices):
    """The unique edges ``(k, 2)`` (low, high vertex) of the triangles ``F (m, 3)`` and
    the two faces beside each ``(k, 2)``, ordered as :func:`edge_order` orders them, and
    True; or empty arrays and False when an edge is not shared by exactly two faces.
    :func:`spinereport.models.mesh_edges` without pinched edges, in one call."""
    m = F.shape[0]
    n = 3 * m
    lo = np.empty(n, np.int64)
    hi = np.empty(n, np.int64)
    fid = np.empty(n, np.int64)
    for k in range(3):
        for f in range(m):
            a, b = F[f, k], F[f, (k + 1) % 3]
            i = k * m + f
            lo[i] = min(a, b)
            hi[i] = max(a, b)
            fid[i] = f
    order = edge_order(lo, hi, n_vertices)
    edges = np.empty((n // 2, 2), np.int64)
    faces = np.empty((n // 2, 2), np.int64)
    j = 0
    i = 0
    while i < n:
        a = order[i]
        if i + 1 >= n:
            return edges[:0], faces[:0], False
        b = order[i + 1]
        if lo[b] != lo[a] or hi[b] != hi[a]:
            return edges[:0], faces[:0], False
        if i + 2 < n:
            c = order[i + 2]
            if lo[c] == lo[a] and hi[c] == hi[a]:
                return edges[:0], faces[:0], False
        edges[j, 0], edges[j, 1] = lo[a], hi[a]
        faces[j, 0], faces[j, 1] = fid[a], fid[b]
        j += 1
        i += 2
    return edges[:j], faces[:j], True


@njit(cache=True, nogil=True)
def face_frames(V, F):
    """Unit normals ``(m, 3)`` (``(b - a) × (c - a)``, zero-length ones left unscaled) and
    centroids ``(m, 3)`` of the triangles ``F`` of ``V``: the same numbers as numpy's
    ``cross``, ``linalg.norm`` and ``mean`` (the same operations, in the same order)."""
    m = F.shape[0]
    n = np.empty((m, 3))
    c = np.empty((m, 3))
    for f in range(m):
        a, b, d = F[f, 0], F[f, 1], F[f, 2]
        a0, a1, a2 = V[b, 0] - V[a, 0], V[b, 1] - V[a, 1], V[b, 2] - V[a, 2]
        b0, b1, b2 = V[d, 0] - V[a, 0], V[d, 1] - V[a, 1], V[d, 2] - V[a, 2]
        x = a1 * b2 - a2 * b1
        y = a2 * b0 - a0 * b2
        z = a0 * b1 - a1 * b0
        L = max(np.sqrt((x * x + y * y) + z * z), 1e-12)
        n[f, 0], n[f, 1], n[f, 2] = x / L, y / L, z / L
        for k in range(3):
            c[f, k] = ((V[a, k] + V[b, k]) + V[d, k]) / 3
    return n, c


@njit(cache=True, nogil=True)
def beam_cosines(n_loc, c_loc, R, t, M, o):
    """Cosine between each face's normal and the beam through its centre, the model at
    pose ``(R, t)``: ``n_loc``, ``c_loc`` ``(m, 3)`` local unit normals and centres, the
    beam through world point ``p`` along ``M p + o`` (:meth:`Camera.ray_affine`)."""
    m = n_loc.shape[0]
    out = np.empty(m)
    # scalars, not small arrays: an array per face would be allocated in the loop
    for f in range(m):
        n0, n1, n2 = n_loc[f, 0], n_loc[f, 1], n_loc[f, 2]
        c0, c1, c2 = c_loc[f, 0], c_loc[f, 1], c_loc[f, 2]
        nw0 = R[0, 0] * n0 + R[0, 1] * n1 + R[0, 2] * n2
        nw1 = R[1, 0] * n0 + R[1, 1] * n1 + R[1, 2] * n2
        nw2 = R[2, 0] * n0 + R[2, 1] * n1 + R[2, 2] * n2
        cw0 = R[0, 0] * c0 + R[0, 1] * c1 + R[0, 2] * c2 + t[0]
        cw1 = R[1, 0] * c0 + R[1, 1] * c1 + R[1, 2] * c2 + t[1]
        cw2 = R[2, 0] * c0 + R[2, 1] * c1 + R[2, 2] * c2 + t[2]
        d0 = M[0, 0] * cw0 + M[0, 1] * cw1 + M[0, 2] * cw2 + o[0]
        d1 = M[1, 0] * cw0 + M[1, 1] * cw1 + M[1, 2] * cw2 + o[1]
        d2 = M[2, 0] * cw0 + M[2, 1] * cw1 + M[2, 2] * cw2 + o[2]
        dot = 0.0
        dot += nw0 * d0
        dot += nw1 * d1
        dot += nw2 * d2
        nn = 0.0
        nn += d0 * d0
        nn += d1 * d1
        nn += d2 * d2
        out[f] = dot / np.sqrt(nn)
    return out
