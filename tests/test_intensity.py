"""Intensity registration (spinereport.intensity): sampling, the similarity's invariances,
the optimiser, and the recovery of a known pose on a simulated case with clutter."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinereport.case import VIEWS
from spinereport.drr import BoneVolume, Grid
from spinereport.fitting import pose_from_params
from spinereport.intensity import (ClickTerm, CentreTerm, ImageTerm, IntensityOptions, PriorTerm, ViewImage,
                                   VolumePyramid, block_means, build_patches, levenberg_marquardt, normalised_gradients, register)


def _err(P, T):
    rot = Rotation.from_matrix(P[:3, :3] @ T[:3, :3].T).as_rotvec(degrees=True)
    return np.abs(rot), np.abs(P[:3, 3] - T[:3, 3])


def test_block_means_are_the_pixels_mean_about_each_sample():
    img = np.add.outer(np.arange(40.0) * 3.0, np.arange(50.0))          # 3 r + c
    g = Grid(c0=10.5, r0=6.5, step=4.0, shape=(5, 6))                     # blocks 9..12, 5..8
    B = block_means(img, g)
    cc, rr = g.pixels()
    assert np.allclose(B, 3.0 * rr + cc)
    # odd blocks centre on a pixel; beyond the image the edge repeats
    g3 = Grid(c0=1.0, r0=1.0, step=3.0, shape=(2, 2))
    assert np.allclose(block_means(img, g3), [[3 + 1, 3 + 4], [12 + 1, 12 + 4]])
    # pixels -1, 0, 1 about (0, 0): the -1s repeat the edge
    assert block_means(img, Grid(0.0, 0.0, 3.0, (1, 1)))[0, 0] == pytest.approx(3 * (1 / 3) + 1 / 3)


def test_normalised_gradients_derivative():
    rng = np.random.default_rng(1)
    g = rng.normal(size=(2, 6, 7))
    dg = rng.normal(size=(6, 2, 6, 7))
    J, gh = normalised_gradients(g, 0.7, dg)
    for k in range(6):
        h = 1e-6
        fp = normalised_gradients(g + h * dg[k], 0.7)[0]
        fn = normalised_gradients(g - h * dg[k], 0.7)[0]
        assert np.allclose((fp - fn) / (2 * h), J[k], atol=1e-6)
    assert (np.sqrt((gh ** 2).sum(0)) < 1).all()                          # below unit length


def test_levenberg_marquardt_minimises_a_sum_of_terms():
    target = pose_from_params([2.0, -1.0, 3.0, 1.0, 2.0, -1.5], np.eye(4))
    prior = PriorTerm(target, np.ones(6))
    loose = PriorTerm(np.eye(4), np.full(6, 1e3))                         # barely pulls
    res = levenberg_marquardt([prior, loose], np.eye(4), iterations=20, tol=1e-6)
    rot, t = _err(res.pose, target)
    assert rot.max() < 1e-3 and t.max() < 1e-3
    assert len(res.curvatures) == 2


@pytest.fixture(scope="module")
def lumbar(lumbar_eos_case):
    case, acq = lumbar_eos_case
    views = [ViewImage(v, acq.cameras[v], case.images[v], case.spacing_mm) for v in VIEWS]
    return case, acq, views


def test_similarity_ignores_the_radiographs_intensity_scale(lumbar):
    case, acq, views = lumbar
    lv = "L3"
    vol = VolumePyramid(BoneVolume.from_mesh(case.models[lv].vertices, case.models[lv].faces, voxel_mm=1.0))
    o = IntensityOptions()
    T = case.truth[lv]
    scaled = [ViewImage(v.name, v.camera, 0.3 * v.image - 5000.0, v.spacing_mm) for v in views]
    a = ImageTerm(build_patches(vol, views, T, spacing_mm=0.7, options=o), o)
    b = ImageTerm(build_patches(vol, scaled, T, spacing_mm=0.7, options=o), o)
    off = pose_from_params([1.0, 0.0, 0.0, 0.5, 0.0, 0.0], T)
    for P in (T, off):
        assert a.similarity(P) == pytest.approx(b.similarity(P), abs=1e-6)        # float32 images
        assert a.evaluate(P, False)[0] == pytest.approx(b.evaluate(P, False)[0], rel=1e-6)
    # the truth matches better than a pose a degree and half a millimetre off
    assert a.similarity(T) > a.similarity(off) + 0.005


def _cluttered(case, views, seed=4):
    from spinereport.sim.clutter import clutter_image

    rng = np.random.default_rng(seed)
    out = []
    for v in views:
        centres = {lv: case.points[lv][v.name].center for lv in case.points}
        # lumbar levels get no ribs: call them thoracic so the ribs cross them
        centres = {("T" + str(8 + i)): c for i, c in enumerate(centres.values())}
        img = clutter_image(v.image, v.spacing_mm, centres, v.name, rng=rng, strength=1.5)
        out.append(ViewImage(v.name, v.camera, img, v.spacing_mm))
    return out


@pytest.mark.parametrize("level", ["L3", "L5"])
def test_registration_recovers_a_pose_offset_through_clutter(lumbar, level):
    case, acq, views = lumbar
    views = _cluttered(case, views)
    vol = VolumePyramid(BoneVolume.from_mesh(case.models[level].vertices, case.models[level].faces,
                                             voxel_mm=1.0, cortex_mm=1.0, cortex_ratio=5.0))
    T = case.truth[level]
    start = pose_from_params([1.5, -1.0, 2.0, 1.0, -1.0, 0.8], T)
    reg = register(vol, views, start, options=IntensityOptions())
    rot, t = _err(reg.pose, T)
    rot0, t0 = _err(start, T)
    assert rot.max() < 0.35 and t.max() < 0.35, (rot, t)
    assert reg.similarity > reg.similarity_start
    assert np.isfinite(reg.sd).all() and reg.sd.max() < 1.0


def test_clicks_hold_what_the_image_leaves_open(lumbar):
    # a radiograph of noise decides nothing: the clicks' term keeps the pose where they say
    case, acq, views = lumbar
    from spinereport.fitting import PoseCost, raster_factor
    from spinereport.refine import picked_views

    lv = "L4"
    rng = np.random.default_rng(0)
    noise = [ViewImage(v.name, v.camera, rng.normal(1000.0, 50.0, v.image.shape).astype(np.float32), v.spacing_mm)
             for v in views]
    vol = VolumePyramid(BoneVolume.from_mesh(case.models[lv].vertices, case.models[lv].faces, voxel_mm=1.0))
    pv = picked_views(case, acq, lv)
    click = ClickTerm(PoseCost(case.models[lv], pv, up=raster_factor(pv, 0.09), holes=False), 0.4)
    T = case.truth[lv]
    reg = register(vol, noise, T, terms=[click], options=IntensityOptions())
    rot, t = _err(reg.pose, T)
    assert rot.max() < 2.0 and t.max() < 1.0
    assert reg.similarity < 0.2


def test_centre_term_pulls_the_origin_onto_the_picked_centres(lumbar):
    case, acq, views = lumbar
    lv = "L4"
    T = case.truth[lv]
    picks = [(acq.cameras[v], acq.cameras[v].project(T[:3, 3][None])[0], case.spacing_mm) for v in VIEWS]
    term = CentreTerm(picks, 2.0)
    start = pose_from_params([0, 0, 0, 3.0, -2.0, 4.0], T)
    res = levenberg_marquardt([term, PriorTerm(start, (1.0,) * 3 + (np.inf,) * 3)], start, iterations=20, tol=1e-6)
    assert np.linalg.norm(res.pose[:3, 3] - T[:3, 3]) < 0.01


def test_a_start_the_coarsest_level_leads_astray_goes_on_as_it_was(lumbar):
    # A broad shadow of the vertebra turned 5° about its axis (a neighbouring bone's, as
    # the coarsest samples see it) draws every start there at the coarsest level; the
    # finer samples prefer the true pose, so the first start goes on to them unmoved.
    from scipy import ndimage
    from spinereport.drr import render
    from spinereport.refine import _twisted

    case, acq, views = lumbar
    lv = "L3"
    m = case.models[lv]
    bone = BoneVolume.from_mesh(m.vertices, m.faces, voxel_mm=1.0, cortex_mm=1.0, cortex_ratio=4.0)
    T = case.truth[lv]
    decoy_pose = pose_from_params([0, 0, 5.0, 0, 0, 0], T)
    decoyed = []
    for v in views:
        img = np.asarray(v.image, float)
        grid = Grid(0.0, 0.0, 1.0, img.shape)
        decoy = render(bone, v.camera, decoy_pose, grid)[0]
        own = render(bone, v.camera, T, grid)[0]
        decoy = ndimage.gaussian_filter(decoy, 6.0 / case.spacing_mm[0]) * (np.ptp(img) / own.max())
        decoyed.append(ViewImage(v.name, v.camera, (img + decoy).astype(np.float32), v.spacing_mm))
    starts = [(f"turned {a:+.0f}°", _twisted(T, a)) for a in (0.0, -8.0, 8.0, -16.0, 16.0)]
    reg = register(VolumePyramid(bone), decoyed, T, starts=starts, options=IntensityOptions())
    rot, t = _err(reg.pose, T)
    assert reg.similarity >= reg.similarity_start - 0.005
    assert rot.max() < 1.0 and t.max() < 0.6, (rot, t)
