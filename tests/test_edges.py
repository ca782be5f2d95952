"""Image contours (spinereport.edges): thickness images, profile shifts, and the fit they refine."""
import json

import numpy as np
import pytest
import trimesh

from spinereport import _kernels as K
from spinereport.edges import EdgeOptions, contour_points, detect_view, spread_mm, thickness_raster
from spinereport.fitting import _angle_deg
from spinereport.geometry import EOSView
from spinereport.models import VertebraModel
from spinereport.pipeline import RunOptions, run_case, run_to_dir
from spinereport.silhouette import outline_distances
from synthetic import blob_mesh, pose, projection_image, write_case


def test_thickness_of_a_box_is_its_depth():
    # A 10 x 20 x 30 mm box seen along Z by an orthographic "camera": u = x, v = y, depth = z.
    m = trimesh.creation.box(extents=(10.0, 20.0, 30.0))
    V = np.asarray(m.vertices)
    uv = V[:, :2] + [20.0, 20.0]
    t = np.abs(K.thickness(np.ascontiguousarray(uv), np.ascontiguousarray(V[:, 2]),
                           np.asarray(m.faces, dtype=np.int64), 40, 40))
    assert np.allclose(t[11:29, 16:24], 30.0)          # inside: the full depth
    assert t[:9].max() == 0 and t[31:].max() == 0 and t[:, :14].max() == 0 and t[:, 26:].max() == 0
    # A sphere: the chord at the centre is the diameter.
    s = trimesh.creation.icosphere(subdivisions=5, radius=10.0)
    S = np.asarray(s.vertices)
    r = thickness_raster(S[:, :2], S[:, 2], np.asarray(s.faces), up=4.0)
    c = ((np.zeros(2) - r.lo) * r.up).astype(int)
    assert abs(r.image[c[1], c[0]] - 20.0) < 0.05


def _blob_scene(shift_mm=0.0):
    cam = EOSView("frontal", 1300.0, 987.0, 199.5, 400, (0.5, 0.5))
    V, F = blob_mesh()
    model = VertebraModel("L4", V, F)
    T = pose([3.0, -2.0, 4.0], [1.0, 2.0, 100.0])
    rng = np.random.default_rng(0)
    img = projection_image(cam, [(V @ T[:3, :3].T + T[:3, 3], F)], (400, 400), rng)
    moved = T.copy()
    moved[[0, 2], 3] += shift_mm                     # along X and Z
    return cam, model, T, moved, img


def test_shifts_find_the_outline_of_a_moved_model():
    cam, model, T, moved, img = _blob_scene(shift_mm=0.4)
    e = detect_view(img, cam, {"L4": model}, {"L4": moved}, (0.5, 0.5))["L4"]
    assert len(e.P) > 100
    # The image's outline is where the model's was before it moved 0.4 mm along X and Z:
    # on the detector 0.4 mag mm along the columns and 0.4 mm up the rows, so along an
    # outward normal N (pixels [column, row]) it lies -(0.4 mag N_col - 0.4 N_row) away.
    mag = 1300.0 / (987.0 + T[1, 3])
    expected = -(0.4 * mag * e.N[:, 0] - 0.4 * e.N[:, 1])
    assert np.median(np.abs(e.delta - expected)) < 0.03
    assert np.median(np.abs(e.delta)) > 0.05          # it did move
    # The image contour points lie on the true outline, not on the moved one.
    pts = contour_points(e, 0.0, trim_mm=0.8, max_points=10_000)
    A, B = cam.rational()
    uv_true = cam.project(model.vertices @ T[:3, :3].T + T[:3, 3])
    uv_moved = cam.project(model.vertices @ moved[:3, :3].T + moved[:3, 3])
    d_true = outline_distances(uv_true, model.faces, *model.edges, pts, (0.5, 0.5))
    d_moved = outline_distances(uv_moved, model.faces, *model.edges, pts, (0.5, 0.5))
    assert np.median(d_true) < 0.05
    assert np.median(d_moved) > 0.25


def test_noise_shows_no_outline():
    cam, model, T, _, _ = _blob_scene()
    noise = np.random.default_rng(1).uniform(0, 40, (400, 400))
    e = detect_view(noise, cam, {"L4": model}, {"L4": T}, (0.5, 0.5))["L4"]
    o = EdgeOptions()
    assert spread_mm(e.delta, np.median(e.delta)) > o.max_level_spread_mm or np.median(e.r2) < o.min_median_r2


@pytest.mark.parametrize("modality", ["eos", "conventional"])
def test_image_contours_refine_the_fit(tmp_path, modality):
    root, truth, _ = write_case(tmp_path / modality, modality=modality, levels=("L3", "L4", "L5"), seed=5,
                                contour_noise_px=1.0, radiographs="projections")
    plain = run_case(root, options=RunOptions(image_contours=False)).result
    refined = run_case(root).result
    for lv, T in truth.items():
        a, b = plain.levels[lv], refined.levels[lv]
        assert b.image_refined and min(b.image_points.values()) >= 100, (lv, b.image_note)
        ta = np.linalg.norm(a.pose[:3, 3] - T[:3, 3])
        tb = np.linalg.norm(b.pose[:3, 3] - T[:3, 3])
        assert tb < 0.06 and tb < 0.5 * ta, (lv, ta, tb)
        # d_mean_mm stays the paper's D_mean over the picked points at the reported pose
        assert b.d_mean_mm >= b.d_mean_picked_fit_mm - 1e-9
    angles = [(_angle_deg(plain.levels[lv].pose, T), _angle_deg(refined.levels[lv].pose, T)) for lv, T in truth.items()]
    assert sum(b for _, b in angles) < 0.5 * sum(a for a, _ in angles), angles


def test_noise_radiographs_keep_the_picked_point_fit(tmp_path):
    root, truth, _ = write_case(tmp_path / "c", modality="eos", levels=("L4", "L5"), seed=3)
    out = tmp_path / "out"
    assert run_to_dir(root, out, options=RunOptions(report=False)) == 0
    levels = json.loads((out / "results.json").read_text())["levels"]
    for lv, T in truth.items():
        ic = levels[lv]["image_contours"]
        assert ic["refined"] is False and "not used" in ic["note"] and "frontal radiograph" in ic["note"]
        P = np.array(levels[lv]["pose"])
        assert _angle_deg(P, T) < 0.3 and np.linalg.norm(P[:3, 3] - T[:3, 3]) < 0.3


def test_command_line_can_leave_the_radiographs_out(tmp_path):
    from spinereport.cli import main

    root, truth, _ = write_case(tmp_path / "c", modality="eos", levels=("L4", "L5"), seed=2,
                                contour_noise_px=1.0, radiographs="projections")
    assert main(["run", str(root), "--out", str(tmp_path / "with"), "--no-report"]) == 0
    assert main(["run", str(root), "--out", str(tmp_path / "without"), "--no-report", "--no-image-contours"]) == 0
    a = json.loads((tmp_path / "with" / "results.json").read_text())
    b = json.loads((tmp_path / "without" / "results.json").read_text())
    assert all(a["levels"][lv]["image_contours"]["refined"] for lv in truth)
    assert all("image_contours" not in b["levels"][lv] for lv in truth)
    assert a["options"]["image_contours"] is True and b["options"]["image_contours"] is False


def test_a_failing_edge_stage_leaves_the_picked_point_fits(tmp_path, monkeypatch):
    import spinereport.pipeline as pipeline

    root, truth, _ = write_case(tmp_path / "c", modality="eos", levels=("L4", "L5"), seed=2,
                                contour_noise_px=0.5, radiographs="projections")
    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise MemoryError("no room for the thickness images")

    plain = run_case(root, options=RunOptions(image_contours=False)).result
    monkeypatch.setattr(pipeline, "detect_view", broken)
    res = run_case(root).result
    assert calls
    for lv in truth:
        r = res.levels[lv]
        assert r.status == "ok" and not r.image_refined
        assert "edge detection failed" in r.image_note and "MemoryError" in r.image_note
        # the quick picked-point fit was finished: as good as the paper's method alone
        assert r.d_mean_mm <= plain.levels[lv].d_mean_mm + 0.005
