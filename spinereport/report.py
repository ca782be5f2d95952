"""The per-case report: figures → ``report.html`` (Jinja2) → ``report.pdf`` (WeasyPrint).

:func:`write_report` is called by :func:`spinereport.pipeline.run_to_dir` with the read
case, its cameras and the result records; it writes into ``out_dir``:

``report.html``
    Opens offline: every image is a file under ``out_dir/figures/``, linked relatively;
    the style sheet is inlined.
``report.pdf``
    The same HTML printed by WeasyPrint (print CSS: A4, the case name in the header,
    page numbers in the footer). Overlays are JPEG and downscaled, so the PDF of a
    24-level case stays within a few MB.
``figures/*``
    Overlays of both radiographs (a downscaled full view each, a crop per level and
    view), alignment curves, D_mean per level, relative-pose errors (when a truth
    exists) and a 3D view of the fitted spine.

Two steps, kept apart as in nireports: :func:`make_figures` calls the figure functions
of :mod:`spinereport.figures` (one file each) and returns their paths; :func:`assemble`
never plots, it fills the template from the result records, the figure paths and the
section layout :data:`SECTIONS`, and prints the PDF.
"""
from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, figures, render
from .case import VIEWS
from .levels import REGIONS

__all__ = ["TEMPLATE_PACKAGE", "SECTIONS", "ReportOptions", "FigureSet", "make_figures", "assemble",
           "write_report", "template_env"]

#: The package holding the Jinja2 templates: the repository's ``templates/``, mapped into
#: the package by ``pyproject.toml`` (in a wheel as in an editable install).
TEMPLATE_PACKAGE = "spinereport.templates"

#: The report's sections, in order: (anchor, title, caption of its figure or None).
SECTIONS = (
    ("summary", "Case", None),
    ("calibration", "Calibration", None),
    ("levels", "Levels", "D_mean per level: the mean distance of the picked contour points to "
                         "the fitted model's outer outline, frontal + lateral (mm at the detector)."),
    ("overlays", "Fitted models on the radiographs",
     "Fitted models (shaded), their outer outline (yellow), picked contour points (cyan) and "
     "body centres (red)."),
    ("alignment", "Alignment", "Body centres and orientation ticks (local X axis coronally, "
                               "local Y axis sagittally) of the fitted vertebrae."),
    ("relative", "Relative poses", None),
    ("errors", "Errors against the truth", "Relative-pose error per level and component."),
    ("spine3d", "3D view", "The fitted vertebrae in the world frame."),
)


@dataclass(frozen=True)
class ReportOptions:
    """How the report is drawn.

    Attributes
    ----------
    full_view_px : int
        Longer side of each downscaled full radiograph, pixels.
    crop_px : int
        Side of each (square) per-level crop, pixels.
    render_faces : int
        Models are decimated to about this many triangles for shading (outlines always
        use the full model).
    outline_up : int
        Raster refinement passed to :func:`spinereport.silhouette.outer_segments`.
    jpeg_quality : int
    pdf : bool
        Also print ``report.pdf``.
    """

    full_view_px: int = 1400
    crop_px: int = 360
    render_faces: int = 12000
    outline_up: int = 4
    jpeg_quality: int = 88
    pdf: bool = True


@dataclass
class FigureSet:
    """Paths (relative to the output directory) of a report's figures.

    ``full[view]`` the full views, ``crops[level][view]`` the per-level crops, and the
    single figures ``alignment``, ``d_mean``, ``errors`` and ``spine3d`` ("" when there is
    nothing to draw, e.g. no truth for ``errors``).
    """

    full: dict = field(default_factory=dict)
    crops: dict = field(default_factory=dict)
    alignment: str = ""
    d_mean: str = ""
    errors: str = ""
    spine3d: str = ""

    def all_paths(self) -> list[str]:
        out = list(self.full.values()) + [p for v in self.crops.values() for p in v.values()]
        return out + [p for p in (self.alignment, self.d_mean, self.errors, self.spine3d) if p]


# ---------------------------------------------------------------- figures

def _fitted(result):
    return [lv for lv, r in result.levels.items() if r.status == "ok" and r.pose is not None]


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
    colours = {lv: render.level_colour(i) for i, lv in enumerate(result.levels)}
    coarse = {lv: case.models[lv].decimated(options.render_faces) for lv in fitted}
    depth_scale = 1.0 / float(np.mean(case.spacing_mm))

    crop_rois = {}
    for view in VIEWS:
        cam = acquisition.cameras[view]
        image = case.images[view]
        # Window from the part of the image around the picks and models (the spine),
        # so that a dark border or a bright marker panel does not set the contrast.
        spine_pts = [by_view[view].contour for by_view in case.points.values() if view in by_view]
        spine_pts = [p for p in spine_pts if len(p)]
        if spine_pts:
            sroi = render.ROI.around(np.concatenate(spine_pts), pad=0.3)
            r0, r1 = max(0, int(sroi.r0)), min(image.shape[0], int(np.ceil(sroi.r1)))
            c0, c1 = max(0, int(sroi.c0)), min(image.shape[1], int(np.ceil(sroi.c1)))
            window = render.window_level(image[r0:r1, c0:c1] if r1 - r0 > 8 and c1 - c0 > 8 else image)
        else:
            window = render.window_level(image)
        marks = figures.ViewMarks(colours=colours)
        pixel_meshes, uv_full = [], {}
        for lv in fitted:
            pose = result.levels[lv].pose
            model = case.models[lv]
            uv = cam.project(model.world_vertices(pose))
            uv_full[lv] = uv
            edges, edge_faces = model.edges
            marks.outlines[lv] = outer_segments(uv, model.faces, edges, edge_faces, up=options.outline_up)
            pixel_meshes.append(render.project_mesh(coarse[lv].world_vertices(pose), coarse[lv].faces,
                                                    cam, colour=colours[lv], name=lv))
            c = cam.project(pose[:3, 3][None])[0]
            marks.labels[lv] = (uv[:, 0].max() + 6, c[1] + 5)
        for lv, by_view in case.points.items():
            if view in by_view:
                marks.contours[lv] = by_view[view].contour
                if np.isfinite(by_view[view].center).all():
                    marks.centres[lv] = by_view[view].center
        with render.PixelRenderer(pixel_meshes, depth_scale=depth_scale) as pr:
            roi = render.ROI.whole(image.shape)
            path = figures.overlay_figure(
                image, pr, roi, roi.size_for(options.full_view_px, spacing_mm=case.spacing_mm), marks,
                fig_dir / f"{view}-full.jpg", window=window, quality=options.jpeg_quality,
                label_scale=0.55)
            fs.full[view] = rel(path)
            for lv in result.levels:
                crop_marks = figures.ViewMarks(
                    colours=colours, **{k: {lv: getattr(marks, k)[lv]} if lv in getattr(marks, k) else {}
                                        for k in ("outlines", "contours", "centres")})
                pts = [p for p in (uv_full.get(lv), marks.contours.get(lv)) if p is not None and len(p)]
                if not pts:
                    continue
                # square at the detector (pixels may not be square)
                roi = render.ROI.around(np.concatenate(pts), pad=0.12,
                                        aspect=case.spacing_mm[0] / case.spacing_mm[1])
                crop_rois.setdefault(lv, {})[view] = roi
                path = figures.overlay_figure(
                    image, pr, roi, (options.crop_px, options.crop_px), crop_marks,
                    fig_dir / f"{lv}-{view}.jpg", window=window, quality=options.jpeg_quality,
                    alpha=0.3, only={lv})
                fs.crops.setdefault(lv, {})[view] = rel(path)

    levels = list(result.levels)
    if fitted:
        poses = np.array([result.levels[lv].pose for lv in fitted])
        truth = [lv for lv in fitted if lv in case.truth]
        tc = np.array([case.truth[lv][:3, 3] for lv in truth]) if truth else None
        tr = np.array([case.truth[lv][:3, :3] for lv in truth]) if truth else None
        fs.alignment = rel(figures.alignment_figure(
            fitted, poses[:, :3, 3], poses[:, :3, :3], fig_dir / "alignment.png",
            truth_centres=tc, truth_rotations=tr))
        fs.spine3d = rel(figures.spine_3d_figure(
            [(coarse[lv].world_vertices(result.levels[lv].pose), coarse[lv].faces, colours[lv])
             for lv in fitted], fig_dir / "spine3d.jpg", quality=options.jpeg_quality))
    fs.d_mean = rel(figures.d_mean_figure(
        levels, [result.levels[lv].d_mean_views_mm for lv in levels],
        [result.levels[lv].status for lv in levels], [result.levels[lv].doubtful for lv in levels],
        fig_dir / "d_mean.png"))
    if result.truth_source and result.errors:
        elv = [lv for lv in levels if lv in result.errors]
        fs.errors = rel(figures.error_figure(elv, [result.errors[lv] for lv in elv],
                                             fig_dir / "errors.png"))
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


def _context(case, acquisition, result, figs: FigureSet) -> dict:
    """Everything the template shows, as plain values."""
    g = result.geometry or {}
    rows = []
    for lv, r in result.levels.items():
        ok = r.status == "ok" and r.pose is not None
        rows.append({
            "level": lv, "status": r.status, "ok": ok,
            "rotation": _euler(r.pose) if ok else [np.nan] * 3,
            "translation": list(np.asarray(r.pose)[:3, 3]) if ok else [np.nan] * 3,
            "d_mean": r.d_mean_mm, "d_views": list(r.d_mean_views_mm),
            "evaluations": r.evaluations, "seconds": r.seconds,
            "doubtful": bool(r.doubtful),
            "centre_only": r.fit_mode == "centre-only",
            "note": r.reason if not ok else "; ".join(dict.fromkeys(
                x for x in (r.doubt_reason if r.doubtful else "", _image_note(r)) if x)),
        })
    regions = []
    for region in REGIONS:
        members = [rp for rp in result.relative.values() if rp.level in REGIONS[region]]
        if members:
            regions.append({"name": region, "reference": members[0].reference,
                            "rows": [{"level": rp.level, "vals": list(rp.components)} for rp in members]})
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
        "rows": rows, "regions": regions, "stats": stats, "err_rows": err_rows,
        "figures": figs, "sections": {k: {"title": t, "caption": c} for k, t, c in SECTIONS},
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


def write_pdf(html_path, pdf_path) -> Path:
    """Print an HTML file (and the images it links, relative to it) to PDF, atomically."""
    import logging

    import weasyprint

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

