"""Off-screen rendering of fitted models over the radiographs (pyrender under OSMesa).

Neither camera of a case is assumed to be a pinhole: EOS is parallel vertically and
fan-shaped horizontally. So the models are not rendered through a 3D camera. Each
vertex is projected with the case's own camera (``camera.project``), and the projected
mesh is rendered in *pixel space* with an orthographic camera laid over the image:

* ``x = column``, ``y = -row`` (rows grow downward in the image, ``y`` upward in GL),
* ``z = -depth * depth_scale`` (``camera.depth`` grows away from the source, so the
  surface nearest the source is nearest the GL camera, which looks down ``-z``),

with normals recomputed from that projected mesh for the shading. Whatever the camera
model, a vertex lands on the pixel where the camera puts it, so the rendered shadow is
the union of the projected triangles (tested against a direct rasterisation).

Pixel conventions (``CASE_FORMAT.md``): ``[column, row]``, pixel centres at integers,
so image pixel ``(c, r)`` covers ``[c - 0.5, c + 0.5] × [r - 0.5, r + 0.5]``. A region
of interest (:class:`ROI`) is given by its *edges* in those coordinates and is rendered
to an output raster of ``(height, width)`` pixels; output pixel ``(j, i)`` has its
centre at column ``c0 + (j + 0.5) * (c1 - c0) / width``.

Pitfalls handled here: under OSMesa pyrender returns RGB without alpha (the mask is
``depth > 0``); its depth is linearised with the perspective formula even for an
orthographic camera (so only ``depth > 0`` is used, never its value); the returned
arrays may be read-only (copied with ``np.ascontiguousarray``); OSMesa cannot resize a
context and a scene's meshes stay bound to the context that drew them, so one
:class:`pyrender.OffscreenRenderer` is kept at a time and replaced when the size changes.
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from dataclasses import dataclass  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["ROI", "PixelMesh", "PixelRenderer", "window_level", "to_uint8", "grey_view",
           "composite", "draw_segments", "draw_points", "draw_crosses", "render_world",
           "level_colour", "project_mesh"]

#: Colours (RGB 0..1) cycled over the levels, cranial first (tab10 without grey).
_PALETTE = np.array([
    [0.122, 0.467, 0.706], [1.000, 0.498, 0.055], [0.173, 0.627, 0.173],
    [0.839, 0.153, 0.157], [0.580, 0.404, 0.741], [0.549, 0.337, 0.294],
    [0.890, 0.467, 0.761], [0.737, 0.741, 0.133], [0.090, 0.745, 0.812]])


def level_colour(index: int) -> tuple[float, float, float]:
    """Display colour (RGB, 0..1) of the ``index``-th level of a case."""
    return tuple(float(c) for c in _PALETTE[index % len(_PALETTE)])


# ---------------------------------------------------------------- regions of interest

@dataclass(frozen=True)
class ROI:
    """A rectangle of an image, by its edges in pixel coordinates ``[column, row]``.

    ``c0 < c1`` and ``r0 < r1``; pixel centres are at integers, so the whole of a
    ``W × H`` image is ``ROI(-0.5, -0.5, W - 0.5, H - 0.5)``.
    """

    c0: float
    r0: float
    c1: float
    r1: float

    def __post_init__(self):
        if not (self.c1 > self.c0 and self.r1 > self.r0):
            raise ValueError(f"ROI must have c1 > c0 and r1 > r0, got {self}")

    @classmethod
    def whole(cls, shape) -> "ROI":
        """The whole image of ``shape`` ``(H, W)``."""
        H, W = shape[:2]
        return cls(-0.5, -0.5, W - 0.5, H - 0.5)

    @classmethod
    def around(cls, points, *, pad: float = 0.15, min_pad_px: float = 8.0,
               aspect: float | None = None) -> "ROI":
        """The box around ``points`` ``(n, 2)`` ``[column, row]``, padded by ``pad`` of
        its size (at least ``min_pad_px``), widened to ``aspect`` = width / height if
        given."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        p = p[np.isfinite(p).all(axis=1)]
        if len(p) == 0:
            raise ValueError("no finite points to frame")
        lo, hi = p.min(axis=0), p.max(axis=0)
        size = np.maximum(hi - lo, 1.0)
        m = np.maximum(pad * size, min_pad_px)
        lo, hi = lo - m, hi + m
        if aspect is not None:
            c, s = (lo + hi) / 2, hi - lo
            if s[0] / s[1] < aspect:
                s[0] = s[1] * aspect
            else:
                s[1] = s[0] / aspect
            lo, hi = c - s / 2, c + s / 2
        return cls(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    @property
    def width(self) -> float:
        return self.c1 - self.c0

    @property
    def height(self) -> float:
        return self.r1 - self.r0

    def size_for(self, max_side: int, *, spacing_mm=(1.0, 1.0)) -> tuple[int, int]:
        """Output ``(width, height)`` in pixels with the longer side ``max_side``, and
        square output pixels at the detector for image pixels of ``spacing_mm``
        ``(s_row, s_col)``."""
        w, h = self.width * spacing_mm[1], self.height * spacing_mm[0]
        s = max_side / max(w, h)
        return max(1, int(round(w * s))), max(1, int(round(h * s)))

    def to_output(self, points, size) -> np.ndarray:
        """Image pixels ``(..., 2)`` → output raster coordinates (centres at integers)."""
        w, h = size
        p = np.asarray(points, dtype=np.float64)
        return np.stack([(p[..., 0] - self.c0) * (w / self.width) - 0.5,
                         (p[..., 1] - self.r0) * (h / self.height) - 0.5], axis=-1)

    def intersects(self, points) -> bool:
        """Whether the bounding box of ``points`` ``(n, 2)`` overlaps this ROI."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        lo, hi = p.min(axis=0), p.max(axis=0)
        return bool(hi[0] >= self.c0 and lo[0] <= self.c1 and hi[1] >= self.r0 and lo[1] <= self.r1)


# ---------------------------------------------------------------- radiographs

def window_level(image, *, low_pct: float = 0.5, high_pct: float = 99.5,
                 max_samples: int = 1_000_000) -> tuple[float, float]:
    """Display window ``(low, high)`` of a radiograph from its percentiles.

    Parameters
    ----------
    image : (H, W) array
        Raw values, bone brighter.
    low_pct, high_pct : float
        Percentiles (0..100) mapped to black and white.
    max_samples : int
        Large images are subsampled on a regular grid to at most about this many pixels.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {img.shape}")
    if not 0 <= low_pct < high_pct <= 100:
        raise ValueError(f"need 0 <= low_pct < high_pct <= 100, got {low_pct}, {high_pct}")
    step = max(1, int(np.ceil(np.sqrt(img.size / max_samples))))
    lo, hi = np.percentile(img[::step, ::step], [low_pct, high_pct])
    if not hi > lo:
        hi = lo + 1.0
    return float(lo), float(hi)


def to_uint8(image, window: tuple[float, float]) -> np.ndarray:
    """Map ``image`` through ``window`` ``(low, high)`` to uint8 (clipped)."""
    lo, hi = window
    out = (np.asarray(image, dtype=np.float32) - lo) * (255.0 / (hi - lo))
    return np.clip(out, 0, 255).astype(np.uint8)


def grey_view(image, roi: ROI, size, *, window: tuple[float, float]) -> np.ndarray:
    """The part ``roi`` of a radiograph resampled to ``size`` ``(width, height)``.

    Returns ``(height, width)`` uint8, windowed; outside the image is black.
    """
    w, h = size
    sx, sy = roi.width / w, roi.height / h
    img = np.asarray(image)
    # Only the part of the image under the ROI (and a margin) is resampled.
    H, W = img.shape
    c_lo = int(np.clip(np.floor(roi.c0) - 4, 0, W - 1))
    c_hi = int(np.clip(np.ceil(roi.c1) + 5, c_lo + 1, W))
    r_lo = int(np.clip(np.floor(roi.r0) - 4, 0, H - 1))
    r_hi = int(np.clip(np.ceil(roi.r1) + 5, r_lo + 1, H))
    img = img[r_lo:r_hi, c_lo:c_hi].astype(np.float32)
    # output pixel centre j -> sub-image column c0 - c_lo + (j + 0.5) * sx
    M = np.array([[sx, 0.0, roi.c0 - c_lo + 0.5 * sx], [0.0, sy, roi.r0 - r_lo + 0.5 * sy]])
    if sx > 1.5 or sy > 1.5:
        # Downscaling: box-average by whole factors first so that the warp does not alias.
        # Small pixel k averages pixels k f .. k f + f - 1: its centre is at k f + (f - 1) / 2.
        fx, fy = max(1, int(sx)), max(1, int(sy))
        hh, ww = max(1, img.shape[0] // fy), max(1, img.shape[1] // fx)
        img = cv2.resize(img[:hh * fy, :ww * fx], (ww, hh), interpolation=cv2.INTER_AREA)
        A = np.array([[1.0 / fx, 0.0, -(fx - 1) / (2.0 * fx)],
                      [0.0, 1.0 / fy, -(fy - 1) / (2.0 * fy)]])
        M = A @ np.vstack([M, [0, 0, 1]])
    out = cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=float(window[0]))
    return to_uint8(out, window)


# ---------------------------------------------------------------- meshes in pixel space

@dataclass(frozen=True)
class PixelMesh:
    """A mesh projected into one view.

    Attributes
    ----------
    uv : (n, 2) float64
        Vertex pixels ``[column, row]`` (``camera.project``).
    depth : (n,) float64
        ``camera.depth`` of the vertices, mm (larger is farther from the source).
    faces : (m, 3) int64
    colour : (3,) float
        RGB 0..1.
    name : str
    """

    uv: np.ndarray
    depth: np.ndarray
    faces: np.ndarray
    colour: tuple
    name: str = ""


def project_mesh(vertices_world, faces, camera, *, colour=(0.9, 0.8, 0.3), name="") -> PixelMesh:
    """Project world vertices ``(n, 3)`` mm with ``camera`` into a :class:`PixelMesh`."""
    V = np.asarray(vertices_world, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices must be (n, 3), got shape {V.shape}")
    return PixelMesh(np.asarray(camera.project(V), dtype=np.float64),
                     np.asarray(camera.depth(V), dtype=np.float64),
                     np.asarray(faces, dtype=np.int64), tuple(colour), name)


def _material(colour):
    import pyrender

    return pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[*colour, 1.0], metallicFactor=0.0, roughnessFactor=0.7, doubleSided=True)


def _gl_mesh(vertices, faces, colour):
    """A pyrender mesh with outward smooth normals from the given vertices."""
    import pyrender
    import trimesh

    F = np.asarray(faces, dtype=np.int64)
    V = np.asarray(vertices, dtype=np.float64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    signed_volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum()
    if signed_volume < 0:      # the pixel-space map is a reflection for this view
        F = F[:, ::-1]
    tm = trimesh.Trimesh(V, F, process=False)
    return pyrender.Mesh.from_trimesh(tm, material=_material(colour), smooth=True)


def _pixel_camera(*, znear, zfar):
    """An orthographic camera whose ``xmag`` and ``ymag`` are both kept.

    pyrender's :class:`~pyrender.OrthographicCamera` replaces ``xmag`` by
    ``ymag * width / height`` of the viewport, which is wrong whenever the output pixels
    are not square in image pixels (non-square detector pixels, or any ROI whose aspect
    differs from the output's).
    """
    import pyrender

    class PixelCamera(pyrender.OrthographicCamera):
        def get_projection_matrix(self, width=None, height=None):
            return super().get_projection_matrix()

    return PixelCamera(xmag=1.0, ymag=1.0, znear=znear, zfar=zfar)


class PixelRenderer:
    """Renders :class:`PixelMesh` objects of one view, for any region of that view.

    The scene is built once; each :meth:`render` only moves the orthographic camera.
    Use as a context manager, or call :meth:`close`, to free the OSMesa contexts.

    Parameters
    ----------
    meshes : sequence of PixelMesh
    depth_scale : float
        Units of GL ``z`` per mm of depth; about 1 / pixel spacing keeps the shading of
        the projected shapes natural.
    """

    def __init__(self, meshes, *, depth_scale: float = 1.0):
        import pyrender

        self._scene = pyrender.Scene(ambient_light=[0.35, 0.35, 0.35], bg_color=[0, 0, 0, 0])
        self._nodes = []
        zs = [0.0]
        for m in meshes:
            V = np.column_stack([m.uv[:, 0], -m.uv[:, 1], -m.depth * depth_scale])
            self._nodes.append(self._scene.add(_gl_mesh(V, m.faces, m.colour), name=m.name))
            zs += [V[:, 2].min(), V[:, 2].max()]
        self._zmin, self._zmax = float(min(zs)), float(max(zs))
        self._cam = _pixel_camera(znear=1.0, zfar=self._zmax - self._zmin + 2.0)
        self._cam_node = self._scene.add(self._cam, pose=np.eye(4))
        light = pyrender.DirectionalLight(color=[1.0, 1.0, 1.0], intensity=2.6)
        self._light_node = self._scene.add(light, pose=np.eye(4))
        self._renderers = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        for r in self._renderers.values():
            _free(r)
        self._renderers.clear()

    def _renderer(self, size):
        import pyrender

        # One context at a time: the scene's meshes are bound to the context that drew
        # them, and an OSMesa context has a fixed size. Render same-sized images together.
        if size not in self._renderers:
            self.close()
            self._renderers[size] = pyrender.OffscreenRenderer(*size)
        return self._renderers[size]

    def render(self, roi: ROI, size, *, only=None) -> tuple[np.ndarray, np.ndarray]:
        """Shaded models over ``roi`` at ``size`` ``(width, height)``.

        ``only``, a collection of mesh names, restricts the picture to those meshes.

        Returns
        -------
        rgb : (height, width, 3) uint8
            Shaded colour (black where no model).
        mask : (height, width) bool
            Where a model covers the pixel centre.
        """
        w, h = int(size[0]), int(size[1])
        pose = np.eye(4)
        pose[:3, 3] = [(roi.c0 + roi.c1) / 2, -(roi.r0 + roi.r1) / 2, self._zmax + 1.0]
        self._cam.xmag, self._cam.ymag = roi.width / 2, roi.height / 2
        self._scene.set_pose(self._cam_node, pose)
        self._scene.set_pose(self._light_node, pose)
        shown = [n for n in self._nodes if only is None or n.name in only]
        for n in self._nodes:
            n.mesh.is_visible = n in shown
        if not shown:
            return np.zeros((h, w, 3), np.uint8), np.zeros((h, w), bool)
        colour, depth = self._renderer((w, h)).render(self._scene)
        rgb = np.ascontiguousarray(colour[..., :3], dtype=np.uint8)
        mask = np.ascontiguousarray(depth > 0)
        return rgb, mask


def _free(renderer):
    """Free an OffscreenRenderer's GL resources as its ``delete()`` does, without the
    ``gc.collect()`` that ends it (60-80 ms a call with the heap of a report: a report
    makes a context per view and image size). pyrender is pinned, so are its attributes."""
    if renderer._platform is None:
        return
    renderer._platform.make_current()
    renderer._renderer.delete()
    renderer._platform.delete_context()
    renderer._renderer = None
    renderer._platform = None


# ---------------------------------------------------------------- compositing and marks

def composite(grey, rgb, mask, *, alpha: float = 0.45) -> np.ndarray:
    """Blend shaded models over a windowed radiograph.

    Parameters
    ----------
    grey : (h, w) uint8
    rgb : (h, w, 3) uint8
    mask : (h, w) bool
    alpha : float
        Opacity of the models (0..1).

    Returns
    -------
    (h, w, 3) uint8
    """
    if not 0 <= alpha <= 1:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    base = np.repeat(np.asarray(grey, np.uint8)[..., None], 3, axis=2).astype(np.float32)
    a = (alpha * np.asarray(mask, np.float32))[..., None]
    out = base * (1 - a) + np.asarray(rgb, np.float32) * a
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


_SHIFT = 4


def _fixed(p):
    return np.round(np.asarray(p, np.float64) * (1 << _SHIFT)).astype(np.int32)


def _rgb255(colour):
    return tuple(int(round(255 * c)) for c in colour)  # images here are RGB: keep order


def draw_segments(img, segments, roi: ROI, *, colour=(1.0, 1.0, 0.0), thickness: int = 1):
    """Draw segments ``(k, 2, 2)`` (image pixels) on ``img`` ``(h, w, 3)`` in place."""
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if len(seg) == 0:
        return img
    h, w = img.shape[:2]
    q = _fixed(roi.to_output(seg, (w, h)))
    cv2.polylines(img, list(q), False, _rgb255(colour), thickness, cv2.LINE_AA, _SHIFT)
    return img


def draw_points(img, points, roi: ROI, *, colour=(0.0, 1.0, 1.0), radius: float = 2.5):
    """Draw filled dots at ``points`` ``(n, 2)`` (image pixels) on ``img`` in place."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    h, w = img.shape[:2]
    r = int(round(radius * (1 << _SHIFT)))
    for q in _fixed(roi.to_output(p, (w, h))):
        cv2.circle(img, (int(q[0]), int(q[1])), r, (0, 0, 0), -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, (int(q[0]), int(q[1])), max(1, int(r * 0.65)), _rgb255(colour), -1,
                   cv2.LINE_AA, _SHIFT)
    return img


def draw_crosses(img, points, roi: ROI, *, colour=(1.0, 0.2, 0.2), arm: float = 6.0):
    """Draw ``+`` marks at ``points`` ``(n, 2)`` (image pixels) on ``img`` in place."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    h, w = img.shape[:2]
    for q in roi.to_output(p, (w, h)):
        for d in ((arm, 0), (0, arm)):
            a, b = _fixed(q - d), _fixed(q + d)
            cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), _rgb255(colour), 2,
                     cv2.LINE_AA, _SHIFT)
    return img


# ---------------------------------------------------------------- 3D view

def render_world(meshes, *, size=(640, 800), views=("anterior",), fov_deg: float = 25.0,
                 background=(1.0, 1.0, 1.0)) -> list:
    """Perspective pictures of world-frame meshes (RAS-like world axes, +Z up).

    Parameters
    ----------
    meshes : sequence of (vertices (n, 3) mm, faces (m, 3), colour (3,) 0..1)
    size : (width, height) pixels of each picture
    views : sequence of {"anterior", "right", "oblique"}
        Where the eye is: in front (+Y), to the patient's right (+X), or in between.
    fov_deg : float
        Vertical field of view.

    Returns
    -------
    list of (height, width, 3) uint8, one per view
    """
    import pyrender

    dirs = {"anterior": np.array([0.0, 1.0, 0.0]), "right": np.array([1.0, 0.0, 0.0]),
            "oblique": np.array([0.7071, 0.7071, 0.0])}
    for view in views:
        if view not in dirs:
            raise ValueError(f"view must be one of {sorted(dirs)}, got {view!r}")
    if not meshes:
        raise ValueError("no meshes to render")
    scene = pyrender.Scene(ambient_light=[0.3, 0.3, 0.3], bg_color=[*background, 1.0])
    allv = []
    for V, F, colour in meshes:
        V = np.asarray(V, np.float64)
        scene.add(_gl_mesh(V, F, colour))
        allv.append(V)
    allv = np.concatenate(allv)
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    centre = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo) / 2
    w, h = int(size[0]), int(size[1])
    t = np.tan(np.radians(fov_deg) / 2)
    cam = pyrender.PerspectiveCamera(yfov=np.radians(fov_deg), aspectRatio=w / h)
    cam_node = scene.add(cam, pose=np.eye(4))
    light_node = scene.add(pyrender.DirectionalLight(intensity=3.0), pose=np.eye(4))
    r = pyrender.OffscreenRenderer(w, h)
    out = []
    try:
        for view in views:
            d = dirs[view]
            up = np.array([0.0, 0.0, 1.0])
            right = np.cross(up, d)          # camera +x
            ext_v = (hi - lo)[2] / 2
            ext_h = np.abs(right * (hi - lo)).sum() / 2
            dist = max(ext_v / t, ext_h / (t * w / h)) * 1.1 + radius
            pose = np.eye(4)
            pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, up, d
            pose[:3, 3] = centre + d * dist
            cam.znear, cam.zfar = max(1.0, dist - 2 * radius), dist + 2 * radius
            scene.set_pose(cam_node, pose)
            scene.set_pose(light_node, pose)
            colour, _ = r.render(scene)
            out.append(np.ascontiguousarray(colour[..., :3], dtype=np.uint8))
    finally:
        _free(r)
    return out
