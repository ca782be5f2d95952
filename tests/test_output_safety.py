"""Nothing lost, ever: output directories, odd case names, locks, workers that outlive
their batch, and inputs whose faults must be named. Through the real command line
(subprocesses, signals, real files) wherever the behaviour is the command's."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import trimesh

from spinereport import batch
from spinereport.case import read_case
from spinereport.outputs import OutputError, check_output_dir
from report_helpers import fake_run_to_dir
from procs import cli_env, wait_for
from synthetic import write_case

REPO = Path(__file__).resolve().parents[1]
LEVELS2 = ("L4", "L5")


def _cli(*args, cwd=None, timeout=300, env=None):
    return subprocess.run([sys.executable, "-m", "spinereport.cli", *map(str, args)], cwd=cwd or REPO,
                          env=env or cli_env(), capture_output=True, text=True, timeout=timeout)


def _snapshot(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A valid two-level EOS case (written once; tests copy it where they change it)."""
    d = tmp_path_factory.mktemp("small")
    root, _, _ = write_case(d / "case", levels=LEVELS2, seed=7)
    return root


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ================================================================ output directories

def test_run_writes_beside_what_the_directory_holds_and_a_rerun_replaces_only_its_own(small, tmp_path):
    out = tmp_path / "r"
    (out / "other").mkdir(parents=True)
    (out / "keep.txt").write_text("x")
    (out / "other" / "note.txt").write_text("y")
    r = _cli("run", small, "--out", out, "--no-report")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt", "other", "results.json"]
    first = (out / "results.json").stat().st_mtime_ns
    # as an earlier run with its report would have left them
    (out / "report.html").write_text("<p>earlier report</p>")
    (out / "figures").mkdir()
    (out / "figures" / "L4-frontal.jpg").write_bytes(b"jpeg")
    r = _cli("run", small, "--out", out, "--no-report")
    assert r.returncode == 0, r.stderr
    # the rerun replaced its own files, took the earlier report away, left the rest
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt", "other", "results.json"]
    assert (out / "results.json").stat().st_mtime_ns != first
    assert (out / "keep.txt").read_text() == "x" and (out / "other" / "note.txt").read_text() == "y"


@pytest.mark.parametrize("where", ["case", "inside", "parent"])
def test_run_refuses_an_output_that_is_inside_or_contains_the_case(small, tmp_path, where):
    case = _copy(small, tmp_path / "cases" / "c")
    out = {"case": case, "inside": case / "out", "parent": case.parent}[where]
    before = _snapshot(tmp_path / "cases")
    t0 = time.monotonic()
    r = _cli("run", case, "--out", out)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "case" in r.stderr and str(case) in r.stderr
    assert _snapshot(tmp_path / "cases") == before
    assert time.monotonic() - t0 < 30


def test_run_refuses_a_directory_holding_files_of_ours_that_we_did_not_write(small, tmp_path):
    out = tmp_path / "site"
    out.mkdir()
    (out / "report.html").write_text("<p>the lab's own page</p>")
    r = _cli("run", small, "--out", out)
    assert r.returncode == 2 and "report.html" in r.stderr and "not overwritten" in r.stderr
    assert (out / "report.html").read_text() == "<p>the lab's own page</p>"
    assert sorted(p.name for p in out.iterdir()) == ["report.html"]


def test_run_into_the_working_directory(small, tmp_path):
    r = _cli("run", small, "--out", ".", "--no-report", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "results.json").is_file()


def test_an_output_name_too_long_is_refused_before_the_fit(small, tmp_path):
    out = tmp_path / ("x" * 300)
    r = _cli("run", small, "--out", out)
    assert r.returncode == 2 and "too long" in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(OutputError, match="too long"):
        check_output_dir(out)
    assert list(tmp_path.iterdir()) == []


def test_a_read_only_output_is_refused_before_the_fit(small, tmp_path):
    """On a read-only file system (a read-only bind mount, as root) or in a directory
    without write permission (otherwise): exit 2 in one line, in seconds, nothing fitted."""
    ro = tmp_path / "ro"
    ro.mkdir()
    args = [sys.executable, "-m", "spinereport.cli", "run", str(small), "--out", str(ro / "out"), "-v"]
    if os.geteuid() == 0:
        script = f'mount --bind -o ro "{ro}" "{ro}" && mount -o remount,bind,ro "{ro}" && exec "$@"'
        args = ["unshare", "--mount", "sh", "-c", script, "sh", *args]
    else:
        ro.chmod(0o555)
    t0 = time.monotonic()
    r = subprocess.run(args, cwd=REPO, env=cli_env(), capture_output=True, text=True, timeout=120)
    took = time.monotonic() - t0
    ro.chmod(0o755)
    assert r.returncode == 2, r.stderr
    assert "cannot write there" in r.stderr
    assert ("Read-only file system" in r.stderr) == (os.geteuid() == 0)
    assert "L4: ok" not in r.stderr, "it fitted before refusing"
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert took < 20
    assert list(ro.iterdir()) == []


def test_a_failed_report_spares_the_results(small, tmp_path, monkeypatch, capsys):
    """The report fails (here: its writer raises; the wheel test removes the templates of
    an installed copy): results.json is written and says why, the run says so in one
    line and exits 1."""
    import spinereport.report
    from spinereport.cli import main

    def broken(*args, **kwargs):
        raise RuntimeError("report templates not found")

    monkeypatch.setattr(spinereport.report, "write_report", broken)
    out = tmp_path / "out"
    assert main(["run", str(small), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and "report could not be written" in lines[0], err
    assert "report templates not found" in lines[0] and "Traceback" not in err
    res = json.loads((out / "results.json").read_text())
    assert all(lv["status"] == "ok" for lv in res["levels"].values())
    assert "report templates not found" in res["report_error"]
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]


# ================================================================ batch

def test_batch_refuses_its_root_or_a_case_as_output(small, tmp_path):
    root = tmp_path / "cases"
    _copy(small, root / "a")
    before = _snapshot(root)
    for out in (root, root / "a", root / "a" / "out"):
        r = _cli("batch", root, "--out", out, "--no-progress")
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert _snapshot(root) == before


def test_batch_never_writes_into_a_case_directory_through_a_name(small, tmp_path):
    """OUT holds the cases' root; a case named like that root would have its output
    directory contain the root: that case is failed, the others run, no case is touched."""
    out = tmp_path / "out"
    root = out / "cases"
    _copy(small, root / "good")
    bad = _copy(small, root / "named-cases")
    toml = (bad / "case.toml").read_text().replace('name = "case"', 'name = "cases"')
    (bad / "case.toml").write_text(toml)
    before = _snapshot(root)
    r = _cli("batch", root, "--out", out, "--no-progress", "--jobs", "1")
    assert r.returncode == 1, r.stderr
    rows = {c["name"]: c for c in json.loads((out / "summary.json").read_text())["cases"]}
    assert rows["case"]["status"] == "ok"
    assert rows["cases"]["status"] == "failed" and "contains the case directory" in rows["cases"]["message"]
    assert _snapshot(root) == before


def test_odd_and_long_case_names_never_stop_the_batch(small, tmp_path):
    """(The fit is the batch tests' stand-in: what is tested is where the batch puts each
    case and how the index links it.)"""
    root, out = tmp_path / "cases", tmp_path / "out"
    names = {"long": "p" * 300, "hash": "patient #12", "slash": "ward 3/bed 4", "dot": ".hidden-name",
             "index": "index.html"}
    for key, name in names.items():
        c = _copy(small, root / key)
        (c / "case.toml").write_text((c / "case.toml").read_text().replace('name = "case"', f'name = "{name}"'))
    s = batch.run_batch(root, out, jobs=2, runner=fake_run_to_dir, progress=False)
    assert s.exit_code == 0, [r["message"] for r in s.rows]
    summary = json.loads((out / "summary.json").read_text())
    rows = {c["name"]: c for c in summary["cases"]}
    assert set(rows) == set(names.values())
    assert all(c["status"] == "ok" for c in rows.values()), [c["message"] for c in rows.values()]
    dirs = {c["name"]: c["dir"] for c in rows.values()}
    assert len(set(dirs.values())) == len(dirs)
    assert len(dirs["p" * 300].encode()) <= batch.MAX_DIR_BYTES
    assert dirs["ward 3/bed 4"] == "ward 3%2Fbed 4" and dirs[".hidden-name"] == "%2Ehidden-name"
    assert dirs["index.html"] != "index.html" and (out / "index.html").is_file()
    for d in dirs.values():
        assert (out / d / "results.json").is_file() and (out / d / "batch.json").is_file()
    index = (out / "index.html").read_text()
    assert 'href="patient%20%2312/results.json"' in index
    assert 'href="patient #12/results.json"' not in index
    # a second night: every case unchanged, found again under its encoded directory
    s = batch.run_batch(root, out, jobs=2, runner=fake_run_to_dir, progress=False)
    assert s.exit_code == 0 and all(not r["ran"] for r in s.rows)


def test_case_dir_names_are_distinct_and_safe():
    names = ["a", "a/b", "a%2Fb", ".x", "%2Ex", "index.html", "summary.json", "x" * 500, "x" * 501,
             "é" * 200, "tab\there", "ok name #1"]
    dirs = [batch.case_dir_name(n) for n in names]
    assert len(set(dirs)) == len(dirs)
    for d in dirs:
        assert "/" not in d and not d.startswith(".") and d not in ("index.html", "summary.json")
        assert len(d.encode()) <= batch.MAX_DIR_BYTES and "\t" not in d
    assert batch.case_dir_name("ok name #1") == "ok name #1"


def _fitting(out: Path):
    """Staging directories of cases whose first level has been fitted."""
    def cond():
        busy = []
        for work in out.glob(".spinereport-staging-*"):
            try:
                if f"{LEVELS2[0]}: ok" in (work / "case.log").read_text():
                    busy.append(work)
            except OSError:
                pass
        return busy if len(busy) >= 2 else None
    return cond


def _children(pid: int) -> list[int]:
    """PIDs of the processes whose parent is ``pid``."""
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


@pytest.mark.slow
def test_workers_die_with_a_killed_batch(small, tmp_path):
    """kill -9 of the batch's main process while two workers fit: the workers end within
    seconds (they do not go on to the queued cases), their staging directories go with
    them, and the next batch takes over the lock and completes every case."""
    root, out = tmp_path / "cases", tmp_path / "out"
    for name in ("a", "b", "c"):
        _copy(small, root / name)
        (root / name / "case.toml").write_text((root / name / "case.toml").read_text().replace(
            'name = "case"', f'name = "{name}"'))
    proc = subprocess.Popen([sys.executable, "-m", "spinereport.cli", "batch", str(root), "--out", str(out),
                             "--jobs", "2", "--no-progress"], cwd=REPO, env=cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        wait_for(_fitting(out), proc, what="two workers fitting")
        workers = _children(proc.pid)
        assert len(workers) >= 2, workers
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10 and any(Path(f"/proc/{w}").exists() for w in workers):
            time.sleep(0.05)
        alive = [w for w in workers if Path(f"/proc/{w}").exists()]
        assert not alive, f"workers {alive} still run 10 s after the batch was killed"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not list(out.glob(".spinereport-staging-*")), "a worker left its staging directory"
    done = [d.name for d in out.iterdir() if d.is_dir() and not d.name.startswith(".")]
    assert len(done) < 3, "the workers went on with the queued case"
    assert (out / batch.LOCK_NAME).exists()          # the dead batch's lock: the next batch takes it over


@pytest.mark.slow
def test_a_second_batch_into_the_same_output_is_refused(small, tmp_path):
    root, out = tmp_path / "cases", tmp_path / "out"
    _copy(small, root / "a")
    first = subprocess.Popen([sys.executable, "-m", "spinereport.cli", "batch", str(root), "--out", str(out),
                              "--jobs", "1", "--no-progress"], cwd=REPO, env=cli_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        wait_for(lambda: any(out.glob(".spinereport-staging-*/case.log")), first, what="the first case")
        second = _cli("batch", root, "--out", out, "--no-progress", "--force")
        assert second.returncode == 2, second.stderr
        assert f"another batch (PID {first.pid})" in second.stderr
        _, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
    assert first.returncode == 0, err.decode()[-2000:]
    rows = json.loads((out / "summary.json").read_text())["cases"]
    assert [c["status"] for c in rows] == ["ok"]
    for c in rows:
        assert json.loads((out / c["dir"] / "batch.json").read_text())["status"] == "ok"


def test_the_lock_of_a_dead_process_is_taken_over(tmp_path):
    (tmp_path / batch.LOCK_NAME).write_text("999999999\n")
    with batch.BatchLock(tmp_path) as lock:
        assert (tmp_path / batch.LOCK_NAME).read_text() == f"{os.getpid()}\n"
        with pytest.raises(batch.BatchBusy, match=f"PID {os.getpid()}"):
            batch.BatchLock(tmp_path).__enter__()
        assert lock.fd is not None
    assert not (tmp_path / batch.LOCK_NAME).exists()


# ================================================================ inputs whose faults must be named

def _scaled_model(case: Path, level: str, factor: float):
    m = trimesh.load(case / "models" / f"{level}.stl")
    m.apply_scale(factor)
    m.export(case / "models" / f"{level}.stl")


@pytest.mark.parametrize("factor, unit", [(0.001, "metres"), (1 / 25.4, "inches")])
def test_a_model_in_other_units_fails_its_level_naming_the_unit(small, tmp_path, factor, unit):
    case = _copy(small, tmp_path / "case")
    _scaled_model(case, "L4", factor)
    r = _cli("run", case, "--out", tmp_path / "out", "--no-report")
    assert r.returncode == 1, r.stderr
    levels = json.loads((tmp_path / "out" / "results.json").read_text())["levels"]
    assert levels["L4"]["status"] == "failed" and unit in levels["L4"]["reason"]
    assert "millimetres" in levels["L4"]["reason"]
    assert levels["L5"]["status"] == "ok"


def test_two_model_files_for_one_level_are_an_error_naming_both(small, tmp_path):
    case = _copy(small, tmp_path / "case")
    trimesh.load(case / "models" / "L4.stl").export(case / "models" / "L4.ply")
    c = read_case(case)
    assert "L4.stl" in c.level_problems["L4"] and "L4.ply" in c.level_problems["L4"]
    assert "L5" not in c.level_problems


def test_no_false_warning_for_a_level_that_failed_on_its_mesh(small, tmp_path):
    case = _copy(small, tmp_path / "case")
    assert "L4" in json.loads((case / "frames.json").read_text())
    assert "L4" in json.loads((case / "truth.json").read_text())
    (case / "models" / "L4.stl").write_bytes(b"not a mesh")
    c = read_case(case)
    assert "L4" in c.level_problems
    assert not [w for w in c.warnings if w.startswith("L4:")], c.warnings


@pytest.mark.parametrize("value", ['"false"', "0", "1", '"yes"'])
def test_ct_is_truth_must_be_a_boolean(small, tmp_path, value):
    case = _copy(small, tmp_path / "case")
    toml = (case / "case.toml").read_text()
    assert toml.rstrip().splitlines()[-2] == "[validation]"          # the last table
    (case / "case.toml").write_text(toml + f"ct_is_truth = {value}\n")
    r = _cli("run", case, "--out", tmp_path / "out", "--no-report")
    assert r.returncode == 2 and "validation.ct_is_truth" in r.stderr and "true or false" in r.stderr
    assert not (tmp_path / "out").exists()


def _points(case: Path) -> dict:
    return json.loads((case / "points.json").read_text())


def test_reasons_name_the_actual_fault(small, tmp_path):
    case = _copy(small, tmp_path / "case")
    pts = _points(case)
    pts["L4"]["frontal"]["contour"][0] = [10 ** 400, 5]
    pts["L5"]["frontal"] = "x"
    (case / "points.json").write_text(json.dumps(pts))
    c = read_case(case)
    assert "out of range" in c.level_problems["L4"] and "L4.frontal.contour" in c.level_problems["L4"]
    assert "must be an object" in c.level_problems["L5"] and "'x'" in c.level_problems["L5"]
    assert "missing" not in c.level_problems["L5"]

    toml = (case / "case.toml").read_text()
    head, _, rest = toml.partition("[images]")
    (case / "case.toml").write_text('images = "x"\n' + head + "[images-moved]" + rest)
    r = _cli("run", case, "--out", tmp_path / "out")
    assert r.returncode == 2
    assert "[images]" in r.stderr and "must be a table" in r.stderr and "missing" not in r.stderr
