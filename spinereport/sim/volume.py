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

:func:`clinical_ct` makes a whole clinical CT instead: one volume holding every level (and
the heads and necks of the thoracic ribs), sampled and blurred as a scanner's protocol
(:data:`CT_PROTOCOLS`) reconstructs it, with a cancellous density of one of
:data:`BONE_DENSITIES`, CT noise, and a label map such as a segmentation network gives.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import ndimage

from .._drr_kernels import column_intervals

__all__ = ["CT_SPACING_MM", "SubVolume", "voxelise", "vertebra_subvolume", "CTProtocol", "CT_PROTOCOLS",
           "BoneDensity", "BONE_DENSITIES", "RIB_LABELS", "ClinicalCT", "clinical_ct"]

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
    column_intervals(V, F, x0, y0, spacing[0], spacing[1], nx, ny, counts, offsets, dummy, False)
    offsets = (np.cumsum(counts.ravel()) - counts.ravel()).reshape(nx, ny)
    zs = np.zeros(int(counts.sum()) + 1)
    counts2 = np.zeros_like(counts)
    column_intervals(V, F, x0, y0, spacing[0], spacing[1], nx, ny, counts2, offsets, zs, True)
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


# ------------------------------------------------------------------ clinical CT

@dataclass(frozen=True)
class CTProtocol:
    """How a clinical CT is sampled and reconstructed.

    Attributes
    ----------
    name : str
    pixel_mm : float
        In-plane voxel size (x and y), mm.
    slice_mm : float
        Slice thickness, mm; slices are contiguous (spacing = thickness), so each voxel
        averages the object over its slice (partial volume).
    kernel_fwhm_mm : float
        In-plane resolution of the reconstruction kernel (FWHM of a Gaussian point-spread
        function, mm), applied on top of the pixel's own averaging.
    noise_hu : float
        SD of the image noise, HU (slightly correlated in-plane, as reconstructed noise is).
    """

    name: str
    pixel_mm: float
    slice_mm: float
    kernel_fwhm_mm: float
    noise_hu: float

    @property
    def spacing(self) -> np.ndarray:
        """Voxel size (x, y, z), mm."""
        return np.array([self.pixel_mm, self.pixel_mm, self.slice_mm])


#: Protocols from a thin-slice spine CT to a thick-slice abdominal one; ``iso-1.5`` is a CT
#: resampled to 1.5 mm, as TotalSegmentator works (and as the real T12 of the tests is).
CT_PROTOCOLS: dict[str, CTProtocol] = {p.name: p for p in (
    CTProtocol("thin-0.6", 0.5, 0.6, 0.6, 40.0),
    CTProtocol("spine-1.0", 0.6, 1.0, 0.7, 28.0),
    CTProtocol("iso-1.5", 1.5, 1.5, 1.0, 15.0),
    CTProtocol("chest-2.5", 0.7, 2.5, 0.8, 20.0),
    CTProtocol("abdomen-3.0", 0.8, 3.0, 0.9, 16.0),
)}


@dataclass(frozen=True)
class BoneDensity:
    """Bone of one kind of patient.

    Attributes
    ----------
    name : str
    cancellous_hu : (float, float)
        Range of the cancellous bone's value, HU (each level draws its own).
    cortical_mm : float
        Cortical shell thickness, mm.
    cortical_hu : float
        Value of the shell's bone, HU (the CT shows less: the shell is thinner than its
        resolution).
    """

    name: str
    cancellous_hu: tuple
    cortical_mm: float
    cortical_hu: float = 1200.0


#: Cancellous bone by bone density: young 250-300 HU, adult 150-200, osteoporotic 60-120;
#: the vertebral shell 0.3-0.5 mm thick (a mean 0.38 mm in the lumbar body: Silva MJ, Wang C,
#: Keaveny TM, Hayes WC. Direct and computed tomography thickness measurements of the
#: human, lumbar vertebral shell and endplate. Bone 1994;15:409-414,
#: doi:10.1016/8756-3282(94)90817-6), of porous bone (1200 HU).
BONE_DENSITIES: dict[str, BoneDensity] = {d.name: d for d in (
    BoneDensity("young", (250.0, 300.0), 0.5),
    BoneDensity("adult", (150.0, 200.0), 0.4),
    BoneDensity("osteoporotic", (60.0, 120.0), 0.3),
)}

#: TotalSegmentator v2 ("total" task) values of the ribs: (side, number) -> value.
RIB_LABELS: dict[tuple[str, int], int] = {
    **{("left", n): 91 + n for n in range(1, 13)}, **{("right", n): 103 + n for n in range(1, 13)}}


@dataclass(frozen=True)
class ClinicalCT:
    """A simulated clinical CT and its label map.

    Attributes
    ----------
    hu : (nx, ny, nz) float32
        HU with noise, index order x, y, z (RAS).
    labels : (nx, ny, nz) uint8
        TotalSegmentator v2 values (vertebrae and ribs), 0 elsewhere.
    affine : (4, 4) float64
        Voxel index -> CT RAS mm.
    protocol : CTProtocol
    density : BoneDensity
    cancellous_hu : dict level -> float
        The cancellous value each level drew.
    """

    hu: np.ndarray
    labels: np.ndarray
    affine: np.ndarray
    protocol: CTProtocol
    density: BoneDensity
    cancellous_hu: dict = field(default_factory=dict)


def _capsule_distance(P, a, b, r):
    """Signed distance (mm, negative inside) of points ``P (..., 3)`` to a capsule."""
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(P.shape[:-1], np.float32) if L2 == 0 else np.clip(((P - a) @ ab) / L2, 0.0, 1.0)
    q = a + t[..., None] * ab
    return np.sqrt(((P - q) ** 2).sum(-1)) - r


def _shell_and_core(occ, sigma_vox):
    """Cortical shell and cancellous core of a solid on a fine grid: the core is where a
    Gaussian blur of the occupancy exceeds Phi(1), i.e. deeper than one ``sigma`` below a
    flat wall (thin parts are all shell)."""
    g = ndimage.gaussian_filter(occ.astype(np.float32), sigma_vox, truncate=3.0)
    core = (g > 0.8413) & (occ > 0)
    return (occ > 0) & ~core, core


def clinical_ct(surfaces: dict, *, protocol: CTProtocol, density: BoneDensity, rng,
                label_values: dict, ribs: dict | None = None, stray_fragments: bool = True,
                hu_soft: float = 40.0, label_bias_vox: float = 0.25, label_error_vox: float = 0.25,
                fine_mm: float | None = None) -> ClinicalCT:
    """A clinical CT of a spine and its segmentation-network-like labels.

    Each level's true surface is voxelised on a fine grid (``fine_mm``, default the
    smaller of 0.3 mm and half a pixel) with a cortical shell of ``density.cortical_mm``
    and cancellous bone drawn from ``density.cancellous_hu``; the thoracic rib heads and
    necks (``ribs``) are added as capsules kept a millimetre clear of the vertebra (the
    joint). The excess over soft tissue is blurred by the protocol's point-spread function
    (in-plane: the pixel's box and the kernel's Gaussian; along z: the slice's box) and
    sampled at the protocol's voxel centres, so partial volume comes with it; noise is
    added last.

    Labels are what a network gives: a voxel belongs to the structure that covers most of
    it, the covered fraction raised by ``label_bias_vox`` and perturbed by a smooth random
    field of up to ``label_error_vox`` (with the defaults the boundaries lie between the
    bone's edge and half a voxel outside it, and the voxels' own quantisation adds up to half a
    voxel either way: off by up to a voxel, mostly outward, as TotalSegmentator's T12 of
    the tests lies a median 0.7 mm outside the bone's edge at 1.5 mm); narrow gaps between two
    structures (facet joints, costovertebral joints) are labelled, so neighbouring labels
    touch; and some levels get a small stray island of their label a few millimetres
    outside the bone (``stray_fragments``).

    Parameters
    ----------
    surfaces : dict level -> (vertices (n, 3), faces (m, 3))
        True closed surfaces in CT RAS mm.
    protocol : CTProtocol
    density : BoneDensity
    rng : numpy.random.Generator
    label_values : dict level -> int
        Label value of each level (TotalSegmentator v2).
    ribs : dict level -> list of (a, b, radius), optional
        Rib capsules in CT RAS mm per thoracic level (left ribs at -X), labelled
        :data:`RIB_LABELS` of the level's number.
    hu_soft : float
        Soft tissue, HU.

    Returns
    -------
    ClinicalCT
    """
    if not surfaces:
        raise ValueError("surfaces must hold at least one level")
    ribs = ribs or {}
    s = protocol.spacing
    f = float(fine_mm) if fine_mm is not None else min(0.3, protocol.pixel_mm / 2.0)
    if not f > 0:
        raise ValueError(f"fine_mm must be positive, got {fine_mm}")
    sig_xy = protocol.kernel_fwhm_mm / 2.3548
    margin = 3.0 * sig_xy + protocol.slice_mm + protocol.pixel_mm + 2.0
    # windows: each level's bone (and ribs) with a margin, snapped to the CT grid
    boxes = {}
    for lv, (V, _F) in surfaces.items():
        pts = [np.asarray(V, float)]
        for a, b, r in ribs.get(lv, []):
            pts.append(np.array([a - r, a + r, b - r, b + r]))
        P = np.concatenate(pts)
        boxes[lv] = (P.min(0) - margin, P.max(0) + margin)
    lo = np.floor(np.min([b[0] for b in boxes.values()], axis=0) / s) * s
    hi = np.ceil(np.max([b[1] for b in boxes.values()], axis=0) / s) * s
    shape = tuple(np.round((hi - lo) / s).astype(int) + 1)
    excess = np.zeros(shape, np.float32)
    best = np.zeros(shape, np.float32)           # the winning structure's perturbed cover
    labels = np.zeros(shape, np.uint8)
    # the network's error: a bias and a smooth field in [-label_error_vox, label_error_vox]
    eta = ndimage.gaussian_filter(rng.normal(0.0, 1.0, shape).astype(np.float32),
                                  sigma=3.0 / s, mode="wrap")
    eta *= label_error_vox / max(3.0 * float(eta.std()), 1e-9)
    np.clip(eta, -label_error_vox, label_error_vox, out=eta)
    eta += np.float32(label_bias_vox)
    canc = {}
    lo_c, hi_c = density.cancellous_hu
    for lv, (V, F) in surfaces.items():
        canc[lv] = float(rng.uniform(lo_c, hi_c))
        i0 = np.maximum(np.floor((boxes[lv][0] - lo) / s).astype(int), 0)
        i1 = np.minimum(np.ceil((boxes[lv][1] - lo) / s).astype(int), np.array(shape) - 1)
        w_lo, w_hi = lo + i0 * s, lo + i1 * s
        nf = np.ceil((w_hi - w_lo) / f).astype(int) + 1 + 2 * np.ceil(s / f).astype(int)
        f_origin = w_lo - np.ceil(s / f) * f
        mu, fracs = _window_bone(V, F, ribs.get(lv, []), f_origin, f, nf, density=density,
                                 cancellous_hu=canc[lv], hu_soft=hu_soft, value=label_values[lv],
                                 number=int(lv[1:]) if lv.startswith("T") else 0)
        _scanner_blur(mu, protocol, f)
        grid = [np.arange(i0[k], i1[k] + 1) for k in range(3)]
        sl = tuple(slice(i0[k], i1[k] + 1) for k in range(3))
        coords = np.meshgrid(*[((lo[k] + grid[k] * s[k]) - f_origin[k]) / f for k in range(3)],
                             indexing="ij")
        excess[sl] += ndimage.map_coordinates(mu, coords, order=1, mode="constant", cval=0.0)
        del mu
        for value, occf in fracs:
            for ax in range(3):
                _box(occf, s[ax] / f, ax)
            cover = ndimage.map_coordinates(occf, coords, order=1, mode="constant", cval=0.0) + eta[sl]
            win = (cover > 0.5) & (cover > best[sl])
            best[sl][win] = cover[win]
            labels[sl][win] = value
    _touching(labels, s)
    if stray_fragments:
        _add_strays(labels, s, lo, surfaces, label_values, rng)
    noise = rng.normal(0.0, 1.0, shape).astype(np.float32)
    ndimage.gaussian_filter(noise, (0.6, 0.6, 0.0), output=noise)
    noise *= np.float32(protocol.noise_hu / max(float(noise.std()), 1e-9))
    hu = (hu_soft + excess + noise).astype(np.float32)
    A = np.eye(4)
    A[:3, :3] = np.diag(s)
    A[:3, 3] = lo
    return ClinicalCT(hu, labels, A, protocol, density, canc)


def _window_bone(V, F, ribs, f_origin, f, nf, *, density, cancellous_hu, hu_soft, value, number):
    """One level's bone on its fine window: the excess over soft tissue (HU) and, for the
    labels, the occupancy of the vertebra and of each rib (label value, float32 0/1)."""
    occ = voxelise(V, F, f_origin, (f, f, f), nf)
    shell, core = _shell_and_core(occ, density.cortical_mm / f)
    mu = (shell * np.float32(density.cortical_hu - hu_soft)
          + core * np.float32(cancellous_hu - hu_soft)).astype(np.float32)
    fracs = [(value, occ.astype(np.float32))]
    cx = float(np.mean(V[:, 0]))
    for side in ("left", "right"):
        caps = [(np.asarray(a, np.float32), np.asarray(b, np.float32), float(r))
                for a, b, r in ribs if ((a[0] + b[0]) / 2 > cx) == (side == "right")]
        if not caps:
            continue
        ends = np.concatenate([[a - r, a + r, b - r, b + r] for a, b, r in caps])
        j0 = np.clip(np.floor((ends.min(0) - f_origin) / f).astype(int), 0, nf)
        j1 = np.clip(np.ceil((ends.max(0) - f_origin) / f).astype(int) + 1, 0, nf)
        if (j1 <= j0).any():
            continue
        axes = [(f_origin[k] + f * np.arange(j0[k], j1[k])).astype(np.float32) for k in range(3)]
        P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        dside = np.min([_capsule_distance(P, a, b, r) for a, b, r in caps], axis=0)
        del P
        wsl = tuple(slice(j0[k], j1[k]) for k in range(3))
        # a millimetre of joint space between the rib and the vertebra
        near = ndimage.gaussian_filter(occ[wsl].astype(np.float32), 1.0 / f, truncate=3.0) > 0.1587
        rib = np.zeros(occ.shape, bool)
        rib[wsl] = (dside < 0) & ~near & (occ[wsl] == 0)
        rcore = np.zeros(occ.shape, bool)
        rcore[wsl] = rib[wsl] & (dside < -density.cortical_mm)
        mu += ((rib & ~rcore) * np.float32(density.cortical_hu - hu_soft)
               + rcore * np.float32(cancellous_hu - hu_soft)).astype(np.float32)
        fracs.append((RIB_LABELS[(side, number)], rib.astype(np.float32)))
    return mu, fracs


def _box(x, width: float, axis: int) -> None:
    """``x`` averaged, in place, over a box ``width`` samples wide (not necessarily a
    whole number) centred on each sample: the samples the box covers in part are weighted
    by the part covered. (An even-sized ``uniform_filter1d`` would move the content half a
    sample.)"""
    half = width / 2.0
    k = np.arange(-int(np.ceil(half)), int(np.ceil(half)) + 1)
    w = np.clip(np.minimum(k + 0.5, half) - np.maximum(k - 0.5, -half), 0.0, None)
    ndimage.convolve1d(x, (w / w.sum()).astype(x.dtype), axis=axis, output=x, mode="nearest")


def _scanner_blur(mu, protocol: CTProtocol, f: float) -> None:
    """The protocol's point-spread function on a fine grid of step ``f``, in place: the
    pixel's box and the kernel's Gaussian in-plane, the slice's box (and a little Gaussian)
    along z."""
    sig_xy = protocol.kernel_fwhm_mm / 2.3548
    for ax in (0, 1):
        _box(mu, protocol.pixel_mm / f, ax)
        ndimage.gaussian_filter1d(mu, sig_xy / f, axis=ax, output=mu, truncate=3.0)
    _box(mu, protocol.slice_mm / f, 2)
    ndimage.gaussian_filter1d(mu, 0.25 / f, axis=2, output=mu, truncate=3.0)


def _touching(labels, spacing, *, gap_mm: float = 2.0):
    """Label the narrow gaps between two labelled structures (joints), so that their labels
    touch: an unlabelled voxel next to one label and within ``gap_mm`` of another joins the
    first."""
    values = [v for v in np.unique(labels) if v]
    it = [max(1, int(np.ceil(gap_mm / sp))) for sp in spacing]
    struct = np.zeros((2 * max(it) + 1,) * 3, bool)
    c = max(it)
    struct[c - it[0]:c + it[0] + 1, c, c] = True
    struct[c, c - it[1]:c + it[1] + 1, c] = True
    struct[c, c, c - it[2]:c + it[2] + 1] = True
    grow = {}
    for v in values:
        idx = np.argwhere(labels == v)
        a = np.maximum(idx.min(0) - c - 1, 0)
        b = np.minimum(idx.max(0) + c + 2, labels.shape)
        sl = tuple(slice(x, y) for x, y in zip(a, b))
        sub = labels[sl]
        mine = sub == v
        others = (sub != 0) & ~mine
        if not others.any():
            continue
        near_other = ndimage.binary_dilation(others, structure=struct)
        g = ndimage.binary_dilation(mine) & (sub == 0) & near_other
        grow[v] = (sl, g)
    for v, (sl, g) in grow.items():
        sub = labels[sl]
        sub[g & (sub == 0)] = v


def _add_strays(labels, spacing, origin, surfaces, label_values, rng):
    """Small islands of a level's label in the soft tissue a few millimetres from its bone,
    as networks leave them (about every other level)."""
    for lv, (V, _F) in surfaces.items():
        if rng.uniform() < 0.5:
            continue
        V = np.asarray(V, float)
        c = V.mean(0)
        p = V[rng.integers(len(V))]
        d = p - c
        p = p + 6.0 * d / max(np.linalg.norm(d), 1e-9)
        k = np.round((p - origin) / spacing).astype(int)
        r = np.maximum(1, np.round(1.2 / spacing).astype(int))
        a = np.maximum(k - r, 0)
        b = np.minimum(k + r + 1, labels.shape)
        if (b <= a).any():
            continue
        sub = labels[tuple(slice(x, y) for x, y in zip(a, b))]
        sub[sub == 0] = label_values[lv]
