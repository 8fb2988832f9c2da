"""Content-addressed folders (LeRobot datasets, checkpoints) are built once, in staging, and published by a rename.

Every such folder is named by a hash of what went into it, so two builds of one name hold the same thing. Three
processes can ask for one at the same time (a flywheel and `veritas experiment run` on one data root, a test
suite and a demo), and any of them can be killed mid-build. `build_once` makes both safe: an exclusive lock per
name (flock, which the kernel drops when the holder dies) lets one process build while the others wait and then
reuse its result; the build writes into a hidden folder beside the final name and is renamed into place only when
complete, so no half-written folder ever sits under a final name; staging left by a killed build is removed by
the next one, except where the build can go on from it (`resumable`: a training run's checkpoints).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

_THREAD_LOCKS: dict[str, threading.Lock] = {}
_THREAD_LOCKS_GUARD = threading.Lock()


LOCKS = ".locks"  # beside the folders they guard; a lock file is never removed (see exclusive)


class StagingError(RuntimeError):
    pass


class DiskFullError(StagingError):
    """The disk filled up during a build: nothing was published, and what was there before is untouched."""


def is_disk_full(exc: BaseException) -> bool:
    """ENOSPC raised here, or reported by a subprocess (lerobot-train's log tail) or a library that wrapped it."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            return True
        if "No space left on device" in str(exc) or "[Errno 28]" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


@contextlib.contextmanager
def exclusive(lock_file: Path) -> Iterator[None]:
    """An exclusive lock across threads and processes (flock: released by the kernel if the holder dies). The
    file stays: unlinking a lock file while another process waits on it would let a third lock a new one."""
    lock_file = Path(lock_file)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    with _THREAD_LOCKS_GUARD:  # flock is per open file, so threads of one process need their own lock too
        thread_lock = _THREAD_LOCKS.setdefault(str(lock_file.resolve()), threading.Lock())
    with thread_lock, open(lock_file, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


RESUME_SUFFIX = ".resume.staging"


def resume_folder(final: Path) -> Path:
    """The private folder a resumable build of `final` keeps across attempts (one name: the lock makes it one
    builder's at a time)."""
    return final.parent / f".{final.name}{RESUME_SUFFIX}"


def build_once(final: Path, build: Callable[[Path], None], *, complete: Callable[[Path], bool],
               resumable: bool = False) -> bool:  # fmt: skip
    """Make `final` a complete folder, building it at most once across processes. Returns True when this call
    built it, False when a complete one was there (or another process finished it while this one waited).

    `build(target)` creates `target` (a path that does not exist yet, as `LeRobotDataset.create` and
    `lerobot-train` want) inside a private hidden folder beside `final`, where it may also keep scratch files;
    `target` is renamed to `final` when `build` returns and the private folder is removed. `complete(path)` says
    whether a folder is finished (a LeRobot dataset's meta/info.json, a checkpoint's weights). A folder at
    `final` that is not complete was not made here: it is an error, never deleted.

    `resumable`: the private folder has one name (`resume_folder`) and outlives a build that did not finish, so
    the next attempt's `build(target)` finds what the killed one left there (`target` itself may then exist):
    a lerobot-train run's last checkpoint, which it goes on from. It is removed once `final` is published."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    with exclusive(final.parent / LOCKS / f"{final.name}.lock"):
        if final.exists():
            if complete(final):
                return False
            raise StagingError(f"{final} exists but is incomplete (not built by this tool, or damaged since): "
                               "move it away to build it again")  # fmt: skip
        kept = resume_folder(final) if resumable else None
        for stale in final.parent.glob(f".{final.name}.*.staging"):  # left by a killed build
            if stale != kept:
                shutil.rmtree(stale, ignore_errors=True)
        if kept is not None:
            kept.mkdir(exist_ok=True)
            work = kept
        else:
            work = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.", suffix=".staging"))
        published = False
        try:
            target = work / final.name
            build(target)
            if not complete(target):
                raise StagingError(f"building {final.name} finished without a complete result")
            target.rename(final)
            published = True
        except Exception as exc:
            if is_disk_full(exc):
                raise DiskFullError(
                    f"no space left on the device while building {final.name} in {final.parent}: free space there "
                    "(or point VERITAS_DATA_ROOT at a larger disk) and run the same command again; nothing was "
                    f"published under {final.name}, and every dataset, checkpoint and store version written "
                    "before is untouched"
                ) from exc
            raise
        finally:
            if published or not resumable:  # a resumable build that failed keeps its checkpoints for the next try
                shutil.rmtree(work, ignore_errors=True)
    return True


# Where flock holds on one machine only: object stores and remote shells mounted as files keep no cross-machine
# lock, and an NFS mount with `nolock` or `local_lock=flock|all` takes flock locks in the client alone.
LOCAL_ONLY_LOCK_FSTYPES = frozenset({"fuse.s3fs", "fuse.gcsfuse", "fuse.goofys", "fuse.mountpoint-s3", "fuse.rclone",
                                     "fuse.blobfuse2", "fuse.sshfs", "9p"})  # fmt: skip
MOUNTS = Path("/proc/mounts")


class SharedRootError(ValueError):
    """A data root that workers on several machines would share, on a filesystem whose locks do not hold there."""


def read_mounts() -> str:
    return MOUNTS.read_text() if MOUNTS.is_file() else ""


def mount_of(path: Path, mounts: str) -> tuple[str, str, set[str]] | None:
    """(mount point, filesystem type, options) of the mount that holds `path`: the longest mount point above it."""
    target, best = str(Path(path).resolve()), None
    for line in mounts.splitlines():
        fields = line.split()
        if len(fields) < 4:
            continue
        point = fields[1].replace("\\040", " ")
        inside = target == point or target.startswith(point.rstrip("/") + "/")
        if inside and (best is None or len(point) > len(best[0])):
            best = (point, fields[2], set(fields[3].split(",")))
    return best


def shared_lock_problem(path: Path, mounts: str | None = None) -> str | None:
    """Why workers on several machines sharing `path` could not rely on its flock locks (the store's append
    lock, build_once, the lineage lock), or None where they can. `mounts`: /proc/mounts' text (read by default)."""
    found = mount_of(path, read_mounts() if mounts is None else mounts)
    if found is None:
        return None
    point, fstype, options = found
    if fstype in LOCAL_ONLY_LOCK_FSTYPES:
        return f"{path} is on {point} ({fstype}), where file locks hold on one machine only"
    if fstype.startswith("nfs") and ("nolock" in options or options & {"local_lock=flock", "local_lock=all"}):
        flags = ", ".join(sorted(options & {"nolock", "local_lock=flock", "local_lock=all"}))
        return f"{path} is on {point} (NFS mounted {flags}), where flock locks hold in this client only"
    return None
