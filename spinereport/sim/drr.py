"""Digitally reconstructed radiographs through the simulated subject.

Each pixel's value is the line integral of the linear attenuation coefficient
(1/mm) along its ray, from the source to the detector, through

* the bone sub-volumes (:class:`~spinereport.sim.volume.SubVolume`), each placed in the
  world by a 4×4 map from its CT space to the world; marched at ``step_mm`` with
  trilinear interpolation of ``mu = mu_water * (HU - hu_soft) / 1000`` (the bone's excess
  over the soft tissue it displaces);
* analytic solids (:class:`Solid`): vertical elliptic cylinders capped in Z (torso,
  neck), ellipsoids (head, lungs with a negative excess, steel balls), exact chords;
* closed triangle meshes (:func:`add_mesh`): the exact length of each pixel's ray
  inside the mesh, found row by row (every image row is a plane through the source, in
  both camera models), so the cost is the mesh's projected area, not the image's.

Rays come from the cameras of :mod:`spinereport.geometry` and follow the contract:

``EOSView``
    every row is an independent horizontal fan: frontal rays from ``(0, -d, Z)`` to
    ``((c - c_f) s_col, SDD - d, Z)``, lateral from ``(-d, 0, Z)`` to
    ``(SDD - d, (c - c_l) s_col, Z)``, with ``Z = (H - 1 - r) s_row``;
``PinholeView``
    from the camera centre ``C`` along ``M^-1 [c, r, 1]`` (``P = [M | p4]``).

Pixel ``[column, row]`` values are stored at ``image[row, column]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ..geometry import EOSView, PinholeView

__all__ = ["MU_WATER_PER_MM", "Solid", "RayGeometry", "ray_geometry", "line_integrals",
           "add_solids", "add_volume", "add_mesh", "crop_camera", "upsample", "radiograph"]

#: Linear attenuation of water at an effective energy of about 60 keV, 1/mm.
MU_WATER_PER_MM = 0.0206


@dataclass(frozen=True)
class Solid:
    """An analytic solid of uniform attenuation.

    ``kind`` is ``"ellipsoid"`` (``centre``, semi-axes ``radii``) or ``"cylinder"``
    (vertical elliptic cylinder: ``centre`` x, y, semi-axes ``radii`` x, y, capped to
    ``z_range``). ``mu`` is its attenuation (1/mm) added to what is already there (negative
    for lungs in soft tissue). World mm.
    """

    kind: str
    centre: tuple
    radii: tuple
    mu: float
    z_range: tuple = (0.0, 0.0)

    def __post_init__(self):
        if self.kind not in ("ellipsoid", "cylinder"):
            raise ValueError(f"kind must be 'ellipsoid' or 'cylinder', got {self.kind!r}")


@dataclass(frozen=True)
class RayGeometry:
    """A camera reduced to numbers for the ray kernels.

    ``mode`` 0 EOS frontal, 1 EOS lateral, 2 pinhole; ``par`` = (c_centre, H, s_row, s_col,
    SDD, d) for EOS; ``minv`` (3, 3) and ``centre`` (3,) for the pinhole.
    """

    mode: int
    par: np.ndarray
    minv: np.ndarray
    centre: np.ndarray


def ray_geometry(camera) -> RayGeometry:
    """The :class:`RayGeometry` of an :class:`EOSView` or a :class:`PinholeView`."""
    if isinstance(camera, EOSView):
        par = np.array([camera.center_column, camera.height, camera.spacing_mm[0],
                        camera.spacing_mm[1], camera.source_to_detector_mm,
                        camera.source_to_isocenter_mm], float)
        return RayGeometry(0 if camera.view == "frontal" else 1, par, np.eye(3), np.zeros(3))
    if isinstance(camera, PinholeView):
        M = camera.P[:, :3]
        return RayGeometry(2, np.zeros(6), np.linalg.inv(M), camera.center)
    raise ValueError(f"unsupported camera {type(camera).__name__}")


@numba.njit(cache=True, inline="always")
def _ray(mode, par, minv, cen, c, r):
    """Source point and unit direction of the ray through pixel (c, r)."""
    if mode == 2:
        sx, sy, sz = cen[0], cen[1], cen[2]
        dx = minv[0, 0] * c + minv[0, 1] * r + minv[0, 2]
        dy = minv[1, 0] * c + minv[1, 1] * r + minv[1, 2]
        dz = minv[2, 0] * c + minv[2, 1] * r + minv[2, 2]
    else:
        cc, H, s_row, s_col, sdd, d = par[0], par[1], par[2], par[3], par[4], par[5]
        z = (H - 1.0 - r) * s_row
        u = (c - cc) * s_col
        if mode == 0:
            sx, sy, sz = 0.0, -d, z
            dx, dy, dz = u, sdd, 0.0
        else:
            sx, sy, sz = -d, 0.0, z
            dx, dy, dz = sdd, u, 0.0
    n = np.sqrt(dx * dx + dy * dy + dz * dz)
    return sx, sy, sz, dx / n, dy / n, dz / n


def _march_py(mode, par, minv, cen, r0, r1, c0, c1, vol, W2I, step, out):
    nx, ny, nz = vol.shape
    for r in numba.prange(r0, r1):
        for c in range(c0, c1):
            sx, sy, sz, dx, dy, dz = _ray(mode, par, minv, cen, float(c), float(r))
            # to voxel index space
            px = W2I[0, 0] * sx + W2I[0, 1] * sy + W2I[0, 2] * sz + W2I[0, 3]
            py = W2I[1, 0] * sx + W2I[1, 1] * sy + W2I[1, 2] * sz + W2I[1, 3]
            pz = W2I[2, 0] * sx + W2I[2, 1] * sy + W2I[2, 2] * sz + W2I[2, 3]
            qx = W2I[0, 0] * dx + W2I[0, 1] * dy + W2I[0, 2] * dz
            qy = W2I[1, 0] * dx + W2I[1, 1] * dy + W2I[1, 2] * dz
            qz = W2I[2, 0] * dx + W2I[2, 1] * dy + W2I[2, 2] * dz
            t0, t1 = -1e30, 1e30
            ok = True
            for p, q, nn in ((px, qx, nx), (py, qy, ny), (pz, qz, nz)):
                if abs(q) < 1e-12:
                    if p < 0.0 or p > nn - 1.0:
                        ok = False
                else:
                    a = (0.0 - p) / q
                    b = (nn - 1.0 - p) / q
                    if a > b:
                        a, b = b, a
                    t0 = max(t0, a)
                    t1 = min(t1, b)
            if not ok or t1 <= t0:
                continue
            acc = 0.0
            t = t0 + 0.5 * step
            while t < t1:
                x = px + t * qx
                y = py + t * qy
                z = pz + t * qz
                i = min(max(int(x), 0), nx - 2)
                j = min(max(int(y), 0), ny - 2)
                k = min(max(int(z), 0), nz - 2)
                fx, fy, fz = x - i, y - j, z - k
                v00 = vol[i, j, k] * (1 - fx) + vol[i + 1, j, k] * fx
                v10 = vol[i, j + 1, k] * (1 - fx) + vol[i + 1, j + 1, k] * fx
                v01 = vol[i, j, k + 1] * (1 - fx) + vol[i + 1, j, k + 1] * fx
                v11 = vol[i, j + 1, k + 1] * (1 - fx) + vol[i + 1, j + 1, k + 1] * fx
                acc += (v00 * (1 - fy) + v10 * fy) * (1 - fz) + (v01 * (1 - fy) + v11 * fy) * fz
                t += step
            out[r, c] += acc * step


def _solids_py(mode, par, minv, cen, r0, r1, c0, c1, kinds, S, out, sub):
    for r in numba.prange(r0, r1):
        for c in range(c0, c1):
            acc = 0.0
            for a in range(sub):
                for b in range(sub):
                    cc = c + (a + 0.5) / sub - 0.5
                    rr = r + (b + 0.5) / sub - 0.5
                    sx, sy, sz, dx, dy, dz = _ray(mode, par, minv, cen, cc, rr)
                    for q in range(kinds.shape[0]):
                        ex, ey, ez = S[q, 0], S[q, 1], S[q, 2]
                        ax, ay, az = S[q, 3], S[q, 4], S[q, 5]
                        mu, zlo, zhi = S[q, 6], S[q, 7], S[q, 8]
                        ox, oy = (sx - ex) / ax, (sy - ey) / ay
                        ux, uy = dx / ax, dy / ay
                        if kinds[q] == 0:
                            oz, uz = (sz - ez) / az, dz / az
                        else:
                            oz, uz = 0.0, 0.0
                        A = ux * ux + uy * uy + uz * uz
                        if A < 1e-18:
                            continue
                        B = ox * ux + oy * uy + oz * uz
                        C = ox * ox + oy * oy + oz * oz - 1.0
                        disc = B * B - A * C
                        if disc <= 0.0:
                            continue
                        sq = np.sqrt(disc)
                        t0 = (-B - sq) / A
                        t1 = (-B + sq) / A
                        if kinds[q] == 1:
                            if abs(dz) < 1e-12:
                                if sz < zlo or sz >= zhi:     # half-open: slabs tile
                                    continue
                            else:
                                za = (zlo - sz) / dz
                                zb = (zhi - sz) / dz
                                if za > zb:
                                    za, zb = zb, za
                                t0 = max(t0, za)
                                t1 = min(t1, zb)
                        if t1 > t0:
                            acc += mu * (t1 - t0)
            out[r, c] += acc / (sub * sub)


# Parallel kernels for large pixel boxes, serial ones for small boxes (waking the thread
# pool costs more than a few thousand rays).
_march_par = numba.njit(cache=True, parallel=True)(_march_py)
_march_ser = numba.njit(cache=True)(_march_py)
_solids_par = numba.njit(cache=True, parallel=True)(_solids_py)
_solids_ser = numba.njit(cache=True)(_solids_py)
_SMALL_RAYS = 100_000


def _solids(mode, par, minv, cen, r0, r1, c0, c1, kinds, S, out, sub):
    f = _solids_ser if (r1 - r0) * (c1 - c0) * sub * sub < _SMALL_RAYS else _solids_par
    f(mode, par, minv, cen, r0, r1, c0, c1, kinds, S, out, sub)


def _march(mode, par, minv, cen, r0, r1, c0, c1, vol, W2I, step, out):
    f = _march_ser if (r1 - r0) * (c1 - c0) < _SMALL_RAYS // 10 else _march_par
    f(mode, par, minv, cen, r0, r1, c0, c1, vol, W2I, step, out)


def _solid_table(solids):
    kinds = np.array([0 if s.kind == "ellipsoid" else 1 for s in solids], np.int64)
    S = np.array([[*s.centre, *s.radii, s.mu, *s.z_range] for s in solids], float).reshape(-1, 9)
    if S[:, 3:6][:, :2].min(initial=1.0) <= 0:
        raise ValueError("solid radii must be positive")
    S[kinds == 1, 5] = 1.0
    return kinds, S


def line_integrals(shape) -> np.ndarray:
    """An empty ``(rows, columns)`` float64 image of line integrals."""
    return np.zeros(tuple(int(s) for s in shape), np.float64)


def _bbox(camera, corners, shape, pad=2):
    uv = camera.project(corners)
    if not np.isfinite(uv).all():
        return None
    c0 = max(int(np.floor(uv[:, 0].min())) - pad, 0)
    c1 = min(int(np.ceil(uv[:, 0].max())) + pad + 1, shape[1])
    r0 = max(int(np.floor(uv[:, 1].min())) - pad, 0)
    r1 = min(int(np.ceil(uv[:, 1].max())) + pad + 1, shape[0])
    if c1 <= c0 or r1 <= r0:
        return None
    return r0, r1, c0, c1


def add_solids(image, camera, solids, *, supersample: int = 1) -> None:
    """Add the chords of analytic solids to ``image`` (in place).

    Each solid is rendered over the bounding box of its projection only.

    Parameters
    ----------
    image : (H, W) float64
    camera : EOSView or PinholeView
    solids : sequence of Solid
    supersample : int
        Rays per pixel along each axis (for small objects such as steel balls).
    """
    if supersample < 1:
        raise ValueError("supersample must be at least 1")
    g = ray_geometry(camera)
    for s in solids:
        k, S = _solid_table([s])
        c, rad = np.asarray(s.centre, float), np.asarray(s.radii, float)
        signs = np.array([[i, j, l] for i in (-1, 1) for j in (-1, 1) for l in (-1, 1)], float)
        if s.kind == "ellipsoid":
            corners = c + rad * signs
        else:
            z0, z1 = s.z_range
            corners = np.c_[c[0] + rad[0] * signs[:, 0], c[1] + rad[1] * signs[:, 1],
                            np.where(signs[:, 2] < 0, z0, z1)]
        bb = _bbox(camera, corners, image.shape)
        if bb is not None:
            _solids(g.mode, g.par, g.minv, g.centre, *bb, k, S, image, supersample)


def add_volume(image, camera, mu, affine, world_from_volume, *, step_mm: float = 0.5) -> None:
    """Add the line integrals through one sub-volume to ``image`` (in place).

    Parameters
    ----------
    image : (H, W) float64
    camera : EOSView or PinholeView
    mu : (nx, ny, nz) array
        Attenuation excess, 1/mm.
    affine : (4, 4)
        Voxel index -> volume space (CT mm).
    world_from_volume : (4, 4)
        Volume space -> world (a rigid map).
    step_mm : float
        Marching step along the ray, mm.
    """
    if step_mm <= 0:
        raise ValueError("step_mm must be positive")
    I2W = np.asarray(world_from_volume, float) @ np.asarray(affine, float)
    W2I = np.linalg.inv(I2W)
    n = np.array(mu.shape) - 1
    corners = np.array([[i, j, k, 1.0] for i in (0, n[0]) for j in (0, n[1]) for k in (0, n[2])]) @ I2W.T
    bb = _bbox(camera, corners[:, :3], image.shape)
    if bb is None:
        return
    g = ray_geometry(camera)
    # step in index units along a unit world ray is step_mm (W2I has the scale)
    _march(g.mode, g.par, g.minv, g.centre, *bb, np.ascontiguousarray(mu, np.float32),
           W2I, float(step_mm), image)


@numba.njit(cache=True)
def _mesh_rows(V, F, a_row, b_row, a_col, b_col, src0, zr_a, zr_b, rows_lo, rows_hi, weights, out):
    """Signed ray lengths of a closed, outward-oriented mesh, row by row.

    Row ``r`` is the plane ``a_row . X~ - r b_row . X~ = 0`` through the row's source
    ``src0 + (zr_a + zr_b r) e_z``; a triangle meets it in a segment whose ends lie on
    two of its edges, each computed from the edge's lower-numbered vertex so that
    neighbouring triangles share them exactly. The column ``c`` (pixel centre) of the
    segment's ray is where ``a_col . X~ - c b_col . X~`` vanishes; its distance from
    the source is added where the ray leaves the mesh and subtracted where it enters.
    Columns are taken half-open, ``[min, max)``, so shared ends are counted once.
    ``out`` is ``(channels, H, W)``; channel ``k`` receives ``weights[k]`` times the length.
    """
    nch, H, W = out.shape
    n = V.shape[0]
    ar = np.empty(n)
    br = np.empty(n)
    ac = np.empty(n)
    bc = np.empty(n)
    for k in range(n):
        ar[k] = a_row[0] * V[k, 0] + a_row[1] * V[k, 1] + a_row[2] * V[k, 2] + a_row[3]
        br[k] = b_row[0] * V[k, 0] + b_row[1] * V[k, 1] + b_row[2] * V[k, 2] + b_row[3]
        ac[k] = a_col[0] * V[k, 0] + a_col[1] * V[k, 1] + a_col[2] * V[k, 2] + a_col[3]
        bc[k] = b_col[0] * V[k, 0] + b_col[1] * V[k, 1] + b_col[2] * V[k, 2] + b_col[3]
    ends = np.empty((2, 3))
    endc = np.empty(2)
    for t in range(F.shape[0]):
        r0, r1 = rows_lo[t], rows_hi[t]
        if r1 < r0:
            continue
        i0, i1, i2 = F[t, 0], F[t, 1], F[t, 2]
        # outward normal (unnormalised)
        ux, uy, uz = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
        vx, vy, vz = V[i2, 0] - V[i0, 0], V[i2, 1] - V[i0, 1], V[i2, 2] - V[i0, 2]
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        for r in range(r0, r1 + 1):
            zr = zr_a + zr_b * r
            sx, sy, sz = src0[0], src0[1], src0[2] + zr
            facing = nx * (V[i0, 0] - sx) + ny * (V[i0, 1] - sy) + nz * (V[i0, 2] - sz)
            if facing == 0.0:
                continue
            sign = 1.0 if facing > 0.0 else -1.0
            m = 0
            for e in range(3):
                a = F[t, e]
                b = F[t, (e + 1) % 3]
                if a > b:
                    a, b = b, a
                sa = ar[a] - r * br[a]
                sb = ar[b] - r * br[b]
                if (sa >= 0.0) == (sb >= 0.0):
                    continue
                lam = sa / (sa - sb)
                if m < 2:
                    for q in range(3):
                        ends[m, q] = V[a, q] + lam * (V[b, q] - V[a, q])
                    ga = ac[a] + lam * (ac[b] - ac[a])
                    gb = bc[a] + lam * (bc[b] - bc[a])
                    endc[m] = ga / gb
                m += 1
            if m != 2:
                continue
            lo, hi = (0, 1) if endc[0] <= endc[1] else (1, 0)
            c0 = max(int(np.ceil(endc[lo])), 0)
            c1 = min(int(np.ceil(endc[hi])) - 1, W - 1)
            if c1 < c0 or r < 0 or r >= H:
                continue
            # column function along the segment, linear in the homogeneous coordinates
            pa0 = a_col[0] * ends[0, 0] + a_col[1] * ends[0, 1] + a_col[2] * ends[0, 2] + a_col[3]
            pb0 = a_col[0] * ends[1, 0] + a_col[1] * ends[1, 1] + a_col[2] * ends[1, 2] + a_col[3]
            qa0 = b_col[0] * ends[0, 0] + b_col[1] * ends[0, 1] + b_col[2] * ends[0, 2] + b_col[3]
            qb0 = b_col[0] * ends[1, 0] + b_col[1] * ends[1, 1] + b_col[2] * ends[1, 2] + b_col[3]
            for c in range(c0, c1 + 1):
                ga = pa0 - c * qa0
                gb = pb0 - c * qb0
                den = ga - gb
                if den == 0.0:
                    continue
                lam = ga / den
                px = ends[0, 0] + lam * (ends[1, 0] - ends[0, 0]) - sx
                py = ends[0, 1] + lam * (ends[1, 1] - ends[0, 1]) - sy
                pz = ends[0, 2] + lam * (ends[1, 2] - ends[0, 2]) - sz
                length = sign * np.sqrt(px * px + py * py + pz * pz)
                for k in range(nch):
                    out[k, r, c] += weights[k] * length


def _row_planes(camera):
    """``(a_row, b_row, a_col, b_col, src0, zr_a, zr_b)`` of a camera for :func:`_mesh_rows`."""
    A, B = camera.rational()
    if isinstance(camera, EOSView):
        d = camera.source_to_isocenter_mm
        src0 = np.array([0.0, -d, 0.0]) if camera.view == "frontal" else np.array([-d, 0.0, 0.0])
        s_row = camera.spacing_mm[0]
        zr_a, zr_b = (camera.height - 1) * s_row, -s_row
    elif isinstance(camera, PinholeView):
        src0 = np.asarray(camera.center, float)
        zr_a = zr_b = 0.0
    else:
        raise ValueError(f"unsupported camera {type(camera).__name__}")
    return (np.ascontiguousarray(A[1], float), np.ascontiguousarray(B[1], float),
            np.ascontiguousarray(A[0], float), np.ascontiguousarray(B[0], float), src0, float(zr_a), float(zr_b))


def add_mesh(image, camera, vertices, faces, *, weight=1.0) -> None:
    """Add ``weight`` × the length (mm) of each pixel's ray inside a closed mesh (in place).

    Exact for a closed, consistently outward-oriented triangle mesh (a ray's entries and
    exits pair up); each pixel is sampled at its centre.

    Parameters
    ----------
    image : (H, W) or (channels, H, W) float64
    camera : EOSView or PinholeView
        The case's camera model (world mm -> pixels).
    vertices : (n, 3) array
        World mm.
    faces : (m, 3) int array
        Outward-oriented triangles.
    weight : float or (channels,) array
        Factor on the ray length (an attenuation or a density), per channel.
    """
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError("vertices must be (n, 3) and faces (m, 3)")
    if image.dtype != np.float64 or image.ndim not in (2, 3) or not image.flags.c_contiguous:
        raise ValueError("image must be a C-contiguous (H, W) or (channels, H, W) float64 array")
    out = image[None] if image.ndim == 2 else image
    w = np.atleast_1d(np.asarray(weight, dtype=np.float64))
    if w.shape != (out.shape[0],):
        raise ValueError(f"weight must be a number or one per channel ({out.shape[0]}), got {w.shape}")
    if len(F) == 0:
        return
    H = out.shape[1]
    rows = camera.project(V)[:, 1]
    rt = rows[F]
    lo = np.clip(np.ceil(rt.min(axis=1)), 0, H).astype(np.int64)
    hi = np.clip(np.floor(rt.max(axis=1)), -1, H - 1).astype(np.int64)
    a_row, b_row, a_col, b_col, src0, zr_a, zr_b = _row_planes(camera)
    _mesh_rows(V, F, a_row, b_row, a_col, b_col, src0, zr_a, zr_b, lo, hi, w, out)


def crop_camera(camera, row0: float, col0: float, *, factor: int = 1):
    """The camera of a sub-grid of ``camera``'s pixels: its pixel ``[j, i]`` (column,
    row) is ``camera``'s ``[col0 + factor * j, row0 + factor * i]``."""
    f = int(factor)
    if f < 1:
        raise ValueError("factor must be at least 1")
    if isinstance(camera, EOSView):
        s_row, s_col = camera.spacing_mm
        return EOSView(camera.view, camera.source_to_detector_mm, camera.source_to_isocenter_mm,
                       (camera.center_column - col0) / f, (camera.height - 1 - row0) / f + 1,
                       (s_row * f, s_col * f))
    if isinstance(camera, PinholeView):
        T = np.array([[1.0 / f, 0.0, -col0 / f], [0.0, 1.0 / f, -row0 / f], [0.0, 0.0, 1.0]])
        return PinholeView(T @ camera.P)
    raise ValueError(f"unsupported camera {type(camera).__name__}")


def upsample(coarse, shape, factor: int) -> np.ndarray:
    """Bilinear values at every pixel of a ``shape`` grid from samples ``coarse`` taken
    at every ``factor``-th pixel (``coarse[i, j]`` at row ``factor * i``, column
    ``factor * j``); float32."""
    import cv2

    f = int(factor)
    src = np.ascontiguousarray(coarse, dtype=np.float32)
    if f == 1:
        return src[:shape[0], :shape[1]].copy()
    M = np.array([[1.0 / f, 0.0, 0.0], [0.0, 1.0 / f, 0.0]])
    return cv2.warpAffine(src, M, (int(shape[1]), int(shape[0])), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def radiograph(line_integral, spacing_mm, *, rng, blur_mm: float = 0.3,
               photons: float = 4.0e4, full_scale: float = 12.0) -> np.ndarray:
    """A 16-bit radiograph from line integrals: blur, quantum noise, bone brighter.

    Parameters
    ----------
    line_integral : (H, W) array
        ``∫ mu dl`` per pixel (dimensionless).
    spacing_mm : (float, float)
        ``[s_row, s_col]``, for the blur.
    rng : numpy.random.Generator
    blur_mm : float
        Gaussian detector/focal-spot blur (SD) at the detector, mm.
    photons : float
        Unattenuated photons per pixel (sets the noise).
    full_scale : float
        Line integral that maps to 65535.

    Returns
    -------
    (H, W) uint16
        ``65535 * p / full_scale`` of the noisy line integral ``p``.
    """
    import cv2

    p = np.asarray(line_integral, dtype=np.float32)
    if blur_mm > 0:
        p = cv2.GaussianBlur(p, (0, 0), sigmaX=blur_mm / spacing_mm[1], sigmaY=blur_mm / spacing_mm[0])
    expected = photons * np.exp(-p.astype(np.float64))
    counts = expected + rng.standard_normal(p.shape) * np.sqrt(expected)
    counts = np.maximum(counts, 0.5)
    noisy = -np.log(counts / photons)
    return np.clip(np.rint(noisy / full_scale * 65535.0), 0, 65535).astype(np.uint16)
