"""Click draws on simulated patients, shared by ``clinical.py`` and ``uncertainty.py``.

Each patient is a case simulated once (``mode="posture"``: a supine CT, a standing
spine with its own lordosis, kyphosis and optional scoliosis; explicit truth) under
``--work``. Each draw redraws the operator's clicks on the same radiographs
(:func:`spinereport.sim.redraw.redraw_points`, draw ``k`` deterministic), fits the case
in memory (:func:`spinereport.pipeline.fit_case`, as ``spinereport run`` does without
the report) with the true anatomical frames of the simulation (``simulation.json``; the
simulated frames.json has the CT's axes), and keeps a compact record of the errors and
SDs (``draws-<contours>/<k>.json`` beside the case, reused on the next run).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))            # the package of this tree


@dataclass(frozen=True)
class Patient:
    name: str
    modality: str
    seed: int
    scoliosis_deg: float = 0.0
    axial_rotation_deg: float = 0.0

    @property
    def kind(self) -> str:
        return "scoliotic" if self.scoliosis_deg else "normal"


#: The simulated patients: normal and scoliotic spines, both systems.
PATIENTS = (
    Patient("normal-eos-a", "eos", 3101),
    Patient("scoliosis-eos-a", "eos", 3102, 25.0, 12.0),
    Patient("scoliosis-eos-b", "eos", 3103, 40.0, 20.0),
    Patient("normal-eos-b", "eos", 3104),
    Patient("normal-conv-a", "conventional", 3201),
    Patient("scoliosis-conv-a", "conventional", 3202, 30.0, 15.0),
    Patient("scoliosis-conv-b", "conventional", 3203, 45.0, 22.0),
    Patient("normal-conv-b", "conventional", 3204),
)

#: Patients the SDs' calibration never saw (``--patients held-out``): new seeds and curves,
#: to check the image stages' variance factors, fitted on :data:`PATIENTS`, out of sample.
HELD_OUT = (
    Patient("normal-eos-c", "eos", 3105),
    Patient("scoliosis-eos-c", "eos", 3106, 30.0, 14.0),
    Patient("scoliosis-eos-d", "eos", 3107, 35.0, 18.0),
    Patient("normal-eos-d", "eos", 3108),
    Patient("normal-conv-c", "conventional", 3205),
    Patient("scoliosis-conv-c", "conventional", 3206, 28.0, 13.0),
    Patient("scoliosis-conv-d", "conventional", 3207, 38.0, 19.0),
    Patient("normal-conv-d", "conventional", 3208),
)

#: A third set (``--patients validation``), simulated after the variance factors were
#: fitted on :data:`PATIENTS` and :data:`HELD_OUT` together: their out-of-sample check.
VALIDATION = (
    Patient("normal-eos-e", "eos", 3109),
    Patient("scoliosis-eos-e", "eos", 3110, 32.0, 16.0),
    Patient("scoliosis-eos-f", "eos", 3111, 42.0, 21.0),
    Patient("normal-eos-f", "eos", 3112),
    Patient("normal-conv-e", "conventional", 3209),
    Patient("scoliosis-conv-e", "conventional", 3210, 27.0, 13.0),
    Patient("scoliosis-conv-f", "conventional", 3211, 36.0, 17.0),
    Patient("normal-conv-f", "conventional", 3212),
)


RECOMPUTE_REFUSED = ("these draws were stored without their intensity matches' curvatures: refit them "
                     "(without --recompute)")


def references_arg(text: str):
    """``--match-references``' value: ``"T12,L5"`` -> ``("T12", "L5")``, ``"all"`` -> True,
    ``"none"`` -> False."""
    if text.strip().lower() in ("all", "none"):
        return text.strip().lower() == "all"
    return tuple(x.strip() for x in text.split(",") if x.strip())


def references_text(value) -> str:
    """``--match-references``' value as given: ``"T12,L5"``, ``"all"`` or ``"none"``."""
    return "all" if value is True else "none" if value is False else ",".join(value)


def add_arguments(ap):
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "clinical-bench",
                    help="where the simulated patients and their draws are kept (reused)")
    ap.add_argument("--patients", default="all",
                    help="comma-separated sets ('all': PATIENTS, 'held-out': HELD_OUT, 'validation': "
                    "VALIDATION) or names of patients and their prefixes")
    ap.add_argument("--levels", default="T1-L5")
    ap.add_argument("--pixel-mm", type=float, default=None, help="detector pixel (default the systems')")
    ap.add_argument("--no-image-contours", action="store_true", help="the picked points alone")
    ap.add_argument("--image-method", default="auto", choices=("auto", "edges", "intensity", "edges+intensity"),
                    help="the image stage (RunOptions.image_method); other than auto, its draws are kept apart")
    ap.add_argument("--match-references", default=None, type=references_arg, metavar="LEVELS|all|none",
                    help="under auto, the references matched after their edges (comma-separated levels, all or none; "
                    "RunOptions.image_match_references; default the run's, T12 and L5; given, kept apart)")
    ap.add_argument("--first-draw", type=int, default=0)
    ap.add_argument("--recompute", action="store_true",
                    help="recompute the SDs and parameters from the stored fits (no refitting)")


def draws_from_arguments(ap, a):
    """:func:`run_draws` with the arguments of :func:`add_arguments` (and ``--draws``);
    stored fits that a recompute cannot redo are an argument error."""
    try:
        return run_draws(a.work, chosen(a.patients), draws=a.draws, levels=a.levels, pixel_mm=a.pixel_mm,
                         image_contours=not a.no_image_contours, first_draw=a.first_draw,
                         image_method=a.image_method, match_references=a.match_references, recompute=a.recompute)
    except ValueError as exc:
        ap.error(str(exc))


def describe(a) -> str:
    """What the draws were fitted with, in words (for the printed titles)."""
    if a.no_image_contours:
        return "picked points alone"
    path = "picked points and image contours"
    if a.image_method != "auto" or a.match_references is not None:
        path += f" ({a.image_method}" + ("" if a.match_references is None else
                                         f", references matched: {references_text(a.match_references)}") + ")"
    return path


def chosen(spec: str):
    """The patients of ``--patients``: comma-separated set names (``all`` for
    :data:`PATIENTS`, ``held-out``, ``validation``) or names and their prefixes."""
    sets = {"all": PATIENTS, "held-out": HELD_OUT, "validation": VALIDATION}
    known = PATIENTS + HELD_OUT + VALIDATION
    out = []
    for w in (s.strip() for s in spec.split(",") if s.strip()):
        found = sets.get(w) or [p for p in known if p.name.startswith(w)]
        if not found:
            raise SystemExit(f"no patient matches {w!r}; known: {', '.join(p.name for p in known)}")
        out += [p for p in found if p not in out]
    if not out:
        raise SystemExit(f"no patient matches {spec!r}")
    return out


def case_dir(work: Path, p: Patient, levels: str, pixel_mm) -> Path:
    from spinereport.sim.simulate import simulate_case

    tag = f"{p.name}-{levels}" + (f"-px{pixel_mm:g}" if pixel_mm else "")
    d = work / tag
    if not (d / "case.toml").is_file():
        t = time.perf_counter()
        simulate_case(d, modality=p.modality, levels=levels, seed=p.seed, mode="posture",
                      scoliosis_deg=p.scoliosis_deg, axial_rotation_deg=p.axial_rotation_deg,
                      pixel_mm=pixel_mm, overwrite=True)
        print(f"simulated {d.name} in {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
    return d


def pose_error(T, T_true) -> np.ndarray:
    """``(6,)`` error of a pose in the fit's parameters: turns about the world axes (deg,
    x first) and the translation (mm)."""
    dR = np.asarray(T)[:3, :3] @ np.asarray(T_true)[:3, :3].T
    return np.r_[Rotation.from_matrix(dR).as_euler("xyz", degrees=True), np.asarray(T)[:3, 3] - T_true[:3, 3]]


def _record(case, result) -> dict:
    from spinereport.clinical import scalar_parameters

    rec = {"seconds": result.seconds, "levels": {}, "relative": {}, "clinical": {}, "ends": {}}
    for lv, r in result.levels.items():
        if r.status != "ok":
            continue
        rec["levels"][lv] = {"err": pose_error(r.pose, case.truth[lv]).tolist(), "sd": r.pose_sd.tolist(),
                             "refined": bool(r.image_refined), "method": r.image_method,
                             "scale": (r.uncertainty.image_scale.tolist() if r.uncertainty is not None else None)}
    for lv, rp in result.relative.items():
        if lv in result.errors:
            rec["relative"][lv] = {"err": np.asarray(result.errors[lv]).tolist(), "sd": rp.sd.tolist()}
    c = result.clinical
    if c is not None and c.truth is not None:
        est = scalar_parameters(c.standing)
        for k, e in c.errors.items():
            rec["clinical"][k] = [est[k].deg, est[k].sd, e]
        for who, sp in (("estimate", c.standing), ("truth", c.truth)):
            rec["ends"][who] = [sp.cobb.upper, sp.cobb.lower, sp.cobb.apex, sp.cobb.side]
    return rec


def _fits(result) -> dict:
    """What a draw's fits were (poses, refined or not, image contour points), to redo
    everything after the fits without fitting again."""
    out = {}
    for lv, r in result.levels.items():
        out[lv] = {"status": r.status, "reason": r.reason}
        if r.status == "ok":
            out[lv].update({"pose": np.asarray(r.pose).tolist(), "refined": bool(r.image_refined),
                            "image_method": r.image_method,
                            "picked_pose": None if r.picked_pose is None else np.asarray(r.picked_pose).tolist(),
                            "image_px": {v: np.asarray(p).tolist() for v, p in r.image_contour_px.items()},
                            "d_mean_mm": r.d_mean_mm, "seconds": r.seconds})
            m = r.image_match
            if r.image_method == "intensity" and m is not None and m.refined and m.curvature is not None:
                out[lv]["match"] = {
                    "curvature": np.asarray(m.curvature).tolist(), "held_axes": list(m.held_axes),
                    "held_pose": None if m.held_pose is None else np.asarray(m.held_pose).tolist(),
                    "held_px": {v: np.asarray(p).tolist() for v, p in m.held_contour_px.items()}}
    return out


def _stored_method(fit) -> str:
    """The image stage of a fit stored without its name: the edges where it kept image
    contour points, else the intensity match (``auto`` runs it where the edges declined)."""
    if not fit["refined"]:
        return ""
    return "edges" if any(len(p) for p in fit["image_px"].values()) else "intensity"


def _refit_free(case, acq, fits, options):
    """The case result from stored fits (:func:`spinereport.pipeline.case_result`)."""
    from spinereport.pipeline import case_result
    from spinereport.results import ImageMatch, LevelResult

    levels = {}
    for lv, f in fits.items():
        if f["status"] != "ok":
            levels[lv] = LevelResult(lv, "failed", reason=f["reason"])
            continue
        method = f.get("image_method", _stored_method(f))
        match = None
        if f["refined"] and method == "intensity":
            if "match" not in f:
                raise ValueError(RECOMPUTE_REFUSED)
            m = f["match"]
            match = ImageMatch(refined=True, curvature=np.asarray(m["curvature"]), held_axes=tuple(m["held_axes"]),
                               held_pose=None if m["held_pose"] is None else np.asarray(m["held_pose"]),
                               held_contour_px={v: np.asarray(p) for v, p in m["held_px"].items()})
        levels[lv] = LevelResult(lv, "ok", pose=np.asarray(f["pose"]), d_mean_mm=f["d_mean_mm"],
                                 seconds=f["seconds"], image_refined=f["refined"], image_method=method,
                                 picked_pose=None if f.get("picked_pose") is None else np.asarray(f["picked_pose"]),
                                 image_contour_px={v: np.asarray(p) for v, p in f["image_px"].items()},
                                 image_match=match)
    return case_result(case, acq, levels, options=options)


def run_draws(work: Path, patients, *, draws: int, levels: str, pixel_mm=None, image_contours=True,
              first_draw: int = 0, recompute: bool = False, log=None, image_method: str = "auto",
              match_references: bool | tuple | None = None):
    """Records ``(patient, draw, record)`` of every patient and draw (computed or reused;
    with ``recompute``, what follows the fits is computed again from the stored fits).
    ``image_method`` and ``match_references`` are the run's options of those names
    (``match_references`` None: the run's default); the draws of each such variant are
    stored apart from the default's."""
    from spinereport.calibration import build_cameras
    from spinereport.case import VIEWS, Picks, read_case
    from spinereport.pipeline import RunOptions, fit_case
    from spinereport.sim.redraw import redraw_points, true_anatomical_frames

    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    out = []
    options = RunOptions(image_contours=image_contours, report=False, image_method=image_method,
                         **({} if match_references is None else {"image_match_references": match_references}))
    refs = ("" if match_references is None else "-refs" if match_references is True
            else "-refs-none" if match_references is False else "-refs-" + "-".join(match_references))
    suffix = "clicks" if not image_contours else "image" + (
        f"-{image_method.replace('+', '-')}" if image_method != "auto" else "") + refs
    for p in patients:
        d = case_dir(work, p, levels, pixel_mm)
        store = d.parent / f"{d.name}-draws-{suffix}"
        store.mkdir(exist_ok=True)
        case = acq = None
        for k in range(first_draw, first_draw + draws):
            f = store / f"{k}.json"
            stored = json.loads(f.read_text()) if f.is_file() else None
            if stored is not None and not (recompute and "fits" in stored):
                out.append((p, k, stored))
                continue
            if case is None:
                case = read_case(d)
                acq = build_cameras(case)
                case.anatomical = true_anatomical_frames(d)
            pts = redraw_points(d, seed=k)
            for lv, byv in pts.items():
                case.points[lv] = {v: Picks(np.asarray(byv[v]["center"], float), np.asarray(byv[v]["contour"], float))
                                   for v in VIEWS}
            t = time.perf_counter()
            if stored is not None:
                res = _refit_free(case, acq, stored["fits"], options)
                res.seconds = stored["seconds"]
            else:
                res = fit_case(case, acq, options=options)
                log(f"{d.name} draw {k}: {time.perf_counter() - t:.1f} s")
            rec = _record(case, res)
            rec["fits"] = stored["fits"] if stored is not None else _fits(res)
            f.write_text(json.dumps(rec))
            out.append((p, k, rec))
    return out
