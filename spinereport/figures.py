"""The report's figures: one function per figure, each writing one image file.

House style (nireports): a figure function takes its inputs and an output path, writes
one image, closes its figure, and returns the path. Nothing here reads a case or a
result record wholesale: the caller (:mod:`spinereport.report`) hands each function the
arrays it draws.

Plots use matplotlib's Agg canvas (no display; the pyplot state machine is not used, so
nothing global is left behind). Overlays and the 3D view are rendered with pyrender
(:mod:`spinereport.render`).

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

__all__ = ["ViewMarks", "write_rgb", "overlay_figure", "alignment_figure", "d_mean_figure",
           "error_figure", "spine_3d_figure"]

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
