"""Off-screen pixel-space rendering (spinereport.render): real pyrender under OSMesa."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from spinereport import render
from spinereport.silhouette import outer_segments


def _triangles_raster(uv, faces, roi, size):
    """Reference: the union of the projected triangles, filled directly (cv2, 1/16 px)."""
    w, h = size
    q = np.round(roi.to_output(uv, size) * 16).astype(np.int32)
    img = np.zeros((h, w), np.uint8)
    for tri in q[faces]:          # one at a time: fillPoly of a list is even-odd
        cv2.fillConvexPoly(img, tri, 1, cv2.LINE_8, 4)
    return img.astype(bool)


def _mask_agreement(a, b):
    """(max distance of a pixel of one mask from the other, XOR fraction of the union)."""
    da = ndimage.distance_transform_edt(~a)
    db = ndimage.distance_transform_edt(~b)
    return max(da[b].max(), db[a].max()), (a ^ b).sum() / (a | b).sum()


@pytest.mark.parametrize("which,view,stretch", [("eos", "frontal", False), ("eos", "lateral", False),
                                                ("conventional", "frontal", False),
                                                ("conventional", "lateral", False),
                                                ("eos", "lateral", True), ("conventional", "frontal", True)])
def test_rendered_mask_is_the_union_of_projected_triangles(which, view, stretch, lumbar_eos_case,
                                                           lumbar_conv_case):
    case, acq = lumbar_eos_case if which == "eos" else lumbar_conv_case
    cam = acq.cameras[view]
    model = case.models["L3"]
    Vw = model.world_vertices(case.truth["L3"])
    pm = render.project_mesh(Vw, model.faces, cam, colour=(0.9, 0.7, 0.2))
    roi = render.ROI.around(pm.uv, pad=0.1)
    # stretched: output pixels not square in image pixels (as with non-square spacing)
    size = (300, 300) if stretch else roi.size_for(300)
    with render.PixelRenderer([pm], depth_scale=1 / case.spacing_mm[1]) as pr:
        rgb, mask = pr.render(roi, size)
    ref = _triangles_raster(pm.uv, model.faces, roi, size)
    assert mask.shape == (size[1], size[0]) and rgb.shape == (size[1], size[0], 3)
    assert mask.sum() > 0.2 * mask.size
    dist, xor = _mask_agreement(mask, ref)
    assert dist <= 1.5, f"rendered mask is {dist:.1f} px from the projected triangles"
    assert xor < 0.05
    # Shaded, lit from the source side: bright and varying inside, black outside.
    inside = rgb[mask].astype(float)
    assert inside.mean() > 80, "the model is dark: normals inverted for this view?"
    assert inside.std() > 5, "no shading"
    assert rgb[~mask].max() == 0


def test_outline_lies_on_the_rendered_boundary(lumbar_eos_case):
    case, acq = lumbar_eos_case
    cam = acq.cameras["frontal"]
    m = case.models["L4"]
    pm = render.project_mesh(m.world_vertices(case.truth["L4"]), m.faces, cam)
    roi = render.ROI.around(pm.uv, pad=0.1)
    size = (int(round(roi.width)), int(round(roi.height)))       # one output px per image px
    with render.PixelRenderer([pm]) as pr:
        _, mask = pr.render(roi, size)
    seg = outer_segments(pm.uv, m.faces, *m.edges)
    boundary = mask ^ ndimage.binary_erosion(mask)
    d = ndimage.distance_transform_edt(~boundary)
    mid = roi.to_output(seg.mean(axis=1), size)
    ij = np.clip(np.round(mid).astype(int), 0, [size[0] - 1, size[1] - 1])
    assert np.percentile(d[ij[:, 1], ij[:, 0]], 95) <= 1.5


def test_nearer_surface_wins_and_only_filters():
    import trimesh

    box = trimesh.creation.box(extents=(20, 20, 20))
    V, F = np.asarray(box.vertices), np.asarray(box.faces)

    class Cam:  # orthographic along +Y, 1 px per mm, columns = X, rows = -Z
        def project(self, p):
            return np.c_[p[:, 0] + 50, 50 - p[:, 2]]

        def depth(self, p):
            return 100 + p[:, 1]

    near = render.project_mesh(V + [5, -30, 0], F, Cam(), colour=(1, 0, 0), name="near")
    far = render.project_mesh(V + [-5, 30, 0], F, Cam(), colour=(0, 0, 1), name="far")
    roi = render.ROI(-0.5, -0.5, 99.5, 99.5)
    with render.PixelRenderer([far, near]) as pr:
        rgb, mask = pr.render(roi, (100, 100))
        rgb_far, mask_far = pr.render(roi, (100, 100), only={"far"})
    # overlap columns 45..55 (X -5..5): the near (red) box hides the far (blue) one
    px = rgb[50, 50].astype(int)
    assert px[0] > px[2] + 40
    assert rgb_far[50, 50, 2] > rgb_far[50, 50, 0] + 40
    assert mask_far.sum() < mask.sum()


def test_grey_view_identity_and_downscale():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1000, (60, 80)).astype(np.float32)
    win = (0.0, 1000.0)
    same = render.grey_view(img, render.ROI.whole(img.shape), (80, 60), window=win)
    assert np.abs(same.astype(int) - render.to_uint8(img, win).astype(int)).max() <= 1
    img2 = np.zeros((400, 400), np.float32)
    img2[100:200, 200:300] = 1000
    small = render.grey_view(img2, render.ROI.whole(img2.shape), (100, 100), window=win)
    assert small[25:50, 50:75].min() > 240 and small[:20].max() < 15


def test_window_level_percentiles_and_errors():
    img = np.arange(10000, dtype=np.float32).reshape(100, 100)
    lo, hi = render.window_level(img, low_pct=1, high_pct=99)
    assert lo == pytest.approx(99.99, abs=1) and hi == pytest.approx(9899, abs=2)
    flat = render.window_level(np.zeros((10, 10)))
    assert flat[1] > flat[0]
    with pytest.raises(ValueError, match="high_pct"):
        render.window_level(img, low_pct=50, high_pct=10)
    with pytest.raises(ValueError, match="H, W"):
        render.window_level(np.zeros((2, 2, 3)))


def test_roi_geometry():
    roi = render.ROI.around([[10, 20], [30, 60]], pad=0.0, min_pad_px=0.0, aspect=1.0)
    assert roi.width == pytest.approx(roi.height) == pytest.approx(40)
    whole = render.ROI.whole((100, 200))
    assert whole.size_for(100) == (100, 50)
    assert whole.size_for(100, spacing_mm=(0.4, 0.2)) == (100, 100)
    # pixel centre (0, 0) maps to output centre (0, 0) when the scale is 1
    np.testing.assert_allclose(whole.to_output([[0, 0], [199, 99]], (200, 100)), [[0, 0], [199, 99]])
    with pytest.raises(ValueError):
        render.ROI(5, 0, 1, 10)


def test_render_world_has_the_model():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=10)
    imgs = render.render_world([(np.asarray(s.vertices), np.asarray(s.faces), (0.8, 0.2, 0.2))],
                               size=(120, 160), views=("anterior", "right"))
    assert len(imgs) == 2
    for img in imgs:
        assert img.shape == (160, 120, 3)
        red = (img[..., 0].astype(int) - img[..., 2]) > 40
        assert 0.1 < red.mean() < 0.9
