"""The per-case report: figures → ``report.html`` (Jinja2) → ``report.pdf`` (WeasyPrint).

:func:`write_report` is called by :func:`spinereport.pipeline.run_to_dir` with the read
case, its cameras and the result records; it writes into ``out_dir``:

``report.html``
    Opens offline: every image is a file under ``out_dir/figures/``, linked relatively;
    the style sheet is inlined.
``report.pdf``
    The same HTML printed by WeasyPrint (print CSS: A4, the case name in the header,
    page numbers in the footer). The first page is the clinical summary; the technical
    part follows.
``figures/*``
    The clinical drawings (each radiograph, downscaled to the spine, with the fitted
    outlines, the end vertebrae and apex marked and the Cobb, kyphosis and lordosis
    lines; JPEG), the per-level angles (SVG), one sheet of per-level crops per view
    (JPEG) and, when asked, a 3D view of the fitted spine.

Two steps, kept apart as in nireports: :func:`make_figures` calls the figure functions
of :mod:`spinereport.figures` (one file each) and returns their paths; :func:`assemble`
never plots, it fills the template from the result records, the figure paths and the
section layout :data:`SECTIONS`, and prints the PDF. Nothing is shaded in 3D unless
:attr:`ReportOptions.spine3d` asks for it: the drawings are the radiographs with lines.
"""
from __future__ import annotations

import datetime as _dt
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, figures, render
from .case import VIEWS
from .levels import REGIONS

__all__ = ["TEMPLATE_PACKAGE", "SECTIONS", "NOTE_WORDS", "ReportOptions", "FigureSet", "make_figures", "assemble",
           "write_report", "template_env", "level_notes"]

#: The package holding the Jinja2 templates: the repository's ``templates/``, mapped into
#: the package by ``pyproject.toml`` (in a wheel as in an editable install).
TEMPLATE_PACKAGE = "spinereport.templates"

#: The report's sections, in order: (anchor, title, caption of its figure or None).
SECTIONS = (
    ("clinical", "Clinical summary", None),
    ("drawings", "Spine", "Fitted models' outlines on the radiographs (downscaled to the spine). "
                          "Frontal: the main curve's end vertebrae (orange rings) and apex (red ring), "
                          "the Cobb construction on their endplates; secondary curves in blue. Lateral: "
                          "kyphosis T4–T12 (orange) and lordosis L1–L5 (green) on the endplates."),
    ("angles", "Per-level angles", "Coronal and sagittal tilt and axial rotation of each level's anatomical "
                                   "axes in the patient's world; bars ±1.96 SD."),
    ("summary", "Case", None),
    ("levels", "Levels", None),
    ("relative", "Relative poses", None),
    ("change", "Supine CT to standing", None),
    ("intervertebral", "Intervertebral angles", None),
    ("errors", "Errors against the truth", None),
    ("crops", "Each level on the radiographs",
     "Fitted outline (yellow), picked contour points (cyan) and body centre (red) of each level."),
    ("spine3d", "3D view", "The fitted vertebrae in the world frame."),
)


@dataclass(frozen=True)
class ReportOptions:
    """How the report is drawn.

    Attributes
    ----------
    drawing_px : int
        Longer side of each clinical drawing (the radiograph around the spine), pixels.
    crop_px : int
        Side of each (square) per-level crop on the crop sheets, pixels.
    crop_columns : int
        Crops per row of a sheet.
    outline_up : int
        Raster refinement passed to :func:`spinereport.silhouette.outer_segments`.
    jpeg_quality : int
    spine3d : bool
        Also render the 3D view (pyrender; the one shaded figure).
    render_faces : int
        Models are decimated to about this many triangles for the 3D view.
    pdf : bool
        Also print ``report.pdf``.
    """

    drawing_px: int = 1000
    crop_px: int = 200
    crop_columns: int = 6
    outline_up: int = 2
    jpeg_quality: int = 82
    spine3d: bool = False
    render_faces: int = 2500
    pdf: bool = True


@dataclass
class FigureSet:
    """Paths (relative to the output directory) of a report's figures: ``drawings[view]``
    the clinical drawings, ``crops[view]`` the crop sheets, ``angles`` the per-level
    angles and ``spine3d`` ("" when there is nothing to draw, or not asked for)."""

    drawings: dict = field(default_factory=dict)
    crops: dict = field(default_factory=dict)
    angles: str = ""
    spine3d: str = ""

    def all_paths(self) -> list[str]:
        out = list(self.drawings.values()) + list(self.crops.values())
        return out + [p for p in (self.angles, self.spine3d) if p]


# ---------------------------------------------------------------- figures

def _fitted(result):
    return [lv for lv, r in result.levels.items() if r.status == "ok" and r.pose is not None]


def _body_box(model, anatomical_local):
    """Half height, half width (X) and the Y span of the vertebral body in its anatomical
    frame, mm: from the anterior part of the model (the body), robust percentiles."""
    A = np.asarray(anatomical_local, dtype=np.float64)
    V = (model.vertices - A[:3, 3]) @ A[:3, :3]
    front = V[V[:, 1] > 0]
    if len(front) < 20:
        front = V
    xr = np.percentile(np.abs(front[:, 0]), 98)
    core = front[np.abs(front[:, 0]) < 0.4 * xr]
    core = core if len(core) >= 10 else front
    z0, z1 = np.percentile(core[:, 2], [2, 98])
    mid = front[np.abs(front[:, 2] - (z0 + z1) / 2) < 0.25 * (z1 - z0)]
    w = np.percentile(np.abs(mid[:, 0]), 95) if len(mid) >= 10 else xr
    y0, y1 = np.percentile(V[np.abs(V[:, 0]) < 0.4 * xr][:, 1], [2, 99]) if len(V) else (-10.0, 10.0)
    return 0.5 * (z1 - z0), float(w), (max(float(y0), -5.0), float(y1)), 0.5 * (z0 + z1)


def _endplate(case, result, lv, *, superior: bool, along: int, boxes):
    """World end points of a level's superior or inferior endplate line, along its
    anatomical X (``along=0``, frontal) or Y (``along=1``, lateral) axis."""
    r = result.levels[lv]
    m = case.models[lv]
    A_local = np.linalg.solve(m.frame_ct, r.anatomical_frame) if r.anatomical_frame is not None else np.eye(4)
    if lv not in boxes:
        boxes[lv] = _body_box(m, A_local)
    h, w, (y0, y1), zc = boxes[lv]
    T = np.asarray(r.pose) @ A_local
    c = T[:3, :3] @ [0.0, 0.0, zc + (h if superior else -h)] + T[:3, 3]
    axis = T[:3, along]
    if along == 0:
        return c - w * axis, c + w * axis
    return c + y0 * axis, c + y1 * axis


def _drawing(case, result, view, cam, outlines):
    """The clinical marks of one view (:class:`spinereport.figures.Drawing`)."""
    ORANGE, RED, BLUE, GREEN = (1.0, 0.55, 0.1), (1.0, 0.2, 0.2), (0.35, 0.75, 1.0), (0.45, 1.0, 0.4)
    d = figures.Drawing(outlines=outlines)
    c = result.clinical
    if c is None:
        return d
    st = c.standing
    boxes = {}
    px = lambda p: cam.project(np.asarray(p, float)[None])[0]  # noqa: E731
    ok = set(_fitted(result))

    order = [lv for lv in result.levels if lv in ok]

    def construction(upper, lower, text, colour, along):
        if upper not in ok or lower not in ok:
            return
        a1, b1 = _endplate(case, result, upper, superior=True, along=along, boxes=boxes)
        a2, b2 = _endplate(case, result, lower, superior=False, along=along, boxes=boxes)
        # the curve's apex in this view: the level between furthest from the ends' line
        i, j = order.index(upper), order.index(lower)
        apex = None
        if j - i > 1:
            c = np.array([px(result.levels[lv].pose[:3, 3]) for lv in order[i:j + 1]])
            dvec = c[-1] - c[0]
            off = np.abs((c[:, 0] - c[0, 0]) * dvec[1] - (c[:, 1] - c[0, 1]) * dvec[0])
            apex = c[int(np.argmax(off))]
        d.angles.append((px(a1), px(b1), px(a2), px(b2), apex, text, colour))

    if view == "frontal":
        cobb = st.cobb
        if cobb.upper and cobb.lower:
            construction(cobb.upper, cobb.lower, f"Cobb {cobb.deg:.1f}°", ORANGE, 0)
            for lv, label in ((cobb.upper, f"{cobb.upper} end"), (cobb.lower, f"{cobb.lower} end")):
                d.colours[lv] = ORANGE
                d.marks.append((px(result.levels[lv].pose[:3, 3]), label, ORANGE))
            if cobb.apex:
                d.colours[cobb.apex] = RED
                d.marks.append((px(result.levels[cobb.apex].pose[:3, 3]), f"apex {cobb.apex}", RED))
        for cv in st.curves:
            construction(cv.upper, cv.lower, f"{cv.deg:.1f}°", BLUE, 0)
    else:
        if np.isfinite(st.kyphosis_T4_T12.deg):
            construction("T4", "T12", f"T4–T12 {st.kyphosis_T4_T12.deg:.1f}°", ORANGE, 1)
        if np.isfinite(st.lordosis_L1_L5.deg):
            construction("L1", "L5", f"L1–L5 {st.lordosis_L1_L5.deg:.1f}°", GREEN, 1)
    return d


def make_figures(case, acquisition, result, out_dir, *, options: ReportOptions = ReportOptions()
                 ) -> FigureSet:
    """Write every figure of the report into ``out_dir/figures``.

    Parameters
    ----------
    case : spinereport.case.Case
    acquisition : spinereport.calibration.Acquisition
    result : spinereport.results.CaseResult
    out_dir : path-like

    Returns
    -------
    FigureSet
        Paths relative to ``out_dir``.
    """
    from .silhouette import outer_segments

    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    rel = lambda p: Path(p).relative_to(out_dir).as_posix()  # noqa: E731
    fs = FigureSet()
    fitted = _fitted(result)
    aspect = case.spacing_mm[0] / case.spacing_mm[1]

    for view in VIEWS:
        cam = acquisition.cameras[view]
        image = case.images[view]
        # Window from the part of the image around the picks (the spine), so that a dark
        # border or a bright marker panel does not set the contrast.
        spine_pts = [by_view[view].contour for by_view in case.points.values() if view in by_view]
        spine_pts = [p for p in spine_pts if len(p)]
        if spine_pts:
            sroi = render.ROI.around(np.concatenate(spine_pts), pad=0.3)
            r0, r1 = max(0, int(sroi.r0)), min(image.shape[0], int(np.ceil(sroi.r1)))
            c0, c1 = max(0, int(sroi.c0)), min(image.shape[1], int(np.ceil(sroi.c1)))
            window = render.window_level(image[r0:r1, c0:c1] if r1 - r0 > 8 and c1 - c0 > 8 else image)
        else:
            window = render.window_level(image)
        marks = figures.ViewMarks()
        uv_full = {}
        for lv in fitted:
            model = case.models[lv]
            uv = cam.project(model.world_vertices(result.levels[lv].pose))
            uv_full[lv] = uv
            marks.outlines[lv] = outer_segments(uv, model.faces, *model.edges, up=options.outline_up)
        for lv, by_view in case.points.items():
            if view in by_view:
                marks.contours[lv] = by_view[view].contour
                if np.isfinite(by_view[view].center).all():
                    marks.centres[lv] = by_view[view].center
        # the clinical drawing: the spine's part of the radiograph
        pts = [s.reshape(-1, 2) for s in marks.outlines.values() if len(s)]
        pts += [p for p in marks.contours.values() if len(p)]
        if pts:
            # the spine and room beside it for the lines and labels: at least 0.42 as
            # wide as high (at the detector), within the image
            roi = render.ROI.around(np.concatenate(pts), pad=0.06)
            want = 0.42 * roi.height * case.spacing_mm[0] / case.spacing_mm[1]
            if roi.width < want:
                cx = 0.5 * (roi.c0 + roi.c1)
                roi = render.ROI(cx - want / 2, roi.r0, cx + want / 2, roi.r1)
            roi = render.ROI(max(roi.c0, -0.5), max(roi.r0, -0.5), min(roi.c1, image.shape[1] - 0.5),
                             min(roi.r1, image.shape[0] - 0.5))
        else:
            roi = render.ROI.whole(image.shape)
        drawing = _drawing(case, result, view, cam, marks.outlines)
        fs.drawings[view] = rel(figures.radiograph_drawing(
            image, roi, roi.size_for(options.drawing_px, spacing_mm=case.spacing_mm), drawing,
            fig_dir / f"{view}-drawing.jpg", window=window, quality=options.jpeg_quality))
        # one sheet of per-level crops
        rois = {}
        for lv in result.levels:
            p = [q for q in (uv_full.get(lv), marks.contours.get(lv)) if q is not None and len(q)]
            if p:
                rois[lv] = render.ROI.around(np.concatenate(p), pad=0.12, aspect=aspect)
        if rois:
            fs.crops[view] = rel(figures.crop_sheet(image, rois, options.crop_px, marks, fig_dir / f"{view}-levels.jpg",
                                                    window=window, columns=options.crop_columns,
                                                    quality=options.jpeg_quality))

    c = result.clinical
    if c is not None and c.standing.levels:
        names = list(c.standing.levels)
        panels = []
        for key, title in (("coronal", "coronal tilt"), ("sagittal", "sagittal tilt"), ("axial", "axial rotation")):
            def col(params, key=key):
                if params is None:
                    return None
                return np.array([getattr(params.levels[lv], key).deg if lv in params.levels else np.nan
                                 for lv in names])
            panels.append({"title": title, "value": col(c.standing),
                           "sd": np.array([getattr(c.standing.levels[lv], key).sd for lv in names]),
                           "supine": col(c.supine), "truth": col(c.truth)})
        fs.angles = rel(figures.level_angles_svg(names, panels, fig_dir / "angles.svg"))
    if options.spine3d and fitted:
        colours = {lv: render.level_colour(i) for i, lv in enumerate(result.levels)}
        coarse = {lv: case.models[lv].decimated(options.render_faces) for lv in fitted}
        fs.spine3d = rel(figures.spine_3d_figure(
            [(coarse[lv].world_vertices(result.levels[lv].pose), coarse[lv].faces, colours[lv]) for lv in fitted],
            fig_dir / "spine3d.jpg", quality=options.jpeg_quality))
    return fs


# ---------------------------------------------------------------- assembling

def template_env():
    """The Jinja2 environment over the templates of :data:`TEMPLATE_PACKAGE` (autoescaped
    HTML). Raises RuntimeError when they are not installed."""
    import jinja2

    try:
        loader = jinja2.PackageLoader(TEMPLATE_PACKAGE, "")
    except (ImportError, ValueError) as exc:
        raise RuntimeError(f"report templates not found: package {TEMPLATE_PACKAGE} is not installed ({exc})") from None
    env = jinja2.Environment(loader=loader,
                             autoescape=jinja2.select_autoescape(["html", "j2"]),
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["num"] = _fmt
    env.filters["pm"] = _fmt_pm
    return env


def _fmt(x, digits: int = 2) -> str:
    """A number for a table; an en dash for NaN/None."""
    if x is None:
        return "–"
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not np.isfinite(x):
        return "–"
    s = f"{x:.{digits}f}"
    return "0." + "0" * digits if s.lstrip("-") == "0." + "0" * digits else s


def _fmt_pm(v, digits: int = 1, sd_digits: int | None = None) -> str:
    """``deg ± sd`` (an Angle-like dict or pair) for a table; the SD left out when unknown."""
    deg, sd = (v["deg"], v["sd"]) if isinstance(v, dict) else v
    if _fmt(deg, digits) == "–":
        return "–"
    sd_s = _fmt(sd, digits if sd_digits is None else sd_digits)
    return _fmt(deg, digits) + ("" if sd_s == "–" else f" ± {sd_s}")


def _euler(pose) -> list[float]:
    from scipy.spatial.transform import Rotation

    return list(Rotation.from_matrix(np.asarray(pose)[:3, :3]).as_euler("XYZ", degrees=True))


def _image_note(r) -> str:
    """What the image stage did for a level, in a few words."""
    m = r.image_match
    if r.fit_mode == "centre-only":
        return (f"centre-only: fitted from its body centres and the radiographs ({m.source} DRR, "
                f"similarity {m.similarity:.2f})" if m is not None else "centre-only")
    if r.image_refined and r.image_method == "edges":
        n = r.image_points
        return (f"refined with {n.get('frontal', 0)} + {n.get('lateral', 0)} image contour points "
                f"(picked points' D_mean {r.d_mean_picked_fit_mm:.3f} mm at their own optimum)")
    if r.image_refined and m is not None:
        return (f"refined by matching its {m.source} DRR to the radiographs (similarity {m.similarity:.2f}; "
                f"picked points' D_mean {r.d_mean_picked_fit_mm:.3f} mm at their own optimum)")
    if m is not None and m.note:
        return m.note
    return r.image_note


#: Below this main Cobb angle (deg) the report says the plane of maximum curvature means
#: little: between the ends of a straight spine it follows the kyphosis and lordosis.
MIN_CURVE_FOR_PLANE_DEG = 10.0

#: The one word of each level's note, and what it means (the legend under the table).
NOTE_WORDS = {
    "refined": "fitted to the picked points, then refined with the radiographs' own edges along the outline",
    "matched": "fitted to the picked points, then refined by matching its DRR to the radiographs",
    "centre only": "fitted from its picked body centres and the radiographs alone (too few contour points)",
    "clicks only": "fitted to the picked points alone (the image contours were not used; the footnote says why)",
    "doubtful": "D_mean well above its neighbours': the optimum may be wrong",
    "failed": "not fitted (the footnote says why)",
}


def level_notes(result) -> tuple[dict, list]:
    """Each level's one-word note and footnote number, and the footnotes.

    Returns
    -------
    notes : dict level -> {"word": str, "marks": [int, ...]}
        The word is a key of :data:`NOTE_WORDS`; ``marks`` the footnotes it refers to.
    footnotes : list of str
        Footnote ``i`` is ``footnotes[i - 1]``; the same text is one footnote.
    """
    foot, notes = [], {}

    def mark(text):
        if not text:
            return []
        if text not in foot:
            foot.append(text)
        return [foot.index(text) + 1]

    for lv, r in result.levels.items():
        if r.status != "ok" or r.pose is None:
            notes[lv] = {"word": "failed", "marks": mark(r.reason)}
            continue
        marks = []
        if r.doubtful:
            word = "doubtful"
            marks += mark(r.doubt_reason)
        elif r.fit_mode == "centre-only":
            word = "centre only"
            marks += mark(_image_note(r))
        elif r.image_refined:
            word = "matched" if r.image_method == "intensity" else "refined"
        else:
            word = "clicks only"
        if not r.image_refined:
            m = r.image_match
            marks += mark("; ".join(t for t in (r.image_note, m.note if m is not None else "") if t))
        notes[lv] = {"word": word, "marks": marks}
    return notes, foot


def _pm(a) -> dict:
    return {"deg": a.deg, "sd": a.sd}


def _clinical_rows(c) -> list:
    """The first page's table: standing ± SD, supine, change, truth, error per parameter."""
    from .clinical import wrap

    st, su, tr, err = c.standing, c.supine, c.truth, c.errors
    nan = float("nan")

    def curve_note(cv):
        if not cv.upper:
            return ""
        s = f"{cv.upper}–{cv.lower}"
        if cv.apex:
            s += f", apex {cv.apex}, convex {cv.side}"
        return s


    def row(label, key, get, note="", error_key=None, period=360.0):
        v = get(st)
        s_ = get(su) if su is not None else None
        t = get(tr) if tr is not None else None
        ch = nan
        if s_ is not None and np.isfinite(v.deg) and np.isfinite(s_.deg):
            ch = float(wrap(v.deg - s_.deg)) if period == 360.0 else float(np.mod(v.deg - s_.deg + 90, 180) - 90)
        return {"label": label, "key": key, "deg": v.deg, "sd": v.sd, "supine": s_.deg if s_ is not None else nan,
                "change": ch, "truth": t.deg if t is not None else nan,
                "error": err.get(error_key or key, nan) if tr is not None else nan, "note": note}

    from .clinical import Angle

    def other_ends_note(cv, apical):
        parts = [f"{o.upper}–{o.lower}" + (f" (apex {o.apex})" if o.apex else "") + f" in {100 * o.share:.0f} %"
                 + (f", apical rotation {o.apical_deg:.1f}°" if apical and np.isfinite(o.apical_deg) else "")
                 for o in cv.other_ends]
        return ("; the draws also take " + "; ".join(parts)) if parts else ""

    main = curve_note(st.cobb)
    if su is not None and su.cobb.upper:
        main += f" (supine {su.cobb.upper}–{su.cobb.lower})"
    main += other_ends_note(st.cobb, apical=False)
    rows = [row("Cobb, main curve", "cobb", lambda p: Angle(p.cobb.deg, p.cobb.sd), main)]
    for i, cv in enumerate(st.curves):
        where = "above" if cv.lower == st.cobb.upper else "below"
        rows.append({"label": f"Cobb, curve {where}", "key": f"curve_{where}", "deg": cv.deg, "sd": cv.sd,
                     "supine": nan, "change": nan, "truth": nan, "error": nan, "note": curve_note(cv)})
    rows += [
        row("Kyphosis T4–T12", "kyphosis_T4_T12", lambda p: p.kyphosis_T4_T12),
        row("Kyphosis T1–T12", "kyphosis_T1_T12", lambda p: p.kyphosis_T1_T12),
        row("Lordosis L1–L5", "lordosis_L1_L5", lambda p: p.lordosis_L1_L5, "no S1 in the models"),
        row("Apical axial rotation", "apical_axial_rotation", lambda p: p.apical_axial_rotation,
            (f"{st.cobb.apex} against {st.cobb.upper}, {st.cobb.lower}" + other_ends_note(st.cobb, apical=True))
            if st.cobb.apex else ""),
        row("Plane of max. curvature", "plane_of_maximum_curvature.orientation",
            lambda p: p.plane_of_maximum_curvature.orientation,
            "orientation: 0° sagittal, 90° frontal" + (
                "; little meaning for a curve under 10°" if st.cobb.deg < MIN_CURVE_FOR_PLANE_DEG else ""),
            period=180.0),
        row("Cobb in that plane", "plane_of_maximum_curvature.cobb",
            lambda p: p.plane_of_maximum_curvature.cobb, f"ends {st.cobb.upper}, {st.cobb.lower}" if st.cobb.upper
            else ""),
    ]
    return rows


def _context(case, acquisition, result, figs: FigureSet) -> dict:
    """Everything the template shows, as plain values."""
    g = result.geometry or {}
    notes, footnotes = level_notes(result)
    rows = []
    for lv, r in result.levels.items():
        ok = r.status == "ok" and r.pose is not None
        rows.append({
            "level": lv, "status": r.status, "ok": ok,
            "rotation": _euler(r.pose) if ok else [np.nan] * 3,
            "translation": list(np.asarray(r.pose)[:3, 3]) if ok else [np.nan] * 3,
            "sd": list(r.pose_sd) if ok else [np.nan] * 6,
            "d_mean": r.d_mean_mm, "d_views": list(r.d_mean_views_mm),
            "image_points": ([r.image_points.get(v, 0) for v in VIEWS]
                             if r.image_refined and r.image_method == "edges" else []),
            "evaluations": r.evaluations, "seconds": r.seconds,
            "doubtful": bool(r.doubtful), "word": notes[lv]["word"], "marks": notes[lv]["marks"],
        })
    regions = []
    for region in REGIONS:
        members = [rp for rp in result.relative.values() if rp.level in REGIONS[region]]
        if members:
            regions.append({"name": region, "reference": members[0].reference,
                            "rows": [{"level": rp.level, "vals": list(rp.components), "sd": list(rp.sd)}
                                     for rp in members]})
    stats = [{"name": k, "reference": s.reference, "levels": list(s.levels),
              "mean": list(s.mean), "sd": list(s.sd), "rmse": list(s.rmse)}
             for k, s in result.regions.items()]
    err_rows = [{"level": lv, "vals": list(e),
                 "reference": result.relative[lv].reference if lv in result.relative else ""}
                for lv, e in result.errors.items()]
    images = g.get("images") or {v: {"file": case.image_files[v].name,
                                     "columns": int(case.images[v].shape[1]),
                                     "rows": int(case.images[v].shape[0])} for v in VIEWS}
    calib = [{"view": v, "rms": c.rms_px, "max": c.max_px, "markers": c.n_markers, "source": c.source}
             for v, c in (result.calibration or acquisition.calibration or {}).items()]
    n_ok = sum(1 for r in rows if r["ok"])
    d = [r["d_mean"] for r in rows if r["ok"] and np.isfinite(r["d_mean"])]
    c = result.clinical
    clinical, angle_rows, change_rows, anatomical = None, [], [], {}
    if c is not None:
        clinical = {"rows": _clinical_rows(c), "supine": c.supine is not None, "truth": c.truth is not None,
                    "quarter_turn": c.standing.quarter_turn_deg}
        for lv, a in c.standing.levels.items():
            sa = c.supine.levels.get(lv) if c.supine is not None else None
            iv = c.standing.intervertebral.get(lv)
            ch = c.change.get(lv)
            angle_rows.append({
                "level": lv, "angles": [_pm(a.coronal), _pm(a.sagittal), _pm(a.axial)],
                "supine": [sa.coronal.deg, sa.sagittal.deg, sa.axial.deg] if sa is not None else [np.nan] * 3,
                "lower": iv.lower if iv is not None else "",
                "iv": [_pm(iv.flexion), _pm(iv.lateral_bending), _pm(iv.axial)] if iv is not None else [],
                "iv_change": ([ch.intervertebral.flexion.deg, ch.intervertebral.lateral_bending.deg,
                               ch.intervertebral.axial.deg] if ch is not None and ch.intervertebral is not None
                              else [np.nan] * 3)})
        for lv, ch in c.change.items():
            if ch.reference:
                change_rows.append({"level": lv, "reference": ch.reference, "vals": list(ch.change),
                                    "sd": list(ch.change_sd)})
        for lv, r in result.levels.items():
            if r.anatomical_source:
                anatomical.setdefault(r.anatomical_source, []).append(lv)
    return {
        "case": result.case, "modality": result.modality,
        "modality_label": {"eos": "EOS slot scanner",
                           "conventional": "conventional X-ray, rotating table (DLT)"}.get(
                               result.modality, result.modality),
        "eos": g.get("eos") or (case.eos if case.modality == "eos" else {}),
        "spacing": list(g.get("pixel_spacing_mm") or case.spacing_mm),
        "images": images, "calibration": calib,
        "software_version": result.software_version or __version__,
        "created": result.created, "run_seconds": result.seconds,
        "report_created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "truth_source": result.truth_source, "warnings": list(result.warnings),
        "references": dict(case.references),
        "n_levels": len(rows), "n_ok": n_ok, "worst_d_mean": max(d) if d else np.nan,
        "rows": rows, "footnotes": footnotes, "note_words": NOTE_WORDS,
        "used_words": [w for w in NOTE_WORDS if any(r["word"] == w for r in rows)],
        "regions": regions, "stats": stats, "err_rows": err_rows,
        "clinical": clinical, "angle_rows": angle_rows, "change_rows": change_rows, "anatomical": anatomical,
        "figures": figs, "sections": {k: {"title": t, "caption": c_} for k, t, c_ in SECTIONS},
        "section_order": [k for k, _, _ in SECTIONS],
        "components": ["x (°)", "y (°)", "z (°)", "x (mm)", "y (mm)", "z (mm)"],
    }


def _write_text_atomic(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return path


def assemble(case, acquisition, result, figs: FigureSet, out_dir, *,
             options: ReportOptions = ReportOptions()) -> dict:
    """Fill ``report.html.j2`` and print it to PDF; no plotting.

    Returns
    -------
    dict
        ``{"html": Path, "pdf": Path}`` (``"pdf"`` only when ``options.pdf``).
    """
    out_dir = Path(out_dir)
    env = template_env()
    text = env.get_template("report.html.j2").render(**_context(case, acquisition, result, figs))
    html_path = _write_text_atomic(out_dir / "report.html", text)
    out = {"html": html_path}
    if options.pdf:
        out["pdf"] = write_pdf(html_path, out_dir / "report.pdf")
    return out


def _import_weasyprint():
    """Import WeasyPrint, first without ``ctypes.util.find_library`` in this thread.

    WeasyPrint loads each native library (Pango, HarfBuzz, fontconfig, ...) by trying
    several names in turn, and cffi passes every name that dlopen does not take to
    ``find_library``, which runs ldconfig, gcc and ld for it: a fifth of a second of CPU
    in subprocesses. Each list also holds the library's soname, which dlopen takes as it
    is, so on Linux the same libraries load without it. Other threads keep the real
    ``find_library`` meanwhile (PyOpenGL finds OSMesa with it). Should the import fail
    so, it runs again as usual (WeasyPrint's own message then shows twice).
    """
    import ctypes.util
    import sys

    with _WEASYPRINT_IMPORT:
        if "weasyprint" in sys.modules:
            return sys.modules["weasyprint"]
        find_library, me = ctypes.util.find_library, threading.get_ident()
        ctypes.util.find_library = lambda name: None if threading.get_ident() == me else find_library(name)
        try:
            import weasyprint
            return weasyprint
        except OSError:
            pass
        finally:
            ctypes.util.find_library = find_library
        import weasyprint

        return weasyprint


#: One thread at a time imports WeasyPrint (:func:`_import_weasyprint`).
_WEASYPRINT_IMPORT = threading.Lock()


def write_pdf(html_path, pdf_path) -> Path:
    """Print an HTML file (and the images it links, relative to it) to PDF, atomically."""
    import logging

    weasyprint = _import_weasyprint()
    logging.getLogger("weasyprint").setLevel(logging.ERROR)
    logging.getLogger("fontTools").setLevel(logging.ERROR)
    html_path, pdf_path = Path(html_path), Path(pdf_path)
    doc = weasyprint.HTML(filename=str(html_path), base_url=str(html_path.parent) + os.sep)
    tmp = pdf_path.with_name(f".{pdf_path.name}.tmp")
    doc.write_pdf(str(tmp))     # JPEGs are embedded as they are
    os.replace(tmp, pdf_path)
    return pdf_path


def write_report(case, acquisition, result, out_dir, *, options: ReportOptions = ReportOptions()) -> dict:
    """Write the whole report of one case into ``out_dir``.

    Parameters
    ----------
    case : spinereport.case.Case
    acquisition : spinereport.calibration.Acquisition
    result : spinereport.results.CaseResult
    out_dir : path-like
        Must exist (the pipeline passes its temporary output directory).

    Returns
    -------
    dict
        ``"html"``, ``"pdf"`` → Path, and ``"figures"`` → list of Paths.
    """
    out_dir = Path(out_dir)
    figs = make_figures(case, acquisition, result, out_dir, options=options)
    out = assemble(case, acquisition, result, figs, out_dir, options=options)
    out["figures"] = [out_dir / p for p in figs.all_paths()]
    return out

