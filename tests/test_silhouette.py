import numpy as np
import pytest
import trimesh

from spinereport.geometry import PinholeView
from spinereport.models import mesh_edges
from spinereport.silhouette import d_mean_view, outer_segments, point_segment_distances

# An affine camera: column = X, row = -Z (orthographic along +Y), 1 mm pixels.
ORTHO = PinholeView(np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 0, 0, 1.0]]))


def box(extents, centre=(0, 0, 0)):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    return np.asarray(m.vertices), np.asarray(m.faces)


def outline(V, F, cam=ORTHO, up=4):
    E, EF = mesh_edges(F)
    return outer_segments(cam.project(V), F, E, EF, up=up)


def test_box_outline_is_its_rectangle():
    V, F = box((20, 10, 30))
    seg = outline(V, F)
    pts = seg.reshape(-1, 2)
    np.testing.assert_allclose(pts.min(0), [-10, -15])
    np.testing.assert_allclose(pts.max(0), [10, 15])
    # every outline segment lies on the rectangle's border
    on_border = (np.isclose(np.abs(pts[:, 0]), 10) | np.isclose(np.abs(pts[:, 1]), 15))
    assert on_border.all()


def test_d_mean_known_answers():
    V, F = box((20, 10, 30))
    seg = outline(V, F)
    # inside: the centre is 10 mm from the nearest (side) edge; outside: 3 mm off a side,
    # 5 mm off a corner diagonally (3-4-5).
    pts = np.array([[0.0, 0.0], [13.0, 0.0], [13.0, -19.0]])
    d = point_segment_distances(pts, seg)
    np.testing.assert_allclose(d, [10.0, 3.0, 5.0], atol=1e-9)
    assert d_mean_view(pts, seg, (1.0, 1.0)) == pytest.approx(6.0)


def test_spacing_scales_columns_and_rows():
    V, F = box((20, 10, 30))
    seg = outline(V, F)
    # spacing (s_row, s_col) = (2, 0.5): 3 px right of the side is 1.5 mm; 4 px below the
    # bottom edge is 8 mm.
    d = point_segment_distances([[13.0, 0.0], [0.0, 19.0]], seg, scale=(0.5, 2.0))
    np.testing.assert_allclose(d, [1.5, 8.0])
    assert d_mean_view([[13.0, 0.0], [0.0, 19.0]], seg, (2.0, 0.5)) == pytest.approx(4.75)


def test_inner_silhouettes_do_not_count():
    # a small box in front of a large one: its outline is inside the shadow and must not
    # be the nearest "contour" of a point beside it.
    Vb, Fb = box((40, 10, 40))
    Vs, Fs = box((10, 10, 10), centre=(0, -30, 0))
    V = np.r_[Vb, Vs]
    F = np.r_[Fb, Fs + len(Vb)]
    seg = outline(V, F)
    pts = seg.reshape(-1, 2)
    np.testing.assert_allclose(np.abs(pts).max(0), [20, 20])
    assert (np.isclose(np.abs(pts), 20).any(axis=1)).all()
    # 6 mm right of the small box's edge: 14 mm from the big box's right side
    assert point_segment_distances([[11.0, 0.0]], seg)[0] == pytest.approx(9.0)


def test_outline_of_a_real_vertebra_matches_a_fine_raster(lumbar_eos_case):
    import cv2

    case, acq = lumbar_eos_case
    m = case.models["L3"]
    E, EF = m.edges
    uv = acq.cameras["lateral"].project(m.world_vertices(case.truth["L3"]))
    seg = outer_segments(uv, m.faces, E, EF, up=4)
    # reference: fill every projected triangle at 8x, take the external contour
    up = 8
    lo = np.floor(uv.min(0)) - 2
    q = np.round((uv - lo) * up).astype(np.int32)
    w, h = q.max(0) + 3
    mask = np.zeros((h, w), np.uint8)
    for tri in q[m.faces]:
        cv2.fillConvexPoly(mask, tri, 1)
    cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    ref = max(cs, key=len)[:, 0, :].astype(float) / up + lo
    # every reference contour point is within a fraction of a pixel of the segments, and
    # every segment end within a fraction of a pixel of the reference contour
    d1 = point_segment_distances(ref, seg)
    from scipy.spatial import cKDTree

    d2, _ = cKDTree(ref).query(seg.reshape(-1, 2))
    # (the reference contour itself sits 1/8 px inside the true outline)
    assert np.percentile(d1, 99) < 0.2 and d1.max() < 0.45
    assert np.percentile(d2, 95) < 0.15
    # and D_mean of the picked points against either outline agrees
    pts = case.points["L3"]["lateral"].contour
    ours = point_segment_distances(pts, seg).mean()
    theirs = cKDTree(ref).query(pts)[0].mean()
    assert abs(ours - theirs) < 0.03            # pixels


def test_d_mean_does_not_depend_on_the_raster(lumbar_eos_case):
    """The raster only classifies; the value converges: 4x and 16x agree."""
    case, acq = lumbar_eos_case
    m = case.models["L2"]
    E, EF = m.edges
    for view in ("frontal", "lateral"):
        uv = acq.cameras[view].project(m.world_vertices(case.truth["L2"]))
        pts = case.points["L2"][view].contour
        d4 = d_mean_view(pts, outer_segments(uv, m.faces, E, EF, up=4), case.spacing_mm)
        d16 = d_mean_view(pts, outer_segments(uv, m.faces, E, EF, up=16), case.spacing_mm)
        assert abs(d4 - d16) < 0.005, (view, d4, d16)


def test_empty_outline_gives_infinite_distance():
    assert np.isinf(point_segment_distances([[0.0, 0.0]], np.zeros((0, 2, 2)))).all()


def test_outline_distances_equal_the_whole_outlines(lumbar_eos_case):
    """The lazy search (only pieces that could be nearest are judged) gives the distances
    to the whole classified outline, near the truth and far from it — or less, by at most
    a piece, for points outside the shadow: their nearest silhouette point is on the outline
    exactly, where the whole outline keeps or drops pieces by their middles."""
    from spinereport.fitting import pose_from_params
    from spinereport.silhouette import PIECE_PX, outline_distances

    case, acq = lumbar_eos_case
    rng = np.random.default_rng(0)
    for lv in ("L2", "L4"):
        m = case.models[lv]
        E, EF = m.edges
        for sd in (0.3, 3.0):
            T = pose_from_params(rng.normal(0, sd, 6), case.truth[lv])
            for view in ("frontal", "lateral"):
                uv = acq.cameras[view].project(m.world_vertices(T))
                pts = np.r_[case.points[lv][view].contour, rng.uniform(uv.min(0) - 20, uv.max(0) + 20, (30, 2))]
                scale = (case.spacing_mm[1], case.spacing_mm[0])
                whole = point_segment_distances(pts, outer_segments(uv, m.faces, E, EF, up=2), scale)
                lazy = outline_distances(uv, m.faces, E, EF, pts, scale, up=2)
                assert (lazy <= whole + 1e-9).all()
                piece_mm = PIECE_PX / 2 * max(scale)
                assert (whole - lazy).max() < piece_mm and np.median(whole - lazy) < 1e-9


def test_stacked_lines_only_the_outermost_counts():
    """Two boxes whose sides lie 1e-3 mm apart (closer than any raster): the inner box's
    side is covered by the outer one, so a point beside them is measured to the outer."""
    from spinereport.silhouette import outline_distances

    Va, Fa = box((20, 10, 30))
    Vb, Fb = box((20 - 2e-3, 10, 10), centre=(0, -20, 0))
    V, F = np.r_[Va, Vb], np.r_[Fa, Fb + len(Va)]
    E, EF = mesh_edges(F)
    uv = ORTHO.project(V)
    d = outline_distances(uv, F, E, EF, [[10.5, 0.0], [-10.5, 0.0], [0.0, 0.0]], up=2)
    np.testing.assert_allclose(d, [0.5, 0.5, 10.0], atol=1e-9)


def test_a_hole_in_the_shadow_is_not_outline_unless_holes_are_ignored():
    """A square frame (four overlapping bars) casts a shadow with a 10 mm square hole: a
    point at its centre is 15 mm from the outer outline, and 5 mm from the hole's rim,
    which only the raster-free approximation (``holes=False``) counts."""
    from spinereport.silhouette import outline_distances

    parts = [box((30, 10, 10), centre=(0, 0, 10)), box((30, 10, 10), centre=(0, 0, -10)),
             box((10, 10, 12), centre=(-10, 0, 0)), box((10, 10, 12), centre=(10, 0, 0))]
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate([p[1] + 8 * i for i, p in enumerate(parts)])
    E, EF = mesh_edges(F)
    uv = ORTHO.project(V)
    pts = [[0.0, 0.0], [16.0, 0.0]]
    np.testing.assert_allclose(outline_distances(uv, F, E, EF, pts, up=4), [15.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(outline_distances(uv, F, E, EF, pts, up=4, holes=False), [5.0, 1.0], atol=1e-9)


def test_a_coarser_connectivity_raster_changes_little(lumbar_eos_case):
    """``connect_up`` only sets the raster that tells a notch from a hole: on a box nothing
    changes, on a real vertebra at its true pose D_mean moves by well under 0.01 mm."""
    from spinereport.silhouette import outline_distances

    V, F = box((20, 10, 30))
    E, EF = mesh_edges(F)
    pts = [[0.0, 0.0], [13.0, 0.0], [13.0, -19.0]]
    np.testing.assert_allclose(outline_distances(ORTHO.project(V), F, E, EF, pts, up=4, connect_up=1),
                               [10.0, 3.0, 5.0], atol=1e-9)
    case, acq = lumbar_eos_case
    m = case.models["L3"]
    E, EF = m.edges
    for view in ("frontal", "lateral"):
        uv = acq.cameras[view].project(m.world_vertices(case.truth["L3"]))
        pts = case.points["L3"][view].contour
        scale = (case.spacing_mm[1], case.spacing_mm[0])
        fine = outline_distances(uv, m.faces, E, EF, pts, scale, up=4).mean()
        coarse = outline_distances(uv, m.faces, E, EF, pts, scale, up=4, connect_up=2).mean()
        assert abs(fine - coarse) < 0.01, (view, fine, coarse)


def test_projected_outline_distances_are_the_hole_free_ones(lumbar_eos_case):
    """The one-call evaluation of the search stages (projection, silhouette, distances)
    gives exactly ``outline_distances(..., holes=False)`` of the projected vertices, in
    both camera models, and ``inf`` when nothing projects."""
    from spinereport.fitting import pose_from_params
    from spinereport.geometry import posed_rational
    from spinereport.silhouette import outline_distances, projected_outline_distances

    case, acq = lumbar_eos_case
    rng = np.random.default_rng(1)
    m = case.models["L3"]
    E, EF = m.edges
    V = np.ascontiguousarray(m.vertices, dtype=np.float64)
    pinhole = PinholeView(np.array([[1200.0, 0, 400, 1e5], [0, -1200.0, 900, 2e5], [0, 0.3, 1.0, 1500.0]]))
    for cam in (acq.cameras["frontal"], acq.cameras["lateral"], pinhole):
        T = pose_from_params(rng.normal(0, 2.0, 6), case.truth["L3"])
        uv = cam.project(m.world_vertices(T))
        pts = np.r_[case.points["L3"]["frontal"].contour, rng.uniform(uv.min(0) - 5, uv.max(0) + 5, (20, 2))]
        scale = (0.2, 0.3)
        A, B = posed_rational(cam, T)
        got = projected_outline_distances(V, A, B, m.faces, E, EF, pts, scale, up=3)
        want = outline_distances(uv, m.faces, E, EF, pts, scale, up=3, holes=False)
        assert np.isfinite(want).all()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    none = projected_outline_distances(V[:0], A, B, m.faces[:0], E[:0], EF[:0], pts, scale)
    assert np.isinf(none).all()


def test_a_side_crossed_midway_is_outline_only_where_uncovered():
    """A box's side crossed by a second box is outline only where the second does not
    cover it: the pieces of one long silhouette edge differ, so they cannot share one
    verdict, while the uncrossed sides' pieces can (one count for all)."""
    from spinereport.silhouette import outline_distances

    Va, Fa = box((20, 10, 30))                      # x in [-10, 10], rows (-z) in [-15, 15]
    Vb, Fb = box((20, 10, 10), centre=(15, 0, 0))   # x in [5, 25], rows in [-5, 5]
    V, F = np.r_[Va, Vb], np.r_[Fa, Fb + len(Va)]
    E, EF = mesh_edges(F)
    uv = ORTHO.project(V)
    pts = [[10.5, 0.0], [10.5, 10.0], [-10.5, 0.0], [9.5, 10.0], [9.5, 0.0], [0.0, 14.0]]
    # from (9.5, 0) the second box's top is covered by the first up to x = 10: the corner
    want = [5.0, 0.5, 0.5, 0.5, np.hypot(0.5, 5.0), 1.0]
    whole = point_segment_distances(pts, outer_segments(uv, F, E, EF, up=4))
    np.testing.assert_allclose(whole, want, atol=1e-9)
    for holes in (True, False):
        np.testing.assert_allclose(outline_distances(uv, F, E, EF, pts, up=4, holes=holes), want, atol=1e-9)


@pytest.mark.parametrize("view", ["frontal", "lateral"])
def test_outer_pieces_classify_as_one_ray_per_piece(lumbar_eos_case, view):
    # outer_pieces takes a segment's layer counts from one ray and the crossings along
    # it; judging each piece on its own (_is_outer, a ray each) must keep the same pieces.
    from spinereport import _kernels as K
    from spinereport.silhouette import MARGIN_PX, PIECE_PX, PROBE_STEPS, _prepare

    case, acq = lumbar_eos_case
    m = case.models["L4"]
    E, EF = m.edges
    uv = acq.cameras[view].project(m.world_vertices(case.truth["L4"]))
    seg, q, qt, lo, img, ratio, _ = _prepare(uv, m.faces, E, EF, 4, MARGIN_PX, None)
    for raster in (img, np.zeros((0, 0), np.uint8)):
        got = K.outer_pieces(seg, q, qt, PIECE_PX, raster, PROBE_STEPS, ratio, float(MARGIN_PX))
        nrm = K._normals(q, qt)
        start, items, nb, pk = K._bands(q, nrm, K.BAND)
        counts = K._pieces(q, PIECE_PX)[0]
        want = []
        for s in range(len(q)):
            d = q[s, 1] - q[s, 0]
            n = int(counts[s])
            keep = [bool(d.any()) and K._is_outer(*(q[s, 0] + (k + 0.5) / n * d), s, nrm, start, pk, nb, K.BAND,
                                                  raster, PROBE_STEPS, ratio, float(MARGIN_PX)) for k in range(n)]
            k = 0
            while k < n:                                  # runs of kept pieces, joined
                if keep[k]:
                    r = k
                    while k < n and keep[k]:
                        k += 1
                    want.append([seg[s, 0] + r / n * (seg[s, 1] - seg[s, 0]), seg[s, 0] + k / n * (seg[s, 1] - seg[s, 0])])
                k += 1
        assert len(got) > 50
        assert np.array_equal(got, np.array(want))
