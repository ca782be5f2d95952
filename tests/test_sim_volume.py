"""CT sub-volumes and the marching-cubes models made from them."""
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from spinereport.ctmodels import surface_from_volume
from spinereport.sim.anatomy import procedural_vertebra
from spinereport.sim.volume import CT_SPACING_MM, vertebra_subvolume, voxelise


def test_voxelise_sphere_volume():
    s = trimesh.creation.icosphere(subdivisions=5, radius=10.0)
    occ = voxelise(s.vertices, s.faces, (-12.0, -12.0, -12.0), (0.25, 0.25, 0.25), (97, 97, 97))
    vol = occ.sum() * 0.25 ** 3
    assert vol == pytest.approx(s.volume, rel=0.01)
    assert occ[48, 48, 48] == 1 and occ[0, 0, 0] == 0


@pytest.mark.parametrize("level", ["C5", "L2"])
def test_models_lie_within_half_a_millimetre(level):
    v = procedural_vertebra(level)
    shift = np.array([12.3, -40.1, -210.7])
    sv = vertebra_subvolume(level, v.vertices + shift, v.faces)
    assert np.allclose(np.diag(sv.affine)[:3], CT_SPACING_MM)
    rng = np.random.default_rng(0)
    noisy = sv.hu + rng.normal(0.0, 15.0, sv.hu.shape).astype(np.float32)
    V, F = surface_from_volume(noisy, sv.affine, threshold=400.0)
    model = trimesh.Trimesh(V, F)
    assert model.is_watertight and model.volume > 0
    true = trimesh.Trimesh(v.vertices + shift, v.faces)
    pts, _ = trimesh.sample.sample_surface(true, int(true.area / 0.01), seed=1)
    d, _ = cKDTree(pts).query(V)
    assert d.mean() < 0.3
    assert np.percentile(d, 95) < 0.5
    # and the true surface is covered by the model (no lost parts); distances to the
    # model's vertices, ~1 mm apart, overestimate
    d2, _ = cKDTree(V).query(pts[::20])
    assert d2.mean() < 0.6 and np.percentile(d2, 99) < 1.5


def test_subvolume_values():
    v = procedural_vertebra("L3")
    sv = vertebra_subvolume("L3", v.vertices, v.faces)
    assert sv.hu.dtype == np.float32
    assert sv.hu.min() == pytest.approx(40.0)
    assert 1000.0 < sv.hu.max() <= 1300.0
    # the body's centre is cancellous bone
    idx = np.round(np.linalg.solve(sv.affine, [0, 0, 0, 1])[:3]).astype(int)
    assert 200.0 <= sv.hu[tuple(idx)] <= 300.0


def test_surface_from_volume_needs_bone():
    with pytest.raises(ValueError):
        surface_from_volume(np.zeros((5, 5, 5)), np.eye(4))


@pytest.fixture(scope="module")
def clinical():
    """A thick-slice clinical CT of T12-L1 (adult bone) with rib heads, and the truth."""
    from spinereport.ctmodels import TOTALSEGMENTATOR_V2_INV
    from spinereport.sim.anatomy import rib_capsules
    from spinereport.sim.spine import STANDING, spine_poses
    from spinereport.sim.volume import BONE_DENSITIES, CT_PROTOCOLS, clinical_ct

    levels = ("T12", "L1")
    verts = {lv: procedural_vertebra(lv) for lv in levels}
    S = spine_poses(verts, STANDING)
    true = {lv: (verts[lv].vertices @ S[lv][:3, :3].T + S[lv][:3, 3], verts[lv].faces) for lv in levels}
    ribs = {lv: [(S[lv][:3, :3] @ a + S[lv][:3, 3], S[lv][:3, :3] @ b + S[lv][:3, 3], r)
                 for a, b, r in rib_capsules(lv)] for lv in levels}
    ct = clinical_ct(true, protocol=CT_PROTOCOLS["chest-2.5"], density=BONE_DENSITIES["adult"],
                     rng=np.random.default_rng(1), ribs=ribs, fine_mm=0.35,
                     label_values={lv: TOTALSEGMENTATOR_V2_INV[lv] for lv in levels})
    return ct, true, S, TOTALSEGMENTATOR_V2_INV


def test_clinical_ct_sampling_bone_and_noise(clinical):
    ct, _, S, inv = clinical
    assert np.allclose(np.diag(ct.affine)[:3], [0.7, 0.7, 2.5])
    assert ct.hu.dtype == np.float32 and ct.labels.dtype == np.uint8
    lo, hi = ct.density.cancellous_hu
    for lv in ("T12", "L1"):
        assert lo <= ct.cancellous_hu[lv] <= hi
        # the body's centre shows cancellous bone (with noise), below the 226 HU threshold
        k = np.round(np.linalg.solve(ct.affine, np.r_[S[lv][:3, 3], 1.0])[:3]).astype(int)
        core = ct.hu[k[0] - 3:k[0] + 4, k[1] - 3:k[1] + 4, k[2]]
        assert abs(core.mean() - ct.cancellous_hu[lv]) < 25.0
    soft = ct.hu[:5, :5, :]
    assert abs(soft.mean() - 40.0) < 5.0 and 0.7 * 20.0 < soft.std() < 1.3 * 20.0


def test_clinical_labels_are_like_a_networks(clinical):
    """Each label lies within about a voxel of the true surface (mostly outside it); the
    vertebrae's labels touch the ribs' at the joints."""
    from scipy import ndimage

    ct, true, _, inv = clinical
    for lv in ("T12", "L1"):
        m = ct.labels == inv[lv]
        occ = voxelise(*true[lv], ct.affine[:3, 3], np.diag(ct.affine)[:3], ct.labels.shape).astype(bool)
        assert (m & ~occ).sum() > (occ & ~m).sum()                # biased outward
        assert (m & ~ndimage.binary_dilation(occ, iterations=2)).sum() < 0.01 * m.sum()
        assert (occ & ~ndimage.binary_dilation(m, iterations=2)).sum() < 0.01 * occ.sum()
    t12 = ct.labels == inv["T12"]
    ribs = np.isin(ct.labels, [103, 115])
    assert ribs.any() and (ndimage.binary_dilation(t12) & ribs).any()


@pytest.mark.parametrize("width", [2.0, 2.33, 3.0, 8.33, 10.0])
def test_the_scanners_box_blur_is_centred_and_as_wide_as_asked(width):
    """The pixel's and the slice's box on the fine grid: a step's half-way crossing stays
    where the step is (an even-sized uniform filter moves it half a sample), and a unit
    spike spreads over exactly ``width`` samples."""
    from spinereport.sim.volume import _box

    step = np.zeros(41, np.float32)
    step[20:] = 1.0
    _box(step, width, 0)
    i = int(np.argmax(step >= 0.5))
    crossing = i - 1 + (0.5 - step[i - 1]) / (step[i] - step[i - 1])
    assert crossing == pytest.approx(19.5, abs=1e-4)
    spike = np.zeros((5, 41), np.float64)
    spike[:, 20] = 1.0
    _box(spike, width, 1)
    assert spike.sum(axis=1) == pytest.approx(np.ones(5))
    assert (spike > 0).sum(axis=1)[0] == 2 * int(np.ceil(width / 2.0 - 0.5)) + 1
    assert spike[0, 20] == pytest.approx(1.0 / width)
