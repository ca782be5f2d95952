"""Small simulated cases: the contract (check_case.py, read_case), truth, determinism."""
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spinereport.case import read_case
from spinereport.sim.simulate import SIM_VERSION, ensure_demo_cases, marker_panels, simulate_case, simulation_record

#: The contract's independent checker (a copy of the one that ships with the contract).
CHECK = Path(__file__).resolve().parent / "tools" / "check_case.py"
SMALL = dict(levels="C6-C7", pixel_mm=1.0)


def _digest(case: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(case.rglob("*")):
        if f.is_file() and f.name != "simulation.json":
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    return {
        "eos": simulate_case(root / "eos", modality="eos", seed=5, **SMALL),
        "conv": simulate_case(root / "conv", modality="conventional", seed=5, **SMALL),
        "posture": simulate_case(root / "posture", modality="eos", seed=6, mode="posture",
                                 scoliosis_deg=20.0, axial_rotation_deg=10.0, levels="L1-L2",
                                 pixel_mm=1.0),
        "nodet": simulate_case(root / "nodet", modality="conventional", seed=5, detections=False,
                               levels="C7", pixel_mm=1.0),
    }


@pytest.mark.parametrize("name", ["eos", "conv", "posture"])
def test_check_case_accepts(cases, name):
    r = subprocess.run([sys.executable, str(CHECK), str(cases[name])], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 problem(s)" in r.stdout


@pytest.mark.parametrize("name", ["eos", "conv", "posture", "nodet"])
def test_read_case(cases, name):
    case = read_case(cases[name])
    want = {"eos": ["C6", "C7"], "conv": ["C6", "C7"], "nodet": ["C7"],
            "posture": ["L1", "L2"]}[name]
    assert case.levels == want
    assert not case.level_problems
    assert set(case.truth) == set(want)
    assert case.ct_is_truth == (name != "posture")
    for lv in want:
        for view in ("frontal", "lateral"):
            assert len(case.points[lv][view].contour) == 20
    if name == "conv":
        assert len(case.markers) == 54
        assert set(case.detections["frontal"]) == set(case.markers)
    if name == "nodet":
        assert not case.detections.get("frontal") and not case.detections.get("lateral")


def test_phantom_truth_is_the_ct(cases):
    case = read_case(cases["eos"])
    F = {lv: m.frame_ct for lv, m in case.models.items()}
    rel_truth = np.linalg.inv(case.truth["C7"]) @ case.truth["C6"]
    rel_ct = np.linalg.inv(F["C7"]) @ F["C6"]
    assert np.allclose(rel_truth, rel_ct, atol=1e-6)


def test_posture_truth_differs_from_ct(cases):
    case = read_case(cases["posture"])
    F = {lv: m.frame_ct for lv, m in case.models.items()}
    rel_truth = np.linalg.inv(case.truth["L2"]) @ case.truth["L1"]
    rel_ct = np.linalg.inv(F["L2"]) @ F["L1"]
    assert np.abs(rel_truth[:3, :3] - rel_ct[:3, :3]).max() > 0.02


def test_deterministic_per_seed(cases, tmp_path):
    again = simulate_case(tmp_path / "eos", modality="eos", seed=5, **SMALL)
    assert _digest(again) == _digest(cases["eos"])
    other = simulate_case(tmp_path / "eos6", modality="eos", seed=6, **SMALL)
    assert _digest(other) != _digest(cases["eos"])


def test_refuses_to_overwrite_and_bad_input(cases, tmp_path):
    with pytest.raises(FileExistsError):
        simulate_case(cases["eos"], modality="eos", seed=5, **SMALL)
    with pytest.raises(ValueError):
        simulate_case(tmp_path / "x", modality="mri", seed=1, **SMALL)
    with pytest.raises(ValueError):
        simulate_case(tmp_path / "x", modality="eos", seed=1, levels="C7-S1")
    assert not (tmp_path / "x").exists()


def test_marker_panels_not_edge_on():
    m = marker_panels()
    assert len(m) == 54
    for p in "ABC":
        X = np.array([v for k, v in m.items() if k[0] == p])
        # each panel spans both world X and world Y: seen at 45 degrees in both views
        assert np.ptp(X[:, 0]) > 40 and np.ptp(X[:, 1]) > 40
        assert X[:, 2].min() > 780.0


def test_ensure_demo_cases(tmp_path):
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(
        '[[case]]\nname = "tiny"\nmodality = "eos"\nlevels = "C7"\nseed = 1\npixel_mm = 1.5\n')
    first = ensure_demo_cases(tmp_path / "cases", recipe_file=recipe)
    assert first == [tmp_path / "cases" / "tiny"]
    stamp = (first[0] / "frontal.png").stat().st_mtime_ns
    assert ensure_demo_cases(tmp_path / "cases", recipe_file=recipe) == first
    assert (first[0] / "frontal.png").stat().st_mtime_ns == stamp
    assert json.loads((first[0] / "simulation.json").read_text())["recipe"]["seed"] == 1


def test_ensure_demo_cases_in_parallel_writes_what_one_process_writes(tmp_path):
    recipe = tmp_path / "recipe.toml"
    recipe.write_text("".join(f'[[case]]\nname = "t{i}"\nmodality = "eos"\nlevels = "C7"\nseed = {i}\n'
                              f'pixel_mm = 1.5\n' for i in (1, 2)))
    two = ensure_demo_cases(tmp_path / "two", recipe_file=recipe, jobs=2)
    one = ensure_demo_cases(tmp_path / "one", recipe_file=recipe, jobs=1)
    assert [p.name for p in two] == [p.name for p in one] == ["t1", "t2"]
    for a, b in zip(two, one):
        assert _digest(a) == _digest(b)


def test_the_packaged_demo_recipes_are_valid():
    """The recipes shipped in the package name three cases whose keys simulate_case takes."""
    import inspect
    import tomllib

    from spinereport.data import DEMO_RECIPE, files

    cases = tomllib.loads((files() / DEMO_RECIPE).read_text())["case"]
    assert [c["name"] for c in cases] == ["demo-eos", "demo-conventional", "demo-eos-scoliosis"]
    params = set(inspect.signature(simulate_case).parameters)
    for c in cases:
        assert set(c) - {"name"} <= params


def test_marker_shadows_apart():
    from spinereport.sim.simulate import conventional_cameras

    cams, _ = conventional_cameras(np.random.default_rng(0), (4230, 2620), 0.2)
    X = np.array(list(marker_panels().values()))
    for cam in cams.values():
        uv = cam.project(X)
        assert (uv > 100).all() and (uv < [2520, 4130]).all()         # well inside the image
        d = np.linalg.norm(uv[:, None] - uv[None], axis=2) + 1e9 * np.eye(len(X))
        assert d.min() * 0.2 > 6.0                                     # mm at the detector


def test_cli_bad_arguments_exit_2(tmp_path, capsys):
    import argparse

    from spinereport.sim import simulate

    ap = argparse.ArgumentParser()
    simulate.add_arguments(ap)
    args = ap.parse_args([str(tmp_path / "c"), "--modality", "eos", "--levels", "L9", "--quiet"])
    assert simulate.run(args) == 2
    assert "L9" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_written_ct_gives_the_models_back(tmp_path):
    """The simulated clinical CT and labels, through ``spinereport models``, give the case's
    levels, frames near the true body centroids and anatomical axes near the true ones.
    The case's own models, made from that CT, come with the ``models.json`` that
    ``spinereport models`` writes, which the case reader takes the CT's voxel size from."""
    from spinereport.axes import axis_angles_deg
    from spinereport.ctmodels import build_models

    case = simulate_case(tmp_path / "c", modality="eos", seed=2, levels="T12-L1", pixel_mm=2.0, models="ct",
                         write_ct=True, ct_protocol="iso-1.5", bone_density="osteoporotic")
    doc = json.loads((case / "models" / "models.json").read_text())
    assert doc["ct"] == "ct/ct.nii.gz" and {e["status"] for e in doc["levels"].values()} == {"ok"}
    assert read_case(case).models_ct_spacing_mm == pytest.approx((1.5, 1.5, 1.5))
    built = build_models(case / "ct" / "ct.nii.gz", case / "ct" / "labels.nii.gz", tmp_path / "m")
    assert list(built) == ["T12", "L1"]
    frames = json.loads((case / "frames.json").read_text())
    for lv, b in built.items():
        assert np.linalg.norm(b.frame[:3, 3] - np.asarray(frames[lv])[:3, 3]) < 1.0
        assert axis_angles_deg(b.anatomical[:3, :3], np.asarray(frames["anatomical"][lv])[:3, :3]).max() < 2.0


# ---------------------------------------------------------------- the clinic world

@pytest.fixture(scope="module")
def clinic_case(tmp_path_factory):
    """A rotating-table clinic case on a user-built rig (one panel facing the frontal
    beam, two edge-on to it, a chest behind them), three operators, small and coarse."""
    root = tmp_path_factory.mktemp("clinic")
    return simulate_case(root / "conv", modality="conventional", levels="T6-T7", seed=3, world="clinic",
                         operators=3, rig="facing-edge-on", pixel_mm=0.5)


def test_clinic_case_keeps_the_contract(clinic_case):
    r = subprocess.run([sys.executable, str(CHECK), str(clinic_case)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 problem(s)" in r.stdout
    case = read_case(clinic_case)
    assert case.levels == ["T6", "T7"] and not case.level_problems
    sim = json.loads((clinic_case / "simulation.json").read_text())
    assert sim["world"] == "clinic" and sim["recipe"]["rig"] == "facing-edge-on"
    assert len(sim["clinic"]["operators"]) == 3 and sim["clinic"]["torso_parts"] > 150
    # every operator picks every level, each in their own way
    draws = [json.loads((clinic_case / "points.json").read_text())] + [
        json.loads((clinic_case / "operators" / f"points-{k:02d}.json").read_text()) for k in (2, 3)]
    for d in draws:
        assert set(d) == {"T6", "T7"} and 18 <= len(d["T6"]["frontal"]["contour"]) <= 24
    assert draws[0]["T6"]["frontal"]["center"] != draws[1]["T6"]["frontal"]["center"]


def test_clinic_radiographs_show_the_chest(clinic_case):
    """Ribs, lungs and arms are in the picture: the lung fields beside the spine are darker than
    the mediastinum, and the image's range is wide."""
    case = read_case(clinic_case)
    img = case.images["frontal"].astype(float)
    cam_row = int(np.mean([p.center[1] for p in case.points["T6"].values()][:1]))
    col = int(case.points["T6"]["frontal"].center[0])
    row = img[cam_row]
    lung = row[col - 160:col - 80].mean()           # 40-80 mm to the side (0.5 mm pixels)
    assert lung < row[col - 10:col + 10].mean() - 500
    assert np.percentile(img, 99) - np.percentile(img, 1) > 5000


def test_clinic_rig_markers_are_found_without_detections(clinic_case):
    """On one panel facing the frontal beam and two edge-on to it, with a chest
    behind them, the finder identifies the balls of both views."""
    from spinereport.markers import find_markers

    cal = json.loads((clinic_case / "calibration.json").read_text())
    case = read_case(clinic_case)
    for view in ("frontal", "lateral"):
        found = find_markers(case.images[view], case.markers, spacing_mm=case.spacing_mm, view=view,
                             hints=case.calibration_hints)
        assert len(found) >= 0.7 * len(cal[view]), view
        d = np.array([np.linalg.norm(found[i] - np.asarray(cal[view][i])) for i in found])
        assert np.median(d) < 0.8 and d.max() < 2.0, (view, np.median(d), d.max())


def test_clean_world_draws_leave_points_json_alone(tmp_path, cases):
    more = simulate_case(tmp_path / "eos", modality="eos", seed=5, operators=3, **SMALL)
    assert (more / "points.json").read_bytes() == (cases["eos"] / "points.json").read_bytes()
    a = json.loads((more / "operators" / "points-02.json").read_text())
    b = json.loads((more / "operators" / "points-03.json").read_text())
    assert a["C6"]["frontal"]["contour"] != b["C6"]["frontal"]["contour"]


@pytest.mark.parametrize("kwargs,match", [
    (dict(world="dream"), "world must be"),
    (dict(world="clinic", rig="tripod"), "rig must be"),
    (dict(world="clinic", arms="up"), "arms must be"),
    (dict(rig="corner"), "clinic world"),
    (dict(world="clinic", operators=0), "operators"),
    (dict(world="clinic", operators_without=("bias", "shaky")), "unknown operator habits"),
    (dict(operators_without=("slips",)), "clinic world"),
])
def test_clinic_arguments_are_checked(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        simulate_case(tmp_path / "x", modality="conventional", seed=1, **SMALL, **kwargs)
    assert not (tmp_path / "x").exists()


def test_a_case_of_another_simulator_version_is_not_reused(tmp_path, cases):
    """The benchmarks keep their simulated cases; one written by another SIM_VERSION (or
    half written) is simulated again."""
    src = cases["eos"]
    assert simulation_record(src)["sim_version"] == SIM_VERSION
    old = tmp_path / "old"
    old.mkdir()
    (old / "case.toml").write_text((src / "case.toml").read_text())
    sim = json.loads((src / "simulation.json").read_text())
    (old / "simulation.json").write_text(json.dumps({**sim, "sim_version": SIM_VERSION - 1}))
    assert simulation_record(old) is None
    (old / "simulation.json").write_text(json.dumps(sim))
    assert simulation_record(old)["recipe"] == sim["recipe"]
    (old / "simulation.json").write_text("{half written")
    assert simulation_record(old) is None
    (old / "case.toml").unlink()
    (old / "simulation.json").write_text(json.dumps(sim))
    assert simulation_record(old) is None
