"""The clinic world's operators: the visible outline, their habits, their picks."""
import numpy as np
import pytest

from spinereport.sim.operator import (Operator, draw_operator, on_radiograph, pick_centre_operator, pick_visible,
                                      visible_outline)
from spinereport.sim.torso import box_mesh


def _square(half_px=40.0, c=(100.0, 100.0), shadow_mm=(3.0, 0.0)):
    """A flat square 'vertebra' seen face on, and its shadow image: a slab whose edge is a ramp."""
    V, F = box_mesh((0.0, 0.0, 0.0), (half_px, half_px, 5.0))
    uv = V[:, :2] + c
    yy, xx = np.mgrid[0:200, 0:200].astype(float)
    d = np.minimum.reduce([xx - (c[0] - half_px), (c[0] + half_px) - xx, yy - (c[1] - half_px), (c[1] + half_px) - yy])
    own = np.clip(d, 0, None) * 0.1 * shadow_mm[0]          # thickens 0.3 mm per px inside the edge
    return uv, F, own


def test_visible_outline_lies_where_the_shadow_shows():
    uv, F, own = _square()
    vo = visible_outline(uv, F, own, (0, 0), (0.1, 0.1), threshold=0.6)    # 0.6 mm: 2 px inside
    assert len(vo.points) > 500
    # the square's edges at 60 and 140 px: the visible outline 2 px inside
    d = np.minimum.reduce([np.abs(vo.points[:, 0] - 62), np.abs(vo.points[:, 0] - 138),
                           np.abs(vo.points[:, 1] - 62), np.abs(vo.points[:, 1] - 138)])
    assert np.median(d) < 0.1
    assert np.median(vo.corner[(np.abs(vo.points - 100) > 30).all(axis=1)]) > 0.1     # corners turn
    assert np.median(vo.corner[(np.abs(vo.points[:, 0] - 100) < 10)]) < 0.01         # edges do not
    outward = vo.points + 5 * vo.normals / 0.1 * 0.1
    assert (np.abs(outward - 100).max(axis=1) > np.abs(vo.points - 100).max(axis=1)).mean() > 0.99


def test_operator_habits():
    ops = [draw_operator(np.random.default_rng(s)) for s in range(200)]
    b = np.array([o.bias_mm for o in ops])
    assert b.min() >= -0.5 and b.max() <= 0.5 and (b > 0).mean() == pytest.approx(0.5, abs=0.12)
    assert all(18 <= o.n_points <= 24 for o in ops)


def test_picks_follow_bias_corners_and_slips():
    uv, F, own = _square()
    vo = visible_outline(uv, F, own, (0, 0), (0.1, 0.1), threshold=0.6)
    rng = np.random.default_rng(0)
    out = Operator(bias_mm=0.5, noise_mm=0.0, n_points=20, corner_weight=4.0, slip_rate=0.0)
    inn = Operator(bias_mm=-0.5, noise_mm=0.0, n_points=20, corner_weight=4.0, slip_rate=0.0)
    po, pi = pick_visible(vo, out, (0.1, 0.1), rng=rng), pick_visible(vo, inn, (0.1, 0.1), rng=rng)
    def edge_offset(p):                      # points along the edges (away from the corners)
        sel = np.abs(p - 100).min(axis=1) < 25
        return np.abs(p[sel] - 100).max(axis=1)

    assert np.allclose(edge_offset(po), 38 + 5, atol=0.2)        # 0.5 mm = 5 px outside the visible edge
    assert np.allclose(edge_offset(pi), 38 - 5, atol=0.2)
    near_corner = (np.abs(po - 100).min(axis=1) > 25).mean()
    even = Operator(bias_mm=0.0, noise_mm=0.0, n_points=20, corner_weight=0.0, slip_rate=0.0)
    pe = pick_visible(vo, even, (0.1, 0.1), rng=rng)
    assert near_corner > (np.abs(pe - 100).min(axis=1) > 25).mean()                  # denser at the corners
    slips = Operator(bias_mm=0.0, noise_mm=0.0, n_points=20, slip_rate=1 / 40)
    ref = Operator(bias_mm=0.0, noise_mm=0.0, n_points=20, slip_rate=0.0)
    n_slip = 0
    for s in range(60):
        a = pick_visible(vo, slips, (0.1, 0.1), rng=np.random.default_rng(s))
        r = pick_visible(vo, ref, (0.1, 0.1), rng=np.random.default_rng(s))
        d = np.linalg.norm(a - r, axis=1) * 0.1
        n_slip += int(((d >= 2.0) & (d <= 4.0 + 1e-9)).sum())
        assert ((d < 1e-9) | ((d >= 2.0) & (d <= 4.0 + 1e-9))).all()
    assert 10 <= n_slip <= 55                                                         # ~1 in 40 of 1200


def test_centre_picks_are_one_to_three_mm_off():
    from spinereport.geometry import EOSView

    cam = EOSView("frontal", 1300.0, 987.0, 100.0, 400, (0.2, 0.2))
    op = draw_operator(np.random.default_rng(1))
    c = np.array([3.0, 5.0, 40.0])
    true = cam.project(c[None])[0]
    d = [np.linalg.norm(pick_centre_operator(cam, c, op, (0.2, 0.2), rng=np.random.default_rng(s)) - true) * 0.2
         for s in range(100)]
    assert min(d) >= 1.0 - 1e-9 and max(d) <= 3.0 + 1e-9


def test_an_outline_beyond_the_radiographs_edge_is_not_picked():
    # the square's right edge (x = 140 px) lies beyond an image 120 px wide
    uv, F, own = _square()
    vo = visible_outline(uv, F, own, (0, 0), (0.1, 0.1), threshold=0.6)
    shape = (200, 120)
    seen = on_radiograph(vo, shape)
    assert 0 < len(seen.points) < len(vo.points)
    assert seen.points[:, 0].max() <= 119.0 and len(seen.normals) == len(seen.corner) == len(seen.points)
    assert on_radiograph(vo, (200, 200)) is vo
    slips = Operator(bias_mm=0.5, noise_mm=0.3, n_points=24, corner_weight=1.0, slip_rate=0.5, slip_mm=(2.0, 4.0))
    for s in range(20):
        p = pick_visible(seen, slips, (0.1, 0.1), rng=np.random.default_rng(s), shape=shape)
        assert (p >= 0.0).all() and (p[:, 0] <= 119.0).all() and (p[:, 1] <= 199.0).all()


def test_habits_can_be_left_out_one_by_one():
    from spinereport.sim.operator import HABITS, without_habits

    op = Operator(bias_mm=0.4, noise_mm=0.3, corner_weight=2.0)
    assert without_habits(op) == op
    bare = without_habits(op, HABITS)
    assert (bare.bias_mm, bare.slip_rate, bare.corner_weight, bare.centre_mm) == (0.0, 0.0, 0.0, (0.0, 0.0))
    assert bare.noise_mm == op.noise_mm and bare.n_points == op.n_points
    assert without_habits(op, ["slips"]).bias_mm == 0.4
    with pytest.raises(ValueError, match="unknown operator habits"):
        without_habits(op, ["shaky"])


def test_a_vertebras_own_shadow_has_a_real_bones_sharp_edge():
    """The operators' shadow of a 20 mm cube at the EOS isocentre: the rays' 20 mm inside
    it, and the outline where 0.6 mm shows just outside the cube's projected outline, by
    the detector's blur (across the scan, and the slot's 0.5 mm aperture along it), the
    same all along each side."""
    from types import SimpleNamespace

    from spinereport.geometry import EOSView
    from spinereport.sim.clinic import _own_shadow
    from spinereport.sim.detector import detector_for
    from spinereport.sim.drr import crop_camera

    px = 1 / 5.6
    cam = EOSView("frontal", 1300.0, 987.0, 150.0, 600, (px, px))
    V, F = box_mesh((0.0, 0.0, 50.0), (10.0, 10.0, 10.0))
    uv = cam.project(V)
    (c0, r0), (c1, r1) = np.floor(uv.min(axis=0)).astype(int) - 20, np.ceil(uv.max(axis=0)).astype(int) + 20
    own = _own_shadow(SimpleNamespace(vertices=V, faces=F), np.eye(4), crop_camera(cam, r0, c0),
                      (r1 - r0, c1 - c0), detector_for("eos", "frontal"), (px, px))
    centre = cam.project(np.array([[0.0, 0.0, 50.0]]))[0]
    assert own[int(centre[1]) - r0, int(centre[0]) - c0] == pytest.approx(20.0, abs=0.01)
    vo = visible_outline(uv, F, own, (r0, c0), (px, px), threshold=0.6)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    mid = np.abs(vo.points - (lo + hi) / 2) < 0.4 * (hi - lo)             # away from the corners
    sides = {"left": (lo[0] - vo.points[:, 0], mid[:, 1]), "right": (vo.points[:, 0] - hi[0], mid[:, 1]),
             "top": (lo[1] - vo.points[:, 1], mid[:, 0]), "bottom": (vo.points[:, 1] - hi[1], mid[:, 0])}
    for name, (outside_px, along) in sides.items():
        d = outside_px[along & (outside_px > -5)] * px                   # mm outside this side
        limits = (0.1, 0.4) if name in ("left", "right") else (0.3, 0.7)
        assert len(d) > 50 and limits[0] < d.min() and d.max() < limits[1], (name, d.min(), d.max())
        assert np.ptp(d) < 0.05, name
