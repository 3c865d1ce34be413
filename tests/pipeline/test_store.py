"""The artifact store on its own: commits, aliases, locks, crash safety."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from artifacts.locks import FileLock, LockHeld
from artifacts.store import Store
from base.errors import UserError
from tests.conftest import run_cli_process


def make_payload(tmp_path, name: str, content: bytes):
    src = tmp_path / name
    (src / "run").mkdir(parents=True)
    (src / "data.bin").write_bytes(content)
    (src / "run" / "metrics.jsonl").write_text(f'{{"t": "{name}"}}\n')
    return src


def test_commit_versions_aliases_and_idempotence(tmp_path):
    store = Store(tmp_path / "s")
    m1, new1 = store.commit(
        make_payload(tmp_path, "p1", b"abc"), kind="dataset", stage="d", fingerprint="f1", record={"params": {}}
    )
    m2, new2 = store.commit(
        make_payload(tmp_path, "p2", b"xyz"), kind="dataset", stage="d", fingerprint="f2", record={"params": {}}
    )
    assert new1 and new2 and (m1["version"], m2["version"]) == (1, 2)
    assert store.get("d:latest")["id"] == m2["id"] and store.get("d:v1")["id"] == m1["id"]
    assert store.get(m1["id"])["fingerprint"] == "f1"
    # Same result again: the same artifact, no new version.  Run records (metrics
    # under run/) differ between the two, yet they are left out of the digest.
    m3, new3 = store.commit(
        make_payload(tmp_path, "p3", b"abc"), kind="dataset", stage="d", fingerprint="f1", record={}
    )
    assert not new3 and m3["id"] == m1["id"]
    assert "run/metrics.jsonl" in m1["files"]
    with pytest.raises(UserError, match="no artifact d:v9"):
        store.get("d:v9")
    with pytest.raises(UserError, match="not an artifact id"):
        store.get("d@latest")


@pytest.mark.process
def test_a_crash_mid_commit_never_looks_complete(tmp_path):
    """Kill a process while it commits a large artifact; what is left is a .tmp dir
    that no listing shows and gc removes."""
    store_dir = tmp_path / "s"
    script = f"""
import os, sys
from pathlib import Path
from artifacts.store import Store
import artifacts.store as st
src = Path({str(tmp_path / "big")!r}); src.mkdir()
for i in range(50):
    (src / f"f{{i}}.bin").write_bytes(os.urandom(1 << 16))
real = st.fsync_tree
def slow(root):
    print("writing", flush=True); sys.stdin.readline(); real(root)
st.fsync_tree = slow
Store({str(store_dir)!r}).commit(src, kind="dataset", stage="d", fingerprint="f", record={{}})
"""
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    proc.kill()
    proc.wait()
    store = Store(store_dir)
    assert store.all() == []
    assert [p.name[:5] for p in (store_dir / "artifacts").iterdir()] == [".tmp-"]
    from artifacts.gc import collect

    collect(store)
    assert list((store_dir / "artifacts").iterdir()) == []


@pytest.mark.process
def test_lock_waits_refuses_and_breaks_stale(tmp_path):
    path = tmp_path / "x.lock"
    held = FileLock(path, what="stage x").acquire()
    with pytest.raises(LockHeld, match=f"stage x is held by pid {os.getpid()}"):
        FileLock(path, what="stage x").acquire(timeout=0.3)
    held.release()
    FileLock(path).acquire(timeout=0).release()

    # A lock whose process died on this host is stale and gets broken.
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    import socket

    path.write_text(json.dumps({"host": socket.gethostname(), "pid": int(dead), "token": "t"}))
    lock = FileLock(path).acquire(timeout=1)
    assert lock.owner()["pid"] == os.getpid()
    lock.release()

    # Another host's lock counts as stale only once its heartbeat stopped.
    path.write_text(json.dumps({"host": "elsewhere", "pid": 1, "token": "t"}))
    with pytest.raises(LockHeld):
        FileLock(path, stale_after=60).acquire(timeout=0.3)
    os.utime(path, (0, 0))
    FileLock(path, stale_after=60).acquire(timeout=1).release()


@pytest.mark.process
def test_console_script_exit_codes(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[stages.a]\nprogram = "smoke_dta"\n')
    res = run_cli_process(["plan", str(bad), "--store", str(tmp_path / "s")])
    assert res.rc == 2 and res.err.count("\n") == 1 and "did you mean 'smoke_data'" in res.err
    res = run_cli_process(["show", "nope:latest", "--store", str(tmp_path / "s")])
    assert res.rc == 2 and "no artifact store there" in res.err and not (tmp_path / "s").exists()
    (tmp_path / "s" / "artifacts").mkdir(parents=True)
    res = run_cli_process(["show", "nope:latest", "--store", str(tmp_path / "s")])
    assert res.rc == 2 and "no artifact nope:latest" in res.err
