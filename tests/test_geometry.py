import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from spinereport.geometry import EOSView, PinholeView, dlt, triangulate
from synthetic import conventional_cameras, panel_markers


def eos(view, H=1000, c=100.0, spacing=(0.2, 0.25)):
    return EOSView(view, 1300.0, 987.0, c, H, spacing)


def test_eos_frontal_by_hand():
    # X = 10, Y = 13, Z = 50: column = 100 + 1300 * 10 / 1000 / 0.25 = 152; row = 999 - 50 / 0.2 = 749
    uv = eos("frontal").project([[10.0, 13.0, 50.0]])
    np.testing.assert_allclose(uv, [[152.0, 749.0]], atol=1e-12)


def test_eos_lateral_by_hand():
    # lateral: column = c + SDD * Y / (d + X) / s_col, X = 13 -> d + X = 1000
    uv = eos("lateral").project([[13.0, -10.0, 0.0]])
    np.testing.assert_allclose(uv, [[100.0 - 52.0, 999.0]], atol=1e-12)


def test_eos_is_parallel_vertically():
    cam = eos("frontal")
    near, far = cam.project([[0, -300.0, 80.0], [0, 300.0, 80.0]])
    assert near[1] == far[1]                    # no vertical magnification
    a, b = cam.project([[20, -300.0, 80.0], [20, 300.0, 80.0]])
    assert a[0] - 100 > b[0] - 100 > 0           # horizontal fan: nearer the source, larger


def test_eos_bad_view():
    with pytest.raises(ValueError, match="frontal"):
        EOSView("oblique", 1300, 987, 0, 10, (1, 1))


def test_pinhole_by_hand():
    P = np.array([[2.0, 0, 0, 1], [0, 3.0, 0, 2], [0, 0, 1.0, 4]])
    np.testing.assert_allclose(PinholeView(P).project([[1.0, 2.0, 0.0]]), [[0.75, 2.0]])
    assert PinholeView(P).depth([[0, 0, 1.0]])[0] == 5.0


def _normalised(P):
    P = P / np.linalg.norm(P[2, :3])
    return P * np.sign(P[2, 3])


@pytest.mark.parametrize("view", ["frontal", "lateral"])
def test_dlt_recovers_matrix_without_noise(view):
    cam = conventional_cameras()[view]
    m = panel_markers()
    X = np.array(list(m.values()))
    res = dlt(X, cam.project(X), ids=list(m))
    np.testing.assert_allclose(_normalised(res.camera.P), _normalised(cam.P), rtol=1e-6, atol=1e-6)
    assert res.rms_px < 1e-6


def test_dlt_with_marker_noise():
    rng = np.random.default_rng(1)
    cam = conventional_cameras()["frontal"]
    X = np.array(list(panel_markers().values()))
    truth = cam.project(X)
    res = dlt(X, truth + rng.normal(0, 0.3, truth.shape))
    assert res.rms_px < 0.5
    # and the camera it found projects the markers near their true images
    assert np.sqrt(((res.camera.project(X) - truth) ** 2).sum(1).mean()) < 0.5


def test_dlt_too_few_markers():
    X = np.array(list(panel_markers().values()))[:5]
    with pytest.raises(ValueError, match="at least 6"):
        dlt(X, np.zeros((5, 2)))


def test_dlt_coplanar_markers():
    X = np.array([v for k, v in panel_markers().items() if k.startswith("A")])
    with pytest.raises(ValueError, match="coplanar"):
        dlt(X, np.random.default_rng(0).uniform(0, 100, (len(X), 2)))


def test_dlt_refuses_a_singular_camera():
    # markers matched to blobs along one detector row: the exact solution is an affine
    # map that sends all space to that row, which no X-ray source does
    X = np.array(list(panel_markers().values()))
    with pytest.raises(ValueError, match="singular"):
        dlt(X, np.c_[300.0 + 0.5 * X[:, 0], np.full(len(X), 250.0)])


def _cams(kind):
    if kind == "eos":
        return [eos("frontal"), eos("lateral")]
    c = conventional_cameras()
    return [c["frontal"], c["lateral"]]


@pytest.mark.parametrize("kind", ["eos", "conventional"])
@settings(max_examples=40, deadline=None)
@given(x=st.floats(-150, 150), y=st.floats(-150, 150), z=st.floats(1, 180))
def test_project_then_triangulate_returns_the_point(kind, x, y, z):
    cams = _cams(kind)
    X = np.array([x, y, z])
    tri = triangulate(cams, [c.project(X[None])[0] for c in cams], (0.2, 0.25))
    np.testing.assert_allclose(tri.point, X, atol=1e-6)
    assert tri.residual_mm < 1e-6


def test_triangulation_residual_flags_rays_that_miss():
    cams = _cams("eos")
    X = np.array([5.0, -3.0, 100.0])
    f, lat = (c.project(X[None])[0] for c in cams)
    tri = triangulate(cams, [f, lat + [0.0, 60.0]], (0.2, 0.25))   # 12 mm apart in height
    assert tri.residual_mm > 3.0


def test_triangulate_rejects_nan():
    with pytest.raises(ValueError, match="finite"):
        triangulate(_cams("eos"), [[np.nan, 1.0], [1.0, 1.0]])


@pytest.mark.parametrize("kind", ["eos", "conventional"])
def test_posed_rational_projection_is_the_cameras_own(kind):
    """The hot path folds the pose into the camera's rational form; it must project as
    ``camera.project`` of the posed points does."""
    from scipy.spatial.transform import Rotation

    from spinereport._kernels import project_rational
    from spinereport.geometry import posed_rational

    rng = np.random.default_rng(3)
    V = rng.uniform(-30, 30, (200, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [12.0, -7.0, 25.0], degrees=True).as_matrix()
    T[:3, 3] = [15.0, -20.0, 90.0]
    for cam in _cams(kind):
        want = cam.project(V @ T[:3, :3].T + T[:3, 3])
        np.testing.assert_allclose(project_rational(V, *posed_rational(cam, T)), want, atol=1e-9)


@pytest.mark.parametrize("kind", ["eos", "conventional"])
def test_ray_affine_runs_along_the_rays_and_the_beam_cosines_use_it(kind):
    from spinereport._kernels import beam_cosines

    rng = np.random.default_rng(5)
    P = rng.uniform(-150, 150, (50, 3))
    for cam in _cams(kind):
        M, o = cam.ray_affine()
        v = P @ M.T + o
        np.testing.assert_allclose(v / np.linalg.norm(v, axis=1, keepdims=True), cam.ray_direction(P), atol=1e-12)
        # rays pass through the point and project onto it: a step along one stays on its pixel
        np.testing.assert_allclose(cam.project(P + 5.0 * cam.ray_direction(P)), cam.project(P), atol=1e-9)
        n = rng.normal(size=(50, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        t = rng.uniform(-50, 50, 3)
        want = ((n @ R.T) * cam.ray_direction(P @ R.T + t)).sum(axis=1)
        np.testing.assert_allclose(beam_cosines(n, np.ascontiguousarray(P), R, t, M, o), want, atol=1e-12)


def test_face_frames_are_numpys_normals_and_centroids_to_the_bit():
    # the active sets are built from them; the same numbers keep fits reproducible
    import trimesh

    from spinereport._kernels import face_frames

    m = trimesh.creation.icosphere(subdivisions=3, radius=17.0)
    rng = np.random.default_rng(8)
    V = np.asarray(m.vertices) * [1.0, 0.6, 1.4] + rng.normal(scale=0.3, size=m.vertices.shape) + [3.0, -40.0, 900.0]
    F = np.vstack([np.asarray(m.faces, dtype=np.int64), [[0, 0, 1]]])          # and a degenerate one
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    got_n, got_c = face_frames(V, F)
    assert np.array_equal(got_n, n)
    assert np.array_equal(got_c, tri.mean(axis=1))
