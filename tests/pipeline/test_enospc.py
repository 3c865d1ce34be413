"""A full disk loses nothing.

The store lives on a small tmpfs.  A 2-rank smoke_train (through the bwfault wrapper)
holds at step 9 once its step-8 checkpoint is committed and registered; the test then
fills the disk with a ballast file to less than one checkpoint and lets it go.  The
step-16 save runs out of room: the stage fails with one line naming the checkpoint and
the free space, `brainwam verify` is clean, step 8 is intact and nothing half-written is
left.  With the ballast gone the rerun resumes from step 8 and ends on the digest of a
run that had room all along.  Mounting needs root (see test_full_disk_writes.py).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from artifacts.checkpoint import complete_steps
from tests.conftest import REPO
from tests.pipeline.test_full_disk_writes import PAGE, fill, mount_tmpfs, unmount
from tests.plugins.bwfault import programs_env, release, wait_held

pytestmark = pytest.mark.process

SPEC = """
[pipeline]
name = "enospc"
seed = 3

[stages.train]
program = "t_fault_smoke"
params = {{ steps = 24, save_every = 8, batch_size = 16, hidden = 128{hold} }}
resources = {{ nproc_per_node = 2 }}
"""
HOLD = 9  # the first step after the checkpoint at step 8
DISK_KIB = 4096
# Less room than one checkpoint (about 220 kB: the MLP's weights and AdamW's moments),
# more than the logs and records written until then.
LEAVE = 24 * PAGE


def brainwam(*args) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **programs_env()},
        start_new_session=True,  # its own group: the teardown can end a run a failure left
    )


def finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def manifests(store: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((store / "artifacts").glob("*/MANIFEST.json"))]


def wait_registered(store: Path, step: int, proc: subprocess.Popen, timeout: float = 120) -> dict:
    """Until the engine has committed checkpoint `step` as a `train.ckpt` artifact."""
    deadline = time.monotonic() + timeout
    while True:
        found = [m for m in manifests(store) if m["stage"] == "train.ckpt" and m.get("step") == step]
        if found:
            return found[0]
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (rc {proc.returncode}) first: {proc.communicate()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"checkpoint step {step} not registered within {timeout} s")
        time.sleep(0.05)


def show(store: Path, ref: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "show", ref, "--store", str(store), "--json"],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=True,
    )
    return json.loads(out.stdout)


def leftovers(root: Path) -> list[str]:
    """Anything a write in progress leaves: atomic temporaries, partial checkpoints,
    uncommitted artifact folders."""
    names = []
    for dirpath, dirs, files in os.walk(root):
        for name in dirs + files:
            if ".tmp-" in name or name.startswith(".tmp") or name.endswith((".partial", ".deleting")):
                names.append(os.path.join(dirpath, name))
    return names


@pytest.fixture
def disk(tmp_path):
    folder = mount_tmpfs(tmp_path / "disk", DISK_KIB)
    procs: list[subprocess.Popen] = []
    yield folder, procs
    for proc in procs:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    unmount(folder)


def test_checkpoint_on_a_full_disk_fails_in_one_line_keeps_the_last_and_resumes(tmp_path, disk):
    folder, procs = disk
    store, ref_store, events = folder / "store", tmp_path / "reference", tmp_path / "events"
    spec, held = tmp_path / "enospc.toml", tmp_path / "held.toml"
    spec.write_text(SPEC.format(hold=""))
    held.write_text(SPEC.format(hold=f', hold_at_step = {HOLD}, hold_dir = "{events}"'))

    reference = brainwam("run", spec, "--store", ref_store, "--json")
    victim = brainwam("run", held, "--store", store, "--json")
    procs += [reference, victim]
    wait_held(events, "train", HOLD, 2, proc=victim)
    first = wait_registered(store, 8, victim)
    ballast = fill(folder, leave=LEAVE)
    release(events)

    rc, out, err = finish(victim)
    assert rc == 1, err
    result = json.loads(out)["stages"]["train"]
    ckpt = next(store.glob("work/train/*/checkpoints"))
    expected = (
        f"no space left on device writing checkpoint {ckpt / 'step-000000016'}: "
        rf"\d+(\.\d)? kB free of 4\.2 MB on {re.escape(str(folder))}"
    )
    reason = result["reason"]
    assert result["status"] == "failed" and re.search(expected, reason), reason
    assert "\n" not in reason
    assert reason in err  # the run's own output prints it
    ledger = [json.loads(p.read_text()) for p in (store / "runs").glob("*.json")]
    assert [r["stages"]["train"]["reason"] for r in ledger] == [reason]
    attempts = [json.loads(line) for line in (ckpt.parent / "attempts.jsonl").read_text().splitlines()]
    assert attempts[-1]["exit_code"] == 1

    # Still full: the store verifies, step 8 is the newest complete checkpoint, nothing
    # half-written lies about.
    check = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "verify", "--store", str(store)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert check.returncode == 0 and "1 checked, 0 corrupt" in check.stdout, check.stdout + check.stderr
    assert complete_steps(ckpt) == [8]
    assert sorted(p.name for p in ckpt.iterdir()) == ["metrics.jsonl", "registered", "step-000000008"]
    assert leftovers(store) == []
    assert show(store, "train.ckpt:latest")["id"] == first["id"]

    ballast.unlink()
    rerun = brainwam("run", held, "--store", store, "--json")
    procs.append(rerun)
    rc, out, err = finish(rerun)
    assert rc == 0, err
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == 8, result
    rc, out, err = finish(reference)
    assert rc == 0 and json.loads(out)["stages"]["train"]["status"] == "ran", err
    a, b = show(ref_store, "train:latest"), show(store, "train:latest")
    assert a["fingerprint"] == b["fingerprint"]
    assert a["files"]["model.safetensors"]["sha256"] == b["files"]["model.safetensors"]["sha256"]
    assert a["digest"] == b["digest"]
    assert b["resumed_from"] == {"step": 8, "checkpoint": first["id"]}
