"""Anatomical axes of a vertebra from its own shape (stage: models and local frames).

The RAS-aligned frame of :func:`spinereport.models.body_frame` has the CT's axes; a
vertebra's *anatomical* frame has its own, which the clinical parameters are measured
on. :func:`anatomical_axes` finds them on a closed surface in model space (RAS mm):

origin
    the body centroid (:func:`spinereport.models.body_part`);
Z (cranial)
    the mean of the two endplates' normals: the endplates are the body's faces facing
    within 40° of ±Z, and each one's normal is that of the plane fitted to the centres of
    its central faces (within 0.9 of the body's radius of its axis and 2 mm of the plane:
    the rims and the pedicles' roots fall outside; a plane through the points keeps the
    tilt of an endplate that thick slices leave terraced), iterated from the CT's +Z; or
    the mean of two endplate planes given (``endplates``: fitted to the CT by
    :mod:`spinereport.ctendplates`, which holds their tilt better than a surface on thick
    slices does);
X (right)
    the normal of the mid-sagittal symmetry plane, made perpendicular to Z: the plane that
    best maps the vertebra onto its mirror image (the trimmed mean point-to-surface
    distance of the mirrored surface points, minimised over the plane's angle about Z, its
    tilt and its offset, from a scan of angles within ±40° of the CT's X);
Y (anterior)
    ``Z × X``, signs chosen so that Y points from the whole vertebra's centroid toward the
    body's (the posterior elements lie behind the body; a model whose two centroids lie
    within 1 mm has no front or back, and no axes) and Z toward the CT's cranial side.

Each axis comes with a quality measure (:class:`AnatomicalAxes`): the endplates' wedge
and the spread of their normals for Z, the symmetry residual and the plane's tilt out of
the axial direction for X, and for Y its angle from the body's direction seen from the
vertebra's centroid.

The frame is a 4×4 float64 matrix, local-anatomical → model, column vectors.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from .models import body_part

__all__ = ["AnatomicalAxes", "anatomical_axes", "model_anatomical_frame", "axis_angles_deg"]

NAN = float("nan")


@dataclass(frozen=True)
class AnatomicalAxes:
    """A vertebra's anatomical frame and how far to trust each axis.

    Attributes
    ----------
    frame : (4, 4) float64
        Local-anatomical → model (RAS mm): columns X (right), Y (anterior), Z (cranial),
        origin at the body centroid. NaN when not found.
    z_wedge_deg : float
        Angle between the cranial endplate's normal and the reversed caudal one (a
        vertebra's wedge: a few degrees; large values mean an endplate was not found well).
    z_spread_deg : float
        Area-weighted RMS angle of the endplate faces' normals about their mean (a flat
        endplate: small).
    x_symmetry_mm : float
        Trimmed mean distance of the mirrored surface to the surface, mm (a symmetric
        vertebra: a fraction of a millimetre).
    x_tilt_deg : float
        Angle of the symmetry plane's normal out of the plane perpendicular to Z (the
        two estimates agree when it is small).
    y_body_deg : float
        Angle between Y and the direction from the vertebra's centroid to the body's,
        both perpendicular to Z.
    endplates : tuple
        The endplates' planes that Z comes from, ``((point, normal) cranial, (point,
        normal) caudal)``, model mm, normals out of the bone (empty when not found).
    body_radius_mm : float
        The body's radius about its axis, mm.
    reason : str
        Why the axes were not found ("" when they were).
    """

    frame: np.ndarray
    z_wedge_deg: float = NAN
    z_spread_deg: float = NAN
    x_symmetry_mm: float = NAN
    x_tilt_deg: float = NAN
    y_body_deg: float = NAN
    endplates: tuple = ()
    body_radius_mm: float = NAN
    reason: str = ""

    def __bool__(self) -> bool:
        return not self.reason and bool(np.isfinite(self.frame).all())

    def quality(self) -> dict:
        """The quality measures by name (for models.json)."""
        return {"z_wedge_deg": self.z_wedge_deg, "z_spread_deg": self.z_spread_deg,
                "x_symmetry_mm": self.x_symmetry_mm, "x_tilt_deg": self.x_tilt_deg,
                "y_body_deg": self.y_body_deg}


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(_unit(a), _unit(b)), -1.0, 1.0))))


def axis_angles_deg(R_est, R_true) -> np.ndarray:
    """Angles (deg) between the columns (X, Y, Z) of two rotation matrices."""
    R_est, R_true = np.asarray(R_est, float), np.asarray(R_true, float)
    return np.array([_angle_deg(R_est[:, k], R_true[:, k]) for k in range(3)])


def _weighted_median(x, w):
    o = np.argsort(x)
    cw = np.cumsum(w[o])
    return float(x[o][np.searchsorted(cw, 0.5 * cw[-1])])


def _endplate_plane(P, Fn, w, guess, centre, radius, *, band_mm=2.0, rounds=3):
    """Normal of one endplate: the weighted least-squares plane through the points ``P``
    of its central part (within ``0.9 radius`` of the body's axis through ``centre``) that
    lie within ``band_mm`` of it (rims and lower shelves such as the pedicles' roots, which
    face the same way, fall outside), started from the faces' mean normal."""
    n = _unit((Fn * w[:, None]).sum(0))
    if n @ guess < 0:
        n = -n
    c = (P * w[:, None]).sum(0) / w.sum()
    for _ in range(rounds):
        h = (P - c) @ n
        R = (P - centre) - np.outer((P - centre) @ n, n)
        keep = (np.abs(h - _weighted_median(h, w)) < band_mm) & (np.linalg.norm(R, axis=1) < 0.9 * radius)
        if keep.sum() < 10:
            break
        Pk, wk = P[keep], w[keep]
        c = (Pk * wk[:, None]).sum(0) / wk.sum()
        Q = Pk - c
        m = np.linalg.eigh((Q * wk[:, None]).T @ Q)[1][:, 0]
        n = m if m @ n >= 0 else -m
    return n, c


def _endplate_normal(Vc, Fn, Fa, z0, centre, radius, *, cone_deg=40.0, iterations=6):
    """Z from the body's faces (centroids ``Vc``, unit normals ``Fn``, areas ``Fa``): the
    faces facing within ``cone_deg`` of ±Z are the two endplates; each endplate's normal is
    that of a plane fitted to its faces' centroids (:func:`_endplate_plane`). A plane
    through the points keeps the endplate's tilt where thick slices leave it terraced;
    the mean of the faces' normals alone would lean toward the slices' normal."""
    z = _unit(z0)
    c = np.cos(np.radians(cone_deg))
    for _ in range(iterations):
        d = Fn @ z
        up, down = d > c, d < -c
        if up.sum() < 10 or down.sum() < 10:
            return None
        ns, ps = _endplate_plane(Vc[up], Fn[up], Fa[up], z, centre, radius)
        ni, pi = _endplate_plane(Vc[down], Fn[down], Fa[down], -z, centre, radius)
        z = _unit(ns - ni)
    return z, _angle_deg(ns, -ni), _spread_deg(Fn, Fa, up, down, ns, ni), ((ps, ns), (pi, ni))


def _spread_deg(Fn, Fa, up, down, ns, ni) -> float:
    """Area-weighted RMS angle (deg) of the endplate faces' normals about their planes'."""
    spread = []
    for sel, n in ((up, ns), (down, ni)):
        ang = np.arccos(np.clip(Fn[sel] @ n, -1.0, 1.0))
        spread.append(np.sqrt((Fa[sel] * ang ** 2).sum() / Fa[sel].sum()))
    return float(np.degrees(np.sqrt(np.mean(np.square(spread)))))


def _symmetry_plane(P, tree, normals, z, x0, centre):
    """The mirror plane (unit normal, offset along it from ``centre``) best mapping the
    points ``P`` onto the surface (sampled in ``tree`` with ``normals``)."""
    y0 = np.cross(z, x0)

    def plane(q):
        theta, tilt = q[0], q[1]
        n = np.cos(tilt) * (np.cos(theta) * x0 + np.sin(theta) * y0) + np.sin(tilt) * z
        return _unit(n), q[2]

    def cost(q):
        n, d = plane(q)
        s = (P - centre) @ n - d
        M = P - 2.0 * s[:, None] * n
        dist, i = tree.query(M)
        r = np.abs(np.where(dist < 2.0, ((M - tree.data[i]) * normals[i]).sum(1), dist))
        r = np.sort(r)[: int(0.8 * len(r))]
        return float(r.mean())

    scan = [(cost([t, 0.0, 0.0]), t) for t in np.radians(np.arange(-40.0, 40.1, 5.0))]
    _, t0 = min(scan)
    res = minimize(cost, [t0, 0.0, 0.0], method="Nelder-Mead",
                   options={"xatol": 1e-4, "fatol": 1e-5, "initial_simplex": np.array(
                       [[t0, 0, 0], [t0 + 0.05, 0, 0], [t0, 0.05, 0], [t0, 0, 1.0]]), "maxiter": 400})
    n, d = plane(res.x)
    return n, d, float(res.fun)


def anatomical_axes(vertices, faces, *, body=None, voxel_mm: float = 1.0, n_points: int = 3000,
                    seed: int = 0, endplates=None) -> AnatomicalAxes:
    """A vertebra's anatomical frame from its own shape (see the module docstring).

    Parameters
    ----------
    vertices : (n, 3) array
        Closed surface, model space (RAS mm; the CT's axes give the starting directions).
    faces : (m, 3) int array
        Outward-oriented triangles.
    body : BodyPart, optional
        The surface's body part if already found (:func:`spinereport.models.body_part`).
    voxel_mm : float
        Voxel size used to find the body when ``body`` is not given.
    n_points : int
        Surface points mirrored in the symmetry search.
    seed : int
        Seed of the surface sampling (the result is deterministic).
    endplates : ((point, normal), (point, normal)), optional
        The cranial and caudal endplates' planes where they are known better than the
        surface shows them (fitted to the CT: :func:`spinereport.ctendplates.ct_endplates`),
        normals out of the bone; Z is then the mean of these normals.

    Returns
    -------
    AnatomicalAxes
        Tests false (with ``reason``) when the endplates or the plane cannot be found.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError("vertices must be (n, 3) and faces (m, 3), non-empty")
    nan4 = np.full((4, 4), np.nan)
    if body is None:
        body = body_part(V, F, voxel_mm=voxel_mm)
    voxel_mm = float(np.linalg.norm(body.index_to_model[:3, 0]))
    tri = V[F]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    good = area > 0
    tri, cross, area = tri[good], cross[good], area[good]
    Fn = cross / (2.0 * area[:, None])
    Fc = tri.mean(1)
    # body faces: centroids within the body part grown back to its rims
    region = body.grown()
    Tinv = np.linalg.inv(body.index_to_model)
    idx = np.rint(Fc @ Tinv[:3, :3].T + Tinv[:3, 3]).astype(int)
    inside = ((idx >= 0) & (idx < np.array(region.shape))).all(1)
    in_body = np.zeros(len(Fc), bool)
    in_body[inside] = region[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
    # the body's radius about its axis (a disc of radius R has a mean squared radius R²/2)
    Pb = np.argwhere(body.part) @ body.index_to_model[:3, :3].T + body.index_to_model[:3, 3]
    radius = float(np.sqrt(2.0 * (((Pb - body.centre)[:, :2]) ** 2).sum(1).mean()))
    ez = _endplate_normal(Fc[in_body], Fn[in_body], area[in_body], np.array([0.0, 0.0, 1.0]),
                          body.centre, radius)
    if ez is None:
        return AnatomicalAxes(nan4, reason="endplates not found (too few body faces facing up or down)",
                              body_radius_mm=radius)
    z, wedge, spread, planes = ez
    if endplates is not None:
        (ps, ns), (pi, ni) = ((np.asarray(p, float), _unit(n)) for p, n in endplates)
        z = _unit(ns - ni)
        d = Fn[in_body] @ z
        cone = np.cos(np.radians(40.0))
        wedge = _angle_deg(ns, -ni)
        spread = _spread_deg(Fn[in_body], area[in_body], d > cone, d < -cone, ns, ni)
        planes = ((ps, ns), (pi, ni))
    if z[2] < 0:
        z = -z
    # whole solid's centroid (volume-weighted), for the anterior direction
    vol6 = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    whole = (vol6[:, None] * tri.sum(1)).sum(0) / (4.0 * vol6.sum())
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(area), size=min(n_points, len(area)), p=area / area.sum())
    u, v = rng.random((2, len(pick)))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    P = tri[pick, 0] + u[:, None] * (tri[pick, 1] - tri[pick, 0]) + v[:, None] * (tri[pick, 2] - tri[pick, 0])
    dense = rng.choice(len(area), size=min(20 * n_points, 200000), p=area / area.sum())
    u, v = rng.random((2, len(dense)))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    Q = tri[dense, 0] + u[:, None] * (tri[dense, 1] - tri[dense, 0]) + v[:, None] * (tri[dense, 2] - tri[dense, 0])
    tree = cKDTree(Q)
    x0 = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x0) < 0.3:
        return AnatomicalAxes(nan4, reason="the endplates face sideways: no axial plane to start from")
    x0 = _unit(x0)
    n, _, resid = _symmetry_plane(P, tree, Fn[dense], z, x0, body.centre)
    tilt = 90.0 - _angle_deg(n, z) if _angle_deg(n, z) <= 90 else _angle_deg(n, z) - 90.0
    x = n - (n @ z) * z
    if np.linalg.norm(x) < 1e-6:
        return AnatomicalAxes(nan4, reason="the symmetry plane is axial")
    x = _unit(x)
    ant = body.centre - whole
    ant = ant - (ant @ z) * z
    if np.linalg.norm(ant) < 1.0:
        return AnatomicalAxes(nan4, reason="anterior not told apart from posterior: the body centre lies "
                                           "within 1 mm of the whole vertebra's centroid (no posterior elements?)")
    y = np.cross(z, x)
    if y @ ant < 0:
        x, y = -x, -y
    R = np.column_stack([x, y, z])
    Fr = np.eye(4)
    Fr[:3, :3] = R
    Fr[:3, 3] = body.centre
    return AnatomicalAxes(Fr, wedge, spread, resid, float(abs(tilt)), _angle_deg(y, ant), planes, radius)


def model_anatomical_frame(model) -> np.ndarray | None:
    """A model's anatomical frame (local-anatomical → model, RAS mm, 4×4) from its shape,
    or None where :func:`anatomical_axes` cannot find it (a surface with no front and
    back, or no endplates).

    The axes are found on the surface in model space (the local vertices through
    ``model.frame_ct``): their search starts from the CT's axes (cranial +Z, right +X),
    which a local frame turned from them (an LPS or tilted ``frames.json``) does not keep."""
    F = np.asarray(model.frame_ct, dtype=np.float64)
    V = np.asarray(model.vertices, dtype=np.float64) @ F[:3, :3].T + F[:3, 3]
    try:
        axes = anatomical_axes(V, model.faces)
    except ValueError:
        return None
    return axes.frame if axes else None
