"""Vertebral surfaces from a CT and a vertebra's label (the numerics of ``spinereport models``).

Stage: CT → models. No file is read or written here.

Three ways to make one vertebra's closed surface (:data:`SURFACE_MODES`):

``label``
    The label's boundary. The label is cleaned (its largest 26-connected piece, cavities
    filled), turned into a signed distance (mm, on the CT's own, possibly anisotropic,
    grid), interpolated onto an isotropic grid of ``step_mm`` — shape-based interpolation
    between slices, so thick slices leave no stair steps — lightly smoothed and meshed by
    marching cubes at its zero level.
``threshold``
    The paper's way (:func:`surface_from_volume`): the CT thresholded (default 226 HU)
    inside the label grown by two voxels, cavities filled, meshed. Right for a phantom or
    a dense young bone; on a real CT, where the cancellous bone lies below the threshold,
    it gives a broken shell of the cortex.
``auto`` (the default of ``spinereport models``)
    The label's surface, moved to the bone's edge where the CT shows it. Along each
    vertex's normal the CT profile is matched to a blurred bone edge (a step from the bone
    inside to the soft tissue outside plus a thin cortical layer, blurred by the CT's
    resolution along that direction, which the matching itself estimates; on thick slices,
    a slice's box along the normal: :mod:`spinereport._ctedges`); where the match is good
    the edge's offset is taken, never more than ``max_shift_voxels`` (along the normal)
    from the label boundary (at a joint, below, up to two voxels inward), and the offsets
    are averaged over 2.5 mm of surface, weighted by how well each matched. A profile that
    runs into another structure's label (a joint) is cut there; where that label begins
    within reach, the two labels touch across the joint (a facet, a thoracic disc one
    thick slice deep) and this one may hold the joint's space, so the edge is searched
    from two voxels inside. Where the CT shows no edge (cancellous bone as dark as soft
    tissue, a joint gap hidden in the neighbour's label) the label's boundary stays. The moved
    surface is built as the zero level of the label's signed distance less the offsets,
    so it is always a closed manifold. This is done ``edge_passes`` times (two), each
    from the surface the last one left: a label more than a voxel off (where it holds a
    disc) comes back over two passes, and one already on the edge moves little.

Every surface is smoothed by Taubin's λ|μ filter (it does not shrink; G. Taubin, "A
signal processing approach to fair surface design", SIGGRAPH 1995,
doi:10.1145/218380.218473), keeps its largest piece and is decimated to at most
``target_faces`` triangles.

Frames: all coordinates are model space (the CT's RAS, mm) through the CT's voxel →
RAS ``affine``; transforms follow the package convention (4×4 float64, column vectors).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.spatial import cKDTree

from ._ctedges import edge_offsets
from .models import MeshError, mesh_edges

__all__ = ["SURFACE_MODES", "BONE_THRESHOLD_HU", "SurfaceOptions", "VertebraSurface", "clean_label",
           "label_surface", "surface_from_volume", "taubin_smooth", "keep_largest_piece"]

SURFACE_MODES = ("label", "threshold", "auto")
BONE_THRESHOLD_HU = 226.0


@dataclass(frozen=True)
class SurfaceOptions:
    """How :func:`label_surface` builds a surface.

    Attributes
    ----------
    mode : {"auto", "label", "threshold"}
        See the module docstring.
    threshold_hu : float
        Bone threshold of ``threshold`` mode, HU.
    step_mm : float
        Grid step of the marching cubes in ``label`` and ``auto`` modes, mm.
    max_shift_voxels : float
        ``auto``: how far (in voxels along the normal) the CT may move the label boundary;
        a segmentation network's boundary is off by up to about a voxel.
    edge_passes : int
        ``auto``: how many times the surface is moved to the edges found along its normals,
        each pass searching from where the last one left it (a label more than
        ``max_shift_voxels`` off, as where it holds a disc, comes back over two).
    smoothing_iterations : int
        Taubin λ|μ steps (pairs) on the final surface.
    target_faces : int
        Decimate to at most this many triangles (0: never).
    """

    mode: str = "auto"
    threshold_hu: float = BONE_THRESHOLD_HU
    step_mm: float = 0.5
    max_shift_voxels: float = 1.0
    edge_passes: int = 2
    smoothing_iterations: int = 10
    target_faces: int = 40000

    def __post_init__(self):
        if self.mode not in SURFACE_MODES:
            raise ValueError(f"mode must be one of {SURFACE_MODES}, got {self.mode!r}")
        if not self.step_mm > 0:
            raise ValueError(f"step_mm must be positive, got {self.step_mm}")
        if not (isinstance(self.edge_passes, int) and self.edge_passes >= 1):
            raise ValueError(f"edge_passes must be a positive integer, got {self.edge_passes!r}")
        if not self.max_shift_voxels >= 0:
            raise ValueError(f"max_shift_voxels must be >= 0, got {self.max_shift_voxels}")
        if self.smoothing_iterations < 0 or self.target_faces < 0:
            raise ValueError("smoothing_iterations and target_faces must be >= 0")


@dataclass(frozen=True)
class VertebraSurface:
    """One vertebra's closed surface and what building it found.

    Attributes
    ----------
    vertices : (n, 3) float64
        Model space (CT RAS), mm.
    faces : (m, 3) int64
        Outward-oriented triangles of one closed, manifold piece.
    mode : str
        The surface mode used.
    pieces_dropped : int
        Pieces dropped from the surface after meshing (stray bits of the label are
        counted by :func:`clean_label` instead).
    refined_fraction : float
        ``auto``: the fraction of the label surface where the CT showed the bone's edge
        (NaN in the other modes).
    median_shift_mm : float
        ``auto``: median absolute move of the label boundary where it was refined, mm
        (NaN in the other modes).
    blur_mm : (float, float)
        ``auto``: the CT's blur (Gaussian SD) across and along the slices that the edges
        were fitted with, mm (NaN in the other modes).
    """

    vertices: np.ndarray
    faces: np.ndarray
    mode: str
    pieces_dropped: int = 0
    refined_fraction: float = float("nan")
    median_shift_mm: float = float("nan")
    blur_mm: tuple = (float("nan"), float("nan"))


# ------------------------------------------------------------------ label cleaning

def clean_label(mask) -> tuple[np.ndarray, np.ndarray]:
    """The label's largest 26-connected piece, its cavities filled.

    Parameters
    ----------
    mask : (nx, ny, nz) bool array

    Returns
    -------
    kept : (nx, ny, nz) bool
    dropped_sizes : (k,) int64
        Voxel counts of the pieces dropped, largest first.

    Raises
    ------
    ValueError
        An empty label.
    """
    mask = np.asarray(mask, dtype=bool)
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    if n == 0:
        raise ValueError("the label is empty")
    sizes = np.bincount(lab.ravel())[1:]
    keep = int(np.argmax(sizes)) + 1
    kept = ndimage.binary_fill_holes(lab == keep)
    dropped = np.sort(np.delete(sizes, keep - 1))[::-1].astype(np.int64)
    return kept, dropped


# ------------------------------------------------------------------ meshes

def taubin_smooth(vertices, faces, *, iterations: int = 10, lamb: float = 0.5,
                  mu: float = -0.53) -> np.ndarray:
    """Taubin λ|μ smoothing with the uniform (umbrella) Laplacian.

    Each iteration is a shrinking step ``λ L`` followed by an inflating step ``μ L``
    (``μ < -λ``): high spatial frequencies (stair steps, voxel noise) are removed while
    the surface keeps its size (pass-band ``k_PB = 1/λ + 1/μ ≈ 0.1``).

    Parameters
    ----------
    vertices : (n, 3) array, mm
    faces : (m, 3) int array
    iterations : int
        λ|μ pairs.

    Returns
    -------
    (n, 3) float64
        Smoothed vertices (faces unchanged).
    """
    V = np.asarray(vertices, dtype=np.float64).copy()
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError("vertices must be (n, 3) and faces (m, 3)")
    if iterations <= 0 or len(F) == 0:
        return V
    n = len(V)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    code = np.unique(np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1]))
    e = np.column_stack([code // n, code % n])
    W = sparse.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(n, n)).tocsr()
    deg = np.asarray(W.sum(axis=1)).ravel()
    deg[deg == 0] = 1.0
    Wn = sparse.diags(1.0 / deg) @ W
    for _ in range(int(iterations)):
        V += lamb * (Wn @ V - V)
        V += mu * (Wn @ V - V)
    return V


def keep_largest_piece(vertices, faces) -> tuple[np.ndarray, np.ndarray, int]:
    """The largest (by enclosed volume) connected piece of a closed mesh, outward.

    Pieces are the connected components of the faces through shared vertices.

    Returns
    -------
    vertices (n, 3) float64, faces (m, 3) int64, pieces_dropped int
    """
    from scipy.sparse.csgraph import connected_components

    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    if len(F) == 0:
        raise ValueError("the surface has no triangles")
    n = len(V)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    G = sparse.coo_matrix((np.ones(len(e), bool), (e[:, 0], e[:, 1])), shape=(n, n))
    k, comp = connected_components(G, directed=False)
    fc = comp[F[:, 0]]
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = np.bincount(fc, weights=np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=k)
    used = np.unique(fc)
    best = used[np.argmax(np.abs(vol[used]))]
    Fk = F[fc == best]
    keep = np.unique(Fk)
    remap = np.full(n, -1, np.int64)
    remap[keep] = np.arange(len(keep))
    Fk = remap[Fk]
    if vol[best] < 0:
        Fk = Fk[:, ::-1].copy()
    return V[keep], Fk, len(used) - 1


def _marching_cubes(field, origin, step):
    """Closed surface of ``field < 0`` (padded with positive values), outward faces."""
    from skimage.measure import marching_cubes

    pad = np.pad(field.astype(np.float32), 1, constant_values=np.float32(max(float(field.max()), 1.0)))
    if not (pad < 0).any():
        raise ValueError("the solid is empty")
    V, F, _, _ = marching_cubes(pad, level=0.0, spacing=(step,) * 3, allow_degenerate=False)
    V = V - step + np.asarray(origin, float)
    F = F[:, ::-1]            # skimage's faces point toward increasing values: turn them outward
    return V.astype(np.float64), F.astype(np.int64)


def _decimate(V, F, target_faces):
    """Quadric decimation to about ``target_faces``, kept only when it stays closed."""
    import fast_simplification
    import trimesh

    if not target_faces or len(F) <= target_faces:
        return V, F
    Vd, Fd = fast_simplification.simplify(V.astype(np.float32), F.astype(np.int32),
                                          target_reduction=1.0 - target_faces / len(F))
    m = trimesh.Trimesh(np.asarray(Vd, float), np.asarray(Fd, np.int64), process=True)
    m.update_faces(m.nondegenerate_faces())
    m.remove_unreferenced_vertices()
    try:
        if not m.is_watertight:
            raise MeshError("open")
        mesh_edges(m.faces)
    except MeshError:
        return V, F
    if m.volume < 0:
        m.invert()
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _vertex_normals(V, F):
    """Area-weighted outward unit normals at the vertices."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], n)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


# ------------------------------------------------------------------ label surfaces

def _signed_distance(mask, spacing):
    """Signed distance (mm, positive outside) at the voxel centres of a binary mask, its
    zero level half-way between inside and outside centres."""
    out = ndimage.distance_transform_edt(~mask, sampling=spacing)
    inn = ndimage.distance_transform_edt(mask, sampling=spacing)
    return (out - inn).astype(np.float32)


def _resample(vol, A_vol, origin, step, shape, *, cval=0.0):
    """``vol`` (voxel index -> model by ``A_vol``) at the nodes of an isotropic grid
    (``origin + step * index``), trilinear; ``cval`` outside."""
    Ainv = np.linalg.inv(A_vol)
    M = Ainv[:3, :3] * step
    off = Ainv[:3, :3] @ np.asarray(origin, float) + Ainv[:3, 3]
    return ndimage.affine_transform(np.asarray(vol, np.float32), M, offset=off, output_shape=tuple(shape),
                                    order=1, mode="constant", cval=cval)


def _fine_grid(mask, A, step, margin_mm):
    """Origin and shape (model space) of an isotropic grid around a mask's bounding box."""
    idx = np.argwhere(mask)
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], float)
    lo_i, hi_i = idx.min(0) - 0.5, idx.max(0) + 0.5
    pts = lo_i + corners * (hi_i - lo_i)
    P = pts @ A[:3, :3].T + A[:3, 3]
    lo = P.min(0) - margin_mm
    hi = P.max(0) + margin_mm
    shape = tuple(np.ceil((hi - lo) / step).astype(int) + 1)
    return lo, shape


def label_surface(hu, affine, mask, *, others=None, options: SurfaceOptions = SurfaceOptions()
                  ) -> VertebraSurface:
    """A vertebra's closed surface from its label (and, in ``auto`` mode, the CT).

    Parameters
    ----------
    hu : (nx, ny, nz) array
        CT values, HU (unused in ``label`` mode).
    affine : (4, 4) array
        Voxel index -> model space (RAS mm).
    mask : (nx, ny, nz) bool array
        This vertebra's label, already cleaned (:func:`clean_label`).
    others : (nx, ny, nz) bool array, optional
        The other structures' labels: the surface does not grow into them.
    options : SurfaceOptions

    Returns
    -------
    VertebraSurface

    Raises
    ------
    ValueError
        Shapes that disagree, an empty label, or (``threshold`` mode) no bone above the
        threshold.
    """
    hu = np.asarray(hu, dtype=np.float32)
    A = np.asarray(affine, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if hu.ndim != 3 or A.shape != (4, 4):
        raise ValueError("hu must be 3-D and affine 4x4")
    if mask.shape != hu.shape:
        raise ValueError(f"mask shape {mask.shape} differs from the volume's {hu.shape}")
    if others is not None:
        others = np.asarray(others, dtype=bool)
        if others.shape != hu.shape:
            raise ValueError(f"others shape {others.shape} differs from the volume's {hu.shape}")
    if not mask.any():
        raise ValueError("the label is empty")
    hu, A, mask, others = _crop(hu, A, mask, others, margin_mm=2.0 * options.max_shift_voxels
                                * float(np.sqrt((A[:3, :3] ** 2).sum(axis=0)).max()) + 8.0)
    if options.mode == "threshold":
        region = ndimage.binary_dilation(mask, iterations=2)
        if others is not None:
            region &= ~(others & ~mask)
        V, F = surface_from_volume(hu, A, mask=region, threshold=options.threshold_hu, target_faces=0)
        V, F, dropped = keep_largest_piece(V, F)
        V = taubin_smooth(V, F, iterations=options.smoothing_iterations)
        V, F = _decimate(V, F, options.target_faces)
        return VertebraSurface(V, F, "threshold", dropped)

    spacing = np.sqrt((A[:3, :3] ** 2).sum(axis=0))
    step = float(options.step_mm)
    max_shift = float(options.max_shift_voxels) * float(spacing.max())
    sdf = _signed_distance(mask, spacing)
    lo, shape = _fine_grid(mask, A, step, margin_mm=2.0 * spacing.max() + max_shift + 2.0 * step)
    far = float(2.0 * spacing.max() + max_shift + 4.0)
    field = _resample(np.minimum(sdf, far), A, lo, step, shape, cval=far)
    field = ndimage.gaussian_filter(field, 0.35 * spacing.min() / step, truncate=2.5)
    if others is not None and (others & ~mask).any():
        # only the sign of the others' field matters where it bounds this one: +far outside
        # them, -far inside, crossing half-way between voxel centres
        oth = _resample(np.where(others & ~mask, -far, far).astype(np.float32), A, lo, step, shape, cval=far)
    else:
        oth = None
    refined, med, blur = float("nan"), float("nan"), (float("nan"), float("nan"))
    if options.mode == "auto":
        for k in range(options.edge_passes):
            V0, F0 = _marching_cubes(np.maximum(field, -oth) if oth is not None else field, lo, step)
            V0, F0, _ = keep_largest_piece(V0, F0)
            V0 = taubin_smooth(V0, F0, iterations=5)
            N0 = _vertex_normals(V0, F0)
            shift, weight, blur = edge_offsets(hu, A, V0, N0, max_shift_voxels=options.max_shift_voxels,
                                               others=others)
            fitted = np.isfinite(shift)
            D, r_k, m_k = _smooth_offsets(V0, V0[fitted], shift[fitted], weight[fitted])
            if k == 0:                       # what the CT showed of the label's own surface
                refined, med = r_k, m_k
            field = _shifted_field(field, lo, step, V0, N0, D, band=float(np.abs(D).max()) + 3.0 * step)
    if oth is not None:
        field = np.maximum(field, -oth)
    V, F, dropped = _final_mesh(field, lo, step, options)
    return VertebraSurface(V, F, options.mode, dropped, refined, med, blur)


def _final_mesh(field, origin, step, options):
    """The smoothed largest piece of ``field < 0``, meshed on a grid coarse enough for
    ``options.target_faces`` (marching cubes is always manifold; quadric decimation can
    pinch thin parts, so it only trims what is still over the target)."""
    V, F = _marching_cubes(field, origin, step)
    V, F, dropped = keep_largest_piece(V, F)
    target = options.target_faces
    if target and len(F) > target:
        coarse = step * np.sqrt(len(F) / target) * 1.05
        shape = tuple(np.floor((np.array(field.shape) - 1) * step / coarse).astype(int) + 1)
        g = ndimage.affine_transform(field, np.eye(3) * (coarse / step), output_shape=shape, order=1,
                                     mode="nearest")
        V, F = _marching_cubes(g, origin, coarse)
        V, F, dropped = keep_largest_piece(V, F)
    V = taubin_smooth(V, F, iterations=options.smoothing_iterations)
    V, F = _decimate(V, F, target)
    return V, F, dropped


def _crop(hu, A, mask, others, *, margin_mm):
    """The volumes cut to the mask's bounding box and ``margin_mm``, and the cut's affine."""
    spacing = np.sqrt((A[:3, :3] ** 2).sum(axis=0))
    m = np.ceil(margin_mm / spacing).astype(int)
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(0) - m, 0)
    hi = np.minimum(idx.max(0) + m + 1, mask.shape)
    sl = tuple(slice(a, b) for a, b in zip(lo, hi))
    Ac = A.copy()
    Ac[:3, 3] = A[:3, :3] @ lo + A[:3, 3]
    return hu[sl], Ac, mask[sl], (None if others is None else others[sl])


def _smooth_offsets(V, S, shift, weight, *, radius_mm: float = 2.5, min_weight: float = 0.5):
    """Offsets measured at surface points ``S`` averaged onto the vertices ``V`` with a
    Gaussian of ``radius_mm``, weighted by how well each point matched; where little of
    the surface nearby matched, the offset fades to zero (the label's boundary stays).

    Returns
    -------
    D : (n,) float64
        Offset at each vertex along its outward normal, mm.
    refined_fraction : float
        Fraction of the points with a trusted match.
    median_shift_mm : float
        Median absolute offset of those points, mm.
    """
    w = np.nan_to_num(np.asarray(weight, float), nan=0.0)
    s = np.nan_to_num(np.asarray(shift, float), nan=0.0)
    if len(S) == 0:
        return np.zeros(len(V)), float("nan"), float("nan")
    pairs = cKDTree(V).sparse_distance_matrix(cKDTree(S), 2.0 * radius_mm, output_type="ndarray")
    K = sparse.csr_matrix((np.exp(-0.5 * pairs["v"] ** 2 / radius_mm ** 2), (pairs["i"], pairs["j"])),
                          shape=(len(V), len(S)))
    num = K @ (w * s)
    den = K @ w
    mass = K @ np.ones(len(S))
    frac = den / np.maximum(mass, 1e-12)                # local share of well-matched surface
    D = np.where(den > 0, num / np.maximum(den, 1e-12), 0.0) * np.clip(frac / min_weight, 0.0, 1.0)
    good = w > 0
    refined = float(good.mean())
    med = float(np.median(np.abs(s[good]))) if good.any() else float("nan")
    return D, refined, med


def _shifted_field(field, origin, step, V, N, D, *, band):
    """The zero level of ``field`` moved outward by ``D`` (mm, per vertex of its surface
    ``V`` with normals ``N``): near the surface the field is replaced by its signed
    distance to the surface (point-to-plane to the nearest vertex) less the nearest
    vertex's offset."""
    near = np.abs(field) < band
    idx = np.argwhere(near)
    P = origin + idx * step
    tree = cKDTree(V)
    _, nn = tree.query(P)
    dist = ((P - V[nn]) * N[nn]).sum(1)
    out = field.copy()
    out[near] = (dist - D[nn]).astype(np.float32)
    return out


# ------------------------------------------------------------------ threshold surfaces

def surface_from_volume(hu, affine, *, mask=None, threshold: float = BONE_THRESHOLD_HU,
                        target_faces: int = 40000, min_part_fraction: float = 0.02):
    """Threshold and marching-cubes surface of the bone in a volume (the paper's way).

    Parameters
    ----------
    hu : (nx, ny, nz) array
        CT values (HU).
    affine : (4, 4) array
        Voxel index -> model space (RAS mm).
    mask : (nx, ny, nz) bool array, optional
        Where this vertebra may be (its label); bone outside it is ignored.
    threshold : float
        Bone threshold, HU.
    target_faces : int
        Decimate to at most this many triangles (0: never).
    min_part_fraction : float
        Connected bone parts smaller than this fraction of the largest are dropped.

    Returns
    -------
    vertices (n, 3) float64, faces (m, 3) int64
        A closed, outward-oriented surface in model space (possibly of several pieces).

    Raises
    ------
    ValueError
        No bone above the threshold.
    """
    import trimesh
    from skimage.measure import marching_cubes

    hu = np.asarray(hu, dtype=np.float32)
    A = np.asarray(affine, dtype=np.float64)
    if hu.ndim != 3 or A.shape != (4, 4):
        raise ValueError("hu must be 3-D and affine 4x4")
    bone = hu > threshold
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != hu.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the volume's {hu.shape}")
        bone &= mask
    lab, n = ndimage.label(bone, structure=np.ones((3, 3, 3)))
    if n == 0:
        raise ValueError(f"no voxel above {threshold} HU")
    sizes = ndimage.sum(bone, lab, index=np.arange(1, n + 1))
    keep_ids = 1 + np.flatnonzero(sizes >= min_part_fraction * sizes.max())
    keep = np.isin(lab, keep_ids)
    filled = ndimage.binary_fill_holes(keep)
    low = np.float32(threshold - 500.0)
    vals = np.where(keep, hu, np.minimum(hu, low))
    vals = np.where(filled & ~keep, np.float32(threshold + 200.0), vals)
    if mask is not None:
        vals = np.where(mask | filled, vals, np.minimum(vals, low))
    vals = np.pad(vals, 1, constant_values=low)
    V, F, _, _ = marching_cubes(vals, level=threshold, allow_degenerate=False)
    V = (V - 1.0) @ A[:3, :3].T + A[:3, 3]
    mesh = trimesh.Trimesh(V, F, process=True)
    if mesh.volume < 0:
        mesh.invert()
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    if target_faces and len(F) > target_faces:
        V, F = _decimate(V, F, target_faces)
    return V, F
