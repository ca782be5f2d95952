"""Pose of one vertebra by minimising D_mean (the paper's equation 1) with Nelder–Mead.

The optimiser is handed a cost (:class:`PoseCost`: a model, its views, a pose
parameterisation) and implements none of them.

Parameterisation: ``p = (rx, ry, rz, tx, ty, tz)`` (degrees, mm) about a base pose
``T0`` (local → world): ``R = Rz(rz) Ry(ry) Rx(rx) · R0`` (turns about the world axes,
x first, about the vertebra's local origin, the body centroid) and
``t = t0 + (tx, ty, tz)``. Every Nelder–Mead restart re-centres ``T0`` on the best pose. The paper's
start is ``R0 = I`` at the body centre triangulated from the two views.

Search (:func:`fit_vertebra`):

1. *starts* — the paper's zero rotation; the in-plane angles read from the picked
   contours (principal axis of the picked points against that of the model's outline,
   per view: the frontal view gives the rotation about Y, the lateral about X); any
   poses handed in (the pipeline hands in the already-fitted neighbour's orientation).
   Each is scored on a decimated model after a short translation-only search (Gauss–Newton
   steps, :func:`_irls` on the translation, or Nelder–Mead with ``translation_gn=False``);
   the best goes on.
2. *coarse* — Nelder–Mead in 6-D on the decimated model (``coarse_faces`` triangles, the
   outline's pieces ``coarse_raster_mm`` long, and without the hole test —
   ``coarse_holes``, see :func:`spinereport.silhouette.outline_distances`), restarted
   from its best point with a simplex half as large until a restart gains less than
   ``10 · coarse_fatol``. Axial rotation is the least observable turn, so the
   optimum is then turned by ±``axial_probe_deg`` about Z; a probe that scores within
   ``axial_margin_mm`` after a translation search is optimised too, and kept if lower.
3. *fine* — on the full model, from the coarse optimum: damped Gauss–Newton steps on
   D_mean as iteratively reweighted least squares (:func:`_irls`; the derivatives of the
   point-to-outline distances come from :meth:`PoseCost.linearised`, a step is kept only
   when D_mean itself falls; without the hole test unless ``gn_holes``), then Nelder–Mead
   on a simplex shaped like the valley — along
   the principal directions of the Gauss–Newton curvature, each as long as the step that
   raises D_mean by ``whiten_mm`` (:func:`_whitening`) — restarted until a restart gains
   less than ``restart_tol_mm``, also without the hole test (``nm_holes``); where that
   optimum's value is not D_mean's (a picked point nearest to a hole's rim, ~1 level in 4)
   Nelder–Mead goes on with the test. Nelder–Mead has the last word, so the optimum is
   D_mean's (not the least-squares proxy's, nor the hole-free outline's). With ``fine_irls=False`` the stage is the plain
   Nelder–Mead on an axis-aligned ``fine_simplex``. The reference vertebrae get a tighter
   ``white_xatol`` and more restarts (:class:`spinereport.pipeline.RunOptions`). Evaluations near the
   current centre use the active sets of :class:`PoseCost`, which give the full model's
   value exactly. The reported D_mean is the full model's at the optimum.

The outline is classified on a raster whose pixel is about ``fine_raster_mm`` (0.09 mm)
at the detector (``coarse_raster_mm`` in the coarse stages): at that size D_mean no longer
changes with the raster (0.35 mm pixels: 4 raster pixels per detector pixel).

Tolerances (:class:`FitOptions`): coarse simplex ``xatol`` 0.3 (deg, mm), ``fatol``
1e-2 mm, up to ``coarse_restarts`` 1, on 2,500 triangles (the fine stage finishes the job;
the reference vertebrae keep 0.1, 3e-3 mm, 2 and 4,000); fine: Gauss–Newton until
a step gains < 1e-5 mm, then ``white_xatol`` 0.08 in the shaped coordinates (a D_mean rise of
~1e-4 mm; the reference vertebrae 0.02) or ``xatol`` 0.02 on the axis simplex, ``fatol`` 1e-4 mm (well below the spread of
the optimum under 0.5 mm picking noise); restarts stop below 1e-4 mm improvement, or after
``max_restarts``; ``max_evaluations`` bounds the whole search.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from . import _kernels as K
from .geometry import posed_rational
from .models import VertebraModel
from .silhouette import MARGIN_PX, PIECE_PX, PROBE_STEPS, outer_segments, outline_distances, outline_nearest

__all__ = ["FitOptions", "ViewData", "PoseCost", "FitResult", "fit_vertebra", "pose_from_params",
           "contour_angle_start", "raster_factor", "refine_vertebra"]


@dataclass(frozen=True)
class FitOptions:
    """Knobs of the search; defaults are the product's settings."""

    coarse_faces: int = 2500
    coarse_raster_mm: float = 0.35
    fine_raster_mm: float = 0.09
    report_raster_mm: float = 0.09
    coarse_simplex: tuple = (4.0, 4.0, 4.0, 2.0, 2.0, 2.0)
    fine_simplex: tuple = (0.5, 0.5, 0.5, 0.25, 0.25, 0.25)
    coarse_xatol: float = 0.3
    coarse_fatol: float = 1e-2
    coarse_restarts: int = 1
    coarse_holes: bool = False
    gn_holes: bool = False
    nm_holes: bool = False
    fine_irls: bool = True
    whiten_mm: float | None = 0.01
    white_xatol: float = 0.08
    xatol: float = 0.02
    fatol: float = 1e-4
    restart_tol_mm: float = 1e-4
    max_restarts: int = 1
    axial_margin_mm: float = 0.15
    active_deg: float | None = 4.0
    max_evaluations: int = 3000
    axial_probe_deg: float = 10.0
    use_contour_angles: bool = True
    translation_gn: bool = True
    #: Polish the fine stage's Gauss–Newton optimum with Nelder–Mead (else Gauss–Newton's
    #: optimum is the result).
    fine_nm: bool = True
    #: The fine stage's Gauss–Newton stops when a step gains less than this (mm).
    gn_tol_mm: float = 1e-5


@dataclass(frozen=True)
class ViewData:
    """One view's camera and the contour points picked on it.

    ``contour`` is ``(p, 2)`` pixels ``[column, row]``; ``spacing_mm`` ``(s_row, s_col)``.
    """

    name: str
    camera: object
    contour: np.ndarray
    spacing_mm: tuple


#: The active sets serve poses within this distance (mm) of where they were built (and
#: within the active turn): the beam's direction hardly changes over it.
ACTIVE_SHIFT_MM = 5.0


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle of the rotation between the poses ``A`` and ``B`` (4×4), degrees."""
    dR = A[:3, :3] @ B[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))


def _euler_xyz(deg) -> np.ndarray:
    """``Rz(c) Ry(b) Rx(a)`` for ``deg = (a, b, c)`` degrees: turns about the fixed axes, x
    first (scipy's ``Rotation.from_euler("xyz", ...)``, without its overhead in the hot loop)."""
    # math's functions on floats: the same values as numpy's here, without the overhead
    a, b, c = (math.radians(float(v)) for v in deg)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return np.array([[cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa],
                     [sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa],
                     [-sb, cb * sa, cb * ca]])


def pose_from_params(params, base: np.ndarray) -> np.ndarray:
    """4×4 local → world pose for parameters ``(rx, ry, rz, tx, ty, tz)`` about ``base``."""
    p = np.asarray(params, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = _euler_xyz(p[:3]) @ base[:3, :3]
    T[:3, 3] = base[:3, 3] + p[3:]
    return T


class PoseCost:
    """D_mean of a model at a pose over a set of views (equation 1), mm at the detector.

    Calling it with parameters (about ``base``) counts an evaluation; ``per_view(pose)``
    gives the terms.

    With ``active_deg``, each view keeps an *active set*: the edges that can be on the
    silhouette while the model turns by at most ``active_deg`` from the pose the sets were
    built at (an edge whose two faces both face the beam, or both face away, by more than
    ``active_deg + 1°`` there cannot flip), with their faces and vertices. Poses within
    that turn are evaluated on the active set only — the same outline, far fewer
    vertices — and others on the whole model, so the value is always the whole model's
    D_mean. :meth:`set_base` rebuilds the sets when the base has moved away from them.

    ``holes=False`` evaluates without the hole test (see
    :func:`spinereport.silhouette.outline_distances`): for the search stages only.

    ``active_cache``: a dict, owned by the caller, that keeps the active sets built for
    this model and cameras, so that the next cost on them (a refit from a nearby pose)
    reuses them instead of building its own. The values are the same either way.
    """

    def __init__(self, model: VertebraModel, views, *, up: int, active_deg: float | None = None,
                 holes: bool = True, active_cache: dict | None = None):
        self.model = model
        self.views = list(views)
        self.up = up
        self.holes = holes
        self.edges, self.edge_faces = model.edges
        self.evaluations = 0
        self.active_deg = active_deg
        self._scales = [(v.spacing_mm[1], v.spacing_mm[0]) for v in self.views]
        self._vertices = np.ascontiguousarray(model.vertices, dtype=np.float64)
        self._contours = [np.ascontiguousarray(v.contour, dtype=np.float64).reshape(-1, 2) for v in self.views]
        self._active = None
        self._active_base = None
        self._cache = {} if active_cache is None else active_cache
        self._key = (id(model), self.active_deg, tuple((v.name, id(v.camera)) for v in self.views))
        self.base = np.eye(4)

    def set_base(self, base: np.ndarray):
        """Re-centre the parameters on ``base``. The active sets are rebuilt only when the
        base has turned by more than a quarter of ``active_deg`` (or moved 5 mm) from where
        they were built; each evaluation checks its pose against that, so values stay exact."""
        self.base = np.array(base, dtype=np.float64)
        if self.active_deg is not None and not self._near_active(self._active_base):
            self._build_active()

    def _near_active(self, built, turn_deg=None, at=None) -> bool:
        """Whether the sets built at ``built`` serve ``at`` (default the base): within
        ``turn_deg`` (default a quarter of the active turn) and ``ACTIVE_SHIFT_MM``."""
        at = self.base if at is None else at
        turn = self.active_deg / 4 if turn_deg is None else turn_deg
        return built is not None and (_angle_deg(at, built) <= turn
                                      and np.linalg.norm(at[:3, 3] - built[:3, 3]) <= ACTIVE_SHIFT_MM)

    def _build_active(self, at=None):
        """Active sets for poses about ``at`` (default the base): another cost's from the
        shared cache when they were built near enough, else new ones."""
        at = self.base if at is None else np.asarray(at, dtype=np.float64)
        cached = self._cache.get(self._key)
        cameras = tuple(v.camera for v in self.views)
        # Another cost's sets serve a pose up to half the active turn from theirs: the
        # refits that share them move a fraction of a degree (and any pose beyond the
        # active turn is evaluated on the whole model anyway).
        if (cached is not None and cached[0] is self.model and all(a is b for a, b in zip(cached[1], cameras))
                and self._near_active(cached[2], self.active_deg / 2, at)):
            self._active_base, self._active = cached[2], cached[3]
            return
        self._active_base = at.copy()
        self._active = [self._active_set(v) for v in self.views]
        self._cache[self._key] = (self.model, cameras, self._active_base, self._active)

    def _active_set(self, view):
        m = self.model
        local = self._cache.get(("local", id(m)))
        if local is None or local[0] is not m:
            n, c = K.face_frames(np.ascontiguousarray(m.vertices, dtype=np.float64), np.ascontiguousarray(m.faces))
            local = self._cache[("local", id(m))] = (m, n, c)
        _, n_loc, c_loc = local
        M, o = view.camera.ray_affine()
        c = K.beam_cosines(n_loc, c_loc, np.ascontiguousarray(self._active_base[:3, :3]),
                           np.ascontiguousarray(self._active_base[:3, 3]), M, o)
        lim = np.sin(np.radians(self.active_deg + 1.0))
        vid, faces, edges, ef = K.active_subset(c, lim, m.faces, self.edges,
                                                self.edge_faces, len(m.vertices))
        return np.ascontiguousarray(m.vertices[vid], dtype=np.float64), faces, edges, ef

    def _within(self, pose) -> bool:
        if self.active_deg is None:
            return False
        if self._active_base is None:
            self._build_active(pose)
        return (_angle_deg(pose, self._active_base) <= self.active_deg
                and np.linalg.norm(pose[:3, 3] - self._active_base[:3, 3]) <= ACTIVE_SHIFT_MM)

    def per_view(self, pose: np.ndarray) -> list[float]:
        active = self._within(pose)
        out = []
        for i, (v, scale) in enumerate(zip(self.views, self._scales)):
            if active:
                V, F, E, EF = self._active[i]
            else:
                V, F, E, EF = self._vertices, self.model.faces, self.edges, self.edge_faces
            A, B = posed_rational(v.camera, pose)
            if self.holes:
                d = outline_distances(K.project_rational(V, A, B), F, E, EF, self._contours[i], scale, up=self.up)
            else:       # projected_outline_distances, called directly in the search's loop
                d = K.projected_distances(V, A, B, F, E, EF, self._contours[i], float(scale[0]), float(scale[1]),
                                          float(self.up), float(MARGIN_PX), PIECE_PX, PROBE_STEPS)
            out.append(float(d.mean()))
        return out

    def __call__(self, params) -> float:
        self.evaluations += 1
        return float(sum(self.per_view(pose_from_params(params, self.base))))

    def linearised(self, params, step: float = 1e-3):
        """D_mean's terms at ``params`` and their derivatives (one evaluation).

        Returns ``(d (n,), J (n, 6), w (n,))`` over the picked points of all views:
        ``D_mean = Σ w d``; ``J[i]`` is the derivative of ``d[i]`` (mm per degree or mm),
        the nearest outline point held on its silhouette edge — exact while the outline
        keeps its edges, which is what a local step needs. The edge's end points are
        differentiated by ``step`` differences of the camera's own projection.
        """
        self.evaluations += 1
        pose = pose_from_params(params, self.base)
        active = self._within(pose)
        stepped = np.empty((6, 4, 4))
        for k in range(6):
            pk = np.array(params, dtype=np.float64)
            pk[k] += step
            if k < 3:
                stepped[k] = pose_from_params(pk, self.base)
            else:
                # a translation step keeps the pose's rotation (the same numbers)
                stepped[k] = pose
                stepped[k, :3, 3] = self.base[:3, 3] + pk[3:]
        ds, Js, ws = [], [], []
        for i, (v, scale) in enumerate(zip(self.views, self._scales)):
            if active:
                V, F, E, EF = self._active[i]
            else:
                V, F, E, EF = self._vertices, self.model.faces, self.edges, self.edge_faces
            A, B = posed_rational(v.camera, pose)
            As, Bs = posed_rational(v.camera, stepped)
            pts = self._contours[i]
            if not self.holes:
                # the same chain as below, in one compiled call
                d, J = K.outline_linearised(V, A, B, As, Bs, F, E, EF, pts, float(scale[0]), float(scale[1]),
                                            float(self.up), float(MARGIN_PX), PIECE_PX, PROBE_STEPS, float(step))
            else:
                uv = K.project_rational(V, A, B)
                d, vert, t = outline_nearest(uv, F, E, EF, pts, scale, up=self.up, margin_px=MARGIN_PX,
                                             holes=True)
                J = K.nearest_jacobian(V, uv, np.ascontiguousarray(vert, dtype=np.int64), t, As, Bs, pts,
                                       float(scale[0]), float(scale[1]), float(step))
            ds.append(d)
            Js.append(J)
            ws.append(np.full(len(d), 1.0 / max(len(d), 1)))
        return np.concatenate(ds), np.vstack(Js), np.concatenate(ws)


@dataclass
class FitResult:
    """A fitted pose and how it was reached."""

    pose: np.ndarray
    d_mean_mm: float
    d_mean_views_mm: tuple
    evaluations: int
    seconds: float
    start_label: str = ""
    starts: list = field(default_factory=list)    # (label, coarse D_mean) tried
    stage_evaluations: dict = field(default_factory=dict)


def raster_factor(views, raster_mm: float) -> int:
    """Raster resolution (per detector pixel) whose pixel is about ``raster_mm`` at the
    detector: what the outline's classification needs is set in mm, not in pixels."""
    pixel = min(min(v.spacing_mm) for v in views)
    return max(1, int(round(pixel / raster_mm)))


def _simplex(x0, steps):
    S = np.tile(np.asarray(x0, float), (7, 1))
    for i, s in enumerate(steps):
        S[i + 1, i] += s
    return S


def _nelder_mead(cost, pose, steps, budget: int, *, xatol, fatol, restart_tol, max_restarts, basis=None):
    """Nelder–Mead about ``pose``, restarted from its best point (the cost re-centred on
    it, which also rebuilds its active sets) until a restart improves by less than
    ``restart_tol`` (mm), with a simplex half as large each time. With ``basis`` (6×6,
    columns), the search runs in the coordinates ``y`` of ``params = basis @ y`` (steps
    and ``xatol`` then in ``y``). Returns ``(pose, D_mean)``."""
    cost.set_base(pose)
    f = cost(np.zeros(6))
    steps = np.asarray(steps, float)
    M = np.eye(6) if basis is None else np.asarray(basis, float)

    def fun(y):
        return cost(M @ y)

    for _ in range(max_restarts):
        before = cost.evaluations
        res = minimize(fun, np.zeros(6), method="Nelder-Mead",
                       options={"initial_simplex": _simplex(np.zeros(6), steps), "xatol": xatol,
                                "fatol": fatol, "maxfev": max(budget, 50)})
        budget -= cost.evaluations - before
        improved = f - res.fun
        if res.fun < f:
            pose, f = pose_from_params(M @ res.x, cost.base), float(res.fun)
            cost.set_base(pose)
        if improved < restart_tol or budget <= 0:
            break
        steps = steps * 0.5
    return pose, f


def _irls(cost, pose, *, max_iter: int = 25, tol: float = 1e-5, floor_mm: float = 0.02, free=None):
    """Damped Gauss–Newton on D_mean as iteratively reweighted least squares: each step
    minimises ``Σ w_i / max(d_i, floor) (d_i + J_i δ)²`` (``d``, ``J`` from
    :meth:`PoseCost.linearised`, whose gradient is D_mean's), with Levenberg–Marquardt
    damping; a step is kept only if D_mean itself falls. Stops when a step gains less than
    ``tol`` mm. ``free`` (indices) restricts the steps to some parameters. Returns
    ``(pose, D_mean, H)``, ``H`` the last curvature ``Σ w_i / max(d_i, floor) J_iᵀ J_i`` of the free
    parameters (None if no step was linearised)."""
    cost.set_base(pose)
    x = np.zeros(6)
    # Each trial step is linearised at once (its distances are D_mean's terms), so an
    # accepted step's derivatives come with its value.
    d, J, w = cost.linearised(x)
    f = float((w * d).sum())
    mu = 1e-2
    H = None
    free = np.arange(6) if free is None else np.asarray(free)
    for _ in range(max_iter):
        if not np.isfinite(d).all():
            break
        Jf = J[:, free]
        W = w / np.maximum(d, floor_mm)
        H = Jf.T @ (W[:, None] * Jf)
        g = Jf.T @ w
        gained = 0.0
        for _ in range(6):
            delta = np.zeros(6)
            try:
                delta[free] = -np.linalg.solve(H + mu * np.diag(np.diag(H) + 1e-9), g)
            except np.linalg.LinAlgError:
                break
            dn, Jn, wn = cost.linearised(x + delta)
            fn = float((wn * dn).sum())
            if fn < f:
                gained, f, x = f - fn, fn, x + delta
                d, J, w = dn, Jn, wn
                mu = max(mu / 3.0, 1e-4)
                break
            mu *= 8.0
        if gained < tol:
            break
    return pose_from_params(x, cost.base), f, H


def _whitening(H, *, rise_mm: float, cap: float = 2.0):
    """Columns: the principal directions of the local curvature ``H`` of D_mean (from
    :func:`_irls`), each scaled to the step that raises D_mean by about ``rise_mm``
    (at most ``cap`` degrees or mm): a simplex on them is shaped like the valley."""
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    size = np.minimum(np.sqrt(2.0 * rise_mm / np.maximum(lam, 1e-12)), cap)
    return V * size


def _translation_search(cost, pose, maxfev=60, gauss_newton=False):
    """Short search over the translation only, the rotation held; ``(D_mean, pose)``.
    Nelder–Mead, or with ``gauss_newton`` the steps of :func:`_irls` (a handful of
    evaluations)."""
    if gauss_newton:
        P, f, _ = _irls(cost, pose, max_iter=12, tol=1e-3, free=(3, 4, 5))
        return f, P
    cost.set_base(pose)

    def tcost(t):
        return cost(np.r_[0.0, 0.0, 0.0, t])

    r = minimize(tcost, np.zeros(3), method="Nelder-Mead",
                 options={"initial_simplex": _simplex(np.zeros(3), [2.0, 2.0, 2.0])[:4],
                          "xatol": 0.05, "fatol": 1e-3, "maxfev": maxfev})
    return float(r.fun), pose_from_params(np.r_[0.0, 0.0, 0.0, r.x], pose)


def _principal_angle(points, weights=None) -> float:
    """Orientation in degrees of the principal axis of 2D points (mm), in (-90, 90]."""
    P = np.asarray(points, float)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, float)
    c = (P * w[:, None]).sum(0) / w.sum()
    d = P - c
    C = (d * w[:, None]).T @ d
    evals, evecs = np.linalg.eigh(C)
    v = evecs[:, 1]
    return float(np.degrees(np.arctan2(v[1], v[0])))


def _wrap90(a):
    return (a + 90.0) % 180.0 - 90.0


def contour_angle_start(model: VertebraModel, views, base: np.ndarray, *, up: int = 2,
                        probe_deg: float = 20.0, max_deg: float = 45.0) -> np.ndarray:
    """Rotation parameters read from the picked contours (see the module docstring).

    For each view the principal axis of the picked points is compared with that of the
    model's projected outline at ``base``, and the difference turned into a rotation
    about the view's beam axis (world Y for the frontal view, world X for the lateral).
    The image angle does not follow the 3D turn one to one (EOS magnifies only
    horizontally), so the response is measured: the model is turned by ``probe_deg``
    and the outline's axis measured again; the turn is the difference divided by that
    slope, clipped to ``±max_deg``. Returns ``(6,)`` parameters (translations zero).
    """
    edges, edge_faces = model.edges

    def axis_angle(view, params):
        uv = view.camera.project(model.world_vertices(pose_from_params(params, base)))
        seg = outer_segments(uv, model.faces, edges, edge_faces, up=up)
        if len(seg) < 3:
            return None
        mm = np.array([view.spacing_mm[1], view.spacing_mm[0]])
        return _principal_angle(seg.mean(axis=1) * mm,
                                np.linalg.norm((seg[:, 1] - seg[:, 0]) * mm, axis=1) + 1e-9)

    p = np.zeros(6)
    for v in views:
        k = 1 if v.name == "frontal" else 0          # beam along world Y, or along world X
        if len(v.contour) < 3:
            continue
        probe = np.zeros(6)
        probe[k] = probe_deg
        a0, a1 = axis_angle(v, np.zeros(6)), axis_angle(v, probe)
        if a0 is None or a1 is None:
            continue
        slope = _wrap90(a1 - a0) / probe_deg
        if abs(slope) < 0.2:                          # the outline's axis hardly turns
            continue
        mm = np.array([v.spacing_mm[1], v.spacing_mm[0]])
        turn = _wrap90(_principal_angle(v.contour * mm) - a0) / slope
        p[k] = float(np.clip(turn, -max_deg, max_deg))
    return p


def fit_vertebra(model: VertebraModel, views, start_pose: np.ndarray, *, options: FitOptions = FitOptions(),
                 extra_starts=(), coarse_model: VertebraModel | None = None,
                 active_cache: dict | None = None) -> FitResult:
    """Fit one vertebra's pose to its picked contours (see the module docstring).

    Parameters
    ----------
    model : VertebraModel
        Full-resolution model in its local frame.
    views : sequence of ViewData
        Both views.
    start_pose : (4, 4)
        The paper's start: identity rotation at the triangulated body centre.
    extra_starts : sequence of (label, (4, 4) pose)
        More starting orientations (their translation is replaced by the start's).
    coarse_model : VertebraModel, optional
        Decimated copy for the coarse stages; made here when not given.
    active_cache : dict, optional
        Shared with later fits of this model (see :class:`PoseCost`).
    """
    t0 = time.perf_counter()
    opts = options
    coarse = coarse_model or model.decimated(opts.coarse_faces)
    c_up = raster_factor(views, opts.coarse_raster_mm)
    c_cost = PoseCost(coarse, views, up=c_up, holes=opts.coarse_holes)
    base = np.array(start_pose, dtype=np.float64)

    starts = [("zero rotation", base)]
    if opts.use_contour_angles:
        starts.append(("contour angles",
                       pose_from_params(contour_angle_start(coarse, views, base, up=c_up), base)))
    for label, T in extra_starts:
        P = base.copy()
        P[:3, :3] = np.asarray(T, dtype=np.float64)[:3, :3]
        starts.append((label, P))

    budget = opts.max_evaluations
    gn = opts.translation_gn
    scored = sorted(((*_translation_search(c_cost, P, gauss_newton=gn), label) for label, P in starts),
                    key=lambda s: s[0])
    f, pose, label = scored[0]
    stages = {"starts": c_cost.evaluations}
    coarse_nm = dict(xatol=opts.coarse_xatol, fatol=opts.coarse_fatol, restart_tol=10 * opts.coarse_fatol,
                     max_restarts=opts.coarse_restarts)
    def coarse_search(P):
        return _nelder_mead(c_cost, P, opts.coarse_simplex, budget // 3, **coarse_nm)

    pose, f = coarse_search(pose)
    # Axial rotation is the least observable turn: probe either side of the optimum and
    # keep a probe only if it ends lower.
    if opts.axial_probe_deg:
        for sign in (-1.0, 1.0):
            turn = pose_from_params([0.0, 0.0, sign * opts.axial_probe_deg, 0.0, 0.0, 0.0], pose)
            fq, turned = _translation_search(c_cost, turn, gauss_newton=gn)
            if fq < f + opts.axial_margin_mm:
                turned, fq = coarse_search(turned)
                if fq < f:
                    pose, f, label = turned, fq, f"{label}, axial {sign * opts.axial_probe_deg:+.0f}°"
    stages["coarse"] = c_cost.evaluations - stages["starts"]

    # Fine stage on the full model, from the coarse optimum, on exact active sets.
    pose, terms, f_evals, f_stages = _fine_stage(model, views, pose, opts, budget, active_cache)
    stages.update(f_stages)
    return FitResult(pose, float(sum(terms)), tuple(terms), c_cost.evaluations + f_evals,
                     time.perf_counter() - t0, label, [(lbl, f0) for f0, _, lbl in scored], stages)


def _fine_stage(model, views, pose, opts: FitOptions, budget: int, active_cache=None, exact_value=True):
    """Gauss–Newton, then whitened Nelder–Mead on the full model from ``pose``, then the
    hole test: ``(pose, D_mean terms per view, evaluations, stage evaluations)``. With
    ``exact_value=False`` the terms are not computed: the search's own value (without the
    hole test) is returned in their place, as a one-element list."""
    stages = {}
    f = float("nan")
    f_up = raster_factor(views, opts.fine_raster_mm)
    f_cost = PoseCost(model, views, up=f_up, active_deg=opts.active_deg, active_cache=active_cache)
    basis = None
    if opts.fine_irls:
        f_cost.holes = opts.gn_holes
        pose, f, H = _irls(f_cost, pose, tol=opts.gn_tol_mm)
        f_cost.holes = True
        stages["fine_gn"] = f_cost.evaluations
        if opts.whiten_mm and H is not None:
            basis = _whitening(H, rise_mm=opts.whiten_mm)

    def polish(P):
        if basis is None:
            return _nelder_mead(f_cost, P, opts.fine_simplex, budget // 2, xatol=opts.xatol, fatol=opts.fatol,
                                restart_tol=opts.restart_tol_mm, max_restarts=opts.max_restarts)
        return _nelder_mead(f_cost, P, np.ones(6), budget // 2, xatol=opts.white_xatol, fatol=opts.fatol,
                            restart_tol=opts.restart_tol_mm, max_restarts=opts.max_restarts, basis=basis)

    f_cost.holes = opts.nm_holes
    if opts.fine_nm:
        pose, f = polish(pose)
    if opts.fine_nm and not opts.nm_holes:
        # Without the hole test every distance is at most D_mean's; where the two agree at
        # the optimum, no picked point is nearest to a hole's rim there, nor near it, so
        # the optimum is D_mean's too. Otherwise Nelder–Mead goes on with the test.
        f_cost.holes = True
        exact = sum(f_cost.per_view(pose))
        f_cost.evaluations += 1
        if exact > f + 1e-12:
            pose, f = polish(pose)
            stages["fine_holes"] = 1
    if not exact_value:
        stages["fine"] = f_cost.evaluations - stages.get("fine_gn", 0)
        stages.pop("fine_holes", None)
        return pose, [f], f_cost.evaluations, stages
    if raster_factor(views, opts.report_raster_mm) == f_up:
        f_cost.holes = True
        terms = f_cost.per_view(pose)      # its active sets give the whole model's value
    else:
        terms = PoseCost(model, views, up=raster_factor(views, opts.report_raster_mm)).per_view(pose)
    stages["fine"] = f_cost.evaluations - stages.get("fine_gn", 0)
    stages.pop("fine_holes", None)
    return pose, terms, f_cost.evaluations, stages


def refine_vertebra(model: VertebraModel, views, pose: np.ndarray, *, options: FitOptions = FitOptions(),
                    active_cache: dict | None = None, exact_value: bool = True) -> FitResult:
    """The fine stage of :func:`fit_vertebra` alone, from ``pose`` (a fitted one): for a
    fit to more points (:mod:`spinereport.edges`) that starts beside its optimum.
    ``active_cache`` as :func:`fit_vertebra`'s. With ``exact_value=False`` (a caller that
    needs only the pose) ``d_mean_mm`` is the search's own value, without the hole test,
    and ``d_mean_views_mm`` is empty."""
    t0 = time.perf_counter()
    pose, terms, evals, stages = _fine_stage(model, views, np.array(pose, dtype=np.float64), options,
                                             options.max_evaluations, active_cache, exact_value)
    return FitResult(pose, float(sum(terms)), tuple(terms) if exact_value else (), evals,
                     time.perf_counter() - t0, "refined", [], stages)
