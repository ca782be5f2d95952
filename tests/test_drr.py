"""Per-vertebra DRRs (spinereport.drr): line integrals through both camera models against
analytic chords, their pose derivatives, and the volumes they are made from."""
import numpy as np
import pytest
import trimesh

from spinereport.drr import BoneVolume, Grid, render
from spinereport.fitting import pose_from_params
from spinereport.geometry import EOSView, PinholeView

SPACING = (0.5, 0.5)


def _cameras():
    eos = EOSView("frontal", 1300.0, 987.0, 200.0, 800, SPACING)
    eos_lat = EOSView("lateral", 1300.0, 987.0, 200.0, 800, SPACING)
    # a pinhole 1000 mm from the origin along -Y, looking along +Y, tilted a little
    f, cu, cv, d = 2000 / 0.5, 200.0, 300.0, 1000.0
    pin = PinholeView(np.array([[f, cu, 0, cu * d], [0, cv, -f, cv * d + 900000.0], [0, 1, 0, d]]))
    return {"eos-frontal": eos, "eos-lateral": eos_lat, "pinhole": pin}


def _gaussian_volume(s_mm=4.0, voxel=0.4, mu0=0.05):
    """A Gaussian blob ``mu0 exp(-|x|² / 2 s²)`` centred on its local origin, sampled on a
    grid of ``voxel`` mm (zero border): trilinear interpolation holds it to O(voxel²)."""
    n = int(np.ceil(4.5 * s_mm / voxel))
    ax = (np.arange(-n, n + 1)) * voxel
    X, Y, Z = np.meshgrid(ax, ax * 0.9, ax * 1.1, indexing="ij")          # anisotropic voxels
    mu = (mu0 * np.exp(-(X ** 2 + Y ** 2 + Z ** 2) / (2 * s_mm ** 2))).astype(np.float32)
    mu[[0, -1]] = 0.0
    mu[:, [0, -1]] = 0.0
    mu[:, :, [0, -1]] = 0.0
    A = np.diag([voxel, 0.9 * voxel, 1.1 * voxel, 1.0])
    A[:3, 3] = [-n * voxel, -n * 0.9 * voxel, -n * 1.1 * voxel]
    return BoneVolume(mu, A, "mesh")


def _gaussian_integrals(camera, grid, pose, s_mm=4.0, mu0=0.05):
    """Exact line integral of the blob along each sample's ray."""
    from spinereport import _drr_kernels as K
    from spinereport.drr import ray_table

    mode, par = ray_table(camera)
    cc, rr = grid.pixels()
    out = np.zeros(cc.shape)
    for idx in np.ndindex(cc.shape):
        sx, sy, sz, dx, dy, dz = K.ray(mode, par, float(cc[idx]), float(rr[idx]))
        v = pose[:3, 3] - np.array([sx, sy, sz])
        d = np.array([dx, dy, dz])
        dist2 = v @ v - (v @ d) ** 2
        out[idx] = mu0 * np.sqrt(2 * np.pi) * s_mm * np.exp(-dist2 / (2 * s_mm ** 2))
    return out


def _grid_about(camera, pose, half_mm=20.0, step=1.0, shape=(800, 400)):
    c = camera.project(pose[:3, 3][None])[0]
    r = half_mm / SPACING[0]
    return Grid.around(c - r, c + r, step, shape)


@pytest.mark.parametrize("method", ["rays", "splat"])
@pytest.mark.parametrize("name", ["eos-frontal", "eos-lateral", "pinhole"])
def test_line_integrals_of_a_gaussian_blob(name, method):
    cam = _cameras()[name]
    T = pose_from_params([5.0, -7.0, 12.0, 3.0, -4.0, 200.0], np.eye(4))
    vol = _gaussian_volume()
    grid = _grid_about(cam, T, half_mm=14.0, step=2.0 if method == "rays" else 1.0)
    D, _ = render(vol, cam, T, grid, method=method)
    exact = _gaussian_integrals(cam, grid, T)
    peak = exact.max()
    assert peak == pytest.approx(0.05 * np.sqrt(2 * np.pi) * 4.0, rel=0.02)
    # splatting spreads each voxel over its footprint: a blur of about a voxel
    tol = 0.002 if method == "rays" else 0.02
    assert np.abs(D - exact).max() < tol * peak * (1 if method == "rays" else 1.5)
    assert abs(D.sum() / exact.sum() - 1.0) < 0.005


@pytest.mark.parametrize("name", ["eos-frontal", "pinhole"])
def test_splatted_sphere_matches_its_analytic_line_integrals(name):
    cam = _cameras()[name]
    R = 10.0
    s = trimesh.creation.icosphere(subdivisions=5, radius=R)
    vol = BoneVolume.from_mesh(np.asarray(s.vertices), np.asarray(s.faces), voxel_mm=0.5, mu_per_mm=0.02)
    T = np.eye(4)
    T[:3, 3] = [4.0, -6.0, 180.0]
    grid = _grid_about(cam, T, half_mm=16.0, step=2.0)
    D, _ = render(vol, cam, T, grid)
    # analytic: chord of each sample's ray through the sphere
    from spinereport.drr import ray_table
    from spinereport import _drr_kernels as K

    mode, par = ray_table(cam)
    cc, rr = grid.pixels()
    chord = np.zeros(cc.shape)
    for idx in np.ndindex(cc.shape):
        sx, sy, sz, dx, dy, dz = K.ray(mode, par, float(cc[idx]), float(rr[idx]))
        v = np.array([sx, sy, sz]) - T[:3, 3]
        dvec = np.array([dx, dy, dz])
        b = v @ dvec
        disc = b * b - (v @ v - R * R)
        chord[idx] = 2 * np.sqrt(disc) if disc > 0 else 0.0
    expected = 0.02 * chord
    inner = chord > 0.6 * 2 * R
    assert np.allclose(D[inner], expected[inner], rtol=0.02)
    # every ray's integral summed over the detector is the sphere's mass (per unit area)
    assert abs(D.sum() / expected.sum() - 1.0) < 0.01
    # and the ray caster agrees with the splatting
    Dr, _ = render(vol, cam, T, grid, method="rays")
    assert np.allclose(Dr[inner], expected[inner], rtol=0.02)


@pytest.mark.parametrize("name", ["eos-lateral", "pinhole"])
def test_jacobian_is_the_derivative_of_the_drr(name):
    from scipy import ndimage

    cam = _cameras()[name]
    V, F = _blob()
    vol = BoneVolume.from_mesh(V, F, voxel_mm=1.0)
    T = pose_from_params([3.0, 4.0, -5.0, 2.0, 1.0, 150.0], np.eye(4))
    grid = _grid_about(cam, T, half_mm=45.0, step=2.0)
    D, J = render(vol, cam, T, grid, jacobian=True)
    assert J.shape == (6,) + D.shape
    along = 3 if name == "eos-lateral" else 4       # translation along the beam
    for k, h in enumerate((0.02, 0.02, 0.02, 0.02, 0.02, 0.02)):
        if k == along:
            # the derivative holds the density across the rays fixed: along the beam the
            # DRR mostly scales (magnification), which the similarity ignores
            continue
        e = np.zeros(6)
        e[k] = h
        Dp, _ = render(vol, cam, pose_from_params(e, T), grid)
        Dn, _ = render(vol, cam, pose_from_params(-e, T), grid)
        fd = ndimage.gaussian_filter((Dp - Dn) / (2 * h), 1.0)
        an = ndimage.gaussian_filter(J[k], 1.0)
        assert np.corrcoef(fd.ravel(), an.ravel())[0, 1] > 0.98, k
        assert abs(np.linalg.norm(an) / np.linalg.norm(fd) - 1.0) < 0.1, k


def _blob():
    from synthetic import blob_mesh

    return blob_mesh(subdivisions=4)


def test_downsampling_keeps_the_line_integrals():
    V, F = _blob()
    vol = BoneVolume.from_mesh(V, F, voxel_mm=0.5)
    cam = _cameras()["eos-frontal"]
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 200.0]
    grid = _grid_about(cam, T, half_mm=50.0, step=8.0)
    D1, _ = render(vol, cam, T, grid)
    for f in (2, (2, 2, 1), 4):
        D2, _ = render(vol.downsampled(f), cam, T, grid)
        assert abs(D2.sum() / D1.sum() - 1.0) < 0.01
        assert np.abs(D2 - D1).max() < 0.1 * D1.max()


def test_mesh_volume_has_the_mesh_volume_and_a_brighter_cortex():
    V, F = _blob()
    plain = BoneVolume.from_mesh(V, F, voxel_mm=0.7, mu_per_mm=1.0)
    vox = abs(np.linalg.det(plain.local_from_index[:3, :3]))
    true = trimesh.Trimesh(V, F).volume
    assert abs(plain.mu.sum() * vox / true - 1.0) < 0.01
    shell = BoneVolume.from_mesh(V, F, voxel_mm=0.7, mu_per_mm=1.0, cortex_mm=1.0, cortex_ratio=5.0)
    assert shell.mu.max() == pytest.approx(5.0, abs=1e-4)
    centre = tuple(np.round(np.linalg.inv(shell.local_from_index)[:3, 3]).astype(int))
    assert shell.mu[centre] == pytest.approx(1.0, abs=1e-4)              # the core keeps its own
    assert (shell.mu[0] == 0).all() and (shell.mu[:, :, -1] == 0).all()  # zero border


def test_ct_volume_is_the_labelled_bone_over_the_soft_tissue():
    # a CT of soft tissue (40 HU) with two bright boxes; only the first is labelled
    hu = np.full((60, 50, 40), 40.0, np.float32)
    hu[10:30, 10:30, 10:25] = 1040.0
    hu[40:55, 10:30, 10:25] = 1040.0
    mask = np.zeros(hu.shape, bool)
    mask[10:30, 10:30, 10:25] = True
    affine = np.diag([0.6, 0.6, 1.0, 1.0])
    affine[:3, 3] = [-20.0, -15.0, -20.0]
    frame = np.eye(4)
    frame[:3, 3] = affine[:3, :3] @ [19.5, 19.5, 17.0] + affine[:3, 3]       # the box's centre
    vol = BoneVolume.from_ct(hu, affine, mask, frame)
    mu_box = 0.0206 * 1000.0 / 1000.0
    assert vol.mu.max() == pytest.approx(mu_box, rel=1e-5)
    assert vol.mu.sum() * np.prod([0.6, 0.6, 1.0]) == pytest.approx(mu_box * 12 * 12 * 15, rel=1e-5)
    P, m = vol.points
    assert np.abs(P.mean(0)).max() < 0.05                  # the local frame is at the box's centre
    coarse = BoneVolume.from_ct(hu, affine, mask, frame, voxel_mm=1.2)
    assert coarse.mu.sum() * abs(np.linalg.det(coarse.local_from_index[:3, :3])) == pytest.approx(
        mu_box * 12 * 12 * 15, rel=1e-5)
    with pytest.raises(ValueError, match="empty"):
        BoneVolume.from_ct(hu, affine, np.zeros(hu.shape, bool), frame)
