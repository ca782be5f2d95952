"""The image-refinement stage: after the fits to the picked points, each level's pose is
refined with its radiographs.

Two methods, each a function of a :class:`StageContext` (the case, its cameras, the
run's options, the per-level fit options, a logger and the fits' shared caches) and the
results so far (level -> :class:`~spinereport.results.LevelResult`, changed in place):

* :func:`refine_with_edges` — *image contours* (:mod:`spinereport.edges`): edge points
  found along each fitted outline by 1-D profile matching join the picked points in
  D_mean for a Gauss–Newton refit;
* :func:`refine_with_intensity` — *intensity matching* (:mod:`spinereport.intensity`):
  the vertebra's DRR, with its neighbours', registered to both radiographs with the
  picked points in the cost; it also fits the *centre-only* levels (body centres
  picked, no contour) from the images alone.

:func:`polish_unrefined` then finishes, on the picked points alone, the contour fits
that neither refined. A level the images cannot decide keeps its fit to the picked
points, with the reason in ``image_note``; an undecidable centre-only level is marked
``doubtful`` with the reason.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from ._ctedges import thick_slices
from .calibration import Acquisition
from .case import VIEWS, Case
from .edges import contour_points, detect_view, spread_mm
from .fitting import PoseCost, ViewData, raster_factor, refine_vertebra
from .geometry import triangulate
from .intensity import (CentreTerm, ClickTerm, IntensityOptions, Neighbour, PriorTerm, ViewImage, VolumePyramid,
                        register)
from .interrupt import reraise_if_stopping
from .levels import level_index
from .results import ImageMatch, LevelResult

__all__ = ["StageContext", "MatchOptions", "IntensityStage", "picked_views", "level_volume", "edges_unsuited",
           "refine_with_edges",
           "refine_with_intensity", "polish_unrefined", "HELD_SD_DEG"]

#: SD (deg) of the prior that keeps a matched reference's held turns at the edges'
#: (:attr:`MatchOptions.reference_held_axes`): a hold, not a measurement; the held
#: turns' uncertainty is the edges' fit's.
HELD_SD_DEG = 0.02


@dataclass
class StageContext:
    """What an image stage works on: the case and its cameras, the run's options
    (:class:`spinereport.pipeline.RunOptions`), the fit options of each level
    (``options_for(level)``), a logger (``say(message)``) and each level's active-set
    cache shared by its fits (:class:`~spinereport.fitting.PoseCost`); ``click_poses``,
    each contour level's fit to its picked points alone (what the image stages started
    from)."""

    case: Case
    acq: Acquisition
    options: object
    options_for: Callable
    say: Callable = lambda msg: None
    caches: dict = None
    click_poses: dict = None


def picked_views(case: Case, acq: Acquisition, level: str):
    """The :class:`~spinereport.fitting.ViewData` of ``level``'s picked contours."""
    return [ViewData(v, acq.cameras[v], case.points[level][v].contour, case.spacing_mm) for v in VIEWS]


def _own_offsets(setting, modality: str) -> bool:
    """Whether the references of a ``modality`` case take their own offsets, for
    the run's ``image_reference_own_offsets``."""
    if setting is True or setting == "always":
        return True
    if setting is False or setting == "never":
        return False
    if setting == "eos":
        return modality == "eos"
    raise ValueError(f"image_reference_own_offsets must be 'eos', 'always' or 'never', got {setting!r}")


def edges_unsuited(case: Case) -> str:
    """Why the edge stage is not to be tried on ``case`` under the ``auto`` image stage
    ("" when it is). Models that ``spinereport models`` made from a CT of thick slices
    have outlines off the bone by up to a millimetre or two where a slice cuts a
    near-horizontal surface (the endplates' rims, the facets), and an outline match takes
    them at face value; their edge shifts spread about the gate of the edge stage
    (:attr:`spinereport.edges.EdgeOptions.max_spread_mm`), so the stage would be
    chosen or declined by chance. The intensity match compares the whole projected
    vertebra and holds on such models."""
    sp = case.models_ct_spacing_mm
    if sp is not None and thick_slices(sp):
        return (f"image contours not tried: the models come from a CT of {sp[2]:.2g} mm slices "
                "(models.json), whose outlines an edge match would follow; the intensity match refines instead")
    return ""


def refine_with_edges(ctx: StageContext, results: dict) -> None:
    """Refine the fitted levels with image contour points (:mod:`spinereport.edges`), in
    place. Each round detects the edges along every fitted outline at the current poses
    and refits each level (fine stage) to its picked and image points together; the
    views' offsets come from the first round, against the fits to the picked points
    alone; a reference vertebra's are its own where ``image_reference_own_offsets`` says
    so. A level whose picked points end well above their own optimum keeps that optimum
    (``image_max_rise_mm``, ``image_max_rise_fraction``)."""
    case, acq, options, options_for, say, caches = ctx.case, ctx.acq, ctx.options, ctx.options_for, ctx.say, ctx.caches
    eo = options.edges
    # The first round searches further: an axial rotation a few degrees off (the least
    # observable turn) moves parts of the outline by more than the later rounds' range.
    first = replace(eo, max_shift_mm=options.image_first_shift_mm, trim_mm=options.image_first_trim_mm)
    ok = {lv: r for lv, r in results.items() if r.status == "ok"}
    if not ok:
        return
    poses = {lv: r.pose for lv, r in ok.items()}
    order = {lv: level_index(lv) for lv in poses}
    offsets, counts, notes, found = {}, {lv: {} for lv in ok}, {}, {}
    own = {}                                          # reference -> view -> its own offset

    def offset_of(lv, v):
        return own.get(lv, {}).get(v, offsets[v])

    extra = {lv: [0, 0.0] for lv in ok}
    used = {}                                         # level -> view -> the points of its last refit
    refs = set(case.references.values())
    own_offsets = _own_offsets(options.image_reference_own_offsets, case.modality)

    def rounds(lv):
        return options.image_reference_rounds if lv in refs else options.image_rounds

    for rnd in range(max(rounds(lv) for lv in poses)):
        todo = [lv for lv in poses if rounds(lv) > rnd]
        points = {lv: {} for lv in todo}
        for v in VIEWS:
            t_det = time.perf_counter()
            eo_round = first if rnd == 0 else eo
            try:
                det = detect_view(case.images[v], acq.cameras[v], case.models, poses, case.spacing_mm,
                                  levels=list(poses) if rnd == 0 else todo, order=order, options=eo_round,
                                  dense=refs)
            except Exception as exc:  # the picked-point fits stand
                reraise_if_stopping(exc)
                note = f"image contours not used: edge detection failed in the {v} view: {type(exc).__name__}: {exc}"
                for r in ok.values():
                    r.image_note = note
                say(note)
                return
            share = (time.perf_counter() - t_det) / len(det)      # each level's part of the time
            for lv in det:
                extra[lv][1] += share
            if rnd == 0:
                shifts = np.concatenate([e.delta for e in det.values()])
                if len(shifts) < options.image_min_points:
                    note = f"image contours not used: the {v} radiograph shows too few edges along the fitted outlines"
                    for r in ok.values():
                        r.image_note = note
                    say(note)
                    return
                offsets[v] = float(np.median(shifts))
                spread = spread_mm(shifts, offsets[v])
                fit_r2 = float(np.median(np.concatenate([e.r2 for e in det.values()])))
                if spread > eo.max_spread_mm or fit_r2 < eo.min_median_r2:
                    note = (f"image contours not used: the {v} radiograph's edges do not follow the fitted "
                            f"outlines (their shifts spread {spread:.2f} mm, limit {eo.max_spread_mm:.2f}; "
                            f"median R² {fit_r2:.2f}, least {eo.min_median_r2:.2f})")
                    for r in ok.values():
                        r.image_note = note
                    say(note)
                    return
            for lv in todo:
                found.setdefault(lv, {})[v] = det[lv]
                if (rnd == 0 and lv in refs and own_offsets
                        and len(det[lv].delta) >= options.image_min_points):
                    own.setdefault(lv, {})[v] = float(np.median(det[lv].delta))
                cap = options.image_reference_points if lv in refs else eo.max_points
                points[lv][v] = contour_points(det[lv], offset_of(lv, v), trim_mm=eo_round.trim_mm, max_points=cap)
        for lv in todo:
            n = {v: len(points[lv][v]) for v in VIEWS}
            counts[lv] = n
            wide = {v: spread_mm(found[lv][v].delta, offset_of(lv, v)) for v in VIEWS}
            fit_r2 = {v: float(np.median(found[lv][v].r2)) if len(found[lv][v].r2) else 0.0 for v in VIEWS}
            bad = [v for v in VIEWS if wide[v] > eo.max_level_spread_mm and fit_r2[v] < eo.min_median_r2]
            if bad:
                v = bad[0]
                notes[lv] = (f"image contours not used: the {v} radiograph's edges do not follow this level's "
                             f"outline (their shifts spread {wide[v]:.2f} mm, limit {eo.max_level_spread_mm:.2f}; "
                             f"median R² {fit_r2[v]:.2f}, least {eo.min_median_r2:.2f})")
                continue
            if min(n.values()) < options.image_min_points:
                notes[lv] = (f"too few image contour points ({n['frontal']} frontal, {n['lateral']} lateral; "
                             f"{options.image_min_points} needed in each view)")
                continue
            notes.pop(lv, None)
            views = [ViewData(v, acq.cameras[v], np.vstack([case.points[lv][v].contour, points[lv][v]]),
                              case.spacing_mm) for v in VIEWS]
            try:
                fit = refine_vertebra(case.models[lv], views, poses[lv],
                                      options=(options.image_reference_fit or options_for(lv)) if lv in refs
                                      else options.image_fit, active_cache=caches[lv], exact_value=False)
            except Exception as exc:
                reraise_if_stopping(exc)
                notes[lv] = f"refinement failed: {type(exc).__name__}: {exc}"
                continue
            poses[lv] = fit.pose
            used[lv] = points[lv]
            extra[lv][0] += fit.evaluations
            extra[lv][1] += fit.seconds
    for lv, r in ok.items():
        r.image_offsets_mm = {v: offset_of(lv, v) for v in offsets}
        r.image_points = counts.get(lv, {})
        r.d_mean_picked_fit_mm = r.d_mean_mm
        r.evaluations += extra[lv][0]
        r.seconds += extra[lv][1]
        if lv in notes:
            r.image_note = notes[lv]
            continue
        views = picked_views(case, acq, lv)
        up = raster_factor(views, options_for(lv).report_raster_mm)
        terms = PoseCost(case.models[lv], views, up=up, active_deg=options_for(lv).active_deg,
                         active_cache=caches[lv]).per_view(poses[lv])
        d = float(sum(terms))
        limit = r.d_mean_mm + max(options.image_max_rise_mm, options.image_max_rise_fraction * r.d_mean_mm)
        if d > limit:
            r.image_note = (f"image contours not used: the picked points' D_mean would rise from "
                            f"{r.d_mean_mm:.3f} to {d:.3f} mm (limit {limit:.3f}); the radiograph's edges "
                            f"disagree with the picked contours")
            say(f"{lv}: {r.image_note}")
            continue
        r.picked_pose = r.pose
        r.pose, r.d_mean_mm, r.d_mean_views_mm, r.image_refined = poses[lv], d, tuple(terms), True
        r.image_method = "edges"
        r.image_contour_px = used[lv]
        say(f"{lv}: refined with {r.image_points['frontal']} + {r.image_points['lateral']} image contour points: "
            f"D_mean of the picked points {r.d_mean_picked_fit_mm:.3f} -> {d:.3f} mm")


def polish_unrefined(ctx: StageContext, results: dict) -> None:
    """Finish, on their picked points alone, the contour fits that no image stage refined."""
    case, acq, options_for, say, caches = ctx.case, ctx.acq, ctx.options_for, ctx.say, ctx.caches
    for lv, r in results.items():
        if r.status != "ok" or r.image_refined or r.fit_mode != "contours":
            continue
        try:
            fit = refine_vertebra(case.models[lv], picked_views(case, acq, lv), r.pose, options=options_for(lv),
                                  active_cache=caches[lv])
        except Exception as exc:
            reraise_if_stopping(exc)
            say(f"{lv}: polishing failed: {type(exc).__name__}: {exc}")
            continue
        if fit.d_mean_mm <= r.d_mean_mm:
            r.pose, r.d_mean_mm, r.d_mean_views_mm = fit.pose, fit.d_mean_mm, fit.d_mean_views_mm
        r.evaluations += fit.evaluations
        r.seconds += fit.seconds


# ---------------------------------------------------------------- intensity matching

@dataclass(frozen=True)
class MatchOptions:
    """Settings of the intensity-matching stage (:func:`refine_with_intensity`)."""

    intensity: IntensityOptions = field(default_factory=IntensityOptions)
    #: The reference vertebrae (C7, T12, L5) go one level finer: their orientation error
    #: is multiplied by the distance to every level of their region.
    reference_intensity: IntensityOptions | None = field(default_factory=lambda: IntensityOptions(
        spacings_mm=(2.8, 1.4, 0.7, 0.5), iterations=(6, 4, 3, 3)))
    #: Levels either side whose predicted shadows join a level's prediction.
    neighbours: int = 2
    #: The mesh's DRR: voxels of this size, a cortical shell this thick whose attenuation
    #: is ``mesh_cortex_ratio`` times the core's (real vertebrae are brightest at their rim:
    #: cortex some 700 HU over soft tissue, cancellous bone some 150-200).
    mesh_voxel_mm: float = 1.0
    mesh_cortex_mm: float = 1.0
    mesh_cortex_ratio: float = 4.0
    #: The CT's DRR: its voxels averaged in blocks of about this size (None: as they are).
    ct_voxel_mm: float | None = 1.0
    #: Which DRR a level of a case with ``[ct]`` is matched with: ``"compare"`` (its
    #: mesh's and its CT's, keeping the match whose similarity ends higher), ``"ct"`` or
    #: ``"mesh"``. A clinical CT is blurred along its slices and noisy, the radiograph is
    #: not: on the simulator's clinic world the mesh's DRR matched better at every level,
    #: on 0.6 and 2.5 mm slices alike (``benchmarks/README.md``). Centre-only levels take
    #: the source that won at most contour levels (the mesh's on a tie).
    ct_drr: str = "compare"
    #: The picked points' noise is their RMS distance to the outline at their own fit
    #: (``n - 6`` degrees of freedom), at least this (mm).
    click_sigma_floor_mm: float = 0.2
    #: A match may raise the picked points' χ² by at most this (χ² of 6 degrees of
    #: freedom at 0.999: the clicks' noise allows the pose no further).
    click_chi2_limit: float = 22.5
    #: A match whose similarity ends below this in either view is not used (contour
    #: levels), or makes a centre-only level doubtful (``min_similarity_centre``).
    min_similarity: float = 0.3
    min_similarity_centre: float = 0.4
    #: Centre-only levels: the picked body centres' SD per image axis (mm), the
    #: orientation prior's SD about the start (deg), the turns about the vertebra's
    #: axis tried at the coarsest level (deg), the contour points' noise when a few are
    #: picked (mm).
    centre_sigma_mm: float = 2.0
    orientation_sd_deg: float = 10.0
    axial_starts_deg: tuple = (0.0, -8.0, 8.0, -16.0, 16.0)
    few_points_sigma_mm: float = 0.5
    #: A centre-only level is doubtful when the images leave a component's SD above
    #: these, when its origin projects further than ``max_centre_offset_mm`` from the
    #: picked centres, or when another start ends at another pose whose similarity at
    #: the coarsest level is within ``ambiguity`` of the best's.
    max_sd_deg: float = 1.5
    max_sd_mm: float = 1.5
    max_centre_offset_mm: float = 6.0
    ambiguity: float = 0.02
    #: Passes over the case: a second one re-matches every level with its neighbours'
    #: shadows at their matched poses.
    passes: int = 1
    #: A reference vertebra the edges refined keeps the edges' turn about these world
    #: axes ("x", "y", "z") when it is matched: its sagittal tilt (about x) is decided by
    #: its outline better than by the match, which matters most there, since every
    #: level's relative pose in its region carries the reference's tilt
    #: (``benchmarks/README.md``). The held turns' uncertainty is the edges'
    #: (:func:`spinereport.uncertainty.with_held_turns`).
    reference_held_axes: tuple = ("x",)

    def __post_init__(self):
        if self.ct_drr not in ("compare", "ct", "mesh"):
            raise ValueError(f"ct_drr must be 'compare', 'ct' or 'mesh', got {self.ct_drr!r}")
        bad = [a for a in self.reference_held_axes if a not in ("x", "y", "z")]
        if bad:
            raise ValueError(f"reference_held_axes takes 'x', 'y' or 'z', got {bad[0]!r}")


def level_volume(case: Case, level: str, options: MatchOptions, source: str) -> tuple[VolumePyramid, str]:
    """The level's :class:`~spinereport.intensity.VolumePyramid` from ``source``:
    ``"ct"`` (the case's CT within the level's label) or ``"mesh"`` (the model)."""
    from .drr import BoneVolume   # with scipy.ndimage: only where a match runs (see intensity)

    m = case.models[level]
    if source == "ct":
        ct = case.ct.get(level)
        if ct is None:
            raise ValueError(f"the case has no CT label of {level}")
        return VolumePyramid(BoneVolume.from_ct(ct.hu, ct.affine, ct.mask, m.frame_ct,
                                                voxel_mm=options.ct_voxel_mm)), "ct"
    return VolumePyramid(BoneVolume.from_mesh(m.vertices, m.faces, voxel_mm=options.mesh_voxel_mm,
                                              cortex_mm=options.mesh_cortex_mm,
                                              cortex_ratio=options.mesh_cortex_ratio)), "mesh"


def _rotation_between(a, b) -> np.ndarray:
    """The smallest rotation taking direction ``a`` to ``b`` (3×3)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else Rotation.from_rotvec(np.pi * np.array([1.0, 0, 0])).as_matrix()
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _centre_starts(case: Case, acq: Acquisition, level: str, poses: dict, centres: dict) -> list:
    """A centre-only level's starting orientations, at its triangulated body centre:
    turned as its nearest fitted neighbours are (their turn from the CT, applied to this
    level's frame), and as a rigid fit of the CT's body centres of the levels about it
    (two either side) to their triangulated ones; the paper's zero rotation when there
    is neither. ``[(pose, label), ...]``, the neighbours' first."""
    m = case.models[level]
    T0 = np.eye(4)
    T0[:3, 3] = centres[level]
    i = level_index(level)
    out = []
    near = sorted((abs(level_index(nb) - i), nb) for nb in poses if nb != level and abs(level_index(nb) - i) <= 2)
    if near:
        d0 = near[0][0]
        nbs = [nb for d, nb in near if d == d0]
        turns = [poses[nb][:3, :3] @ case.models[nb].frame_ct[:3, :3].T for nb in nbs]
        T = T0.copy()
        T[:3, :3] = Rotation.from_matrix(np.array(turns)).mean().as_matrix() @ m.frame_ct[:3, :3]
        out.append((T, f"orientation of {' and '.join(nbs)}"))
    win = [lv for lv in centres if abs(level_index(lv) - i) <= 2 and lv in case.models]
    if len(win) >= 3:
        A = np.array([case.models[lv].frame_ct[:3, 3] for lv in win])
        B = np.array([centres[lv] for lv in win])
        a0, b0 = A.mean(0), B.mean(0)
        U, S, Vt = np.linalg.svd((A - a0).T @ (B - b0))
        if S[1] > 0.05 * S[0]:
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
            G = Vt.T @ D @ U.T
        else:                             # nearly straight: align the directions only
            ua = np.linalg.svd(A - a0)[2][0]
            ub = np.linalg.svd(B - b0)[2][0]
            G = _rotation_between(ua, ub if ua @ ub >= 0 else -ub)
        T = T0.copy()
        T[:3, :3] = G @ m.frame_ct[:3, :3]
        if not out or _turn_deg(T, out[0][0]) > 2.0:
            out.append((T, "the spine's course through the picked centres"))
    return out or [(T0, "zero rotation")]


def _turn_deg(A, B) -> float:
    dR = np.asarray(A)[:3, :3] @ np.asarray(B)[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))


def _twisted(T, deg) -> np.ndarray:
    """``T`` turned by ``deg`` about its own z axis through its origin."""
    out = np.array(T, dtype=np.float64)
    R = Rotation.from_rotvec(np.radians(deg) * T[:3, 2]).as_matrix()
    out[:3, :3] = R @ T[:3, :3]
    return out


def _centre_offset_mm(case: Case, acq: Acquisition, level: str, pose) -> float:
    """RMS over both views of the distance (mm at the detector) from the picked body
    centres to the projection of ``pose``'s origin."""
    d = []
    for v in VIEWS:
        c = case.points[level][v].center
        uv = acq.cameras[v].project(np.asarray(pose)[:3, 3][None])[0]
        d.append(np.hypot((uv[0] - c[0]) * case.spacing_mm[1], (uv[1] - c[1]) * case.spacing_mm[0]))
    return float(np.sqrt(np.mean(np.square(d))))


def refine_with_intensity(ctx: StageContext, results: dict, levels=None) -> None:
    """Refine the contour fits (those of ``levels``, default all) and fit the
    centre-only levels by intensity matching, in place (:class:`IntensityStage`)."""
    IntensityStage(ctx).run(results, levels=levels)


class IntensityStage:
    """The intensity-matching stage of one case.

    :meth:`run` first matches each contour level (status ``ok``) from its pose, with its
    picked points in the cost (:class:`~spinereport.intensity.ClickTerm`, their noise
    from their own fit's residuals); a match is kept unless a view's similarity ends
    below ``min_similarity`` or it raises the points' χ² beyond ``click_chi2_limit`` (the
    reason then goes to ``image_match.note``). A reference the edges refined keeps
    their turns about ``reference_held_axes`` (:class:`~spinereport.intensity.PriorTerm`
    about the edges' pose). Then every centre-only level of
    ``ctx.case.centre_only`` gets a result, nearest to the posed levels first: matched
    from its triangulated centre and the starts of :func:`_centre_starts` (the first
    turned about its axis), with its centres in the cost, ``doubtful`` with the reason
    when the images leave it undecided (:meth:`_doubts`). Each level's prediction
    holds its posed neighbours' shadows (``neighbours`` either side).
    """

    def __init__(self, ctx: StageContext):
        self.ctx = ctx
        self.case, self.acq, self.o = ctx.case, ctx.acq, ctx.options.match
        self.views = [ViewImage(v, self.acq.cameras[v], self.case.images[v], self.case.spacing_mm) for v in VIEWS]
        self.refs = set(self.case.references.values())
        self._volumes = {}            # level -> its shadow's (VolumePyramid, source), or None
        self._made = {}               # (level, source) -> (VolumePyramid, source), or None
        self._won = {}                # source -> contour levels whose match it won
        self._volume_cpu = {}         # level -> CPU seconds its volume took, until charged
        self.poses = {}               # level -> pose of every posed level (the neighbours' shadows)

    def sources(self, level) -> list:
        """The DRR sources a contour level is matched with (:attr:`MatchOptions.ct_drr`)."""
        if level not in self.case.ct or self.o.ct_drr == "mesh":
            return ["mesh"]
        return ["ct"] if self.o.ct_drr == "ct" else ["mesh", "ct"]

    def volume(self, level, source=None):
        """The level's ``(VolumePyramid, source)`` from ``source`` (default its first of
        :meth:`sources`; made once), or None when it cannot be made. The first one asked
        for is the level's shadow in its neighbours' predictions until a match chooses."""
        source = source or self.sources(level)[0]
        key = (level, source)
        if key not in self._made:
            t = time.process_time()
            try:
                self._made[key] = level_volume(self.case, level, self.o, source)
            except Exception as exc:
                reraise_if_stopping(exc)
                self._made[key] = None
                self.ctx.say(f"{level}: no {source} DRR: {type(exc).__name__}: {exc}")
            self._volume_cpu[level] = self._volume_cpu.get(level, 0.0) + time.process_time() - t
        self._volumes.setdefault(level, self._made[key])
        return self._made[key]

    def intensity_options(self, level):
        return (self.o.reference_intensity or self.o.intensity) if level in self.refs else self.o.intensity

    def neighbours(self, level):
        i = level_index(level)
        return [Neighbour(self._volumes[nb][0], P) for nb, P in self.poses.items()
                if nb != level and self._volumes.get(nb) is not None and abs(level_index(nb) - i) <= self.o.neighbours]

    def run(self, results: dict, levels=None) -> None:
        """Match the contour levels of ``levels`` (default every one), then fit the
        centre-only levels. Every posed contour level near one to be matched casts its
        shadow into the prediction."""
        contour = [lv for lv, r in results.items() if r.status == "ok" and r.fit_mode == "contours"]
        wanted = None if levels is None else set(levels)
        matched = [lv for lv in contour if wanted is None or lv in wanted]
        centre_only = [lv for lv in self.case.levels if lv in self.case.centre_only]
        near = set(matched) | set(centre_only)
        for lv in contour:
            self.poses[lv] = results[lv].pose
            if any(abs(level_index(lv) - level_index(q)) <= self.o.neighbours for q in near):
                self.volume(lv)
        for _ in range(max(1, self.o.passes)):
            for lv in matched:
                self.match_contour(lv, results[lv])
        if centre_only:
            centres = self._triangulated_centres()
            for lv in self._nearest_first(centre_only):
                results[lv] = self.fit_centre_only(lv, centres)

    # ------------------------------------------------------------ contour levels

    def _click_term(self, level, base):
        """The picked points' term, its noise from their residuals at ``base``."""
        pv = picked_views(self.case, self.acq, level)
        fo = self.ctx.options_for(level)
        cost = PoseCost(self.case.models[level], pv, up=raster_factor(pv, fo.fine_raster_mm),
                        active_deg=fo.active_deg, holes=False,
                        active_cache=self.ctx.caches[level] if self.ctx.caches else None)
        click = ClickTerm(cost, 1.0)
        d0, _ = click.distances(base)
        click.sigma = max(self.o.click_sigma_floor_mm, float(np.sqrt((d0 ** 2).sum() / max(len(d0) - 6, 1))))
        return click, len(d0)

    def match_contour(self, level, r) -> None:
        """Match a contour level from its pose; keep the match if it passes the gates."""
        o, ctx = self.o, self.ctx
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        vols = [v for v in (self.volume(level, src) for src in self.sources(level)) if v is not None]
        base = ctx.click_poses.get(level, r.pose) if ctx.click_poses else r.pose
        earlier = r.image_match if (r.image_match is not None and r.image_match.refined) else None
        match = ImageMatch(source=vols[0][1] if vols else "")
        r.image_match = earlier or match         # a later pass that does not take keeps the earlier one
        if not vols:
            match.note = "image match not used: no DRR could be made of this level"
            return
        click, n_points = self._click_term(level, base)
        chi_start = click.chi2(base)
        terms = [click]
        held = self._held(level, r, earlier)
        if held is not None:
            match.held_axes, match.held_pose, match.held_contour_px = held
            terms.append(PriorTerm(match.held_pose, tuple(HELD_SD_DEG if a in match.held_axes else np.inf
                                                          for a in "xyz") + (np.inf,) * 3))
        try:
            # each source's match; the one whose similarity ends highest stands
            reg, vol = max(((register(v[0], self.views, r.pose, neighbours=self.neighbours(level), terms=terms,
                                      options=self.intensity_options(level)), v) for v in vols),
                           key=lambda rv: rv[0].similarity)
            match.source = vol[1]
            self._volumes[level] = vol
            if len(vols) > 1:
                self._won[vol[1]] = self._won.get(vol[1], 0) + 1
        except Exception as exc:
            reraise_if_stopping(exc)
            match.note = f"image match not used: it failed: {type(exc).__name__}: {exc}"
            ctx.say(f"{level}: {match.note}")
            return
        rise = click.chi2(reg.pose) - chi_start
        self._fill(match, level, reg, t_cpu, earlier)
        match.click_chi2_rise, match.click_chi2_limit = rise, o.click_chi2_limit
        match.click_sigma_mm, match.click_points = click.sigma, n_points
        r.seconds += time.perf_counter() - t_wall
        r.evaluations += reg.renders
        weak = [(v, x) for v, x in reg.view_similarity.items() if x < o.min_similarity]
        if weak:
            v, x = min(weak, key=lambda p: p[1])
            match.note = (f"image match not used: the {v} radiograph does not show this vertebra clearly "
                          f"(similarity {x:.2f}, least {o.min_similarity:.2f})")
        elif rise > o.click_chi2_limit:
            match.note = (f"image match not used: it would move the outline away from the picked points beyond "
                          f"their noise (their χ² would rise by {rise:.1f}, limit {o.click_chi2_limit:.1f}, "
                          f"noise {click.sigma:.2f} mm over {n_points} points)")
        if match.note:
            if earlier is not None:
                earlier.seconds = match.seconds
            ctx.say(f"{level}: {match.note}")
            return
        match.refined = True
        r.image_match = match
        self.poses[level] = reg.pose
        pv = picked_views(self.case, self.acq, level)
        fo = ctx.options_for(level)
        terms = PoseCost(self.case.models[level], pv, up=raster_factor(pv, fo.report_raster_mm),
                         active_deg=fo.active_deg,
                         active_cache=ctx.caches[level] if ctx.caches else None).per_view(reg.pose)
        if not np.isfinite(r.d_mean_picked_fit_mm):
            r.d_mean_picked_fit_mm = r.d_mean_mm
        if r.picked_pose is None:
            r.picked_pose = base
        r.pose, r.d_mean_mm, r.d_mean_views_mm = reg.pose, float(sum(terms)), tuple(terms)
        r.image_refined, r.image_method = True, "intensity"
        r.image_contour_px = {}                  # the pose is the match's, not an edge refit's
        ctx.say(f"{level}: matched to the radiographs ({match.source} DRR): similarity {reg.similarity_start:.3f} "
                f"-> {reg.similarity:.3f}, picked points' χ² {rise:+.1f}, D_mean {r.d_mean_mm:.3f} mm")

    def _held(self, level, r, earlier):
        """``(axes, edges' pose, edges' image contour points)`` whose turns the match of a
        reference refined by the edges keeps (from an earlier pass's match on a later
        pass), or None."""
        axes = tuple(self.o.reference_held_axes)
        if level not in self.refs or not axes:
            return None
        if earlier is not None and earlier.held_axes:
            return earlier.held_axes, earlier.held_pose, earlier.held_contour_px
        if r.image_refined and r.image_method == "edges":
            return axes, np.array(r.pose, dtype=np.float64), dict(r.image_contour_px)
        return None

    def _fill(self, match, level, reg, t_cpu, earlier=None) -> None:
        """The match's quality from a :class:`~spinereport.intensity.Registration`, and
        its CPU time (with the volume's and an earlier pass's)."""
        match.similarity, match.similarity_start = reg.similarity, reg.similarity_start
        match.view_similarity = dict(reg.view_similarity)
        match.sd = tuple(float(x) for x in reg.sd)
        match.curvature = np.asarray(reg.curvature, dtype=np.float64)
        match.centre_offset_mm = _centre_offset_mm(self.case, self.acq, level, reg.pose)
        match.seconds = (time.process_time() - t_cpu) + self._volume_cpu.pop(level, 0.0) + (
            earlier.seconds if earlier is not None else 0.0)

    # ------------------------------------------------------------ centre-only levels

    def _triangulated_centres(self) -> dict:
        out = {}
        for lv in self.case.levels:
            if lv in self.case.points and lv not in self.case.level_problems:
                try:
                    tri = triangulate([self.acq.cameras[v] for v in VIEWS],
                                      [self.case.points[lv][v].center for v in VIEWS], self.case.spacing_mm)
                except ValueError:
                    continue
                out[lv] = (tri.point, tri.residual_mm)
        return out

    def _nearest_first(self, todo) -> list:
        """``todo`` ordered so that each level is as near as can be to those posed before it."""
        order, remaining, known = [], list(todo), set(self.poses)
        while remaining:
            remaining.sort(key=lambda lv: (min((abs(level_index(lv) - level_index(k)) for k in known), default=99),
                                           level_index(lv)))
            order.append(remaining.pop(0))
            known.add(order[-1])
        return order

    def fit_centre_only(self, level, centres) -> LevelResult:
        """A centre-only level's result (see the class docstring)."""
        case, acq, o, ctx = self.case, self.acq, self.o, self.ctx
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        srcs = self.sources(level)
        vol = self.volume(level, max(srcs, key=lambda s: (self._won.get(s, 0), s == srcs[0])))
        self._volumes[level] = vol
        if level not in centres:
            return LevelResult(level, "failed", fit_mode="centre-only",
                               reason="the body centres could not be triangulated")
        if vol is None:
            return LevelResult(level, "failed", fit_mode="centre-only",
                               reason="centre-only level: no DRR could be made of its model")
        first = _centre_starts(case, acq, level, self.poses, {k: c[0] for k, c in centres.items()})
        start, label = first[0]
        terms = [CentreTerm([(acq.cameras[v], case.points[level][v].center, case.spacing_mm) for v in VIEWS],
                            o.centre_sigma_mm),
                 PriorTerm(start, (o.orientation_sd_deg,) * 3 + (np.inf,) * 3)]
        pv = [ViewData(v, acq.cameras[v], case.points[level][v].contour, case.spacing_mm) for v in VIEWS
              if len(case.points[level][v].contour)]
        if pv:                         # a few contour points: the operator's statement too
            terms.append(ClickTerm(PoseCost(case.models[level], pv,
                                            up=raster_factor(pv, ctx.options_for(level).fine_raster_mm),
                                            holes=False), o.few_points_sigma_mm))
        starts = [(f"{label}, turned {a:+.0f}°" if a else label, _twisted(start, a)) for a in o.axial_starts_deg]
        starts += [(lbl, T) for T, lbl in first[1:]]
        try:
            reg = register(vol[0], self.views, start, neighbours=self.neighbours(level), terms=terms, starts=starts,
                           options=self.intensity_options(level))
        except Exception as exc:
            reraise_if_stopping(exc)
            r = LevelResult(level, "failed", fit_mode="centre-only",
                            reason=f"centre-only fit failed: {type(exc).__name__}: {exc}")
            ctx.say(f"{level}: {r.reason}")
            return r
        self.poses[level] = reg.pose
        match = ImageMatch(source=vol[1], refined=True)
        self._fill(match, level, reg, t_cpu)
        match.click_points = sum(len(v.contour) for v in pv)
        match.click_sigma_mm = o.few_points_sigma_mm if pv else float("nan")
        d_views = (float("nan"), float("nan"))
        if len(pv) == 2:
            d_views = tuple(PoseCost(case.models[level], pv,
                                     up=raster_factor(pv, ctx.options_for(level).report_raster_mm)).per_view(reg.pose))
        r = LevelResult(level, "ok", pose=reg.pose, d_mean_mm=float(sum(d_views)), d_mean_views_mm=d_views,
                        evaluations=reg.renders, seconds=time.perf_counter() - t_wall, start_pose=start,
                        start_residual_mm=centres[level][1], fit_mode="centre-only", image_refined=True,
                        image_method="intensity", image_match=match)
        reasons = self._doubts(reg, match)
        if reasons:
            r.doubtful, r.doubt_reason = True, "centre-only fit: " + "; ".join(reasons)
            match.note = r.doubt_reason
        ctx.say(f"{level}: centre-only fit from {reg.start} ({match.source} DRR): similarity {reg.similarity:.3f}"
                + (f"; doubtful: {r.doubt_reason}" if reasons else ""))
        return r

    def _doubts(self, reg, match) -> list:
        """Why the images leave a centre-only fit undecided (empty: they decide it)."""
        o = self.o
        out = [f"the {v} radiograph matches it poorly (similarity {x:.2f}, least {o.min_similarity_centre:.2f})"
               for v, x in reg.view_similarity.items() if x < o.min_similarity_centre]
        loose = [f"{n} ±{s:.1f}" for n, s, lim in zip(("rx", "ry", "rz", "tx", "ty", "tz"), reg.sd,
                                                       (o.max_sd_deg,) * 3 + (o.max_sd_mm,) * 3) if not s <= lim]
        if loose:
            out.append(f"the images leave {', '.join(loose)} (° or mm) undecided")
        if match.centre_offset_mm > o.max_centre_offset_mm:
            out.append(f"its body centre projects {match.centre_offset_mm:.1f} mm from the picked centres "
                       f"(limit {o.max_centre_offset_mm:.0f} mm)")
        if np.isfinite(reg.runner_up) and reg.runner_up > reg.start_similarity - o.ambiguity:
            out.append(f"another pose matches the radiographs about as well (a start turned differently ended "
                       f"elsewhere: similarity {reg.runner_up:.3f} against {reg.start_similarity:.3f})")
        return out
