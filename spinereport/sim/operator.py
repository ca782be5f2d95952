"""The simulated operator: picks on the radiographs, with noise.

The clean world's operator (:func:`pick_contour`, :func:`pick_centre`):

* Contour points: about ``n_points`` per view per vertebra on the outer boundary of the
  projection of the **true** surface at its true standing pose (from
  :func:`spinereport.silhouette.outer_segments`), spread along the outline by
  farthest-point sampling, then moved by isotropic Gaussian noise in the image plane
  whose RMS displacement is ``noise_mm`` (mm at the detector; SD ``noise_mm / sqrt(2)``
  along each image axis, so the error across the edge has SD ``noise_mm / sqrt(2)``).
* Body centres: the projection of the true body centroid, with Gaussian noise of SD
  ``noise_mm`` per image axis (mm at the detector).
* Marker detections: the projection of each ball centre, with Gaussian noise of SD
  ``noise_px`` per image axis (pixels).

The clinic world's operators (:class:`Operator`, :func:`draw_operator`,
:func:`visible_outline`, :func:`pick_visible`):

* each operator is a person with habits of their own: a bias (the outline picked up to
  0.5 mm outside or inside, the same for every point they pick), a noise per point, a
  number of points, a taste for corners, and occasional gross slips (about one point in
  40 off by 2-4 mm);
* they pick on the outline **as it is visible in the radiograph**: along each normal of
  the true outline, where the vertebra's own shadow (the rays' paths inside its true
  surface, blurred by the detector) first reaches a visible bone thickness; where it
  never does (a thin process edge-on) they pick nothing;
* their points are spread unevenly, denser where the outline turns (the body's
  corners, the processes' tips);
* their body centres are off by 1-3 mm, in any direction.

All pixel coordinates are ``[column, row]``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..models import mesh_edges
from ..silhouette import outer_segments

__all__ = ["VISIBLE_MM", "outline_points", "pick_contour", "pick_centre", "detect_markers", "Operator", "draw_operator",
           "HABITS", "check_habits", "without_habits", "VisibleOutline", "visible_outline", "on_radiograph",
           "pick_visible", "pick_centre_operator"]


#: The clinic world's operators see a vertebra's edge where its own shadow (the rays'
#: paths inside it, blurred by the detector) reaches this thickness of bone, mm.
VISIBLE_MM = 0.6


def outline_points(uv, faces, *, edges=None, step_px: float = 0.5) -> np.ndarray:
    """Dense points along the outer outline of a projected closed mesh.

    Parameters
    ----------
    uv : (n, 2) array
        Projected vertices, pixels.
    faces : (m, 3) int array
    edges : (edges, edge_faces), optional
        From :func:`spinereport.models.mesh_edges` (computed when not given).
    step_px : float
        Spacing of the points along the outline, pixels.

    Returns
    -------
    (k, 2) float64
    """
    if edges is None:
        edges = mesh_edges(faces)
    seg = outer_segments(np.asarray(uv, float), faces, edges[0], edges[1])
    if len(seg) == 0:
        return np.zeros((0, 2))
    a, b = seg[:, 0], seg[:, 1]
    L = np.linalg.norm(b - a, axis=1)
    n = np.maximum(1, np.ceil(L / step_px).astype(int))
    idx = np.repeat(np.arange(len(seg)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 0.5) / np.repeat(n, n)
    return a[idx] + (b - a)[idx] * frac[:, None]


def pick_contour(uv, faces, spacing_mm, *, rng, n_points: int = 20, noise_mm: float = 0.5,
                 edges=None) -> np.ndarray:
    """About ``n_points`` noisy picks around the outline of a projected true surface.

    Parameters
    ----------
    uv : (n, 2) array
        Projected vertices of the true surface at its true pose, pixels.
    faces : (m, 3) int array
    spacing_mm : (float, float)
        ``[s_row, s_col]``.
    rng : numpy.random.Generator
    n_points : int
    noise_mm : float
        RMS displacement of the isotropic 2-D pick noise, mm at the detector (SD
        ``noise_mm / sqrt(2)`` per image axis).

    Returns
    -------
    (n_points, 2) float64 pixels
    """
    if n_points < 1:
        raise ValueError("n_points must be at least 1")
    dense = outline_points(uv, faces, edges=edges)
    if len(dense) < n_points:
        raise ValueError("the outline is too short to pick on")
    # farthest-point sampling from a random start: evenly spread picks
    chosen = [int(rng.integers(len(dense)))]
    d = np.linalg.norm(dense - dense[chosen[0]], axis=1)
    for _ in range(n_points - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(dense - dense[k], axis=1))
    pts = dense[chosen]
    scale = np.array([spacing_mm[1], spacing_mm[0]], float)
    return pts + rng.normal(0.0, noise_mm / np.sqrt(2.0), pts.shape) / scale


def pick_centre(camera, centre_world, spacing_mm, *, rng, noise_mm: float = 2.0) -> np.ndarray:
    """A body centre picked by eye: the projected true centroid plus noise, pixels."""
    uv = camera.project(np.asarray(centre_world, float)[None])[0]
    scale = np.array([spacing_mm[1], spacing_mm[0]], float)
    return uv + rng.normal(0.0, noise_mm, 2) / scale


def detect_markers(camera, markers: dict, *, rng, noise_px: float = 0.3) -> dict:
    """Detections ``{id: [column, row]}`` of the ball centres, with noise (pixels)."""
    ids = list(markers)
    X = np.array([markers[i] for i in ids], float)
    uv = camera.project(X) + rng.normal(0.0, noise_px, (len(ids), 2))
    return {i: [float(a), float(b)] for i, (a, b) in zip(ids, uv)}


# ---------------------------------------------------------------- the clinic world

@dataclass(frozen=True)
class Operator:
    """One person's picking habits (mm at the detector).

    Attributes
    ----------
    bias_mm : float
        Their outline lies this far outside (+) or inside (-) the visible one.
    noise_mm : float
        RMS 2-D displacement of each point (isotropic).
    n_points : int
        Contour points per view per vertebra.
    corner_weight : float
        How much denser they pick where the outline turns (0: evenly).
    slip_rate : float
        Share of points that slip grossly ...
    slip_mm : (float, float)
        ... by this much (uniform), in any direction.
    centre_mm : (float, float)
        Their body-centre picks are off by this much (uniform), in any direction.
    """

    bias_mm: float
    noise_mm: float
    n_points: int = 20
    corner_weight: float = 3.0
    slip_rate: float = 1.0 / 40.0
    slip_mm: tuple = (2.0, 4.0)
    centre_mm: tuple = (1.0, 3.0)

    def to_json(self) -> dict:
        return asdict(self)


def draw_operator(rng) -> Operator:
    """An operator of the clinic: bias uniform in ±0.5 mm, point noise 0.25-0.45 mm RMS,
    18-24 points, corner weight 1.5-5."""
    return Operator(bias_mm=float(rng.uniform(-0.5, 0.5)), noise_mm=float(rng.uniform(0.25, 0.45)),
                    n_points=int(rng.integers(18, 25)), corner_weight=float(rng.uniform(1.5, 5.0)))


#: The habits an operator can be drawn without (to measure what each costs), and the
#: :class:`Operator` fields that leave them out.
HABITS = {"bias": {"bias_mm": 0.0}, "slips": {"slip_rate": 0.0}, "corners": {"corner_weight": 0.0},
          "centres": {"centre_mm": (0.0, 0.0)}}


def check_habits(names) -> tuple:
    """``names`` as a sorted tuple of :data:`HABITS` keys; ValueError for any other."""
    names = tuple(sorted(set(names)))
    unknown = [n for n in names if n not in HABITS]
    if unknown:
        raise ValueError(f"unknown operator habits {unknown}; known: {', '.join(HABITS)}")
    return names


def without_habits(operator: Operator, names=()) -> Operator:
    """``operator`` without the habits ``names`` (keys of :data:`HABITS`): no bias, no
    slips, evenly spread points, body centres on the true centroid's projection."""
    from dataclasses import replace

    fields = {}
    for n in check_habits(names):
        fields.update(HABITS[n])
    return replace(operator, **fields)


@dataclass(frozen=True)
class VisibleOutline:
    """A vertebra's outline as visible in one radiograph.

    Attributes
    ----------
    points : (k, 2) float64
        Pixels ``[column, row]``, every ~0.5 px along the visible outline (unordered).
    normals : (k, 2) float64
        Outward unit normals, in mm-scaled image axes (column, row).
    corner : (k,) float64
        How much the outline turns near each point (0 straight, up to 1).
    """

    points: np.ndarray
    normals: np.ndarray
    corner: np.ndarray


def visible_outline(uv, faces, own, origin, spacing_mm, *, edges=None, threshold: float = VISIBLE_MM,
                    reach_mm: tuple = (1.0, 2.5)) -> VisibleOutline:
    """Where a vertebra's outline is visible in a radiograph.

    Parameters
    ----------
    uv : (n, 2) array
        The true surface's vertices projected into the radiograph, pixels.
    faces : (m, 3) int array
    own : (h, w) array
        The vertebra's own shadow in a window of the radiograph, as the detector sees
        it (its line integral blurred by the detector's MTF), in the units of
        ``threshold`` (mm of bone).
    origin : (int, int)
        ``(row0, col0)`` of the window's pixel ``[0, 0]`` in the radiograph.
    spacing_mm : (float, float)
        ``[s_row, s_col]``.
    threshold : float
        The shadow an operator sees as bone.
    reach_mm : (float, float)
        Searched from this far outside to this far inside the true outline, mm.

    Returns
    -------
    VisibleOutline
        Along each normal of the true outer outline, the first place (from outside)
        where ``own`` reaches ``threshold``; normals where it never does are left out.
    """
    from scipy.ndimage import map_coordinates
    from scipy.spatial import cKDTree

    if edges is None:
        edges = mesh_edges(faces)
    seg = outer_segments(np.asarray(uv, float), faces, edges[0], edges[1])
    if len(seg) == 0:
        return VisibleOutline(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    sc = np.array([spacing_mm[1], spacing_mm[0]], float)           # mm per px (column, row)
    a, b = seg[:, 0] * sc, seg[:, 1] * sc                           # mm
    L = np.linalg.norm(b - a, axis=1)
    keep = L > 1e-9
    a, b, L = a[keep], b[keep], L[keep]
    n = np.maximum(1, np.ceil(L / (0.5 * sc.min())).astype(int))
    idx = np.repeat(np.arange(len(a)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 0.5) / np.repeat(n, n)
    P = a[idx] + (b - a)[idx] * frac[:, None]
    t = (b - a)[idx] / L[idx, None]
    N = np.c_[t[:, 1], -t[:, 0]]
    r0, c0 = origin

    def sample(Q):
        px = Q / sc
        return map_coordinates(np.asarray(own, np.float64), [px[..., 1] - r0, px[..., 0] - c0], order=1,
                               mode="constant", cval=0.0)

    # outward: where the shadow is thinner
    probe = 0.6
    flip = sample(P + probe * N) > sample(P - probe * N)
    N[flip] = -N[flip]
    steps = np.arange(reach_mm[0], -reach_mm[1] - 1e-9, -0.05)      # along the outward normal, mm
    Q = P[:, None, :] + steps[None, :, None] * N[:, None, :]
    vals = sample(Q)
    above = vals >= threshold
    hit = above.any(axis=1)
    first = np.argmax(above, axis=1)
    # interpolate the crossing between the last step below and the first above
    k = np.clip(first, 1, len(steps) - 1)
    v0 = vals[np.arange(len(P)), k - 1]
    v1 = vals[np.arange(len(P)), k]
    w = np.clip((threshold - v0) / np.maximum(v1 - v0, 1e-12), 0.0, 1.0)
    s = steps[k - 1] + w * (steps[k] - steps[k - 1])
    ok = hit & (first > 0)
    Pv = P[ok] + s[ok, None] * N[ok]
    Nv = N[ok]
    if len(Pv) == 0:
        return VisibleOutline(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    # how much the outline turns within 1.5 mm: 1 - |mean of the unit normals|
    tree = cKDTree(Pv)
    d, j = tree.query(Pv, k=min(len(Pv), 24), distance_upper_bound=1.5)
    near = np.isfinite(d)
    Ns = np.where(near[..., None], Nv[np.minimum(j, len(Pv) - 1)], 0.0).sum(axis=1)
    corner = 1.0 - np.linalg.norm(Ns, axis=1) / near.sum(axis=1)
    return VisibleOutline(Pv / sc, Nv, np.clip(corner, 0.0, 1.0))


def _last_pixel(shape) -> np.ndarray:
    """``[column, row]`` of the last pixel of an image of ``shape`` ``(rows, columns)``."""
    return np.array([shape[1], shape[0]], float) - 1.0


def on_radiograph(outline: VisibleOutline, shape) -> VisibleOutline:
    """The part of ``outline`` on a radiograph of ``shape`` ``(rows, columns)``: a process
    that runs beyond the image's edge is not there to pick."""
    seen = ((outline.points >= 0.0) & (outline.points <= _last_pixel(shape))).all(axis=1)
    if seen.all():
        return outline
    return VisibleOutline(outline.points[seen], outline.normals[seen], outline.corner[seen])


def pick_visible(outline: VisibleOutline, operator: Operator, spacing_mm, *, rng, shape=None) -> np.ndarray:
    """One operator's contour picks on a :class:`VisibleOutline`, pixels ``(k, 2)``.

    Points are chosen by a weighted farthest-point rule (the next point is the one
    farthest from those chosen, its distance multiplied by ``1 + corner_weight *
    corner * 4``), so picks crowd where the outline turns; each is moved
    ``operator.bias_mm`` along the outward normal, by the point noise, and with
    probability ``slip_rate`` by a gross slip. Returns fewer points than
    ``operator.n_points`` only when the visible outline is that short. With ``shape``
    (the radiograph's rows, columns), a pick pushed beyond its edge stays on it.
    """
    P = outline.points
    if len(P) == 0:
        return np.zeros((0, 2))
    sc = np.array([spacing_mm[1], spacing_mm[0]], float)
    Pm = P * sc
    w = 1.0 + operator.corner_weight * 4.0 * outline.corner
    n = min(operator.n_points, len(P))
    chosen = [int(rng.integers(len(P)))]
    d = np.linalg.norm(Pm - Pm[chosen[0]], axis=1)
    for _ in range(n - 1):
        k = int(np.argmax(d * w))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(Pm - Pm[k], axis=1))
    c = np.array(chosen)
    pts = Pm[c] + operator.bias_mm * outline.normals[c]
    pts = pts + rng.normal(0.0, operator.noise_mm / np.sqrt(2.0), pts.shape)
    slip = rng.random(len(pts)) < operator.slip_rate
    if slip.any():
        ang = rng.uniform(0.0, 2 * np.pi, slip.sum())
        mag = rng.uniform(*operator.slip_mm, slip.sum())
        pts[slip] += np.c_[np.cos(ang), np.sin(ang)] * mag[:, None]
    pts = pts / sc
    if shape is not None:
        pts = np.clip(pts, 0.0, _last_pixel(shape))
    return pts


def pick_centre_operator(camera, centre_world, operator: Operator, spacing_mm, *, rng) -> np.ndarray:
    """An operator's body-centre pick: the projected centroid, off by ``centre_mm`` (uniform)
    in a uniformly random direction, pixels."""
    uv = camera.project(np.asarray(centre_world, float)[None])[0]
    ang = rng.uniform(0.0, 2 * np.pi)
    mag = rng.uniform(*operator.centre_mm)
    scale = np.array([spacing_mm[1], spacing_mm[0]], float)
    return uv + np.array([np.cos(ang), np.sin(ang)]) * mag / scale
