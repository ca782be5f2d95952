"""Simple clutter on simulated radiographs, to test image matching against what a chest
radiograph holds besides the vertebrae.

Not the realistic world (that simulates a torso CT): a 2-D overlay of what matters most
to an intensity match, drawn on each view from the operator's body-centre picks:

* **ribs** — per thoracic level, two curved bands of tube-like profile (a cortical wall
  about a cancellous core) from beside the vertebra outward and downward in the frontal
  view, from behind the body forward across it in the lateral view;
* **the diaphragm** — a dome-shaped step (soft tissue below, lung above) across the
  lower thoracic spine, blurred;
* **the heart** — a large soft-edged ellipse beside (frontal) or in front of (lateral)
  the mid-thoracic spine;
* **scatter and exposure** — a broad blurred copy of the radiograph added, and a smooth
  ramp across the image;
* **noise** — Gaussian, on top of the simulator's quantum noise.

The clutter is drawn in line-integral units (``∫ mu dl``) and scaled by ``scale``
(radiograph value per unit of line integral; the simulator's is ``65535 / 12``), so the
ribs are as bright as real ribs beside the simulated vertebrae.

:func:`clutter_case` writes a copy of a case whose radiographs carry the clutter (every
other file linked or copied unchanged).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

__all__ = ["SIM_SCALE", "clutter_image", "clutter_case"]

#: Radiograph value per unit of line integral in the simulator's 16-bit images.
SIM_SCALE = 65535.0 / 12.0
MU_CORTICAL = 0.026      # 1/mm, excess over soft tissue
MU_CANCELLOUS = 0.005


def _tube_profile(rho, outer_mm=4.5, wall_mm=1.0):
    """Line integral across a bone tube at distance ``rho`` (mm) from its axis."""
    inner = outer_mm - wall_mm
    a = 2.0 * np.sqrt(np.maximum(outer_mm ** 2 - rho ** 2, 0.0))
    b = 2.0 * np.sqrt(np.maximum(inner ** 2 - rho ** 2, 0.0))
    return MU_CORTICAL * (a - b) + MU_CANCELLOUS * b


def _band(out, spacing_mm, path_mm, profile, reach_mm=6.0):
    """Add ``profile(distance to the polyline path, mm)`` within ``reach_mm`` of it to
    ``out`` (its distance map drawn by OpenCV over the path's box only)."""
    import cv2

    s_row, s_col = spacing_mm
    H, W = out.shape
    px = np.c_[path_mm[:, 0] / s_col, path_mm[:, 1] / s_row]
    lo = np.floor(px.min(0) - reach_mm / min(spacing_mm)).astype(int)
    hi = np.ceil(px.max(0) + reach_mm / min(spacing_mm)).astype(int)
    c0, r0 = max(lo[0], 0), max(lo[1], 0)
    c1, r1 = min(hi[0], W - 1), min(hi[1], H - 1)
    if c1 <= c0 or r1 <= r0:
        return
    # distances in isotropic units of the finer pixel side
    u = min(spacing_mm)
    fx, fy = s_col / u, s_row / u
    w, h = int((c1 - c0) * fx) + 2, int((r1 - r0) * fy) + 2
    canvas = np.full((h, w), 255, np.uint8)
    pts = np.round(np.c_[(px[:, 0] - c0) * fx, (px[:, 1] - r0) * fy]).astype(np.int32)
    cv2.polylines(canvas, [pts], False, 0, 1)
    dist = cv2.distanceTransform(canvas, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * u
    if (fx, fy) != (1.0, 1.0):
        dist = cv2.resize(dist, (c1 - c0 + 1, r1 - r0 + 1), interpolation=cv2.INTER_LINEAR)
    else:
        dist = dist[:r1 - r0 + 1, :c1 - c0 + 1]
    out[r0:r1 + 1, c0:c1 + 1] += profile(dist)


def clutter_image(image, spacing_mm, centres: dict, view: str, *, rng, strength: float = 1.0,
                  scale: float = SIM_SCALE, noise: float = 0.004) -> np.ndarray:
    """The radiograph ``image (H, W)`` with clutter (see the module docstring), float32.

    ``centres``: level -> body centre picked in this view, pixels ``[column, row]``;
    ``view`` ``"frontal"`` or ``"lateral"``; ``strength`` scales the ribs, diaphragm and
    heart; ``noise`` is the added noise's SD in line-integral units.
    """
    img = np.asarray(image, dtype=np.float64)
    H, W = img.shape
    s_row, s_col = spacing_mm
    L = np.zeros((H, W), np.float32)
    thoracic = sorted((lv for lv in centres if lv.startswith("T")), key=lambda lv: int(lv[1:]))
    pos = {lv: np.array([centres[lv][0] * s_col, centres[lv][1] * s_row]) for lv in centres}
    t = np.linspace(0.0, 1.0, 24)[:, None]
    for lv in thoracic:
        c = pos[lv]
        for side in (-1.0, 1.0):
            jit = rng.normal(0.0, 1.0, 3)
            if view == "frontal":
                start = c + [side * (17.0 + jit[0]), -4.0 + jit[1]]
                path = start + np.hstack([side * (120.0 * t + 10 * jit[2] * t ** 2), 22.0 * t + 70.0 * t ** 2])
            else:
                start = c + [-38.0 + 2 * jit[0], -8.0 + 4.0 * side + jit[1]]
                path = start + np.hstack([175.0 * t - 20.0 * t ** 2, 30.0 * t + (45.0 + 5 * jit[2]) * t ** 2])
            _band(L, spacing_mm, path, lambda d: strength * _tube_profile(d))
    if thoracic:
        # smooth parts on a grid of about 1 mm, then brought to the image's pixels
        k = max(1, int(round(1.0 / min(s_row, s_col))))
        Xs, Ys = np.meshgrid(np.arange(0, W, k) * s_col, np.arange(0, H, k) * s_row)
        from scipy.special import erf

        # the diaphragm's dome at the lowest thoracic picks, soft tissue below it
        low = pos[thoracic[-1]]
        top = low[1] - 25.0 + rng.normal(0.0, 5.0)
        dome = top + (Xs - low[0] - 20.0) ** 2 / 600.0
        S = 0.22 * 0.5 * (1.0 + erf((Ys - dome) / (np.sqrt(2.0) * 2.5)))
        # the heart
        mid = pos[thoracic[len(thoracic) // 2]]
        centre = mid + ([35.0, 30.0] if view == "frontal" else [70.0, 35.0])
        q = np.hypot((Xs - centre[0]) / 60.0, (Ys - centre[1]) / 55.0)
        S += 0.12 * np.clip((1.0 - q) / 0.15, 0.0, 1.0)
        import cv2

        L += strength * cv2.resize(S.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
    out = img + scale * L
    # scatter: a broad blurred copy; exposure: a smooth ramp
    import cv2

    k = max(1, int(5.0 / min(s_row, s_col)))                    # blur a 5 mm-pixel copy
    small = cv2.resize(out.astype(np.float32), (max(1, W // k), max(1, H // k)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigmaX=40.0 / (s_col * W / small.shape[1]),
                             sigmaY=40.0 / (s_row * H / small.shape[0]))
    broad = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    ramp = (np.linspace(-1.0, 1.0, W)[None, :] * 0.6 + np.linspace(-1.0, 1.0, H)[:, None] * 0.3) * scale * 0.05
    out = out + 0.3 * broad + ramp
    out = out + rng.normal(0.0, noise * scale, out.shape)
    return out.astype(np.float32)


def clutter_case(case_dir, out_dir, *, seed: int = 0, strength: float = 1.0, scale: float = SIM_SCALE) -> Path:
    """Copy the case ``case_dir`` to ``out_dir`` with cluttered radiographs (16-bit PNG,
    rescaled to the full range) and every other file the same (hard-linked where the
    file system allows). Returns ``out_dir``."""
    import cv2
    import tomllib

    src, dst = Path(case_dir), Path(out_dir)
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    cfg = tomllib.loads((src / "case.toml").read_text())
    images = {v: cfg["images"][v] for v in ("frontal", "lateral")}
    spacing = tuple(cfg["images"]["pixel_spacing_mm"])
    for p in src.rglob("*"):
        rel = p.relative_to(src)
        if p.is_dir():
            (dst / rel).mkdir(exist_ok=True)
        elif str(rel) not in images.values():
            try:
                os.link(p, dst / rel)
            except OSError:
                shutil.copy2(p, dst / rel)
    points = json.loads((src / "points.json").read_text())
    rng = np.random.default_rng(seed)
    for v, name in images.items():
        img = cv2.imread(str(src / name), cv2.IMREAD_UNCHANGED)
        centres = {lv: e[v]["center"] for lv, e in points.items() if v in e and "center" in e[v]}
        out = clutter_image(img, spacing, centres, v, rng=rng, strength=strength, scale=scale)
        lo, hi = float(out.min()), float(out.max())
        png = np.rint((out - lo) / max(hi - lo, 1e-9) * 65535.0).astype(np.uint16)
        if not cv2.imwrite(str(dst / name), png):
            raise OSError(f"cannot write {dst / name}")
    return dst
