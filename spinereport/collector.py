"""The cyclic garbage collector's schedule for a run of the ``spinereport`` program.

A run imports numba, llvmlite and scipy (about a million objects that live until the
process ends) and then makes few reference cycles, so under Python's default schedule
the collector spends its time walking those same objects: while they are imported, in
the run's full collections, and in the interpreter's shutdown. These helpers set them
aside. They change how often memory is scanned, never what a run computes.
"""
from __future__ import annotations

import contextlib
import gc
import threading

__all__ = ["paused", "few_collections", "freeze_before_exit"]

#: The youngest generation is collected every this many allocations during a run (700 by
#: default): a run's objects are mostly arrays and small records, not cycles.
RUN_GEN0_THRESHOLD = 10_000

_lock = threading.Lock()
_state = {"runs": 0, "thresholds": None}


@contextlib.contextmanager
def paused():
    """No collections in the body (the numerical modules' import, which makes next to no
    garbage); the collector is enabled again after it if it was before."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


@contextlib.contextmanager
def few_collections(gen0: int = RUN_GEN0_THRESHOLD):
    """Run the body with the objects that exist on entry set aside (``gc.freeze``: full
    collections do not walk them again) and the youngest generation collected every
    ``gen0`` allocations. Runs in several threads of one process (a Dask worker) share
    the setting: it is restored, and the objects put back, when the last of them ends."""
    with _lock:
        if _state["runs"] == 0:
            _state["thresholds"] = gc.get_threshold()
            gc.freeze()
            gc.set_threshold(max(gen0, _state["thresholds"][0]), *_state["thresholds"][1:])
        _state["runs"] += 1
    try:
        yield
    finally:
        with _lock:
            _state["runs"] -= 1
            if _state["runs"] == 0:
                gc.set_threshold(*_state["thresholds"])
                gc.unfreeze()


def freeze_before_exit() -> None:
    """Set every object aside just before the program exits, so that the interpreter's
    shutdown does not walk the whole heap in its collections (the OS reclaims the
    memory). Only for the program itself, never for a caller's process that goes on."""
    gc.freeze()
