"""The clinic world's torso: closed parts, bones with their levels, sensible shadows."""
import numpy as np
import pytest
import trimesh

from spinereport.geometry import EOSView
from spinereport.levels import LEVELS
from spinereport.sim import torso as T
from spinereport.sim.anatomy import Vertebra, morphometry
from spinereport.sim.spine import STANDING, spine_poses


def _stand_ins():
    """Every level as a small ellipsoid with the landmarks a rib needs (fast)."""
    out = {}
    for lv in LEVELS:
        m = morphometry(lv)
        V, F = T.ellipsoid_mesh((0, 0, 0), (m.epw / 2, m.epd / 2, m.vbh / 2), n=8)
        marks = {f"rib_head_{s}": np.array([k * m.epw / 2, -0.2 * m.epd, 0.0]) for s, k in (("r", 1), ("l", -1))}
        marks.update({f"tp_tip_{s}": np.array([k * m.tpw / 2, -m.epd / 2 - 12.0, 4.0]) for s, k in (("r", 1), ("l", -1))})
        out[lv] = Vertebra(lv, V, F, m.vbh, m.disc, None, marks)
    return out


def _poses(verts, turn_t7_deg=0.0):
    S = spine_poses(verts, STANDING)
    G = np.eye(4)
    G[:3, 3] = [0.0, -40.0 - np.mean([S[lv][1, 3] for lv in S]), 260.0]
    P = {lv: G @ S[lv] for lv in LEVELS}
    if turn_t7_deg:
        from scipy.spatial.transform import Rotation

        R = np.eye(4)
        R[:3, :3] = Rotation.from_euler("z", turn_t7_deg, degrees=True).as_matrix()
        P["T7"] = P["T7"] @ R
    return P


@pytest.fixture(scope="module")
def patient():
    verts = _stand_ins()
    return verts, T.build_torso(_poses(verts), verts, rng=np.random.default_rng(4), arms="forward",
                                background_levels=LEVELS)


def test_every_part_is_closed_and_outward(patient):
    _, torso = patient
    labels = {p.label for p in torso.parts}
    for want in ("rib", "sternum", "clavicle", "scapula", "humerus", "forearm", "pelvis", "sacrum", "femur", "skull",
                 "lung", "vessel", "heart", "liver", "kidney", "abdomen", "airway", "fat", "muscle", "vertebra"):
        assert want in labels, want
    assert sum(p.name.startswith("rib-T") and not p.name.endswith("core") for p in torso.parts) == 24
    for p in torso.parts:
        m = trimesh.Trimesh(p.vertices, p.faces, process=False)
        assert m.is_watertight and m.is_winding_consistent, p.name
        assert m.volume > 0, p.name


def test_each_rib_moves_with_its_level(patient):
    verts, torso = patient
    turned = T.build_torso(_poses(verts, turn_t7_deg=5.0), verts, rng=np.random.default_rng(4), arms="forward")
    a = {p.name: p for p in torso.parts}
    b = {p.name: p for p in turned.parts}
    P0, P1 = _poses(verts), _poses(verts, turn_t7_deg=5.0)
    M = P1["T7"] @ np.linalg.inv(P0["T7"])
    moved = a["rib-T7-r"].vertices @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(moved, b["rib-T7-r"].vertices, atol=1e-6)
    assert np.allclose(a["rib-T8-r"].vertices, b["rib-T8-r"].vertices)


def test_arm_positions_differ_and_are_checked(patient):
    verts, torso = patient
    up = T.build_torso(_poses(verts), verts, rng=np.random.default_rng(4), arms="clavicles")
    fa = {p.name: p.vertices for p in torso.parts}["radius-r"]
    fb = {p.name: p.vertices for p in up.parts}["radius-r"]
    assert fb[:, 2].max() > fa[:, 2].max() + 50.0          # hands up at the clavicles
    with pytest.raises(ValueError, match="arms"):
        T.build_torso(_poses(verts), verts, rng=np.random.default_rng(4), arms="up")


def test_shadows_make_sense(patient):
    _, torso = patient
    H, W = 490, 170
    cam = EOSView("frontal", 1300.0, 987.0, (W - 1) / 2, H, (2.0, 2.0))
    L = torso.line_integrals(cam, (H, W))
    coarse = torso.line_integrals(cam, (H, W), factor=2)
    assert np.abs(coarse["water"] - L["water"]).mean() < 0.02 * np.abs(L["water"]).mean()
    body = L["adipose"] > 1.0
    assert (L["water"][body] > -5.0).mean() > 0.999         # no tissue less than nothing
    t6 = 490 - 1 - int(round(_poses(_stand_ins())["T6"][2, 3] / 2.0))
    row = L["water"][t6]
    centre = W // 2
    assert row[centre - 40:centre - 25].mean() < row[centre - 5:centre + 5].mean() - 30   # lung beside the mediastinum
    assert L["bone"].max() > 20.0


def test_voxelised_torso_is_ct_like(patient):
    _, torso = patient
    heart = [p for p in torso.parts if p.label in ("lung",)]
    sub = T.Torso(heart, torso.arms)
    lo = heart[0].vertices.min(0)
    hu, lab, names = sub.voxelise(lo, (4.0, 4.0, 4.0), (30, 30, 30), background="muscle")
    assert hu.min() == pytest.approx(T.hounsfield(T.TISSUES["lung"]), abs=30)
    assert hu.max() == pytest.approx(T.hounsfield(T.TISSUES["muscle"]), abs=5)
    assert names == ["lung"] and set(np.unique(lab)) == {0, 1}
    assert -800 < T.hounsfield(T.TISSUES["lung"]) < -650 and 1100 < T.hounsfield(T.TISSUES["cortical"]) < 1700
