"""The report's figures: one function per figure, each writing one image file.

House style (nireports): a figure function takes its inputs and an output path, writes
one image, closes its figure, and returns the path. Nothing here reads a case or a
result record wholesale: the caller (:mod:`spinereport.report`) hands each function the
arrays it draws.

The report's figures are drawn directly: the radiograph drawings and crop sheets with
OpenCV (lines) and Pillow (labels, DejaVu Sans), the per-level angles as SVG written by
hand (vector, small, printed as is). The older plots use matplotlib's Agg canvas (no
display; the pyplot state machine is not used, so nothing global is left behind); the
overlays and the 3D view are rendered with pyrender (:mod:`spinereport.render`).

Units and frames: world coordinates in mm (the acquisition's world: +X left to right in
the frontal image, +Y toward the frontal detector, +Z up, the patient's RAS axes roughly
along them); angles in degrees; pixel coordinates ``[column, row]``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import render

__all__ = ["ViewMarks", "Drawing", "write_rgb", "overlay_figure", "radiograph_drawing", "crop_sheet",
           "level_angles_svg", "alignment_figure", "d_mean_figure", "error_figure", "spine_3d_figure"]

COMPONENTS = ("rx (°)", "ry (°)", "rz (°)", "tx (mm)", "ty (mm)", "tz (mm)")


def write_rgb(path, rgb, *, quality: int = 90) -> Path:
    """Write an ``(h, w, 3)`` uint8 RGB image; JPEG or PNG by the suffix of ``path``."""
    path = Path(path)
    img = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[..., ::-1])
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    elif suffix == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    else:
        raise ValueError(f"image path must end in .jpg, .jpeg or .png, got {path.name}")
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"cannot write {path}")
    return path


def _figure(width_in, height_in):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="tight")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path, dpi) -> Path:
    path = Path(path)
    try:
        fig.savefig(path, dpi=dpi)
    finally:
        fig.clear()
    return path


# ---------------------------------------------------------------- overlays

@dataclass
class ViewMarks:
    """What is drawn over one view, by level (all in that view's pixels ``[column, row]``).

    Attributes
    ----------
    outlines : dict level -> (k, 2, 2)
        Outer-outline segments of the fitted model.
    contours : dict level -> (n, 2)
        Picked contour points.
    centres : dict level -> (2,)
        Picked body centres.
    colours : dict level -> (3,) RGB 0..1
    labels : dict level -> (2,)
        Where to write the level's name.
    """

    outlines: dict = field(default_factory=dict)
    contours: dict = field(default_factory=dict)
    centres: dict = field(default_factory=dict)
    colours: dict = field(default_factory=dict)
    labels: dict = field(default_factory=dict)


def overlay_figure(image, renderer, roi, size, marks: ViewMarks, out_path, *,
                   window: tuple[float, float], alpha: float = 0.4, quality: int = 90,
                   label_scale: float = 0.5, only=None) -> Path:
    """A radiograph with the shaded models, their outlines, the picks, written to a file.

    Parameters
    ----------
    image : (H, W) array
        The raw radiograph of the view.
    renderer : render.PixelRenderer
        The view's models in pixel space.
    roi : render.ROI
        The part of the image shown.
    size : (width, height)
        Output pixels.
    marks : ViewMarks
    out_path : path-like
        ``.jpg`` or ``.png``.
    window : (low, high)
        Display window of the raw values.
    alpha : float
        Opacity of the shaded models.
    only : collection of str, optional
        Levels to shade (default: every model of the renderer); the marks drawn are
        those in ``marks``.
    """
    size = (int(size[0]), int(size[1]))
    grey = render.grey_view(image, roi, size, window=window)
    rgb, mask = renderer.render(roi, size, only=only)
    img = render.composite(grey, rgb, mask, alpha=alpha)
    for lv, seg in marks.outlines.items():
        if len(seg) and roi.intersects(seg.reshape(-1, 2)):
            render.draw_segments(img, seg, roi, colour=(1.0, 1.0, 0.3))
    for lv, pts in marks.contours.items():
        render.draw_points(img, pts, roi, colour=(0.2, 1.0, 1.0), radius=2.2)
    centres = [c for c in marks.centres.values()]
    if centres:
        render.draw_crosses(img, np.array(centres), roi, colour=(1.0, 0.25, 0.25), arm=5.0)
    for lv, pos in marks.labels.items():
        q = roi.to_output(np.asarray(pos, float), size)
        if -20 <= q[0] < size[0] and 0 <= q[1] < size[1] + 10:
            x, y = int(max(2, min(q[0], size[0] - 30))), int(q[1])
            col = tuple(int(255 * c) for c in marks.colours.get(lv, (1, 1, 1)))
            cv2.putText(img, lv, (x, y), cv2.FONT_HERSHEY_SIMPLEX, label_scale, (0, 0, 0), 3,
                        cv2.LINE_AA)
            cv2.putText(img, lv, (x, y), cv2.FONT_HERSHEY_SIMPLEX, label_scale, col, 1, cv2.LINE_AA)
    return write_rgb(out_path, img, quality=quality)


# ---------------------------------------------------------------- alignment curves

def alignment_figure(levels, centres, rotations, out_path, *, truth_centres=None,
                     truth_rotations=None, tick_mm: float = 18.0, dpi: int = 110) -> Path:
    """Coronal and sagittal alignment: body centres with each vertebra's orientation.

    Parameters
    ----------
    levels : sequence of str
        Fitted levels, cranial first.
    centres : (n, 3) array
        World position of each level's local origin (body centre), mm.
    rotations : (n, 3, 3) array
        Local → world rotation of each level.
    truth_centres, truth_rotations : arrays like the above, optional
        Drawn dashed for comparison (validation cases).
    tick_mm : float
        Length of the orientation ticks: the local X axis in the coronal panel (the
        endplate's tilt), the local Y axis in the sagittal one.
    """
    C = np.asarray(centres, float).reshape(-1, 3)
    R = np.asarray(rotations, float).reshape(-1, 3, 3)
    fig = _figure(9.0, 6.0)
    axs = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1, 1.1]})

    from matplotlib.collections import LineCollection

    def ticks(Cs, Rs, h_axis, tick_axis):
        d = Rs[:, :, tick_axis] * tick_mm / 2                 # (n, 3) half ticks
        a = np.c_[Cs[:, h_axis] - d[:, h_axis], Cs[:, 2] - d[:, 2]]
        b = np.c_[Cs[:, h_axis] + d[:, h_axis], Cs[:, 2] + d[:, 2]]
        return np.stack([a, b], axis=1)

    def panel(ax, h_axis, tick_axis, title, xlabel):
        if truth_centres is not None and len(truth_centres):
            Ct = np.asarray(truth_centres, float).reshape(-1, 3)
            Rt = np.asarray(truth_rotations, float).reshape(-1, 3, 3)
            ax.plot(Ct[:, h_axis], Ct[:, 2], "--", color="0.55", lw=1, label="truth")
            ax.add_collection(LineCollection(ticks(Ct, Rt, h_axis, tick_axis), colors="0.6", lw=1))
        ax.plot(C[:, h_axis], C[:, 2], "o-", color="C0", ms=4, lw=1.5, label="fitted")
        ax.add_collection(LineCollection(ticks(C, R, h_axis, tick_axis), colors="C3", lw=2))
        for lv, c in zip(levels, C):
            ax.annotate(lv, (c[h_axis], c[2]), xytext=(6, 3), textcoords="offset points",
                        fontsize=7)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel("Z superior (mm)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3)

    panel(axs[0], 0, 0, "Coronal (frontal)", "X (mm)")
    panel(axs[1], 1, 1, "Sagittal (lateral)", "Y anterior (mm)")
    if truth_centres is not None and len(truth_centres):
        axs[1].legend(fontsize=7, loc="best")

    from scipy.spatial.transform import Rotation

    ang = Rotation.from_matrix(R).as_euler("XYZ", degrees=True) if len(R) else np.zeros((0, 3))
    y = np.arange(len(levels))
    ax = axs[2]
    for k, (name, mk) in enumerate((("about X (sagittal)", "o"), ("about Y (coronal)", "s"),
                                    ("about Z (axial)", "^"))):
        ax.plot(ang[:, k], y, mk + "-", ms=4, lw=1, label=name)
    ax.set_yticks(y, list(levels), fontsize=7)
    ax.invert_yaxis()
    ax.axvline(0, color="0.5", lw=0.5)
    ax.set_xlabel("world orientation (°, intrinsic XYZ)", fontsize=8)
    ax.set_title("Orientation", fontsize=10)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="best")
    ax.grid(True, lw=0.3)
    return _save(fig, out_path, dpi)


def d_mean_figure(levels, d_views, status, doubtful, out_path, *, dpi: int = 110) -> Path:
    """D_mean per level, stacked by view.

    Parameters
    ----------
    levels : sequence of str
        Every level of the case, cranial first.
    d_views : (n, 2) array
        Mean contour distance of the frontal and lateral views, mm at the detector (NaN
        for a failed level); the bar is their sum, the paper's D_mean.
    status : sequence of str
        ``"ok"`` or ``"failed"``.
    doubtful : sequence of bool
    """
    D = np.asarray(d_views, float).reshape(-1, 2)
    n = len(levels)
    fig = _figure(6.5, max(2.0, 0.9 + 0.26 * n))
    ax = fig.subplots()
    y = np.arange(n)
    f = np.nan_to_num(D[:, 0])
    l_ = np.nan_to_num(D[:, 1])
    ax.barh(y, f, color="C0", label="frontal")
    ax.barh(y, l_, left=f, color="C1", label="lateral")
    top = np.nanmax(np.r_[f + l_, 0.1])
    for i in range(n):
        if status[i] != "ok":
            ax.text(0.01 * top, i, "failed", va="center", fontsize=7, color="C3")
        elif doubtful[i]:
            ax.text(f[i] + l_[i] + 0.01 * top, i, "doubtful", va="center", fontsize=7, color="C3")
    ax.set_yticks(y, list(levels), fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, top * 1.25)
    ax.set_xlabel("D_mean (mm at the detector)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(True, axis="x", lw=0.3)
    return _save(fig, out_path, dpi)


def error_figure(levels, errors, out_path, *, dpi: int = 110) -> Path:
    """Error of the relative pose per level, one panel per component.

    Parameters
    ----------
    levels : sequence of str
        Levels with an error, cranial first.
    errors : (n, 6) array
        Estimate − truth: rx, ry, rz (deg), tx, ty, tz (mm).
    """
    E = np.asarray(errors, float).reshape(-1, 6)
    n = len(levels)
    fig = _figure(9.0, max(2.8, 1.2 + 0.4 * n))
    axs = fig.subplots(1, 6, sharey=True)
    y = np.arange(n)
    for k, ax in enumerate(axs):
        ax.barh(y, E[:, k], color="C0" if k < 3 else "C2")
        ax.axvline(0, color="0.3", lw=0.6)
        lim = max(np.nanmax(np.abs(E[:, k])) if n else 0.0, 0.5 if k < 3 else 0.5) * 1.15
        ax.set_xlim(-lim, lim)
        ax.set_title(COMPONENTS[k], fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(True, axis="x", lw=0.3)
    axs[0].set_yticks(y, list(levels), fontsize=7)
    axs[0].invert_yaxis()
    fig.suptitle("Relative-pose error (estimate − truth)", fontsize=10)
    return _save(fig, out_path, dpi)


# ---------------------------------------------------------------- 3D view

def spine_3d_figure(meshes, out_path, *, size=(420, 760), quality: int = 90) -> Path:
    """The fitted spine in 3D, seen from the front and from the patient's right.

    Parameters
    ----------
    meshes : sequence of (vertices (n, 3) world mm, faces (m, 3), colour (3,))
    size : (width, height) of each of the two views, pixels
    """
    views = render.render_world(meshes, size=size, views=("anterior", "right"))
    gap = np.full((size[1], 8, 3), 255, np.uint8)
    img = np.concatenate([views[0], gap, views[1]], axis=1)
    for text, x in (("anterior", 8), ("right", size[0] + 16)):
        cv2.putText(img, text, (x, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (60, 60, 60), 1, cv2.LINE_AA)
    return write_rgb(out_path, img, quality=quality)


# ---------------------------------------------------------------- clinical drawings

@dataclass
class Drawing:
    """What is drawn over a radiograph for the clinical summary (image pixels
    ``[column, row]``).

    Attributes
    ----------
    outlines : dict level -> (k, 2, 2)
        Outer-outline segments of the fitted models.
    colours : dict level -> (3,) RGB 0..1
        Outline colour per level (default yellow).
    lines : list of ((2,), (2,), colour)
        Segments drawn as they are (e.g. endplate lines).
    angles : list of ((2,), (2,), (2,), (2,), (2,) or None, str, colour)
        A Cobb construction: two endplate segments ``(a1, b1)`` and ``(a2, b2)``, drawn
        extended toward the curve's concave side (away from the third point, the apex,
        when given), with perpendiculars from the extended ends meeting where they
        cross, and the text written there.
    marks : list of ((2,), str, colour)
        A ring at a point, with a label beside it.
    """

    outlines: dict = field(default_factory=dict)
    colours: dict = field(default_factory=dict)
    lines: list = field(default_factory=list)
    angles: list = field(default_factory=list)
    marks: list = field(default_factory=list)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.truetype("DejaVuSans.ttf", size)
    except OSError:
        return ImageFont.load_default(size)


def _texts(img, items, size: int):
    """Write ``(xy, text, rgb255)`` on ``img`` in place, with a dark halo (DejaVu, so
    degree signs and dashes print)."""
    if not items:
        return img
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    d = ImageDraw.Draw(pil)
    font = _font(size)
    for (x, y), text, col in items:
        d.text((float(x), float(y)), text, fill=tuple(col), font=font, stroke_width=2, stroke_fill=(0, 0, 0))
    img[...] = np.asarray(pil)
    return img


def _cross(p, d, q, e):
    """Where the lines ``p + s d`` and ``q + t e`` meet (None when parallel)."""
    M = np.array([d, -e]).T
    if abs(np.linalg.det(M)) < 1e-9:
        return None
    s, _ = np.linalg.solve(M, q - p)
    return p + s * d


def radiograph_drawing(image, roi, size, drawing: Drawing, out_path, *, window: tuple[float, float],
                       quality: int = 85, font_px: int = 15) -> Path:
    """A radiograph (the part ``roi``, resampled to ``size``) with the fitted outlines,
    endplate lines, Cobb constructions and marks of a :class:`Drawing`, written to a
    file (``.jpg``/``.png``). No shading: nothing is rendered in 3D."""
    size = (int(size[0]), int(size[1]))
    grey = render.grey_view(image, roi, size, window=window)
    img = np.repeat(grey[..., None], 3, axis=2)
    for lv, seg in drawing.outlines.items():
        if len(seg) and roi.intersects(seg.reshape(-1, 2)):
            render.draw_segments(img, seg, roi, colour=drawing.colours.get(lv, (1.0, 1.0, 0.3)))
    for a, b, col in drawing.lines:
        render.draw_segments(img, np.array([[a, b]], float), roi, colour=col, thickness=2)
    texts = []
    to = lambda p: roi.to_output(np.asarray(p, float), size)  # noqa: E731
    for a1, b1, a2, b2, apex, text, col in drawing.angles:
        a1, b1, a2, b2 = (np.asarray(v, float) for v in (a1, b1, a2, b2))
        m1, m2 = (a1 + b1) / 2, (a2 + b2) / 2
        u1, u2 = (b1 - a1) / 2, (b2 - a2) / 2
        # the concave side: away from the apex (else the side both lines' ends agree on)
        away = (m1 + m2) / 2 - (np.asarray(apex, float) if apex is not None else (m1 + m2) / 2 + u1)
        u1 = u1 * (1.0 if u1 @ away >= 0 else -1.0)
        u2 = u2 * (1.0 if u2 @ away >= 0 else -1.0)
        e1, e2 = m1 + 2.6 * u1, m2 + 2.6 * u2                 # the extended ends
        render.draw_segments(img, np.array([[m1 - u1, e1], [m2 - u2, e2]]), roi, colour=col, thickness=2)
        n1, n2 = np.array([-u1[1], u1[0]]), np.array([-u2[1], u2[0]])
        n1 = n1 * (1.0 if n1 @ (m2 - m1) >= 0 else -1.0)
        n2 = n2 * (1.0 if n2 @ (m1 - m2) >= 0 else -1.0)
        x = _cross(e1, n1, e2, n2)
        span = np.linalg.norm(e2 - e1)
        if x is None or (x - e1) @ n1 < 0 or (x - e2) @ n2 < 0 or np.linalg.norm(x - e1) > 1.5 * span:
            # nearly parallel endplates: perpendiculars part of the way toward each other
            ln = 0.3 * span
            seg = [[e1, e1 + ln * n1 / np.linalg.norm(n1)], [e2, e2 + ln * n2 / np.linalg.norm(n2)]]
            x = (e1 + e2) / 2
        else:
            seg = [[e1, x], [e2, x]]
        render.draw_segments(img, np.array(seg), roi, colour=col, thickness=1)
        q = to(x)
        texts.append(((q[0] + 4 if (to(e1) - to(m1))[0] >= 0 else q[0] - 0.62 * font_px * len(text) - 4,
                       q[1] - font_px / 2), text, tuple(int(255 * c) for c in col)))
    h, w = img.shape[:2]
    for p, text, col in drawing.marks:
        q = to(p)
        c255 = tuple(int(255 * c) for c in col)
        cv2.circle(img, (int(round(q[0])), int(round(q[1]))), 9, c255, 2, cv2.LINE_AA)
        x = q[0] + 14 if q[0] < 0.7 * w else q[0] - 14 - 0.6 * font_px * len(text)
        texts.append(((x, q[1] - font_px / 2), text, c255))
    _texts(img, texts, font_px)
    return write_rgb(out_path, img, quality=quality)


def crop_sheet(image, rois, size: int, marks: ViewMarks, out_path, *, window: tuple[float, float],
               columns: int = 6, quality: int = 85, font_px: int = 13) -> Path:
    """The per-level crops of one view on one sheet: for each level (in the order of
    ``rois``, level -> ROI) a ``size``-pixel square of the radiograph with that level's
    outline (yellow), picked contour points (cyan) and body centre (red), its name in
    the corner; ``columns`` to a row. One image instead of one per level."""
    names = list(rois)
    rows = max(1, int(np.ceil(len(names) / columns)))
    gap = 4
    sheet = np.full((rows * (size + gap) - gap, min(columns, max(1, len(names))) * (size + gap) - gap, 3), 255,
                    np.uint8)
    texts = []
    for i, lv in enumerate(names):
        r, c = divmod(i, columns)
        roi = rois[lv]
        tile = np.repeat(render.grey_view(image, roi, (size, size), window=window)[..., None], 3, axis=2)
        if lv in marks.outlines and len(marks.outlines[lv]):
            render.draw_segments(tile, marks.outlines[lv], roi, colour=(1.0, 1.0, 0.3))
        if lv in marks.contours:
            render.draw_points(tile, marks.contours[lv], roi, colour=(0.2, 1.0, 1.0), radius=2.2)
        if lv in marks.centres:
            render.draw_crosses(tile, np.asarray(marks.centres[lv])[None], roi, colour=(1.0, 0.25, 0.25), arm=5.0)
        y0, x0 = r * (size + gap), c * (size + gap)
        sheet[y0:y0 + size, x0:x0 + size] = tile
        texts.append(((x0 + 5, y0 + 3), lv, (255, 255, 255)))
    _texts(sheet, texts, font_px)
    return write_rgb(out_path, sheet, quality=quality)


# ---------------------------------------------------------------- SVG plots

def _esc(s) -> str:
    return (str(s).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;"))


def _nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    span = max(hi - lo, 1e-9)
    raw = span / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    return np.arange(np.ceil(lo / step) * step, hi + 1e-9, step)


def level_angles_svg(levels, panels, out_path, *, width_px: int = 520, row_px: float = 16.0) -> Path:
    """Per-level angles as dot plots side by side, one panel per angle, written as SVG.

    Parameters
    ----------
    levels : sequence of str
        Cranial first (top to bottom).
    panels : sequence of dict
        ``{"title": str, "value": (n,), "sd": (n,), "supine": (n,) or None,
        "truth": (n,) or None}``, degrees (NaN where a level has none): the value with
        a ±1.96 SD bar (filled dot), the supine value (open grey ring) and the truth
        (dark cross).
    """
    n = len(levels)
    k = max(1, len(panels))
    top, bottom, left, gap = 30.0, 30.0, 34.0, 12.0
    h = top + bottom + max(n, 1) * row_px
    pw = (width_px - left - gap * (k - 1) - 6) / k
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width_px}" height="{h:.0f}" '
           f'viewBox="0 0 {width_px} {h:.0f}" font-family="DejaVu Sans, sans-serif" font-size="10">',
           '<rect width="100%" height="100%" fill="white"/>']
    ys = {lv: top + (i + 0.5) * row_px for i, lv in enumerate(levels)}
    for lv, y in ys.items():
        out.append(f'<text x="{left - 4}" y="{y + 3.5:.1f}" text-anchor="end">{_esc(lv)}</text>')
    for j, p in enumerate(panels):
        x0 = left + j * (pw + gap)
        v = np.asarray(p["value"], float)
        sd = np.asarray(p.get("sd", np.full(n, np.nan)), float)
        extra = [np.asarray(p[key], float) for key in ("supine", "truth") if p.get(key) is not None]
        allv = np.concatenate([v - 1.96 * np.nan_to_num(sd), v + 1.96 * np.nan_to_num(sd), *extra, [0.0]])
        allv = allv[np.isfinite(allv)]
        lo, hi = (float(allv.min()), float(allv.max())) if len(allv) else (-1.0, 1.0)
        pad = max(0.08 * (hi - lo), 0.5)
        lo, hi = lo - pad, hi + pad
        X = lambda a: x0 + (a - lo) / (hi - lo) * pw  # noqa: E731
        out.append(f'<rect x="{x0:.1f}" y="{top}" width="{pw:.1f}" height="{n * row_px:.1f}" fill="none" '
                   f'stroke="#b8bec8" stroke-width="0.8"/>')
        for t in _nice_ticks(lo, hi, 4):
            xt = X(t)
            out.append(f'<line x1="{xt:.1f}" y1="{top}" x2="{xt:.1f}" y2="{top + n * row_px:.1f}" '
                       f'stroke="{"#7a818c" if abs(t) < 1e-9 else "#e3e6ea"}" stroke-width="0.8"/>')
            out.append(f'<text x="{xt:.1f}" y="{top + n * row_px + 12:.1f}" text-anchor="middle" '
                       f'font-size="9">{t:g}</text>')
        out.append(f'<text x="{x0 + pw / 2:.1f}" y="{top - 10}" text-anchor="middle" font-weight="bold">'
                   f'{_esc(p["title"])}</text>')
        sup = p.get("supine")
        tru = p.get("truth")
        for i, lv in enumerate(levels):
            y = ys[lv]
            if sup is not None and np.isfinite(sup[i]):
                out.append(f'<circle cx="{X(sup[i]):.1f}" cy="{y:.1f}" r="3.2" fill="none" stroke="#8d95a1" '
                           f'stroke-width="1.2"/>')
            if np.isfinite(v[i]):
                if np.isfinite(sd[i]):
                    out.append(f'<line x1="{X(v[i] - 1.96 * sd[i]):.1f}" y1="{y:.1f}" x2="{X(v[i] + 1.96 * sd[i]):.1f}" '
                               f'y2="{y:.1f}" stroke="#1f5fa8" stroke-width="1.6"/>')
                out.append(f'<circle cx="{X(v[i]):.1f}" cy="{y:.1f}" r="2.6" fill="#1f5fa8"/>')
            if tru is not None and np.isfinite(tru[i]):
                xt = X(tru[i])
                out.append(f'<path d="M{xt - 2.5:.1f},{y - 2.5:.1f}L{xt + 2.5:.1f},{y + 2.5:.1f}M{xt - 2.5:.1f},'
                           f'{y + 2.5:.1f}L{xt + 2.5:.1f},{y - 2.5:.1f}" stroke="#222" stroke-width="1"/>')
    legend = ["standing ±1.96 SD (filled)", "supine CT (ring)"]
    if any(p.get("truth") is not None for p in panels):
        legend.append("truth (cross)")
    out.append(f'<text x="{left}" y="{h - 4:.0f}" font-size="9" fill="#4a5160">{_esc(" · ".join(legend))} '
               f'— degrees</text>')
    out.append("</svg>")
    path = Path(out_path)
    path.write_text("\n".join(out), encoding="utf-8")
    return path
