"""Kill a whole `brainwam run` (engine, torchrun agent, both ranks) with SIGKILL after
its first committed checkpoint; the rerun resumes and ends bit-identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import REPO

SPEC = """
[pipeline]
name = "resume"
seed = 5

[stages.train]
program = "smoke_train"
params = { steps = 24, save_every = 8, sleep_per_step = 0.15, batch_size = 16 }
resources = { nproc_per_node = 2 }
"""


def brainwam(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", *map(str, args)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def kill_everything_under(store: Path) -> int:
    """SIGKILL every process whose command line names the store (engine, agent, ranks)."""
    killed = 0
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if str(store) in cmdline:
            try:
                os.kill(int(pid), signal.SIGKILL)
                killed += 1
            except ProcessLookupError:
                pass
    return killed


def final(store: Path) -> dict:
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "show", "train:latest",
                          "--store", str(store), "--json"], capture_output=True, text=True,
                         cwd=REPO, check=True)
    return json.loads(out.stdout)


def wait_for_checkpoint(store: Path, proc, step: int = 8) -> None:
    deadline = time.monotonic() + 120
    pattern = f"*/checkpoints/step-{step:09d}/COMMITTED.json"
    while not list((store / "work" / "train").glob(pattern)):
        assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.05)


def test_sigkill_whole_run_then_rerun_resumes_bit_identical(tmp_path):
    spec = tmp_path / "resume.toml"
    spec.write_text(SPEC)
    clean, killed, stopped = tmp_path / "clean", tmp_path / "killed", tmp_path / "stopped"

    ref = brainwam("run", spec, "--store", clean, "--json")
    victim = brainwam("run", spec, "--store", killed, "--json")
    wait_for_checkpoint(killed, victim)
    assert kill_everything_under(killed) >= 3
    victim.wait()
    out, err = ref.communicate(timeout=240)
    assert ref.returncode == 0, err
    assert json.loads(out)["stages"]["train"]["status"] == "ran"

    rerun = brainwam("run", spec, "--store", killed, "--json")
    out, err = rerun.communicate(timeout=240)
    assert rerun.returncode == 0, err
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] >= 8, result

    a, b = final(clean), final(killed)
    assert a["fingerprint"] == b["fingerprint"]
    assert a["files"]["model.safetensors"]["sha256"] == b["files"]["model.safetensors"]["sha256"]
    assert a["digest"] == b["digest"]
    # The lineage records both attempts and the checkpoint the run resumed from.
    assert len(b["attempts"]) == 2 and b["resumed_from"]["checkpoint"]
    assert b["resumed_from"]["step"] == result["resumed_from_step"]

    # SIGTERM to `brainwam run` (a local preemption): the stage saves at the next step
    # boundary and stops "preempted"; plan says where a rerun resumes; it does.
    polite = brainwam("run", spec, "--store", stopped, "--json")
    wait_for_checkpoint(stopped, polite)
    polite.send_signal(signal.SIGTERM)
    out, err = polite.communicate(timeout=120)
    assert polite.returncode == 1, err
    stage = json.loads(out)["stages"]["train"]
    assert stage["status"] == "failed" and "preempted" in stage["reason"], stage
    plan = subprocess.run([sys.executable, "-m", "pipeline.cli", "plan", str(spec), "--store",
                           str(stopped), "--json"], capture_output=True, text=True, cwd=REPO)
    step = json.loads(plan.stdout)["stages"]["train"]["resume_step"]
    assert step is not None and step >= 8
    rerun = brainwam("run", spec, "--store", stopped, "--json")
    out, err = rerun.communicate(timeout=240)
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == step
    c = final(stopped)
    assert c["files"]["model.safetensors"]["sha256"] == a["files"]["model.safetensors"]["sha256"]
