"""Lock files that work across hosts on a shared filesystem.

A lock is a file created with O_CREAT|O_EXCL holding its owner (host, pid, token).  The
owner refreshes its mtime from a heartbeat thread.  Every other process working under
the lock (a launcher, each rank, on any host) registers in a folder beside it named by
the owner's token, one file per process, which that process refreshes itself.  A lock
is stale when none of its processes is live: on this host, the pid is gone; on another
host, its heartbeat stopped for `stale_after` seconds.  Breaking a stale lock renames
it away first, so two breakers cannot both win.
"""

from __future__ import annotations

import json
import os
import shutil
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

    def workers_dir(self, token: str | None = None) -> Path:
        return self.path.with_name(f"{self.path.name}.{(token or self.token)[:16]}.workers")

    def processes(self) -> list[dict]:
        """Every process holding the lock: the owner first, then each registered worker
        ({host, pid, role, beat}: `beat` is the time of its last heartbeat)."""
        owner = self.owner()
        if not owner:
            return []
        try:
            beat = self.path.stat().st_mtime
        except FileNotFoundError:
            return []
        procs = [{"host": owner.get("host"), "pid": owner.get("pid"), "role": "engine", "beat": beat}]
        folder = self.workers_dir(owner.get("token", ""))
        for entry in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                record = json.loads(entry.read_text())
                procs.append({**record, "beat": entry.stat().st_mtime})
            except (FileNotFoundError, ValueError):
                continue  # a worker leaving as we look
        return procs

    def _is_stale(self) -> bool:
        here, now = socket.gethostname(), time.time()
        procs = self.processes()
        if not procs:
            # Released while we looked (try again), or a torn owner record left by a
            # crash mid-write: stale once nobody has touched it for `stale_after`.
            try:
                return now - self.path.stat().st_mtime > self.stale_after
            except FileNotFoundError:
                return False
        for p in procs:
            if p.get("host") == here:
                if _pid_alive(int(p.get("pid") or -1)):
                    return False
            elif now - p["beat"] <= self.stale_after:
                return False
        return True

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
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(record, f)
                f.flush()
                os.fsync(f.fileno())
        except OSError:
            # An empty lock file (a full disk) would name no owner anyone could outlive.
            os.unlink(self.path)
            raise
        return True

    def _break_stale(self) -> None:
        owner = self.owner() or {}
        aside = self.path.with_name(f"{self.path.name}.stale-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        os.unlink(aside)
        if owner.get("token"):
            shutil.rmtree(self.workers_dir(owner["token"]), ignore_errors=True)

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

    def add_worker(self, pid: int, role: str = "launcher") -> None:
        """Record a process that works under this lock: the lock stays live while any
        of them runs, even if its taker was killed (a rerun then waits, never races)."""
        register_worker(self.path, self.token, pid=pid, role=role)

    def release(self) -> None:
        self._stop.set()
        owner = self.owner()
        if owner and owner.get("token") == self.token:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            shutil.rmtree(self.workers_dir(), ignore_errors=True)

    def held_by_someone(self) -> bool:
        return self.path.exists() and not self._is_stale()

    def __enter__(self) -> FileLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


class WorkerBeat:
    """A process's registration under someone else's lock, refreshed from a daemon
    thread until `leave()` (or the process's death, which stops the heartbeat)."""

    def __init__(self, path: Path):
        self.path = path
        self._stop = threading.Event()
        threading.Thread(target=self._beat, daemon=True).start()

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                os.utime(self.path)
            except FileNotFoundError:
                return

    def leave(self) -> None:
        self._stop.set()
        self.path.unlink(missing_ok=True)


def register_worker(lock_path: Path, token: str, *, pid: int | None = None, role: str) -> WorkerBeat:
    """List process `pid` (default: this one) among the holders of the lock at
    `lock_path` taken with `token`.  The file is written whole, then renamed in."""
    pid = pid or os.getpid()
    host = socket.gethostname()
    folder = FileLock(lock_path, what="").workers_dir(token)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{host}-{pid}.json"
    tmp = folder / f".{path.name}.{uuid.uuid4().hex[:6]}"
    tmp.write_text(json.dumps({"host": host, "pid": pid, "role": role, "since": time.time()}))
    os.replace(tmp, path)
    return WorkerBeat(path)
