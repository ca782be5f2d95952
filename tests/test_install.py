"""The product stands alone: its wheel holds what it needs at run time, and every
third-party package it imports is declared in pyproject.toml with bounds that the pinned
requirements.lock satisfies."""
from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from spinereport.sim.simulate import simulate_case

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "spinereport"


def _project():
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


def _lock() -> dict:
    pins = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[canonicalize_name(name)] = version
    return pins


def _third_party_imports() -> dict:
    """Top-level module -> a file importing it, over every module of the package."""
    stdlib = set(sys.stdlib_module_names)
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                top = n.split(".")[0]
                if top not in stdlib and top != "spinereport":
                    found.setdefault(top, path.relative_to(REPO).as_posix())
    return found


def test_every_imported_package_is_declared():
    declared = {canonicalize_name(Requirement(r).name) for r in _project()["dependencies"]}
    dists = metadata.packages_distributions()
    missing = {}
    for module, where in _third_party_imports().items():
        owners = {canonicalize_name(d) for d in dists.get(module, [])}
        assert owners, f"{module} (imported in {where}) is not installed: no distribution provides it"
        if not owners & declared:
            missing[module] = (sorted(owners), where)
    assert not missing, f"imported but not declared in pyproject.toml dependencies: {missing}"


def test_declared_bounds_agree_with_the_lock():
    pins = _lock()
    reqs = list(_project()["dependencies"]) + [r for extra in _project()["optional-dependencies"].values()
                                               for r in extra]
    for r in map(Requirement, reqs):
        name = canonicalize_name(r.name)
        assert name in pins, f"{r.name} is declared but not pinned in requirements.lock"
        assert r.specifier.contains(pins[name], prereleases=True), \
            f"{r.name}: requirements.lock pins {pins[name]}, outside the declared {r.specifier}"
        for extra in r.extras:
            for sub in metadata.requires(r.name) or []:
                sub = Requirement(sub)
                if sub.marker and sub.marker.evaluate({"extra": extra}):
                    assert canonicalize_name(sub.name) in pins, f"{r.name}[{extra}] needs {sub.name}, not pinned"


def test_the_package_reads_nothing_outside_itself():
    """No module reaches for the repository's layout or a folder beside it."""
    bad = re.compile(r"\.\./shared|parents\[\d\]|\"shared\"|'shared'")
    hits = [f"{p.relative_to(REPO)}:{i + 1}" for p in PACKAGE.rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines()) if bad.search(line)]
    assert not hits, hits


@pytest.mark.slow
def test_the_wheel_runs_a_case_away_from_the_repository(tmp_path):
    """Built, installed into a folder of its own (no editable checkout on the path) and
    run from another directory: results.json, report.html and report.pdf."""
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(wheels), str(REPO)], check=True, capture_output=True, cwd=tmp_path)
    (whl,) = wheels.glob("spinereport-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for need in ("spinereport/templates/report.html.j2", "spinereport/templates/index.html.j2",
                 "spinereport/templates/report.css", "spinereport/data/demo.toml",
                 "spinereport/data/lumbar-mean-shape/meanMesh_vertices.csv.gz",
                 "spinereport/data/lumbar-mean-shape/meanMesh_faces.csv.gz",
                 "spinereport/data/lumbar-mean-shape/LICENSE"):
        assert need in names, f"the wheel lacks {need}"
    assert not any(n.startswith(("tests/", "benchmarks/", "cases/")) for n in names)

    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(whl)],
                   check=True, capture_output=True, cwd=tmp_path)
    case = simulate_case(tmp_path / "cases" / "small", modality="eos", levels="C6-C7", seed=5, pixel_mm=1.0)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(site), PYTHONNOUSERSITE="1", PYOPENGL_PLATFORM="osmesa")

    where = subprocess.run([sys.executable, "-c", "import spinereport.report as r, spinereport.data as d; "
                            "print(r.__file__); print(d.files())"],
                           env=env, cwd=elsewhere, capture_output=True, text=True, check=True).stdout.split()
    assert all(Path(w).is_relative_to(site) for w in where), where

    run = subprocess.run([str(site / "bin" / "spinereport"), "run", str(case), "--out", "out"],
                         env=env, cwd=elsewhere, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    out = elsewhere / "out"
    for f in ("results.json", "report.html", "report.pdf"):
        assert (out / f).is_file(), f"{f} missing; stderr: {run.stderr[-2000:]}"
    res = json.loads((out / "results.json").read_text())
    assert [r["status"] for r in res["levels"].values()] == ["ok", "ok"]
    assert (out / "report.pdf").read_bytes().startswith(b"%PDF")

    # an installation that lost its templates: the fit's results survive, one line says why
    for f in (site / "spinereport" / "templates").glob("*.j2"):
        f.unlink()
    run = subprocess.run([str(site / "bin" / "spinereport"), "run", str(case), "--out", "broken"],
                         env=env, cwd=elsewhere, capture_output=True, text=True, timeout=600)
    assert run.returncode == 1, run.stderr[-3000:]
    assert "report could not be written" in run.stderr and "Traceback" not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert sorted(p.name for p in (elsewhere / "broken").iterdir()) == ["results.json"]
    assert json.loads((elsewhere / "broken" / "results.json").read_text())["report_error"]
