"""Lock files that work across hosts on a shared filesystem.

A lock is a file created with O_CREAT|O_EXCL holding its owner (host, pid, token).  The
owner refreshes its mtime from a heartbeat thread; a lock is stale when its process
is gone (same host) or its heartbeat stopped for `stale_after` seconds (any host).
Breaking a stale lock renames it away first, so two breakers cannot both win.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path

from base.errors import RunError

HEARTBEAT_S = 10.0
STALE_AFTER_S = 120.0


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class LockHeld(RunError):
    """Raised when a lock is still held after the wait allowed."""


class FileLock:
    def __init__(self, path: Path, *, stale_after: float = STALE_AFTER_S, what: str = ""):
        self.path = Path(path)
        self.stale_after = stale_after
        self.what = what or self.path.name
        self.token = uuid.uuid4().hex
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None

    def owner(self) -> dict | None:
        try:
            return json.loads(self.path.read_text())
        except (FileNotFoundError, ValueError):
            return None

    def _is_stale(self) -> bool:
        try:
            age = time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return False
        owner = self.owner()
        if owner and owner.get("host") == socket.gethostname():
            pids = [owner.get("pid", -1), *owner.get("workers", [])]
            return not any(_pid_alive(int(p)) for p in pids)
        return age > self.stale_after

    def _try_create(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        record = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "token": self.token,
            "since": time.time(),
            "what": self.what,
        }
        with os.fdopen(fd, "w") as f:
            json.dump(record, f)
            f.flush()
            os.fsync(f.fileno())
        return True

    def _break_stale(self) -> None:
        aside = self.path.with_name(f"{self.path.name}.stale-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        os.unlink(aside)

    def acquire(self, timeout: float | None = None, poll: float = 0.2, on_wait=None) -> FileLock:
        """Take the lock, waiting up to `timeout` seconds (None: forever, 0: once)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        told = False
        while not self._try_create():
            if self._is_stale():
                self._break_stale()
                continue
            if deadline is not None and time.monotonic() >= deadline:
                owner = self.owner() or {}
                raise LockHeld(f"{self.what} is held by pid {owner.get('pid')} on {owner.get('host')} ({self.path})")
            if on_wait and not told:
                on_wait(self.owner() or {})
                told = True
            time.sleep(poll)
        self._stop.clear()
        self._beat = threading.Thread(target=self._heartbeat, daemon=True)
        self._beat.start()
        return self

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                os.utime(self.path)
            except FileNotFoundError:
                return

    def add_worker(self, pid: int) -> None:
        """Record a process that works under this lock: the lock stays live while any
        of them runs, even if its taker was killed (a rerun then waits, never races)."""
        owner = self.owner()
        if not owner or owner.get("token") != self.token:
            return
        owner["workers"] = [*owner.get("workers", []), pid]
        tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:6]}")
        tmp.write_text(json.dumps(owner))
        os.replace(tmp, self.path)

    def release(self) -> None:
        self._stop.set()
        owner = self.owner()
        if owner and owner.get("token") == self.token:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass

    def held_by_someone(self) -> bool:
        return self.path.exists() and not self._is_stale()

    def __enter__(self) -> FileLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
