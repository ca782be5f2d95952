"""The case runner: read → cameras → fit every level → relative poses → results (→ report).

:func:`fit_case` is the numerical pipeline on a read case (no I/O); :func:`run_case`
reads a case directory and fits it; :func:`run_to_dir` also writes ``results.json`` and
the report into an output directory, atomically (a temporary directory renamed into
place), and returns the contract's exit status.
"""
from __future__ import annotations

import datetime as _dt
import glob
import os
import shutil
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .alignment import pose_errors, region_stats, relative_poses
from .calibration import Acquisition, build_cameras
from .case import VIEWS, Case, read_case
from .fitting import FitOptions, ViewData, fit_vertebra
from .geometry import triangulate
from .interrupt import reraise_if_stopping
from .levels import level_index
from .results import CaseResult, LevelResult, public_mode, write_json_atomic

__all__ = ["RunOptions", "RunOutput", "fit_case", "run_case", "run_to_dir", "MAX_CENTRE_RESIDUAL_MM"]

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


def _fit_level(case, acq, level, options: FitOptions, extra_starts=()) -> LevelResult:
    t0 = time.perf_counter()
    start, resid = _start(case, acq, level)
    if resid > MAX_CENTRE_RESIDUAL_MM:
        c = {v: np.round(case.points[level][v].center, 1).tolist() for v in VIEWS}
        return LevelResult(level, "failed", reason=(
            f"the body centres picked in the two views do not correspond: their rays miss each "
            f"other by {resid:.1f} mm RMS (limit {MAX_CENTRE_RESIDUAL_MM:.0f} mm); check "
            f"points.json {level} centres {c}"))
    fit = fit_vertebra(case.models[level], _views(case, acq, level), start, options=options,
                       extra_starts=extra_starts)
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

    results = {}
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
            results[lv] = _fit_level(case, acq, lv, options_for(lv), extra_starts=extra)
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
            again = _fit_level(case, acq, lv, options_for(lv), extra_starts=extra)
        except Exception as exc:
            reraise_if_stopping(exc)
            continue
        if again.status == "ok" and again.d_mean_mm < results[lv].d_mean_mm:
            again.evaluations += results[lv].evaluations
            again.seconds += results[lv].seconds
            results[lv] = again
            say(f"{lv}: refitted from its neighbours: D_mean {again.d_mean_mm:.3f} mm")
    for lv, r in results.items():
        if r.status == "ok":
            reason = _doubt(lv, results)
            r.doubtful, r.doubt_reason = bool(reason), reason

    poses = {lv: r.pose for lv, r in results.items() if r.status == "ok"}
    relative = relative_poses(poses, case.references)
    out = CaseResult(
        case=case.name, modality=case.modality, levels=results, relative=relative,
        calibration=acq.calibration, geometry=_geometry(case),
        software_version=__version__,
        created=_dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        warnings=list(case.warnings))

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
    out.seconds = time.perf_counter() - t0
    return out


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


def run_to_dir(case_dir, out_dir, *, options: RunOptions = RunOptions(), log=None) -> int:
    """Run one case and write its outputs into ``out_dir``, atomically.

    Everything is written into a temporary sibling directory first, which then replaces
    ``out_dir``: an interrupted run leaves the previous output (or none), never half of
    one. Returns 0 when every level was fitted, 1 when any failed. CaseError propagates.
    """
    out_dir = Path(out_dir)
    run = run_case(case_dir, options=options, log=log)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-{os.getpid()}-", dir=out_dir.parent))
    public_mode(tmp, directory=True)
    try:
        data = run.result.to_json()
        data["options"] = _jsonable(asdict(options))
        write_json_atomic(tmp / "results.json", data)
        if options.report:
            from .report import write_report

            write_report(run.case, run.acquisition, run.result, tmp)
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return 0 if run.result.all_ok else 1


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _remove_stale(out_dir: Path):
    """Remove the ``.NAME.partial-PID-*`` and ``.NAME.old-PID`` directories that a killed
    run into ``out_dir`` left beside it (those of processes still alive are kept)."""
    for kind in ("partial", "old"):
        for p in out_dir.parent.glob(f".{glob.escape(out_dir.name)}.{kind}-*"):
            pid = p.name[len(f".{out_dir.name}.{kind}-"):].split("-")[0]
            if pid.isdigit() and not _alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _replace_dir(new: Path, target: Path):
    """Put ``new`` at ``target``; a previous ``target`` is removed only after."""
    if target.exists():
        old = target.with_name(f".{target.name}.old-{os.getpid()}")
        os.replace(target, old)
        os.replace(new, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(new, target)
