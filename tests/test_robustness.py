"""Robustness (issue #6): perturbed inputs, interrupted batches, determinism, read-only cases.

* Property-based (hypothesis): perturbed points.json, frames.json, truth.json,
  calibration.json and case.toml make :func:`read_case` return a Case or raise CaseError,
  nothing else; a level that cannot be fitted is in ``Case.level_problems`` with a
  message naming it, and a level whose inputs were left alone is still fittable;
  ``spinereport run`` exits 0, 1 or 2 without a traceback.
* Interrupted batches (SIGKILL, SIGTERM, SIGINT to the whole process group, mid-case):
  no half-written ``OUT/<case>/``, prompt exit, and a rerun completes every case and
  leaves no temporary directory behind.
* Determinism: the same results.json (timings and timestamps aside) whatever ``--jobs``,
  and for two runs of one case.
* A case directory is never written, by ``run`` or ``batch``.
"""
from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from spinereport.case import MIN_CONTOUR_POINTS, VIEWS, Case, CaseError, read_case
from spinereport.cli import main
from spinereport.levels import LEVELS
from procs import cli_env, wait_for
from synthetic import write_case

REPO = Path(__file__).resolve().parents[1]
LEVELS2 = ("L4", "L5")
OUTPUTS = ("results.json", "report.html", "report.pdf")


# ================================================================ perturbed inputs

@pytest.fixture(scope="module")
def base_cases(tmp_path_factory):
    """A valid EOS and a valid conventional case, written once; tests copy them."""
    d = tmp_path_factory.mktemp("base")
    eos, _, _ = write_case(d / "eos", levels=LEVELS2, seed=3)
    conv, _, _ = write_case(d / "conv", modality="conventional", levels=LEVELS2, seed=3)
    return {"eos": eos, "conventional": conv}


# Garbage that goes where a number, a list or an object is expected.
_specials = st.sampled_from([
    math.nan, math.inf, -math.inf, 1e308, -1e308, 10 ** 400, -(10 ** 400), 0, -1, 1e-300,
    "", "12", "3.5", "nan", "L4", None, True, False, [], {}, [1, 2, 3], [[1, 2]], [[[1.0]]],
    ["1", "2"], [math.nan, 1.0], [True, False], {"center": [1, 2]}])
_scalars = st.one_of(
    _specials, st.none(), st.booleans(), st.integers(-10 ** 6, 10 ** 6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=6))
_garbage = st.recursive(
    _scalars,
    lambda kids: st.one_of(st.lists(kids, max_size=4),
                           st.dictionaries(st.text(alphabet="abcdefLT0123456789", max_size=4), kids,
                                           max_size=3)),
    max_leaves=8)
# Keys that may be added: contract keys, level names, views and rubbish.
_extra_keys = st.one_of(st.sampled_from(list(LEVELS) + list(VIEWS) + [
    "center", "contour", "markers", "X1", "T13", "l4", "", "extra"]), st.text(max_size=5))


def _mutate(draw, node):
    """One perturbation somewhere in the JSON value ``node``; returns the new value."""
    if isinstance(node, dict):
        kids = list(node)
    elif isinstance(node, list):
        kids = list(range(len(node)))
    else:
        kids = []
    ops = ["replace", "empty"] + (["descend"] * 6 + ["delete", "add"] if kids else ["add"] * 0)
    if isinstance(node, (dict, list)):
        ops.append("add")
    op = draw(st.sampled_from(ops), label="op")
    # drawn values are copied: sampled_from hands out the same list or dict each time,
    # and a later perturbation changing it in place would change the strategy itself
    if op == "replace":
        return copy.deepcopy(draw(_garbage, label="garbage"))
    if op == "empty":
        return copy.deepcopy(draw(st.sampled_from([[], {}, "", None])))
    if op == "descend":
        k = draw(st.sampled_from(kids), label="child")
        node[k] = _mutate(draw, node[k])
    elif op == "delete":
        k = draw(st.sampled_from(kids), label="delete")
        del node[k]
    elif op == "add":
        if isinstance(node, dict):
            node[draw(_extra_keys, label="key")] = copy.deepcopy(draw(_garbage, label="value"))
        else:
            node.insert(draw(st.integers(0, len(node))), copy.deepcopy(draw(_garbage, label="element")))
    return node


@st.composite
def perturbed(draw, doc):
    """``doc`` with one to three perturbations."""
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        doc = _mutate(draw, doc)
    return doc


def _real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _picks_valid(entry, shape_of, *, centre_only: bool = False) -> bool:
    """Whether a raw points.json entry is usable as the contract says: both views, a
    centre [c, r] and a contour of >= 6 [c, r] pairs, every number finite and inside the
    image. Stricter than the reader may be; only used to check what it let through.
    ``centre_only``: a centre-only level instead, whose contour (missing: none) has fewer
    than 6 pairs in a view, every one as valid."""
    if not isinstance(entry, dict):
        return False
    few = False
    for view in VIEWS:
        v = entry.get(view)
        if not isinstance(v, dict) or not isinstance(v.get("center"), list):
            return False
        H, W = shape_of(view)
        contour = v.get("contour", []) if centre_only else v.get("contour")
        pts = [v["center"]] + (contour if isinstance(contour, list) else [None])
        few = few or len(pts) - 1 < MIN_CONTOUR_POINTS
        if len(pts) - 1 < MIN_CONTOUR_POINTS and not centre_only:
            return False
        for p in pts:
            if not (isinstance(p, list) and len(p) == 2 and all(_real(x) for x in p)):
                return False
            c, r = float(p[0]), float(p[1])
            if not (math.isfinite(c) and math.isfinite(r) and -0.5 <= c <= W - 0.5 and -0.5 <= r <= H - 0.5):
                return False
    return few or not centre_only


def _check_case(case, original: dict, changed: dict):
    """What a successfully read case must satisfy.

    ``original``: the unperturbed JSON documents by file name; ``changed``: the perturbed
    ones (only those that were perturbed).
    """
    assert isinstance(case, Case)
    for lv, msg in case.level_problems.items():
        assert lv in LEVELS
        assert isinstance(msg, str) and lv in msg, (lv, msg)
    points = changed.get("points.json", original["points.json"])
    for lv in case.fittable:
        # nothing unusable gets through as fittable
        assert lv in case.models
        few = lv in case.centre_only
        assert _picks_valid(points.get(lv), case.image_shape, centre_only=few), (lv, few, points.get(lv))
        for view in VIEWS:
            p = case.points[lv][view]
            assert p.center.shape == (2,) and np.isfinite(p.center).all()
            assert p.contour.ndim == 2 and p.contour.shape[1] == 2 and np.isfinite(p.contour).all()
            assert few or len(p.contour) >= MIN_CONTOUR_POINTS
        assert not few or min(len(case.points[lv][v].contour) for v in VIEWS) < MIN_CONTOUR_POINTS
    for lv in case.truth:
        T = case.truth[lv]
        assert T.shape == (4, 4) and np.isfinite(T).all()
    for lv in LEVELS2:
        # a level none of whose entries was touched is still fitted
        untouched = all(name not in changed or
                        (isinstance(changed[name], dict) and changed[name].get(lv) == original[name].get(lv))
                        for name in ("points.json", "frames.json", "truth.json"))
        if untouched and "calibration.json" not in changed and "case.toml" not in changed:
            assert lv in case.fittable, (lv, case.level_problems.get(lv))


def _read_or_error(path):
    """read_case(path): a Case, or None for a CaseError; any other exception fails."""
    try:
        case = read_case(path)
    except CaseError as exc:
        assert str(exc).strip()
        event("CaseError")
        return None
    event(f"Case, {len(case.level_problems)} level problem(s)")
    return case


def _load_docs(root: Path) -> dict:
    docs = {}
    for name in ("points.json", "frames.json", "truth.json", "calibration.json"):
        if (root / name).is_file():
            docs[name] = json.loads((root / name).read_text())
    return docs


def _write_json(path: Path, doc):
    path.write_text(json.dumps(doc))      # NaN/Infinity as Python's json writes them


FUZZ = settings(max_examples=40, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.parametrize("fname", ["points.json", "frames.json", "truth.json"])
@FUZZ
@given(data=st.data())
def test_perturbed_json_read_case(base_cases, fname, data):
    src = base_cases["eos"]
    original = _load_docs(src)
    doc = data.draw(perturbed(original[fname]), label=fname)
    with tempfile.TemporaryDirectory() as tmp:
        case_dir = Path(tmp) / "case"
        shutil.copytree(src, case_dir)
        _write_json(case_dir / fname, doc)
        case = _read_or_error(case_dir)
        if case is not None:
            _check_case(case, original, {fname: doc})


@FUZZ
@given(data=st.data())
def test_perturbed_calibration_read_case(base_cases, data):
    src = base_cases["conventional"]
    original = _load_docs(src)
    doc = data.draw(perturbed(original["calibration.json"]), label="calibration.json")
    with tempfile.TemporaryDirectory() as tmp:
        case_dir = Path(tmp) / "case"
        shutil.copytree(src, case_dir)
        _write_json(case_dir / "calibration.json", doc)
        case = _read_or_error(case_dir)
        if case is not None:
            _check_case(case, original, {"calibration.json": doc})
            for mid, xyz in case.markers.items():
                assert xyz.shape == (3,) and np.isfinite(xyz).all()
            for view, det in case.detections.items():
                for mid, cr in det.items():
                    assert mid in case.markers and cr.shape == (2,) and np.isfinite(cr).all()


# ---------------------------------------------------------------- case.toml

def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()
                               if x is not None) + "}"
    raise TypeError(type(v))


def _toml_dumps(doc: dict) -> str:
    """A TOML writer for what the strategies make (None values are left out: TOML has no null)."""
    lines = [f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in doc.items()
             if v is not None and not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{json.dumps(str(k))}]")
            lines += [f"{json.dumps(str(kk))} = {_toml_value(vv)}" for kk, vv in v.items() if vv is not None]
    return "\n".join(lines) + "\n"


def _toml_scalar_safe(x):
    """Integers TOML can hold (64-bit)."""
    return not (isinstance(x, int) and not isinstance(x, bool) and abs(x) >= 2 ** 63)


def _toml_ok(v) -> bool:
    if isinstance(v, dict):
        return all(_toml_ok(x) for x in v.values())
    if isinstance(v, list):
        return all(_toml_ok(x) for x in v)
    return _toml_scalar_safe(v)


@pytest.mark.parametrize("modality", ["eos", "conventional"])
@FUZZ
@given(data=st.data())
def test_perturbed_case_toml_read_case(base_cases, modality, data):
    import tomllib

    src = base_cases[modality]
    original = tomllib.loads((src / "case.toml").read_text())
    doc = data.draw(perturbed(original).filter(lambda d: isinstance(d, dict) and _toml_ok(d)), label="case.toml")
    with tempfile.TemporaryDirectory() as tmp:
        case_dir = Path(tmp) / "case"
        shutil.copytree(src, case_dir)
        (case_dir / "case.toml").write_text(_toml_dumps(doc))
        case = _read_or_error(case_dir)
        if case is not None:
            _check_case(case, _load_docs(src), {"case.toml": doc})
            assert all(math.isfinite(s) and s > 0 for s in case.spacing_mm)


def test_toml_writer_round_trips(base_cases):
    """The test's own TOML writer writes what tomllib reads back (else the fuzzing above
    would only test TOML syntax errors)."""
    import tomllib

    for src in base_cases.values():
        doc = tomllib.loads((src / "case.toml").read_text())
        doc["images"]["x"] = [1, 2.5, "a", [math.inf]]
        doc["models"]["t"] = {"a": 1}
        again = tomllib.loads(_toml_dumps(doc))
        assert again == doc


def test_specific_garbage_is_a_level_problem(base_cases, tmp_path):
    """Each kind of unusable pick makes its level fail with a message naming the level;
    the other level is still fitted."""
    bad_values = {"center": ["1", "2"], "contour": [[str(i), "5"] for i in range(8)]}
    for key, bad in [("center", ["1", "2"]), ("center", [10 ** 400, 5]), ("center", [[1, 2]]),
                     ("center", {"c": 1}), ("center", [True, 5]),
                     ("contour", bad_values["contour"]), ("contour", [[10 ** 400, 1]] * 8),
                     ("contour", [[1, 2, 3]] * 8), ("contour", [[math.nan, 3]] * 8),
                     ("contour", 7), ("contour", [[5, {"a": 1}]] * 8)]:
        case_dir = tmp_path / f"c{len(list(tmp_path.iterdir()))}"
        shutil.copytree(base_cases["eos"], case_dir)
        pts = json.loads((case_dir / "points.json").read_text())
        pts["L4"]["lateral"][key] = bad
        _write_json(case_dir / "points.json", pts)
        case = read_case(case_dir)
        assert "L4" in case.level_problems, (key, bad)
        assert "L4" in case.level_problems["L4"] and "lateral" in case.level_problems["L4"]
        assert case.fittable == ["L5"], (key, bad, case.level_problems)
    # too few contour points, but both centres: a centre-only level, fitted from the images
    case_dir = tmp_path / "few"
    shutil.copytree(base_cases["eos"], case_dir)
    pts = json.loads((case_dir / "points.json").read_text())
    pts["L4"]["lateral"]["contour"] = [[5, 5]] * 5
    _write_json(case_dir / "points.json", pts)
    case = read_case(case_dir)
    assert case.centre_only == {"L4"} and case.fittable == ["L4", "L5"]


def test_deeply_nested_json_is_a_case_error(base_cases, tmp_path):
    case_dir = tmp_path / "case"
    shutil.copytree(base_cases["eos"], case_dir)
    (case_dir / "frames.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(CaseError, match="frames.json"):
        read_case(case_dir)


@settings(max_examples=15, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_perturbed_case_cli_run(base_cases, data):
    """``spinereport run``: exit status 0, 1 or 2 and no traceback, whatever was perturbed."""
    src = base_cases[data.draw(st.sampled_from(["eos", "conventional"]), label="modality")]
    import tomllib

    docs = _load_docs(src)
    fname = data.draw(st.sampled_from(sorted(docs) + ["case.toml"]), label="file")
    if fname == "case.toml":
        doc = data.draw(perturbed(tomllib.loads((src / fname).read_text())).filter(
            lambda d: isinstance(d, dict) and _toml_ok(d)), label=fname)
    else:
        doc = data.draw(perturbed(docs[fname]), label=fname)
    with tempfile.TemporaryDirectory() as tmp:
        case_dir = Path(tmp) / "case"
        shutil.copytree(src, case_dir)
        if fname == "case.toml":
            (case_dir / fname).write_text(_toml_dumps(doc))
        else:
            _write_json(case_dir / fname, doc)
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(["run", str(case_dir), "--out", str(Path(tmp) / "out"), "--no-report"])
        event(f"exit {code}")
        assert code in (0, 1, 2), err.getvalue()
        assert "Traceback" not in err.getvalue(), err.getvalue()
        if code in (0, 1):
            res = json.loads((Path(tmp) / "out" / "results.json").read_text())
            assert res["format"] == "spinereport-results/1"
            for lv, r in res["levels"].items():
                assert r["status"] in ("ok", "failed")
                if r["status"] == "failed":
                    assert r["reason"]
        else:
            assert not (Path(tmp) / "out").exists()
            assert err.getvalue().strip()


# ================================================================ interrupted batches

def _snapshot(root: Path) -> dict:
    """Every path under ``root`` with its size and mtime (for "never written")."""
    snap = {}
    for p in sorted(root.rglob("*")):
        st_ = p.lstat()
        snap[p.relative_to(root).as_posix()] = (p.is_dir(), st_.st_size, st_.st_mtime_ns)
    return snap


def _cli(*args):
    return [sys.executable, "-m", "spinereport.cli", *map(str, args)]


def _batch(root, out, *extra, jobs=1):
    return _cli("batch", root, "--out", out, "--jobs", jobs, "--no-progress", *extra)


@pytest.fixture(scope="module")
def batch_root(tmp_path_factory):
    """Two small EOS cases (two levels each) under one root, written once."""
    root = tmp_path_factory.mktemp("batchroot") / "cases"
    for i, name in enumerate(("alpha", "beta")):
        write_case(root / name, levels=LEVELS2, seed=10 + i)
    return root


def _hidden(out: Path) -> list:
    """Temporary/partial entries anywhere in OUT (names starting with a dot)."""
    return sorted(p.relative_to(out).as_posix() for p in out.rglob(".*"))


def _assert_no_half_case(out: Path):
    """Every OUT/<case>/ present is complete."""
    for d in out.iterdir():
        if d.is_dir() and not d.name.startswith("."):
            missing = [f for f in OUTPUTS if not (d / f).is_file()]
            assert not missing, f"{d.name}/ is half-written: no {missing}"


def _mid_case(out: Path, moment: str):
    """A condition true once the first case is under way: ``fit`` — its first level has
    been fitted (case.log in the batch's staging directory says so); ``report`` — the
    case's results.json is out and run_to_dir's staging directory is there (the report
    is being written)."""
    def cond():
        for work in out.glob(".spinereport-staging-*"):
            if moment == "report":
                if (work / "case" / "results.json").is_file() and any((work / "case").glob(".spinereport-staging-*")):
                    return work
            else:
                log = work / "case.log"
                try:
                    if log.is_file() and f"{LEVELS2[0]}: ok" in log.read_text():
                        return work
                except OSError:
                    pass
        return None
    return cond


def _as_in_a_terminal():
    """Child: SIGINT as a terminal delivers it. pytest-xdist workers ignore SIGINT, and an
    ignored signal is inherited (Python then installs no KeyboardInterrupt handler)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.parametrize("sig, moment, group", [
    (signal.SIGKILL, "report", True), (signal.SIGTERM, "fit", True), (signal.SIGINT, "report", True),
    (signal.SIGTERM, "report", False)],
    ids=["SIGKILL", "SIGTERM", "SIGINT", "SIGTERM-main-only"])
def test_interrupted_batch(batch_root, tmp_path, sig, moment, group):
    """Killed mid-case (the whole process group, as a terminal, CI or systemd does; or only
    the main process): nothing half-written, no process left running, and a rerun
    completes every case and leaves no temporary directory."""
    out = tmp_path / "out"
    before = _snapshot(batch_root)
    proc = subprocess.Popen(_batch(batch_root, out), cwd=REPO, env=cli_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True, preexec_fn=_as_in_a_terminal)
    try:
        work = wait_for(_mid_case(out, moment), proc, what=f"a case's {moment}")
        t0 = time.monotonic()
        (os.killpg if group else os.kill)(proc.pid, sig)
        _, err = proc.communicate(timeout=20)
        took = time.monotonic() - t0
        # no worker is left running once the batch has gone (the group is empty)
        for _ in range(100):
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"processes of the batch still run {took + 5:.0f} s after {sig.name}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    err = err.decode()
    assert proc.returncode != 0, err
    assert took < 6, f"{took:.1f} s to stop after {sig.name}"   # not waiting for the case to end
    _assert_no_half_case(out)
    case_dirs = [d.name for d in out.iterdir() if d.is_dir() and not d.name.startswith(".")]
    assert len(case_dirs) < 2, "the kill came after the batch had finished"
    if sig != signal.SIGKILL:
        # a signal Python can handle: it cleans up after itself, without a traceback
        assert _hidden(out) == [], f"left behind after {sig.name}: {_hidden(out)}"
        assert "Traceback" not in err, err
    else:
        assert work.exists()        # killed mid-case: its temp directory is left
    if not group:
        return                      # the rerun is the same as after SIGTERM to the group
    rerun = subprocess.run(_batch(batch_root, out), cwd=REPO, env=cli_env(), capture_output=True, timeout=240)
    assert rerun.returncode == 0, rerun.stderr.decode()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert [c["status"] for c in summary["cases"]] == ["ok", "ok"]
    for name in ("alpha", "beta"):
        assert all((out / name / f).is_file() for f in OUTPUTS)
    assert _hidden(out) == [], f"temporary entries left after the rerun: {_hidden(out)}"
    assert _snapshot(batch_root) == before, "batch wrote into a case directory"


# ================================================================ determinism, read-only cases

def _untimed(x):
    """A results.json value without its timings and timestamps."""
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k != "created" and "seconds" not in k}
    if isinstance(x, list):
        return [_untimed(v) for v in x]
    return x


def test_untimed_strips_only_timings():
    r = {"created": "x", "seconds": 1.0, "levels": {"L4": {"seconds": 2, "fit_seconds": 3, "pose": [1]}}}
    assert _untimed(r) == {"levels": {"L4": {"pose": [1]}}}
    assert _untimed(r) != _untimed({**r, "levels": {"L4": {"pose": [2]}}})


@pytest.mark.slow
def test_batch_results_do_not_depend_on_jobs(batch_root, tmp_path):
    """The same results.json (timings aside) with --jobs 1 and --jobs 2; the case
    directories are not written."""
    before = _snapshot(batch_root)
    results = {}
    for jobs in (1, 2):
        out = tmp_path / f"out-j{jobs}"
        proc = subprocess.run(_batch(batch_root, out, jobs=jobs), cwd=REPO, env=cli_env(),
                              capture_output=True, timeout=240)
        assert proc.returncode == 0, proc.stderr.decode()[-3000:]
        assert _hidden(out) == []
        results[jobs] = {name: json.loads((out / name / "results.json").read_text())
                         for name in ("alpha", "beta")}
    for name in ("alpha", "beta"):
        a, b = _untimed(results[1][name]), _untimed(results[2][name])
        assert a == b, f"{name}: results differ between --jobs 1 and --jobs 2"
        assert all(r["status"] == "ok" for r in a["levels"].values())
    assert _untimed(results[1]["alpha"]) != _untimed(results[1]["beta"])   # the comparison can fail
    assert _snapshot(batch_root) == before, "batch wrote into a case directory"


@pytest.mark.slow
def test_run_twice_same_results(batch_root, tmp_path, capsys):
    case_dir = batch_root / "alpha"
    before = _snapshot(case_dir)
    res = []
    for i in range(2):
        out = tmp_path / f"out{i}"
        assert main(["run", str(case_dir), "--out", str(out), "--no-report"]) == 0
        res.append(_untimed(json.loads((out / "results.json").read_text())))
    assert "Traceback" not in capsys.readouterr().err
    assert res[0] == res[1]
    assert _snapshot(case_dir) == before, "run wrote into the case directory"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out0", "out1"]   # no partial dirs left


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_run_interrupted_leaves_no_partial(batch_root, tmp_path, sig):
    """``spinereport run`` stopped while writing its report: the fit's results.json is
    already out, whole; no report file is half-written; run_to_dir's staging directory is
    removed at once (SIGTERM) or by the next run into the same directory (SIGKILL)."""
    out = tmp_path / "out"
    proc = subprocess.Popen(_cli("run", batch_root / "beta", "--out", out), cwd=REPO, env=cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        wait_for(lambda: (out / "results.json").is_file() and any(out.glob(".spinereport-staging-*")),
                  proc, what="the report")
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert json.loads((out / "results.json").read_text())["format"] == "spinereport-results/1"
    assert not (out / "report.html").exists() and not (out / "report.pdf").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM, err.decode()
        assert "Traceback" not in err.decode()
        assert sorted(p.name for p in out.iterdir()) == ["results.json"]
        return
    assert any(out.glob(".spinereport-staging-*"))
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", str(batch_root / "beta"), "--out", str(out), "--no-report"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_wrapped_by_compiled_code_stops_the_run(batch_root, tmp_path, monkeypatch, capsys, sig):
    """A signal whose handler runs inside a callback from compiled code comes out as a
    ``SystemError`` chained to the handler's exception (CI saw it once, from numba's
    dispatcher, while the report was drawn). It must stop ``spinereport run`` as the
    signal does (exit 128 + signal, no output, no partial directory, no traceback), not
    count as the failure of the level being fitted while the case goes on."""
    import spinereport.pipeline as pipeline

    real, seen = pipeline._fit_level, []

    def fit(case, acq, level, *args, **kw):
        seen.append(level)
        if len(seen) == 2:  # the signal arrives while the second level is fitted
            try:
                signal.raise_signal(sig)  # runs the installed handler before returning
            except KeyboardInterrupt as exc:
                raise SystemError("<function _numba_unpickle> returned a result with an "
                                  "exception set") from exc
            pytest.fail("the signal handler did not raise")
        return real(case, acq, level, *args, **kw)

    monkeypatch.setattr(pipeline, "_fit_level", fit)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    out = tmp_path / "out"
    assert main(["run", str(batch_root / "beta"), "--out", str(out)]) == 128 + sig
    err = capsys.readouterr().err
    assert seen == list(LEVELS2), "the case went on after the stop"
    assert "Traceback" not in err and ("terminated" if sig == signal.SIGTERM else "interrupted") in err
    assert list(tmp_path.iterdir()) == []
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
