"""The case runner: read → cameras → fit every level → image contours → uncertainty → relative poses
→ clinical parameters → results (→ report).

:func:`fit_case` is the numerical pipeline on a read case (no I/O); :func:`run_case`
reads a case directory and fits it; :func:`run_to_dir` also writes ``results.json`` and
the report into an output directory, each file renamed into place whole and nothing
else there touched (:mod:`spinereport.outputs`), and returns the contract's exit status.
"""
from __future__ import annotations

import datetime as _dt
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from . import __version__
from .alignment import pose_errors, region_stats, relative_poses
from .calibration import Acquisition, build_cameras
from .case import VIEWS, Case, read_case
from .axes import model_anatomical_frame
from .clinical import anatomical_frames, clinical_result
from .edges import EdgeOptions, contour_points, detect_view, spread_mm
from .fitting import FitOptions, PoseCost, ViewData, fit_vertebra, raster_factor, refine_vertebra
from .geometry import triangulate
from .interrupt import reraise_if_stopping
from .levels import level_index
from .outputs import check_output_dir, publish, remove_stale_staging, staging_dir
from .results import CaseResult, LevelResult, write_json_atomic
from .uncertainty import level_uncertainties

__all__ = ["RunOptions", "RunOutput", "ReportError", "RUN_OUTPUTS", "fit_case", "case_result", "run_case", "run_to_dir",
           "MAX_CENTRE_RESIDUAL_MM"]

#: Body-centre rays further apart than this (RMS reprojection, mm) do not meet.
MAX_CENTRE_RESIDUAL_MM = 10.0
#: A level is doubtful when its D_mean exceeds both this factor times and this many mm
#: above the median of its fitted neighbours (two levels either side).
DOUBT_FACTOR = 1.8
DOUBT_MARGIN_MM = 0.3


@dataclass(frozen=True)
class RunOptions:
    """Options of a run; saved in results.json beside the output."""

    fit: FitOptions = field(default_factory=FitOptions)
    #: The reference vertebrae (C7, T12, L5) are searched harder: their orientation error
    #: is multiplied by the distance to every level of their region.
    #: Their fine stage's Nelder–Mead has a tighter tolerance and up to 3 restarts (on the
    #: examples and demo cases it ends 0.0006 mm lower than the plain Nelder–Mead with 6
    #: restarts that it replaced, in 0.8 of its evaluations), and their coarse stage the
    #: tighter tolerances and the second restart that the other levels go without.
    reference_fit: FitOptions = field(default_factory=lambda: FitOptions(
        coarse_faces=4000, coarse_xatol=0.1, coarse_fatol=3e-3, coarse_restarts=2,
        white_xatol=0.02, fatol=1e-5, restart_tol_mm=1e-5, max_restarts=3, max_evaluations=6000))
    #: Refine every fit with the radiographs' own edges along its outline
    #: (:mod:`spinereport.edges`; an extension of the paper), this many rounds.
    image_contours: bool = True
    image_rounds: int = 2
    #: Rounds for the reference vertebrae, refitted with their own (thorough) options.
    image_reference_rounds: int = 2
    #: The first round's search range and outlier limit (the later ones take ``edges``').
    image_first_shift_mm: float = 2.0
    image_first_trim_mm: float = 1.5
    #: Most image contour points per view for a reference vertebra (the others take
    #: ``edges.max_points``).
    image_reference_points: int = 400
    #: Give the reference vertebrae offsets of their own: per view, the median of their
    #: shifts against their own fit to the picked points, rather than the view's over
    #: all levels. A reference's outline can sit 0.05-0.1 mm off the view's offset, and
    #: at a reference that becomes a tilt of a few tenths of a degree, multiplied up the
    #: region. But its own median also carries its picked-point fit's error, as far as
    #: that error swells or shrinks the outline evenly: moving along the beam does so
    #: through a pinhole (rotating table: magnification in both directions), in EOS only
    #: across (the beam is parallel vertically: the width changes, the height does not),
    #: so there the median says more of the edges than of the fit. ``"eos"`` (the
    #: default) gives EOS references their own offsets and keeps the view's for the
    #: rotating table; ``"always"`` or ``"never"`` (or True/False) for every case.
    #: Measured, own against the view's: EOS, simulated thoracic tx RMSE 1.07 -> 0.52 mm
    #: (seeds 1000-1002, the one Table 1 cell beyond #2's bounds otherwise); the demo
    #: and example EOS cases' thoracic tx 0.48 -> 0.09 mm, ry 0.23 -> 0.15°, lumbar tx
    #: 0.17 -> 0.10 mm; a 24-level EOS case thoracic tx 0.07 -> 0.33 mm. Rotating table,
    #: simulated thoracic tx 0.7 -> 0.8 mm and the example's rz 0.35 -> 0.45°.
    image_reference_own_offsets: str | bool = "eos"
    #: Options of the other levels' refits with image contours: Gauss–Newton from their
    #: fit, whose optimum the hundreds of image points make smooth enough.
    image_fit: FitOptions = field(default_factory=lambda: FitOptions(fine_nm=False, gn_tol_mm=1e-4))
    #: Options of the reference vertebrae's refits (None: ``reference_fit``); with some
    #: 400 image points per view Gauss–Newton does as well as the thorough search.
    image_reference_fit: FitOptions | None = field(default_factory=lambda: FitOptions(fine_nm=False, gn_tol_mm=1e-4))
    edges: EdgeOptions = field(default_factory=EdgeOptions)
    #: A level needs this many image contour points in each view to be refined.
    image_min_points: int = 20
    #: A refined pose is kept only if the picked points' D_mean there is at most this
    #: much above their own optimum's: max(mm, fraction of it). Otherwise the image and
    #: the operator disagree, and the operator wins.
    image_max_rise_mm: float = 0.3
    #: Fits to the picked points stop after Gauss–Newton when image contours follow
    #: (those not refined are finished afterwards).
    image_quick_start: bool = True
    image_max_rise_fraction: float = 0.6
    report: bool = True


@dataclass
class RunOutput:
    case: Case
    acquisition: Acquisition
    result: CaseResult


def _views(case: Case, acq: Acquisition, level: str):
    return [ViewData(v, acq.cameras[v], case.points[level][v].contour, case.spacing_mm) for v in VIEWS]


def _start(case: Case, acq: Acquisition, level: str):
    centres = [case.points[level][v].center for v in VIEWS]
    tri = triangulate([acq.cameras[v] for v in VIEWS], centres, case.spacing_mm)
    T = np.eye(4)
    T[:3, 3] = tri.point
    return T, tri.residual_mm


def _fit_level(case, acq, level, options: FitOptions, extra_starts=(), active_cache=None) -> LevelResult:
    t0 = time.perf_counter()
    start, resid = _start(case, acq, level)
    if resid > MAX_CENTRE_RESIDUAL_MM:
        c = {v: np.round(case.points[level][v].center, 1).tolist() for v in VIEWS}
        return LevelResult(level, "failed", reason=(
            f"the body centres picked in the two views do not correspond: their rays miss each "
            f"other by {resid:.1f} mm RMS (limit {MAX_CENTRE_RESIDUAL_MM:.0f} mm); check "
            f"points.json {level} centres {c}"))
    fit = fit_vertebra(case.models[level], _views(case, acq, level), start, options=options,
                       extra_starts=extra_starts, active_cache=active_cache)
    return LevelResult(level, "ok", pose=fit.pose, d_mean_mm=fit.d_mean_mm,
                       d_mean_views_mm=fit.d_mean_views_mm, evaluations=fit.evaluations,
                       seconds=time.perf_counter() - t0, start_pose=start, start_residual_mm=resid)


def _neighbours(level, fitted, span=2):
    i = level_index(level)
    return [lv for lv in fitted if lv != level and abs(level_index(lv) - i) <= span]


def _doubt(level, results) -> str:
    ok = {lv: r for lv, r in results.items() if r.status == "ok"}
    nb = _neighbours(level, ok)
    if not nb:
        return ""
    med = float(np.median([ok[lv].d_mean_mm for lv in nb]))
    d = ok[level].d_mean_mm
    if d > DOUBT_FACTOR * med and d - med > DOUBT_MARGIN_MM:
        return (f"D_mean {d:.2f} mm is well above its neighbours' ({med:.2f} mm median of "
                f"{', '.join(nb)}): the optimum may be wrong; check the picked contours")
    return ""


def fit_case(case: Case, acq: Acquisition, *, options: RunOptions = RunOptions(), log=None) -> CaseResult:
    """Fit every level of a read case and compute its relative poses and errors."""
    t0 = time.perf_counter()
    say = log or (lambda msg: None)

    def options_for(level):
        return options.reference_fit if level in case.references.values() else options.fit

    # With image contours to follow, the fit to the picked points stops after Gauss–Newton
    # (the references' after their thorough coarse search): it only has to be beside its
    # optimum. Levels that are then not refined are polished to it (_polish_unrefined).
    quick = options.image_contours and options.image_quick_start

    def search_options(level):
        o = options_for(level)
        return replace(o, fine_nm=False) if quick else o

    results = {}
    # Each level's active sets (fitting.PoseCost), shared by its fits and refits.
    caches = {lv: {} for lv in case.levels}
    for lv in case.levels:
        if lv in case.level_problems:
            results[lv] = LevelResult(lv, "failed", reason=case.level_problems[lv])
            say(f"{lv}: failed: {case.level_problems[lv]}")
            continue
        # The already-fitted neighbour's orientation is one more start: in a deformed
        # spine neighbours are turned alike, far from the zero-rotation start.
        extra = [(f"orientation of {nb}", results[nb].pose) for nb in _neighbours(lv, results, span=1)
                 if results[nb].status == "ok"]
        try:
            results[lv] = _fit_level(case, acq, lv, search_options(lv), extra_starts=extra,
                                     active_cache=caches[lv])
        except Exception as exc:  # one level's failure spares the others
            reraise_if_stopping(exc)
            results[lv] = LevelResult(lv, "failed", reason=f"fit failed: {type(exc).__name__}: {exc}")
            say(traceback.format_exc())
        r = results[lv]
        say(f"{lv}: {r.status} " + (f"D_mean {r.d_mean_mm:.3f} mm, {r.evaluations} evaluations, "
                                    f"{r.seconds:.1f} s" if r.status == "ok" else r.reason))

    # Second look at doubtful optima: start again from the fitted neighbours' orientations.
    for lv in [lv for lv, r in results.items() if r.status == "ok" and _doubt(lv, results)]:
        extra = [(f"orientation of {nb}", results[nb].pose)
                 for nb in _neighbours(lv, [k for k, r in results.items() if r.status == "ok"], span=1)]
        try:
            again = _fit_level(case, acq, lv, search_options(lv), extra_starts=extra, active_cache=caches[lv])
        except Exception as exc:
            reraise_if_stopping(exc)
            continue
        if again.status == "ok" and again.d_mean_mm < results[lv].d_mean_mm:
            again.evaluations += results[lv].evaluations
            again.seconds += results[lv].seconds
            results[lv] = again
            say(f"{lv}: refitted from its neighbours: D_mean {again.d_mean_mm:.3f} mm")
    if options.image_contours:
        _image_refine(case, acq, results, options, options_for, say, caches)
        if quick:
            _polish_unrefined(case, acq, results, options_for, say, caches)
    for lv, r in results.items():
        if r.status == "ok":
            reason = _doubt(lv, results)
            r.doubtful, r.doubt_reason = bool(reason), reason

    out = case_result(case, acq, results, options=options, caches=caches)
    out.seconds = time.perf_counter() - t0
    return out


def case_result(case: Case, acq: Acquisition, results: dict, *, options: RunOptions = RunOptions(),
                caches: dict | None = None) -> CaseResult:
    """From the levels' fits (level -> LevelResult) to the case's result: each fit's
    covariance, the relative poses, the clinical parameters, and the errors where a
    truth exists. Fills the levels' ``uncertainty`` and ``anatomical_frame`` in place."""
    for lv, u in level_uncertainties(case, acq, results, options=options.fit, caches=caches).items():
        results[lv].uncertainty = u
    poses = {lv: r.pose for lv, r in results.items() if r.status == "ok"}
    covariances = {lv: results[lv].uncertainty.cov for lv in poses if results[lv].uncertainty is not None}
    relative = relative_poses(poses, case.references, covariances=covariances)
    anatomical, sources = anatomical_frames({lv: case.models[lv] for lv in poses}, case.anatomical,
                                            compute=model_anatomical_frame)
    for lv in poses:
        results[lv].anatomical_frame = case.models[lv].frame_ct @ anatomical[lv]
        results[lv].anatomical_source = sources[lv]
    clinical = clinical_result(
        poses, anatomical, case.references, covariances=covariances,
        supine={lv: case.models[lv].frame_ct for lv in poses} if case.same_ct else None,
        truth={lv: case.truth[lv] for lv in poses if lv in case.truth} or None)
    out = CaseResult(
        case=case.name, modality=case.modality, levels=results, relative=relative,
        calibration=acq.calibration, geometry=_geometry(case),
        software_version=__version__,
        created=_dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        warnings=list(case.warnings), clinical=clinical)

    truth_rel, source = None, ""
    if case.truth:
        truth_rel, source = relative_poses(case.truth, case.references), "truth.json"
    elif case.ct_is_truth:
        frames = {lv: m.frame_ct for lv, m in case.models.items()}
        truth_rel, source = relative_poses(frames, case.references), "ct"
    if truth_rel is not None:
        out.truth_source = source
        out.errors = pose_errors(relative, truth_rel)
        out.regions = region_stats(out.errors, case.references, relative)
    return out


def _own_offsets(setting, modality: str) -> bool:
    """Whether the references of a ``modality`` case take their own offsets, for
    :attr:`RunOptions.image_reference_own_offsets`."""
    if setting is True or setting == "always":
        return True
    if setting is False or setting == "never":
        return False
    if setting == "eos":
        return modality == "eos"
    raise ValueError(f"image_reference_own_offsets must be 'eos', 'always' or 'never', got {setting!r}")


def _image_refine(case: Case, acq: Acquisition, results: dict, options: RunOptions, options_for, say,
                  caches) -> None:
    """Refine the fitted levels with image contour points (:mod:`spinereport.edges`), in
    place. Each round detects the edges along every fitted outline at the current poses
    and refits each level (fine stage) to its picked and image points together; the
    views' offsets come from the first round, against the fits to the picked points
    alone; a reference vertebra's are its own where ``image_reference_own_offsets`` says
    so. A level whose picked points end well above their own optimum keeps that optimum
    (see :class:`RunOptions`)."""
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
        views = _views(case, acq, lv)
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
        r.image_contour_px = used[lv]
        say(f"{lv}: refined with {r.image_points['frontal']} + {r.image_points['lateral']} image contour points: "
            f"D_mean of the picked points {r.d_mean_picked_fit_mm:.3f} -> {d:.3f} mm")


def _polish_unrefined(case: Case, acq: Acquisition, results: dict, options_for, say, caches) -> None:
    """Finish, on their picked points alone, the fits that image contours did not refine."""
    for lv, r in results.items():
        if r.status != "ok" or r.image_refined:
            continue
        try:
            fit = refine_vertebra(case.models[lv], _views(case, acq, lv), r.pose, options=options_for(lv),
                                  active_cache=caches[lv])
        except Exception as exc:
            reraise_if_stopping(exc)
            say(f"{lv}: polishing failed: {type(exc).__name__}: {exc}")
            continue
        if fit.d_mean_mm <= r.d_mean_mm:
            r.pose, r.d_mean_mm, r.d_mean_views_mm = fit.pose, fit.d_mean_mm, fit.d_mean_views_mm
        r.evaluations += fit.evaluations
        r.seconds += fit.seconds


def _geometry(case: Case) -> dict:
    g = {"pixel_spacing_mm": list(case.spacing_mm),
         "images": {v: {"file": case.image_files[v].name, "columns": int(case.images[v].shape[1]),
                        "rows": int(case.images[v].shape[0])} for v in VIEWS}}
    if case.modality == "eos":
        g["eos"] = dict(case.eos)
    return g


def run_case(case_dir, *, options: RunOptions = RunOptions(), log=None) -> RunOutput:
    """Read, calibrate and fit one case directory (raises CaseError when unreadable)."""
    case = read_case(case_dir)
    acq = build_cameras(case)
    return RunOutput(case, acq, fit_case(case, acq, options=options, log=log))


class ReportError(Exception):
    """The report could not be written; ``results.json`` was. ``status`` is the fit's
    exit status (0 or 1), ``str(exc)`` one line saying why."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


#: The names a run owns in its output directory.
RUN_OUTPUTS = ("results.json", "report.html", "report.pdf", "figures")


def run_to_dir(case_dir, out_dir, *, options: RunOptions = RunOptions(), log=None) -> int:
    """Run one case and write its outputs into ``out_dir`` beside whatever else is there.

    The output directory is checked before any fitting
    (:func:`spinereport.outputs.check_output_dir`: not the case, not inside it, not
    containing it, writable, not holding files of ours that we did not write). Only
    :data:`RUN_OUTPUTS` are written, each made in a staging directory and renamed into
    place: ``results.json`` as soon as the fit is done (an earlier run's report goes with
    it), then the report. A failed report leaves ``results.json`` (which then says why,
    under ``report_error``) and raises :class:`ReportError`.

    Returns 0 when every level was fitted, 1 when any failed. CaseError and
    :class:`~spinereport.outputs.OutputError` propagate.
    """
    checked = check_output_dir(out_dir, inputs=[case_dir])
    out = checked.path
    remove_stale_staging(out)
    try:
        run = run_case(case_dir, options=options, log=log)
    except BaseException:
        checked.discard_if_unused()
        raise
    status = 0 if run.result.all_ok else 1
    data = run.result.to_json()
    data["options"] = _jsonable(asdict(options))
    staging = staging_dir(out)
    try:
        write_json_atomic(staging / "results.json", data)
        publish(staging, out, names=RUN_OUTPUTS)
        if not options.report:
            return status
        try:
            from .report import write_report

            write_report(run.case, run.acquisition, run.result, staging)
        except Exception as exc:
            reraise_if_stopping(exc)
            reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
            if log:
                log("report failed:\n" + traceback.format_exc())
            shutil.rmtree(staging, ignore_errors=True)
            staging = staging_dir(out)
            data["report_error"] = reason
            write_json_atomic(staging / "results.json", data)
            publish(staging, out, names=RUN_OUTPUTS)
            raise ReportError(f"the report could not be written ({reason}); results.json was", 1) from None
        publish(staging, out, names=RUN_OUTPUTS[1:])
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return status


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x
