"""CT-like sub-volumes of single vertebrae.

A vertebra's true surface, placed at its CT pose, is voxelised on a window of one global
CT grid (RAS mm, voxel ``spacing`` = 0.586 × 0.586 × 1.0 mm as in the paper's CT, grid
node ``i, j, k`` at ``origin + (i, j, k) * spacing``). The window holds only that
vertebra, so it plays the part of a CT cropped to one label. Bone is a cortical shell
(``cortical_mm`` thick, ``hu_cortical``) around cancellous bone (``hu_cancellous``),
in soft tissue (``hu_soft``); partial volume comes from voxelising at twice the
resolution in each axis and averaging 2×2×2 blocks.

The torso's soft tissue and lungs are not voxelised: the DRR adds them analytically.

Voxelisation is exact ray parity along +Z through the fine grid's columns (numba): each
triangle is tested against the columns in its xy bounding box, the crossing heights are
sorted, and the voxels between successive pairs of crossings are inside.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

__all__ = ["CT_SPACING_MM", "SubVolume", "voxelise", "vertebra_subvolume"]

#: Paper's CT sampling (x, y, z), mm.
CT_SPACING_MM = (0.586, 0.586, 1.0)


@dataclass(frozen=True)
class SubVolume:
    """One vertebra's window of the CT.

    Attributes
    ----------
    level : str
    hu : (nx, ny, nz) float32
        Noise-free Hounsfield units, index order x, y, z (RAS).
    affine : (4, 4) float64
        Voxel index -> CT RAS mm.
    """

    level: str
    hu: np.ndarray
    affine: np.ndarray


@numba.njit(cache=True)
def _column_hits(V, F, x0, y0, dx, dy, nx, ny, counts, offsets, zs, fill):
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


@numba.njit(cache=True)
def _fill(counts, offsets, zs, z0, dz, occ):
    nx, ny = counts.shape
    nz = occ.shape[2]
    for i in range(nx):
        for j in range(ny):
            n = counts[i, j]
            if n < 2 or n % 2 == 1:
                continue
            h = np.sort(zs[offsets[i, j]:offsets[i, j] + n])
            for m in range(0, n, 2):
                k0 = max(0, int(np.ceil((h[m] - z0) / dz)))
                k1 = min(nz - 1, int(np.floor((h[m + 1] - z0) / dz)))
                for k in range(k0, k1 + 1):
                    occ[i, j, k] = 1


def voxelise(vertices, faces, origin, spacing, shape) -> np.ndarray:
    """Inside test of a closed surface at the nodes of a grid.

    Parameters
    ----------
    vertices : (n, 3) array, mm
    faces : (m, 3) int array
    origin : (3,) mm, position of node (0, 0, 0)
    spacing : (3,) mm
    shape : (nx, ny, nz)

    Returns
    -------
    (nx, ny, nz) uint8
        1 at nodes inside the surface.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError("vertices must be (n, 3) and faces (m, 3)")
    nx, ny, nz = (int(s) for s in shape)
    # a tiny irrational shift keeps the columns off mesh edges and vertices
    eps = 1e-5 * np.pi
    x0, y0 = origin[0] + eps, origin[1] + eps * np.e
    counts = np.zeros((nx, ny), np.int64)
    offsets = np.zeros((nx, ny), np.int64)
    dummy = np.zeros(1)
    _column_hits(V, F, x0, y0, spacing[0], spacing[1], nx, ny, counts, offsets, dummy, False)
    offsets = (np.cumsum(counts.ravel()) - counts.ravel()).reshape(nx, ny)
    zs = np.zeros(int(counts.sum()) + 1)
    counts2 = np.zeros_like(counts)
    _column_hits(V, F, x0, y0, spacing[0], spacing[1], nx, ny, counts2, offsets, zs, True)
    occ = np.zeros((nx, ny, nz), np.uint8)
    _fill(counts2, offsets, zs, float(origin[2]), float(spacing[2]), occ)
    return occ


def vertebra_subvolume(level, vertices_ct, faces, *, spacing=CT_SPACING_MM, origin=(0.0, 0.0, 0.0),
                       margin_mm: float = 4.0, cortical_mm: float = 1.0,
                       hu_cortical: float = 1300.0, hu_cancellous: float = 250.0,
                       hu_soft: float = 40.0) -> SubVolume:
    """The CT window of one vertebra (see the module docstring).

    Parameters
    ----------
    level : str
    vertices_ct : (n, 3) array
        The true surface in CT RAS mm.
    faces : (m, 3) int array
    spacing : (3,) mm
        CT voxel size (x, y, z).
    origin : (3,) mm
        CT RAS position of the global grid's node (0, 0, 0).
    margin_mm : float
        Soft tissue kept around the bone.

    Returns
    -------
    SubVolume
    """
    s = np.asarray(spacing, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    V = np.asarray(vertices_ct, dtype=np.float64)
    if (s <= 0).any():
        raise ValueError(f"spacing must be positive, got {spacing}")
    lo = np.floor((V.min(0) - margin_mm - o) / s).astype(int)
    hi = np.ceil((V.max(0) + margin_mm - o) / s).astype(int)
    n = hi - lo + 1
    fs = s / 2.0
    f_origin = o + lo * s - s / 4.0                 # fine node 0: centre of the first sub-voxel
    occ = voxelise(V, faces, f_origin, fs, 2 * n)
    r = np.maximum(1, np.round(cortical_mm / fs).astype(int))
    # cancellous core: the solid eroded by a box of half-widths r (a shell ~cortical_mm)
    inner = ndimage.minimum_filter(occ, size=tuple(2 * r + 1), mode="constant", cval=0)

    def blocks(a):
        return a.reshape(n[0], 2, n[1], 2, n[2], 2).sum(axis=(1, 3, 5), dtype=np.int16).astype(np.float32) / 8.0

    f_bone, f_core = blocks(occ), blocks(inner)
    hu = (hu_soft + (hu_cortical - hu_soft) * (f_bone - f_core)
          + (hu_cancellous - hu_soft) * f_core).astype(np.float32)
    A = np.eye(4)
    A[:3, :3] = np.diag(s)
    A[:3, 3] = o + lo * s
    return SubVolume(level, hu, A)
