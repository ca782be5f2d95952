"""Pose covariances of the fits and their propagation (spinereport.uncertainty)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinereport.fitting import FitOptions, ViewData, pose_from_params, raster_factor, refine_vertebra
from spinereport.geometry import EOSView
from spinereport.models import VertebraModel
from spinereport.silhouette import outer_segments, outline_distances, outline_signed_distances
from spinereport.uncertainty import fit_covariance, propagate, robust_sd, sign_design_effect
from synthetic import blob_mesh, pose, sample_outline

SPACING = (0.5, 0.5)


@pytest.fixture(scope="module")
def blob():
    V, F = blob_mesh()
    model = VertebraModel("L3", V, F, np.eye(4))
    H, W = 640, 400
    cams = {v: EOSView(v, 1300.0, 987.0, (W - 1) / 2, H, SPACING) for v in ("frontal", "lateral")}
    T = pose([3, -4, 5], [2, -3, 160])
    segs = {v: outer_segments(c.project(model.world_vertices(T)), F, *model.edges, up=8) for v, c in cams.items()}
    return model, cams, T, segs


def test_residual_sd_of_half_normal_values():
    from spinereport.uncertainty import residual_sd

    rng = np.random.default_rng(0)
    d = np.abs(rng.normal(0, 0.4, 20000))
    assert residual_sd(d) == pytest.approx(0.4, rel=0.02)
    # the degrees of freedom a fit takes: 6 zero residuals of 40 do not lower it
    assert residual_sd(np.r_[np.zeros(6), d[:34]], parameters=6) == pytest.approx(residual_sd(d[:34]))
    assert np.isnan(residual_sd([])) and np.isnan(residual_sd([0.1, 0.2], parameters=2))


def test_robust_sd_of_half_normal_values():
    rng = np.random.default_rng(0)
    d = np.abs(rng.normal(0, 0.4, 20000))
    assert robust_sd(d) == pytest.approx(0.4, rel=0.03)
    # the smallest values left out: zeros of an exact fit do not lower it
    assert robust_sd(np.r_[np.zeros(6), d[:34]], drop=6) == pytest.approx(robust_sd(d[:34]))
    assert np.isnan(robust_sd([]))


def test_sign_design_effect():
    rng = np.random.default_rng(1)
    pts = np.c_[np.arange(300) * 0.5, np.zeros(300)]          # a line, 0.5 mm apart
    assert sign_design_effect(pts, rng.choice([-1.0, 1.0], 300)) == pytest.approx(1.0, abs=0.5)
    # signs constant over 5 mm stretches (10 points), independent between them
    blocks = np.repeat(rng.choice([-1.0, 1.0], 30), 10)
    e = sign_design_effect(pts, blocks)
    assert 5.0 < e < 15.0
    assert sign_design_effect(pts[:2], [1, 1]) == 1.0


def test_signed_distances_are_positive_outside_the_shadow(blob):
    model, cams, T, segs = blob
    cam = cams["frontal"]
    uv = cam.project(model.world_vertices(T))
    c = cam.project(T[:3, 3][None])[0]
    seg = segs["frontal"]
    mid = seg.mean(axis=1)
    out_dir = mid - c
    out_dir /= np.linalg.norm(out_dir, axis=1)[:, None]
    k = np.linspace(0, len(mid) - 1, 30).astype(int)
    outside, inside = mid[k] + 1.5 * out_dir[k], mid[k] - 0.3 * out_dir[k]
    pts = np.vstack([outside, inside])
    s = outline_signed_distances(uv, model.faces, *model.edges, pts, (0.5, 0.5))
    d = outline_distances(uv, model.faces, *model.edges, pts, (0.5, 0.5))
    np.testing.assert_allclose(np.abs(s), d)
    assert (s[:30] > 0).mean() > 0.9 and (s[30:] < 0).mean() > 0.9


def test_fit_covariance_matches_the_spread_of_refits(blob):
    """Monte-Carlo: 60 draws of 40 picks per view with 0.15 mm noise per axis, each fitted
    (Gauss–Newton from the truth); the predicted SD against the spread of the fits."""
    model, cams, T, segs = blob
    rng = np.random.default_rng(1)
    errs, sds = [], []
    for _ in range(60):
        views = [ViewData(v, c, sample_outline(segs[v], 40, rng, 0.3), SPACING) for v, c in cams.items()]
        fit = refine_vertebra(model, views, T, options=FitOptions(fine_nm=False))
        u = fit_covariance(model, views, fit.pose, picked=[40, 40], up=raster_factor(views, 0.09))
        e = np.r_[Rotation.from_matrix(fit.pose[:3, :3] @ T[:3, :3].T).as_euler("xyz", degrees=True),
                  fit.pose[:3, 3] - T[:3, 3]]
        errs.append(e)
        sds.append(u.sd)
        assert u.points == {"picked": 80} and u.design_effect == {"picked": 1.0}
        assert u.parameters["picked"] == pytest.approx(6.0)
    E, S = np.array(errs), np.array(sds)
    ratio = E.std(axis=0, ddof=1) / np.median(S, axis=0)
    assert ((ratio > 0.7) & (ratio < 1.3)).all(), ratio
    assert (np.abs(E) < 1.96 * S).mean() > 0.88
    assert u.residual_sd_mm["picked"] == pytest.approx(0.15, rel=0.35)


def test_image_points_are_a_group_of_their_own(blob):
    model, cams, T, segs = blob
    rng = np.random.default_rng(2)
    views = []
    for v, c in cams.items():
        picked = sample_outline(segs[v], 20, rng, 0.5)
        # dense "image" points with errors correlated along the outline
        dense = sample_outline(segs[v], 200, rng, 0.0)
        wobble = np.repeat(rng.normal(0, 0.3, 20), 10)[:, None]
        views.append(ViewData(v, c, np.vstack([picked, dense + wobble]), SPACING))
    u = fit_covariance(model, views, T, picked=[20, 20], up=raster_factor(views, 0.09))
    assert set(u.points) == {"picked", "image frontal", "image lateral"}
    assert u.points["image frontal"] == 200
    assert u.design_effect["image frontal"] > 2.0
    assert sum(u.parameters.values()) == pytest.approx(6.0)
    with pytest.raises(ValueError, match="count per view"):
        fit_covariance(model, views, T, picked=[20], up=4)


def test_propagate_a_linear_function_exactly():
    base = {"A": pose([0, 0, 0], [0, 0, 0]), "B": pose([0, 0, 0], [10, 0, 0])}
    cov = {"A": np.diag([1, 2, 3, 4, 5, 6.0]), "B": np.diag([6, 5, 4, 3, 2, 1.0])}

    def f(ps):                                   # tx of A plus twice tz of B
        return ps["A"][0, 3] + 2 * ps["B"][2, 3]

    C = propagate(f, base, cov)
    assert C.shape == (1, 1) and C[0, 0] == pytest.approx(4 + 4 * 1.0)
    # a level without a covariance that the function depends on: NaN; one it ignores: fine
    assert np.isnan(propagate(f, base, {"A": cov["A"]})[0, 0])
    assert propagate(lambda ps: ps["A"][0, 3], base, {"A": cov["A"]})[0, 0] == pytest.approx(4.0)


def test_propagate_wraps_periodic_outputs():
    # an angle near 180°: central differences straddle the wrap
    T = pose([0, 0, 179.995], [0, 0, 0])
    cov = {"A": np.diag([0, 0, 1.0, 0, 0, 0])}

    def heading(ps):
        R = ps["A"][:3, :3]
        return np.degrees(np.arctan2(R[1, 0], R[0, 0]))

    C = propagate(heading, {"A": T}, cov, periods=360.0)
    assert C[0, 0] == pytest.approx(1.0, rel=1e-6)
    assert pose_from_params(np.zeros(6), T) == pytest.approx(T)


def test_an_intensity_match_adds_its_curvature():
    from spinereport.results import ImageMatch, LevelResult
    from spinereport.uncertainty import PoseUncertainty, with_image_match

    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    picked = PoseUncertainty(A @ A.T + 0.5 * np.eye(6), points={"picked": 40})
    B = rng.normal(size=(6, 6))
    C = B @ B.T + np.eye(6)
    match = ImageMatch(source="mesh", refined=True, curvature=C)
    r = LevelResult("L3", "ok", pose=np.eye(4), image_refined=True, image_method="intensity", image_match=match)
    u = with_image_match(picked, r)
    np.testing.assert_allclose(u.cov, np.linalg.inv(np.linalg.inv(picked.cov) + C), rtol=1e-9)
    assert np.all(u.sd < picked.sd) and u.points == {"picked": 40}
    # a centre-only level: the curvature alone
    u0 = with_image_match(PoseUncertainty.unknown(), r)
    np.testing.assert_allclose(u0.cov, np.linalg.inv(C), rtol=1e-9)
    # an edge refit, a match not taken, or no curvature: as it was
    for other in (LevelResult("L3", "ok", pose=np.eye(4), image_refined=True, image_method="edges",
                              image_match=match),
                  LevelResult("L3", "ok", pose=np.eye(4), image_match=ImageMatch(refined=False, curvature=C)),
                  LevelResult("L3", "ok", pose=np.eye(4), image_refined=True, image_method="intensity",
                              image_match=ImageMatch(refined=True))):
        assert with_image_match(picked, other) is picked


def test_held_turns_take_the_other_fits_variance_and_move_the_rest():
    """A linear match ``y = θ + e`` minimised with its weights ``Σ⁻¹`` while ``θ_h`` is
    held at another fit's estimate: the errors of many draws against the covariance."""
    from spinereport.uncertainty import PoseUncertainty, with_held_turns

    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    S = A @ A.T + 0.3 * np.eye(6)                       # the match's nominal covariance
    factors = np.array([2.0, 1.5, 1.0, 3.0, 1.2, 1.0])  # its errors' true variance / nominal
    V = np.diag([0.04, 0.09, 1.0, 1.0, 1.0, 1.0])       # the other fit's
    h, f = np.array([0, 1]), np.arange(2, 6)
    f2 = np.sqrt(factors)
    n = 200000
    e = rng.multivariate_normal(np.zeros(6), S * f2[:, None] * f2[None, :], size=n)
    eh = rng.multivariate_normal(np.zeros(2), V[np.ix_(h, h)], size=n)
    H = np.linalg.inv(S)
    # minimise (y - θ)ᵀ H (y - θ) over θ_f with θ_h = truth + eh (truth 0, y = e)
    err = np.zeros((n, 6))
    err[:, h] = eh
    err[:, f] = e[:, f] - (np.linalg.solve(H[np.ix_(f, f)], H[np.ix_(f, h)]) @ (eh - e[:, h]).T).T
    u = with_held_turns(PoseUncertainty(S), PoseUncertainty(V), [1, 0], factors=factors, held_factors=1.0)
    np.testing.assert_allclose(u.cov, np.cov(err.T), rtol=0.02, atol=0.005 * np.sqrt(np.outer(u.sd, u.sd)).max())
    np.testing.assert_allclose(u.image_scale, [1.0, 1.0, 1.0, 3.0, 1.2, 1.0])
    # nothing held, or the other fit unknown: the match's own, scaled
    for other, comps in ((PoseUncertainty(V), []), (PoseUncertainty.unknown(), [0])):
        np.testing.assert_allclose(with_held_turns(PoseUncertainty(S), other, comps, factors=factors).cov,
                                   S * f2[:, None] * f2[None, :], rtol=1e-12)


def test_models_from_a_thick_sliced_ct_widen_the_sds_by_kind_of_fit():
    """Only models from a CT of thick slices take the models' factors; the reference, a
    level with clicks and a centre-only level each take their own kind's."""
    from types import SimpleNamespace

    from spinereport.uncertainty import THICK_CT_MODELS_FACTOR, models_factor

    def picks(n):
        return {v: SimpleNamespace(contour=np.zeros((n, 2))) for v in ("frontal", "lateral")}

    def case(spacing, centres=False):
        n = 0 if centres else 20
        return SimpleNamespace(models_ct_spacing_mm=spacing, modality="conventional",
                               references={"thoracic": "T12", "lumbar": "L5"},
                               points={lv: picks(n) for lv in ("L3", "L5", "T12")})

    for spacing in (None, (0.7, 0.7, 0.8), (1.5, 1.5, 1.5)):
        np.testing.assert_array_equal(models_factor(case(spacing), "L5"), np.ones(6))
        np.testing.assert_array_equal(models_factor(case(spacing, centres=True), "L3"), np.ones(6))
    for level, centres, kind in (("L5", False, "reference"), ("T12", True, "reference"), ("L3", False, "clicks"),
                                 ("L3", True, "centres")):
        want = np.maximum(THICK_CT_MODELS_FACTOR["conventional", kind], 1.0)
        np.testing.assert_allclose(models_factor(case((0.7, 0.7, 2.5), centres), level), want)
