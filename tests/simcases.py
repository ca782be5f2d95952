"""Simulated cases shared by the tests of one session: made once, by whichever pytest
process (xdist worker) asks first, under a lock.

They stand where real anatomy matters: the real mean lumbar shapes L2-L5 (shipped in the
package), standing in a posture that differs from the CT (explicit ``truth.json`` and
``frames.json``), seen by EOS or by the rotating-table system.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

from spinereport.sim.simulate import simulate_case

#: name -> keyword arguments of simulate_case.
RECIPES = {
    "lumbar-eos": dict(modality="eos", levels="L2-L5", seed=21, mode="posture", anatomy="mean-lumbar",
                       pixel_mm=0.35),
    "lumbar-conv": dict(modality="conventional", levels="L2-L5", seed=23, mode="posture",
                        anatomy="mean-lumbar", pixel_mm=0.4),
    # with the simulated CT and its labels in ct/ (for case.toml [ct])
    "lumbar-eos-ct": dict(modality="eos", levels="L3-L5", seed=25, mode="phantom", anatomy="mean-lumbar",
                          pixel_mm=0.4, write_ct=True),
}


def session_root(tmp_path_factory) -> Path:
    """A directory shared by every worker of this test session."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "simulated-cases"
    root.mkdir(exist_ok=True)
    return root


def simulated_case(tmp_path_factory, name: str) -> Path:
    """The case ``name`` of :data:`RECIPES`, simulated on first use in this session."""
    root = session_root(tmp_path_factory)
    path = root / name
    with open(root / f".{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (path / "case.toml").is_file():
            simulate_case(path, name=name, overwrite=True, **RECIPES[name])
    return path
