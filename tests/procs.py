"""Helpers of the tests that drive the command line in subprocesses."""
from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def cli_env(**extra) -> dict:
    """The environment of a ``python -m spinereport.cli`` child: off-screen rendering and
    this checkout's package first on the path."""
    env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in [env.get("PYTHONPATH")] if p])
    env.update(extra)
    return env


def wait_for(cond, proc, *, timeout=120.0, what=""):
    """Poll ``cond()`` until it returns something true (returned); fail the test if the
    process ``proc`` ends first, with its stderr, or after ``timeout`` seconds."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        got = cond()
        if got:
            return got
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"the process ended (status {proc.returncode}) before {what}:\n{err.decode()[-3000:]}")
        time.sleep(0.02)
    pytest.fail(f"timed out waiting for {what}")
