"""Result records for report tests without running a fit: truth poses, slightly moved.

``result_from_poses`` computes what the pipeline would report at given poses (D_mean by
:mod:`spinereport.silhouette`, relative poses and errors by :mod:`spinereport.alignment`),
so the report can be exercised in seconds.
"""
from __future__ import annotations

import datetime as dt

import numpy as np
from scipy.spatial.transform import Rotation

from spinereport import __version__
from spinereport.alignment import pose_errors, region_stats, relative_poses
from spinereport.case import VIEWS
from spinereport.results import CaseResult, LevelResult
from spinereport.silhouette import d_mean_view, outer_segments


def perturbed(pose, rng, *, deg=0.8, mm=0.6):
    """``pose`` (4, 4) turned by up to ``deg`` about its origin and moved by up to ``mm``."""
    P = np.array(pose, float)
    dR = Rotation.from_euler("XYZ", rng.uniform(-deg, deg, 3), degrees=True).as_matrix()
    P[:3, :3] = P[:3, :3] @ dR
    P[:3, 3] += rng.uniform(-mm, mm, 3)
    return P


def result_from_poses(case, acq, poses, *, failed=None, doubtful=(), seed=0):
    """A CaseResult as the pipeline would write it with these poses.

    Parameters
    ----------
    poses : dict level -> (4, 4)
    failed : dict level -> reason, optional
    doubtful : levels to flag doubtful
    """
    failed = dict(failed or {})
    rng = np.random.default_rng(seed)
    levels = {}
    for lv in case.levels:
        if lv in failed or lv not in poses or lv not in case.models:
            levels[lv] = LevelResult(lv, "failed", reason=failed.get(lv, "no pose"))
            continue
        m = case.models[lv]
        e, ef = m.edges
        dv = []
        for v in VIEWS:
            uv = acq.cameras[v].project(m.world_vertices(poses[lv]))
            seg = outer_segments(uv, m.faces, e, ef)
            dv.append(d_mean_view(case.points[lv][v].contour, seg, case.spacing_mm))
        levels[lv] = LevelResult(lv, "ok", pose=np.asarray(poses[lv], float), d_mean_mm=sum(dv),
                                 d_mean_views_mm=tuple(dv), evaluations=int(rng.integers(300, 900)),
                                 seconds=float(rng.uniform(1, 4)), start_pose=np.asarray(poses[lv]),
                                 start_residual_mm=0.5, doubtful=lv in doubtful,
                                 doubt_reason="D_mean well above its neighbours'" if lv in doubtful else "")
    ok = {lv: r.pose for lv, r in levels.items() if r.status == "ok"}
    rel = relative_poses(ok, case.references)
    res = CaseResult(
        case=case.name, modality=case.modality, levels=levels, relative=rel,
        calibration=acq.calibration,
        geometry={"pixel_spacing_mm": list(case.spacing_mm),
                  "images": {v: {"file": case.image_files[v].name, "columns": int(case.images[v].shape[1]),
                                 "rows": int(case.images[v].shape[0])} for v in VIEWS},
                  **({"eos": dict(case.eos)} if case.modality == "eos" else {})},
        software_version=__version__,
        created=dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat(),
        seconds=12.3)
    if case.truth:
        res.truth_source = "truth.json"
        res.errors = pose_errors(rel, relative_poses(case.truth, case.references))
        res.regions = region_stats(res.errors, case.references, rel)
    _add_clinical(case, acq, res)
    return res


def _add_clinical(case, acq, res):
    """Each level's covariance from its picks at its pose, the relative SDs and the
    clinical parameters, as the pipeline's last stages compute them."""
    from spinereport.clinical import anatomical_frames, clinical_result
    from spinereport.fitting import FitOptions
    from spinereport.uncertainty import level_uncertainties

    for lv, u in level_uncertainties(case, acq, res.levels, options=FitOptions()).items():
        res.levels[lv].uncertainty = u
    poses = {lv: r.pose for lv, r in res.levels.items() if r.status == "ok"}
    cov = {lv: res.levels[lv].uncertainty.cov for lv in poses}
    res.relative = relative_poses(poses, case.references, covariances=cov)
    anat, src = anatomical_frames({lv: case.models[lv] for lv in poses}, case.anatomical)
    for lv in poses:
        res.levels[lv].anatomical_frame = case.models[lv].frame_ct @ anat[lv]
        res.levels[lv].anatomical_source = src[lv]
    res.clinical = clinical_result(poses, anat, case.references, covariances=cov,
                                   supine={lv: case.models[lv].frame_ct for lv in poses} if case.same_ct else None,
                                   truth={lv: case.truth[lv] for lv in poses if lv in case.truth} or None)


def truth_result(case, acq, *, seed=0, **kw):
    """The case's truth poses, perturbed a little, as a CaseResult."""
    rng = np.random.default_rng(seed)
    poses = {lv: perturbed(T, rng) for lv, T in case.truth.items()}
    return result_from_poses(case, acq, poses, seed=seed, **kw)


def fake_run_to_dir(case_dir, out_dir, *, log=None, options=None):
    """Stand-in for ``pipeline.run_to_dir`` in batch tests: the case's truth (perturbed) as
    the fit, results.json written atomically, the report only when ``options`` says so
    (``{"report": True}``). A case holding a file ``CRASH`` raises, ``DIE`` kills its
    process, ``FAILLEVEL`` reports its first level failed."""
    import os
    import shutil
    import tempfile
    from pathlib import Path

    from spinereport.calibration import build_cameras
    from spinereport.case import read_case
    from spinereport.results import write_json_atomic

    case_dir, out_dir = Path(case_dir), Path(out_dir)
    if (case_dir / "DIE").exists():
        os._exit(17)
    case = read_case(case_dir)
    if (case_dir / "CRASH").exists():
        raise RuntimeError("simulated crash in the fit")
    acq = build_cameras(case)
    failed = {case.levels[0]: "simulated failure"} if (case_dir / "FAILLEVEL").exists() else None
    res = truth_result(case, acq, failed=failed)
    res.created, res.seconds = "2026-01-01T00:00:00+00:00", 0.0
    if log:
        log(f"fake fit of {len(case.levels)} levels")
    tmp = Path(tempfile.mkdtemp(prefix=".fake-", dir=out_dir.parent))
    write_json_atomic(tmp / "results.json", res.to_json())
    if options and options.get("report"):
        from spinereport.report import write_report

        write_report(case, acq, res, tmp)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return 0 if res.all_ok else 1
