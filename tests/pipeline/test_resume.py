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


def test_sigkill_whole_run_then_rerun_resumes_bit_identical(tmp_path):
    spec = tmp_path / "resume.toml"
    spec.write_text(SPEC)
    clean, killed = tmp_path / "clean", tmp_path / "killed"

    ref = brainwam("run", spec, "--store", clean, "--json")
    victim = brainwam("run", spec, "--store", killed, "--json")
    ckpts = killed / "work" / "train"
    deadline = time.monotonic() + 120
    while not list(ckpts.glob("*/checkpoints/step-000000008/COMMITTED.json")):
        assert time.monotonic() < deadline and victim.poll() is None, victim.communicate()
        time.sleep(0.05)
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
