"""Marker rigs that users build."""
import numpy as np
import pytest

from spinereport.sim.rigs import RIGS, rig
from spinereport.sim.simulate import conventional_cameras, marker_panels


def test_oblique_is_the_simulators_own():
    assert rig("oblique").markers() == marker_panels()


@pytest.mark.parametrize("name", [r for r in RIGS if r != "oblique"])
def test_rigs_are_built_as_users_would(name):
    a = rig(name, rng=np.random.default_rng(7)).markers()
    b = rig(name, rng=np.random.default_rng(7)).markers()
    c = rig(name, rng=np.random.default_rng(8)).markers()
    assert a == b and a != c
    X = np.array(list(a.values()))
    assert len(set(a)) == len(a) >= 30
    # not coplanar, around the subject, above the table
    assert np.linalg.svd(X - X.mean(0), compute_uv=False)[-1] > 30.0
    assert X[:, 2].min() > 800.0 and (np.hypot(X[:, 0], X[:, 1]) > 150.0).all()
    plates = rig(name, rng=np.random.default_rng(7)).plates()
    assert len(plates) == len({k[0] for k in a})


def test_facing_edge_on_has_a_panel_facing_each_beam_and_two_edge_on_to_the_frontal():
    r = rig("facing-edge-on")
    normals = np.array([p.normal for p in r.panels])
    assert np.allclose(np.abs(normals), [[0, 1, 0], [1, 0, 0], [1, 0, 0]], atol=1e-9)
    cams, _ = conventional_cameras(np.random.default_rng(0), (4230, 2620), 0.2)
    X = np.array(list(r.markers().values()))
    for cam in cams.values():
        uv = cam.project(X)
        d = np.linalg.norm(uv[:, None] - uv[None], axis=2) + 1e9 * np.eye(len(X))
        assert ((d * 0.2 < 4.0).sum(axis=1) > 0).sum() <= 2      # hardly any ball shadows merge (3 mm balls)
