"""A lock holder is a process, not a pid: its record carries host, boot id, pid and
start time, and a holder is alive only while all of them match (artifacts/locks.py).
A pid reused after a restart, or a record from before the last boot, is a dead holder;
a record written before identities were kept falls back to the pid alone."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest

from artifacts.locks import FileLock, LockHeld, boot_id, identity, process_alive, register_worker, start_time
from pipeline.engine import _holders

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")


def test_a_record_of_this_process_is_alive():
    me = identity()
    assert me["host"] == socket.gethostname() and me["pid"] == os.getpid()
    assert me["boot_id"] == boot_id() and me["boot_id"]
    assert isinstance(me["start_time"], int) and me["start_time"] == start_time(os.getpid())
    assert process_alive(me)


def test_a_live_pid_with_another_start_time_is_dead():
    # The pid runs (it is ours), but not the process the record names: pid reuse.
    me = identity()
    assert not process_alive({**me, "start_time": me["start_time"] + 1})


def test_a_boot_id_mismatch_is_dead():
    me = identity()
    assert not process_alive({**me, "boot_id": "00000000-0000-0000-0000-000000000000"})


def test_an_old_format_record_falls_back_to_the_pid():
    # Written before identities were kept: host and pid only.
    assert process_alive({"host": socket.gethostname(), "pid": os.getpid()})
    assert not process_alive({"host": socket.gethostname(), "pid": 2**22 + 12345})  # above pid_max: never live
    assert not process_alive({"host": socket.gethostname(), "pid": None})


def test_a_taken_lock_records_its_owner_and_workers_identity(tmp_path):
    lock = FileLock(tmp_path / "x.lock", what="stage x").acquire(timeout=0)
    try:
        owner = lock.owner()
        assert {k: owner[k] for k in ("host", "boot_id", "pid", "start_time")} == identity()
        register_worker(lock.path, lock.token, role="rank 0")
        procs = lock.processes()
        assert [p["role"] for p in procs] == ["engine", "rank 0"]
        assert all(p["alive"] for p in procs)
        assert procs[1]["start_time"] == identity()["start_time"]
        assert lock.held_by_someone()
    finally:
        lock.release()


def test_a_lock_whose_pid_was_reused_is_broken(tmp_path):
    # The owner's pid is live (this process) but the start time is another process's:
    # the lock is stale and the next taker breaks it instead of waiting on a stranger.
    path = tmp_path / "x.lock"
    path.write_text(json.dumps({**identity(), "start_time": identity()["start_time"] - 1, "token": "t"}))
    assert not FileLock(path).held_by_someone()
    lock = FileLock(path).acquire(timeout=1)
    assert lock.owner()["token"] == lock.token
    lock.release()


def test_an_old_format_lock_of_a_live_pid_is_still_held(tmp_path):
    path = tmp_path / "x.lock"
    path.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "token": "t"}))
    assert FileLock(path).held_by_someone()
    with pytest.raises(LockHeld, match=f"stage x is held by pid {os.getpid()} on {socket.gethostname()} \\("):
        FileLock(path, what="stage x").acquire(timeout=0)


def test_a_dead_holder_is_named_dead(tmp_path):
    # An engine killed while its rank runs on: the lock stays held (through the rank)
    # and the waiting line and the refusal say the engine is dead.
    path = tmp_path / "x.lock"
    dead_engine = {**identity(), "start_time": identity()["start_time"] + 7, "token": "t" * 32}
    path.write_text(json.dumps(dead_engine))
    register_worker(path, dead_engine["token"], role="rank 0")
    lock = FileLock(path, what="stage x")
    procs = lock.processes()
    assert [p["alive"] for p in procs] == [False, True]
    assert lock.held_by_someone()
    here = socket.gethostname()
    assert _holders(procs) == f"engine pid {os.getpid()} on {here} (dead), rank 0 pid {os.getpid()} on {here}"
    with pytest.raises(LockHeld, match=r"held by pid \d+ on \S+ \(dead; processes working under it still run\)"):
        lock.acquire(timeout=0)


def test_another_hosts_lock_is_judged_by_its_heartbeat(tmp_path):
    # Its boot id and start time mean nothing here: only the heartbeat counts.
    path = tmp_path / "x.lock"
    path.write_text(json.dumps({**identity(), "host": "elsewhere", "start_time": 1, "boot_id": "other", "token": "t"}))
    assert FileLock(path, stale_after=60).held_by_someone()
    os.utime(path, (0, 0))
    assert not FileLock(path, stale_after=60).held_by_someone()
