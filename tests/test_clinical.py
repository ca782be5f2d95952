"""Clinical parameters (spinereport.clinical) on spines built by hand."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinereport.clinical import (cobb_curve, level_angles, parameter_errors, plane_of_maximum_curvature,
                                  posture_change, quarter_turn, spine_parameters, wrap)
from spinereport.fitting import pose_from_params
from spinereport.levels import LEVELS


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def spine(names, coronal=None, sagittal=None, axial=None, x=None, z0=600.0, step=30.0):
    """Poses whose per-level angles are the given ones (deg): coronal tilt by a turn about
    Y, sagittal by one about X, axial by one about Z (R = Rz · Ry · Rx). Each alone gives
    its angle exactly; together they mix a little."""
    n = len(names)
    coronal = np.zeros(n) if coronal is None else np.asarray(coronal, float)
    sagittal = np.zeros(n) if sagittal is None else np.asarray(sagittal, float)
    axial = np.zeros(n) if axial is None else np.asarray(axial, float)
    x = np.zeros(n) if x is None else np.asarray(x, float)
    out = {}
    for i, lv in enumerate(names):
        # coronal = atan2(X_z, X_x): a turn of -c about Y; sagittal = atan2(-Y_z, Y_y): a
        # turn of -s about X; axial = atan2(Y_x, Y_y): a turn of -a about Z
        R = Rotation.from_euler("xyz", [-sagittal[i], -coronal[i], -axial[i]], degrees=True).as_matrix()
        out[lv] = _pose(R, [x[i], 10.0, z0 - step * i])
    return out


def test_level_angles_of_single_turns():
    for name, k, rot in (("coronal", 0, Rotation.from_euler("y", -12, degrees=True)),
                         ("sagittal", 1, Rotation.from_euler("x", -12, degrees=True)),
                         ("axial", 2, Rotation.from_euler("z", -12, degrees=True))):
        a = level_angles(rot.as_matrix())
        expect = np.zeros(3)
        expect[k] = 12.0
        np.testing.assert_allclose(a, expect, atol=1e-12, err_msg=name)
    # forward tilt (cranial axis toward anterior +Y) is positive sagittal
    R = Rotation.from_euler("x", -10, degrees=True).as_matrix()
    assert R[:, 2][1] > 0 and level_angles(R)[1] == pytest.approx(10.0)


def test_cobb_end_vertebrae_apex_side_and_secondary_curves_by_hand():
    names = ["T4", "T5", "T6", "T7", "T8", "T9", "T10", "T11", "T12"]
    coronal = [0.0, 3.0, 10.0, 12.0, 14.0, 4.0, -8.0, -15.0, -13.0]
    # the apex between T8 and T11 bulges to the patient's right (+X)
    x = [0.0, 0.0, 0.0, 1.0, 2.0, 9.0, 6.0, 1.0, 0.0]
    p = spine(names, coronal=coronal, x=x)
    s = spine_parameters(p)
    # largest |difference| over u above l: T8 (14) and T11 (-15): 29
    assert s.cobb.deg == pytest.approx(29.0, abs=1e-9)
    assert (s.cobb.upper, s.cobb.lower, s.cobb.apex, s.cobb.side) == ("T8", "T11", "T9", "right")
    # above: T4..T8, largest 14 (T4-T8) >= 10; below: T11..T12, 2 < 10
    assert len(s.curves) == 1
    c = s.curves[0]
    assert (c.upper, c.lower) == ("T4", "T8") and c.deg == pytest.approx(14.0, abs=1e-9)
    assert np.isnan(s.cobb.sd)          # no covariances: no SD
    # mirrored: the convex side follows
    xm = [-v for v in x]
    assert spine_parameters(spine(names, coronal=[-c for c in coronal], x=xm)).cobb.side == "left"


def test_cobb_wraps_differences():
    names = ["T1", "T2", "T3"]
    deg, u, lo, apex, side = cobb_curve(names, np.array([179.0, -179.0, 178.0]), np.zeros((3, 3)))
    assert deg == pytest.approx(3.0) and (u, lo) == (1, 2)       # -179 vs 178 is 3°, not 357°
    np.testing.assert_allclose(wrap([181.0, -180.0, 180.0, 540.0]), [-179.0, 180.0, 180.0, 180.0])


def test_sagittal_curves_and_apical_rotation():
    names = list(LEVELS[LEVELS.index("T1"):])            # T1 .. L5
    n = len(names)
    sag = np.linspace(25.0, -20.0, n)
    sag[names.index("T4")] = 18.0
    sag[names.index("T12")] = -11.0
    sag[names.index("L1")] = -20.0
    sag[names.index("L5")] = 24.0
    sag[names.index("T6")] = sag[names.index("L2")] = 0.0       # their coronal and axial angles exact
    coronal = np.zeros(n)
    coronal[names.index("T6")] = 12.0
    coronal[names.index("L2")] = -13.0
    axial = np.zeros(n)
    axial[names.index("T6")], axial[names.index("L2")] = 2.0, -4.0
    x = np.zeros(n)
    x[names.index("T10")] = -8.0
    axial[names.index("T10")] = 15.0
    s = spine_parameters(spine(names, coronal=coronal, sagittal=sag, axial=axial, x=x))
    assert s.kyphosis_T4_T12.deg == pytest.approx(29.0, abs=1e-6)
    assert s.kyphosis_T1_T12.deg == pytest.approx(36.0, abs=1e-6)
    assert s.lordosis_L1_L5.deg == pytest.approx(44.0, abs=1e-6)
    assert (s.cobb.upper, s.cobb.lower, s.cobb.apex, s.cobb.side) == ("T6", "L2", "T10", "left")
    # 15 - mean(2, -4) = 16
    assert s.apical_axial_rotation.deg == pytest.approx(16.0, abs=1e-3)


def test_missing_levels_give_nan_not_missing_keys():
    s = spine_parameters(spine(["L2", "L3", "L4"], coronal=[0, 4, 8]))
    assert np.isnan(s.kyphosis_T4_T12.deg) and np.isnan(s.lordosis_L1_L5.deg)
    assert s.cobb.apex == "L3"
    d = s.to_json()
    assert d["kyphosis_T4_T12"] == {"deg": None, "sd": None}
    empty = spine_parameters({})
    assert np.isnan(empty.cobb.deg) and empty.cobb.upper == ""
    assert spine_parameters(spine(["L4"])).cobb.upper == ""


@pytest.mark.parametrize("turn", [90.0, 180.0, 270.0])
def test_a_quarter_turned_patient_has_the_same_parameters(turn):
    names = ["T10", "T11", "T12", "L1", "L2", "L3"]
    base = spine(names, coronal=[2, 8, 11, 4, -5, -9], sagittal=[-10, -15, -18, -12, -2, 9],
                 axial=[1, 4, 7, 5, 2, 0], x=[0, 3, 6, 5, 2, 0])
    G = _pose(_rz(turn), [30.0, -20.0, 5.0])
    turned = {lv: G @ T for lv, T in base.items()}
    a, b = spine_parameters(base), spine_parameters(turned)
    assert a.quarter_turn_deg == 0.0 and b.quarter_turn_deg == turn
    for k in ("cobb", "kyphosis_T4_T12", "lordosis_L1_L5", "apical_axial_rotation"):
        assert getattr(b, k).deg == pytest.approx(getattr(a, k).deg, abs=1e-9, nan_ok=True), k
    assert (b.cobb.upper, b.cobb.lower, b.cobb.apex, b.cobb.side) == (a.cobb.upper, a.cobb.lower, a.cobb.apex,
                                                                      a.cobb.side)
    for lv in names:
        for k in ("coronal", "sagittal", "axial"):
            assert getattr(b.levels[lv], k).deg == pytest.approx(getattr(a.levels[lv], k).deg, abs=1e-9)
    # a patient facing the tube is turned by 180°; 40° off facing the detector is not turned
    assert quarter_turn([_rz(40.0)]) == 0.0 and quarter_turn([_rz(50.0)]) == 90.0


def test_intervertebral_angles_are_the_upper_level_in_the_lower_levels_frame():
    lower = _pose(Rotation.from_euler("XYZ", [5, -3, 20], degrees=True).as_matrix(), [0, 0, 100])
    rel = Rotation.from_euler("XYZ", [-4.0, 2.5, 1.5], degrees=True).as_matrix()
    upper = _pose(lower[:3, :3] @ rel, [1, 2, 130])
    s = spine_parameters({"L3": upper, "L4": lower})
    iv = s.intervertebral["L3"]
    assert iv.lower == "L4" and set(s.intervertebral) == {"L3"}
    np.testing.assert_allclose([iv.flexion.deg, iv.lateral_bending.deg, iv.axial.deg], [-4.0, 2.5, 1.5], atol=1e-9)
    # not adjacent: no pair
    assert not spine_parameters({"L2": upper, "L4": lower}).intervertebral


def test_anatomical_frames_are_used_in_place_of_the_local_axes():
    names = ["L1", "L2", "L3"]
    p = spine(names)                          # local axes all upright
    anat = {lv: _pose(Rotation.from_euler("y", -c, degrees=True).as_matrix(), [0, 0, 0])
            for lv, c in zip(names, [6.0, 0.0, -7.0])}
    s = spine_parameters(p, anat)
    assert s.cobb.deg == pytest.approx(13.0) and s.levels["L1"].coronal.deg == pytest.approx(6.0)
    assert spine_parameters(p).cobb.deg == pytest.approx(0.0, abs=1e-12)


def _tilted_in_plane(alpha, theta):
    """Axes tilted by theta within the vertical plane of orientation alpha (about its normal)."""
    a = np.radians(alpha)
    n = np.array([np.cos(a), -np.sin(a), 0.0])          # normal of the plane (h = (sin a, cos a, 0))
    return Rotation.from_rotvec(-np.radians(theta) * n).as_matrix()


@pytest.mark.parametrize("alpha", [90.0, 60.0, 0.0, 135.0])
def test_plane_of_maximum_curvature(alpha):
    Ru, Rl = _tilted_in_plane(alpha, 20.0), _tilted_in_plane(alpha, -10.0)
    a, c = plane_of_maximum_curvature(Ru, Rl)
    assert c == pytest.approx(30.0, abs=1e-6)
    assert min(abs(a - alpha), 180 - abs(a - alpha)) == pytest.approx(0.0, abs=1e-3)


def test_plane_of_maximum_curvature_of_a_frontal_curve_is_its_coronal_cobb():
    names = ["T8", "T9", "T10"]
    s = spine_parameters(spine(names, coronal=[9, 1, -8], x=[0, 4, 0]))
    assert s.plane_of_maximum_curvature.orientation.deg == pytest.approx(90.0, abs=1e-3)
    assert s.plane_of_maximum_curvature.cobb.deg == pytest.approx(s.cobb.deg, abs=1e-6)


def test_parameter_errors_wrap():
    names = ["T1", "T2", "T3"]
    e = spine_parameters(spine(names, axial=[179.0, 0.0, 0.0]))
    t = spine_parameters(spine(names, axial=[-179.0, 0.0, 0.0]))
    assert e.quarter_turn_deg == t.quarter_turn_deg == 0.0
    err = parameter_errors(e, t)
    assert err["levels.T1.axial"] == pytest.approx(-2.0)
    assert err["cobb"] == pytest.approx(0.0, abs=1e-9)


def test_sd_propagation_matches_monte_carlo():
    names = ["T12", "L1", "L2", "L3", "L4", "L5"]
    p = spine(names, coronal=[10, 2, -6, -9, -3, 0], sagittal=[-18, -10, 2, 12, 16, 20], axial=[6, 9, 4, 1, 0, 0],
              x=[0, 4, 8, 4, 0, 0])
    rng = np.random.default_rng(3)
    cov = {}
    for lv in names:
        L = rng.normal(0, 1, (6, 6)) * np.r_[[0.3] * 3, [0.4] * 3][:, None]
        cov[lv] = L @ L.T / 6 + np.diag([0.05] * 6)
    s = spine_parameters(p, covariances=cov)
    draws = []
    chol = {lv: np.linalg.cholesky(cov[lv]) for lv in names}
    for _ in range(300):
        q = {lv: pose_from_params(chol[lv] @ rng.normal(0, 1, 6), T) for lv, T in p.items()}
        d = spine_parameters(q)
        draws.append([d.levels["L1"].coronal.deg, d.lordosis_L1_L5.deg,
                      0.5 * (wrap(d.levels["L2"].axial.deg - d.levels["T12"].axial.deg)
                             + wrap(d.levels["L2"].axial.deg - d.levels["L3"].axial.deg)),
                      d.intervertebral["L1"].flexion.deg, d.intervertebral["L2"].axial.deg,
                      wrap(d.levels["T12"].coronal.deg - d.levels["L3"].coronal.deg)])
    mc = np.std(np.array(draws, float), axis=0, ddof=1)
    lin = [s.levels["L1"].coronal.sd, s.lordosis_L1_L5.sd, s.apical_axial_rotation.sd,
           s.intervertebral["L1"].flexion.sd, s.intervertebral["L2"].axial.sd, s.cobb.sd]
    assert (s.cobb.upper, s.cobb.lower, s.cobb.apex) == ("T12", "L3", "L2")
    np.testing.assert_allclose(lin, mc, rtol=0.15)


def test_posture_change():
    names = ["L1", "L2", "L3", "L4", "L5"]
    supine = spine(names, sagittal=[-10, -5, 0, 5, 10])
    standing = {lv: T.copy() for lv, T in supine.items()}
    refs = {"cervical": "C7", "thoracic": "T12", "lumbar": "L5"}
    ch = posture_change(standing, supine, refs)
    assert list(ch) == ["L1", "L2", "L3", "L4"]
    for c in ch.values():
        assert c.reference == "L5"
        np.testing.assert_allclose(c.change, 0.0, atol=1e-9)
    # L2 flexes 6° more standing (a turn about its own X): its relative rotation changes
    standing["L2"] = standing["L2"] @ _pose(Rotation.from_euler("x", 6.0, degrees=True).as_matrix(), [0, 0, 0])
    st_p, su_p = spine_parameters(standing), spine_parameters(supine)
    ch = posture_change(standing, supine, refs, standing_parameters=st_p, supine_parameters=su_p)
    assert ch["L2"].change[0] == pytest.approx(6.0, abs=1e-9)
    np.testing.assert_allclose(ch["L3"].change, 0.0, atol=1e-9)
    assert ch["L2"].intervertebral.flexion.deg == pytest.approx(6.0, abs=1e-9)
    assert ch["L1"].intervertebral.flexion.deg == pytest.approx(-6.0, abs=1e-9)


def test_sd_of_a_near_tie_end_vertebra_covers_the_other_choice():
    """Two candidates for the lower end 0.05° apart whose axial rotations differ by 6°:
    the draws choose either, so the apical rotation's SD covers both values."""
    names = ["T9", "T10", "T11", "T12", "L1"]
    p = spine(names, coronal=[10.0, 4.0, -2.0, -9.0, -8.95], axial=[0.0, 8.0, 14.0, 0.0, 6.0],
              x=[0.0, 5.0, 8.0, 3.0, 0.0])
    cov = {lv: np.diag([0.2, 0.2, 0.2, 0.1, 0.1, 0.1]) ** 2 for lv in names}
    s = spine_parameters(p, covariances=cov)
    assert (s.cobb.upper, s.cobb.lower) == ("T9", "T12")
    other = 14.0 - 0.5 * (0.0 + 6.0)                       # with L1 as the lower end
    assert abs(other - s.apical_axial_rotation.deg) < 1.96 * s.apical_axial_rotation.sd + 0.5
    assert s.apical_axial_rotation.sd > 1.0
    # the same spine with a clear lower end: the SD is the click noise's
    q = spine(names, coronal=[10.0, 4.0, -2.0, -9.0, -3.0], axial=[0.0, 8.0, 14.0, 0.0, 6.0], x=[0.0, 5.0, 8.0, 3.0, 0.0])
    assert spine_parameters(q, covariances=cov).apical_axial_rotation.sd < 0.4


def test_sd_of_a_rarely_switched_end_vertebra_stays_the_click_noises():
    """The lower end's tilt 0.6° from its neighbour's (the draws take the neighbour about
    2 % of the time, too rarely for a 95 % interval): the apical rotation's SD stays
    the click noise's; at 0.3° (about 14 % of the draws) it covers the other choice."""
    names = ["T9", "T10", "T11", "T12", "L1"]
    cov = {lv: np.diag([0.2, 0.2, 0.2, 0.1, 0.1, 0.1]) ** 2 for lv in names}

    def apical(gap):
        p = spine(names, coronal=[10.0, 4.0, -2.0, -9.0, -9.0 + gap], axial=[0.0, 8.0, 14.0, 0.0, 6.0],
                  x=[0.0, 5.0, 8.0, 3.0, 0.0])
        return spine_parameters(p, covariances=cov).apical_axial_rotation

    rare, often = apical(0.6), apical(0.3)
    assert rare.deg == often.deg == pytest.approx(14.0)
    assert rare.sd < 0.35
    assert 1.96 * often.sd > 3.0                            # 14 − (0 + 6) / 2 − 14 = −3 with L1


def test_the_draws_name_the_other_end_vertebrae_and_their_apical_rotation():
    """A lower end 0.05° from its neighbour: about half the draws take L1, which the
    curve lists with the apical rotation it gives; a clear lower end lists none."""
    names = ["T9", "T10", "T11", "T12", "L1"]
    cov = {lv: np.diag([0.2, 0.2, 0.2, 0.1, 0.1, 0.1]) ** 2 for lv in names}

    def cobb(lower_tilt, cov=cov):
        p = spine(names, coronal=[10.0, 4.0, -2.0, -9.0, lower_tilt], axial=[0.0, 8.0, 14.0, 0.0, 6.0],
                  x=[0.0, 5.0, 8.0, 3.0, 0.0])
        return spine_parameters(p, covariances=cov).cobb

    tie = cobb(-8.95)
    assert (tie.upper, tie.lower, tie.apex) == ("T9", "T12", "T11")
    assert 0.3 < tie.ends_share < 0.7
    (o,) = [o for o in tie.other_ends if o.lower == "L1"]
    assert (o.upper, o.apex) == ("T9", "T11")
    assert tie.ends_share + sum(x.share for x in tie.other_ends) <= 1.0 + 1e-12
    assert 0.3 < o.share < 0.7
    assert o.apical_deg == pytest.approx(14.0 - 0.5 * (0.0 + 6.0), abs=0.05)
    js = tie.to_json()
    assert js["ends_share"] == pytest.approx(tie.ends_share)
    assert js["other_ends"][0].keys() == {"upper", "lower", "apex", "share", "apical_axial_rotation_deg"}

    clear = cobb(-3.0)
    assert clear.ends_share > 0.99 and clear.other_ends == ()
    none = cobb(-8.95, cov=None)
    assert np.isnan(none.ends_share) and none.other_ends == ()
    assert none.to_json()["ends_share"] is None


def test_anatomical_frames_sources():
    from types import SimpleNamespace

    from spinereport.clinical import anatomical_frames

    F = _pose(np.eye(3), [1.0, 2.0, 3.0])
    models = {lv: SimpleNamespace(frame_ct=F) for lv in ("L1", "L2", "L3")}
    A = _pose(Rotation.from_euler("x", 20, degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    frames, src = anatomical_frames(models, {"L1": A})
    assert src == {"L1": "frames.json", "L2": "local frame", "L3": "local frame"}
    np.testing.assert_allclose(frames["L1"][:3, :3], A[:3, :3])           # local → model is a translation
    np.testing.assert_allclose(frames["L2"], np.eye(4))
    frames, src = anatomical_frames(models, {"L1": A}, compute=lambda m: F @ _pose(_rz(5.0), [0, 0, 0]))
    assert src["L2"] == "computed" and src["L1"] == "frames.json"
    np.testing.assert_allclose(frames["L2"][:3, :3], _rz(5.0), atol=1e-12)
