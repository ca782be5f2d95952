"""Endplate planes fitted to a thick-slice CT (ctendplates)."""
import numpy as np
import pytest
from scipy import ndimage
from scipy.special import ndtr

from spinereport.ctendplates import ct_endplates, fit_endplate


def _rot_x(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _body_ct(tilt_deg, *, spacing=(0.7, 0.7, 2.5), radius=15.0, half_height=10.0, shell=0.4, endplate=0.7,
             cancellous=180.0, soft=40.0, cortical=1200.0, noise=15.0, seed=0, centre_z=0.0, arch=False):
    """A vertebral body (a cylinder tilted ``tilt_deg`` about X, centred ``centre_z`` mm up) on a thick-slice grid: each
    voxel samples its slice's profile (the slice's box and a Gaussian of 0.25 mm along z)
    every 1/16 mm, blurred in-plane by half a pixel, with noise. The endplates' cortex is
    thicker than the wall's, as in a vertebra. ``arch``: a block behind the body, as the
    posterior elements are (a front and a back for the anatomical axes)."""
    spacing = np.asarray(spacing, float)
    n = np.ceil(2 * np.array([radius + 10, radius + (22 if arch else 10), half_height + 14]) / spacing).astype(int)
    origin = -spacing * (n - 1) / 2
    A = np.eye(4)
    A[:3, :3] = np.diag(spacing)
    A[:3, 3] = origin
    R = _rot_x(tilt_deg)
    W, sz = spacing[2], 0.25
    u = np.arange(-W / 2 - 3 * sz, W / 2 + 3 * sz + 1e-9, 1.0 / 16)
    w = ndtr((u + W / 2) / sz) - ndtr((u - W / 2) / sz)
    w /= w.sum()
    hu = np.zeros(n)
    grid = np.stack(np.meshgrid(*[origin[k] + spacing[k] * np.arange(n[k]) for k in range(3)],
                                indexing="ij"), -1)
    for uk, wk in zip(u, w):
        P = (grid + np.array([0.0, 0.0, uk - centre_z])) @ R   # body coordinates (P R = R^T P)
        dr = radius - np.hypot(P[..., 0], P[..., 1])
        dz = half_height - np.abs(P[..., 2])
        inside = (dr > 0) & (dz > 0)
        cortex = inside & np.where(dz < dr, dz < endplate, dr < shell)
        if arch:                                        # solid cortical-free block, 6 x 16 x 12 mm
            block = (np.abs(P[..., 0]) < 3) & (P[..., 1] < -radius + 1) & (P[..., 1] > -radius - 15) \
                & (np.abs(P[..., 2]) < 6)
            inside |= block
        hu += wk * (np.where(inside, cancellous - soft, 0.0) + np.where(cortex, cortical - cancellous, 0.0))
    label = ndimage.binary_dilation(hu > 0.5 * (cancellous - soft))
    hu = soft + ndimage.gaussian_filter(hu, (0.5, 0.5, 0.0))
    hu += np.random.default_rng(seed).normal(0.0, noise, hu.shape)
    return hu.astype(np.float32), A, label, R, half_height


def _turned(n, deg, axis):
    a = np.radians(deg)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return n * np.cos(a) + np.cross(axis, n) * np.sin(a) + axis * (axis @ n) * (1 - np.cos(a))


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.mark.parametrize("tilt", [0.5, 4.0, 9.0])
def test_both_endplates_come_back_from_planes_turned_and_shifted(tilt):
    """Starting 3° and 4° off the true planes and a millimetre away along them, the fit
    finds each endplate's normal within 0.5° on 2.5 mm slices, with its own cortex (0.7 mm,
    the wall's 0.4 mm)."""
    hu, A, label, R, h = _body_ct(tilt)
    z = R[:, 2]
    starts = []
    for sign, deg, axis in ((1, 3.0, (1, 0, 0)), (-1, 4.0, (0.6, 0.8, 0))):
        n_true = sign * z
        starts.append((sign * h * z + 1.0 * n_true, _turned(n_true, deg, axis)))
    cranial, caudal = ct_endplates(hu, A, label, None, starts, np.zeros(3), 15.0, blur_mm=0.35)
    assert cranial and caudal, (cranial.reason, caudal.reason)
    assert _angle(cranial.normal, z) < 0.5
    assert _angle(caudal.normal, -z) < 0.5
    assert abs((cranial.point - h * z) @ z) < 0.5 and abs((caudal.point + h * z) @ z) < 0.5
    assert cranial.inside_hu == pytest.approx(180.0, abs=25.0)
    assert cranial.outside_hu == pytest.approx(40.0, abs=15.0)


def test_a_plane_without_bone_is_not_fitted():
    rng = np.random.default_rng(1)
    P = rng.uniform(-10, 10, (2000, 3))
    fit = fit_endplate(P, rng.normal(40.0, 10.0, 2000), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                       slice_axis=np.array([0.0, 0.0, 1.0]), slice_mm=2.5, blur_mm=0.35, soft_hu=40.0)
    assert not fit and "HU above the soft tissue" in fit.reason
    assert not np.isfinite(fit.normal).any()


def test_too_few_voxels_about_an_endplate_is_said():
    hu, A, label, R, h = _body_ct(2.0)
    far = ((np.array([0.0, 0.0, 80.0]), R[:, 2]), (-h * R[:, 2], -R[:, 2]))
    cranial, caudal = ct_endplates(hu, A, label, None, far, np.zeros(3), 15.0, blur_mm=0.35)
    assert not cranial and "too few voxels" in cranial.reason
    assert caudal


def test_a_thick_sliced_vertebra_gets_its_z_from_the_ct():
    """``spinereport models``' level builder on 2.5 mm slices: Z comes from the endplates
    fitted to the CT (``z_source``), within half a degree of the body's axis."""
    from spinereport.axes import axis_angles_deg
    from spinereport.ctmodels import build_level

    hu, A, label, R, _ = _body_ct(3.0, arch=True)
    out = build_level(hu, A, label, "T6")
    assert out.status == "ok", out.reason
    q = out.checks.axes_quality
    assert q["z_source"] == "ct"
    assert q["z_ct_contrast_hu"] == pytest.approx(140.0, abs=25.0) and 10.0 < q["z_ct_rms_hu"] < 30.0
    assert 0.0 < q["z_ct_turn_deg"] < 12.0
    assert _angle(out.anatomical[:3, 2], R[:, 2]) < 0.5
    assert axis_angles_deg(out.anatomical[:3, :3], R).max() < 1.0


def test_a_failed_endplate_fit_leaves_the_surface_axes(monkeypatch):
    """The endplates' fit is a refinement: if it raises, the level is still built, with
    the surface's axes and the reason in its checks."""
    from spinereport import ctmodels

    def broken(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(ctmodels, "axes_from_ct", broken)
    hu, A, label, R, _ = _body_ct(3.0, arch=True)
    out = ctmodels.build_level(hu, A, label, "T6")
    assert out.status == "ok", out.reason
    assert out.checks.axes_quality["z_source"] == "surface: the endplates' fit to the CT failed (SVD did not converge)"
    assert np.isfinite(out.anatomical).all()


def test_an_endplate_whose_bone_barely_stands_out_is_refused():
    """Cancellous bone 20 HU above the disc (osteoporotic bone against a real disc): the
    best plane allowed is pressed against the contrast's floor, and no plane is given."""
    hu, A, label, R, h = _body_ct(4.0, cancellous=60.0, cortical=400.0)
    z = R[:, 2]
    starts = ((h * z, z), (-h * z, -z))
    for fit in ct_endplates(hu, A, label, None, starts, np.zeros(3), 15.0, blur_mm=0.35):
        assert not fit and "is at the 30 HU floor" in fit.reason, fit.reason


def _tilted_top_cylinder(tilt_deg):
    """A body (cylinder, radius 15 mm, 20 mm tall, about Z) whose top endplate, rim
    included, is sheared to a plane tilted ``tilt_deg`` about X, and a separate block
    10 mm behind it at the endplate's height (an arch's stand-in)."""
    import trimesh

    cyl = trimesh.creation.cylinder(radius=15.0, height=20.0, sections=64).subdivide_to_size(1.5)
    V = cyl.vertices.copy()
    t = np.tan(np.radians(tilt_deg))
    top = V[:, 2] > 10.0 - 1e-6
    V[top, 2] += t * V[top, 1]
    block = trimesh.creation.box(extents=(6.0, 15.0, 6.0))
    block.apply_translation((0.0, -32.5, 8.0))
    B = block.subdivide_to_size(1.5)
    verts = np.vstack([V, B.vertices])
    faces = np.vstack([cyl.faces, B.faces + len(V)])
    return verts, faces, top, t


def test_a_tilted_endplate_is_turned_to_its_fitted_plane():
    """The surface's top endplate is tilted 3° (1.6 mm from front to back), its CT fit is
    flat: after the retilt the top lies flat, within 0.01 mm inside 12 mm of the axis and
    0.1 mm at the rim (where the correction starts to fade out of the body), while the
    bottom, the wall's middle and the block behind the body stay where they were; an
    endplate whose fit failed is not moved."""
    from spinereport.ctendplates import EndplateFit, _failed, retilt_endplates
    from spinereport.models import body_part

    V, F, top, t = _tilted_top_cylinder(3.0)
    body = body_part(V, F)
    n_top = np.array([0.0, -t, 1.0]) / np.hypot(1.0, t)
    planes = ((np.array([0.0, 0.0, 10.0]), n_top), (np.array([0.0, 0.0, -10.0]), np.array([0.0, 0.0, -1.0])))
    fits = (EndplateFit(np.array([0.0, 0.0, 10.0]), np.array([0.0, 0.0, 1.0])),
            EndplateFit(np.array([0.0, 0.0, -10.0]), np.array([0.0, 0.0, -1.0])))
    W = retilt_endplates(V, body, planes, fits)
    n_cyl = top.size
    assert np.ptp(V[:n_cyl][top, 2]) > 1.5                         # the tilt was there
    z = W[:n_cyl][top, 2]
    central = np.hypot(*V[:n_cyl][top, :2].T) < 12.0
    assert np.ptp(z[central]) < 0.01
    assert np.abs(z - np.median(z)).max() < 0.1
    bottom = V[:n_cyl, 2] < -10.0 + 1e-6
    assert np.abs(W[:n_cyl][bottom] - V[:n_cyl][bottom]).max() < 1e-9
    middle = np.abs(V[:n_cyl, 2]) < 3.0
    assert np.abs(W[:n_cyl][middle] - V[:n_cyl][middle]).max() < 1e-9
    assert np.abs(W[n_cyl:] - V[n_cyl:]).max() < 1e-9
    kept = retilt_endplates(V, body, planes, (_failed("no edge"), fits[1]))
    assert np.abs(kept - V).max() < 1e-9


def test_a_thick_sliced_model_has_its_endplates_along_the_ct_planes():
    """``spinereport models`` on 2.5 mm slices: the model's own endplates (found on its
    surface alone) give the Z that the CT's planes gave and the true one, within 0.5°
    (the surface's before they are turned: 6° off on this short body), and the model
    stays one closed solid."""
    import trimesh

    from spinereport.axes import anatomical_axes
    from spinereport.ctmodels import build_level
    from spinereport.models import body_part

    hu, A, label, R, _ = _body_ct(3.0, arch=True)
    out = build_level(hu, A, label, "T6")
    assert out.status == "ok" and out.checks.axes_quality["z_source"] == "ct"
    mesh = trimesh.Trimesh(out.vertices, out.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    own = anatomical_axes(out.vertices, out.faces, body=body_part(out.vertices, out.faces))
    assert _angle(own.frame[:3, 2], out.anatomical[:3, 2]) < 0.5
    assert _angle(own.frame[:3, 2], R[:, 2]) < 0.5
