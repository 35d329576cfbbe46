"""The stage lock: one edit at a time per root layer, and no lock file left behind."""

from __future__ import annotations

import threading

import pytest

from magicclay.errors import InputError
from magicclay.atomic import stage_lock, stage_lock_path


def test_the_lock_excludes_a_second_edit_and_leaves_no_file(tmp_path):
    root = tmp_path / "shot.usda"
    with stage_lock(root):
        assert stage_lock_path(root).exists()
        with pytest.raises(InputError, match="another magicclay-usd edit holds the lock"):
            with stage_lock(root, wait=False):
                pass
    assert not stage_lock_path(root).exists()
    with pytest.raises(RuntimeError):
        with stage_lock(root):
            raise RuntimeError("a failed edit")
    assert list(tmp_path.iterdir()) == []


def test_a_waiter_takes_the_lock_after_the_holder_removed_it(tmp_path):
    """The waiter blocked on the holder's file; once the holder removed it and unlocked, the
    waiter must hold the lock of the path's current file, not of the removed one."""
    root = tmp_path / "shot.usda"
    order, holding, inside = [], threading.Event(), threading.Lock()

    def waiter():
        holding.wait()
        with stage_lock(root):
            with inside:
                order.append("waiter")
            assert stage_lock_path(root).exists()

    thread = threading.Thread(target=waiter)
    thread.start()
    with stage_lock(root):
        holding.set()
        thread.join(timeout=0.5)
        with inside:
            order.append("holder")
    thread.join(timeout=10)
    assert order == ["holder", "waiter"] and not stage_lock_path(root).exists()
