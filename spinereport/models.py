"""Vertebral surface models and their local frames.

A model arrives in CT space (mm, RAS or LPS axes). The pipeline works with it in its
**local frame** (origin at the vertebral-body centroid, X right, Y anterior, Z cranial),
so a pose ``T`` (4×4, local → world) places it by ``x_world = T[:3, :3] @ x_local + T[:3, 3]``.

Transform convention, stated once for the package: 4×4 float64 homogeneous matrices,
column vectors, translation in ``M[:3, 3]``, composition by matrix product.

Where a case gives no frame for a level, :func:`body_frame` builds one: axes parallel
to the RAS patient axes, origin at the centroid of the vertebral-body part, found as the
largest thick part of the solid. The solid is voxelised (``voxel_mm``), its inner
distance map computed, and the solid *opened* by a ball of radius ``0.7 · R_max``
(``R_max`` the radius of the largest inscribed ball, which lies in the body): the thin
posterior elements, pedicles and processes vanish, the body stays. The origin is the
centroid of the largest connected part of that opening.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from . import _kernels as K
from .interrupt import reraise_if_stopping

__all__ = ["LPS_TO_RAS", "VertebraModel", "BodyPart", "body_part", "body_frame", "mesh_edges", "load_mesh",
           "load_mesh_with_edges", "scale_problem", "VERTEBRA_SIZE_MM"]

#: diag(-1, -1, 1, 1): LPS <-> RAS, its own inverse (a rotation of 180° about Z).
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


class MeshError(ValueError):
    """A model file that cannot serve as a closed vertebral surface."""


def _closed_with_pinches(F) -> bool:
    """Closed but for edges where two sheets meet (four faces, two running each way)."""
    try:
        mesh_edges(F, pair_pinched=True)
    except MeshError:
        return False
    return True


#: A binary STL triangle record.
_STL_TRIANGLE = np.dtype([("normals", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attributes", "<u2")])
#: Vertices closer than this (mm, per coordinate, by rounding) are one vertex, as trimesh merges them.
_MERGE_DIGITS = 8


def _merge_vertices(V32: np.ndarray):
    """Vertices ``V32 (3m, 3)`` float32 of separate triangles merged where their coordinates round
    alike to :data:`_MERGE_DIGITS` decimals, in the order of first occurrence, and the
    faces ``(m, 3)`` over them: the same arrays as trimesh's ``process=True`` gives."""
    V32 = np.ascontiguousarray(V32, dtype=np.float32)
    first, inverse = K.merge_rounded(V32, 10.0 ** _MERGE_DIGITS)
    return V32[first].astype(np.float64), inverse.reshape(-1, 3)


def _binary_stl(path):
    """``(vertices, faces)`` of a binary STL file, merged as trimesh merges them, or None
    when the file is not a (non-empty) binary STL."""
    try:
        data = open(path, "rb").read()
    except OSError:
        return None
    if len(data) < 84:
        return None
    n = int.from_bytes(data[80:84], "little")
    if n == 0 or len(data) - 84 != n * _STL_TRIANGLE.itemsize:
        return None
    tri = np.frombuffer(data, dtype=_STL_TRIANGLE, offset=84, count=n)
    return _merge_vertices(tri["vertices"].reshape(-1, 3))


def load_mesh(path):
    """Read an STL/PLY/OBJ surface and check it.

    A binary STL is read directly (:func:`_binary_stl`: its vertices merged as trimesh
    merges them, the same arrays); anything else with trimesh.

    Returns ``(vertices (n, 3) float64, faces (m, 3) int64)`` in the file's own axes, mm.

    Raises
    ------
    MeshError
        Unreadable, empty, non-finite or open meshes, with the reason. A surface closed
        but for edges where two sheets are pinched together is accepted.
    """
    V, F, _ = load_mesh_with_edges(path)
    return V, F


def load_mesh_with_edges(path):
    """:func:`load_mesh`, and the mesh's edge table (:func:`mesh_edges`) when reading it
    gave it (a binary STL without pinched edges; else None): what
    :attr:`VertebraModel.edges` would compute again."""
    if str(path).lower().endswith(".stl"):
        fast = _binary_stl(path)
        if fast is not None:
            V, F = fast
            if not np.isfinite(V).all():
                raise MeshError("the mesh has non-finite vertex coordinates")
            a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
            if np.einsum("ij,ij->", a, np.cross(b, c)) <= 0:
                F = F[:, ::-1].copy()      # inside-out: turn it the right way
            try:
                return V, F, mesh_edges(F)
            except MeshError:
                pass
            try:
                mesh_edges(F, pair_pinched=True)
            except MeshError:
                e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
                _, counts = np.unique(e[:, 0] * (int(F.max()) + 1) + e[:, 1], return_counts=True)
                raise MeshError(
                    f"the surface is not closed ({len(F)} triangles, {int((counts == 1).sum())} open edges); "
                    "export a closed (watertight) surface") from None
            return V, F, None
    return (*_load_with_trimesh(path), None)


def _load_with_trimesh(path):
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds for garbage files
        reraise_if_stopping(exc)
        raise MeshError(f"cannot read the mesh: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError("the file holds no triangles")
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    if not np.isfinite(V).all():
        raise MeshError("the mesh has non-finite vertex coordinates")
    if not mesh.is_watertight and not _closed_with_pinches(F):
        raise MeshError(
            f"the surface is not closed ({len(mesh.faces)} triangles, "
            f"{int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))} open edges); "
            "export a closed (watertight) surface")
    if mesh.volume <= 0:
        # Inside-out surfaces have negative volume; turn them the right way.
        F = F[:, ::-1].copy()
    return V, F


#: The range of a vertebra's size, mm: the largest side of its bounding box, from a
#: cervical body alone (about 20 mm) to a lumbar vertebra with its transverse processes
#: (about 95 mm), with a margin either way.
VERTEBRA_SIZE_MM = (15.0, 150.0)
#: Units a model file may have been written in by mistake, as mm per unit.
_UNITS = (("metres", 1000.0), ("centimetres", 10.0), ("inches", 25.4), ("micrometres", 0.001))


def scale_problem(vertices) -> str:
    """Why a model's size says it is not a vertebra in millimetres, or "".

    The size is the largest side of the bounding box of ``vertices`` ((n, 3), the file's
    units). Outside :data:`VERTEBRA_SIZE_MM`, the message names the unit that would
    bring it nearest a typical vertebra (60 mm) within the range.
    """
    size = float(np.ptp(np.asarray(vertices, float), axis=0).max())
    lo, hi = VERTEBRA_SIZE_MM
    if lo <= size <= hi:
        return ""
    fits = [(abs(np.log(size * k / 60.0)), unit, size * k) for unit, k in _UNITS if lo <= size * k <= hi]
    guess = ""
    if fits:
        _, unit, mm = min(fits)
        guess = f"; it looks like {unit} (as mm it would be {mm:.0f} mm across)"
    return (f"the model is {size:.3g} across (the largest side of its bounding box), but a vertebra is "
            f"{lo:.0f}-{hi:.0f} mm across{guess}: models must be in millimetres")


def mesh_edges(faces: np.ndarray, *, pair_pinched: bool = False, vertices: np.ndarray | None = None):
    """Unique edges of a closed triangle mesh with the two faces beside each.

    With ``pair_pinched``, an edge shared by four faces (two sheets of the surface pinched
    together, as marching cubes and decimation sometimes leave) is listed twice, once per
    sheet. With ``vertices`` the sheets are told apart geometrically (:func:`_pair_sheets`:
    each pair of faces encloses solid between them, so the silhouette is exact there);
    without, a face running along the edge each way is paired as it comes.

    Returns
    -------
    edges : (k, 2) int64
        Vertex indices.
    edge_faces : (k, 2) int64
        The two faces sharing each edge.

    Raises
    ------
    MeshError
        When an edge is not shared by exactly two faces (or, with ``pair_pinched``, by
        four faces, two running each way).
    """
    F = np.asarray(faces, dtype=np.int64)
    if len(F):
        edges, edge_faces, closed = K.closed_mesh_edges(np.ascontiguousarray(F), int(F.max()) + 1)
        if closed:
            return edges, edge_faces
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fid = np.tile(np.arange(len(F)), 3)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    # edges by (low, high) vertex, stably (as a lexsort of the two would order them)
    nv = int(F.max()) + 1 if len(F) else 1
    code = lo * nv + hi
    order = K.edge_order(lo, hi, nv)
    key, fid, code = np.column_stack([lo, hi])[order], fid[order], code[order]
    same = code[1:] == code[:-1]
    starts = np.flatnonzero(np.r_[True, ~same])
    counts = np.diff(np.r_[starts, len(key)])
    bad = counts != 2
    if pair_pinched and bad.any() and (counts[bad] == 4).all():
        fwd = (e[:, 0] < e[:, 1])[order]            # the face runs along the edge low → high
        edges, pairs = [key[starts[~bad]]], [np.column_stack([fid[starts[~bad]], fid[starts[~bad] + 1]])]
        for s0 in starts[bad]:
            f, d = fid[s0:s0 + 4], fwd[s0:s0 + 4]
            if d.sum() != 2:
                raise MeshError("an edge is shared by four triangles that do not run two each way")
            pair = _pair_sheets(vertices, F, key[s0], f, d) if vertices is not None else None
            pairs.append(pair if pair is not None else np.column_stack([f[d], f[~d]]))
            edges.append(np.repeat(key[s0][None], 2, axis=0))
        return np.concatenate(edges), np.concatenate(pairs)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} edges are not shared by exactly two triangles")
    return key[starts], np.column_stack([fid[starts], fid[starts + 1]])


def _pair_sheets(V, F, edge, f, fwd):
    """The two sheets at a pinched edge: ``(2, 2)`` face pairs, or None if the geometry
    does not say. Around the edge the four faces alternate between the sheets' walls; a
    sheet is two faces next to each other, running along the edge opposite ways, with
    solid between them (behind both outward normals)."""
    a, b = V[edge[0]], V[edge[1]]
    u = b - a
    if not np.linalg.norm(u) > 0:
        return None
    u = u / np.linalg.norm(u)
    e1 = np.cross(u, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 0.1:
        e1 = np.cross(u, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    tri = V[F[f]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    third = tri.sum(axis=1) - a - b
    w = third - a
    theta = np.arctan2(w @ e2, w @ e1)
    o = np.argsort(theta)
    for shift in (0, 1):
        pairs = []
        for k in (0, 2):
            i, j = o[(shift + k) % 4], o[(shift + k + 1) % 4]
            if fwd[i] == fwd[j]:
                break
            span = (theta[j] - theta[i]) % (2 * np.pi)
            mid = theta[i] + span / 2
            m = np.cos(mid) * e1 + np.sin(mid) * e2
            if not (m @ n[i] < 0 and m @ n[j] < 0):
                break
            pairs.append((f[i], f[j]) if fwd[i] else (f[j], f[i]))
        if len(pairs) == 2:
            return np.array(pairs, dtype=np.int64)
    return None


@dataclass
class VertebraModel:
    """One vertebra's closed surface in its local frame.

    Attributes
    ----------
    level : str
    vertices : (n, 3) float64
        Local-frame coordinates, mm.
    faces : (m, 3) int64
        Outward-oriented triangles.
    frame_ct : (4, 4) float64
        The local frame in CT space (RAS), local → CT.
    """

    level: str
    vertices: np.ndarray
    faces: np.ndarray
    frame_ct: np.ndarray = field(default_factory=lambda: np.eye(4))
    @cached_property
    def edges(self):
        """``(edges (k, 2), edge_faces (k, 2))`` as :func:`mesh_edges` gives them, pinched
        edges split into their sheets."""
        return mesh_edges(self.faces, pair_pinched=True, vertices=self.vertices)

    @cached_property
    def radius_mm(self) -> float:
        """Largest distance of a vertex from the local origin, mm."""
        return float(np.sqrt((self.vertices ** 2).sum(axis=1).max()))

    def decimated(self, target_faces: int) -> "VertebraModel":
        """A coarser copy (quadric decimation) for the first stages of a fit."""
        if len(self.faces) <= target_faces:
            return self
        import fast_simplification

        V, F = fast_simplification.simplify(
            self.vertices.astype(np.float32), self.faces.astype(np.int32),
            target_reduction=1.0 - target_faces / len(self.faces))
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        try:
            # decimation leaves the odd edge where two sheets meet; those are split
            edges = mesh_edges(F, pair_pinched=True, vertices=V)
        except MeshError:
            return self
        coarse = VertebraModel(self.level, V, F, self.frame_ct)
        coarse.__dict__["edges"] = edges      # what its ``edges`` would compute again
        return coarse

    def world_vertices(self, pose: np.ndarray) -> np.ndarray:
        """Vertices at ``pose`` (local → world), ``(n, 3)`` mm."""
        return self.vertices @ pose[:3, :3].T + pose[:3, 3]


@dataclass(frozen=True)
class BodyPart:
    """The vertebral-body part of a model's solid, found as :func:`body_frame` says.

    Attributes
    ----------
    part : (nx, ny, nz) bool
        The body part on the solid's voxel grid (padded by two voxels).
    solid : (nx, ny, nz) bool
        The whole solid on the same grid.
    index_to_model : (4, 4) float64
        Voxel index of ``part`` and ``solid`` -> model coordinates (mm).
    centre : (3,) float64
        Centroid of the body part, model mm.
    opening_radius_mm : float
        Radius of the ball that opened the solid, mm.
    pieces : tuple of (float, (3,) array)
        Volume (mm³) and centroid (model mm) of every piece of the opening, largest first
        (the first is ``part``).
    """

    part: np.ndarray
    solid: np.ndarray
    index_to_model: np.ndarray
    centre: np.ndarray
    opening_radius_mm: float
    pieces: tuple = ()

    def grown(self) -> np.ndarray:
        """The body part grown by half the opening's radius, within the solid grown by one
        voxel: the body with the rims that the opening rounds off (same grid)."""
        from scipy import ndimage

        voxel_mm = float(np.linalg.norm(self.index_to_model[:3, 0]))
        grow = max(1, int(np.ceil(0.5 * self.opening_radius_mm / voxel_mm)))
        return ndimage.binary_dilation(self.part, iterations=grow) & ndimage.binary_dilation(self.solid)


def body_part(vertices, faces, *, voxel_mm: float = 1.0) -> BodyPart:
    """The vertebral-body part of a closed surface (see the module docstring).

    Parameters
    ----------
    vertices : (n, 3) array
        Model coordinates, mm.
    faces : (m, 3) array
    voxel_mm : float
        Voxel size of the solid used to find the body.

    Returns
    -------
    BodyPart
    """
    import trimesh
    from scipy import ndimage

    V = np.asarray(vertices, dtype=np.float64)
    mesh = trimesh.Trimesh(V, np.asarray(faces), process=False)
    vox = mesh.voxelized(pitch=voxel_mm).fill()
    solid = np.asarray(vox.matrix, dtype=bool)
    solid = np.pad(solid, 2)
    inner = ndimage.distance_transform_edt(solid)
    r = 0.7 * inner.max()
    seeds = inner >= r
    opened = ndimage.distance_transform_edt(~seeds) <= r
    opened &= solid
    lab, n = ndimage.label(opened)
    # voxel index -> model coordinates through the voxel grid's own transform
    T = np.asarray(vox.transform, dtype=np.float64)
    P = T.copy()
    P[:3, 3] = T[:3, 3] - 2.0 * T[:3, :3].sum(axis=1)      # the padded grid's index 0
    pieces = ()
    if n == 0:
        part = solid
    else:
        sizes = ndimage.sum(opened, lab, index=np.arange(1, n + 1))
        part = lab == (1 + int(np.argmax(sizes)))
        cents = ndimage.center_of_mass(opened, lab, index=np.arange(1, n + 1))
        order = np.argsort(-sizes, kind="stable")
        pieces = tuple((float(sizes[k]) * voxel_mm ** 3, P[:3, :3] @ np.asarray(cents[k]) + P[:3, 3])
                       for k in order)
    idx = np.argwhere(part).astype(np.float64) - 2.0
    centre_vox = idx.mean(axis=0)
    centre = T[:3, :3] @ centre_vox + T[:3, 3]
    return BodyPart(part, solid, P, centre, float(r * voxel_mm), pieces)


def body_frame(vertices, faces, *, voxel_mm: float = 1.0) -> np.ndarray:
    """Local frame of a vertebra whose case gives none (see the module docstring).

    Parameters
    ----------
    vertices : (n, 3) array
        RAS model coordinates, mm.
    faces : (m, 3) array
    voxel_mm : float
        Voxel size of the solid used to find the body.

    Returns
    -------
    (4, 4) float64
        Local → model (RAS): identity rotation, origin at the body centroid.
    """
    F = np.eye(4)
    F[:3, 3] = body_part(vertices, faces, voxel_mm=voxel_mm).centre
    return F
