"""Crash-safe writes: a temporary name, fsync, then rename into place.

A reader either sees the old file (or none) or the complete new one, never a torn
write, on local disks and on POSIX network filesystems alike.  A write that finds the
disk full (ENOSPC) or the quota spent (EDQUOT) removes its temporary file and raises
`DiskFullError`: one line naming the path and the free space of its filesystem.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

from base.errors import DiskFullError

NO_SPACE = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded"}


def no_space_errno(exc: BaseException | None) -> int | None:
    """ENOSPC or EDQUOT when `exc`, or an exception it was raised from or while handling,
    is an OSError of that kind; else None."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in NO_SPACE:
            return exc.errno
        exc = exc.__cause__ or exc.__context__
    return None


def format_size(n: float) -> str:
    """Bytes in decimal units, three significant figures at most: 950 B, 1.2 MB, 16.8 MB, 420 GB."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 999.5 or unit == "TB":
            break
        n /= 1000
    if unit == "B":
        return f"{int(n)} B"
    return f"{n:.1f} {unit}" if n < 99.95 else f"{n:.0f} {unit}"


def mount_point(path: Path) -> Path:
    path = Path(os.path.abspath(path))
    while not os.path.ismount(path) and path.parent != path:
        path = path.parent
    return path


def free_space(path: Path) -> str:
    """The room on the filesystem holding `path` (or the nearest folder above it that
    exists), as in "1.2 MB free of 16.8 MB on /store"."""
    where = Path(os.path.abspath(path))
    while not where.exists() and where.parent != where:
        where = where.parent
    try:
        usage = shutil.disk_usage(where)
    except OSError as exc:
        return f"free space unknown ({exc.strerror or exc})"
    return f"{format_size(usage.free)} free of {format_size(usage.total)} on {mount_point(where)}"


def disk_full(path: Path, code: int = errno.ENOSPC, what: str = "", size: int | None = None) -> DiskFullError:
    """The one-line error for a write of `path` (`size` bytes, when known) that found no room."""
    label = f"{what} " if what else ""
    needs = f" ({format_size(size)})" if size is not None else ""
    problem = NO_SPACE.get(code, NO_SPACE[errno.ENOSPC])
    return DiskFullError(f"{problem} writing {label}{path}{needs}: {free_space(path)}")


@contextlib.contextmanager
def disk_full_as_error(path: Path, what: str = "", size: int | None = None) -> Iterator[None]:
    """Re-raise an ENOSPC/EDQUOT OSError from the block as a `DiskFullError` naming `path`."""
    try:
        yield
    except OSError as exc:
        code = no_space_errno(exc)
        if code is None:
            raise
        raise disk_full(path, code, what, size) from exc


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")


def write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    with disk_full_as_error(path, size=len(data)):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_name(path)
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            # A torn temporary would keep holding the space the write ran out of.
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        fsync_dir(path.parent)


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def fsync_tree(root: Path) -> None:
    """fsync every file and directory below `root` (before renaming it into place)."""
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))
