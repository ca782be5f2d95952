"""Vertebral anatomy for the simulator: closed surfaces in each vertebra's local frame.

Every surface is returned in its **anatomical local frame**: RAS axes of the vertebra
itself (X right, Y anterior, Z cranial), millimetres, origin at the centroid of the
vertebral body. Two sources:

``procedural`` (C1-L5)
    A signed-distance union of simple parts (body with a waist and rounded rims,
    pedicles, laminae, spinous process, transverse processes, superior and inferior
    articular processes; the vertebral foramen cut out; C1 a ring of anterior arch,
    lateral masses and posterior arch, C2 with its dens), sized per level from published
    morphometry and meshed by marching cubes. Dimensions are interpolated between
    anchor levels read (rounded) from:

    * Panjabi MM, Duranceau J, Goel V, Oxland T, Takata K. Cervical human vertebrae:
      quantitative three-dimensional anatomy of the middle and lower regions.
      Spine 1991;16:861-869. doi:10.1097/00007632-199108000-00001
    * Panjabi MM, Takata K, Goel V, et al. Thoracic human vertebrae: quantitative
      three-dimensional anatomy. Spine 1991;16:888-901.
      doi:10.1097/00007632-199108000-00006
    * Panjabi MM, Goel V, Oxland T, et al. Human lumbar vertebrae: quantitative
      three-dimensional anatomy. Spine 1992;17:299-306.
      doi:10.1097/00007632-199203000-00010

    The shapes are caricatures with the right sizes, not anatomy to measure.

``mean-lumbar`` (L2-L5)
    The real mean shapes of Clouthier et al. (J Biomech 2023;146:111421; MIT licence),
    shipped in ``spinereport/data/lumbar-mean-shape/`` and read at run time. Their axes are +x anterior, y lateral,
    +z cranial; they are turned into RAS by the *proper* rotation
    ``(X, Y, Z) = (-y, x, z)`` (det +1, so nothing is mirrored), split into connected
    components and sorted by height (L5 lowest). Their body centroid is found with
    :func:`spinereport.models.body_frame`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..levels import LEVELS, level_index

__all__ = ["Vertebra", "Morphometry", "Shape", "NEUTRAL", "morphometry", "procedural_vertebra",
           "realistic_vertebra", "patient_anatomy", "varied_mean_lumbar", "rib_capsules",
           "mean_lumbar_vertebrae", "PROCEDURAL_LEVELS",
           "MEAN_LUMBAR_LEVELS"]

PROCEDURAL_LEVELS: tuple[str, ...] = LEVELS               # C1 .. L5
MEAN_LUMBAR_LEVELS: tuple[str, ...] = ("L2", "L3", "L4", "L5")


@dataclass(frozen=True)
class Vertebra:
    """A true vertebral surface in its anatomical local frame.

    Attributes
    ----------
    level : str
    vertices : (n, 3) float64
        Local RAS mm, origin at the body centroid.
    faces : (m, 3) int64
        Outward-oriented triangles of a closed surface.
    height_mm : float
        Body height (endplate to endplate) used to stack the spine.
    disc_below_mm : float
        Height of the intervertebral disc below this level.
    inner : ((k, 3), (l, 3)) arrays or None
        The surface of the cancellous core (the cortex's inner side), same frame, where
        known (:func:`realistic_vertebra`).
    landmarks : dict name -> (3,) or None
        Local points the rest of the skeleton attaches to: ``rib_head_r``/``_l`` (the
        costovertebral joints) and ``tp_tip_r``/``_l`` (the transverse processes' tips).
    """

    level: str
    vertices: np.ndarray
    faces: np.ndarray
    height_mm: float
    disc_below_mm: float
    inner: tuple | None = None
    landmarks: dict | None = None


@dataclass(frozen=True)
class Morphometry:
    """Dimensions of one level, mm (``epw`` endplate width, ``epd`` endplate depth,
    ``vbh`` body height, ``scw``/``scd`` canal width/depth, ``pdw``/``pdh`` pedicle width/
    height, ``tpw`` transverse-process span tip to tip, ``spl`` spinous length, ``sp_angle``
    spinous inclination below horizontal (deg), ``disc`` disc height below)."""

    epw: float
    epd: float
    vbh: float
    scw: float
    scd: float
    pdw: float
    pdh: float
    tpw: float
    spl: float
    sp_angle: float
    disc: float


@dataclass(frozen=True)
class Shape:
    """A vertebra's shape beyond its morphometry (:func:`realistic_vertebra`).

    ``waist`` narrowing of the body at mid-height (fraction); ``rim_mm`` rounding of the
    endplates' rims; ``concavity_mm`` depth of the posterior wall's concavity (the
    body's kidney shape); ``heart`` narrowing of the body anteriorly (fraction, the
    thoracic heart shape); ``wedge`` anterior height over posterior, less 1 (negative:
    wedged anteriorly, as thoracic bodies are); ``sp_deg`` extra spinous inclination;
    ``tp_tilt`` extra upward slope of the transverse processes; ``process`` factor on
    the processes' lengths; ``lamina`` factor on the laminae's thickness; ``cortex_mm``
    cortical thickness.
    """

    waist: float = 0.08
    rim_mm: float = 1.5
    concavity_mm: float = 0.0
    heart: float = 0.0
    wedge: float = 0.0
    sp_deg: float = 0.0
    tp_tilt: float = 0.0
    process: float = 1.0
    lamina: float = 1.0
    cortex_mm: float = 1.0


#: The shape of :func:`procedural_vertebra` (today's caricatures).
NEUTRAL = Shape()


# Anchor levels (rounded means from Panjabi 1991 cervical/thoracic, 1992 lumbar; disc
# heights and spinous inclinations from standard anatomy texts).
_ANCHORS = {
    #        epw   epd   vbh   scw   scd   pdw   pdh   tpw   spl  ang  disc
    # C1: no body; epd/vbh size the anterior arch and lateral masses, disc the C1-C2 gap
    "C1": (34.0, 20.0, 12.0, 28.0, 30.0, 7.0, 8.0, 78.0, 6.0, 0.0, 3.0),
    "C2": (17.0, 15.5, 14.0, 23.5, 15.0, 7.5, 8.5, 55.0, 24.0, 15.0, 5.0),
    "C3": (15.5, 15.5, 11.5, 23.5, 14.0, 5.5, 7.0, 48.0, 16.0, 20.0, 5.0),
    "C5": (17.0, 16.0, 11.5, 24.5, 14.0, 5.5, 7.0, 52.0, 18.0, 20.0, 5.5),
    "C7": (20.0, 16.5, 13.5, 23.5, 14.0, 6.0, 7.5, 70.0, 32.0, 30.0, 5.5),
    "T1": (24.5, 16.5, 14.5, 21.5, 15.0, 8.0, 9.5, 72.0, 35.0, 40.0, 5.0),
    "T4": (26.0, 22.0, 17.0, 16.5, 15.0, 5.0, 11.0, 62.0, 38.0, 60.0, 5.0),
    "T8": (30.0, 27.0, 19.5, 16.0, 15.5, 5.5, 12.5, 58.0, 38.0, 60.0, 5.5),
    "T12": (40.0, 31.0, 23.0, 21.0, 17.0, 8.5, 16.0, 52.0, 32.0, 20.0, 8.0),
    "L1": (42.0, 33.5, 24.5, 22.0, 18.0, 9.0, 15.5, 72.0, 30.0, 10.0, 9.0),
    "L3": (45.5, 35.0, 25.0, 23.5, 17.0, 10.5, 14.5, 88.0, 30.0, 5.0, 10.0),
    "L5": (50.0, 35.5, 25.5, 26.0, 17.0, 18.0, 14.0, 86.0, 25.0, 0.0, 11.0),
}


def morphometry(level: str) -> Morphometry:
    """Dimensions of ``level`` (C1-L5), linearly interpolated between anchor levels."""
    i = level_index(level)
    anchors = sorted((level_index(k), np.asarray(v)) for k, v in _ANCHORS.items())
    idx = np.array([a[0] for a in anchors], float)
    vals = np.array([a[1] for a in anchors])
    return Morphometry(*[float(np.interp(i, idx, vals[:, j])) for j in range(vals.shape[1])])


# ------------------------------------------------------------ signed distances

def _ellipsoid(p, c, r):
    q = (p - c) / r
    k0 = np.sqrt((q ** 2).sum(-1))
    k1 = np.sqrt((((p - c) / r ** 2) ** 2).sum(-1))
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _capsule(p, a, b, r1, r2, up=(0.0, 0.0, 1.0)):
    """Distance-like field of a segment a->b swept by an ellipse (semi-axes r1 across,
    r2 along the direction of ``up`` projected off the segment)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ax = b - a
    L = np.linalg.norm(ax)
    e0 = ax / L
    u = np.asarray(up, float) - np.dot(up, e0) * e0
    if np.linalg.norm(u) < 1e-6:
        u = np.array([1.0, 0.0, 0.0]) - e0[0] * e0
    e2 = u / np.linalg.norm(u)
    e1 = np.cross(e2, e0)
    v = p - a
    t = v @ e0
    excess = np.where(t < 0, t, np.where(t > L, t - L, 0.0))
    q = np.stack([v @ e1, v @ e2, excess], axis=-1)
    r = np.array([r1, r2, min(r1, r2)])
    k0 = np.sqrt(((q / r) ** 2).sum(-1))
    k1 = np.sqrt(((q / r ** 2) ** 2).sum(-1))
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _body(p, m: Morphometry, waist=0.08, rim=1.5):
    z = p[..., 2]
    h = m.vbh / 2
    s = 1.0 - waist * (1.0 - np.clip(z / h, -1, 1) ** 2)
    a, b = m.epw / 2 * s, m.epd / 2 * s
    q = np.stack([p[..., 0] / a, p[..., 1] / b], -1)
    k0 = np.sqrt((q ** 2).sum(-1))
    k1 = np.sqrt((p[..., 0] / a ** 2) ** 2 + (p[..., 1] / b ** 2) ** 2)
    d2 = k0 * (k0 - 1.0) / np.maximum(k1, 1e-9) + rim
    dz = np.abs(z) - h + rim
    out = np.sqrt(np.maximum(d2, 0) ** 2 + np.maximum(dz, 0) ** 2)
    return out + np.minimum(np.maximum(d2, dz), 0) - rim


def _smin(a, b, k=2.0):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0, 1)
    return b * (1 - h) + a * h - k * h * (1 - h)


class _Part:
    """A capsule part and the box outside which it cannot shape the surface."""

    def __init__(self, a, b, r1, r2, up=(0.0, 0.0, 1.0)):
        self.args = (np.asarray(a, float), np.asarray(b, float), r1, r2, up)
        r = max(r1, r2) + 6.0                       # radius + margin > 2 k of the blend
        self.lo = np.minimum(self.args[0], self.args[1]) - r
        self.hi = np.maximum(self.args[0], self.args[1]) + r

    def __call__(self, p):
        return _capsule(p, *self.args)


def _union(parts):
    def f(p):
        d = parts[0](p)
        for q in parts[1:]:
            d = _smin(d, q(p), 1.5)
        return d
    return f


def _parts_atlas(m: Morphometry):
    """C1: anterior arch and lateral masses (its "body" for the frame), posterior arch,
    transverse processes; a ring around the dens of C2."""
    xl = 17.0                                         # lateral-mass centres
    front = [_Part((-12.0, 9.0, 0.0), (0.0, 13.0, 0.0), 3.0, 5.0),
             _Part((0.0, 13.0, 0.0), (12.0, 9.0, 0.0), 3.0, 5.0)]
    masses = [_Part((s * xl, 1.0, -m.vbh / 2 + 3.0), (s * xl, 1.0, m.vbh / 2 - 3.0), 5.5, 6.5,
                    up=(0.0, 1.0, 0.0)) for s in (-1, 1)]
    parts = []
    for s in (-1, 1):
        parts.append(_Part((s * xl, -4.0, 0.0), (s * 11.0, -26.0, 1.0), 3.0, 4.0))
        parts.append(_Part((s * 11.0, -26.0, 1.0), (0.0, -31.0, 1.0), 3.0, 4.0))
        parts.append(_Part((s * (xl + 3.0), 0.0, 1.0), (s * (m.tpw / 2 - 4.0), -3.0, 2.0), 3.5, 4.0))
    body = _union(front + masses)
    return body, parts, None


def _transverse(m: Morphometry, level: str, xp: float, yb: float, yp: float, zc: float, tilt: float = 0.0):
    """Root, direction and radii of a transverse process (right side: x > 0)."""
    if level.startswith("C"):
        return (m.epw / 2 - 1.0, yb + 2.0, zc), (0.0, 0.2, 0.0 + tilt), (2.5, 3.5)
    if level.startswith("T"):
        return (xp, yp, zc + 1.0), (0.0, -0.45, 0.15 + tilt), (4.0, 4.5)
    return (xp, yp + 1.0, zc), (0.0, -0.15, 0.0 + tilt), (2.8, 5.0)


def _parts(m: Morphometry, level: str, sh: Shape = NEUTRAL, landmarks: dict | None = None):
    """The body field, a list of posterior-element parts and the canal field (or None).

    With a :class:`Shape` other than :data:`NEUTRAL` the parts take its angles, lengths
    and thicknesses, and :func:`realistic_vertebra`'s details are added (bifid cervical
    spinous processes, cervical anterior and posterior tubercles, uncinate processes,
    thoracic costal facets, lumbar mammillary processes and hatchet spinous tips);
    ``landmarks``, when given, receives the rib joints and transverse tips.
    """
    if level == "C1":
        return _parts_atlas(m)
    cervical, thoracic = level.startswith("C"), level.startswith("T")
    yb = -m.epd / 2                                   # posterior wall of the body
    xp = m.scw / 2 + m.pdw / 2 - 0.5                  # pedicle axis, lateral
    ped_len = max(0.45 * m.scd, 5.0)
    yp = yb - ped_len                                 # pedicle / lamina junction
    yl = yb - m.scd - 2.0                             # back of the laminae (midline)
    zc = 0.1 * m.vbh                                  # arch slightly cranial
    fr = max(m.pdw / 2, 2.5)
    parts = []
    # pedicles
    for s in (-1, 1):
        parts.append(_Part((s * xp * 0.85, yb + 3.0, zc), (s * xp, yp, zc),
                                             fr, m.pdh / 2))
    # laminae
    for s in (-1, 1):
        parts.append(_Part((s * xp, yp, zc), (0.0, yl, zc - 0.1 * m.vbh),
                                             2.6 * sh.lamina, 0.45 * m.vbh + 2))
    # spinous process
    ang = np.radians(m.sp_angle + sh.sp_deg)
    spl = m.spl * sh.process
    tip = (0.0, yl - spl * np.cos(ang), zc - 0.1 * m.vbh - spl * np.sin(ang))
    sp_h = 7.0 if cervical else (8.0 if thoracic else 0.32 * m.vbh + 6)
    parts.append(_Part((0.0, yl + 1.0, zc - 0.1 * m.vbh), tip, 2.8, sp_h / 2,
                                    up=(0.0, 0.0, 1.0)))
    detail = sh is not NEUTRAL
    if detail:
        if cervical and level != "C7" and level != "C2":     # bifid tips
            for s in (-1, 1):
                parts.append(_Part(tip, (s * 3.5, tip[1] - 3.0, tip[2] - 1.5), 1.8, 2.6))
        elif not cervical and not thoracic:                     # hatchet: a tall, thick tip
            parts.append(_Part((0.0, tip[1] + 6.0, tip[2]), (0.0, tip[1] + 1.0, tip[2]), 3.2, sp_h / 2 + 2.0))
        elif thoracic:
            parts.append(_Part((0.0, tip[1] + 4.0, tip[2] + 1.0), tip, 2.6, 4.5))
    # transverse processes
    root, tdir, tr = _transverse(m, level, xp, yb, yp, zc, sh.tp_tilt)
    for s in (-1, 1):
        span = (m.tpw / 2 - abs(root[0]) - tr[0]) * (sh.process if detail else 1.0)
        end = (s * (abs(root[0]) + span), root[1] + tdir[1] * span, root[2] + tdir[2] * span)
        if detail and cervical:
            # anterior tubercle from the body's side, posterior from the pedicle: the
            # transverse foramen between them
            ant = (s * (abs(root[0]) + span), yb + 5.0, zc)
            post = (s * (abs(root[0]) + span - 1.0), yp - 1.0, zc)
            parts.append(_Part((s * root[0] * 0.9, yb + 4.0, zc), ant, 2.0, 3.0))
            parts.append(_Part((s * xp, yp, zc), post, 2.2, 3.2))
            parts.append(_Part(ant, post, 1.8, 2.8))
        else:
            parts.append(_Part((s * root[0] * 0.9, root[1], root[2]),
                                                          end, tr[0], tr[1]))
        if detail and thoracic:                                 # costal facet at the tip
            parts.append(_Part(end, (end[0], end[1] + 2.0, end[2] - 0.5), tr[0] + 1.0, tr[1] + 0.5))
        if landmarks is not None:
            side = "r" if s > 0 else "l"
            landmarks[f"tp_tip_{side}"] = np.array(end, float)
            landmarks[f"rib_head_{side}"] = np.array([s * (0.5 * m.epw + 1.0), yb + 0.3 * m.epd,
                                                      0.45 * m.vbh if level in _RIB_AT_DISC else 0.0])
    # articular processes (superior lateral/anterior, inferior medial/posterior)
    up_z = m.vbh / 2 + 0.45 * m.disc
    lo_z = -m.vbh / 2 - 0.3 * m.disc
    if cervical:
        for s in (-1, 1):      # lateral masses spanning both facets
            parts.append(_Part((s * (xp + 1.5), yp - 1.0, lo_z),
                                                 (s * (xp + 1.5), yp - 1.0, up_z - 1.5),
                                                 3.8, 4.5, up=(0.0, 1.0, 0.0)))
    else:
        xs = xp + (2.5 if not thoracic else 0.0)
        xi = xp - (3.5 if not thoracic else 0.0)
        ys = yp + (0.5 if thoracic else -1.0)
        yi = yp - (6.0 if thoracic else 4.0)
        for s in (-1, 1):
            parts.append(_Part((s * xs, ys, zc), (s * xs, ys - 1.0, up_z),
                                                 2.8, 3.5, up=(0.0, 1.0, 0.0)))
            parts.append(_Part((s * xi, yi + 2.0, zc - 2.0), (s * xi, yi, lo_z),
                                                 2.8, 3.5, up=(0.0, 1.0, 0.0)))
            if detail and not thoracic:                         # mammillary process
                parts.append(_Part((s * (xs + 1.0), ys - 2.0, up_z - 3.0), (s * (xs + 2.0), ys - 5.0, up_z - 4.0),
                                   2.0, 2.4))
    if detail and cervical and level not in ("C1", "C2"):       # uncinate processes
        for s in (-1, 1):
            parts.append(_Part((s * (m.epw / 2 - 1.6), -0.35 * m.epd, m.vbh / 2 - 0.5),
                               (s * (m.epw / 2 - 1.6), 0.2 * m.epd, m.vbh / 2 - 0.5), 1.3, 3.2))
    if level == "C2":
        # dens, and broad superior articular surfaces carrying C1
        parts.append(_Part((0.0, -1.0, m.vbh / 2 - 3.0), (0.0, -1.0, m.vbh / 2 + 10.0), 4.5, 4.8,
                           up=(0.0, 1.0, 0.0)))
        for s in (-1, 1):
            parts.append(_Part((s * (m.epw / 2 + 1.5), -1.0, m.vbh / 2 - 5.0),
                               (s * (m.epw / 2 + 2.5), -1.0, m.vbh / 2 - 1.0), 5.0, 6.0,
                               up=(0.0, 1.0, 0.0)))
    def canal(p):       # the vertebral foramen: a vertical elliptic cylinder
        return _ellipsoid(p * np.array([1.0, 1.0, 0.0]), np.array([0.0, yb - m.scd / 2 + 1.5, 0.0]),
                          np.array([m.scw / 2, m.scd / 2, 1.0]))

    body = (lambda p: _body(p, m)) if not detail else (lambda p: _body_shaped(p, m, sh))
    return body, parts, canal


#: Levels whose rib heads sit at the disc above (demifacets); the others at their own body.
_RIB_AT_DISC = ("T2", "T3", "T4", "T5", "T6", "T7", "T8", "T9")


def _body_shaped(p, m: Morphometry, sh: Shape):
    """The body of :func:`realistic_vertebra`: a waisted elliptic cylinder with rounded
    rims, wedged, narrowed anteriorly (heart shape) and with a concave posterior wall."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    a0, b0 = m.epw / 2, m.epd / 2
    h = m.vbh / 2 * (1.0 + sh.wedge * np.clip(y / b0, -1.0, 1.0))
    s = 1.0 - sh.waist * (1.0 - np.clip(z / h, -1.0, 1.0) ** 2)
    a, b = a0 * s, b0 * s
    xa = x / (1.0 - sh.heart * np.clip(y / b, 0.0, 1.0))
    k0 = np.sqrt((xa / a) ** 2 + (y / b) ** 2)
    k1 = np.sqrt((xa / a ** 2) ** 2 + (y / b ** 2) ** 2)
    rim = sh.rim_mm
    d2 = k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)
    if sh.concavity_mm > 0:
        rc = 0.8 * a0
        dc = rc - np.sqrt(x ** 2 + (y + b0 + rc - sh.concavity_mm) ** 2)
        d2 = -_smin(-d2, -dc, 1.5)                    # smooth maximum: the disc cut out
    d2 = d2 + rim
    dz = np.abs(z) - h + rim
    out = np.sqrt(np.maximum(d2, 0) ** 2 + np.maximum(dz, 0) ** 2)
    return out + np.minimum(np.maximum(d2, dz), 0) - rim


def _field(axes, P, m, level, sh: Shape = NEUTRAL, landmarks=None):
    """Signed-distance-like field on the grid ``P`` (nodes ``axes``) and the body's field."""
    body, parts, canal = _parts(m, level, sh, landmarks)
    if sh is NEUTRAL:
        db = body(P)
    else:        # the shaped body only within its box (beyond it the union is the parts')
        half = (m.epw / 2 + 6.0, m.epd / 2 + 6.0, m.vbh / 2 * (1 + abs(sh.wedge)) + 6.0)
        box = tuple(slice(int(np.searchsorted(ax, -h)), int(np.searchsorted(ax, h))) for ax, h in zip(axes, half))
        db = np.full(P.shape[:3], 50.0, np.float32)
        db[box] = body(P[box])
    post = np.full(P.shape[:3], 50.0, np.float32)
    for f in parts:
        sl = tuple(slice(int(np.searchsorted(ax, lo)), int(np.searchsorted(ax, hi)))
                   for ax, lo, hi in zip(axes, f.lo, f.hi))
        post[sl] = _smin(post[sl], f(P[sl]), 1.5)
    d = _smin(db, post, 1.5)
    if canal is None:
        return d, db
    # the canal is a vertical cylinder: one slice of it serves every height
    return np.maximum(d, -(canal(P) if sh is NEUTRAL else canal(P[:, :, :1]))), db


def procedural_vertebra(level: str, *, voxel_mm: float = 0.9) -> Vertebra:
    """A procedural closed surface of ``level`` (C1-L5) in its anatomical local frame.

    Parameters
    ----------
    level : str
    voxel_mm : float
        Grid step of the signed-distance field meshed by marching cubes, mm.

    Returns
    -------
    Vertebra
        Origin at the centroid of the vertebral-body part (the body field, less the
        foramen; for C1, which has no body, the anterior arch and lateral masses), axes
        RAS.
    """
    from skimage.measure import marching_cubes

    if voxel_mm <= 0:
        raise ValueError(f"voxel_mm must be positive, got {voxel_mm}")
    m = morphometry(level)
    half = np.array([m.tpw / 2 + 8, m.epd / 2 + 8, m.vbh / 2 + m.disc + 8])
    back = m.epd / 2 + m.scd + m.spl + 12
    lo = np.array([-half[0], -back, -m.vbh / 2 - 10 - m.spl * np.sin(np.radians(m.sp_angle))])
    lo = lo - 0.01371                      # keep grid nodes off the zero level set
    hi = np.array([half[0], half[1], half[2]])
    n = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
    axes = [lo[k] + voxel_mm * np.arange(n[k]) for k in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1).astype(np.float32)
    d, db = _field(axes, P, m, level)
    d[0], d[-1], d[:, 0], d[:, -1], d[:, :, 0], d[:, :, -1] = 1, 1, 1, 1, 1, 1
    V, F, _, _ = marching_cubes(d, level=0.0, spacing=(voxel_mm,) * 3)
    V = V + lo
    F = F[:, ::-1]                         # skimage faces point toward increasing values
    # body centroid: the body part inside the final solid
    inbody = (db < 0) & (d < 0)
    c = P[inbody].mean(axis=0)
    V = V - c
    import trimesh

    mesh = trimesh.Trimesh(V, F, process=True)
    parts = mesh.split(only_watertight=True)
    if not parts:
        raise RuntimeError(f"procedural {level} is not a closed surface")
    mesh = max(parts, key=lambda t: t.volume)
    if mesh.volume < 0:
        mesh.invert()
    return Vertebra(level, np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64),
                    m.vbh, m.disc)


def rib_capsules(level: str) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The heads, necks and first few centimetres of the two ribs that articulate with a
    thoracic vertebra, as capsules in the vertebra's anatomical local frame (RAS mm).

    Only the simulated CT has ribs (the radiographs do not): they make the vertebra's
    label touch the ribs' labels at the costovertebral joints, as a segmentation network's
    labels do. Each side: a ball at the head beside the posterolateral corner of the body,
    a neck running to the front of the transverse process's tip, and a shaft leaving it
    laterally and curving forward. The capsules keep clear of the procedural surface of
    :func:`procedural_vertebra` by about a millimetre (the joint space).

    Parameters
    ----------
    level : str
        ``T1`` ... ``T12``; other levels have no ribs.

    Returns
    -------
    list of (a (3,), b (3,), radius)
        Segment end points (mm) and radius (mm); empty for a non-thoracic level.
    """
    if not level.startswith("T"):
        level_index(level)
        return []
    m = morphometry(level)
    a_b, b_b = m.epw / 2, m.epd / 2
    yb = -b_b
    xp = m.scw / 2 + m.pdw / 2 - 0.5
    yp = yb - max(0.45 * m.scd, 5.0)
    zc = 0.1 * m.vbh
    # the transverse process's tip (as _parts builds it)
    span = m.tpw / 2 - xp - 4.0
    tip = np.array([xp + span, yp - 0.45 * span, zc + 1.0 + 0.15 * span])
    out = []
    for s in (-1.0, 1.0):
        # head: beside the body's wall at 60 % of its depth behind the centre
        y0 = 0.6 * yb
        x0 = a_b * np.sqrt(1.0 - (y0 / b_b) ** 2)
        n = np.array([x0 / a_b ** 2, y0 / b_b ** 2, 0.0])
        n /= np.linalg.norm(n)
        head = np.array([s * x0, y0, 0.3 * m.vbh]) + (4.0 + 1.6) * n * [s, 1.0, 1.0]
        tub = np.array([s * (tip[0] + 1.0), tip[1] + 4.0 + 3.0 + 1.6, tip[2] - 1.0])
        c2 = tub + [s * 22.0, -6.0, -6.0]
        c3 = c2 + [s * 18.0, 6.0, -6.0]
        out += [(head, head, 4.0), (head, tub, 3.0), (tub, c2, 3.5), (c2, c3, 3.5)]
    return out


def realistic_vertebra(level: str, morph: Morphometry, shape: Shape, *, voxel_mm: float = 0.9) -> Vertebra:
    """A vertebra of one simulated patient: ``morph`` and ``shape`` (see :func:`patient_anatomy`).

    The same construction as :func:`procedural_vertebra` (a smooth union of parts,
    meshed by marching cubes) with a shaped body (waist, rounded rims, wedge, heart
    shape, concave posterior wall) and the details of :func:`_parts`, in the anatomical
    local frame (origin at the body centroid). Also returns the cancellous core's
    surface (``inner``, ``shape.cortex_mm`` inside) and the rib joints and transverse
    tips (``landmarks``).
    """
    from skimage.measure import marching_cubes

    if voxel_mm <= 0:
        raise ValueError(f"voxel_mm must be positive, got {voxel_mm}")
    m = morph
    half = np.array([m.tpw / 2 * max(shape.process, 1.0) + 8, m.epd / 2 + 8, m.vbh / 2 + m.disc + 8])
    spl = m.spl * shape.process
    back = m.epd / 2 + m.scd + spl + 14
    lo = np.array([-half[0], -back, -m.vbh / 2 - 12 - spl * np.sin(np.radians(m.sp_angle + shape.sp_deg))])
    lo = lo - 0.01371
    hi = np.array([half[0], half[1], half[2]])
    n = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
    axes = [(lo[k] + voxel_mm * np.arange(n[k])).astype(np.float32) for k in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    marks: dict = {}
    d, db = _field(axes, P, m, level, shape, marks)
    d = d.astype(np.float32)
    d[0], d[-1], d[:, 0], d[:, -1], d[:, :, 0], d[:, :, -1] = 1, 1, 1, 1, 1, 1
    import trimesh

    def mesh(level_set):
        V, F, _, _ = marching_cubes(d, level=level_set, spacing=(voxel_mm,) * 3)
        return V + lo, F[:, ::-1]

    V, F = mesh(0.0)
    inbody = (db < 0) & (d < 0)
    c = P[inbody].mean(axis=0).astype(np.float64)
    solid = trimesh.Trimesh(V - c, F, process=True)
    parts = solid.split(only_watertight=True)
    if not parts:
        raise RuntimeError(f"realistic {level} is not a closed surface")
    solid = max(parts, key=lambda t: t.volume)
    if solid.volume < 0:
        solid.invert()
    inner = None
    if (d < -shape.cortex_mm).any():
        Vi, Fi = mesh(-shape.cortex_mm)
        core = trimesh.Trimesh(Vi - c, Fi, process=True)
        pieces = core.split(only_watertight=True)
        for q in pieces:
            if q.volume < 0:
                q.invert()
        pieces = [q for q in pieces if q.volume > 1.0]
        if pieces:
            core = trimesh.util.concatenate(pieces)
            inner = (np.asarray(core.vertices, float), np.asarray(core.faces, np.int64))
    marks = {k: np.asarray(v, float) - c for k, v in marks.items()}
    return Vertebra(level, np.asarray(solid.vertices, float), np.asarray(solid.faces, np.int64),
                    m.vbh, m.disc, inner, marks)


def patient_anatomy(rng, levels=PROCEDURAL_LEVELS) -> dict:
    """Morphometry and shape of every level of one simulated patient.

    The published means (:func:`morphometry`) are scaled per patient (stature: one
    factor, SD 5 %), per dimension (SD 4 %, shared by all levels) and per level (SD
    2 %, smooth along the spine: each level's factor pulled half-way toward its
    neighbour's); the shape (:class:`Shape`) varies per level around the region's
    typical form.

    Returns
    -------
    dict level -> (Morphometry, Shape)
    """
    names = [lv for lv in LEVELS if lv in set(levels)]
    stature = float(np.exp(rng.normal(0.0, 0.05)))
    dims = [f for f in Morphometry.__dataclass_fields__]
    per_dim = np.exp(rng.normal(0.0, 0.04, len(dims)))
    walk = np.zeros(len(dims))
    out = {}
    for lv in LEVELS:                                     # every level draws, whichever are kept
        walk = 0.5 * walk + rng.normal(0.0, 0.02, len(dims))
        base = morphometry(lv)
        vals = {}
        for k, f in enumerate(dims):
            v = getattr(base, f)
            if f == "sp_angle":
                vals[f] = v + rng.normal(0.0, 4.0)
            elif f == "disc":
                vals[f] = v * stature * float(np.exp(rng.normal(0.0, 0.08)))
            else:
                vals[f] = v * stature * per_dim[k] * float(np.exp(walk[k]))
        cervical, thoracic = lv.startswith("C"), lv.startswith("T")
        i_t = level_index(lv) - level_index("T1")
        shape = Shape(
            waist=float(rng.uniform(0.05, 0.12)),
            rim_mm=float(rng.uniform(1.2, 2.2)),
            concavity_mm=float(rng.uniform(0.5, 1.5) if cervical else rng.uniform(1.0, 2.5) if thoracic
                               else rng.uniform(2.0, 4.0)),
            heart=float(rng.uniform(0.10, 0.22)) if thoracic and 2 <= i_t <= 9 else float(rng.uniform(0.0, 0.05)),
            wedge=float(rng.normal(-0.06, 0.02) if thoracic else rng.normal(0.05, 0.02) if lv in ("L4", "L5")
                        else rng.normal(0.0, 0.02)),
            sp_deg=0.0, tp_tilt=float(rng.normal(0.0, 0.06)),
            process=float(np.exp(rng.normal(0.0, 0.07))), lamina=float(np.exp(rng.normal(0.0, 0.08))),
            cortex_mm=float(rng.uniform(0.8, 1.3)))
        if lv in names:
            out[lv] = (Morphometry(**vals), shape)
    return out


def varied_mean_lumbar(rng, base: dict | None = None) -> dict:
    """The real mean L2-L5 shapes, varied for one patient.

    Each level is scaled along its own axes (width, depth, height: a shared factor, SD
    5 %, times each axis's, SD 3 %) and bent by a smooth random displacement (four
    Gaussian bumps of 25 mm, displacements SD 0.6 mm); the body's front half keeps its
    mean where the scaling puts it (the origin stays near the body centroid). The cancellous core's surface (``inner``) is the surface moved 1 mm in
    along its vertex normals.
    """
    import trimesh

    base = base if base is not None else mean_lumbar_vertebrae()
    shared = float(np.exp(rng.normal(0.0, 0.05)))
    out = {}
    for lv in MEAN_LUMBAR_LEVELS:
        v = base[lv]
        V = v.vertices * shared * np.exp(rng.normal(0.0, 0.03, 3))
        centres = V[rng.choice(len(V), 4, replace=False)]
        disp = rng.normal(0.0, 0.6, (4, 3))
        w = np.exp(-((V[:, None, :] - centres[None]) ** 2).sum(-1) / (2 * 25.0 ** 2))
        V = V + w @ disp
        body = (np.abs(v.vertices[:, 0]) < 12.0) & (v.vertices[:, 1] > 0.0)
        V = V - V[body].mean(axis=0) + (v.vertices[body].mean(axis=0) * shared)
        mesh = trimesh.Trimesh(V, v.faces, process=False)
        Vi = V - 1.0 * np.asarray(mesh.vertex_normals)
        m = morphometry(lv)
        out[lv] = Vertebra(lv, V, v.faces, m.vbh * shared, m.disc * shared, (Vi, v.faces), None)
    return out


def _mean_shape_file(directory, stem: str):
    """An open binary stream of ``stem`` (``.csv``, or ``.csv.gz`` as the package ships
    it) in ``directory``, or in the package's data when ``directory`` is None."""
    import gzip

    if directory is None:
        from ..data import MEAN_LUMBAR_SHAPE, files

        root = files() / MEAN_LUMBAR_SHAPE
    else:
        root = Path(directory)
    for name, opener in ((f"{stem}.csv.gz", gzip.open), (f"{stem}.csv", None)):
        f = root / name
        if f.is_file():
            fh = f.open("rb")
            return opener(fh) if opener else fh
    raise ValueError(f"mean lumbar shape not found: no {stem}.csv or {stem}.csv.gz in {root}")


def _read_csv(fh) -> np.ndarray:
    """A numeric CSV, with or without one header row."""
    with fh:
        text = fh.read().decode("utf-8")
    first, _, rest = text.partition("\n")
    try:
        [float(x) for x in first.split(",")]
    except ValueError:
        text = rest
    return np.loadtxt(text.splitlines(), delimiter=",")


def mean_lumbar_vertebrae(directory=None) -> dict:
    """The real mean L2-L5 surfaces, each in its anatomical local frame (RAS).

    Parameters
    ----------
    directory : path, optional
        Folder holding ``meanMesh_vertices.csv`` and ``meanMesh_faces.csv`` (or their
        ``.csv.gz``); default the copy inside the package (``spinereport/data/``).

    Returns
    -------
    dict level -> Vertebra
    """
    import trimesh

    from ..models import body_frame

    V = _read_csv(_mean_shape_file(directory, "meanMesh_vertices"))
    F = _read_csv(_mean_shape_file(directory, "meanMesh_faces")).astype(np.int64) - 1
    # data (x anterior, y lateral, z cranial) -> RAS by a proper rotation (no mirror)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    V = V @ R.T
    mesh = trimesh.Trimesh(V, F, process=True)
    comps = sorted(mesh.split(only_watertight=False), key=lambda t: t.vertices[:, 2].mean())
    if len(comps) != 4:
        raise ValueError(f"expected 4 vertebrae in the mean shape, found {len(comps)}")
    out = {}
    for lv, c in zip(("L5", "L4", "L3", "L2"), comps):
        if c.volume < 0:
            c.invert()
        Fr = body_frame(c.vertices, c.faces)
        out[lv] = np.asarray(c.vertices) - Fr[:3, 3], np.asarray(c.faces, np.int64)
    res = {}
    for lv, (Vl, Fl) in out.items():
        m = morphometry(lv)
        res[lv] = Vertebra(lv, Vl, Fl, m.vbh, m.disc)
    return res
