"""A vertebra's endplate planes fitted to the CT itself (stage: models and local frames).

Numerics only. On a thick-slice CT an endplate lies across one slice or two, and where
along the slice axis its edge lies is fixed, per point, only by how much bone and cortex
that slice holds: the cortex's strength and the edge's position trade off, and
a surface moved point by point to the edge (:mod:`spinereport.ctsurface`) comes out
terraced and tilted by a few degrees. One plane fitted to all the voxels about the
endplate's centre at once does not have that freedom: the cancellous bone's value, the
soft tissue's and the cortex's strength are shared by the whole endplate, and wherever
the plane is tilted out of the slices, different points see its edge at different
depths within their slices, which fixes the tilt.

The model of each voxel is that of :mod:`spinereport._ctedges` along the plane's normal
(a step from the cancellous bone ``c`` to the soft tissue ``s``, blurred by the slice's
box and the in-plane blur), at the voxel's height above the plane, with the cortex as
three thin layers at 0.1, 0.4 and 0.7 mm inside the edge (:data:`LAYER_DEPTHS_MM`). ``s``,
``c - s`` and the layers' strengths (non-negative; ``A`` their sum) are solved linearly
for each candidate plane; the plane's offset and two tilts are scanned on a grid, then
refined by Nelder–Mead from the three best.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage
from scipy.optimize import minimize

from ._ctedges import CORTEX_MM, THICK_SLICE_PIXELS, _responses, thick_slices
from .axes import anatomical_axes

__all__ = ["EndplateFit", "fit_endplate", "ct_endplates", "axes_from_ct", "fit_quality", "retilt_endplates"]

NAN = float("nan")
#: Share of the body's radius about its axis that an endplate's fit holds (the rims and
#: the pedicles' roots lie outside).
CENTRAL_SHARE = 0.7
#: The fit's voxels: this far (mm) inside the plane beyond one slice, and this far
#: outside beyond one slice.
INSIDE_MM, OUTSIDE_MM = 4.0, 1.0
#: Depths (mm inside the edge) of the thin layers that model the cortex, each of a
#: non-negative strength: together they hold a cortex 0.2-1 mm thick (a vertebra's
#: endplate is thicker than its shell) where one layer of the shell's depth would tilt
#: the plane where it crosses a slice's boundary.
LAYER_DEPTHS_MM = (0.1, 0.4, 0.7)
#: Weight of the prior on the soft tissue's value, as a share of the voxels' (a
#: tie-breaker, as in :mod:`spinereport._ctedges`).
SOFT_PRIOR_WEIGHT = 0.01
#: Smallest bone contrast (c - s, HU) and number of voxels on each side of a fit; a best
#: fit within the margin of the contrast's floor is pressed against it, and refused.
MIN_CONTRAST_HU, MIN_VOXELS = 30.0, 100
CONTRAST_FLOOR_MARGIN_HU = 1.0
#: Largest angle (deg) between the fitted plane and the surface's one: beyond it the fit
#: found something else.
MAX_TURN_DEG = 12.0


@dataclass(frozen=True)
class EndplateFit:
    """One endplate's plane from the CT.

    Attributes
    ----------
    point, normal : (3,) float64
        A point of the plane and its unit normal pointing out of the bone (model mm);
        NaN when not found.
    rms_hu : float
        RMS residual of the voxels, HU.
    voxels : (int, int)
        Voxels of the fit inside and outside the plane.
    inside_hu, outside_hu, layer_hu_mm : float
        The fitted cancellous bone ``c``, soft tissue ``s`` (HU) and cortical layer ``A``
        (HU·mm).
    turn_deg : float
        Angle between this plane and the one it started from.
    reason : str
        Why no plane was found ("" when it was).
    """

    point: np.ndarray
    normal: np.ndarray
    rms_hu: float = NAN
    voxels: tuple = (0, 0)
    inside_hu: float = NAN
    outside_hu: float = NAN
    layer_hu_mm: float = NAN
    turn_deg: float = NAN
    reason: str = ""

    def __bool__(self) -> bool:
        return not self.reason


def _failed(reason: str) -> EndplateFit:
    return EndplateFit(np.full(3, NAN), np.full(3, NAN), reason=reason)


def fit_endplate(P, values, point, normal, *, slice_axis, slice_mm: float, blur_mm: float,
                 soft_hu: float) -> EndplateFit:
    """The plane of one endplate fitted to voxels about it.

    Parameters
    ----------
    P : (k, 3) array
        Voxel centres (model mm) about the endplate's centre: inside the bone and in the
        soft tissue (the disc) beyond it, none of another structure.
    values : (k,) array
        Their CT values, HU.
    point, normal : (3,) arrays
        The starting plane (from the surface), normal out of the bone.
    slice_axis : (3,) array
        Unit vector of the CT's slice axis (model frame).
    slice_mm : float
        Slice thickness (the slice's box along its axis), mm.
    blur_mm : float
        In-plane blur (Gaussian SD), mm.
    soft_hu : float
        The soft tissue's expected value (a weak prior), HU.

    Returns
    -------
    EndplateFit
    """
    P = np.asarray(P, float)
    v = np.asarray(values, float)
    p0 = np.asarray(point, float)
    n0 = np.asarray(normal, float) / np.linalg.norm(normal)
    a3 = np.asarray(slice_axis, float) / np.linalg.norm(slice_axis)
    W = float(slice_mm)
    e1 = np.cross(n0, a3 if abs(n0 @ a3) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n0, e1)
    lam = SOFT_PRIOR_WEIGHT * len(v)
    v_p = np.r_[v, np.sqrt(lam) * soft_hu]

    def plane(q):
        n = n0 + q[1] * e1 + q[2] * e2
        n = n / np.linalg.norm(n)
        return p0 + q[0] * n0, n

    def solve(q):
        p, n = plane(q)
        t = (P - p) @ n
        nz = abs(float(n @ a3))
        sig = np.sqrt(blur_mm ** 2 * (1.0 - nz ** 2) + (0.1 * W * nz) ** 2)
        sg, bx = np.full((1, 1), sig), np.full((1, 1), W * nz)
        step = _responses(np.zeros((1, 1)), t[None, :], sg, bx)[0][0]
        # the cortex as thin layers at increasing depth: their strengths (non-negative)
        # give it the thickness it has
        layers = [_responses(np.full((1, 1), CORTEX_MM / 2 - d), t[None, :], sg, bx)[1][0] for d in LAYER_DEPTHS_MM]
        X = np.column_stack([np.ones_like(t), step, *layers])
        X_p = np.vstack([X, [np.sqrt(lam)] + [0.0] * (X.shape[1] - 1)])
        cols = list(range(X.shape[1]))
        while True:
            b = np.linalg.lstsq(X_p[:, cols], v_p, rcond=None)[0]
            neg = [c for c, x in zip(cols, b) if c >= 2 and x < 0]
            if not neg:
                break
            cols.remove(min(neg, key=lambda c: b[cols.index(c)]))   # no negative cortex
        beta = np.zeros(X.shape[1])
        beta[cols] = b
        r = v - X @ beta
        return float(np.mean(r * r)), np.r_[beta[:2], beta[2:].sum()], t

    def plausible(beta, t):
        """An edge (bone at least MIN_CONTRAST_HU above the soft tissue, whose value lies
        nearer the soft tissue's expected one than the bone's) with voxels on both sides."""
        inside = int((t < 0).sum())
        return (beta[1] >= MIN_CONTRAST_HU and beta[0] < 0.5 * (beta[0] + beta[1] + soft_hu)
                and min(inside, len(t) - inside) >= MIN_VOXELS)

    def cost(q):
        c, beta, t = solve(q)
        return c if plausible(beta, t) else 1e12 + c

    reach = max(W, 1.5)
    tilts = np.tan(np.radians(np.arange(-10.0, 10.1, 2.0)))
    scan = sorted((cost([d, a, b]), d, a, b) for d in np.arange(-reach, reach + 1e-9, 0.25)
                  for a in tilts for b in tilts[::2])
    best = None
    for c0, d0, a0, b0 in scan[:3]:
        if c0 >= 1e12:
            break
        simplex = [[d0, a0, b0], [d0 + 0.3, a0, b0], [d0, a0 + 0.02, b0], [d0, a0, b0 + 0.02]]
        res = minimize(cost, [d0, a0, b0], method="Nelder-Mead",
                       options={"xatol": 1e-4, "fatol": 1e-3, "initial_simplex": simplex, "maxiter": 600})
        if best is None or res.fun < best.fun:
            best = res
    if best is None or best.fun >= 1e12:
        return _failed(f"no plane with the bone at least {MIN_CONTRAST_HU:.0f} HU above the soft tissue, "
                       f"the soft tissue beyond it nearer {soft_hu:.0f} HU than the bone, and {MIN_VOXELS} "
                       "voxels on each side")
    c, beta, t = solve(best.x)
    p, n = plane(best.x)
    if beta[1] < MIN_CONTRAST_HU + CONTRAST_FLOOR_MARGIN_HU:
        # the best plausible plane lies on the floor: the best fit of all has less contrast,
        # so the CT does not show this endplate's edge as a step
        return _failed(f"the best plane's bone contrast ({beta[1]:.0f} HU) is at the {MIN_CONTRAST_HU:.0f} HU "
                       "floor: the CT shows no clear edge there")
    turn = float(np.degrees(np.arccos(np.clip(n @ n0, -1.0, 1.0))))
    inside, outside = int((t < 0).sum()), int((t >= 0).sum())
    fit = EndplateFit(p, n, float(np.sqrt(c)), (inside, outside), float(beta[0] + beta[1]), float(beta[0]),
                      float(beta[2]), turn)
    if turn > MAX_TURN_DEG:
        return replace(fit, reason=f"the plane turned {turn:.1f}° from the surface's (at most {MAX_TURN_DEG:.0f}°)")
    return fit


def ct_endplates(hu, affine, mask, others, endplates, centre, radius_mm: float, *, blur_mm: float
                 ) -> tuple[EndplateFit, EndplateFit]:
    """Both endplates of a vertebra refitted to its CT.

    Parameters
    ----------
    hu : (nx, ny, nz) array
        CT values, HU.
    affine : (4, 4) array
        Voxel index -> model mm.
    mask : (nx, ny, nz) bool array
        This vertebra's label.
    others : (nx, ny, nz) bool array or None
        Every other structure's label (its voxels are left out).
    endplates : ((point, normal), (point, normal))
        The cranial and caudal planes found on the surface
        (:attr:`spinereport.axes.AnatomicalAxes.endplates`), normals out of the bone.
    centre : (3,) array
        The body centre, model mm.
    radius_mm : float
        The body's radius about its axis, mm.
    blur_mm : float
        The CT's in-plane blur (Gaussian SD), mm.

    Returns
    -------
    (EndplateFit, EndplateFit)
        Cranial, caudal.
    """
    hu = np.asarray(hu)
    A = np.asarray(affine, float)
    spacing = np.sqrt((A[:3, :3] ** 2).sum(axis=0))
    a3 = A[:3, 2] / spacing[2]
    W = float(spacing[2])
    own = np.asarray(mask, bool)
    near = ndimage.binary_dilation(own, iterations=3)
    if others is not None:
        near &= ~(np.asarray(others, bool) & ~own)
    idx = np.argwhere(near)
    P = idx @ A[:3, :3].T + A[:3, 3]
    vals = hu[tuple(idx.T)].astype(float)
    ring = near & ~own                           # the soft tissue about the label
    soft = float(np.median(hu[ring])) if ring.any() else 40.0
    c = np.asarray(centre, float)
    fits = []
    for point, normal in endplates:
        p0 = np.asarray(point, float)
        n0 = np.asarray(normal, float) / np.linalg.norm(normal)
        h = (P - p0) @ n0
        radial = np.linalg.norm((P - c) - np.outer((P - c) @ n0, n0), axis=1)
        keep = (radial < CENTRAL_SHARE * radius_mm) & (h > -(W + INSIDE_MM)) & (h < W + OUTSIDE_MM)
        if keep.sum() < 2 * MIN_VOXELS:
            fits.append(_failed(f"too few voxels about the endplate ({int(keep.sum())})"))
            continue
        fits.append(fit_endplate(P[keep], vals[keep], p0, n0, slice_axis=a3, slice_mm=W, blur_mm=blur_mm,
                                 soft_hu=soft))
    return fits[0], fits[1]


def axes_from_ct(hu, affine, mask, others, vertices, faces, body, axes, *, blur_mm: float):
    """A vertebra's anatomical axes with Z from its endplates fitted to the CT.

    Parameters
    ----------
    hu, affine, mask, others
        As :func:`ct_endplates`.
    vertices, faces : arrays
        The vertebra's surface (model mm).
    body : BodyPart
        Its body part (:func:`spinereport.models.body_part`).
    axes : AnatomicalAxes
        The axes found on the surface alone.
    blur_mm : float
        The CT's in-plane blur (Gaussian SD), mm.

    Returns
    -------
    (AnatomicalAxes, str, tuple of EndplateFit)
        The axes; where Z came from: ``"ct"``, or ``"surface"`` with the reason (the
        slices are not thick, where the surface's own endplates are as good, or an
        endplate could not be fitted); and the endplates' fits (empty when none was tried).
    """
    spacing = np.sqrt((np.asarray(affine, float)[:3, :3] ** 2).sum(axis=0))
    if not thick_slices(spacing):          # only there is a surface terraced at its endplates
        return axes, (f"surface: the slices ({spacing[2]:.2f} mm) are not thicker than {THICK_SLICE_PIXELS} "
                      "pixels, and the surface holds the endplates' tilt"), ()
    if not axes or len(axes.endplates) != 2:
        return axes, "surface: no endplates on the surface to start from", ()
    fits = ct_endplates(hu, affine, mask, others, axes.endplates, axes.frame[:3, 3], axes.body_radius_mm,
                        blur_mm=blur_mm)
    for name, fit in zip(("cranial", "caudal"), fits):
        if not fit:
            return axes, f"surface: the {name} endplate was not fitted to the CT ({fit.reason})", fits
    cranial, caudal = fits
    refit = anatomical_axes(vertices, faces, body=body,
                            endplates=((cranial.point, cranial.normal), (caudal.point, caudal.normal)))
    return (refit, "ct", fits) if refit else (axes, f"surface: {refit.reason}", fits)


def fit_quality(fits) -> dict:
    """The endplates' fits in numbers (for models.json; NaN where not fitted): the
    smaller bone contrast ``c - s`` (HU), the larger RMS residual (HU) and the larger turn
    from the surface's planes (deg) of the two."""
    ok = [f for f in fits if f]
    if len(ok) != 2:
        return {"z_ct_contrast_hu": NAN, "z_ct_rms_hu": NAN, "z_ct_turn_deg": NAN}
    return {"z_ct_contrast_hu": min(f.inside_hu - f.outside_hu for f in ok),
            "z_ct_rms_hu": max(f.rms_hu for f in ok), "z_ct_turn_deg": max(f.turn_deg for f in ok)}


#: Depth (mm, into the bone from the endplate's plane) down to which the body's surface
#: takes an endplate's whole tilt correction, and over which the correction then fades out.
RETILT_FULL_MM, RETILT_FADE_MM = 1.0, 4.0
#: Distance (mm) outside the grown body part (:meth:`spinereport.models.BodyPart.grown`)
#: over which the correction fades out: the arch keeps its place.
RETILT_BODY_FADE_MM = 3.0


def retilt_endplates(vertices, body, surface_planes, fits):
    """The surface with each fitted endplate turned to the tilt its CT fit found.

    On thick slices a surface's endplate is terraced and tilted by a few degrees, and an
    outline fit sees its rims. Each endplate fitted to the CT (:func:`ct_endplates`)
    keeps its surface plane's offset at the body's axis but takes the fitted plane's
    tilt: the body's vertices move along the surface plane's normal by the height between
    the two planes, in full at the endplate and fading out into the body and away from it.

    Parameters
    ----------
    vertices : (n, 3) array
        The surface, model mm.
    body : BodyPart
        Its body part (:func:`spinereport.models.body_part`).
    surface_planes : ((point, normal), (point, normal))
        The surface's cranial and caudal endplate planes, normals out of the bone.
    fits : (EndplateFit, EndplateFit)
        Their fits to the CT; an endplate whose fit failed is left as it is.

    Returns
    -------
    (n, 3) float64
        The moved vertices.
    """
    V = np.asarray(vertices, float)
    out = V.copy()
    Tinv = np.linalg.inv(body.index_to_model)
    idx = np.rint(V @ Tinv[:3, :3].T + Tinv[:3, 3]).astype(int)
    idx = np.clip(idx, 0, np.array(body.part.shape) - 1)
    voxel_mm = float(np.linalg.norm(body.index_to_model[:3, 0]))
    outside = ndimage.distance_transform_edt(~body.grown()) * voxel_mm
    w_body = np.clip(1.0 - (outside[tuple(idx.T)] - voxel_mm) / RETILT_BODY_FADE_MM, 0.0, 1.0)
    c = np.asarray(body.centre, float)
    for (ps, ns), fit in zip(surface_planes, fits):
        if not fit:
            continue
        ns = np.asarray(ns, float) / np.linalg.norm(ns)
        nc = fit.normal
        q0 = c + ns * ((np.asarray(ps, float) - c) @ ns)      # the surface plane at the axis
        # height along ns of the CT-tilted plane through q0 above the surface plane
        R = V - q0
        inplane = R - np.outer(R @ ns, ns)
        dh = -(inplane @ nc) / (ns @ nc)
        depth = -(R @ ns)                                      # into the bone from the plane
        w = w_body * np.clip(1.0 - (depth - RETILT_FULL_MM) / RETILT_FADE_MM, 0.0, 1.0)
        w[depth < -RETILT_FADE_MM] = 0.0                       # the neighbour's side of the disc
        out += np.outer(w * dh, ns)
    return out
