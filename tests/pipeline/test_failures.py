"""Failure reasons read from what a real torchrun leaves in the attempt's log: the rank,
host and signal or exception of the first failure, or the launcher's own death."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.executors.base import FORWARDED_SIGNALS
from pipeline.failures import diagnose, signal_name
from tests.conftest import REPO

WORKER = """
import os, signal, sys, time
sys.path.insert(0, {repo!r})
from pipeline.entry import die_with_parent
die_with_parent()
import torch.distributed as dist
dist.init_process_group("gloo")
rank = dist.get_rank()
# The line first, then the ready mark: a test that acts on the mark finds the line logged.
# One write with its newline: unbuffered, print() writes the text and the newline apart,
# and the two ranks' lines interleave in the shared log.
sys.stdout.write(f"train: step 3 loss 1.25 rank {{rank}}\\n")
sys.stdout.flush()
open(os.path.join({ready!r}, f"{{rank}}-{{os.getpid()}}"), "w").close()
mode = sys.argv[1]
if mode == "kill" and rank == 1:
    os.kill(os.getpid(), signal.SIGKILL)
if mode == "raise" and rank == 1:
    raise RuntimeError("boom at step 3")
time.sleep(60)
"""


def torchrun(tmp_path: Path, mode: str) -> tuple[subprocess.Popen, Path, Path]:
    ready = tmp_path / "ready"
    ready.mkdir()
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(repo=str(REPO), ready=str(ready)))
    log = tmp_path / "attempt-1.log"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1", "--nproc-per-node", "2"]
    cmd += ["--max-restarts", "0", "--signals-to-handle", FORWARDED_SIGNALS, "--log-dir", str(tmp_path / "torchrun")]
    cmd += [str(script), mode]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    return proc, log, ready


def rank_pids(ready: Path, count: int = 2, timeout: float = 60) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        names = [p.name for p in ready.iterdir()]
        if len(names) == count:
            return [int(n.split("-")[1]) for n in names]
        time.sleep(0.1)
    raise AssertionError(f"ranks did not start: {names}")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead but not yet reaped.
    return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


@pytest.mark.process
def test_a_killed_rank_is_named_with_its_signal_and_host(tmp_path):
    proc, log, _ = torchrun(tmp_path, "kill")
    rc = proc.wait(timeout=90)
    failure = diagnose(rc, log, tmp_path / "progress.json", launcher="torchrun agent", stopping=False)
    assert (failure.exit_code, failure.rank, failure.signal) == (-9, 1, "SIGKILL")
    host = socket.getfqdn()  # as torchrun's failure summary names it
    assert failure.reason() == f"exit code -9: rank 1 on {host}: killed by SIGKILL (log: {log})"


@pytest.mark.process
def test_a_raising_rank_gives_its_exception_line_not_the_launchers(tmp_path):
    proc, log, _ = torchrun(tmp_path, "raise")
    rc = proc.wait(timeout=90)
    assert "[rank1]: RuntimeError: boom at step 3" in log.read_text()
    failure = diagnose(rc, log, tmp_path / "progress.json", launcher="torchrun agent", stopping=False)
    assert (failure.exit_code, failure.rank, failure.signal) == (1, 1, None)
    assert failure.reason() == f"exit code 1: rank 1 on {socket.getfqdn()}: RuntimeError: boom at step 3 (log: {log})"


@pytest.mark.process
def test_killing_the_agent_kills_its_ranks_and_is_named(tmp_path):
    proc, log, ready = torchrun(tmp_path, "hold")
    pids = rank_pids(ready)
    proc.send_signal(signal.SIGKILL)  # what an OOM killer does to the agent alone
    rc = proc.wait(timeout=30)
    deadline = time.monotonic() + 10
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(p) for p in pids), "a rank outlived its torchrun agent"
    assert log.read_text().splitlines()[-1].startswith("train: step 3")  # not a reason
    failure = diagnose(rc, log, tmp_path / "progress.json", launcher="torchrun agent", stopping=False)
    assert failure.reason() == f"exit code -9: torchrun agent: killed by SIGKILL (log: {log})"


@pytest.mark.process
def test_sigterm_during_start_up_says_so(tmp_path):
    proc, log, _ = torchrun(tmp_path, "hold")
    time.sleep(0.5)  # the agent is up; the ranks are still importing torch
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=60)
    failure = diagnose(rc, log, tmp_path / "progress.json", launcher="torchrun agent", stopping=True)
    assert failure.exit_code != 0
    assert "stopped during start-up, before the stage reported progress" in failure.reason()
    assert f"(log: {log})" in failure.reason()


def test_signal_names_from_return_codes():
    assert [signal_name(c) for c in (-9, -15, 137, 143, 1, 0, 75)] == [
        "SIGKILL",
        "SIGTERM",
        "SIGKILL",
        "SIGTERM",
        None,
        None,
        None,
    ]


def test_stage_errors_and_progress_messages_come_first(tmp_path):
    log = tmp_path / "attempt-1.log"
    log.write_text("train: step 1\n[rank0]: error: stage train: dataset /d/x.bin is truncated\n")
    failure = diagnose(1, log, tmp_path / "progress.json", launcher="torchrun agent", stopping=False)
    assert failure.reason() == f"exit code 1: stage train: dataset /d/x.bin is truncated (log: {log})"
    (tmp_path / "progress.json").write_text('{"state": "preempted", "exit_code": 75, "message": "saved step 9"}')
    failure = diagnose(1, log, tmp_path / "progress.json", launcher="torchrun agent", stopping=True)
    assert failure.reason() == "preempted: saved step 9; rerun to resume"


def test_a_lost_srun_task_names_the_node(tmp_path):
    log = tmp_path / "attempt-1.log"
    log.write_text("train: step 4\nsrun: error: node2: task 1: Killed\nsrun: Terminating StepId=12.0\n")
    failure = diagnose(137, log, tmp_path / "progress.json", launcher="srun step", stopping=False)
    assert failure.reason() == f"exit code 137: srun step on node2: killed by SIGKILL (log: {log})"
