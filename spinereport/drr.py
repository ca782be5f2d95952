"""Digitally reconstructed radiographs of one vertebra through a case's cameras.

A stage's building block, below the intensity refinement (:mod:`spinereport.intensity`):
the predicted radiograph of a single vertebra over a region of interest, and how it
changes with the vertebra's pose.

A vertebra is a :class:`BoneVolume`: its attenuation in excess of the soft tissue it
displaces (1/mm) on a regular grid fixed in its local frame, zero on the grid's border.
It comes from one of two sources:

* **the CT** (:meth:`BoneVolume.from_ct`): the case's CT cropped to the level's label,
  ``mu = mu_water (HU - HU_soft) / 1000`` inside the label (dilated by one voxel) and
  zero outside, ``HU_soft`` the median of the CT about the label;
* **the mesh** (:meth:`BoneVolume.from_mesh`): the model voxelised with exact partial
  volumes (the inside length of ``sub × sub`` vertical lines per voxel), times a nominal
  bone attenuation, so that its line integral is the ray length inside the mesh times
  that attenuation (the thickness that :mod:`spinereport.edges` rasterises), optionally
  denser in a cortical shell.

:func:`render` gives the line integrals over the samples of a :class:`Grid` — a region
of interest at some stride, never the whole radiograph — through the camera's own model
(EOS: each row its own horizontal fan, parallel vertically; pinhole: from the source
through the pixel). Two methods:

* ``"splat"`` (the default, for registration): each voxel is projected by the camera's
  rational form and its mass spread over the grid's cells in proportion to their
  overlap with its projected footprint, times the density of rays across it (the
  pixels per mm² across its ray, from the projection's own derivatives), so that a
  sample holds the line integral of its cell. An axis-aligned lattice's footprints tile
  the detector, so the result has no aliasing at any stride, and its cost is the number
  of bone voxels, not rays × steps. With ``jacobian=True`` it also returns the
  derivatives of every sample with respect to the pose parameters of
  :func:`spinereport.fitting.pose_from_params` at zero (turns about the world axes
  through the vertebra's origin, in degrees, then translations in mm), in the same pass
  (the footprints and the ray density held fixed: along the beam the DRR mostly scales,
  which the similarity ignores).
* ``"rays"`` (the reference): one ray per sample, the volume trilinear every
  ``step_mm`` along it, at positions fixed in the world; its derivatives come from the
  trilinear gradient.

Frames: a pose is local → world (4×4, column vectors, translation in ``M[:3, 3]``);
``BoneVolume.local_from_index`` maps the array index ``(i, j, k)`` (voxel centres at
integers) to local mm. Pixels ``[column, row]``, pixel centres at integers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage

from . import _drr_kernels as K
from .geometry import EOSView, PinholeView

__all__ = ["MU_WATER_PER_MM", "MU_BONE_PER_MM", "Grid", "BoneVolume", "ray_table", "render"]

#: Linear attenuation of water at an effective energy of about 60 keV, 1/mm.
MU_WATER_PER_MM = 0.0206
#: A mesh's nominal bone attenuation over soft tissue, 1/mm (about 700 HU).
MU_BONE_PER_MM = 0.7 * MU_WATER_PER_MM


def ray_table(camera) -> tuple[int, np.ndarray]:
    """``(mode, par)`` of an :class:`~spinereport.geometry.EOSView` (mode 0 frontal, 1
    lateral; ``par`` = centre column, rows, ``s_row``, ``s_col``, SDD, d) or a
    :class:`~spinereport.geometry.PinholeView` (mode 2; ``par`` = ``M⁻¹`` row-major and
    the source), as the compiled ray functions take them. Cached on the camera."""
    cached = getattr(camera, "_ray_table", None)
    if cached is not None:
        return cached
    if isinstance(camera, EOSView):
        par = np.array([camera.center_column, camera.height, camera.spacing_mm[0], camera.spacing_mm[1],
                        camera.source_to_detector_mm, camera.source_to_isocenter_mm] + [0.0] * 6)
        out = (0 if camera.view == "frontal" else 1, par)
    elif isinstance(camera, PinholeView):
        Minv = np.linalg.inv(camera.P[:, :3])
        out = (2, np.r_[Minv.ravel(), camera.center])
    else:
        raise ValueError(f"unsupported camera {type(camera).__name__}; need EOSView or PinholeView")
    try:
        object.__setattr__(camera, "_ray_table", out)
    except (AttributeError, TypeError):
        pass
    return out


@dataclass(frozen=True)
class Grid:
    """Samples of a region of interest: sample ``(i, j)`` is pixel ``[c0 + j step,
    r0 + i step]`` of the radiograph; ``shape = (h, w)``."""

    c0: float
    r0: float
    step: float
    shape: tuple

    @staticmethod
    def around(lo, hi, step: float, image_shape) -> "Grid":
        """The grid of stride ``step`` (pixels) covering the pixel box ``lo..hi``
        (``[column, row]``), clipped to the image."""
        H, W = image_shape
        lo = np.maximum(np.floor(np.asarray(lo, float)), 0.0)
        hi = np.minimum(np.ceil(np.asarray(hi, float)), [W - 1.0, H - 1.0])
        if (hi < lo).any():
            raise ValueError("the region of interest lies outside the image")
        w = int((hi[0] - lo[0]) // step) + 1
        h = int((hi[1] - lo[1]) // step) + 1
        return Grid(float(lo[0]), float(lo[1]), float(step), (h, w))

    def pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """Column and row of every sample, each ``(h, w)``."""
        h, w = self.shape
        return np.meshgrid(self.c0 + self.step * np.arange(w), self.r0 + self.step * np.arange(h))


@dataclass(frozen=True)
class BoneVolume:
    """One vertebra's attenuation excess ``mu (nx, ny, nz)`` float32 (1/mm), zero on
    the border voxels, and ``local_from_index`` (4×4) to the vertebra's local frame.
    ``source`` is ``"ct"`` or ``"mesh"``."""

    mu: np.ndarray
    local_from_index: np.ndarray
    source: str

    @cached_property
    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """The voxels that hold bone: centres ``(n, 3)`` local mm and masses ``(n,)``
        (attenuation × voxel volume), for splatting."""
        idx = np.argwhere(self.mu > 0)
        A = self.local_from_index
        P = np.ascontiguousarray(idx @ A[:3, :3].T + A[:3, 3])
        vol = abs(float(np.linalg.det(A[:3, :3])))
        return P, np.ascontiguousarray(self.mu[tuple(idx.T)].astype(np.float64) * vol)

    @property
    def voxel_mm(self) -> float:
        """The smallest voxel side, mm."""
        return float(np.linalg.norm(self.local_from_index[:3, :3], axis=0).min())

    def downsampled(self, factor=2) -> "BoneVolume":
        """The volume averaged over blocks of ``factor`` voxels along each axis (an int,
        or one per axis), line integrals kept, border zero."""
        f = np.broadcast_to(np.asarray(factor, dtype=np.int64), (3,))
        if (f < 1).any():
            raise ValueError("factor must be at least 1")
        if (f == 1).all():
            return self
        core = self.mu[1:-1, 1:-1, 1:-1]
        n = -(-np.array(core.shape) // f)
        pad = np.zeros(tuple(n * f), np.float32)
        pad[:core.shape[0], :core.shape[1], :core.shape[2]] = core
        small = pad.reshape(n[0], f[0], n[1], f[1], n[2], f[2]).mean(axis=(1, 3, 5))
        out = np.zeros(tuple(n + 2), np.float32)
        out[1:-1, 1:-1, 1:-1] = small
        # new index p covers old core indices f (p - 1) .. f (p - 1) + f - 1, i.e. old
        # index 1 + f (p - 1) + (f - 1) / 2
        S = np.eye(4)
        S[:3, :3] = np.diag(f.astype(float))
        S[:3, 3] = 1.0 - f + (f - 1) / 2.0
        return BoneVolume(out, self.local_from_index @ S, self.source)

    @staticmethod
    def from_mesh(vertices, faces, *, voxel_mm: float = 0.5, sub: int = 3,
                  mu_per_mm: float = MU_BONE_PER_MM, cortex_mm: float = 0.0,
                  cortex_ratio: float = 1.0) -> "BoneVolume":
        """Voxelise a closed mesh given in its local frame (mm): each voxel holds
        ``mu_per_mm`` times the fraction of it inside the mesh (see the module docstring).
        With ``cortex_mm`` > 0, the voxels within about that depth of the surface (the
        solid less its erosion by that many voxels) hold ``cortex_ratio`` times more: a
        cortical shell about cancellous bone."""
        V = np.ascontiguousarray(vertices, dtype=np.float64)
        F = np.ascontiguousarray(faces, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
            raise ValueError("vertices must be (n, 3) and faces (m, 3)")
        if not voxel_mm > 0 or sub < 1:
            raise ValueError("voxel_mm must be positive and sub at least 1")
        lo = V.min(0) - 2.0 * voxel_mm
        n = np.ceil((V.max(0) + 2.0 * voxel_mm - lo) / voxel_mm).astype(np.int64) + 1
        dl = voxel_mm / sub
        # sub-lines at (i - 1/2 + (a + 1/2) / sub) voxels, nudged off the mesh's vertices
        eps = 1e-6 * math.pi
        x0 = lo[0] - 0.5 * voxel_mm + 0.5 * dl + eps
        y0 = lo[1] - 0.5 * voxel_mm + 0.5 * dl + eps * math.e
        NX, NY = int(n[0] * sub), int(n[1] * sub)
        counts = np.zeros((NX, NY), np.int64)
        offsets = np.zeros((NX, NY), np.int64)
        K.column_intervals(V, F, x0, y0, dl, dl, NX, NY, counts, offsets, np.zeros(1), False)
        offsets.ravel()[1:] = np.cumsum(counts.ravel())[:-1]
        zs = np.zeros(max(int(counts.sum()), 1))
        counts[:] = 0
        K.column_intervals(V, F, x0, y0, dl, dl, NX, NY, counts, offsets, zs, True)
        occ = np.zeros(tuple(n), np.float64)
        K.partial_volume(counts, offsets, zs, sub, float(lo[2]), float(voxel_mm), occ)
        A = np.eye(4)
        A[:3, :3] *= voxel_mm
        A[:3, 3] = lo
        mu = occ * mu_per_mm
        if cortex_mm > 0 and cortex_ratio != 1.0:
            solid = occ >= 0.5
            core = ndimage.binary_erosion(solid, structure=np.ones((3, 3, 3), bool),
                                          iterations=max(1, int(round(cortex_mm / voxel_mm))))
            mu = np.where(core, mu, mu * cortex_ratio)
        mu = mu.astype(np.float32)
        mu[[0, -1]] = 0.0
        mu[:, [0, -1]] = 0.0
        mu[:, :, [0, -1]] = 0.0
        return BoneVolume(mu, A, "mesh")

    @staticmethod
    def from_ct(hu, affine, mask, frame, *, margin_vox: int = 2, mu_water: float = MU_WATER_PER_MM,
                soft_hu: float | None = None, voxel_mm: float | None = None) -> "BoneVolume":
        """One level's attenuation excess from its CT and label.

        Parameters
        ----------
        hu : (nx, ny, nz) array
            CT values, HU.
        affine : (4, 4)
            CT index -> model space (RAS mm, the space of the models).
        mask : (nx, ny, nz) bool
            The level's label on the CT grid.
        frame : (4, 4)
            The level's local frame: local -> model space (RAS).
        soft_hu : float, optional
            The soft tissue the bone displaces; default the median CT value in the box
            about the label outside it (dilated by a voxel), clipped to -100..100 HU.
        voxel_mm : float, optional
            Average the CT's voxels in blocks of about this size along each axis (a
            whole number of voxels per axis).
        """
        m = np.asarray(mask, dtype=bool)
        if m.shape != np.shape(hu):
            raise ValueError(f"mask shape {m.shape} differs from the CT's {np.shape(hu)}")
        idx = np.argwhere(m)
        if len(idx) == 0:
            raise ValueError("the label is empty")
        lo = np.maximum(idx.min(0) - margin_vox, 0)
        hi = np.minimum(idx.max(0) + margin_vox + 1, m.shape)
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        sub = np.asarray(hu[sl], dtype=np.float32)
        msk = ndimage.binary_dilation(m[sl], iterations=1)
        if soft_hu is None:
            around = sub[~msk]
            soft_hu = float(np.clip(np.median(around), -100.0, 100.0)) if around.size else 0.0
        mu = np.where(msk, np.maximum(sub - np.float32(soft_hu), 0.0) * np.float32(mu_water / 1000.0), 0.0)
        out = np.zeros(tuple(np.array(mu.shape) + 2), np.float32)
        out[1:-1, 1:-1, 1:-1] = mu
        S = np.eye(4)
        S[:3, 3] = lo - 1.0
        A = np.linalg.inv(np.asarray(frame, float)) @ np.asarray(affine, float) @ S
        vol = BoneVolume(out, A, "ct")
        if voxel_mm:
            spacing = np.linalg.norm(np.asarray(affine, float)[:3, :3], axis=0)
            vol = vol.downsampled(np.maximum(1, np.rint(voxel_mm / spacing)).astype(np.int64))
        return vol


def render(volume: BoneVolume, camera, pose, grid: Grid, *, jacobian: bool = False,
           method: str = "splat", step_mm: float | None = None):
    """The vertebra's line integrals over ``grid`` at ``pose`` (local → world).

    Returns ``(D (h, w), J (6, h, w) or None)``: ``D`` the line integrals
    (dimensionless, ``∫ mu dl``), ``J`` their derivatives with respect to
    ``(rx, ry, rz)`` in degrees and ``(tx, ty, tz)`` in mm of
    :func:`spinereport.fitting.pose_from_params` about ``pose``. ``step_mm`` (default
    half the smallest voxel side) is the sampling step along each ray.
    """
    T = np.asarray(pose, dtype=np.float64)
    h, w = grid.shape
    if method == "splat":
        from .geometry import posed_rational

        A, B = posed_rational(camera, np.eye(4))
        P, m = volume.points
        out = np.zeros((h, w))
        jac = np.zeros((h, w, 6)) if jacobian else np.zeros((1, 1, 6))
        K.splat(P, m, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
                np.ascontiguousarray(volume.local_from_index[:3, :3]), A, B,
                grid.c0, grid.r0, grid.step, h, w, jacobian, out, jac)
        if not jacobian:
            return out, None
        jac = np.ascontiguousarray(jac.transpose(2, 0, 1))
        jac[:3] *= math.pi / 180.0
        return out, jac
    if method != "rays":
        raise ValueError(f"method must be 'splat' or 'rays', got {method!r}")
    mode, par = ray_table(camera)
    W2I = np.linalg.inv(T @ volume.local_from_index)[:3]
    step = 0.5 * volume.voxel_mm if step_mm is None else float(step_mm)
    if not step > 0:
        raise ValueError("step_mm must be positive")
    out = np.zeros((h, w))
    jac = np.zeros((6, h, w)) if jacobian else np.zeros((6, 1, 1))
    K.line_integrals(mode, par, grid.c0, grid.r0, grid.step, h, w, volume.mu, np.ascontiguousarray(W2I),
                     step, jacobian, np.ascontiguousarray(T[:3, 3]), out, jac)
    if not jacobian:
        return out, None
    jac[:3] *= math.pi / 180.0
    return out, jac
