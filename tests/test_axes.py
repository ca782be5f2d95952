"""Anatomical axes from a vertebra's own shape."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from spinereport.axes import anatomical_axes, axis_angles_deg
from spinereport.sim.anatomy import procedural_vertebra


@pytest.mark.parametrize("level, rot", [("C5", [5.0, -3.0, 8.0]), ("T8", [-12.0, 4.0, -20.0]),
                                        ("L3", [20.0, 6.0, 3.0])])
def test_axes_of_a_turned_vertebra(level, rot):
    """A procedural vertebra (endplates perpendicular to its Z, symmetric about its X = 0
    plane) turned and moved: its axes and body centre come back."""
    v = procedural_vertebra(level)
    R = Rotation.from_euler("XYZ", rot, degrees=True).as_matrix()
    t = np.array([3.0, -40.0, 120.0])
    ax = anatomical_axes(v.vertices @ R.T + t, v.faces)
    assert ax
    assert axis_angles_deg(ax.frame[:3, :3], R).max() < 1.0
    assert np.linalg.norm(ax.frame[:3, 3] - t) < 1.0
    assert np.allclose(ax.frame[:3, :3].T @ ax.frame[:3, :3], np.eye(3), atol=1e-9)
    assert np.linalg.det(ax.frame[:3, :3]) > 0
    q = ax.quality()
    assert q["x_symmetry_mm"] < 0.2 and q["z_wedge_deg"] < 2.0 and q["y_body_deg"] < 5.0


def test_axes_that_cannot_be_found_test_false():
    """A body without posterior elements has no front or back."""
    cyl = trimesh.creation.cylinder(radius=20.0, height=25.0, sections=64)
    ax = anatomical_axes(cyl.vertices, cyl.faces)
    assert not ax and "anterior" in ax.reason and np.isnan(ax.frame).all()


def test_axes_bad_input():
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        anatomical_axes(np.zeros((4, 2)), np.zeros((1, 3), int))
