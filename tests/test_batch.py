"""spinereport batch: discovery, names, skipping unchanged cases, crashes, index, Dask."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from report_helpers import fake_run_to_dir
from spinereport import batch
from synthetic import write_case


def _cases(root: Path):
    write_case(root / "a", modality="eos", levels=("L4", "L5"), seed=1)
    write_case(root / "group" / "b", modality="conventional", levels=("L4", "L5"), seed=2)
    # same name as a (case.toml name), in another directory
    write_case(root / "group" / "c", modality="eos", levels=("L3",), seed=3)
    toml = (root / "group" / "c" / "case.toml").read_text().replace('name = "c"', 'name = "a"')
    (root / "group" / "c" / "case.toml").write_text(toml)
    write_case(root / "d-unreadable", levels=("L3",), seed=4)
    (root / "d-unreadable" / "case.toml").write_text('modality = "mri"\n')
    write_case(root / "e-crash", levels=("L3",), seed=5)
    (root / "e-crash" / "CRASH").write_text("")
    write_case(root / "f-level", levels=("L3", "L4"), seed=6)
    (root / "f-level" / "FAILLEVEL").write_text("")
    (root / ".hidden").mkdir()
    (root / ".hidden" / "case.toml").write_text("name = 'hidden'\n")


def _rows(summary):
    return {r["case_dir"].split("/cases/")[1]: r for r in summary.rows}


def test_batch_statuses_outputs_and_skipping(tmp_path):
    root, out = tmp_path / "cases", tmp_path / "out"
    _cases(root)
    s = batch.run_batch(root, out, jobs=2, runner=fake_run_to_dir, progress=False)
    rows = _rows(s)
    assert set(rows) == {"a", "group/b", "group/c", "d-unreadable", "e-crash", "f-level"}
    assert rows["a"]["status"] == "ok" and rows["group/b"]["status"] == "ok"
    assert rows["group/c"]["status"] == "failed" and "duplicate case name 'a'" in rows["group/c"]["message"]
    assert rows["d-unreadable"]["status"] == "unreadable" and "modality" in rows["d-unreadable"]["message"]
    assert rows["e-crash"]["status"] == "error" and "simulated crash" in rows["e-crash"]["message"]
    assert rows["f-level"]["status"] == "failed" and rows["f-level"]["failed_levels"] == ["L3"]
    assert s.exit_code == 1

    # outputs in place, nothing half-written left in OUT
    a = out / "a"
    for f in ("results.json", "batch.json", "case.log"):
        assert (a / f).is_file(), f
    assert json.loads((a / "results.json").read_text())["case"] == "a"
    assert "fake fit of 2 levels" in (a / "case.log").read_text()
    crash = out / "e-crash"
    assert not (crash / "results.json").exists()
    assert "Traceback" in (crash / "case.log").read_text()
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["a", "b", "d-unreadable", "e-crash", "f-level", "index.html", "summary.json"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["format"] == batch.SUMMARY_FORMAT and summary["exit_code"] == 1
    assert [c["name"] for c in summary["cases"]] == ["a", "d-unreadable", "e-crash", "f-level", "b", "a"]
    ra = next(c for c in summary["cases"] if c["case_dir"].endswith("/a"))
    assert ra["levels_ok"] == 2 and ra["worst_d_mean_mm"] > 0
    assert set(ra["regions"]) == {"lumbar"} and len(ra["regions"]["lumbar"]["rmse"]) == 6
    html = (out / "index.html").read_text()
    assert 'href="a/results.json"' in html and "duplicate case name" in html

    # unchanged cases are skipped; a changed file or --force runs again
    mtime = (a / "batch.json").stat().st_mtime_ns
    s2 = batch.run_batch(root, out, jobs=2, runner=fake_run_to_dir, progress=False)
    r2 = _rows(s2)
    assert not r2["a"]["ran"] and not r2["group/b"]["ran"] and not r2["f-level"]["ran"]
    assert r2["a"]["status"] == "ok" and r2["a"]["links"]["results"] == "a/results.json"
    assert r2["e-crash"]["ran"] and r2["d-unreadable"]["ran"]     # failed runs are retried
    assert (a / "batch.json").stat().st_mtime_ns == mtime
    pts = root / "group" / "b" / "points.json"
    pts.write_text(pts.read_text() + " ")
    r3 = _rows(batch.run_batch(root, out, jobs=1, runner=fake_run_to_dir, progress=False))
    assert r3["group/b"]["ran"] and not r3["a"]["ran"]
    r4 = _rows(batch.run_batch(root, out, jobs=2, runner=fake_run_to_dir, force=True, progress=False))
    assert r4["a"]["ran"] and r4["group/b"]["ran"]
    assert batch.run_batch(root, out, runner=fake_run_to_dir, progress=False, version="9.9").changed
    # other options are a change too (e.g. --no-image-contours), and so is going back to the defaults
    paper = {"report": False, "image_contours": False}      # the fake runner's options are a dict
    batch.run_batch(root, out, runner=fake_run_to_dir, progress=False)
    assert not _rows(batch.run_batch(root, out, runner=fake_run_to_dir, progress=False))["a"]["ran"]
    r5 = _rows(batch.run_batch(root, out, runner=fake_run_to_dir, progress=False, options=paper))
    r6 = _rows(batch.run_batch(root, out, runner=fake_run_to_dir, progress=False, options=paper))
    r7 = _rows(batch.run_batch(root, out, runner=fake_run_to_dir, progress=False))
    assert r5["a"]["ran"] and not r6["a"]["ran"] and r7["a"]["ran"]
    assert r5["a"]["status"] == r6["a"]["status"] == "ok"


def test_a_dying_worker_spares_the_others(tmp_path):
    root, out = tmp_path / "cases", tmp_path / "out"
    write_case(root / "ok1", levels=("L3",), seed=1)
    write_case(root / "ok2", levels=("L3",), seed=2)
    write_case(root / "dies", levels=("L3",), seed=3)
    (root / "dies" / "DIE").write_text("")
    s = batch.run_batch(root, out, jobs=2, runner=fake_run_to_dir, progress=False)
    st = {r["name"]: r["status"] for r in s.rows}
    assert st == {"dies": "error", "ok1": "ok", "ok2": "ok"}
    assert "died" in next(r for r in s.rows if r["name"] == "dies")["message"]
    assert s.exit_code == 1
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_input_hash_and_names(tmp_path):
    write_case(tmp_path / "x", levels=("L3",))
    h = batch.input_hash(tmp_path / "x", version="1")
    assert h == batch.input_hash(tmp_path / "x", version="1")
    assert h != batch.input_hash(tmp_path / "x", version="2")
    (tmp_path / "x" / "models" / "L3.stl").write_bytes((tmp_path / "x" / "models" / "L3.stl").read_bytes() + b"\0")
    assert h != batch.input_hash(tmp_path / "x", version="1")
    assert batch.case_name(tmp_path / "x") == "x"
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "case.toml").write_text('name = "  named  "\n')
    assert batch.case_name(tmp_path / "y") == "named"
    (tmp_path / "y" / "case.toml").write_text('name = [\n')
    assert batch.case_name(tmp_path / "y") == "y"
    assert batch.find_cases(tmp_path) == [tmp_path / "x", tmp_path / "y"]
    assert batch.find_cases(tmp_path, exclude=[tmp_path / "y"]) == [tmp_path / "x"]


def test_cli_usage_errors(tmp_path, capsys, monkeypatch):
    from spinereport.cli import main

    assert main(["batch", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert main(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--jobs", "0"]) == 2
    with pytest.raises(SystemExit) as e:
        main(["batch", str(tmp_path)])
    assert e.value.code == 2
    # --mail-to without any SMTP host is a usage error, caught before running anything
    for k in [k for k in os.environ if k.startswith("SPINEREPORT_SMTP")]:
        monkeypatch.delenv(k)
    assert main(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--mail-to", "x@y"]) == 2
    assert "SMTP host" in capsys.readouterr().err


def _strip_times(d):
    """results.json without its timings and timestamps."""
    if isinstance(d, dict):
        return {k: _strip_times(v) for k, v in d.items() if k not in ("seconds", "created")}
    if isinstance(d, list):
        return [_strip_times(v) for v in d]
    return d


@pytest.mark.slow
def test_dask_cluster_gives_the_same_outputs(tmp_path, monkeypatch):
    from distributed import Client, LocalCluster

    root = tmp_path / "cases"
    write_case(root / "p", levels=("L3", "L4"), seed=1)
    write_case(root / "q", modality="conventional", levels=("L4", "L5"), seed=2)
    local = batch.run_batch(root, tmp_path / "local", jobs=2, runner=fake_run_to_dir, progress=False)
    # the workers are new processes: they must find the tests' helper modules
    here = str(Path(__file__).resolve().parent)
    monkeypatch.setenv("PYTHONPATH", here + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        remote = batch.run_batch(root, tmp_path / "dask", executor=client.get_executor(),
                                 runner=fake_run_to_dir, progress=False)
        pids = {int(p) for p in client.run(os.getpid).values()}
        # and through the command line: --scheduler ADDRESS
        from spinereport.cli import main

        (tmp_path / "bad" / "x").mkdir(parents=True)
        (tmp_path / "bad" / "x" / "case.toml").write_text('modality = "pet"\n')
        code = main(["batch", str(tmp_path / "bad"), "--out", str(tmp_path / "bad-out"), "--no-progress",
                     "--scheduler", cluster.scheduler_address])
        assert code == 1
        assert json.loads((tmp_path / "bad-out" / "x" / "batch.json").read_text())["status"] == "unreadable"
    assert os.getpid() not in pids
    assert [r["status"] for r in remote.rows] == [r["status"] for r in local.rows] == ["ok", "ok"]
    for name in ("p", "q"):
        a = json.loads((tmp_path / "local" / name / "results.json").read_text())
        b = json.loads((tmp_path / "dask" / name / "results.json").read_text())
        assert _strip_times(a) == _strip_times(b)


def test_find_cases_follows_links_once(tmp_path):
    """Cases linked into the night's directory are found; a loop of links ends; two
    links to one case give it once."""
    store = tmp_path / "store"
    write_case(store / "kept", levels=("L3",))
    root = tmp_path / "night"
    (root / "sub").mkdir(parents=True)
    (root / "linked").symlink_to(store / "kept")
    (root / "again").symlink_to(store / "kept")
    (root / "sub" / "loop").symlink_to(root)
    found = batch.find_cases(root)
    assert len(found) == 1 and found[0].resolve() == (store / "kept").resolve()


def test_the_largest_cases_start_first_and_the_rows_keep_path_order(tmp_path):
    from concurrent.futures import Executor, Future

    class Recording(Executor):
        """Runs each task at once, in this process, and notes the order they came in."""

        def __init__(self):
            self.order = []

        def submit(self, fn, task):
            self.order.append(task.name)
            f = Future()
            f.set_result(fn(task))
            return f

    root, out = tmp_path / "cases", tmp_path / "out"
    write_case(root / "a-small", levels=("L5",), seed=1)
    write_case(root / "b-large", levels=("L2", "L3", "L4", "L5"), seed=2)
    write_case(root / "c-medium", levels=("L4", "L5"), seed=3)
    sizes = {d.name: batch.case_bytes(d) for d in root.iterdir()}
    assert sizes["b-large"] > sizes["c-medium"] > sizes["a-small"]
    ex = Recording()
    s = batch.run_batch(root, out, executor=ex, runner=fake_run_to_dir, progress=False)
    assert ex.order == ["b-large", "c-medium", "a-small"]
    assert [r["name"] for r in s.rows] == ["a-small", "b-large", "c-medium"]
    assert s.exit_code == 0


def test_rows_carry_the_headline_clinical_parameters(tmp_path):
    root, out = tmp_path / "cases", tmp_path / "out"
    write_case(root / "p", levels=("L3", "L4", "L5"), seed=4, contour_noise_px=0.5)
    write_case(root / "q", levels=("L4",), seed=5)
    s = batch.run_batch(root, out, jobs=1, runner=fake_run_to_dir, progress=False)
    summary = json.loads((out / "summary.json").read_text())
    rows = {c["name"]: c for c in summary["cases"]}
    cp = rows["p"]["clinical"]
    assert set(cp) == set(batch.HEADLINE)
    assert cp["cobb"]["deg"] is not None and cp["cobb"]["sd"] > 0 and cp["cobb"]["upper"] in ("L3", "L4")
    assert cp["kyphosis_T4_T12"] == {"deg": None, "sd": None}
    # one level: no Cobb angle, the same keys
    assert rows["q"]["clinical"]["cobb"]["deg"] is None and set(rows["q"]["clinical"]) == set(cp)
    html = (out / "index.html").read_text()
    assert 'class="sortable"' in html and "Apical rotation (°)" in html
    assert f'data-sort="{cp["cobb"]["deg"]}"' in html
    assert 0.0 <= cp["cobb"]["ends_share"] <= 1.0 and rows["q"]["clinical"]["cobb"]["ends_share"] is None
    assert s.exit_code == 0
    # ends that the pose draws often trade for others are flagged in the index
    next(r for r in s.rows if r["name"] == "p")["clinical"]["cobb"]["ends_share"] = 0.57
    batch.write_index(s, out)
    assert "these ends in 57 % of draws" in (out / "index.html").read_text()
