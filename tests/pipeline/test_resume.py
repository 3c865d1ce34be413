"""Kill a whole `brainwam run` (engine, torchrun agent, both ranks) with SIGKILL while
its ranks hold just after the first committed checkpoint; the rerun resumes and ends
bit-identical.  The stage runs smoke_train through its fault-injection wrapper
(tests.plugins.bwfault), whose hold knobs do not enter the fingerprint."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO
from tests.plugins.bwfault import programs_env, release, wait_held

pytestmark = pytest.mark.process  # every test here starts processes

SPEC = """
[pipeline]
name = "resume"
seed = 5

[stages.train]
program = "t_fault_smoke"
params = {{ steps = 24, save_every = 8, batch_size = 16{hold} }}
resources = {{ nproc_per_node = 2 }}
"""
HOLD = 9  # the first step after the checkpoint at step 8


def hold(events: Path, step: int = HOLD) -> str:
    """Spec params that hold both ranks at the start of `step` (see tests.plugins.bwfault)."""
    return f', hold_at_step = {step}, hold_dir = "{events}"'


def brainwam(*args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **programs_env()},
        **kw,
    )


def kill_everything_under(store: Path) -> int:
    """SIGKILL every process whose command line names the store (engine, agent, ranks);
    returns how many there were.  All are found before any is killed: once the agent
    dies its ranks die with it (pipeline/entry.py), possibly before their turn here."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if str(store) in cmdline:
            found.append(int(pid))
    for pid in found:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return len(found)


def final(store: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "show", "train:latest", "--store", str(store), "--json"],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=True,
    )
    return json.loads(out.stdout)


def wait_for_hold(events: Path, proc, step: int = HOLD, ranks: int = 2) -> None:
    """Until every rank of stage `train` holds at `step` (the checkpoints before it committed)."""
    wait_held(
        events,
        "train",
        step,
        ranks,
        proc=proc,
        describe=lambda: str(proc.communicate()) if proc.poll() is not None else "",
    )


def plan_json(spec: Path, store: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "plan", str(spec), "--store", str(store), "--json"],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, **programs_env()},
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)["stages"]["train"]


def test_sigkill_whole_run_then_rerun_resumes_bit_identical(tmp_path):
    spec, held = tmp_path / "resume.toml", tmp_path / "held.toml"
    events, stop_events = tmp_path / "events", tmp_path / "stop-events"
    spec.write_text(SPEC.format(hold=""))
    held.write_text(SPEC.format(hold=hold(events)))
    clean, killed, stopped = tmp_path / "clean", tmp_path / "killed", tmp_path / "stopped"

    ref = brainwam("run", spec, "--store", clean, "--json")
    victim = brainwam("run", held, "--store", killed, "--json")
    wait_for_hold(events, victim)
    assert kill_everything_under(killed) == 4  # engine, torchrun agent, two ranks
    victim.wait()
    out, err = ref.communicate(timeout=240)
    assert ref.returncode == 0, err
    assert json.loads(out)["stages"]["train"]["status"] == "ran"

    release(events)  # the rerun reaches the hold's step again
    rerun = brainwam("run", held, "--store", killed, "--json")
    out, err = rerun.communicate(timeout=240)
    assert rerun.returncode == 0, err
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == 8, result

    a, b = final(clean), final(killed)
    assert a["fingerprint"] == b["fingerprint"]  # the hold knobs do not enter it
    assert a["files"]["model.safetensors"]["sha256"] == b["files"]["model.safetensors"]["sha256"]
    assert a["digest"] == b["digest"]
    # The lineage records both attempts and the checkpoint the run resumed from.
    assert len(b["attempts"]) == 2 and b["resumed_from"]["checkpoint"]
    assert b["resumed_from"]["step"] == result["resumed_from_step"]

    # Ctrl-C (SIGINT) to `brainwam run` while the ranks hold in step 9: the engine asks
    # the ranks to save (it sends them SIGTERM), the stage saves at the end of that step
    # and the run says "stopped", naming the signal it got, not the one it forwarded,
    # with its own exit code (75, not a failure's 1); plan says where a rerun resumes; it does.
    stop_spec = tmp_path / "stop.toml"
    stop_spec.write_text(SPEC.format(hold=hold(stop_events)))
    polite = brainwam("run", stop_spec, "--store", stopped, "--json")
    wait_for_hold(stop_events, polite)
    polite.send_signal(signal.SIGINT)
    out, err = polite.communicate(timeout=120)
    assert polite.returncode == 75, err
    stage = json.loads(out)["stages"]["train"]
    said = f"stopped at step {HOLD} (SIGINT); rerun to resume"
    assert stage["status"] == "stopped" and stage["reason"] == said, stage
    assert stage["stopped_at_step"] == HOLD
    assert err.rstrip().splitlines()[-1] == f"train: {said}", err
    assert "SIGTERM" not in err and "failed" not in err, err
    step = plan_json(stop_spec, stopped)["resume_step"]
    assert step == HOLD
    rerun = brainwam("run", stop_spec, "--store", stopped, "--json")
    out, err = rerun.communicate(timeout=240)
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == step
    c = final(stopped)
    assert c["files"]["model.safetensors"]["sha256"] == a["files"]["model.safetensors"]["sha256"]
