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
    assert set(r.stage_evaluations) == {"starts", "coarse", "fine"}
    # the optimum is at least as good as the truth for the picked points, and near it
    full = PoseCost(case.models["L5"], _views(case, acq, "L5"), up=4)
    assert r.d_mean_mm <= sum(full.per_view(case.truth["L5"])) + 1e-9
    dR = Rotation.from_matrix(r.pose[:3, :3] @ case.truth["L5"][:3, :3].T).magnitude()
    assert np.degrees(dR) < 1.5 and np.linalg.norm(r.pose[:3, 3] - case.truth["L5"][:3, 3]) < 1.5
