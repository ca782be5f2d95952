"""Compiled loops of the per-vertebra DRRs (:mod:`spinereport.drr`): rays through the
case's camera models, line integrals with their pose derivatives, and the partial-volume
voxelisation of a closed mesh.

Conventions (those of :mod:`spinereport.drr`): pixels ``[column, row]``, pixel centres at
integers; a camera is reduced to ``(mode, par)`` by :func:`spinereport.drr.ray_table`
(mode 0 EOS frontal, 1 EOS lateral, 2 pinhole); world mm; a volume's index ``(i, j, k)``
is its array index, voxel centres at integers.
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["ray", "line_integrals", "column_intervals", "partial_volume", "splat"]


@njit(cache=True, nogil=True, inline="always")
def ray(mode, par, c, r):
    """Source point and unit direction (source to detector) of the ray through pixel
    ``(c, r)``. EOS ``par`` = (c_centre, H, s_row, s_col, SDD, d); pinhole ``par[0:9]`` =
    ``M⁻¹`` row-major (``P = [M | p4]``), ``par[9:12]`` the source."""
    if mode == 2:
        sx, sy, sz = par[9], par[10], par[11]
        dx = par[0] * c + par[1] * r + par[2]
        dy = par[3] * c + par[4] * r + par[5]
        dz = par[6] * c + par[7] * r + par[8]
    else:
        z = (par[1] - 1.0 - r) * par[2]
        u = (c - par[0]) * par[3]
        if mode == 0:
            sx, sy, sz = 0.0, -par[5], z
            dx, dy, dz = u, par[4], 0.0
        else:
            sx, sy, sz = -par[5], 0.0, z
            dx, dy, dz = par[4], u, 0.0
    n = np.sqrt(dx * dx + dy * dy + dz * dz)
    return sx, sy, sz, dx / n, dy / n, dz / n


@njit(cache=True, nogil=True)
def line_integrals(mode, par, c0, r0, dc, h, w, vol, W2I, step, jac_on, t0, out, jac):
    """Line integrals of ``vol`` (trilinear, 0 outside) through the samples of a grid,
    and with ``jac_on`` their derivatives with respect to the volume's pose.

    Sample ``(i, j)`` is pixel ``(c0 + j dc, r0 + i dc)``. ``W2I`` (3, 4): world mm ->
    index of ``vol`` at the current pose. Samples lie every ``step`` mm along each ray
    from its source (fixed in the world, so that a small move of the volume moves the
    volume under them, not them). ``out (h, w)`` gets the integrals (1/mm × mm);
    ``jac (6, h, w)`` their derivatives with respect to turns about the world axes
    through ``t0`` (per radian: x, y, z) and to translations (per mm), the turn applied
    to the volume about ``t0``. The volume must be zero on its border voxels.
    """
    nx, ny, nz = vol.shape
    L00, L01, L02 = W2I[0, 0], W2I[0, 1], W2I[0, 2]
    L10, L11, L12 = W2I[1, 0], W2I[1, 1], W2I[1, 2]
    L20, L21, L22 = W2I[2, 0], W2I[2, 1], W2I[2, 2]
    for i in range(h):
        r = r0 + i * dc
        for j in range(w):
            c = c0 + j * dc
            sx, sy, sz, dx, dy, dz = ray(mode, par, c, r)
            px = L00 * sx + L01 * sy + L02 * sz + W2I[0, 3]
            py = L10 * sx + L11 * sy + L12 * sz + W2I[1, 3]
            pz = L20 * sx + L21 * sy + L22 * sz + W2I[2, 3]
            qx = L00 * dx + L01 * dy + L02 * dz
            qy = L10 * dx + L11 * dy + L12 * dz
            qz = L20 * dx + L21 * dy + L22 * dz
            ta, tb = 0.0, 1e30
            hit = True
            for ax in range(3):
                if ax == 0:
                    p, q, nn = px, qx, nx
                elif ax == 1:
                    p, q, nn = py, qy, ny
                else:
                    p, q, nn = pz, qz, nz
                if abs(q) < 1e-15:
                    if p < 0.0 or p > nn - 1.0:
                        hit = False
                else:
                    a = -p / q
                    b = (nn - 1.0 - p) / q
                    if a > b:
                        a, b = b, a
                    ta = max(ta, a)
                    tb = min(tb, b)
            if not hit or tb <= ta:
                continue
            m0 = int(np.ceil(ta / step - 0.5))
            m1 = int(np.floor(tb / step - 0.5))
            acc = 0.0
            g0x = g0y = g0z = 0.0
            g1x = g1y = g1z = 0.0
            for m in range(m0, m1 + 1):
                t = (m + 0.5) * step
                x = px + t * qx
                y = py + t * qy
                z = pz + t * qz
                ii = min(max(int(x), 0), nx - 2)
                jj = min(max(int(y), 0), ny - 2)
                kk = min(max(int(z), 0), nz - 2)
                fx, fy, fz = x - ii, y - jj, z - kk
                v000 = vol[ii, jj, kk]
                v100 = vol[ii + 1, jj, kk]
                v010 = vol[ii, jj + 1, kk]
                v110 = vol[ii + 1, jj + 1, kk]
                v001 = vol[ii, jj, kk + 1]
                v101 = vol[ii + 1, jj, kk + 1]
                v011 = vol[ii, jj + 1, kk + 1]
                v111 = vol[ii + 1, jj + 1, kk + 1]
                a00 = v000 + fx * (v100 - v000)
                a10 = v010 + fx * (v110 - v010)
                a01 = v001 + fx * (v101 - v001)
                a11 = v011 + fx * (v111 - v011)
                b0 = a00 + fy * (a10 - a00)
                b1 = a01 + fy * (a11 - a01)
                acc += b0 + fz * (b1 - b0)
                if jac_on:
                    ex = ((v100 - v000) * (1 - fy) + (v110 - v010) * fy) * (1 - fz) + \
                         ((v101 - v001) * (1 - fy) + (v111 - v011) * fy) * fz
                    ey = (a10 - a00) * (1 - fz) + (a11 - a01) * fz
                    ez = b1 - b0
                    g0x += ex
                    g0y += ey
                    g0z += ez
                    g1x += t * ex
                    g1y += t * ey
                    g1z += t * ez
            out[i, j] += acc * step
            if jac_on:
                # world gradients: h = W2I_linᵀ g
                h0x = (L00 * g0x + L10 * g0y + L20 * g0z) * step
                h0y = (L01 * g0x + L11 * g0y + L21 * g0z) * step
                h0z = (L02 * g0x + L12 * g0y + L22 * g0z) * step
                h1x = (L00 * g1x + L10 * g1y + L20 * g1z) * step
                h1y = (L01 * g1x + L11 * g1y + L21 * g1z) * step
                h1z = (L02 * g1x + L12 * g1y + L22 * g1z) * step
                vx, vy, vz = sx - t0[0], sy - t0[1], sz - t0[2]
                # d/dω = h0 × (s - t0) + h1 × d ; d/dt = -h0
                jac[0, i, j] += (h0y * vz - h0z * vy) + (h1y * dz - h1z * dy)
                jac[1, i, j] += (h0z * vx - h0x * vz) + (h1z * dx - h1x * dz)
                jac[2, i, j] += (h0x * vy - h0y * vx) + (h1x * dy - h1y * dx)
                jac[3, i, j] -= h0x
                jac[4, i, j] -= h0y
                jac[5, i, j] -= h0z


@njit(cache=True, nogil=True)
def column_intervals(V, F, x0, y0, dx, dy, nx, ny, counts, offsets, zs, fill):
    """Crossings of a closed mesh with the vertical lines ``(x0 + i dx, y0 + j dy)``:
    counted per line (``fill`` False) or written at ``zs[offsets[i, j] + ...]``."""
    for t in range(F.shape[0]):
        a, b, c = F[t, 0], F[t, 1], F[t, 2]
        ax, ay, az = V[a, 0], V[a, 1], V[a, 2]
        bx, by, bz = V[b, 0], V[b, 1], V[b, 2]
        cx, cy, cz = V[c, 0], V[c, 1], V[c, 2]
        d = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        if d == 0.0:
            continue
        i0 = max(0, int(np.ceil((min(ax, bx, cx) - x0) / dx)))
        i1 = min(nx - 1, int(np.floor((max(ax, bx, cx) - x0) / dx)))
        j0 = max(0, int(np.ceil((min(ay, by, cy) - y0) / dy)))
        j1 = min(ny - 1, int(np.floor((max(ay, by, cy) - y0) / dy)))
        for i in range(i0, i1 + 1):
            px = x0 + i * dx
            for j in range(j0, j1 + 1):
                py = y0 + j * dy
                l1 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / d
                l2 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / d
                l3 = 1.0 - l1 - l2
                if l1 >= 0.0 and l2 >= 0.0 and l3 >= 0.0:
                    if fill:
                        zs[offsets[i, j] + counts[i, j]] = l1 * az + l2 * bz + l3 * cz
                    counts[i, j] += 1


@njit(cache=True, nogil=True)
def partial_volume(counts, offsets, zs, sub, z0, dz, out):
    """Add to ``out (nx, ny, nz)`` the fraction of each voxel inside the mesh: voxel
    ``(i, j, k)`` spans ``z0 + (k ± 1/2) dz`` along z and the ``sub × sub`` lines
    ``(i sub + a, j sub + b)`` of ``counts`` across; each line's inside length within the
    voxel (between successive pairs of its sorted crossings) counts exactly."""
    nx, ny, nz = out.shape
    w = 1.0 / (sub * sub * dz)
    for I in range(counts.shape[0]):
        for J in range(counts.shape[1]):
            n = counts[I, J]
            if n < 2 or n % 2 == 1:
                continue
            i = I // sub
            j = J // sub
            if i >= nx or j >= ny:
                continue
            hz = np.sort(zs[offsets[I, J]:offsets[I, J] + n])
            for m in range(0, n, 2):
                za, zb = hz[m], hz[m + 1]
                k0 = max(0, int(np.floor((za - z0) / dz + 0.5)))
                k1 = min(nz - 1, int(np.floor((zb - z0) / dz + 0.5)))
                for k in range(k0, k1 + 1):
                    lo = max(za, z0 + (k - 0.5) * dz)
                    hi = min(zb, z0 + (k + 0.5) * dz)
                    if hi > lo:
                        out[i, j, k] += (hi - lo) * w


@njit(cache=True, nogil=True, inline="always")
def _cells(x, b, w, d):
    """Overlaps of the interval ``[x - b, x + b]`` (``b`` at most 1.5) with the unit
    cells ``[j - 1/2, j + 1/2]``, as fractions of its length, into ``w[0..3]`` for cells
    ``j0..j0+3``, and their derivatives with respect to ``x`` into ``d``; returns
    ``(j0, number of cells)``."""
    lo = x - b
    hi = x + b
    inv = 0.5 / b
    j0 = int(np.floor(lo + 0.5))
    n = int(np.floor(hi + 0.5)) - j0 + 1
    e = j0 + 0.5 - lo                     # the first cell's part
    if n <= 1:
        w[0] = 1.0
        d[0] = 0.0
        return j0, 1
    w[0] = e * inv
    d[0] = -inv
    if n == 2:
        w[1] = 1.0 - w[0]
        d[1] = inv
        return j0, 2
    w[1] = inv
    d[1] = 0.0
    if n == 3:
        w[2] = 1.0 - w[0] - inv
        d[2] = inv
        return j0, 3
    w[2] = inv
    d[2] = 0.0
    w[3] = max(1.0 - w[0] - 2.0 * inv, 0.0)
    d[3] = inv
    return j0, 4


@njit(cache=True, nogil=True)
def splat(P, m, R, t0, lattice, A, B, c0, r0, dc, h, w, jac_on, out, jac):
    """Line integrals over a grid by voxel splatting, and with ``jac_on`` their pose
    derivatives.

    ``P (n, 3)`` the voxel centres in the local frame, placed at ``R P + t0`` (the pose),
    ``m (n,)`` their masses (attenuation excess × voxel volume: 1/mm × mm³),
    ``lattice (3, 3)`` the voxel's edge vectors (columns) in the local frame. ``A``,
    ``B`` (2, 4): the camera's rational form (pixel ``k`` = ``A[k]·[x, 1] /
    B[k]·[x, 1]``). Each voxel spreads ``m f`` over the grid's samples (sample ``(i, j)``
    at pixel ``(c0 + j dc, r0 + i dc)``, each the centre of a ``dc × dc`` cell) in
    proportion to the overlap of the cells with the voxel's projected footprint (the box
    spanned by its projected edges), ``f = |∇c × ∇r| / dc²`` the cells per mm² across
    its ray: a sample holds the mass per unit area across the rays, the line integral,
    and the footprints of an axis-aligned lattice tile the detector (no aliasing).
    ``jac (h, w, 6)``: derivatives with respect to turns about the world axes through
    ``t0`` (per radian) and translations (per mm), the footprints and ``f`` held fixed.
    A footprint is at most three samples wide (the volume is averaged down for coarser
    grids).
    """
    inv = 1.0 / (dc * dc)
    # the lattice's edges in the world
    E = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            E[a, b] = R[a, 0] * lattice[0, b] + R[a, 1] * lattice[1, b] + R[a, 2] * lattice[2, b]
    wu = np.zeros(4)
    du = np.zeros(4)
    wv = np.zeros(4)
    dv = np.zeros(4)
    for k in range(P.shape[0]):
        lx, ly, lz = P[k, 0], P[k, 1], P[k, 2]
        x = R[0, 0] * lx + R[0, 1] * ly + R[0, 2] * lz + t0[0]
        y = R[1, 0] * lx + R[1, 1] * ly + R[1, 2] * lz + t0[1]
        z = R[2, 0] * lx + R[2, 1] * ly + R[2, 2] * lz + t0[2]
        wc = B[0, 0] * x + B[0, 1] * y + B[0, 2] * z + B[0, 3]
        wr = B[1, 0] * x + B[1, 1] * y + B[1, 2] * z + B[1, 3]
        u = (A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + A[0, 3]) / wc
        v = (A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + A[1, 3]) / wr
        gx = (u - c0) / dc
        gy = (v - r0) / dc
        if gx < -2.0 or gy < -2.0 or gx > w + 1.0 or gy > h + 1.0:
            continue
        # gradients of the pixel coordinates, per mm
        ax = (A[0, 0] - u * B[0, 0]) / wc
        ay = (A[0, 1] - u * B[0, 1]) / wc
        az = (A[0, 2] - u * B[0, 2]) / wc
        bx = (A[1, 0] - v * B[1, 0]) / wr
        by = (A[1, 1] - v * B[1, 1]) / wr
        bz = (A[1, 2] - v * B[1, 2]) / wr
        cx = ay * bz - az * by
        cy = az * bx - ax * bz
        cz = ax * by - ay * bx
        mass = m[k] * np.sqrt(cx * cx + cy * cy + cz * cz) * inv
        hu = 0.0
        hv = 0.0
        for e in range(3):
            hu += abs(ax * E[0, e] + ay * E[1, e] + az * E[2, e])
            hv += abs(bx * E[0, e] + by * E[1, e] + bz * E[2, e])
        # half-footprints in samples, at most 1.5 (four cells)
        bu = min(max(0.5 * hu / dc, 1e-3), 1.5)
        bv = min(max(0.5 * hv / dc, 1e-3), 1.5)
        ju, nu = _cells(gx, bu, wu, du)
        iv, nv = _cells(gy, bv, wv, dv)
        if jac_on:
            px, py, pz = x - t0[0], y - t0[1], z - t0[2]
            # d(u, v)/dω for turns about x, y, z: δx = e × p
            du0 = (az * py - ay * pz) / dc
            du1 = (ax * pz - az * px) / dc
            du2 = (ay * px - ax * py) / dc
            dv0 = (bz * py - by * pz) / dc
            dv1 = (bx * pz - bz * px) / dc
            dv2 = (by * px - bx * py) / dc
            ux, uy, uz = ax / dc, ay / dc, az / dc
            vx, vy, vz = bx / dc, by / dc, bz / dc
        for a in range(nv):
            ii = iv + a
            if ii < 0 or ii >= h:
                continue
            for b in range(nu):
                jj = ju + b
                if jj < 0 or jj >= w:
                    continue
                out[ii, jj] += mass * wu[b] * wv[a]
                if jac_on:
                    gu = mass * du[b] * wv[a]        # d(weight)/d(sample column)
                    gv = mass * wu[b] * dv[a]        # d(weight)/d(sample row)
                    jac[ii, jj, 0] += gu * du0 + gv * dv0
                    jac[ii, jj, 1] += gu * du1 + gv * dv1
                    jac[ii, jj, 2] += gu * du2 + gv * dv2
                    jac[ii, jj, 3] += gu * ux + gv * vx
                    jac[ii, jj, 4] += gu * uy + gv * vy
                    jac[ii, jj, 5] += gu * uz + gv * vz
