"""Procedural and mean-lumbar anatomy, and the assembled spine."""
import numpy as np
import pytest
import trimesh

from spinereport.levels import LEVELS
from spinereport.models import mesh_edges
from spinereport.sim.anatomy import mean_lumbar_vertebrae, morphometry, procedural_vertebra
from spinereport.sim.volume import voxelise
from spinereport.sim.spine import STANDING, Posture, parse_levels, spine_poses


@pytest.mark.parametrize("level", ["C1", "C2", "C3", "T6", "L5"])
def test_procedural_closed_and_oriented(level):
    v = procedural_vertebra(level)
    m = trimesh.Trimesh(v.vertices, v.faces)
    assert m.is_watertight and m.volume > 0
    mesh_edges(v.faces)
    V = v.vertices
    # body anterior (+Y) of the origin, spinous process far posterior (-Y)
    assert V[:, 1].max() > 5.0 and V[:, 1].min() < -35.0
    # left-right symmetric about the origin, origin inside the body
    assert abs(V[:, 0].max() + V[:, 0].min()) < 1.0
    inside = voxelise(v.vertices, v.faces, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (1, 1, 1))[0, 0, 0]
    # C1 has no body: its origin (centroid of anterior arch and lateral masses) is in the ring
    assert inside == (0 if level == "C1" else 1)


def test_morphometry_grows_caudally():
    w = [morphometry(lv).epw for lv in ("C3", "T1", "T12", "L5")]
    assert w == sorted(w)
    with pytest.raises(ValueError):
        morphometry("S1")


def test_mean_lumbar_rotated_not_mirrored():
    verts = mean_lumbar_vertebrae()
    assert list(verts) == ["L5", "L4", "L3", "L2"]
    for lv, v in verts.items():
        m = trimesh.Trimesh(v.vertices, v.faces)
        assert m.is_watertight and m.volume > 0          # not turned inside out
        # spinous process posterior (-Y); body around the origin
        assert v.vertices[:, 1].min() < -50.0 and v.vertices[:, 1].max() < 30.0
        assert np.linalg.norm(m.center_mass[[0, 2]]) < 10.0


def test_parse_levels():
    assert parse_levels("C3-L5") == list(LEVELS[2:])
    assert parse_levels("L5,L4") == ["L4", "L5"]
    with pytest.raises(ValueError):
        parse_levels("X9")


def test_spine_curves():
    from spinereport.sim.anatomy import PROCEDURAL_LEVELS, Vertebra

    chain = {lv: Vertebra(lv, None, None, morphometry(lv).vbh, morphometry(lv).disc)
             for lv in PROCEDURAL_LEVELS}
    P = spine_poses(chain, STANDING)
    z = [P[lv][2, 3] for lv in PROCEDURAL_LEVELS]
    assert all(a > b for a, b in zip(z, z[1:]))          # cranial first, going down
    assert np.allclose(P["L5"][:3, 3], 0.0)
    assert 450.0 < P["C3"][2, 3] < 650.0 and P["C1"][2, 3] > P["C2"][2, 3] + 10.0
    assert np.allclose([P[lv][0, 3] for lv in PROCEDURAL_LEVELS], 0.0)
    S = spine_poses(chain, Posture(scoliosis_deg=30.0, axial_rotation_deg=15.0))
    assert max(abs(S[lv][0, 3]) for lv in PROCEDURAL_LEVELS) > 20.0


# ---------------------------------------------------------------- the clinic world's patients

def test_patients_differ_and_repeat():
    from spinereport.sim.anatomy import patient_anatomy

    a = patient_anatomy(np.random.default_rng(1))
    b = patient_anatomy(np.random.default_rng(1))
    c = patient_anatomy(np.random.default_rng(2))
    assert a == b and a["T6"] != c["T6"]
    w = np.array([[patient_anatomy(np.random.default_rng(s))[lv][0].epw for lv in ("C4", "T6", "L3")]
                  for s in range(20)])
    ref = np.array([morphometry(lv).epw for lv in ("C4", "T6", "L3")])
    assert np.allclose(w.mean(0), ref, rtol=0.05) and 0.03 < (w / ref).std() < 0.12


@pytest.mark.parametrize("level", ["C4", "T6", "L2"])
def test_realistic_vertebra(level):
    from spinereport.sim.anatomy import patient_anatomy, realistic_vertebra

    m, sh = patient_anatomy(np.random.default_rng(3))[level]
    v = realistic_vertebra(level, m, sh, voxel_mm=1.2)
    mesh = trimesh.Trimesh(v.vertices, v.faces)
    assert mesh.is_watertight and mesh.volume > 0
    core = trimesh.Trimesh(*v.inner)
    assert 0 < core.volume < mesh.volume
    inside = voxelise(v.vertices, v.faces, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (1, 1, 1))[0, 0, 0]
    assert inside == 1                                      # origin in the body
    tip, head = v.landmarks["tp_tip_r"], v.landmarks["rib_head_r"]
    assert tip[0] > 15 and tip[1] < head[1] + 5 and v.landmarks["tp_tip_l"][0] == pytest.approx(-tip[0], abs=0.3)
    assert 0 < head[0] < tip[0]


def test_varied_mean_lumbar_is_near_the_mean():
    from spinereport.sim.anatomy import varied_mean_lumbar

    base = mean_lumbar_vertebrae()
    v = varied_mean_lumbar(np.random.default_rng(5), base)
    for lv in ("L2", "L5"):
        d = np.linalg.norm(v[lv].vertices - base[lv].vertices, axis=1)
        assert 0.3 < np.median(d) < 4.0
        assert np.array_equal(v[lv].faces, base[lv].faces)
