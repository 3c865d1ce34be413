"""No worker outlives its supervisor, and nothing a worker commits is lost.

* SIGKILL to the torchrun agent alone (what an OOM killer does): both ranks die with it,
  the run fails naming the agent's signal, and the rerun resumes bit-identical.
* SIGKILL to the engine alone: the agent and ranks are listed in the stage lock, so a
  rerun waits for them instead of racing them; the checkpoints they commit while no
  engine watches are registered by the rerun, which resumes from the newest.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from artifacts.checkpoint import complete_steps
from artifacts.locks import FileLock
from tests.conftest import REPO
from tests.pipeline.test_resume import HOLD, SPEC, brainwam, final, hold, kill_everything_under, wait_for_hold
from tests.plugins.bwfault import release

pytestmark = pytest.mark.process


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie is dead, only not yet reaped


def stage_lock(store: Path) -> FileLock:
    (path,) = (store / "locks").glob("stage-train-*.lock")
    return FileLock(path)


def holders(store: Path) -> dict[str, int]:
    return {p["role"]: int(p["pid"]) for p in stage_lock(store).processes()}


def wait_until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {timeout} s")
        time.sleep(0.05)


def finish(proc: subprocess.Popen, timeout: float = 240) -> tuple[int, dict, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"brainwam did not finish in {timeout} s: {err[-3000:]}") from None
    return proc.returncode, json.loads(out) if out.strip() else {}, err


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The uninterrupted run's final manifest."""
    root = tmp_path_factory.mktemp("reference")
    spec = root / "spec.toml"
    spec.write_text(SPEC.format(hold=""))
    rc, _, err = finish(brainwam("run", spec, "--store", root / "store", "--json"))
    assert rc == 0, err
    return final(root / "store")


def test_ranks_die_with_a_killed_agent_and_the_rerun_resumes_bit_identical(reference, tmp_path):
    spec, events, store = tmp_path / "held.toml", tmp_path / "events", tmp_path / "store"
    spec.write_text(SPEC.format(hold=hold(events)))
    victim = brainwam("run", spec, "--store", store, "--json")
    try:
        wait_for_hold(events, victim)
        procs = holders(store)
        # The lock lists every process of the stage, not just the engine and torchrun.
        assert set(procs) == {"engine", "launcher", "rank 0", "rank 1"}, procs
        assert procs["engine"] == victim.pid and all(alive(p) for p in procs.values())
        os.kill(procs["launcher"], signal.SIGKILL)
        ranks = [procs["rank 0"], procs["rank 1"]]
        wait_until(lambda: not any(alive(p) for p in ranks), 10, "the ranks did not die with their agent")
        rc, out, err = finish(victim, timeout=60)
    finally:
        if victim.poll() is None:
            kill_everything_under(store)
    assert rc == 1, err
    stage = out["stages"]["train"]
    log = store / "work" / "train" / stage_lock_name_dir(store) / "logs" / "attempt-1.log"
    assert stage["status"] == "failed"
    assert stage["reason"] == f"exit code -9: torchrun agent: killed by SIGKILL (log: {log})"

    release(events)
    rc, out, err = finish(brainwam("run", spec, "--store", store, "--json"))
    assert rc == 0, err
    result = out["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == HOLD - 1, result
    assert final(store)["digest"] == reference["digest"]
    # The failed attempt is on record with what failed.
    first = final(store)["attempts"][0]
    assert first["failure"]["who"] == "torchrun agent" and first["failure"]["signal"] == "SIGKILL"


def stage_lock_name_dir(store: Path) -> str:
    (work,) = (store / "work" / "train").iterdir()
    return work.name


def test_a_rerun_waits_for_orphaned_ranks_and_registers_what_they_committed(reference, tmp_path):
    spec, events, store = tmp_path / "held.toml", tmp_path / "events", tmp_path / "store"
    spec.write_text(SPEC.format(hold=hold(events)))
    victim = brainwam("run", spec, "--store", store, "--json")
    rerun = None
    try:
        wait_for_hold(events, victim)
        procs = holders(store)
        victim.send_signal(signal.SIGKILL)  # the engine alone: agent and ranks go on
        victim.wait(timeout=30)
        assert all(alive(procs[r]) for r in ("launcher", "rank 0", "rank 1"))

        rerun = brainwam("run", spec, "--store", store, "--json")
        work = store / "work" / "train" / stage_lock_name_dir(store)
        time.sleep(5)  # long enough for a rerun that does not wait to start its attempt
        assert not (work / "logs" / "attempt-2.log").exists(), "the rerun raced the orphaned ranks"
        release(events)  # the orphans train on, commit their checkpoints and exit
        wait_until(lambda: not any(alive(p) for p in procs.values()), 120, "the orphaned ranks did not finish")
        orphan_steps = complete_steps(work / "checkpoints")
        assert max(orphan_steps) > HOLD - 1  # committed while no engine watched
        rc, out, err = finish(rerun)
    finally:
        for proc in (victim, rerun):
            if proc is not None and proc.poll() is None:
                kill_everything_under(store)
    assert rc == 0, err
    assert "waiting: another run holds this stage (engine pid" in err
    for role in ("launcher", "rank 0", "rank 1"):
        assert f"{role} pid {procs[role]}" in err, err
    result = out["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == max(orphan_steps), result

    listing = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "artifacts", "--store", str(store), "--json"],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=True,
    )
    ids = {m["id"] for m in json.loads(listing.stdout) if m["stage"] == "train.ckpt"}
    steps = {json.loads((store / "artifacts" / i / "MANIFEST.json").read_text())["step"]: i for i in ids}
    assert set(orphan_steps) <= set(steps), (orphan_steps, steps)
    # Every checkpoint the stage saved is registered: the orphans' retention deleted none
    # that no engine had registered yet (steps 8, 16, 24 of 24 at save_every 8).
    assert sorted(steps) == [8, 16, 24], steps
    m = final(store)
    assert m["resumed_from"] == {"step": max(orphan_steps), "checkpoint": steps[max(orphan_steps)]}
    assert m["digest"] == reference["digest"]
