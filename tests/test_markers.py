"""Tests of spinereport.markers: finding and identifying the marker balls.

Synthetic radiographs are rendered here from a known pinhole camera (the ball image is
the line-integral thickness through the sphere, supersampled and blurred, so its
centroid is the projection of the ball's centre to well under 0.05 px); a simulated
lumbar case checks the detector against the detections its simulator wrote.
"""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from spinereport.calibration import build_cameras
from spinereport.case import read_case, read_image
from spinereport.geometry import PinholeView, dlt
from spinereport.markers import MarkerError, detect_blobs, find_markers

SPACING = (0.5, 0.5)
SHAPE = (800, 800)


# ---------------------------------------------------------------- synthetic data

def panel_layout(rng, *, jitter_mm=3.0):
    """Three panels of 18 balls (3 × 6 grids) in the planes y = 120, x = +120, x = -120.

    The grid's columns are staggered in height (0, 12, 24 mm) so the balls of a panel
    seen edge-on do not overlap; in-plane jitter makes the layout free of mirror
    symmetry.
    """
    markers = {}
    zs = np.linspace(-90.0, 90.0, 6)
    across = (-35.0, 0.0, 35.0)
    for name, plane in (("A", "y"), ("B", "x+"), ("C", "x-")):
        k = 1
        for z in zs:
            for stagger, a in zip((0.0, 12.0, 24.0), across):
                da, dz = rng.uniform(-jitter_mm, jitter_mm, 2)
                dz += stagger
                if plane == "y":
                    p = (a + da, 120.0, z + dz)
                else:
                    p = ((120.0 if plane == "x+" else -120.0), a + da, z + dz)
                markers[f"{name}{k:02d}"] = np.array(p)
                k += 1
    return markers


def random_camera(view, rng, *, mirror=False, shape=SHAPE, spacing=SPACING):
    """A plausible rotating-table view: unknown distances, small tilts, offset centre.

    Returns ``(PinholeView, source_to_detector_mm, table_axis_to_detector_mm)``.
    """
    sdd = rng.uniform(1600.0, 2400.0)
    t2d = rng.uniform(150.0, 400.0)
    beam = np.array([0.0, 1.0, 0.0]) if view == "frontal" else np.array([-1.0, 0.0, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.vstack([np.cross(down, beam), down, beam])
    # table angle error (about Z), detector pitch, yaw and roll: a few degrees
    ang = np.deg2rad(rng.uniform(-2.0, 2.0, 4))
    Rz = cv2.Rodrigues(np.array([0.0, 0.0, ang[0]]))[0]
    Rc = cv2.Rodrigues(np.array([ang[1], ang[2], ang[3]]))[0]
    R = Rc @ R @ Rz.T
    C = -(sdd - t2d) * R[2] + np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-30, 30)])
    h, w = shape
    K = np.array([[(-1.0 if mirror else 1.0) * sdd / spacing[1], 0.0, (w - 1) / 2 + rng.uniform(-30, 30)],
                  [0.0, sdd / spacing[0], (h - 1) / 2 + rng.uniform(-30, 30)],
                  [0.0, 0.0, 1.0]])
    P = K @ np.c_[R, -R @ C]
    return PinholeView(P / np.linalg.norm(P[2, :3])), sdd, t2d


def background(rng, *, shape=SHAPE, spine=True, noise=0.01):
    """Soft tissue with blurred edges, a vertical gradient, a fake spine and noise."""
    h, w = shape
    img = np.zeros(shape, np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    body = ((xx > 0.22 * w) & (xx < 0.78 * w) & (yy > 0.2 * h) & (yy < 0.8 * h)).astype(np.float32)
    img += 0.3 * cv2.GaussianBlur(body, (0, 0), 4.0) * (1.0 + 0.3 * yy / h)
    if spine:
        bone = np.zeros(shape, np.float32)
        for k in range(5):
            r0 = int(0.25 * h + k * 0.11 * h)
            cv2.rectangle(bone, (int(0.42 * w), r0), (int(0.56 * w), r0 + int(0.08 * h)), 0.25, -1)
            cv2.ellipse(bone, (int(0.49 * w), r0 + int(0.04 * h)), (6, 18), 0.0, 0, 360, 0.2, -1)
            cv2.circle(bone, (int(0.44 * w), r0 + int(0.02 * h)), 9, 0.1, -1)
        img += cv2.GaussianBlur(bone, (0, 0), 2.0)
    img += rng.normal(0.0, noise, shape).astype(np.float32)
    return img


def render_balls(camera, centres, *, radius_mm=1.5, shape=SHAPE, per_mm=0.12, blur_px=0.7, ss=4):
    """Line-integral thickness (mm) × ``per_mm`` through each sphere, per pixel.

    Each pixel is the mean over ``ss × ss`` rays through its area; ``blur_px`` is the
    detector blur. ``centres`` is ``(n, 3)`` world mm.
    """
    h, w = shape
    layer = np.zeros(shape, np.float64)
    M_inv = np.linalg.inv(camera.P[:, :3])
    src = camera.center
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    for S in np.atleast_2d(centres):
        uv = camera.project(S)[0]
        ext = camera.project(S + radius_mm * np.eye(3)) - uv
        half = int(np.ceil(1.3 * np.abs(ext).max())) + 2
        c0, r0 = int(round(uv[0])), int(round(uv[1]))
        cs = np.arange(c0 - half, c0 + half + 1)
        rs = np.arange(r0 - half, r0 + half + 1)
        if cs[0] < 0 or rs[0] < 0 or cs[-1] >= w or rs[-1] >= h:
            continue
        cc = (cs[None, :, None, None] + offs[None, None, None, :]).repeat(len(rs), 0).repeat(ss, 2)
        rr = (rs[:, None, None, None] + offs[None, None, :, None]).repeat(len(cs), 1).repeat(ss, 3)
        pix = np.stack([cc, rr, np.ones_like(cc)], axis=-1)
        d = pix @ M_inv.T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        v = S - src
        t = d @ v
        perp2 = v @ v - t ** 2
        chord = 2.0 * np.sqrt(np.clip(radius_mm ** 2 - perp2, 0.0, None))
        layer[rs[0]:rs[-1] + 1, cs[0]:cs[-1] + 1] += per_mm * chord.mean(axis=(2, 3))
    return cv2.GaussianBlur(layer.astype(np.float32), (0, 0), blur_px)


def synthetic_view(view, seed, *, mirror=False, hidden=3, extra=3):
    """A radiograph with markers, some hidden, a few look-alike extra balls.

    Returns ``(image, markers, truth px of the rendered balls, camera, hints)``.
    """
    rng = np.random.default_rng(seed)
    markers = panel_layout(rng)
    cam, sdd, t2d = random_camera(view, rng, mirror=mirror)
    ids = sorted(markers)
    shown = sorted(rng.choice(ids, len(ids) - hidden, replace=False).tolist())
    X = np.array([markers[i] for i in shown])
    img = background(rng)
    img += render_balls(cam, X)
    # look-alikes: balls in the scene that are not in calibration.json
    fake = rng.uniform([-100, -60, -80], [100, 60, 80], (extra, 3))
    img += render_balls(cam, fake)
    uv = cam.project(X)
    h, w = SHAPE
    inside = (uv[:, 0] > 8) & (uv[:, 0] < w - 9) & (uv[:, 1] > 8) & (uv[:, 1] < h - 9)
    truth = {i: p for i, p, ok in zip(shown, uv, inside) if ok}
    return img, markers, truth, cam, {"source_to_detector_mm": sdd, "table_axis_to_detector_mm": t2d}


# ---------------------------------------------------------------- synthetic tests

def test_renderer_centroid_is_projected_centre():
    """The rendered ball's weighted centroid is the projected centre (the test's premise)."""
    rng = np.random.default_rng(0)
    cam, _, _ = random_camera("frontal", rng)
    S = np.array([100.0, 120.0, 80.0])
    layer = render_balls(cam, S, blur_px=0.7).astype(np.float64)
    rr, cc = np.nonzero(layer > 0)
    wgt = layer[rr, cc]
    centroid = np.array([(wgt * cc).sum(), (wgt * rr).sum()]) / wgt.sum()
    assert np.linalg.norm(centroid - cam.project(S)[0]) < 0.05


@pytest.mark.parametrize("view,seed,mirror,use_hints", [
    ("frontal", 1, False, False),
    ("lateral", 2, False, True),
    ("frontal", 3, True, False),
    ("lateral", 4, True, True),
])
def test_synthetic_identification_and_accuracy(view, seed, mirror, use_hints):
    img, markers, truth, cam, hints = synthetic_view(view, seed, mirror=mirror)
    found = find_markers(img, markers, spacing_mm=SPACING, view=view,
                         hints=hints if use_hints else None)
    # only balls that are in the image, with their own ids
    assert set(found) <= set(truth), f"ids not rendered: {sorted(set(found) - set(truth))}"
    assert len(found) >= 0.9 * len(truth), f"found {len(found)} of {len(truth)}"
    err = np.array([np.linalg.norm(found[i] - truth[i]) for i in found])
    assert err.max() < 0.3, f"worst centroid {err.max():.3f} px ({sorted(found)[int(np.argmax(err))]})"
    assert np.median(err) < 0.12
    res = dlt(np.array([markers[i] for i in found]), np.array([found[i] for i in found]))
    assert res.rms_px < 0.3
    assert all(isinstance(v, np.ndarray) and v.shape == (2,) for v in found.values())


def test_faint_ball_is_found_at_its_predicted_place():
    """A ball too faint for blob detection is still found where the camera says it is."""
    rng = np.random.default_rng(7)
    markers = panel_layout(rng)
    cam, _, _ = random_camera("frontal", rng)
    ids = sorted(markers)
    faint = "B08"
    img = background(rng, spine=False)
    img += render_balls(cam, np.array([markers[i] for i in ids if i != faint]))
    img += render_balls(cam, markers[faint], per_mm=0.009)
    truth = cam.project(markers[faint])[0]
    blobs = detect_blobs(img, spacing_mm=SPACING).xy
    assert np.linalg.norm(blobs - truth, axis=1).min() > 2.0, "the faint ball should escape blob detection"
    found = find_markers(img, markers, spacing_mm=SPACING, view="frontal")
    assert faint in found
    assert np.linalg.norm(found[faint] - truth) < 0.5


def test_blank_image_is_a_marker_error():
    rng = np.random.default_rng(11)
    img = rng.normal(100.0, 2.0, SHAPE).astype(np.float32)
    with pytest.raises(MarkerError, match=r"no ball-like blobs found in the frontal radiograph.*pixel spacing"):
        find_markers(img, panel_layout(rng), spacing_mm=SPACING, view="frontal")


def test_anatomy_without_balls_is_a_marker_error():
    rng = np.random.default_rng(11)
    img = background(rng, spine=True)
    with pytest.raises(MarkerError, match=r"(no|only \d) ball-like blobs? found in the lateral radiograph"):
        find_markers(img, panel_layout(rng), spacing_mm=SPACING, view="lateral")


def test_too_few_balls_is_a_marker_error():
    rng = np.random.default_rng(12)
    markers = panel_layout(rng)
    cam, _, _ = random_camera("lateral", rng)
    img = background(rng, spine=False) + render_balls(cam, np.array([markers[i] for i in ("A01", "A05", "B03", "C09")]))
    with pytest.raises(MarkerError, match=r"only 4 ball-like blobs found in the lateral radiograph.*at least 8"):
        find_markers(img, markers, spacing_mm=SPACING, view="lateral")


def test_unrelated_blobs_are_not_identified():
    """Balls that are not the calibration layout: a MarkerError saying how far it got."""
    rng = np.random.default_rng(13)
    markers = panel_layout(rng)
    cam, _, _ = random_camera("frontal", rng)
    scatter = rng.uniform([-150, -100, -100], [150, 100, 100], (30, 3))
    img = background(rng, spine=False) + render_balls(cam, scatter)
    with pytest.raises(MarkerError) as info:
        find_markers(img, markers, spacing_mm=SPACING, view="frontal")
    msg = str(info.value)
    assert "ball-like blobs found in the frontal radiograph" in msg
    assert int(msg.split()[0]) >= 25
    assert "calibration.json" in msg
    assert ("best identification matched" in msg and "RMS" in msg) or "no candidate camera" in msg


def test_one_panel_is_not_enough():
    """18 balls in one plane fit a DLT of any camera: refused, not a bad calibration."""
    rng = np.random.default_rng(15)
    markers = panel_layout(rng)
    cam, _, _ = random_camera("frontal", rng)
    img = background(rng) + render_balls(cam, np.array([v for k, v in markers.items() if k.startswith("A")]))
    with pytest.raises(MarkerError, match=r"1[89] ball-like blobs found.*more than one plane|off the plane"):
        find_markers(img, markers, spacing_mm=SPACING, view="frontal")


@pytest.mark.parametrize("kwargs,match", [
    ({"view": "oblique"}, "view must be"),
    ({"spacing_mm": (0.5, -1.0)}, "spacing_mm"),
    ({"min_markers": 5}, "min_markers"),
])
def test_bad_input_is_a_value_error(kwargs, match):
    rng = np.random.default_rng(14)
    args = dict(spacing_mm=SPACING, view="frontal") | kwargs
    with pytest.raises(ValueError, match=match) as info:
        find_markers(np.zeros((64, 64), np.float32), panel_layout(rng), **args)
    assert not isinstance(info.value, MarkerError)


def test_contradictory_hints_are_a_marker_error():
    with pytest.raises(MarkerError, match=r"table_axis_to_detector_mm \(300\) < source_to_detector_mm \(200\)"):
        find_markers(np.zeros((64, 64), np.float32), panel_layout(np.random.default_rng(0)),
                     spacing_mm=SPACING, view="frontal",
                     hints={"source_to_detector_mm": 200.0, "table_axis_to_detector_mm": 300.0})


def test_too_few_markers_listed_is_a_marker_error():
    markers = dict(list(panel_layout(np.random.default_rng(0)).items())[:7])
    with pytest.raises(MarkerError, match=r"calibration.json lists 7 markers.*at least 8"):
        find_markers(np.zeros((64, 64), np.float32), markers, spacing_mm=SPACING, view="lateral")


def test_bad_image_shape_is_a_value_error():
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        find_markers(np.zeros((8, 8, 3)), panel_layout(np.random.default_rng(0)),
                     spacing_mm=SPACING, view="frontal")


# ---------------------------------------------------------------- a simulated lumbar case

def _given_camera(cal, view):
    ids = sorted(cal[view])
    return dlt(np.array([cal["markers"][i] for i in ids]), np.array([cal[view][i] for i in ids])).camera


def test_lumbar_conv_cameras_from_detected_markers(lumbar_conv_dir, tmp_path):
    """lumbar-conv with its detections removed: build_cameras finds the markers itself.

    The detections it finds must be those calibration.json gives (which carry about
    0.3 px of noise), and the camera must agree with the one from the given detections.
    """
    case_dir = tmp_path / "lumbar-conv"
    shutil.copytree(lumbar_conv_dir, case_dir)
    cal = json.loads((lumbar_conv_dir / "calibration.json").read_text())
    (case_dir / "calibration.json").write_text(json.dumps({"markers": cal["markers"]}))

    case = read_case(case_dir)
    assert not any(case.detections.values())
    acq = build_cameras(case)
    X_all = np.array(list(cal["markers"].values()))
    for view in ("frontal", "lateral"):
        vc = acq.calibration[view]
        assert vc.source == "detected"
        assert vc.rms_px < 0.5, f"{view}: DLT RMS {vc.rms_px:.3f} px"
        det = acq.detections[view]
        assert set(det) <= set(cal[view])
        assert len(det) >= 50, f"{view}: {len(det)} of {len(cal[view])} markers; missing {sorted(set(cal[view]) - set(det))}"
        d = np.array([np.linalg.norm(np.asarray(det[i]) - cal[view][i]) for i in det])
        assert d.max() < 1.0 and np.median(d) < 0.6, f"{view}: median {np.median(d):.2f}, max {d.max():.2f} px"
        diff = np.linalg.norm(acq.cameras[view].project(X_all) - _given_camera(cal, view).project(X_all), axis=1)
        assert diff.max() < 0.5, f"{view}: cameras differ by up to {diff.max():.2f} px"
    # the case directory the test read from was a copy; the original is untouched
    assert json.loads((lumbar_conv_dir / "calibration.json").read_text()) == cal


def test_lumbar_conv_mirrored_image_is_still_calibrated(lumbar_conv_dir):
    """A mirrored radiograph of the (mirror-symmetric) lumbar-conv panels still calibrates.

    The layout cannot tell a mirrored image from mirrored labels; either way the DLT
    explains the balls to well under a pixel.
    """
    img, _ = read_image(lumbar_conv_dir / "lateral.png")
    cal = json.loads((lumbar_conv_dir / "calibration.json").read_text())
    markers = {k: np.array(v) for k, v in cal["markers"].items()}
    found = find_markers(img[:, ::-1], markers, spacing_mm=(0.4, 0.4), view="lateral")
    assert len(found) >= 50
    res = dlt(np.array([markers[i] for i in found]), np.array([found[i] for i in found]))
    assert res.rms_px < 0.5


# ---------------------------------------------------------------- regular layouts

def test_layout_translations_of_the_simulators_panels():
    """The simulator's panels repeat under a 100 mm step up (45 of 54 balls land on balls)."""
    from spinereport.markers import _translations
    from spinereport.sim.simulate import marker_panels

    X = np.array(list(marker_panels().values()))
    V = _translations(X, tol_mm=0.5, min_support=8)
    assert len(V)
    assert np.allclose(V[0], [0.0, 0.0, 100.0]) or np.allclose(V[0], [0.0, 0.0, -100.0])
    d, _ = __import__("scipy.spatial", fromlist=["cKDTree"]).cKDTree(X).query(X + V[0])
    assert (d < 0.5).sum() == 45
    # a jittered layout has no such step
    assert len(_translations(np.array(list(panel_layout(np.random.default_rng(3)).values())),
                             tol_mm=0.5, min_support=8)) == 0


def test_self_similar_panels_are_not_relabelled(tmp_path):
    """The lateral view of this case was labelled a grid step off (a DLT of
    0.1 px through the wrong balls, 700-1700 px from the truth); the finder now takes
    the labelling that explains every ball."""
    from spinereport.sim.simulate import simulate_case

    case_dir = simulate_case(tmp_path / "c", modality="conventional", levels="L5", seed=22, mode="posture",
                             anatomy="mean-lumbar", pixel_mm=0.5)
    cal = json.loads((case_dir / "calibration.json").read_text())
    case = read_case(case_dir)
    found = find_markers(case.images["lateral"], case.markers, spacing_mm=case.spacing_mm, view="lateral",
                         hints=case.calibration_hints)
    assert len(found) >= 50
    d = np.array([np.linalg.norm(found[i] - np.asarray(cal["lateral"][i])) for i in found])
    assert d.max() < 1.5, f"found markers {np.median(d):.0f} px (median) from the truth"


def test_a_repeating_layout_cut_by_the_image_is_refused():
    """Where the image shows only the rows that a grid step maps onto each other, two
    labellings explain the balls equally well: a MarkerError, not a camera a step off."""
    from spinereport.sim.simulate import conventional_cameras, marker_panels

    spacing, shape = (0.5, 0.5), (1692, 1048)
    cams, _ = conventional_cameras(np.random.default_rng(0), shape, 0.5)
    markers = {k: np.asarray(v) for k, v in marker_panels().items()}
    rng = np.random.default_rng(5)
    X = np.array(list(markers.values()))
    img = background(rng, shape=shape) + render_balls(cams["lateral"], X, shape=shape, blur_px=0.6)
    cut = img[420:1380]                      # rows 1070-1370 mm of A and C, 1125-1325 of B
    with pytest.raises(MarkerError, match="two labellings"):
        find_markers(cut, markers, spacing_mm=spacing, view="lateral")
    whole = find_markers(img, markers, spacing_mm=spacing, view="lateral")
    truth = cams["lateral"].project(X)
    ids = list(markers)
    err = [np.linalg.norm(whole[i] - truth[ids.index(i)]) for i in whole]
    assert len(whole) >= 50 and max(err) < 0.5


@pytest.mark.parametrize("view", ["frontal", "lateral"])
def test_orientation_follows_the_contract(view):
    """Columns grow with +X (frontal) or +Y (lateral), rows downward; a mirrored image is not."""
    from spinereport.markers import _oriented

    rng = np.random.default_rng(21)
    X = np.array(list(panel_layout(rng).values()))
    assert _oriented(random_camera(view, rng)[0], X, view)
    assert not _oriented(random_camera(view, rng, mirror=True)[0], X, view)
