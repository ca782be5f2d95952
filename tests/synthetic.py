"""Small synthetic cases for the tests, written to the contract.

A "vertebra" here is a closed, asymmetric blob (a deformed icosphere with a body, a
spinous and two transverse bumps) so its pose is observable from its outline. Cases are
tiny (a few hundred pixels a side) so end-to-end tests stay fast.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from spinereport.geometry import EOSView, PinholeView
from spinereport.models import mesh_edges
from spinereport.silhouette import outer_segments


def blob_mesh(scale=1.0, subdivisions=4):
    """Closed asymmetric vertebra-like surface in its local frame (mm, RAS-directed)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    V = np.asarray(m.vertices).copy()
    x, y, z = V.T
    R = np.c_[18 * x, 14 * y, 11 * z]
    # spinous process: posterior (-Y), slightly caudal
    w = np.exp(-((x / 0.25) ** 2 + ((z + 0.2) / 0.35) ** 2)) * (y < 0)
    R[:, 1] -= 22 * w * (-y)
    # transverse processes: lateral, the right one longer (breaks the symmetry)
    for side, length in ((1, 14.0), (-1, 9.0)):
        w = np.exp(-(((y + 0.3) / 0.3) ** 2 + (z / 0.3) ** 2)) * (side * x > 0)
        R[:, 0] += side * length * w * np.abs(x)
    # a cranial notch on the left
    w = np.exp(-(((x + 0.5) / 0.3) ** 2 + ((y - 0.4) / 0.3) ** 2)) * (z > 0)
    R[:, 2] -= 4 * w * z
    return R * scale, np.asarray(m.faces)


def pose(rot_deg, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("XYZ", rot_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def sample_outline(seg, n, rng, noise_px=0.0):
    """``n`` points spread along the outline segments (pixels), with Gaussian noise."""
    L = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    s = (np.arange(n) + rng.uniform(0, 1)) / n * L.sum()
    cum = np.r_[0, np.cumsum(L)]
    k = np.clip(np.searchsorted(cum, s) - 1, 0, len(seg) - 1)
    t = (s - cum[k]) / np.maximum(L[k], 1e-12)
    pts = seg[k, 0] + t[:, None] * (seg[k, 1] - seg[k, 0])
    return pts + rng.normal(0, noise_px, pts.shape)


def conventional_cameras():
    """Two pinhole views of a rotating-table system (world = table frame, mm)."""
    f = 2000.0 / 0.5                 # SDD / pixel size
    K = np.array([[f, 0, 320.0], [0, f, 400.0], [0, 0, 1]])
    cams = {}
    for view, angle in (("frontal", 0.0), ("lateral", -90.0)):
        # table turned by `angle` about Z; the tube 1750 mm in front of the table axis on -Y
        Rt = Rotation.from_euler("z", angle, degrees=True).as_matrix()
        # camera axes: x = +X (columns), y = -Z (rows down), z = +Y (beam)
        Rc = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) @ Rt
        C = Rt.T @ np.array([0.0, -1750.0, 150.0])   # tube position in the turned table frame
        P = K @ np.c_[Rc, -Rc @ C]
        cams[view] = PinholeView(P)
    return cams


def panel_markers():
    """Three panels of 18 balls around the subject, table-frame mm."""
    out = {}
    g = [(a, b) for b in (-100, -60, -20, 20, 60, 100) for a in (-45, 0, 45)]
    for i, (a, b) in enumerate(g):
        out[f"A{i + 1:02d}"] = [a, 160.0, 150 + b]
        out[f"B{i + 1:02d}"] = [170.0, a, 150 + b]
        out[f"C{i + 1:02d}"] = [-170.0, a + 10, 150 + b]
    return out


def projection_image(cam, meshes, shape, rng, *, mu_per_mm=40.0, background=200.0, blur_px=0.6,
                     noise=3.0) -> np.ndarray:
    """A radiograph of posed closed meshes ``[(V_world, F), ...]``: background plus
    ``mu_per_mm`` times each pixel ray's length inside the meshes (bone brighter), blurred
    and noisy, 16-bit. The line integrals are the exact ray lengths of uniform solids."""
    from spinereport import _kernels as K

    H, W = shape
    img = np.zeros((H, W))
    for V, F in meshes:
        uv = cam.project(V)
        t = K.thickness(np.ascontiguousarray(uv + 0.5), np.ascontiguousarray(cam.depth(V), dtype=np.float64),
                        np.ascontiguousarray(F, dtype=np.int64), H, W)
        img += np.abs(t)
    img = background + mu_per_mm * img
    img = cv2.GaussianBlur(img, (0, 0), blur_px) + rng.normal(0.0, noise, img.shape)
    return np.clip(img, 0, 65535).astype(np.uint16)


def write_case(root: Path, *, modality="eos", levels=("L3", "L4"), seed=0, contour_noise_px=0.0,
               n_points=24, truth_poses=None, space="RAS", with_detections=True, radiographs="noise"):
    """Write a small synthetic case; returns (root, truth poses by level).

    ``radiographs``: ``"noise"`` (uniform noise: no outline to see) or ``"projections"``
    (:func:`projection_image` of the blobs at their true poses)."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    (root / "models").mkdir(parents=True)
    spacing = (0.5, 0.5)
    if modality == "eos":
        H, W = 640, 400
        cams = {v: EOSView(v, 1300.0, 987.0, (W - 1) / 2, H, spacing) for v in ("frontal", "lateral")}
        base_z = 160.0
    else:
        H, W = 800, 640
        cams = conventional_cameras()
        base_z = 150.0
    truth, frames, points, posed = {}, {}, {}, []
    for i, lv in enumerate(levels):
        V, F = blob_mesh(scale=1.0 + 0.05 * i)
        # frame in CT space: an arbitrary offset; the model file holds CT coordinates
        frame = pose([0, 0, 0], [5.0 * i, -3.0, 200.0 - 45.0 * i])
        Vct = V + frame[:3, 3]
        if space == "LPS":
            Vct = Vct * [-1, -1, 1]
            frames[lv] = (np.diag([-1.0, -1, 1, 1]) @ frame).tolist()
        else:
            frames[lv] = frame.tolist()
        trimesh.Trimesh(Vct, F).export(root / "models" / f"{lv}.stl")
        T = truth_poses[lv] if truth_poses else pose(rng.uniform(-6, 6, 3),
                                                    [rng.uniform(-8, 8), rng.uniform(-8, 8), base_z - 45.0 * i])
        truth[lv] = T
        E, EF = mesh_edges(F)
        Vw = V @ T[:3, :3].T + T[:3, 3]
        posed.append((Vw, F))
        points[lv] = {}
        for view, cam in cams.items():
            seg = outer_segments(cam.project(Vw), F, E, EF, up=8)
            c = cam.project(T[:3, 3][None])[0] + rng.normal(0, 2.0, 2)
            points[lv][view] = {"center": c.tolist(),
                                "contour": sample_outline(seg, n_points, rng, contour_noise_px).tolist()}
    if radiographs == "projections":
        for view, cam in cams.items():
            cv2.imwrite(str(root / f"{view}.png"), projection_image(cam, posed, (H, W), rng))
    elif radiographs == "noise":
        img = (rng.uniform(0, 40, (H, W))).astype(np.uint8)
        cv2.imwrite(str(root / "frontal.png"), img)
        cv2.imwrite(str(root / "lateral.png"), img)
    else:
        raise ValueError(f"radiographs must be 'noise' or 'projections', got {radiographs!r}")
    toml = [f'name = "{root.name}"', f'modality = "{modality}"', "", "[images]",
            'frontal = "frontal.png"', 'lateral = "lateral.png"',
            f"pixel_spacing_mm = [{spacing[0]}, {spacing[1]}]", "", "[models]", f'space = "{space}"', ""]
    if modality == "eos":
        toml += ["[eos]", "source_to_detector_mm = 1300.0", "source_to_isocenter_mm = 987.0", ""]
    else:
        toml += ["[conventional]", 'calibration = "calibration.json"', ""]
        markers = panel_markers()
        cal = {"markers": markers}
        if with_detections:
            for view, cam in cams.items():
                ids = sorted(markers)
                uv = cam.project(np.array([markers[k] for k in ids]))
                cal[view] = {k: p.tolist() for k, p in zip(ids, uv)}
        (root / "calibration.json").write_text(json.dumps(cal))
    toml += ["[validation]", 'truth = "truth.json"']
    (root / "case.toml").write_text("\n".join(toml) + "\n")
    (root / "frames.json").write_text(json.dumps(frames))
    (root / "points.json").write_text(json.dumps(points))
    (root / "truth.json").write_text(json.dumps({k: v.tolist() for k, v in truth.items()}))
    return root, truth, cams
