"""End to end on small synthetic cases: the fit recovers the true pose."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinereport.pipeline import run_case, run_to_dir, RunOptions
from synthetic import pose, write_case


def _pose_error(T_est, T_true):
    dR = T_est[:3, :3] @ T_true[:3, :3].T
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec()))
    return ang, np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])


@pytest.mark.parametrize("modality", ["eos", "conventional"])
def test_fit_recovers_true_pose(tmp_path, modality):
    root, truth, _ = write_case(tmp_path / f"syn-{modality}", modality=modality, levels=("L4", "L5"), seed=3)
    res = run_case(root).result
    for lv, T in truth.items():
        r = res.levels[lv]
        assert r.status == "ok", r.reason
        ang, dist = _pose_error(r.pose, T)
        assert ang < 0.3 and dist < 0.3, (lv, ang, dist)
        assert r.d_mean_mm < 0.05          # points lie exactly on the true outline
    # relative pose of L4 against L5, and its error against the truth
    assert set(res.relative) == {"L4"} and res.relative["L4"].reference == "L5"
    e = res.errors["L4"]
    assert np.abs(e[:3]).max() < 0.3 and np.abs(e[3:]).max() < 0.3
    assert res.regions["lumbar"].levels == ["L4"]


def test_fit_from_far_rotations(tmp_path):
    """Scoliotic-like pose: 25 deg side bend and 15 deg axial turn, far from the zero start."""
    truth = {"L4": pose([4.0, 25.0, 15.0], [6.0, -4.0, 115.0]), "L5": pose([-3.0, 18.0, 12.0], [2.0, 3.0, 60.0])}
    root, truth, _ = write_case(tmp_path / "syn-far", levels=("L4", "L5"), truth_poses=truth, seed=5)
    res = run_case(root).result
    for lv, T in truth.items():
        ang, dist = _pose_error(res.levels[lv].pose, T)
        assert ang < 0.5 and dist < 0.5, (lv, ang, dist)


def test_lps_models_and_frames(tmp_path):
    root, truth, _ = write_case(tmp_path / "syn-lps", levels=("L4", "L5"), space="LPS", seed=4)
    res = run_case(root).result
    for lv, T in truth.items():
        ang, dist = _pose_error(res.levels[lv].pose, T)
        assert ang < 0.3 and dist < 0.3, (lv, ang, dist)


def test_run_to_dir_writes_results_atomically(tmp_path):
    root, truth, _ = write_case(tmp_path / "case", levels=("L4", "L5"), seed=1)
    before = sorted(p.name for p in root.rglob("*"))
    out = tmp_path / "out"
    assert run_to_dir(root, out, options=RunOptions(report=False)) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["format"] == "spinereport-results/1"
    assert data["case"] == "case" and data["modality"] == "eos"
    assert set(data["levels"]) == {"L4", "L5"}
    assert all(v["status"] == "ok" for v in data["levels"].values())
    assert np.asarray(data["levels"]["L4"]["pose"]).shape == (4, 4)
    assert data["relative"]["L4"]["reference"] == "L5"
    assert len(data["regions"]["lumbar"]["rmse"]) == 6
    # nothing left behind beside the output, nothing written into the case
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case", "out"]
    assert sorted(p.name for p in root.rglob("*")) == before


def test_outputs_are_readable_by_others(tmp_path):
    import os
    import stat

    root, _, _ = write_case(tmp_path / "case", levels=("L4", "L5"), seed=1)
    old = os.umask(0o022)
    try:
        run_to_dir(root, tmp_path / "out", options=RunOptions(report=False))
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "out" / "results.json").stat().st_mode) == 0o644
