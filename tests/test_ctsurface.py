"""Surfaces from labels and CT edges (ctsurface, _ctedges)."""
import numpy as np
import pytest
import trimesh
from scipy.special import ndtr

from spinereport import _ctedges as ce
from spinereport.ctsurface import (SurfaceOptions, _vertex_normals, clean_label, keep_largest_piece, label_surface,
                                   taubin_smooth)


def _centred_grid(spacing, half_width):
    """A voxel grid of ``spacing`` (mm) centred on the origin, ``half_width`` mm either
    way: its voxel -> mm affine and the voxel centres' coordinates along each axis."""
    n = np.ceil(2 * half_width / spacing).astype(int)
    origin = -spacing * (n - 1) / 2
    A = np.eye(4)
    A[:3, :3] = np.diag(spacing)
    A[:3, 3] = origin
    return A, [origin[k] + spacing[k] * np.arange(n[k]) for k in range(3)]


def _sphere_ct(spacing, radius=12.0, centre=(0.3, -0.2, 0.4), *, extent=None, blur=0.6, cortex=0.0, rng=None):
    """A ball on an anisotropic grid (half-width ``extent + 8`` mm): its label (voxel
    centres inside), and a CT of it."""
    spacing = np.asarray(spacing, float)
    A, axes = _centred_grid(spacing, (radius if extent is None else extent) + 8)
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    r = np.linalg.norm(P - centre, axis=-1)
    s = np.sqrt(blur ** 2 + (spacing ** 2 / 12).mean())
    hu = 40.0 + 160.0 * ndtr((radius - r) / s)
    if cortex:
        hu += 1100.0 * cortex * np.exp(-0.5 * ((r - radius + cortex / 2) / s) ** 2) / (s * np.sqrt(2 * np.pi))
    if rng is not None:
        hu += rng.normal(0.0, 10.0, hu.shape)
    return hu.astype(np.float32), A, r < radius


def test_taubin_smoothing_does_not_shrink():
    s = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    V = s.vertices + np.random.default_rng(0).normal(0.0, 0.2, s.vertices.shape)
    Vs = taubin_smooth(V, s.faces, iterations=20)
    r = np.linalg.norm(Vs, axis=1)
    assert abs(r.mean() - 10.0) < 0.05 and r.std() < 0.5 * np.linalg.norm(V, axis=1).std()


def test_keep_largest_piece():
    a = trimesh.creation.icosphere(radius=5.0)
    b = trimesh.creation.icosphere(radius=1.0)
    b.apply_translation((20, 0, 0))
    m = trimesh.util.concatenate([a, b])
    V, F, dropped = keep_largest_piece(m.vertices, m.faces)
    assert dropped == 1 and len(F) == len(a.faces) and trimesh.Trimesh(V, F).volume > 0


def test_clean_label_keeps_the_largest_piece_filled():
    m = np.zeros((20, 20, 20), bool)
    m[2:10, 2:10, 2:10] = True
    m[5, 5, 5] = False                          # a cavity
    m[15:17, 15:17, 15:17] = True               # a stray piece
    kept, dropped = clean_label(m)
    assert kept[5, 5, 5] and not kept[15, 15, 15] and dropped.tolist() == [8]
    with pytest.raises(ValueError, match="empty"):
        clean_label(np.zeros((3, 3, 3), bool))


@pytest.mark.parametrize("spacing", [(0.7, 0.7, 3.0), (1.5, 1.5, 1.5)])
def test_label_surface_has_no_stair_steps(spacing):
    """A ball labelled on thick slices: the label surface is one closed piece, its radius
    within a fraction of a slice everywhere (no steps), its volume kept."""
    hu, A, mask = _sphere_ct(spacing)
    S = label_surface(hu, A, mask, options=SurfaceOptions(mode="label"))
    m = trimesh.Trimesh(S.vertices, S.faces)
    assert m.is_watertight and S.pieces_dropped == 0
    r = np.linalg.norm(S.vertices - (0.3, -0.2, 0.4), axis=1)
    assert abs(np.median(r) - 12.0) < 0.25
    assert np.percentile(np.abs(r - 12.0), 95) < 0.3 * max(spacing)


def test_auto_surface_moves_a_biased_label_to_the_edge():
    """A label 1 mm too large on a 1.5 mm CT: auto brings the surface back to the edge."""
    rng = np.random.default_rng(2)
    hu, A, _ = _sphere_ct((1.5, 1.5, 1.5), blur=0.8, cortex=0.4, rng=rng)
    _, _, big = _sphere_ct((1.5, 1.5, 1.5), radius=13.0, extent=12.0)
    lab = label_surface(hu, A, big, options=SurfaceOptions(mode="label"))
    auto = label_surface(hu, A, big, options=SurfaceOptions(mode="auto"))
    r_lab = np.median(np.linalg.norm(lab.vertices - (0.3, -0.2, 0.4), axis=1))
    r_auto = np.median(np.linalg.norm(auto.vertices - (0.3, -0.2, 0.4), axis=1))
    assert abs(r_lab - 13.0) < 0.3
    assert abs(r_auto - 12.0) < 0.25
    assert auto.refined_fraction > 0.8


def _slice_ct(spacing, radius=12.0, centre=(0.3, -0.2, 0.4), *, blur=0.8, cortex=0.4, rng=None, sub=15):
    """A ball (with a cortex) as a thick-slice CT sees it, its edge blurred by a Gaussian
    of ``blur`` mm along the radius and each slice the mean over its thickness (``sub``
    sub-slices): the CT (HU), its affine and the slices' centre z (mm)."""
    spacing = np.asarray(spacing, float)
    A, (x, y, z) = _centred_grid(spacing, radius + 8)
    X, Y = np.meshgrid(x, y, indexing="ij")
    hu = np.full((len(x), len(y), len(z)), 40.0)
    for d in (np.arange(sub) + 0.5) / sub - 0.5:
        for k, zk in enumerate(z):
            r = np.sqrt((X - centre[0]) ** 2 + (Y - centre[1]) ** 2 + (zk + d * spacing[2] - centre[2]) ** 2)
            v = 160.0 * ndtr((radius - r) / blur)
            v += 1100.0 * cortex * np.exp(-0.5 * ((r - radius + cortex / 2) / blur) ** 2) / (blur * np.sqrt(2 * np.pi))
            hu[:, :, k] += v / sub
    if rng is not None:
        hu += rng.normal(0.0, 10.0, hu.shape)
    return hu.astype(np.float32), A, z


def _ball_between_neighbours(slice_mm, *, label_radius, gap_mm, seed):
    """A ball of radius 12 mm on slices of ``slice_mm`` (0.7 mm pixels; :func:`_slice_ct`),
    its label's surface a sphere of ``label_radius`` (points and outward normals), and the
    next vertebrae's labels beyond ``gap_mm`` from its centre along the slice axis: the
    CT, its affine, the points, the normals and the others' labels."""
    centre = np.array([0.3, -0.2, 0.4])
    hu, A, z = _slice_ct((0.7, 0.7, slice_mm), centre=centre, rng=np.random.default_rng(seed))
    ball = trimesh.creation.icosphere(subdivisions=4, radius=label_radius)
    others = np.zeros(hu.shape, bool)
    others[:, :, np.abs(z - centre[2]) > gap_mm] = True
    return hu, A, ball.vertices + centre, ball.vertex_normals, others


def test_edges_down_the_slices_are_found_beside_a_lower_neighbour():
    """A ball on 3 mm slices, its label 1 mm too large, the next vertebrae's labels 5 mm
    above and below it: profiles down the slice axis are cut where they reach the lower
    neighbour, as those up it are at the upper one, so both faces are fitted alike."""
    hu, A, V, N, others = _ball_between_neighbours(3.0, label_radius=13.0, gap_mm=17.0, seed=3)
    alone, _, _ = ce.edge_offsets(hu, A, V, N)
    off, w, _ = ce.edge_offsets(hu, A, V, N, others=others)
    for cap in (N[:, 2] > 0.9, N[:, 2] < -0.9):
        assert cap.sum() > 50
        assert (w[cap] > 0).mean() > 0.9
        np.testing.assert_allclose(off[cap], alone[cap])          # nothing of the neighbours in reach
        assert abs(np.median(off[cap]) + 1.0) < 0.45                 # the edge lies 1 mm inside


def test_a_label_a_slice_too_far_into_a_joint_comes_back_to_the_edge():
    """A ball on 2.5 mm slices, its label a slice (2.5 mm) too large at the caps, where the
    next vertebrae's labels begin 0.3 mm further: the labels touch across the joint. The
    profiles there are cut at once and their edge lies a whole voxel inside, so they are
    searched from two voxels inside up to the other label; with one voxel, as elsewhere,
    only those whose edge the noise puts within it are trusted, half of them and short of
    the edge."""
    hu, A, V, N, others = _ball_between_neighbours(2.5, label_radius=14.5, gap_mm=14.8, seed=4)
    cap = np.abs(N[:, 2]) > 0.9
    assert cap.sum() > 50
    off, w, _ = ce.edge_offsets(hu, A, V, N, others=others)
    assert (w[cap] > 0).mean() > 0.9
    assert abs(np.median(off[cap][w[cap] > 0]) + 2.5) < 0.4          # the edge lies 2.5 mm inside
    off1, w1, _ = ce.edge_offsets(hu, A, V, N, others=others, joint_reach_voxels=1.0)
    assert (w1[cap] > 0).mean() < 0.7
    assert np.median(off1[cap][w1[cap] > 0]) > -2.1


def test_a_label_holding_the_disc_comes_back_over_two_passes():
    """A ball on 2.5 mm slices whose label reaches 3 mm beyond it at the caps (it holds the
    disc) and touches the next vertebrae's labels there: one pass of the edges leaves the
    caps' rim out, where the edge lies beyond its reach (the caps' median radius 1.8 mm
    out); the second, from where the first left the surface, brings it to 0.7 mm."""
    centre = np.array([0.3, -0.2, 0.4])
    hu, A, z = _slice_ct((0.7, 0.7, 2.5), centre=centre, rng=np.random.default_rng(6))
    P = np.stack(np.meshgrid(*[A[k, 3] + A[k, k] * np.arange(hu.shape[k]) for k in range(3)], indexing="ij"), -1)
    r = np.linalg.norm(P - centre, axis=-1)
    others = np.zeros(hu.shape, bool)
    others[:, :, np.abs(z - centre[2]) > 15.2] = True
    label = ((r < 12.0) | ((r < 15.0) & (np.abs(P[..., 2] - centre[2]) > 9.0))) & ~others
    caps = {}
    for passes in (1, 2):
        surf = label_surface(hu, A, label, others=others, options=SurfaceOptions(edge_passes=passes))
        rr = np.linalg.norm(surf.vertices - centre, axis=1)
        caps[passes] = np.median(rr[np.abs(_vertex_normals(surf.vertices, surf.faces)[:, 2]) > 0.7])
    assert caps[1] > 13.4
    assert caps[2] < 12.9
    assert SurfaceOptions().edge_passes == 2
    with pytest.raises(ValueError, match="edge_passes"):
        SurfaceOptions(edge_passes=0)


def test_the_soft_tissue_prior_places_an_endplate_seen_by_three_slices():
    """A profile down the slices at a superior endplate of a simulated chest CT (2.5 mm
    slices; T7 of seed 1, its label holding the disc): the slice planes before the next
    vertebra's label give bone, bone and disc, and the true surface lies 4.0 mm inside
    the label's. With the cortical layer held at the value fitted across the slices, the
    three samples are fitted best by a soft tissue colder than fat and an edge 1.7 mm
    inside; with the soft tissue's value from across the slices as well, the edge is
    found within 0.5 mm."""
    t = np.array([[-6.273, -3.675, -1.076]])
    p = np.array([[203.1, 210.5, 32.5]])
    kw = dict(layer=np.array([421.0]), box=np.array([2.405]), centre=np.array([-2.313]))
    free = ce.fit_edges(p, t, np.array([0.291]), np.array([2.513]), **kw)
    assert free.outside[0] < -150.0 and free.offset[0] > -2.0
    held = ce.fit_edges(p, t, np.array([0.291]), np.array([2.513]), outside=np.array([37.0]), **kw)
    assert abs(held.outside[0] - 37.0) < 30.0
    assert abs(held.offset[0] + 4.03) < 0.5
    assert held.r2[0] > 0.9


def test_edge_model_finds_a_thin_cortex_edge_where_half_maximum_does_not():
    """Profiles across a blurred thin cortex over low-density bone: the fitted edge is
    within 0.1 mm, the half-maximum crossing lies outside by more than 0.3 mm."""
    t = np.arange(-5.0, 5.0, 0.15)
    sig = 1.0
    rows = []
    for e in (-0.6, 0.0, 0.5):
        inside = ndtr((e - t) / sig)
        layer = np.exp(-0.5 * ((t - e + 0.2) / sig) ** 2) / (sig * np.sqrt(2 * np.pi))
        rows.append(40.0 + 50.0 * inside + 1100.0 * 0.4 * layer)
    p = np.array(rows)
    fit = ce.fit_edges(p, t, np.full(3, sig), np.full(3, 1.5))
    assert np.allclose(fit.offset, [-0.6, 0.0, 0.5], atol=0.1)
    assert (fit.r2 > 0.99).all()
    half = []
    for row in p:
        k = int(np.argmax(row))
        level = (row[k] + 40.0) / 2
        j = k + int(np.argmax(row[k:] < level))
        half.append(t[j - 1] + (row[j - 1] - level) / (row[j - 1] - row[j]) * (t[j] - t[j - 1]))
    assert (np.array(half) - [-0.6, 0.0, 0.5] > 0.3).all()
    sxy, sz = ce.estimate_blur(np.repeat(p, 20, axis=0), t, np.full(60, 1.5), np.zeros(60), min_profiles=30)
    assert sxy == pytest.approx(1.0, abs=0.2) and np.isnan(sz)


def test_label_surface_bad_input():
    with pytest.raises(ValueError, match="mode"):
        SurfaceOptions(mode="marching")
    with pytest.raises(ValueError, match="shape"):
        label_surface(np.zeros((4, 4, 4)), np.eye(4), np.ones((3, 3, 3), bool))
    with pytest.raises(ValueError, match="empty"):
        label_surface(np.zeros((4, 4, 4)), np.eye(4), np.zeros((4, 4, 4), bool))
