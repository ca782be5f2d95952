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

#: The edge stage (the default image stage; named, so that these tests keep to it).
EDGES = RunOptions(image_method="edges")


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


def _plain_thickness(uv, depth, faces, H, W):
    """The thickness image by testing every pixel centre of each triangle's bounding box
    (what the compiled kernel's row spans must reproduce, value for value)."""
    img = np.zeros((H, W))
    for i0, i1, i2 in faces:
        (ax, ay), (bx, by), (cx, cy) = uv[i0], uv[i1], uv[i2]
        s = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(s) < 1e-12:
            continue
        x0, x1 = max(int(np.ceil(min(ax, bx, cx) - 0.5)), 0), min(int(np.floor(max(ax, bx, cx) - 0.5)), W - 1)
        y0, y1 = max(int(np.ceil(min(ay, by, cy) - 0.5)), 0), min(int(np.floor(max(ay, by, cy) - 0.5)), H - 1)
        if x1 < x0 or y1 < y0:
            continue
        px, py = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
        w0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) / s
        w1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) / s
        w2 = 1.0 - w0 - w1
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        val = np.sign(s) * (w0 * depth[i0] + w1 * depth[i1] + w2 * depth[i2])
        img[y0:y1 + 1, x0:x1 + 1] += np.where(inside, val, 0.0)
    return img


def test_thickness_tests_only_each_rows_span_and_misses_no_pixel():
    # Random triangles, with slivers, edges along rows and vertices on pixel centres:
    # the kernel tests only the span of each row, and must give what testing the whole
    # bounding box gives.
    rng = np.random.default_rng(4)
    uv = rng.uniform(0, 30, (300, 2))
    uv[:40] = np.round(uv[:40]) + 0.5                    # on pixel centres
    uv[40:80, 1] = np.round(uv[40:80, 1]) + 0.5          # on row centres
    faces = rng.integers(0, 300, (400, 3))
    faces[:50, 1] = faces[:50, 0] + 1                    # pairs of the grid-snapped ones
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    faces = faces % 300
    sliver = np.column_stack([uv[:20, 0], uv[:20, 1] + 1e-3 * np.arange(20)])
    uv = np.vstack([uv, sliver + [0.3, 0.0], sliver + [0.0, 7.0]])
    faces = np.vstack([faces, np.column_stack([np.arange(20), 300 + np.arange(20), 320 + np.arange(20)])])
    depth = rng.uniform(-5, 5, len(uv))
    got = K.thickness(np.ascontiguousarray(uv), depth, np.ascontiguousarray(faces, dtype=np.int64), 31, 32)
    want = _plain_thickness(uv, depth, faces, 31, 32)
    assert np.count_nonzero(want) > 500
    assert np.array_equal(got, want)


def _numpy_profile_match(I, M, MO, nwin, nsh, sigma_i, sigma_m):
    """The regression of step 3 written plainly (scipy filters, explicit least squares)."""
    from scipy import ndimage

    I = ndimage.gaussian_filter1d(I, sigma_i, axis=1)
    M = ndimage.gaussian_filter1d(M, sigma_m, axis=1)
    MO = ndimage.gaussian_filter1d(MO, sigma_m, axis=1)
    c = I.shape[1] // 2
    s = np.arange(-nwin, nwin + 1, dtype=float)
    out = []
    for i in range(len(I)):
        y = I[i, c - nwin:c + nwin + 1]
        r2 = []
        for j in range(-nsh, nsh + 1):
            m = M[i, c - nwin - j:c + nwin + 1 - j] + MO[i, c - nwin:c + nwin + 1]
            X = np.column_stack([np.ones_like(s), s, m])
            coef, *_ = np.linalg.lstsq(X, y, rcond=None)
            X0 = X[:, :2]
            res0 = y - X0 @ np.linalg.lstsq(X0, y, rcond=None)[0]
            res = y - X @ coef
            r2.append(1.0 - (res @ res) / (res0 @ res0) if coef[2] > 0 else 0.0)
        out.append(np.array(r2))
    return np.array(out)


def test_compiled_profile_matching_is_the_plain_regression():
    rng = np.random.default_rng(3)
    k, nwin, nsh = 12, 20, 12
    n = 2 * (nwin + nsh) + 1
    s = np.arange(n) - n // 2
    true_shift = rng.uniform(-8, 8, k)
    M = 1.0 / (1.0 + np.exp(-(s[None, :] + 0.0) / 2.0)) * np.ones((k, 1))     # an edge at 0
    MO = rng.normal(0, 0.05, (k, n))
    I = 3.0 + 0.01 * s + 2.0 / (1.0 + np.exp(-(s[None, :] - true_shift[:, None]) / 2.0)) + MO
    I += rng.normal(0, 0.01, (k, n))
    steps, r2, ok = K.profile_match(I, M, MO, nwin, nsh, 3.5, 4.6)
    ref = _numpy_profile_match(I, M, MO, nwin, nsh, 3.5, 4.6)
    np.testing.assert_allclose(r2, ref.max(axis=1), atol=1e-9)
    assert (np.argmax(ref, axis=1) - nsh == np.round(steps)).mean() > 0.9     # parabola stays within ±0.5
    assert ok.all()
    np.testing.assert_allclose(steps, true_shift, atol=0.3)


def test_compiled_profiles_sample_as_scipy_does():
    from scipy import ndimage

    rng = np.random.default_rng(4)
    img = rng.normal(size=(40, 50))
    P = rng.uniform(-3, 53, (30, 2))                 # some beyond the edge: clamped
    N = rng.normal(size=(30, 2))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    scale = rng.uniform(2.0, 6.0, 30)
    s = np.linspace(-1.0, 1.0, 9)
    tang = np.array([-0.5, 0.0, 0.5])
    I = K.line_profiles(img, P, N, scale, s, tang)
    T = np.column_stack([-N[:, 1], N[:, 0]])
    ref = np.zeros_like(I)
    for t in tang:
        X = P[:, None, :] + (s[None, :, None] * N[:, None, :] + t * T[:, None, :]) * scale[:, None, None]
        ref += ndimage.map_coordinates(img, [X[..., 1].ravel(), X[..., 0].ravel()], order=1,
                                       mode="nearest").reshape(I.shape)
    np.testing.assert_allclose(I, ref / len(tang), atol=1e-12)
    # a float32 radiograph (as cases are read) is sampled as its float64 copy, to the bit
    img32 = img.astype(np.float32)
    assert np.array_equal(K.line_profiles(img32, P, N, scale, s, tang),
                          K.line_profiles(img32.astype(np.float64), P, N, scale, s, tang))
    # A raster with a zero border: bilinear with its pixel centres at +0.5, zero beyond.
    R = np.zeros((30, 30))
    R[3:-3, 3:-3] = rng.uniform(size=(24, 24))
    lo, up = np.array([5.0, 7.0]), 1.5
    X = rng.uniform(0.0, 30.0, (6, 8, 2))
    out = np.zeros((6, 8))
    K.raster_sample(R, lo[0], lo[1], up, X, out)
    q = (X - lo) * up - 0.5
    ref = ndimage.map_coordinates(R, [q[..., 1].ravel(), q[..., 0].ravel()], order=1, mode="constant").reshape(6, 8)
    np.testing.assert_allclose(out, ref, atol=1e-12)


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
    refined = run_case(root, options=EDGES).result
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


def test_own_offsets_are_for_eos_references_unless_told():
    from spinereport.refine import _own_offsets

    assert _own_offsets("eos", "eos") and not _own_offsets("eos", "conventional")
    for modality in ("eos", "conventional"):
        assert _own_offsets("always", modality) and _own_offsets(True, modality)
        assert not _own_offsets("never", modality) and not _own_offsets(False, modality)
    with pytest.raises(ValueError, match="image_reference_own_offsets"):
        _own_offsets("sometimes", "eos")


def test_a_reference_vertebra_can_take_its_own_offsets(tmp_path):
    root, truth, _ = write_case(tmp_path / "c", modality="eos", levels=("L3", "L4", "L5"), seed=5,
                                contour_noise_px=1.0, radiographs="projections")
    shared = run_case(root, options=RunOptions(image_method="edges", image_reference_own_offsets="never")).result
    own = run_case(root, options=EDGES).result                      # an EOS case: the default gives them
    for res in (shared, own):
        # the other levels carry the view's offsets, the same in both runs
        assert res.levels["L3"].image_offsets_mm == res.levels["L4"].image_offsets_mm
        assert res.levels["L3"].image_offsets_mm == shared.levels["L3"].image_offsets_mm
    assert shared.levels["L5"].image_offsets_mm == shared.levels["L3"].image_offsets_mm
    for v in ("frontal", "lateral"):
        assert abs(own.levels["L5"].image_offsets_mm[v] - own.levels["L3"].image_offsets_mm[v]) > 1e-6
    r = own.levels["L5"]
    assert r.image_refined and np.linalg.norm(r.pose[:3, 3] - truth["L5"][:3, 3]) < 0.06


def test_noise_radiographs_keep_the_picked_point_fit(tmp_path):
    root, truth, _ = write_case(tmp_path / "c", modality="eos", levels=("L4", "L5"), seed=3)
    out = tmp_path / "out"
    assert run_to_dir(root, out, options=RunOptions(report=False, image_method="edges")) == 0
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
    assert main(["run", str(root), "--out", str(tmp_path / "with"), "--no-report", "--image-method", "edges"]) == 0
    assert main(["run", str(root), "--out", str(tmp_path / "without"), "--no-report", "--no-image-contours"]) == 0
    a = json.loads((tmp_path / "with" / "results.json").read_text())
    b = json.loads((tmp_path / "without" / "results.json").read_text())
    assert all(a["levels"][lv]["image_contours"]["refined"] for lv in truth)
    assert all("image_contours" not in b["levels"][lv] for lv in truth)
    assert a["options"]["image_contours"] is True and b["options"]["image_contours"] is False


def test_the_commands_default_image_method_is_the_run_options():
    import argparse

    from spinereport.batch import add_arguments
    from spinereport.cli import build_parser

    run = build_parser().parse_args(["run", "CASE", "--out", "OUT"])
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    batch = ap.parse_args(["ROOT", "--out", "OUT"])
    assert run.image_method == batch.image_method == RunOptions().image_method == "auto"
    from spinereport.cli import IMAGE_METHOD_CHOICES
    from spinereport.pipeline import IMAGE_METHODS
    assert set(IMAGE_METHOD_CHOICES) == set(IMAGE_METHODS)


def test_a_failing_edge_stage_leaves_the_picked_point_fits(tmp_path, monkeypatch):
    import spinereport.refine as pipeline

    root, truth, _ = write_case(tmp_path / "c", modality="eos", levels=("L4", "L5"), seed=2,
                                contour_noise_px=0.5, radiographs="projections")
    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise MemoryError("no room for the thickness images")

    plain = run_case(root, options=RunOptions(image_contours=False)).result
    monkeypatch.setattr(pipeline, "detect_view", broken)
    res = run_case(root, options=EDGES).result
    assert calls
    for lv in truth:
        r = res.levels[lv]
        assert r.status == "ok" and not r.image_refined
        assert "edge detection failed" in r.image_note and "MemoryError" in r.image_note
        # the quick picked-point fit was finished: as good as the paper's method alone
        assert r.d_mean_mm <= plain.levels[lv].d_mean_mm + 0.005
