"""The clinic world's torso: the skeleton and organs around a standing spine.

:func:`build_torso` makes one simulated patient's torso, as closed triangle meshes in
the world frame, from the spine's standing poses (every level C1-L5) so that the bones
move with the posture:

* **ribs** 1-12 on both sides, each in its own thoracic level's frame: the head at the
  body (at the disc above for ribs 2-9), the neck past the front of the transverse
  process and the tubercle at its tip, the angle, then around the chest, descending,
  to the costal cartilage; cortex and marrow; the **sternum** (manubrium, body,
  xiphoid) on the cartilages' ends;
* the **shoulder girdle and arms**: clavicles, scapulae (blade, spine, acromion,
  coracoid, glenoid) on the back of the chest, humeri and forearms in one of the
  standing arm positions (:data:`ARM_POSITIONS`: arms forward, or hands on the
  clavicles), the scapulae turned upward with the arms;
* the **pelvis** on L5 (the sacrum below it at the lumbosacral angle, the iliac wings
  and crests, ischia, pubic rami, acetabula) and the **femora** (heads, necks,
  trochanters, shafts);
* the **skull** (a shell above C1) and the **mandible**;
* **soft tissue**: the body's outline (skin, a subcutaneous fat layer of the patient's
  own thickness, muscle), arms, neck and head; **lungs** (inside the rib cage, above
  the diaphragm's domes, outside the mediastinum, heart, aorta and spine) with their
  **vessels**; the **trachea** and main bronchi; the **heart**; the abdominal cavity
  with its visceral fat, **liver**, spleen, kidneys, psoas muscles, and gas in the
  stomach and colon.

Each part carries the change it makes to the path lengths of the basis materials of
:mod:`.detector` (water, adipose tissue, cortical bone) against what surrounds it, so
that the line integrals through the torso are sums of exact mesh integrals
(:func:`spinereport.sim.drr.add_mesh`) through the case's own camera model
(:meth:`Torso.line_integrals`). :meth:`Torso.voxelise` gives the same torso as a
labelled CT-like volume (Hounsfield units at 70 keV, partial volume) on any grid.

Shapes are anatomy's proportions at an adult's size, scaled per patient; they are made
to stand where the radiographs' edges and shadows are in the clinic, not to be measured.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..levels import LEVELS

__all__ = ["Part", "Torso", "build_torso", "ARM_POSITIONS", "TISSUES", "increments",
           "hounsfield", "sweep", "ellipsoid_mesh", "implicit_mesh", "box_mesh"]

#: Standing arm positions of a biplanar full-spine acquisition.
ARM_POSITIONS = ("forward", "clavicles")

#: Tissue compositions: path-length fractions of the basis materials (mm of water,
#: adipose tissue and cortical bone at their nominal densities per mm of tissue).
TISSUES = {
    "air": {},
    "fat": {"adipose": 1.0},
    "muscle": {"water": 1.05},
    "blood": {"water": 1.06},
    "lung": {"water": 0.26},
    "cartilage": {"water": 1.10},
    "cortical": {"bone": 0.85, "water": 0.12},
    "cancellous": {"bone": 0.14, "water": 0.55, "adipose": 0.33},
    "marrow": {"water": 0.2, "adipose": 0.78},
    "brain": {"water": 1.04},
    "pmma": {"water": 1.16},
}

_CHANNELS = ("water", "adipose", "bone")


def increments(inside: str | dict, container: str | dict) -> dict:
    """The basis-material change of a part of tissue ``inside`` within ``container``."""
    a = TISSUES[inside] if isinstance(inside, str) else inside
    b = TISSUES[container] if isinstance(container, str) else container
    out = {m: a.get(m, 0.0) - b.get(m, 0.0) for m in _CHANNELS}
    return {m: v for m, v in out.items() if v != 0.0}


def viscera(fat_fraction: float) -> dict:
    """The abdominal cavity's mixture of organs and visceral fat."""
    return {"water": 1.05 * (1.0 - fat_fraction), "adipose": fat_fraction}


def hounsfield(composition: dict, *, energy_kev: float = 70.0) -> float:
    """CT number of a mixture of basis materials at the CT's effective energy."""
    from .detector import mu_per_mm

    mu = sum(v * float(mu_per_mm(m, energy_kev)) for m, v in composition.items())
    return 1000.0 * (mu / float(mu_per_mm("water", energy_kev)) - 1.0)


@dataclass(frozen=True)
class Part:
    """One closed surface of the torso.

    Attributes
    ----------
    name : str
        ``"rib-T7-r"``, ``"lung-l"``, ...
    label : str
        Its kind (``"rib"``, ``"lung"``, ``"scapula"``, ...), for the label volume.
    vertices : (n, 3) float64
        World mm.
    faces : (m, 3) int64
        Outward-oriented triangles.
    delta : dict material -> float
        Change of the basis materials' path fractions inside it (:func:`increments`).
    """

    name: str
    label: str
    vertices: np.ndarray
    faces: np.ndarray
    delta: dict


@dataclass
class Torso:
    """A patient's torso: parts and what was drawn for them."""

    parts: list
    arms: str
    habitus: dict = field(default_factory=dict)

    def line_integrals(self, camera, shape, *, labels=None, factor: int = 1) -> dict:
        """Path lengths (mm at nominal density) of each basis material through the torso.

        Parameters
        ----------
        camera : EOSView or PinholeView
        shape : (H, W)
        labels : set of str, optional
            Only the parts of these labels.
        factor : int
            Sample every ``factor``-th pixel and interpolate the others (the torso's
            shadows are smooth at the CT's sampling; 1 for every pixel).

        Returns
        -------
        dict material -> (H, W) float32, for ``water``, ``adipose`` and ``bone``.
        """
        from .drr import add_mesh, crop_camera, upsample

        f = int(factor)
        cam = crop_camera(camera, 0, 0, factor=f) if f > 1 else camera
        cshape = (int(np.ceil((shape[0] - 1) / f)) + 1, int(np.ceil((shape[1] - 1) / f)) + 1)
        out = np.zeros((len(_CHANNELS), *cshape), np.float64)
        for p in self.parts:
            if labels is not None and p.label not in labels:
                continue
            w = np.array([p.delta.get(m, 0.0) for m in _CHANNELS])
            if np.any(w):
                add_mesh(out, cam, p.vertices, p.faces, weight=w)
        return {m: upsample(out[k], shape, f) for k, m in enumerate(_CHANNELS)}

    def voxelise(self, origin, spacing, shape, *, background: str = "air", supersample: int = 2):
        """The torso as a CT-like volume on a grid (RAS axes, node ``i, j, k`` at
        ``origin + (i, j, k) * spacing``).

        Each part is voxelised at ``supersample`` times the resolution (partial volume)
        and adds its change to the basis materials; the result is converted to
        Hounsfield units at 70 keV (:func:`hounsfield`).

        Returns
        -------
        hu : (nx, ny, nz) float32
        labels : (nx, ny, nz) uint8
            Index + 1 into ``label_names`` of the innermost part at each voxel (0 none).
        label_names : list of str
        """
        from .volume import voxelise

        from .detector import mu_per_mm

        o = np.asarray(origin, float)
        s = np.asarray(spacing, float)
        n = np.asarray(shape, int)
        ss = int(supersample)
        fs = s / ss
        comp = {m: np.zeros(tuple(n), np.float32) for m in _CHANNELS}
        for m, v in TISSUES[background].items():
            comp[m] += v
        names = sorted({p.label for p in self.parts})
        lab = np.zeros(tuple(n), np.uint8)
        best = np.zeros(tuple(n), np.float32)
        for p in self.parts:
            lo = np.maximum(np.floor((p.vertices.min(0) - o) / s).astype(int) - 1, 0)
            hi = np.minimum(np.ceil((p.vertices.max(0) - o) / s).astype(int) + 1, n - 1)
            if (hi < lo).any():
                continue
            m_ = hi - lo + 1
            f_origin = o + lo * s - s / 2 + fs / 2
            occ = voxelise(p.vertices, p.faces, f_origin, fs, ss * m_)
            frac = occ.reshape(m_[0], ss, m_[1], ss, m_[2], ss).mean(axis=(1, 3, 5), dtype=np.float32)
            sl = tuple(slice(a, b + 1) for a, b in zip(lo, hi))
            for mat, v in p.delta.items():
                comp[mat][sl] += v * frac
            # the innermost part: the one of smallest volume covering the voxel's centre
            vol = float(np.prod(p.vertices.max(0) - p.vertices.min(0)))
            take = (frac >= 0.5) & ((best[sl] == 0) | (vol < best[sl]))
            best[sl][take] = vol
            lab[sl][take] = names.index(p.label) + 1
        mu_w = float(mu_per_mm("water", 70.0))
        mu = sum(comp[m] * float(mu_per_mm(m, 70.0)) for m in _CHANNELS)
        hu = (1000.0 * (mu / mu_w - 1.0)).astype(np.float32)
        return hu, lab, names


# ---------------------------------------------------------------- mesh makers

def _oriented(V, F):
    """Faces turned outward (a positive enclosed volume)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0
    return F if vol >= 0 else F[:, ::-1].copy()


def sweep(path, r1, r2, *, up=(0.0, 0.0, 1.0), ring: int = 14, closed: bool = False):
    """A tube: an ellipse (semi-axes ``r1`` along ``up``, ``r2`` across) swept along ``path``.

    Parameters
    ----------
    path : (n, 3) array
        Centre line, world mm (n >= 2).
    r1, r2 : float or (n,) array
        Semi-axes per station.
    up : (3,) or (n, 3) array
        The direction of ``r1`` (made perpendicular to the path).
    ring : int
        Vertices per cross-section.
    closed : bool
        The path is a loop (no caps).

    Returns
    -------
    V (k, 3), F (m, 3): a closed, outward-oriented mesh.
    """
    P = np.asarray(path, float)
    n = len(P)
    r1 = np.broadcast_to(np.asarray(r1, float), (n,))
    r2 = np.broadcast_to(np.asarray(r2, float), (n,))
    T = np.gradient(P, axis=0) if not closed else (np.roll(P, -1, 0) - np.roll(P, 1, 0))
    T = T / np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
    U = np.broadcast_to(np.asarray(up, float), (n, 3))
    N = U - (U * T).sum(1, keepdims=True) * T
    bad = np.linalg.norm(N, axis=1) < 1e-6
    if bad.any():
        alt = np.cross(T[bad], [1.0, 0.0, 0.0])
        alt[np.linalg.norm(alt, axis=1) < 1e-6] = np.cross(T[bad][np.linalg.norm(alt, axis=1) < 1e-6], [0, 1.0, 0])
        N[bad] = alt
    N = N / np.linalg.norm(N, axis=1, keepdims=True)
    B = np.cross(T, N)
    th = 2 * np.pi * np.arange(ring) / ring
    V = (P[:, None, :] + (r1[:, None, None] * np.cos(th)[None, :, None]) * N[:, None, :]
         + (r2[:, None, None] * np.sin(th)[None, :, None]) * B[:, None, :]).reshape(-1, 3)
    i = np.arange(n if closed else n - 1)[:, None]
    k = np.arange(ring)[None, :]
    a = i * ring + k
    b = ((i + 1) % n) * ring + k
    c = ((i + 1) % n) * ring + (k + 1) % ring
    d = i * ring + (k + 1) % ring
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    if not closed:
        c0, c1 = len(V), len(V) + 1
        V = np.vstack([V, P[0], P[-1]])
        kk = np.arange(ring)
        cap0 = np.stack([np.full(ring, c0), kk, (kk + 1) % ring], -1)
        cap1 = np.stack([np.full(ring, c1), (n - 1) * ring + (kk + 1) % ring, (n - 1) * ring + kk], -1)
        F = np.concatenate([F, cap0, cap1])
    return V, _oriented(V, F.astype(np.int64))


def ellipsoid_mesh(centre, radii, *, R=None, n: int = 20):
    """A closed UV-ellipsoid, semi-axes ``radii`` along the columns of ``R``."""
    R = np.eye(3) if R is None else np.asarray(R, float)
    u = np.linspace(0, np.pi, n + 1)[1:-1]
    v = 2 * np.pi * np.arange(2 * n) / (2 * n)
    x = np.sin(u)[:, None] * np.cos(v)[None]
    y = np.sin(u)[:, None] * np.sin(v)[None]
    z = np.cos(u)[:, None] * np.ones_like(v)[None]
    P = np.stack([x, y, z], -1).reshape(-1, 3)
    P = np.vstack([[0, 0, 1.0], P, [0, 0, -1.0]])
    m = 2 * n
    F = []
    for j in range(m):
        F.append((0, 1 + j, 1 + (j + 1) % m))
    for i in range(n - 2):
        for j in range(m):
            a, b = 1 + i * m + j, 1 + i * m + (j + 1) % m
            c, d = a + m, b + m
            F += [(a, c, d), (a, d, b)]
    last = len(P) - 1
    base = 1 + (n - 2) * m
    for j in range(m):
        F.append((last, base + (j + 1) % m, base + j))
    V = (P * np.asarray(radii, float)) @ R.T + np.asarray(centre, float)
    return V, _oriented(V, np.asarray(F, np.int64))


def box_mesh(centre, half, R=None):
    """A closed box of half-sizes ``half`` along the columns of ``R``."""
    R = np.eye(3) if R is None else np.asarray(R, float)
    c = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    V = (c * np.asarray(half, float)) @ R.T + np.asarray(centre, float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)
    return V, _oriented(V, F)


def implicit_mesh(sdf, lo, hi, step: float):
    """The zero level set (negative inside) of ``sdf(P (..., 3)) -> (...)`` between
    ``lo`` and ``hi``, by marching cubes at ``step`` mm; None when empty."""
    from skimage.measure import marching_cubes

    lo = np.asarray(lo, float) - step * 1.013
    hi = np.asarray(hi, float) + step
    n = np.ceil((hi - lo) / step).astype(int) + 1
    axes = [lo[k] + step * np.arange(n[k]) for k in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    d = np.asarray(sdf(P), np.float32)
    d[0], d[-1], d[:, 0], d[:, -1], d[:, :, 0], d[:, :, -1] = 1, 1, 1, 1, 1, 1
    if not (d < 0).any():
        return None
    V, F, _, _ = marching_cubes(d, level=0.0, spacing=(step,) * 3)
    V = V + lo
    return V, _oriented(V, F.astype(np.int64))


def _spline(points, n: int):
    """``n`` points along a smooth curve through ``points`` (chord-length parameter)."""
    from scipy.interpolate import CubicSpline

    P = np.asarray(points, float)
    t = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    cs = CubicSpline(t, P, bc_type="natural")
    return cs(np.linspace(0.0, t[-1], n))


def _ell_sdf(dx, dy, a, b):
    """Distance-like field of an ellipse (negative inside), mm near the boundary."""
    k0 = np.sqrt((dx / a) ** 2 + (dy / b) ** 2)
    k1 = np.sqrt((dx / a ** 2) ** 2 + (dy / b ** 2) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _ellipsoid_sdf(P, c, r, R=None):
    q = P - np.asarray(c, float)
    if R is not None:
        q = q @ np.asarray(R, float)
    r = np.asarray(r, float)
    k0 = np.sqrt(((q / r) ** 2).sum(-1))
    k1 = np.sqrt(((q / r ** 2) ** 2).sum(-1))
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


# ---------------------------------------------------------------- the patient

class _Spine:
    """World poses and shapes of the spine's levels, and curves along it."""

    def __init__(self, poses: dict, vertebrae: dict):
        self.poses = poses
        self.vert = vertebrae
        names = [lv for lv in LEVELS if lv in poses]
        self.names = names
        self.centre = {lv: poses[lv][:3, 3] for lv in names}
        zs = np.array([self.centre[lv][2] for lv in names])
        order = np.argsort(zs)
        self._z = zs[order]
        self._xy = np.array([self.centre[lv][:2] for lv in names])[order]

    def world(self, level, p):
        T = self.poses[level]
        return np.asarray(p, float) @ T[:3, :3].T + T[:3, 3]

    def axis(self, level, k):
        return self.poses[level][:3, k]

    def z(self, level) -> float:
        return float(self.centre[level][2])

    def xy(self, z):
        """The spine's (x, y) at height ``z`` (world), extrapolated flat beyond its ends."""
        z = np.asarray(z, float)
        return np.stack([np.interp(z, self._z, self._xy[:, 0]), np.interp(z, self._z, self._xy[:, 1])], -1)

    def morph(self, level):
        return self.vert[level]


def _mesh_part(name, label, mesh, delta):
    V, F = mesh
    return Part(name, label, np.asarray(V, float), np.asarray(F, np.int64), delta)


def _bone(name, label, outer, inner, *, container="muscle", inner_tissue="cancellous"):
    """A bone's cortex (``outer`` mesh) and core (``inner`` mesh, or None)."""
    parts = [_mesh_part(name, label, outer, increments("cortical", container))]
    if inner is not None:
        parts.append(_mesh_part(name + "-core", label, inner, increments(inner_tissue, "cortical")))
    return parts


def _tube_bone(name, label, path, r1, r2, *, up=(0, 0, 1.0), cortex=1.2, ring=14, inner="cancellous",
               container="muscle"):
    r1, r2 = np.asarray(r1, float), np.asarray(r2, float)
    outer = sweep(path, r1, r2, up=up, ring=ring)
    ri1, ri2 = r1 - cortex, r2 - cortex
    core = None
    if (np.minimum(ri1, ri2) > 0.4).all():
        core = sweep(path, ri1, ri2, up=up, ring=ring)
    return _bone(name, label, outer, core, inner_tissue=inner, container=container)


#: Rib centre-line half-width (lateral semi-axis of its arc), AP semi-axis and descent
#: from head to front, ribs 1-12, mm (adult, before the patient's size).
_RIB_A = np.array([50, 72, 88, 100, 110, 117, 122, 124, 123, 119, 110, 95], float)
_RIB_B = np.array([38, 52, 62, 70, 76, 80, 82, 83, 82, 80, 75, 65], float)
_RIB_DROP = np.array([25, 45, 55, 65, 75, 80, 85, 85, 80, 70, 55, 40], float)
#: Angle (from the back, rad) at which the bony rib ends: 1-7 reach the front, 11-12 float.
_RIB_END = np.array([2.35, 2.45, 2.5, 2.5, 2.5, 2.45, 2.4, 2.3, 2.2, 2.1, 1.75, 1.45])


def _ribs(sp: _Spine, size: float, rng):
    """Ribs, costal cartilages and the sternum. Returns (parts, cage) where ``cage`` is a
    list of (z, x_centre, y_centre, A, B) per rib level for the organs."""
    parts, cage, fronts = [], [], {}
    for k in range(1, 13):
        lv = f"T{k}"
        if lv not in sp.poses:
            continue
        v = sp.morph(lv)
        lm = v.landmarks or {}
        A, B = _RIB_A[k - 1] * size, _RIB_B[k - 1] * size
        drop = _RIB_DROP[k - 1] * size * rng.uniform(0.85, 1.15)
        zs = []
        for s, side in ((1.0, "r"), (-1.0, "l")):
            head = np.asarray(lm.get(f"rib_head_{side}", (s * 12.0, -6.0, 0.0)), float) + [s * 4.0, -1.0, 0.0]
            tip = np.asarray(lm.get(f"tp_tip_{side}", (s * 28.0, -26.0, 5.0)), float)
            tub = tip + [-s * 1.0, 6.0, -2.5]
            xa = abs(tub[0]) + 14.0 + 1.2 * k
            ya = tub[1] - 7.0
            th_a = np.arcsin(min(xa / A, 0.95))
            yc = ya + B * np.cos(th_a)
            th_e = _RIB_END[k - 1] + rng.normal(0.0, 0.04)
            th = np.linspace(th_a, th_e, 14)
            u = (th - th_a) / (th_e - th_a)
            z0 = tub[2] - 2.0
            arc = np.stack([s * A * np.sin(th), yc - B * np.cos(th), z0 - drop * u ** 1.25], -1)
            path = _spline(np.vstack([head, tub, arc]), 48)
            nst = len(path)
            t = np.linspace(0, 1, nst)
            if k == 1:
                r1 = 3.0 + 1.0 * np.minimum(t * 4, 1)
                r2 = 4.0 + 4.0 * np.minimum(t * 4, 1)
            elif k >= 11:
                r1 = 4.0 + 1.5 * np.minimum(t * 4, 1) - 1.5 * t
                r2 = 3.6 * np.ones(nst)
            else:
                r1 = 4.5 + 2.2 * np.minimum(t * 5, 1) - 0.6 * t
                r2 = 4.0 - 0.4 * np.minimum(t * 5, 1)
            up = sp.axis(lv, 2)
            wpath = sp.world(lv, path)
            parts += _tube_bone(f"rib-{lv}-{side}", "rib", wpath, r1 * size ** 0.5, r2 * size ** 0.5, up=up,
                                cortex=1.1, ring=12)
            end_local = path[-1]
            fronts[(k, side)] = (lv, end_local, yc, A, B, th_e, s)
            zs.append(sp.world(lv, arc[len(arc) // 2])[2])
        c = sp.world(lv, [0.0, yc, 0.0])
        cage.append((float(np.mean(zs)), float(c[0]), float(c[1]), A, B))
    # costal cartilages and the sternum
    ster = []
    for k in range(1, 11):
        for side in ("r", "l"):
            if (k, side) not in fronts:
                continue
            lv, end, yc, A, B, th_e, s = fronts[(k, side)]
            if k <= 7:
                th = np.linspace(th_e, np.pi - 0.17, 6)
                rise = np.linspace(0, 4.0 * max(k - 5, 0) + 2.0, 6)
                pts = np.stack([s * A * np.sin(th), yc - B * np.cos(th), end[2] + rise], -1)
                pts[-1, 0] = s * 13.0 * (1.3 if k == 1 else 1.0)
                if side == "r":
                    ster.append((k, sp.world(lv, pts[-1] * [0, 1, 1])))
            else:
                th = np.linspace(th_e, th_e + 0.35, 5)
                pts = np.stack([s * A * np.sin(th), yc - B * np.cos(th), end[2] + np.linspace(0, 22.0, 5)], -1)
            path = _spline(np.vstack([end, pts[1:]]), 10)
            wpath = sp.world(lv, path)
            calc = rng.uniform(0.0, 0.06)
            parts.append(_mesh_part(f"cartilage-{lv}-{side}", "cartilage",
                                    sweep(wpath, 4.5 * size ** 0.5, 3.2 * size ** 0.5, up=sp.axis(lv, 2), ring=10),
                                    increments({"water": 1.10 * (1 - calc), "bone": calc}, "muscle")))
    if len(ster) >= 3:
        ster.sort()
        mid = np.array([p for _, p in ster])
        top = mid[0] + (mid[0] - mid[1]) * 0.8
        bot = mid[-1] + (mid[-1] - mid[-2]) * 1.6
        path = _spline(np.vstack([top, mid, bot]), 30)
        t = np.linspace(0, 1, len(path))
        half_w = (np.where(t < 0.25, 26.0 - 20 * t, 15.0) - 9.0 * np.clip((t - 0.85) / 0.15, 0, 1)) * size
        half_t = (6.5 - 2.5 * np.clip((t - 0.85) / 0.15, 0, 1)) * size
        parts += _tube_bone("sternum", "sternum", path, half_w, half_t, up=sp.axis("T4", 0), cortex=1.0, ring=14)
    return parts, cage, ster


def _cage_surface(cage, z, x):
    """Posterior rib-cage surface (y, world) at height ``z`` and lateral position ``x``."""
    c = np.array(sorted(cage))
    zc, xc, yc, A, B = (np.interp(z, c[:, 0], c[:, j]) for j in range(5))
    sn = np.clip(np.abs(x - xc) / A, 0, 0.99)
    return yc - B * np.cos(np.arcsin(sn))


def _shoulders(sp: _Spine, cage, sternum_pts, size: float, arms: str, rng):
    """Clavicles, scapulae, humeri and forearms, and the arms' soft tissue."""
    parts, soft = [], []
    lv3 = "T3" if "T3" in sp.poses else sp.names[len(sp.names) // 2]
    top = sternum_pts[0][1] if sternum_pts else sp.world(lv3, [0, 110.0, 40.0])
    flex = rng.uniform(40, 70) if arms == "forward" else rng.uniform(30, 50)
    abd = rng.uniform(5, 15) if arms == "forward" else rng.uniform(15, 30)
    up_rot = rng.uniform(12, 22) if arms == "forward" else rng.uniform(18, 30)
    ex, ey, ez = sp.axis(lv3, 0), sp.axis(lv3, 1), sp.axis(lv3, 2)
    for s, side in ((1.0, "r"), (-1.0, "l")):
        def W(p, lv=lv3):
            return sp.world(lv, p)

        G = np.array([s * 132.0, -8.0, 8.0]) * size                  # glenoid, T3 frame
        AC = np.array([s * 152.0, -12.0, 38.0]) * size
        # scapula blade on the back of the chest (T4's frame), turned up about the glenoid
        lv4 = "T4" if "T4" in sp.poses else lv3
        SA = np.array([s * 58.0, 0.0, 40.0]) * size
        IA = np.array([s * 78.0, 0.0, -118.0]) * size
        LA = np.array([s * 118.0, 0.0, 18.0]) * size
        Rs = _rot([0, 1, 0], -s * up_rot)                             # inferior angle swings out
        piv = np.array([s * 125.0, 0.0, 10.0]) * size
        nu, nv = 9, 16
        u = np.linspace(0, 1, nu)[:, None]
        vv = np.linspace(0.04, 1.0, nv)[None, :]
        pts = IA + vv[..., None] * ((1 - u)[..., None] * (SA - IA) + u[..., None] * (LA - IA))
        pts = (pts - piv) @ Rs.T + piv + np.array([s * 10.0, 0, 0])
        wp = sp.world(lv4, pts.reshape(-1, 3)).reshape(nu, nv, 3)
        y_back = _cage_surface(cage, wp[..., 2], wp[..., 0]) - 11.0
        wp[..., 1] = y_back
        half = (1.4 + 2.6 * (u ** 3) + 1.8 * (vv > 0.8)) * np.ones((nu, nv))
        parts += _bone(f"scapula-{side}", "scapula", _sheet(wp, half), None)
        # spine of the scapula, acromion, coracoid and glenoid (T3 frame)
        m_sp = sp.world(lv4, (((SA - IA) * 0.82 + IA) - piv) @ Rs.T + piv + np.array([s * 10.0, 0, 0]))
        m_sp[1] = _cage_surface(cage, m_sp[2], m_sp[0]) - 15.0
        acro_end = W(AC + np.array([0.0, 28.0, 2.0]) * size)
        spine_path = _spline(np.vstack([m_sp, W(AC * 0.5 + G * 0.5 + np.array([0, -18.0, 22.0]) * size),
                                        W(AC), acro_end]), 20)
        parts += _tube_bone(f"scapula-spine-{side}", "scapula", spine_path,
                            np.linspace(4.0, 3.0, 20) * size, np.linspace(6.0, 9.0, 20) * size, up=ez, cortex=1.0)
        parts += _tube_bone(f"coracoid-{side}", "scapula",
                            _spline(np.vstack([W(G + np.array([-s * 10.0, 5.0, 22.0]) * size),
                                               W(G + np.array([-s * 14.0, 30.0, 18.0]) * size),
                                               W(G + np.array([-s * 18.0, 42.0, 10.0]) * size)]), 10),
                            4.5 * size, 4.0 * size, up=ez, cortex=1.0)
        parts += _bone(f"glenoid-{side}", "scapula",
                       ellipsoid_mesh(W(G), np.array([9.0, 13.0, 19.0]) * size, R=np.c_[ex, ey, ez], n=12), None)
        # clavicle: sternoclavicular joint to the acromion, S-shaped
        sc = top + s * 22.0 * size * ex + 6.0 * ez
        ac = W(AC + np.array([-s * 6.0, 6.0, 2.0]) * size)
        mid1 = sc + 0.35 * (ac - sc) + 10.0 * size * ey + 6.0 * ez
        mid2 = sc + 0.75 * (ac - sc) - 8.0 * size * ey + 8.0 * ez
        cpath = _spline(np.vstack([sc, mid1, mid2, ac]), 24)
        parts += _tube_bone(f"clavicle-{side}", "clavicle", cpath, 6.5 * size, 5.0 * size, up=ez, cortex=1.4)
        # humerus in the arm position
        H = W(G + np.array([s * 24.0, 2.0, 0.0]) * size)
        d = (s * np.sin(np.radians(abd)) * ex + np.sin(np.radians(flex)) * np.cos(np.radians(abd)) * ey
             - np.cos(np.radians(flex)) * np.cos(np.radians(abd)) * ez)
        d = d / np.linalg.norm(d)
        L_h = 295.0 * size
        E = H + L_h * d
        parts += _bone(f"humeral-head-{side}", "humerus", ellipsoid_mesh(H, np.full(3, 23.0 * size), n=14),
                       ellipsoid_mesh(H, np.full(3, 21.0 * size), n=14))
        hpath = np.linspace(H + 18.0 * size * d, E, 16)
        t = np.linspace(0, 1, 16)
        r_a = (12.5 - 3.5 * np.sin(np.pi * t) + 8.0 * np.clip((t - 0.8) / 0.2, 0, 1) ** 2) * size
        r_b = (12.5 - 3.5 * np.sin(np.pi * t) - 2.0 * np.clip((t - 0.8) / 0.2, 0, 1)) * size
        side_axis = np.cross(d, ez)
        parts += _tube_bone(f"humerus-{side}", "humerus", hpath, r_a, r_b, up=side_axis, cortex=3.0, inner="marrow")
        # forearm: radius and ulna
        if arms == "forward":
            f = -s * 0.15 * ex + ey + 0.1 * ez
            L_f = 240.0 * size
        else:
            target = sc + 0.45 * (ac - sc) + 12.0 * ey
            f = target - E
            L_f = max(float(np.linalg.norm(f)) - 70.0 * size, 120.0)
        f = f / np.linalg.norm(f)
        lat = np.cross(f, ez)
        lat = lat / max(np.linalg.norm(lat), 1e-9)
        for name, off, r in (("radius", 6.0, 6.5), ("ulna", -6.0, 7.0)):
            a0 = E + off * size * lat + 8.0 * f
            parts += _tube_bone(f"{name}-{side}", "forearm", np.linspace(a0, a0 + L_f * f, 10), r * size,
                                0.85 * r * size, up=ez, cortex=2.0, inner="marrow")
        soft.append((H, E, 44.0 * size, f"arm-{side}"))
        soft.append((E, E + (L_f + 60.0) * f, 34.0 * size, f"forearm-{side}"))
    return parts, soft


def _sheet(mid, half):
    """A closed thick sheet: mid-surface ``mid`` (nu, nv, 3), half-thickness ``half`` (nu, nv)."""
    nu, nv, _ = mid.shape
    du = np.gradient(mid, axis=0)
    dv = np.gradient(mid, axis=1)
    n = np.cross(du, dv)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    top = (mid + half[..., None] * n).reshape(-1, 3)
    bot = (mid - half[..., None] * n).reshape(-1, 3)
    V = np.vstack([top, bot])
    off = nu * nv
    F = []
    idx = np.arange(off).reshape(nu, nv)
    for i in range(nu - 1):
        for j in range(nv - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            F += [(a, b, c), (a, c, d), (a + off, c + off, b + off), (a + off, d + off, c + off)]
    ring = list(idx[:, 0]) + list(idx[-1, 1:]) + list(idx[::-1, -1][1:]) + list(idx[0, ::-1][1:-1])
    for p, q in zip(ring, ring[1:] + ring[:1]):
        F += [(p, q + off, q), (p, p + off, q + off)]
    return V, _oriented(V, np.asarray(F, np.int64))


def _pelvis(sp: _Spine, size: float, rng):
    """Sacrum, coccyx, ilia, ischia, pubic rami, acetabula and femora; and the hip
    centres (world)."""
    parts = []
    L5 = sp.poses["L5"]
    v5 = sp.morph("L5")
    h5 = getattr(v5, "height_mm", 25.0) or 25.0
    disc = getattr(v5, "disc_below_mm", 11.0) or 11.0
    T = L5.copy()
    down = np.eye(4)
    down[:3, 3] = [0.0, 2.0, -(h5 / 2 + disc + 14.0)]
    tilt = np.eye(4)
    tilt[:3, :3] = _rot([1, 0, 0], -rng.uniform(12.0, 22.0))
    Pf = T @ down @ tilt                                      # S1 body centre frame

    def W(p):
        p = np.asarray(p, float)
        return p @ Pf[:3, :3].T + Pf[:3, 3]

    ex, ez = Pf[:3, 0], Pf[:3, 2]
    g = size
    sac = np.array([[0, 0, 14], [0, -4, -10], [0, -12, -40], [0, -24, -68], [0, -38, -90], [0, -50, -104],
                    [0, -58, -120], [0, -56, -136]], float) * g
    path = _spline(W(sac), 30)
    t = np.linspace(0, 1, 30)
    hw = np.interp(t, np.linspace(0, 1, 8), [46, 47, 40, 30, 18, 11, 7, 4]) * g
    ht = np.interp(t, np.linspace(0, 1, 8), [17, 15, 11, 9, 7, 5, 4, 3]) * g
    parts += _tube_bone("sacrum", "sacrum", path, hw, ht, up=ex, cortex=1.2, ring=16)
    hips = {}
    for s, side in ((1.0, "r"), (-1.0, "l")):
        A = np.array([s * 88.0, 42.0, -92.0]) * g                # acetabulum (hip centre)
        hips[side] = W(A)
        psis, topc, asis = (np.array([s * 42.0, -38.0, 12.0]), np.array([s * 128.0, 2.0, 42.0]),
                            np.array([s * 112.0, 58.0, -22.0]))
        notch, mid_b, roof = (np.array([s * 48.0, -22.0, -45.0]), np.array([s * 72.0, 8.0, -66.0]),
                              np.array([s * 84.0, 38.0, -74.0]))
        nu, nv = 14, 10
        u = np.linspace(0, 1, nu)[:, None, None]
        vv = np.linspace(0, 1, nv)[None, :, None]
        crest = (1 - u) ** 2 * psis + 2 * u * (1 - u) * topc + u ** 2 * asis
        bottom = (1 - u) ** 2 * notch + 2 * u * (1 - u) * mid_b + u ** 2 * roof
        mid = bottom + vv * (crest - bottom)
        mid = mid + (s * 10.0 * np.sin(np.pi * vv) * np.sin(np.pi * u)) * np.array([1.0, 0, 0])
        wmid = W(mid.reshape(-1, 3) * g).reshape(nu, nv, 3)
        half = (2.4 + 4.0 * (vv[..., 0] ** 6) + 4.0 * ((1 - vv[..., 0]) ** 4)) * np.ones((nu, nv)) * g
        parts += _bone(f"ilium-{side}", "pelvis", _sheet(wmid, half), None)
        cpath = W(((1 - u[:, 0]) ** 2 * psis + 2 * u[:, 0] * (1 - u[:, 0]) * topc + u[:, 0] ** 2 * asis) * g)
        parts += _tube_bone(f"iliac-crest-{side}", "pelvis", _spline(cpath, 24), 6.5 * g, 5.0 * g, up=ez, cortex=1.2)
        # acetabular ring, ischium, pubic rami
        th = 2 * np.pi * np.arange(20) / 20
        ringp = A + 29.0 * np.stack([np.zeros(20) + s * 6.0 / 29.0, np.cos(th), np.sin(th)], -1)
        parts += _bone(f"acetabulum-{side}", "pelvis", sweep(W(ringp), 7.5 * g, 6.0 * g, up=ex, closed=True), None)
        a0 = A / g
        isch = _spline(W(np.array([a0 + [s * -8, -18, -18], [s * 62, -12, -138], [s * 50, 5, -158],
                                   [s * 28, 38, -150]]) * g), 16)
        parts += _tube_bone(f"ischium-{side}", "pelvis", isch, np.linspace(11, 6, 16) * g, np.linspace(9, 5, 16) * g,
                            up=ex, cortex=1.5)
        pub = _spline(W(np.array([a0 + [s * -12, 14, -6], [s * 35, 78, -104], [s * 6, 88, -118]]) * g), 14)
        parts += _tube_bone(f"pubis-{side}", "pelvis", pub, 8.0 * g, 6.5 * g, up=ez, cortex=1.3)
        pub2 = _spline(W(np.array([[s * 6, 86, -122], [s * 18, 62, -145], [s * 28, 38, -150]]) * g), 10)
        parts += _tube_bone(f"pubis-inf-{side}", "pelvis", pub2, 6.0 * g, 5.0 * g, up=ex, cortex=1.2)
        # femur: head, neck, trochanter, shaft (the shaft nearly vertical in the world)
        Hc = W(A)
        parts += _bone(f"femoral-head-{side}", "femur", ellipsoid_mesh(Hc, np.full(3, 23.0 * g), n=14),
                       ellipsoid_mesh(Hc, np.full(3, 21.0 * g), n=14))
        gt = Hc + np.array([s * 58.0, -6.0, -40.0]) * g
        parts += _tube_bone(f"femoral-neck-{side}", "femur", np.linspace(Hc, gt, 8), 15.0 * g, 13.0 * g,
                            up=[0, 0, 1.0], cortex=2.0)
        parts += _bone(f"trochanter-{side}", "femur", ellipsoid_mesh(gt + [s * 5.0, 0, 8.0], np.array([18, 22, 26.0]) * g,
                                                                    n=12), None)
        shaft_top = gt + np.array([-s * 6.0, 4.0, -25.0])
        shaft_end = shaft_top + np.array([-s * 45.0, 6.0, -330.0]) * g
        parts += _tube_bone(f"femur-{side}", "femur", np.linspace(shaft_top, shaft_end, 12), 14.0 * g, 13.5 * g,
                            up=[1.0, 0, 0], cortex=4.0, inner="marrow")
    return parts, hips, Pf


def _skull(sp: _Spine, size: float):
    parts = []
    lv = "C1" if "C1" in sp.poses else sp.names[0]

    def W(p):
        return sp.world(lv, np.asarray(p, float) * size)

    c = W([0.0, 18.0, 96.0])
    R = sp.poses[lv][:3, :3]
    parts.append(_mesh_part("skull", "skull", ellipsoid_mesh(c, np.array([72.0, 92.0, 82.0]) * size, R=R, n=22),
                            increments({"bone": 0.7, "water": 0.3}, "muscle")))
    parts.append(_mesh_part("skull-inside", "skull", ellipsoid_mesh(c, np.array([65.0, 85.0, 75.0]) * size, R=R, n=22),
                            increments("brain", {"bone": 0.7, "water": 0.3})))
    for s, side in ((1.0, "r"), (-1.0, "l")):
        path = _spline(W([[s * 50, 22, 18], [s * 47, 26, -10], [s * 44, 28, -38], [s * 30, 55, -46],
                          [s * 4, 84, -44]]), 22)
        parts += _tube_bone(f"mandible-{side}", "mandible", path, np.linspace(9, 12, 22) * size,
                            np.linspace(3.5, 6.0, 22) * size, up=sp.axis(lv, 2), cortex=1.8)
    return parts


def _section(sp: _Spine, z, hab, *, hips, fat: bool):
    """Body outline at height ``z`` (world): centre (x, y), semi-axes (a, b); the muscle
    wall's when ``fat`` is False. Above L5 the outline follows the spine (its centre a
    level's ``dy`` in front of the bodies); below, it moves to the hip joints'."""
    hip = np.mean([h for h in hips.values()], axis=0)
    hips_z = float(hip[2])
    keys = [("hip-", hips_z - 140.0), ("hip", hips_z), ("L5", sp.z("L5")), ("L3", sp.z("L3")),
            ("L1", sp.z("L1")), ("T12", sp.z("T12")), ("T8", sp.z("T8")), ("T4", sp.z("T4")),
            ("T1", sp.z("T1")), ("T1+", sp.z("T1") + 18.0), ("C7", sp.z("C7")), ("C4", sp.z("C4")),
            ("C1", sp.z("C1"))]
    #        a     b    dy   fat
    table = {"hip-": (150, 95, -20, 1.2), "hip": (172, 105, -30, 1.3), "L5": (160, 108, 25, 1.3),
             "L3": (148, 112, 20, 1.5), "L1": (148, 112, 22, 1.3), "T12": (153, 116, 22, 1.0),
             "T8": (160, 118, 32, 0.8), "T4": (156, 102, 22, 0.8), "T1": (150, 80, 3, 0.7),
             "T1+": (118, 72, 0, 0.6), "C7": (80, 66, -3, 0.5), "C4": (58, 58, -2, 0.4),
             "C1": (62, 62, 10, 0.4)}
    zs = np.array([k[1] for k in keys])
    vals = np.array([table[k[0]] for k in keys], float)
    order = np.argsort(zs)
    zq = np.asarray(z, float)
    a, b, dy, ff = (np.interp(zq, zs[order], vals[order, j]) for j in range(4))
    a = a * hab["width"]
    b = b * hab["depth"]
    xy = sp.xy(np.maximum(zq, sp.z("L5")))
    # below L5, blend toward the hip joints
    w = np.clip((sp.z("L5") - zq) / max(sp.z("L5") - hips_z, 1.0), 0.0, 1.0)
    xc = (1 - w) * xy[..., 0] + w * hip[0]
    yc = (1 - w) * (xy[..., 1] + dy * hab["depth"]) + w * (hip[1] + dy * hab["depth"])
    if not fat:
        t = hab["fat_mm"] * ff
        a, b = a - t, b - 1.3 * t
    return xc, yc, a, b


def _loft(sections, p_exp=2.3, m: int = 72):
    """A closed mesh through superelliptic sections ``(z, xc, yc, a, b)``."""
    th = 2 * np.pi * np.arange(m) / m
    c, s = np.cos(th), np.sin(th)
    ex = 2.0 / p_exp
    ring = np.stack([np.sign(c) * np.abs(c) ** ex, np.sign(s) * np.abs(s) ** ex], -1)
    V = []
    for z, xc, yc, a, b in sections:
        V.append(np.c_[xc + a * ring[:, 0], yc + b * ring[:, 1], np.full(m, z)])
    V = np.vstack(V)
    n = len(sections)
    F = []
    for i in range(n - 1):
        for k in range(m):
            a0, b0 = i * m + k, i * m + (k + 1) % m
            F += [(a0, b0, b0 + m), (a0, b0 + m, a0 + m)]
    c0, c1 = len(V), len(V) + 1
    V = np.vstack([V, [sections[0][1], sections[0][2], sections[0][0]], [sections[-1][1], sections[-1][2], sections[-1][0]]])
    for k in range(m):
        F.append((c0, (k + 1) % m, k))
        F.append((c1, (n - 1) * m + k, (n - 1) * m + (k + 1) % m))
    return V, _oriented(V, np.asarray(F, np.int64))


def _superellipse_sdf(dx, dy, a, b, p=2.3):
    r = (np.abs(dx / a) ** p + np.abs(dy / b) ** p) ** (1.0 / p)
    return (r - 1.0) * np.minimum(a, b)


def _soft(sp: _Spine, hab, hips, arm_soft, z_bottom, z_top):
    """Skin, fat and muscle of the body, neck, arms and head."""
    parts = []
    hips_z = float(np.mean([h[2] for h in hips.values()]))
    # the head: an ellipsoid above the height where its section covers the neck's, so
    # that neck and head meet without overlapping
    hc = sp.world("C1", [0.0, 28.0, 70.0])
    hr = np.array([78.0, 100.0, 112.0]) * hab["size"]
    z_neck = float(hc[2] - 0.6 * hr[2])
    zz = np.r_[np.arange(z_bottom, z_neck, 8.0), z_neck]
    skin = [(z, *map(float, _section(sp, z, hab, hips=hips, fat=True))) for z in zz]
    musc = [(z, *map(float, _section(sp, z, hab, hips=hips, fat=False))) for z in zz]
    parts.append(_mesh_part("body-fat", "fat", _loft(skin), increments("fat", "air")))
    parts.append(_mesh_part("body-muscle", "muscle", _loft(musc), increments("muscle", "fat")))
    t = np.linspace(-0.6, 0.995, 40)
    head = [(float(hc[2] + u * hr[2]), float(hc[0]), float(hc[1]), float(hr[0] * np.sqrt(1 - u * u)),
             float(hr[1] * np.sqrt(1 - u * u))) for u in t]
    parts.append(_mesh_part("head", "head", _loft(head, p_exp=2.0), increments("muscle", "air")))
    for a, b, r, name in arm_soft:
        path = np.linspace(a, b, 10)
        parts.append(_mesh_part(name + "-fat", "fat", sweep(path, r + hab["fat_mm"] * 0.4, r + hab["fat_mm"] * 0.4,
                                                              ring=20), increments("fat", "air")))
        parts.append(_mesh_part(name + "-muscle", "muscle", sweep(path, r, r, ring=20), increments("muscle", "fat")))
    return parts, skin, musc, hips_z


def _thorax_organs(sp: _Spine, cage, hab, rng):
    """Lungs and their vessels, trachea and bronchi, the heart, and the diaphragm's domes
    (returned as a height function for the abdomen)."""
    parts = []
    size = hab["size"]
    c = np.array(sorted(cage))
    zT1, zT6, zT9 = sp.z("T1"), sp.z("T6"), sp.z("T9")
    dome = {1.0: zT9 + rng.uniform(0, 15), -1.0: zT9 + rng.uniform(-15, 0)}
    xs0, ys0 = sp.xy(zT9)

    def dia(x, y, s):
        """Diaphragm height (world z) under side ``s`` at (x, y)."""
        xd, yd = xs0 + s * 55.0 * size, ys0 + 55.0 * size
        return (dome[s] - 0.0045 * (x - xd) ** 2 / size - 0.004 * (y - yd) ** 2 / size
                - 0.010 * np.maximum(yd - y, 0) ** 2 / size)

    heart_c = np.array([*(sp.xy(zT9 + 5.0) + [-28.0 * size, 82.0 * size]), zT9 + 8.0])
    Rh = _rot([0, 0, 1], 35.0) @ _rot([0, 1, 0], 35.0)
    heart_r = np.array([68.0, 52.0, 58.0]) * size

    def cavity(P):
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        zc, xc, yc, A, B = (np.interp(z, c[:, 0], c[:, j]) for j in range(5))
        top = c[-1, 0]
        # above the first rib the cavity narrows to the apex
        apex = c[-1, 0] + 32.0 * size
        shrink = np.sqrt(np.clip(1.0 - ((z - top) / (apex - top)) ** 2, 0.0, 1.0))
        shrink = np.where(z > top, shrink, 1.0)
        a_in = np.maximum((A - 9.0) * shrink, 1.0)
        b_in = np.maximum((B - 9.0) * shrink, 1.0)
        return np.maximum(_ell_sdf(x - xc, y - yc, a_in, b_in), z - apex)

    def excluded(P):
        """Mediastinum, spine, heart, aorta: negative inside."""
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        xy = sp.xy(z)
        xs, ys = xy[..., 0], xy[..., 1]
        spine = _ell_sdf(x - xs, y - ys + 8.0, 24.0 * size, 30.0 * size)
        post = np.maximum(np.abs(x - xs) - 30.0 * size, y - (ys - 12.0))
        med = np.maximum(_ell_sdf(x - xs + 4.0, y - ys - 40.0 * size, 24.0 * size, 48.0 * size), zT9 - 30.0 - z)
        heart = _ellipsoid_sdf(P, heart_c, heart_r + 3.0, Rh) * 1.0
        aorta = np.maximum(_ell_sdf(x - xs + 20.0 * size, y - ys - 18.0 * size, 14.0, 14.0), z - (zT1 - 40.0))
        arch = _ellipsoid_sdf(P, [*(sp.xy(zT1 - 45.0) + [-18.0 * size, 30.0 * size]), zT1 - 45.0],
                              np.array([28.0, 30.0, 18.0]) * size)
        return np.minimum.reduce([spine, post, med, heart, aorta, arch])

    lungs = {}
    for s, side in ((1.0, "r"), (-1.0, "l")):
        def lung(P, s=s):
            x, y, z = P[..., 0], P[..., 1], P[..., 2]
            xs = sp.xy(z)[..., 0]
            return np.maximum.reduce([cavity(P), -excluded(P), dia(x, y, s) - z, 6.0 - s * (x - xs)])
        xs, ys = sp.xy(zT6)
        lo = np.array([min(xs, xs + s * (c[:, 3].max() + 5)), c[:, 2].min() - c[:, 4].max(), dome[s] - 120.0])
        hi = np.array([max(xs, xs + s * (c[:, 3].max() + 5)), c[:, 2].max() + c[:, 4].max(), c[-1, 0] + 40.0])
        mesh = implicit_mesh(lung, lo, hi, 3.0)
        if mesh is not None:
            parts.append(_mesh_part(f"lung-{side}", "lung", mesh, increments("lung", "muscle")))
            lungs[s] = lung
        # vessels: a tree from the hilum toward the lung's own interior
        if mesh is not None:
            parts += _vessel_tree(lung, mesh[0], np.array([xs + s * 40.0 * size, ys + 30.0 * size, zT6 - 5.0]),
                                  s, side, size, rng)
    # trachea and main bronchi (air)
    c6 = sp.world("C6", [0.0, 22.0, 0.0]) if "C6" in sp.poses else None
    carina = np.array([*(sp.xy(sp.z("T5")) + [0.0, 32.0 * size]), sp.z("T5") + 5.0])
    if c6 is not None:
        tr = _spline(np.vstack([c6, sp.world("T1", [0.0, 30.0, 0.0]), carina]), 16)
        parts.append(_mesh_part("trachea", "airway", sweep(tr, 8.5 * size, 9.5 * size, ring=14), increments("air", "muscle")))
    for s in (1.0, -1.0):
        end = carina + np.array([s * 42.0 * size, 2.0, -22.0])
        parts.append(_mesh_part(f"bronchus-{s:+.0f}", "airway", sweep(np.linspace(carina, end, 6), 5.5 * size, 5.5 * size,
                                                                      ring=10), increments("air", "muscle")))
    parts.append(_mesh_part("heart", "heart", ellipsoid_mesh(heart_c, heart_r, R=Rh, n=20), increments("blood", "muscle")))
    return parts, dia


def _vessel_tree(lung, lung_vertices, hilum, s, side, size, rng, *, generations: int = 5):
    """Pulmonary vessels: tubes branching from the hilum, each branch toward the centre
    of the part of the lung it supplies (a few hundred points drawn inside the lung,
    split between the children along a random direction)."""
    lo, hi = lung_vertices.min(0), lung_vertices.max(0)
    Q = rng.uniform(lo, hi, (6000, 3))
    Q = Q[lung(Q) < -6.0][:600]
    if len(Q) < 20:
        return []
    p = hilum.copy()
    for _ in range(40):                      # step out of the mediastinum into the lung
        if lung(p[None])[0] < -6.0:
            break
        p = p + [s * 3.0, 0.0, 0.0]
    parts = []
    stack = [(p, Q, 7.0 * size, 0)]
    while stack:
        p0, pts, r, gen = stack.pop()
        if gen >= generations or len(pts) < 6 or r < 1.2:
            continue
        axis = rng.normal(0.0, 1.0, 3)
        proj = (pts - pts.mean(0)) @ axis
        groups = [pts[proj < 0], pts[proj >= 0]] if gen > 0 else np.array_split(pts[np.argsort(pts[:, 2])], 3)
        for g in groups:
            if len(g) < 4:
                continue
            target = g.mean(0)
            d = target - p0
            L = min(0.6 * float(np.linalg.norm(d)), 70.0 * size)
            if L < 8.0:
                continue
            p1 = p0 + L * d / np.linalg.norm(d)
            seg = np.linspace(p0, p1, 5)
            if (lung(seg[1:]) > -r).any():
                continue
            parts.append(_mesh_part(f"vessel-{side}-{len(parts)}", "vessel", sweep(seg, r, r, ring=8),
                                    increments("blood", "lung")))
            stack.append((p1, g, r * 0.72, gen + 1))
    return parts


def _abdomen(sp: _Spine, hab, dia, hips_z, musc_sections, rng):
    """The abdominal cavity (visceral fat), liver, spleen, kidneys, psoas muscles and gas."""
    parts = []
    size = hab["size"]
    f = hab["visceral_fat"]
    mix = viscera(f)
    ms = np.array(musc_sections)
    zT12, zL1, zL3, zL5 = sp.z("T12"), sp.z("L1"), sp.z("L3"), sp.z("L5")

    def wall(P):
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        xc, yc, a, b = (np.interp(z, ms[:, 0], ms[:, j]) for j in range(1, 5))
        return _superellipse_sdf(x - xc, y - yc, a - 14.0, b - 14.0)

    def cavity(P):
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        xy = sp.xy(z)
        xs, ys = xy[..., 0], xy[..., 1]
        top = np.where(x > xs, dia(x, y, 1.0), dia(x, y, -1.0)) - 6.0
        spine = _ell_sdf(x - xs, y - ys + 6.0, 30.0 * size, 32.0 * size)
        return np.maximum.reduce([wall(P), z - top, (hips_z - 25.0) - z, -spine, (ys - 12.0) - y])

    xs, ys = sp.xy(zL1)
    lo = np.array([xs - 200.0, ys - 60.0, hips_z - 35.0])
    hi = np.array([xs + 200.0, ys + 200.0, sp.z("T9") + 30.0])
    cav = implicit_mesh(cavity, lo, hi, 4.0)
    if cav is None:
        return parts
    parts.append(_mesh_part("abdomen", "abdomen", cav, increments(mix, "muscle")))

    def inside(c, r):
        return cavity(np.asarray(c, float)[None])[0] < -r

    def organ(name, label, sdf, lo, hi, tissue, step=4.0):
        mesh = implicit_mesh(lambda P: np.maximum(sdf(P), cavity(P) + 2.0), lo, hi, step)
        if mesh is not None:
            parts.append(_mesh_part(name, label, mesh, increments(tissue, mix)))

    lc = np.array([*(sp.xy(zT12) + [70.0 * size, 52.0 * size]), zT12 + 5.0])
    lr = np.array([100.0, 88.0, 78.0]) * size
    organ("liver", "liver", lambda P: _ellipsoid_sdf(P, lc, lr), lc - lr, lc + lr, "blood")
    sc = np.array([*(sp.xy(zT12) + [-92.0 * size, 5.0 * size]), zT12 + 10.0])
    sr = np.array([32.0, 55.0, 62.0]) * size
    organ("spleen", "spleen", lambda P: _ellipsoid_sdf(P, sc, sr), sc - sr, sc + sr, "blood")
    for s, side in ((1.0, "r"), (-1.0, "l")):
        kc = np.array([*(sp.xy(zL1) + [s * 62.0 * size, 2.0]), zL1 - (15.0 if s > 0 else 0.0)])
        kr = np.array([30.0, 24.0, 56.0]) * size
        parts.append(_mesh_part(f"kidney-{side}", "kidney", ellipsoid_mesh(kc, kr, R=_rot([0, 0, 1], s * 20.0), n=14),
                                increments("muscle", mix)))
        pts = []
        for z, dx, dy in ((zT12, 24.0, -4.0), (zL3, 38.0, 2.0), (zL5, 48.0, 12.0), (hips_z + 30.0, 62.0, 40.0)):
            x0, y0 = sp.xy(z)
            pts.append([x0 + s * dx * size, y0 + dy * size, z])
        path = _spline(pts, 16)
        r = np.linspace(9.0, 26.0, 16) * size
        parts.append(_mesh_part(f"psoas-{side}", "muscle", sweep(path, r, 0.8 * r, ring=14), increments("muscle", mix)))
    # gas: the stomach's bubble, the colon's and the small bowel's pockets
    gas = []
    st = np.array([*(sp.xy(zT12) + [-70.0 * size, 68.0 * size]), dia(sp.xy(zT12)[0] - 70.0 * size,
                                                                     sp.xy(zT12)[1] + 68.0 * size, -1.0) - 40.0])
    gas.append((st, np.array([38.0, 30.0, 22.0]) * size * rng.uniform(0.5, 1.2)))
    frame = []
    for z, dx, dy in ((zL5, 72.0, 48.0), (zL1, 78.0, 42.0), (sp.z("L2"), 0.0, 105.0), (zT12 - 20.0, -82.0, 32.0),
                      (sp.z("L4"), -84.0, 30.0), (hips_z + 25.0, -30.0, 62.0)):
        x0, y0 = sp.xy(z)
        frame.append([x0 + dx * size, y0 + dy * size, z])
    colon = _spline(frame, 200)
    for _ in range(rng.poisson(6)):
        c0 = colon[rng.integers(len(colon))] + rng.normal(0, 6.0, 3)
        gas.append((c0, rng.uniform(8.0, 26.0, 3) * size))
    for _ in range(rng.poisson(6)):
        x0, y0 = sp.xy(zL3)
        c0 = np.array([x0, y0 + 70.0 * size, zL3]) + rng.normal(0, [50.0, 25.0, 40.0]) * size
        gas.append((c0, rng.uniform(4.0, 11.0, 3) * size))
    for k, (c0, r) in enumerate(gas):
        if inside(c0, r.max() + 2.0):
            parts.append(_mesh_part(f"gas-{k}", "gas", ellipsoid_mesh(c0, r, n=10), increments("air", mix)))
    return parts


def _background_vertebrae(sp: _Spine, levels):
    """Vertebrae of the patient that the case does not simulate: their meshes."""
    parts = []
    for lv in levels:
        v = sp.morph(lv)
        T = sp.poses[lv]
        V = v.vertices @ T[:3, :3].T + T[:3, 3]
        # a vertebra's cortex and core as the CT phantom has them (1300 and 250 HU)
        parts.append(Part(f"vertebra-{lv}", "vertebra", V, np.asarray(v.faces, np.int64),
                          increments({"bone": 0.72, "water": 0.28}, "muscle")))
        if v.inner is not None:
            Vi = v.inner[0] @ T[:3, :3].T + T[:3, 3]
            parts.append(Part(f"vertebra-{lv}-core", "vertebra", Vi, np.asarray(v.inner[1], np.int64),
                              increments({"bone": 0.12, "water": 0.88}, {"bone": 0.72, "water": 0.28})))
    return parts


def build_torso(poses: dict, vertebrae: dict, *, rng, arms: str = "forward", background_levels=(),
                z_range=None) -> Torso:
    """One simulated patient's torso around a standing spine.

    Parameters
    ----------
    poses : dict level -> (4, 4)
        Anatomical local -> world pose of every level C1-L5 (standing).
    vertebrae : dict level -> :class:`~spinereport.sim.anatomy.Vertebra`
        Every level's surface, landmarks and heights (``realistic_vertebra``).
    rng : numpy.random.Generator
        The patient's size and habitus, the ribs' and arms' variation, the gas.
    arms : {"forward", "clavicles"}
        The standing arm position (:data:`ARM_POSITIONS`).
    background_levels : sequence of str
        Levels to include as bone meshes (those the case does not simulate itself).
    z_range : (float, float), optional
        World heights the body's outline must cover (default: 300 mm below L5 to the
        skull).

    Returns
    -------
    Torso
    """
    if arms not in ARM_POSITIONS:
        raise ValueError(f"arms must be one of {ARM_POSITIONS}, got {arms!r}")
    missing = [lv for lv in LEVELS if lv not in poses or lv not in vertebrae]
    if missing:
        raise ValueError(f"build_torso needs every level C1-L5; missing {missing}")
    sp = _Spine(poses, vertebrae)
    size = float(np.exp(rng.normal(0.0, 0.05)))
    g = float(np.clip(rng.normal(0.0, 1.0), -1.5, 2.0))
    hab = {"size": size, "width": size * (1.0 + 0.07 * g), "depth": size * (1.0 + 0.12 * g),
           "fat_mm": float(np.clip(16.0 + 8.0 * g, 5.0, 40.0)), "visceral_fat": float(np.clip(0.25 + 0.1 * g, 0.08, 0.5)),
           "habitus": g}
    parts = []
    rib_parts, cage, sternum = _ribs(sp, size, rng)
    parts += rib_parts
    sh_parts, arm_soft = _shoulders(sp, cage, sternum, size, arms, rng)
    parts += sh_parts
    pel, hips, _ = _pelvis(sp, size, rng)
    parts += pel
    parts += _skull(sp, size)
    lo = sp.z("L5") - 300.0 if z_range is None else float(z_range[0])
    soft, skin, musc, hips_z = _soft(sp, hab, hips, arm_soft, lo, None)
    parts = soft + parts
    org, dia = _thorax_organs(sp, cage, hab, rng)
    parts += org
    parts += _abdomen(sp, hab, dia, hips_z, musc, rng)
    parts += _background_vertebrae(sp, [lv for lv in LEVELS if lv in set(background_levels)])
    return Torso(parts, arms, hab)
