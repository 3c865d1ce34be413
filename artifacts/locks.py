"""Lock files that work across hosts on a shared filesystem.

A lock is a file created with O_CREAT|O_EXCL holding its owner (host, pid, token).  The
owner refreshes its mtime from a heartbeat thread.  Every other process working under
the lock (a launcher, each rank, on any host) registers in a folder beside it named by
the owner's token, one file per process, which that process refreshes itself.  A lock
is stale when none of its processes is live: on this host, the process is gone (its
pid, the kernel's boot id and the process's start time must all still match, so a pid
reused after a restart is not taken for the holder); on another host, its heartbeat
stopped for `stale_after` seconds.  A record written before identities were kept (no
boot id or start time) falls back to the pid alone.  Breaking a stale lock renames it
away first, so two breakers cannot both win.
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
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def boot_id() -> str | None:
    """This boot of this host's kernel (Linux); None where the system has none."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    except OSError:
        return None


def start_time(pid: int) -> int | None:
    """When process `pid` started, in clock ticks since boot (field 22 of
    /proc/PID/stat); None when it is gone or the system has no /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (OSError, ValueError):
        return None
    # Field 2, the command name, is in parentheses and may hold spaces or ")".
    fields = stat[stat.rfind(")") + 2 :].split()
    try:
        return int(fields[19])  # field 22 counted from the pid, 20 after the name
    except (IndexError, ValueError):
        return None


def identity(pid: int | None = None) -> dict:
    """Who process `pid` (default: this one) is, for as long as it lives: host, boot
    id, pid and start time.  A lock records this for each of its holders."""
    pid = pid or os.getpid()
    return {"host": socket.gethostname(), "boot_id": boot_id(), "pid": pid, "start_time": start_time(pid)}


def process_alive(record: dict) -> bool:
    """Whether the process a record names (see `identity`) still runs on this host:
    its pid is live, and where the record has them, the boot id and the start time
    still match (a reboot, or a pid reused by another process, is a dead holder).
    Only for records of this host; another host's are judged by their heartbeat."""
    try:
        pid = int(record.get("pid") or -1)
    except (TypeError, ValueError):
        return False
    if not _pid_alive(pid):
        return False
    recorded_boot = record.get("boot_id")
    if recorded_boot is not None:
        here = boot_id()
        if here is not None and here != recorded_boot:
            return False
    recorded_start = record.get("start_time")
    if recorded_start is not None:
        now = start_time(pid)
        if now is not None and now != int(recorded_start):
            return False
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
        who = {k: owner.get(k) for k in ("host", "pid", "boot_id", "start_time")}
        procs = [{**who, "role": "engine", "beat": beat}]
        folder = self.workers_dir(owner.get("token", ""))
        for entry in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                record = json.loads(entry.read_text())
                procs.append({**record, "beat": entry.stat().st_mtime})
            except (FileNotFoundError, ValueError):
                continue  # a worker leaving as we look
        now = time.time()
        for p in procs:
            p["alive"] = self._alive(p, now)
        return procs

    def _alive(self, proc: dict, now: float) -> bool:
        """On this host: the process itself (see `process_alive`); on another host:
        its heartbeat within `stale_after` seconds."""
        if proc.get("host") == socket.gethostname():
            return process_alive(proc)
        return now - proc["beat"] <= self.stale_after

    def _is_stale(self) -> bool:
        now = time.time()
        procs = self.processes()
        if not procs:
            # Released while we looked (try again), or a torn owner record left by a
            # crash mid-write: stale once nobody has touched it for `stale_after`.
            try:
                return now - self.path.stat().st_mtime > self.stale_after
            except FileNotFoundError:
                return False
        return not any(p["alive"] for p in procs)

    def _try_create(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        record = {
            **identity(),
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
                procs = self.processes()
                owner = procs[0] if procs else (self.owner() or {})
                dead = " (dead; processes working under it still run)" if owner.get("alive") is False else ""
                raise LockHeld(
                    f"{self.what} is held by pid {owner.get('pid')} on {owner.get('host')}{dead} ({self.path})"
                )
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
        self._thread = threading.Thread(target=self._beat, daemon=True, name="lock-heartbeat")
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                os.utime(self.path)
            except FileNotFoundError:
                return

    def leave(self) -> None:
        self._stop.set()
        self._thread.join()  # no thread of ours is left running at exit
        self.path.unlink(missing_ok=True)


def register_worker(lock_path: Path, token: str, *, pid: int | None = None, role: str) -> WorkerBeat:
    """List process `pid` (default: this one) among the holders of the lock at
    `lock_path` taken with `token`.  The file is written whole, then renamed in."""
    who = identity(pid)
    folder = FileLock(lock_path, what="").workers_dir(token)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{who['host']}-{who['pid']}.json"
    tmp = folder / f".{path.name}.{uuid.uuid4().hex[:6]}"
    tmp.write_text(json.dumps({**who, "role": role, "since": time.time()}))
    os.replace(tmp, path)
    return WorkerBeat(path)
