"""DRR: analytic chords, volume marching, and steel balls landing where the cameras say."""
import numpy as np
import pytest

from spinereport.geometry import EOSView, PinholeView
from spinereport.sim import drr
from spinereport.sim.simulate import conventional_cameras, marker_panels


def _centroid(img, uv, half=12):
    c0, r0 = int(round(uv[0])) - half, int(round(uv[1])) - half
    w = img[r0:r0 + 2 * half + 1, c0:c0 + 2 * half + 1]
    rr, cc = np.mgrid[r0:r0 + 2 * half + 1, c0:c0 + 2 * half + 1]
    return np.array([(w * cc).sum() / w.sum(), (w * rr).sum() / w.sum()])


@pytest.fixture(scope="module")
def pinholes():
    cams, _ = conventional_cameras(np.random.default_rng(3), (4230, 2620), 0.2)
    return cams


@pytest.mark.parametrize("view", ["frontal", "lateral"])
def test_ball_centroid_pinhole(pinholes, view):
    cam = pinholes[view]
    markers = marker_panels()
    for mid in ("A01", "B10", "C18"):
        X = np.array(markers[mid])
        uv = cam.project(X[None])[0]
        img = drr.line_integrals((4230, 2620))
        drr.add_solids(img, cam, [drr.Solid("ellipsoid", tuple(X), (1.5, 1.5, 1.5), 0.3)], supersample=4)
        assert img.max() == pytest.approx(0.9, rel=0.02)          # chord 3 mm x 0.3 /mm
        assert np.linalg.norm(_centroid(img, uv) - uv) < 0.3


@pytest.mark.parametrize("view", ["frontal", "lateral"])
def test_ball_centroid_eos(view):
    cam = EOSView(view, 1300.0, 987.0, 450.0, 1200, (0.25, 0.25))
    X = np.array([31.0, -17.0, 150.0])
    uv = cam.project(X[None])[0]
    img = drr.line_integrals((1200, 900))
    drr.add_solids(img, cam, [drr.Solid("ellipsoid", tuple(X), (1.0, 1.0, 1.0), 0.3)], supersample=4)
    assert np.linalg.norm(_centroid(img, uv) - uv) < 0.3


def test_cylinder_slabs_tile_without_seams():
    cam = EOSView("frontal", 1300.0, 987.0, 99.5, 400, (0.5, 0.5))
    img = drr.line_integrals((400, 200))
    solids = [drr.Solid("cylinder", (0.0, 0.0, 0.0), (100.0, 80.0, 1.0), 0.02, (z, z + 5.0))
              for z in np.arange(0.0, 200.0, 5.0)]
    drr.add_solids(img, cam, solids)
    centre = img[:, 100]
    # the central ray crosses 2 * 80 mm of tissue at every height
    assert np.allclose(centre[1:-1], 0.02 * 160.0, rtol=1e-4)


def test_volume_line_integral_of_a_cube():
    cam = EOSView("lateral", 1300.0, 987.0, 99.5, 400, (0.5, 0.5))
    mu = np.zeros((42, 42, 42), np.float32)
    mu[1:-1, 1:-1, 1:-1] = 0.01                      # 40 voxels of 0.5 mm: a 20 mm cube
    A = np.diag([0.5, 0.5, 0.5, 1.0])
    A[:3, 3] = -10.25
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 100.0]
    img = drr.line_integrals((400, 200))
    drr.add_volume(img, cam, mu, A, T, step_mm=0.1)
    uv = cam.project(np.array([[0.0, 0.0, 100.0]]))[0]
    assert img[int(round(uv[1])), int(round(uv[0]))] == pytest.approx(0.2, rel=0.03)
    assert img[0, 0] == 0.0


def test_radiograph_is_bone_bright_16_bit():
    p = np.zeros((50, 50))
    p[:, 25:] = 3.0
    im = drr.radiograph(p, (0.2, 0.2), rng=np.random.default_rng(0), blur_mm=0.0)
    assert im.dtype == np.uint16
    assert im[:, 30:].mean() > im[:, :20].mean() + 10000


def test_bad_solid_kind():
    with pytest.raises(ValueError):
        drr.Solid("cube", (0, 0, 0), (1, 1, 1), 0.1)


@pytest.mark.parametrize("kind", ["eos-frontal", "eos-lateral", "pinhole-frontal", "pinhole-lateral"])
def test_bone_shadow_matches_projected_surface(kind, pinholes):
    """The DRR of a vertebra lies where the camera model projects its true surface."""
    import cv2

    from spinereport.sim.anatomy import procedural_vertebra
    from spinereport.sim.volume import vertebra_subvolume

    v = procedural_vertebra("T12")
    sv = vertebra_subvolume("T12", v.vertices, v.faces)
    mu = np.maximum(sv.hu - 40.0, 0.0) * 2e-5
    T = np.eye(4)
    T[:3, :3] = np.array([[0.96, -0.28, 0.0], [0.28, 0.96, 0.0], [0.0, 0.0, 1.0]])
    if kind.startswith("eos"):
        cam = EOSView(kind.split("-")[1], 1300.0, 987.0, 160.0, 500, (0.5, 0.5))
        T[:3, 3] = [12.0, -20.0, 120.0]
        shape = (500, 320)
    else:
        cam = pinholes[kind.split("-")[1]]
        T[:3, 3] = [12.0, -20.0, 1200.0]
        shape = (4230, 2620)
    img = drr.line_integrals(shape)
    drr.add_volume(img, cam, mu, sv.affine, T)
    shadow = img > 0.03 * img.max()
    uv = cam.project(v.vertices @ T[:3, :3].T + T[:3, 3])
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, list(np.round(uv[v.faces]).astype(np.int32)), 1)
    inter = (shadow & (mask > 0)).sum()
    union = (shadow | (mask > 0)).sum()
    assert inter / union > 0.85


def test_torso_slabs_do_not_overlap():
    from spinereport.sim.simulate import torso_solids

    spine = {"T1": np.array([0.0, -40.0, 700.0]), "C3": np.array([0.0, -30.0, 800.0]),
             "L5": np.array([0.0, 0.0, 260.0])}
    cyl = sorted((s.z_range for s in torso_solids(spine) if s.kind == "cylinder"))
    for (a0, a1), (b0, b1) in zip(cyl, cyl[1:]):
        assert b0 >= a1 - 1e-9


# ---------------------------------------------------------------- meshes (the clinic world)

@pytest.mark.parametrize("kind", ["eos-frontal", "eos-lateral", "pinhole-frontal", "pinhole-lateral"])
def test_mesh_line_integral_is_the_chord(kind, pinholes):
    """A sphere's mesh gives its chords (to the facets' sagitta), nothing beyond it, no seams."""
    import trimesh

    if kind.startswith("eos"):
        cam, shape, c = EOSView(kind.split("-")[1], 1300.0, 987.0, 149.5, 300, (0.5, 0.5)), (300, 300), (4.0, 8.0, 70.0)
    else:
        H, W = 600, 500
        cams, _ = conventional_cameras(np.random.default_rng(3), (H, W), 0.5)
        cam, shape, c = cams[kind.split("-")[1]], (H, W), (4.0, 8.0, 1250.0)
    m = trimesh.creation.icosphere(subdivisions=4, radius=25.0)
    m.apply_translation(c)
    img = drr.line_integrals(shape)
    drr.add_mesh(img, cam, m.vertices, m.faces)
    ref = drr.line_integrals(shape)
    drr.add_solids(ref, cam, [drr.Solid("ellipsoid", c, (25.0, 25.0, 25.0), 1.0)])
    assert img.min() > -1e-9                          # a closed mesh: entries and exits pair up
    assert np.abs(img - ref)[ref > 5.0].max() < 0.5   # facets of ~2 mm
    assert (img[ref == 0] == 0).all()
    # several channels at once, each with its weight
    three = np.zeros((3, *shape))
    drr.add_mesh(three, cam, m.vertices, m.faces, weight=[1.0, -0.5, 2.0])
    assert np.allclose(three[1], -0.5 * img) and np.allclose(three[2], 2.0 * img)


def test_mesh_orientation_and_shape_are_checked():
    cam = EOSView("frontal", 1300.0, 987.0, 49.5, 100, (1.0, 1.0))
    with pytest.raises(ValueError, match="vertices must be"):
        drr.add_mesh(drr.line_integrals((100, 100)), cam, np.zeros((3, 2)), np.zeros((1, 3), int))
    with pytest.raises(ValueError, match="weight"):
        drr.add_mesh(np.zeros((2, 100, 100)), cam, np.zeros((3, 3)), np.array([[0, 1, 2]]), weight=[1.0, 2.0, 3.0])


@pytest.mark.parametrize("factor", [1, 2, 3])
def test_crop_camera_and_upsample(pinholes, factor):
    """A sub-grid's camera puts points where the full camera does; upsampling is bilinear
    between the sub-grid's samples."""
    X = np.array([[10.0, 20.0, 1300.0], [-60.0, 35.0, 1100.0]])
    for cam in (pinholes["lateral"], EOSView("frontal", 1300.0, 987.0, 950.0, 5431, (0.1786, 0.1786))):
        Y = X if isinstance(cam, PinholeView) else X - [0.0, 0.0, 900.0]
        sub = drr.crop_camera(cam, 17, 23, factor=factor)
        assert np.allclose(sub.project(Y) * factor + [23, 17], cam.project(Y), atol=1e-7)
    coarse = np.arange(20.0).reshape(4, 5)
    up = drr.upsample(coarse, (7, 9), 2)
    assert up[2, 4] == pytest.approx(coarse[1, 2]) and up[1, 1] == pytest.approx(coarse[:2, :2].mean())
