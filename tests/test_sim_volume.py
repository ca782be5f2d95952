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
