"""Atomic file writes (a temporary file beside the target, then a rename) and the advisory lock
that serialises edits of one stage: one home for every layer that writes files (USD layers and
textures, checkpoints, prompt embeddings, reports). It needs no USD: `usd.stage.export_layer`
writes a layer through it."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from pathlib import Path

from magicclay.errors import InputError


_DEFAULT_FILE_MODE = 0o666
WRITE_BITS = 0o222


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_writable_folder(folder: Path, option: str = "output") -> None:
    """Fail before any work when `folder` (or its nearest existing parent) cannot take new files."""
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{folder}: {option} folder is not writable")


def check_writable_file(path: Path, what: str, remedy: str = "") -> None:
    """Fail when `path` exists read-only: by its mode too, which a rename over it would bypass (and root's access ignores)."""
    if path.exists() and not (os.access(path, os.W_OK) and path.stat().st_mode & WRITE_BITS):
        raise InputError(f"{path}: {what} is read-only{remedy}")


@contextlib.contextmanager
def temporary_path(final: Path):
    """A temporary path beside `final` (same suffix, same filesystem); removed unless renamed."""
    final.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=final.suffix, dir=final.parent)
    os.close(handle)
    temp = Path(name)
    temp.chmod(_DEFAULT_FILE_MODE & ~_current_umask())  # mkstemp's 0600 would hide files from the farm
    try:
        yield temp
    finally:
        temp.unlink(missing_ok=True)


@contextlib.contextmanager
def temporary_folder(final: Path | None):
    """A temporary folder beside the folder `final`, removed with whatever is left in it (None for None)."""
    if final is None:
        yield None
        return
    final.parent.mkdir(parents=True, exist_ok=True)
    temp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        yield temp
    finally:
        shutil.rmtree(temp, ignore_errors=True)


def move_into(path: Path, folder: Path) -> Path:
    """`path` renamed into `folder` (made if missing), over a file of its name there; its new path."""
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / path.name
    replace_file(path, final)
    return final


def replace_file(temp: Path, final: Path) -> None:
    """Rename `temp` over `final`; a file replaced keeps its permissions (a rename needs only the folder's)."""
    if final.exists():
        temp.chmod(final.stat().st_mode & 0o7777)
    os.replace(temp, final)


def write_bytes(final: Path, data: bytes) -> None:
    with temporary_path(final) as temp:
        temp.write_bytes(data)
        replace_file(temp, final)


def stage_lock_path(root_layer_path: Path) -> Path:
    """The file `stage_lock` locks, beside the root layer."""
    return root_layer_path.with_name(f".{root_layer_path.name}.magicclay.lock")


@contextlib.contextmanager
def stage_lock(root_layer_path: Path, wait: bool = True):
    """Advisory lock on a stage's root layer for the whole read-optimise-write of an edit.

    The lock file goes away with the lock, whether the edit landed, failed or was refused: the
    holder removes it before it unlocks, and a waiter that then gets the lock finds its file no
    longer at the path (another inode, or none) and starts over on the path's current file."""
    lock_path = stage_lock_path(root_layer_path)
    check_writable_folder(lock_path.parent, "stage")
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    flags = fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB
    while True:
        handle = open(lock_path, "a+")
        try:
            fcntl.flock(handle, flags)
        except BlockingIOError:
            handle.close()
            raise InputError(f"{root_layer_path}: another magicclay-usd edit holds the lock") from None
        if _same_file(handle, lock_path):
            break
        handle.close()
    try:
        yield
    finally:
        lock_path.unlink(missing_ok=True)
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()


def _same_file(handle, path: Path) -> bool:
    """The open lock file is still the one at `path` (a holder that finished removed it)."""
    try:
        return os.fstat(handle.fileno()).st_ino == os.stat(path).st_ino
    except FileNotFoundError:
        return False
