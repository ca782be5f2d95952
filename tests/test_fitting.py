import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinereport.fitting import PoseCost, ViewData, contour_angle_start, fit_vertebra, pose_from_params
from spinereport.pipeline import _views


def test_pose_from_params_rotates_about_the_local_origin():
    base = np.eye(4)
    base[:3, 3] = [10.0, 20.0, 30.0]
    T = pose_from_params([0, 0, 90, 1, 2, 3], base)
    np.testing.assert_allclose(T[:3, 3], [11, 22, 33])          # origin only translated
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_active_sets_give_the_full_models_value(lumbar_eos_case):
    case, acq = lumbar_eos_case
    views = _views(case, acq, "L3")
    full = PoseCost(case.models["L3"], views, up=4)
    active = PoseCost(case.models["L3"], views, up=4, active_deg=4.0)
    base = case.truth["L3"]
    full.set_base(base)
    active.set_base(base)
    rng = np.random.default_rng(0)
    for scale in (0.5, 2.0, 8.0):            # the last is outside the active turn: full model
        for _ in range(4):
            p = np.r_[rng.normal(0, scale, 3), rng.normal(0, 1.0, 3)]
            assert active(p) == pytest.approx(full(p), abs=1e-12)


@pytest.mark.parametrize("which", ["lumbar_eos_case", "lumbar_conv_case"])
def test_a_cost_without_a_base_builds_its_active_sets_where_it_is_evaluated(which, request):
    # A cost evaluated before any set_base (the pipeline's final D_mean) must not use
    # sets built at its default base, the world origin: for a pinhole camera the beam
    # there is turned away from the beam through the vertebra.
    case, acq = request.getfixturevalue(which)
    for lv in ("L2", "L4"):
        views = _views(case, acq, lv)
        T = case.truth[lv]
        full = PoseCost(case.models[lv], views, up=4).per_view(T)
        assert np.isfinite(full).all()
        active = PoseCost(case.models[lv], views, up=4, active_deg=4.0).per_view(T)
        np.testing.assert_allclose(active, full, atol=1e-12)
        # Same at a pose turned a little from the identity (within the active turn of the
        # default base) and 200 mm up the spine: the sets follow the pose evaluated.
        U = np.eye(4)
        U[:3, :3] = Rotation.from_euler("xyz", [1.0, -1.0, 0.5], degrees=True).as_matrix()
        U[:3, 3] = T[:3, 3] + [0.0, 0.0, 200.0]
        full = PoseCost(case.models[lv], views, up=4).per_view(U)
        active = PoseCost(case.models[lv], views, up=4, active_deg=4.0).per_view(U)
        np.testing.assert_allclose(active, full, atol=1e-12)


def test_a_shared_active_cache_is_reused_nearby_and_gives_the_same_values(lumbar_eos_case):
    case, acq = lumbar_eos_case
    views = _views(case, acq, "L3")
    model, base = case.models["L3"], case.truth["L3"]
    cache = {}
    first = PoseCost(model, views, up=4, active_deg=4.0, active_cache=cache)
    first.set_base(base)
    near = PoseCost(model, views, up=4, active_deg=4.0, active_cache=cache)
    near.set_base(pose_from_params([0.5, -0.3, 0.2, 0.4, 0.0, -0.2], base))
    assert near._active is first._active                       # reused, not rebuilt
    far = PoseCost(model, views, up=4, active_deg=4.0, active_cache=cache)
    far.set_base(pose_from_params([0.0, 0.0, 3.0, 0.0, 0.0, 0.0], base))
    assert far._active is not first._active                    # turned too far: its own sets
    other = PoseCost(case.models["L4"], _views(case, acq, "L4"), up=4, active_deg=4.0, active_cache=cache)
    other.set_base(case.truth["L4"])
    assert other._active is not first._active                  # another model never shares
    alone = PoseCost(model, views, up=4, active_deg=4.0)
    alone.set_base(near.base)
    full = PoseCost(model, views, up=4)
    full.set_base(near.base)
    rng = np.random.default_rng(1)
    for _ in range(6):
        p = np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.5, 3)]
        assert near(p) == pytest.approx(alone(p), abs=1e-12) == pytest.approx(full(p), abs=1e-12)



@pytest.mark.parametrize("axis, angle", [(1, 20.0), (1, -25.0), (0, -15.0), (0, 20.0)])
def test_contour_angles_read_in_plane_turns(lumbar_eos_case, axis, angle):
    """Picked points of a model turned in the frontal plane (about Y) or the sagittal
    plane (about X) give roughly that turn: a start, not an answer (the principal axis
    of 40 points is itself uncertain by several degrees)."""
    from synthetic import sample_outline
    from spinereport.silhouette import outer_segments

    case, acq = lumbar_eos_case
    m = case.models["L4"]
    start = np.eye(4)
    start[:3, 3] = case.truth["L4"][:3, 3]
    rot = [0.0, 0.0, 0.0]
    rot[axis] = angle
    true = start.copy()
    true[:3, :3] = Rotation.from_euler("xyz", rot, degrees=True).as_matrix()
    E, EF = m.edges
    rng = np.random.default_rng(1)
    views = []
    for v in ("frontal", "lateral"):
        seg = outer_segments(acq.cameras[v].project(m.world_vertices(true)), m.faces, E, EF)
        views.append(ViewData(v, acq.cameras[v], sample_outline(seg, 40, rng), case.spacing_mm))
    p = contour_angle_start(m, views, start)
    assert abs(p[axis] - angle) < 12.0, p
    assert abs(p[axis] - angle) < abs(angle) / 2         # much nearer than the zero start


def test_fit_reports_its_work(lumbar_eos_case):
    case, acq = lumbar_eos_case
    from spinereport.pipeline import _start

    start, _ = _start(case, acq, "L5")
    r = fit_vertebra(case.models["L5"], _views(case, acq, "L5"), start)
    assert r.evaluations == sum(r.stage_evaluations.values())
    assert set(r.stage_evaluations) == {"starts", "coarse", "fine_gn", "fine"}
    assert min(r.stage_evaluations.values()) > 0
    # the optimum is at least as good as the truth for the picked points, and near it
    full = PoseCost(case.models["L5"], _views(case, acq, "L5"), up=4)
    assert r.d_mean_mm <= sum(full.per_view(case.truth["L5"])) + 1e-9
    # the reported terms are the whole model's D_mean at the optimum, with the hole test
    assert r.d_mean_views_mm == tuple(full.per_view(r.pose))
    dR = Rotation.from_matrix(r.pose[:3, :3] @ case.truth["L5"][:3, :3].T).magnitude()
    assert np.degrees(dR) < 1.5 and np.linalg.norm(r.pose[:3, 3] - case.truth["L5"][:3, 3]) < 1.5


def test_linearised_cost_has_the_gradient_of_d_mean(lumbar_eos_case):
    """PoseCost.linearised differentiates D_mean: its gradient Σ w J matches central
    differences of the cost itself in every parameter (deg and mm). D_mean is only
    piecewise smooth (silhouette edges flip as the model turns), so the differences are
    averaged over steps of 0.002–0.016."""
    case, acq = lumbar_eos_case
    views = _views(case, acq, "L3")
    cost = PoseCost(case.models["L3"], views, up=2, active_deg=4.0)
    cost.set_base(case.truth["L3"])
    x = np.array([0.3, -0.2, 0.4, 0.2, -0.1, 0.15])
    d, J, w = cost.linearised(x)
    assert (w * d).sum() == pytest.approx(cost(x), abs=1e-12)
    g = J.T @ w
    fd = np.mean([[(cost(x + h * e) - cost(x - h * e)) / (2 * h) for e in np.eye(6)]
                  for h in (0.002, 0.004, 0.008, 0.016)], axis=0)
    np.testing.assert_allclose(g, fd, atol=0.1 * np.abs(fd).max())
    assert np.linalg.norm(g - fd) < 0.15 * np.linalg.norm(fd)


def test_gauss_newton_stage_lowers_d_mean_to_near_the_optimum(lumbar_eos_case):
    """From a pose 1° and 1 mm off, the reweighted Gauss–Newton steps alone bring D_mean to
    within a few hundredths of a millimetre of the full fit's, in a few dozen evaluations."""
    from spinereport.fitting import _irls, pose_from_params
    from spinereport.pipeline import _start

    case, acq = lumbar_eos_case
    views = _views(case, acq, "L4")
    full = fit_vertebra(case.models["L4"], views, _start(case, acq, "L4")[0])
    cost = PoseCost(case.models["L4"], views, up=2, active_deg=4.0)
    off = pose_from_params([1.0, -1.0, 1.0, 1.0, -1.0, 0.5], full.pose)
    cost.set_base(off)
    f0 = cost(np.zeros(6))
    pose, f, H = _irls(cost, off)
    assert f < f0 - 0.05
    assert f < full.d_mean_mm + 0.03
    assert cost.evaluations < 80
    assert np.all(np.linalg.eigvalsh(H) > -1e-9)


def test_a_refit_without_its_exact_value_ends_at_the_same_pose(lumbar_eos_case):
    from spinereport.fitting import FitOptions, refine_vertebra

    case, acq = lumbar_eos_case
    views = _views(case, acq, "L3")
    start = pose_from_params([0.5, -0.5, 0.5, 0.3, -0.3, 0.2], case.truth["L3"])
    opts = FitOptions(fine_nm=False, gn_tol_mm=1e-4)
    exact = refine_vertebra(case.models["L3"], views, start, options=opts)
    quick = refine_vertebra(case.models["L3"], views, start, options=opts, exact_value=False)
    np.testing.assert_array_equal(quick.pose, exact.pose)
    assert quick.d_mean_views_mm == () and len(exact.d_mean_views_mm) == 2
    # the search's value leaves out the hole test, which can only lengthen a distance
    assert quick.d_mean_mm <= exact.d_mean_mm + 1e-12


def test_the_setup_warm_up_fits_its_ellipsoid_in_both_geometries():
    """``make setup`` compiles the kernels by fitting an ellipsoid (spinereport.warm); the
    fits find it again from 1.7 mm off, in both camera models."""
    from spinereport.warm import warm_up

    errors = warm_up()
    assert len(errors) == 2 and max(errors) < 0.2


@pytest.mark.parametrize("which", ["lumbar_eos_case", "lumbar_conv_case"])
def test_the_compiled_linearisation_is_the_step_by_step_one(which, request):
    # PoseCost.linearised without the hole test runs one compiled chain; it must give
    # the numbers of projecting, finding the outline and differentiating step by step.
    from spinereport import _kernels as K
    from spinereport.geometry import posed_rational
    from spinereport.silhouette import outline_nearest

    case, acq = request.getfixturevalue(which)
    lv = "L3"
    views = _views(case, acq, lv)
    T = pose_from_params([1.5, -2.0, 3.0, 0.4, -0.3, 0.5], case.truth[lv])
    cost = PoseCost(case.models[lv], views, up=3, holes=False)
    cost.set_base(T)
    x = np.array([0.2, -0.1, 0.3, 0.05, 0.0, -0.05])
    d, J, w = cost.linearised(x, step=1e-3)
    pose = pose_from_params(x, T)
    stepped = []
    for k in range(6):
        pk = x.copy()
        pk[k] += 1e-3
        stepped.append(pose_from_params(pk, T))
    ds, Js = [], []
    for v in views:
        m = case.models[lv]
        V = np.ascontiguousarray(m.vertices, dtype=np.float64)
        uv = K.project_rational(V, *posed_rational(v.camera, pose))
        scale = (v.spacing_mm[1], v.spacing_mm[0])
        dd, vert, t = outline_nearest(uv, m.faces, *m.edges, v.contour, scale, up=3, holes=False)
        As = np.array([posed_rational(v.camera, P)[0] for P in stepped])
        Bs = np.array([posed_rational(v.camera, P)[1] for P in stepped])
        Js.append(K.nearest_jacobian(V, uv, vert.astype(np.int64), t, As, Bs, np.ascontiguousarray(v.contour, dtype=float),
                                     float(scale[0]), float(scale[1]), 1e-3))
        ds.append(dd)
    assert np.array_equal(d, np.concatenate(ds))
    assert np.array_equal(J, np.vstack(Js))
    assert np.abs(J).sum() > 0 and w.sum() == pytest.approx(len(views))
