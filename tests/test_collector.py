"""The collector's schedule for a run: restored after it, whatever happens inside."""
import gc
import threading

import pytest

from spinereport import collector


def test_few_collections_sets_aside_and_restores():
    before = gc.get_threshold()
    frozen = gc.get_freeze_count()
    with collector.few_collections(gen0=12_345):
        assert gc.get_threshold()[0] == max(12_345, before[0])
        assert gc.get_freeze_count() > frozen
    assert gc.get_threshold() == before
    assert gc.get_freeze_count() == frozen


def test_few_collections_restores_after_an_error_and_when_the_last_thread_ends():
    before, frozen = gc.get_threshold(), gc.get_freeze_count()
    with pytest.raises(RuntimeError):
        with collector.few_collections():
            raise RuntimeError("a failed run")
    assert gc.get_threshold() == before

    inside, release = threading.Event(), threading.Event()

    def other_run():
        with collector.few_collections():
            inside.set()
            release.wait(10)

    t = threading.Thread(target=other_run)
    t.start()
    assert inside.wait(10)
    with collector.few_collections():
        pass
    assert gc.get_threshold() != before             # the other thread's run is still going
    release.set()
    t.join(10)
    assert gc.get_threshold() == before
    assert gc.get_freeze_count() == frozen


def test_paused_enables_again_only_what_was_enabled():
    assert gc.isenabled()
    with collector.paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()
    try:
        with collector.paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()
