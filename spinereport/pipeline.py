"""The case runner: read → cameras → fit every level → image refinement → uncertainty → relative
poses → clinical parameters → results (→ report).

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
from .axes import model_anatomical_frame
from .case import MIN_CONTOUR_POINTS, VIEWS, Case, read_case
from .clinical import anatomical_frames, clinical_result
from .collector import few_collections
from .edges import EdgeOptions
from .fitting import FitOptions, fit_vertebra
from .geometry import triangulate
from .interrupt import reraise_if_stopping
from .levels import level_index
from .outputs import check_output_dir, publish, remove_stale_staging, staging_dir
from .refine import (MatchOptions, StageContext, edges_unsuited, picked_views, polish_unrefined,
                     refine_with_edges, refine_with_intensity)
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
#: The image stages (:attr:`RunOptions.image_method`).
IMAGE_METHODS = ("auto", "intensity", "edges", "edges+intensity")


@dataclass(frozen=True)
class RunOptions:
    """Options of a run; saved in results.json beside the output. Measurements behind
    the defaults are in ``benchmarks/README.md``."""

    fit: FitOptions = field(default_factory=FitOptions)
    #: The reference vertebrae (C7, T12, L5) are searched harder, since their
    #: orientation error is multiplied by the distance to every level of their region:
    #: tighter tolerances and more restarts in both stages.
    reference_fit: FitOptions = field(default_factory=lambda: FitOptions(
        coarse_faces=4000, coarse_xatol=0.1, coarse_fatol=3e-3, coarse_restarts=2,
        white_xatol=0.02, fatol=1e-5, restart_tol_mm=1e-5, max_restarts=3, max_evaluations=6000))
    #: Refine the fits with the radiographs (an extension of the paper; off: the paper's
    #: method alone, and centre-only levels cannot be fitted).
    image_contours: bool = True
    #: Which image stage refines: ``"edges"`` (edge points along the outline,
    #: :mod:`spinereport.edges`), ``"intensity"`` (the DRR matched to the radiographs,
    #: :mod:`spinereport.intensity`), ``"edges+intensity"`` (the edges' refit, then the
    #: match from it), or ``"auto"``: the edges, then the match for the levels the edges
    #: did not refine and for the centre-only levels. Auto by default: where the edges
    #: follow the outlines they are two to four times cheaper and their SDs'
    #: calibration is checked on held-out patients, and where they do not (models from a
    #: thick-sliced CT, cluttered radiographs) the match still gains over the picked
    #: points alone. The match alone is the more accurate in the coronal tilt, the axial
    #: rotation and the lateral translation, but costs about 3.4 s more per 24 levels and
    #: its SDs are calibrated on 4 simulated patients only (``benchmarks/README.md``).
    image_method: str = "auto"
    #: The intensity stage's settings.
    match: MatchOptions = field(default_factory=MatchOptions)
    #: Under ``auto``, which reference vertebrae are matched too, from their edges' refit:
    #: a collection of level names (those of them that are references), True for every
    #: reference, False for none. An outline leaves a vertebra's coronal tilt and axial
    #: rotation least determined, and a reference's turn is multiplied by the distance to
    #: every level of its region; the match also sees its end plates and pedicles, and
    #: keeps the edges' sagittal tilt (:attr:`MatchOptions.reference_held_axes`), which the
    #: outline decides better. T12 and L5 by default: C7's region is short, and matching
    #: C7 made the cervical sagittal tilt worse (``benchmarks/README.md``, "The image
    #: stages over Table 1").
    image_match_references: bool | tuple = ("T12", "L5")
    #: Image contour (edge stage) rounds, for the other levels and for the references.
    image_rounds: int = 2
    image_reference_rounds: int = 2
    #: The edge stage's first round searches further and trims less (an axial rotation a
    #: few degrees off moves parts of the outline by more than the later rounds' range).
    image_first_shift_mm: float = 2.0
    image_first_trim_mm: float = 1.5
    #: Most image contour points per view for a reference vertebra (the others take
    #: ``edges.max_points``).
    image_reference_points: int = 400
    #: Whether the reference vertebrae's edge shifts are taken relative to their own
    #: median rather than the view's: ``"eos"`` (EOS cases only; a depth error widens an
    #: EOS outline only across, so there the median is mostly the edges'), ``"always"``
    #: or ``"never"`` (or True/False).
    image_reference_own_offsets: str | bool = "eos"
    #: Options of the edge stage's refits: Gauss–Newton from the fit, whose optimum the
    #: hundreds of image points make smooth enough; the references' likewise (None: their
    #: ``reference_fit``).
    image_fit: FitOptions = field(default_factory=lambda: FitOptions(fine_nm=False, gn_tol_mm=1e-4))
    image_reference_fit: FitOptions | None = field(default_factory=lambda: FitOptions(fine_nm=False, gn_tol_mm=1e-4))
    edges: EdgeOptions = field(default_factory=EdgeOptions)
    #: A level needs this many image contour points in each view to be refined by edges.
    image_min_points: int = 20
    #: An edge refit is kept only if the picked points' D_mean there is at most
    #: max(``image_max_rise_mm``, ``image_max_rise_fraction`` × it) above their own
    #: optimum's; otherwise the image and the operator disagree, and the operator wins.
    image_max_rise_mm: float = 0.3
    image_max_rise_fraction: float = 0.6
    #: Fits to the picked points stop after Gauss–Newton when an image stage follows
    #: (those it does not refine are finished afterwards).
    image_quick_start: bool = True
    report: bool = True

    def __post_init__(self):
        if self.image_method not in IMAGE_METHODS:
            raise ValueError(f"image_method must be one of {', '.join(IMAGE_METHODS)}, got {self.image_method!r}")


@dataclass
class RunOutput:
    case: Case
    acquisition: Acquisition
    result: CaseResult


_views = picked_views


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
    ok = {lv: r for lv, r in results.items() if r.status == "ok" and r.fit_mode == "contours"}
    if level not in ok:
        return ""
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

    # With an image stage to follow, the fit to the picked points stops after Gauss–Newton
    # (the references' after their thorough coarse search): it only has to be beside its
    # optimum. Levels that are then not refined are polished to it (polish_unrefined).
    quick = options.image_contours and options.image_quick_start
    method = options.image_method
    unsuited = edges_unsuited(case) if method == "auto" else ""
    edges = options.image_contours and ((method == "auto" and not unsuited) or "edges" in method)
    intensity = options.image_contours and (method == "auto" or "intensity" in method)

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
        if lv in case.centre_only:
            # fitted from its centres by the intensity stage, below, or not at all
            results[lv] = LevelResult(lv, "failed", fit_mode="centre-only", reason=_centre_only_reason(
                case, lv, "" if intensity else (
                    "the image stage is off (--no-image-contours)" if not options.image_contours
                    else f"image_method {options.image_method!r} has no intensity stage "
                         f"(--image-method intensity fits such levels)")))
            continue
        # The already-fitted neighbour's orientation is one more start: in a deformed
        # spine neighbours are turned alike, far from the zero-rotation start.
        extra = [(f"orientation of {nb}", results[nb].pose) for nb in _neighbours(lv, results, span=1)
                 if results[nb].status == "ok" and results[nb].fit_mode == "contours"]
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
                 for nb in _neighbours(lv, [k for k, r in results.items() if r.status == "ok"
                                            and r.fit_mode == "contours"], span=1)]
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
        ctx = StageContext(case, acq, options, options_for, say, caches,
                           click_poses={lv: r.pose.copy() for lv, r in results.items() if r.status == "ok"})
        if edges:
            refine_with_edges(ctx, results)
        elif unsuited:
            say(unsuited)
            for r in results.values():
                if r.status == "ok":
                    r.image_note = unsuited
        if intensity:
            for lv in case.centre_only:
                del results[lv]
            refs = set(case.references.values())
            if options.image_match_references is not True:
                refs &= set(options.image_match_references or ())
            refine_with_intensity(ctx, results, levels=[
                lv for lv, r in results.items() if not r.image_refined or lv in refs] if method == "auto" else None)
        if quick:
            polish_unrefined(ctx, results)
    results = {lv: results[lv] for lv in case.levels if lv in results}
    for lv, r in results.items():
        if r.status == "ok" and r.fit_mode == "contours":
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


def _centre_only_reason(case: Case, level: str, why_not: str) -> str:
    """Why a centre-only level was not fitted: its contours are too short for the paper's
    method, and ``why_not`` the centre-only fit did not run ("" when it is to run)."""
    few = [f"{v} contour has {len(case.points[level][v].contour)} points" for v in VIEWS
           if len(case.points[level][v].contour) < MIN_CONTOUR_POINTS]
    msg = f"{'; '.join(few)}; need at least {MIN_CONTOUR_POINTS} for a fit to the picked contours"
    if why_not:
        msg += f"; a level with its body centres alone is fitted from the images, but {why_not}"
    return msg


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
    with few_collections():  # the run makes few reference cycles (spinereport.collector)
        return _run_to_dir(case_dir, out_dir, options=options, log=log)


def _run_to_dir(case_dir, out_dir, *, options: RunOptions, log) -> int:
    """:func:`run_to_dir`'s work."""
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
