"""Redrawn clicks of a simulated case (spinereport.sim.redraw)."""
import json

import numpy as np
import pytest

from spinereport.case import read_case
from spinereport.models import VertebraModel
from spinereport.sim.redraw import redraw_points, true_anatomical_frames, write_redrawn_case
from spinereport.sim.simulate import simulate_case
from spinereport.silhouette import outer_segments, point_segment_distances


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate_case(tmp_path_factory.mktemp("redraw") / "case", modality="eos", seed=5, levels="C6-C7",
                         pixel_mm=1.0)


def test_redraws_are_deterministic_and_differ_between_draws(sim):
    a, b, c = redraw_points(sim, seed=1), redraw_points(sim, seed=1), redraw_points(sim, seed=2)
    assert a == b and a != c
    orig = json.loads((sim / "points.json").read_text())
    assert set(a) == set(orig) == {"C6", "C7"}
    for lv in a:
        for v in ("frontal", "lateral"):
            assert len(a[lv][v]["contour"]) == len(orig[lv][v]["contour"]) == 20


def test_redrawn_picks_lie_on_the_true_outline(sim):
    case = read_case(sim)
    pts = redraw_points(sim, seed=3, contour_noise_mm=0.0, centre_noise_mm=0.0)
    from spinereport.calibration import build_cameras

    acq = build_cameras(case)
    for lv, by_view in pts.items():
        for v, p in by_view.items():
            # the case's model (segmented, ~0.1 mm off the true surface) at the true pose
            m = case.models[lv]
            seg = outer_segments(acq.cameras[v].project(m.world_vertices(case.truth[lv])), m.faces, *m.edges)
            d = point_segment_distances(np.array(p["contour"]), seg, (1.0, 1.0))
            assert np.median(d) < 0.5
            c = acq.cameras[v].project(case.truth[lv][:3, 3][None])[0]
            np.testing.assert_allclose(p["center"], c, atol=1e-6)


def test_write_redrawn_case_and_true_frames(sim, tmp_path):
    out = write_redrawn_case(sim, tmp_path / "draw-4", seed=4)
    case = read_case(out)
    assert case.levels == ["C6", "C7"] and (out / "frontal.png").is_symlink()
    assert json.loads((out / "simulation.json").read_text())["redrawn"]["draw"] == 4
    with pytest.raises(FileExistsError):
        write_redrawn_case(sim, out, seed=4)
    A = true_anatomical_frames(sim)
    assert set(A) == {"C6", "C7"}
    for lv, T in A.items():
        # the anatomical frame and the case's local frame share the origin (the body centroid)
        np.testing.assert_allclose(T[:3, 3], case.models[lv].frame_ct[:3, 3], atol=1e-6)
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3))
    assert isinstance(case.models["C6"], VertebraModel)
