"""Build once, read safely: how every derived store is locked, published and kept for its readers.

A store at `<parent>/<name>` (frame store, embedding cache, dataset, label file) is built by one
process at a time, under an exclusive `fcntl.flock` on the lock file `<parent>/.<name>.lock`.
A process that wants the store while another builds it says so in one line, waits, and then
finds the finished store.  The OS releases the lock of a process that dies, so the next one
rebuilds.  Lock files are never removed: a process could otherwise lock a file that another has
just unlinked and replaced, and two builders would each hold "the" lock.

Directory stores that are rebuilt in place of an older one are versioned:

    <parent>/<name>                    symbolic link -> .<name>.versions/<version>
    <parent>/.<name>.versions/         the published versions some reader may still hold, and the
                                       build in progress (incomplete-*)

A build writes a fresh directory in `.versions/` and publishes it by replacing the link
atomically (`publish`).  A reader resolves the link once and holds a shared flock on the version
it reads (`lease`) for as long as it reads it; a version is removed only once no lease holds it
(tried at every publish), so files never disappear under a reader while a rebuild goes ahead.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import sys
import tempfile
import time
import weakref
from pathlib import Path
from typing import Callable, Iterator, TypeVar

T = TypeVar("T")

LOCK_SUFFIX = ".lock"
VERSIONS_SUFFIX = ".versions"
STAGING_PREFIX = "incomplete-"
_TRASH_PREFIX = ".trash-"
_UNWRITABLE = (errno.ENOENT, errno.EACCES, errno.EPERM, errno.EROFS)

# Lock files this process holds exclusively.  A builder calls others that lock the same store
# (a dataset generator around its DatasetWriter): a second flock of this process on the same
# file would wait for itself, so nested holders share the outer lock.
_held: set[str] = set()


def lock_file(target: str | os.PathLike) -> Path:
    target = Path(target).absolute()
    return target.parent / f".{target.name}{LOCK_SUFFIX}"


def versions_dir(target: str | os.PathLike) -> Path:
    target = Path(target).absolute()
    return target.parent / f".{target.name}{VERSIONS_SUFFIX}"


@contextlib.contextmanager
def _locked(target: str | os.PathLike, what: str, mode: int) -> Iterator[None]:
    path = lock_file(target)
    key = os.fspath(path)
    if key in _held:
        yield
        return
    if mode == fcntl.LOCK_EX:
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        if mode == fcntl.LOCK_EX or e.errno not in _UNWRITABLE:
            raise
        # A reader where no lock file can be made (a read-only copy, a missing directory):
        # no process can build there either.
        yield
        return
    try:
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"{Path(target).absolute()}: another process is building {what}; waiting for it to finish",
                  file=sys.stderr, flush=True)
            fcntl.flock(fd, mode)
        if mode == fcntl.LOCK_EX:
            _held.add(key)
        try:
            yield
        finally:
            _held.discard(key)
    finally:
        os.close(fd)


def exclusive(target: str | os.PathLike, what: str):
    """Context manager: holds the build lock of the store at `target` (waiting, with one line
    on stderr, while another process holds it).  Re-entering it in the holding process is a
    no-op."""
    return _locked(target, what, fcntl.LOCK_EX)


def shared(target: str | os.PathLike, what: str):
    """Context manager: holds the lock of `target` shared, for reading a store of several files
    that a build replaces one by one (a label file and its sidecar): no build runs meanwhile."""
    return _locked(target, what, fcntl.LOCK_SH)


def is_building(target: str | os.PathLike) -> bool:
    """Whether some process holds the build lock of `target` now."""
    path = lock_file(target)
    if not path.exists():
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


class Lease:
    """A shared flock on the directory `path` (one version of a store): while it is held, no
    `publish` removes that version, and no `replacing` block of another process replaces it.
    Released by `release()` or when the lease is garbage collected.  The leases of one process
    on one directory share one descriptor, so that `replacing` can tell this process's readers
    (whose objects it replaces) from other processes' (which it refuses to)."""

    def __init__(self, path: Path, key: tuple[int, int]):
        self.path = path
        _leases[key][1] += 1
        self._release = weakref.finalize(self, _unlease, key)

    def release(self) -> None:
        self._release()


# (device, inode) of a leased directory -> [descriptor holding its shared flock, live leases]
_leases: dict[tuple[int, int], list[int]] = {}


def _unlease(key: tuple[int, int]) -> None:
    entry = _leases[key]
    entry[1] -= 1
    if entry[1] == 0:
        del _leases[key]
        os.close(entry[0])


def lease(target: str | os.PathLike) -> Lease | None:
    """The directory `target` is now (the version its link names, or the directory itself),
    held for reading; None when there is nothing there."""
    target = Path(target).absolute()
    while True:
        try:
            real = target.resolve(strict=True)
            st = os.stat(real)
        except (FileNotFoundError, NotADirectoryError):
            return None
        if not real.is_dir():
            return None
        key = (st.st_dev, st.st_ino)
        if key in _leases:
            return Lease(real, key)
        try:
            fd = os.open(real, os.O_RDONLY | os.O_DIRECTORY)
        except FileNotFoundError:
            continue  # removed between resolving and opening: resolve the link again
        fcntl.flock(fd, fcntl.LOCK_SH)
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(real))
        except FileNotFoundError:
            same = False
        if same:
            _leases[key] = [fd, 0]
            return Lease(real, key)
        os.close(fd)  # removed or replaced while this waited for the lock


def new_staging(target: str | os.PathLike) -> Path:
    """An empty directory for a build of `target`, on its filesystem (for `publish`'s rename)."""
    versions = versions_dir(target)
    versions.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=versions))


def publish(built: str | os.PathLike, target: str | os.PathLike) -> Path:
    """Under `exclusive(target)`: makes the finished directory `built` the store at `target`
    (one atomic replacement of the link) and removes the older versions no reader holds.
    Returns the published version's directory."""
    target = Path(target).absolute()
    versions = versions_dir(target)
    versions.mkdir(parents=True, exist_ok=True)
    version = versions / f"v{time.time_ns():x}"
    os.rename(built, version)
    link = target.parent / f".{target.name}.link-{os.getpid()}"
    link.unlink(missing_ok=True)
    os.symlink(os.path.relpath(version, target.parent), link)
    if target.is_dir() and not target.is_symlink():
        # A store written before stores were versioned: it becomes an old version.
        os.rename(target, versions / f"v0-{time.time_ns():x}")
    os.replace(link, target)
    collect(target)
    return version


def collect(target: str | os.PathLike) -> list[Path]:
    """Under `exclusive(target)`: removes every version of `target` but the current one that no
    reader holds (and what dead builders left); returns the versions kept for their readers."""
    versions = versions_dir(target)
    if not versions.is_dir():
        return []
    current = current_version(target)
    kept = []
    for v in sorted(versions.iterdir()):
        if v.resolve() == current:
            continue
        if v.name.startswith(_TRASH_PREFIX):  # renamed away by a collect that was killed
            shutil.rmtree(v, ignore_errors=True)
            continue
        try:
            fd = os.open(v, os.O_RDONLY | os.O_DIRECTORY)
        except (FileNotFoundError, NotADirectoryError):
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                kept.append(v)
                continue
            # Renamed first, under the lock: a reader that resolved the link to `v` before and
            # waits for its lease finds the path gone, and resolves again.
            trash = versions / f"{_TRASH_PREFIX}{v.name}"
            os.rename(v, trash)
            shutil.rmtree(trash, ignore_errors=True)
        finally:
            os.close(fd)
    return kept


def current_version(target: str | os.PathLike) -> Path | None:
    """The directory `target` names now, without holding it (for listing and collecting)."""
    try:
        return Path(target).absolute().resolve(strict=True)
    except (FileNotFoundError, NotADirectoryError):
        return None


@contextlib.contextmanager
def replacing(directory: str | os.PathLike, what: str) -> Iterator[None]:
    """Under `exclusive(directory)`, around removing or replacing the unversioned store at
    `directory` (a dataset): raises `StoreInUseError` while another process holds a lease on
    it, and keeps new leases off until the block ends.  This process's own readers do not
    stop it (they are its objects to drop)."""
    directory = Path(directory).absolute()
    try:
        st = os.stat(directory)
    except FileNotFoundError:
        yield
        return
    own = _leases.get((st.st_dev, st.st_ino))
    fd = own[0] if own else os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # converts this process's shared lock
        except BlockingIOError:
            raise StoreInUseError(f"{directory}: {what} is open for reading by another process (a training or"
                                  " labelling run?); it is not replaced under its readers: stop them, or write"
                                  " it elsewhere") from None
        yield
    finally:
        if own:
            fcntl.flock(fd, fcntl.LOCK_SH)  # a failed conversion may have dropped it
        else:
            os.close(fd)


class StoreInUseError(RuntimeError):
    """A store that a process reads was to be replaced in place."""


def build_once(target: str | os.PathLike, what: str, reuse: Callable[[bool], T | None],
               build: Callable[[Path], None], opened: Callable[[Path], T]) -> T:
    """The store at `target`, built at most once however many processes want it at a time.

    `reuse(report)`: the store as it is, or None when it is missing, stale or damaged (saying
    why in one line when `report`).  It is tried first without the lock, then again under it
    (another process may have built the store meanwhile); only then does `build(directory)`
    write a new version into an empty directory, which is published and `opened(version)`.
    """
    store = reuse(False)
    if store is not None:
        return store
    with exclusive(target, what):
        store = reuse(True)
        if store is not None:
            return store
        staging = new_staging(target)
        try:
            build(staging)
            version = publish(staging, target)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return opened(version)
