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


def test_a_models_frame_is_in_model_space_whatever_its_local_frame():
    """The same vertebra in model space, given with its local frame along the CT's axes or
    turned from them (an LPS frames.json, tilted): the computed anatomical frame is the
    same in model space, and it is the vertebra's own."""
    from spinereport.axes import model_anatomical_frame
    from spinereport.clinical import anatomical_frames
    from spinereport.models import VertebraModel

    v = procedural_vertebra("L3")
    R = Rotation.from_euler("XYZ", [8.0, -5.0, 12.0], degrees=True).as_matrix()
    t = np.array([3.0, -40.0, 120.0])
    V_model = v.vertices @ R.T + t                       # the vertebra in the CT (RAS)
    frames = {}
    for name, turn in (("ras", np.eye(3)), ("lps-tilted", np.diag([-1.0, -1.0, 1.0])
                                            @ Rotation.from_euler("xy", [6.0, -7.0], degrees=True).as_matrix())):
        F = np.eye(4)
        F[:3, :3], F[:3, 3] = turn, t + [1.0, 2.0, -3.0]
        local = (V_model - F[:3, 3]) @ F[:3, :3]          # local = F^-1 model
        m = VertebraModel("L3", local, v.faces, F)
        to_local, src = anatomical_frames({"L3": m}, {}, compute=model_anatomical_frame)
        assert src["L3"] == "computed"
        frames[name] = F @ to_local["L3"]                 # local-anatomical -> model
    assert axis_angles_deg(frames["lps-tilted"][:3, :3], frames["ras"][:3, :3]).max() < 1e-6
    assert np.allclose(frames["lps-tilted"][:3, 3], frames["ras"][:3, 3], atol=1e-6)
    assert axis_angles_deg(frames["ras"][:3, :3], R).max() < 1.0
    assert np.linalg.norm(frames["ras"][:3, 3] - t) < 1.0
