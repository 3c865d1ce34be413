"""A damaged checkpoint is never resumed from: a flipped byte in the newest one's shard
and a truncated `.metadata` in the one before are named (as unregistrable, when the
killed run's engine had not registered them yet), set aside, and the rerun
resumes from the newest intact checkpoint and ends bit-identical to an uninterrupted run.
The store's registered copies were copied, not linked, so they stay clean; the final
artifact's lineage has the checkpoint it resumed from as an edge."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from artifacts.store import Store
from tests.conftest import REPO
from tests.pipeline.test_resume import brainwam, final, kill_everything_under, wait_for_hold
from tests.plugins.bwfault import programs_env, release

pytestmark = pytest.mark.process

SPEC = """
[pipeline]
name = "damaged"
seed = 5

[stages.train]
program = "t_fault_smoke"
params = {{ steps = 24, save_every = 6, keep_last = 3, batch_size = 16{hold} }}
resources = {{ nproc_per_node = 2 }}
"""


def cli(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**__import__("os").environ, **programs_env()},
    )


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


def test_damaged_checkpoints_are_set_aside_and_the_rerun_ends_bit_identical(tmp_path):
    spec, held = tmp_path / "spec.toml", tmp_path / "held.toml"
    events = tmp_path / "events"
    spec.write_text(SPEC.format(hold=""))
    held.write_text(SPEC.format(hold=f', hold_at_step = 19, hold_dir = "{events}"'))
    clean, killed = tmp_path / "clean", tmp_path / "killed"

    ref = brainwam("run", spec, "--store", clean, "--json")
    victim = brainwam("run", held, "--store", killed, "--json")
    wait_for_hold(events, victim, step=19)
    assert kill_everything_under(killed) == 4
    victim.wait()
    out, err = ref.communicate(timeout=300)
    assert ref.returncode == 0, err

    (work,) = (killed / "work" / "train").iterdir()
    ckpt = work / "checkpoints"
    assert sorted(p.name for p in ckpt.glob("step-*")) == ["step-000000006", "step-000000012", "step-000000018"]
    flip_byte(ckpt / "step-000000018" / "__1_0.distcp")
    meta = ckpt / "step-000000012" / ".metadata"
    meta.write_bytes(meta.read_bytes()[:-5])

    # The killed engine polled its checkpoints; how many it registered before the kill
    # depends on timing. A registered one has a clean copy in the store; only an
    # unregistered one is named as it is refused.
    registered = {m["step"] for m in Store(killed).all() if m["stage"] == "train.ckpt"}
    assert 24 not in registered, registered

    release(events)
    rerun = brainwam("run", held, "--store", killed, "--json")
    out, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == 6, result
    # Named by the engine as it refused to register them, and again once set aside.
    for step, what in ((18, "__1_0.distcp: sha256 mismatch"), (12, ".metadata: size")):
        lines = [line for line in err.splitlines() if f"step-{step:09d}" in line and what in line]
        refused = any(f"checkpoint step {step} not registered, damaged" in line for line in lines)
        assert refused == (step not in registered), err
        assert any(f"set aside as step-{step:09d}.damaged, not resumed from" in line for line in lines), err
    assert "(from step 6)" in err

    a, b = final(clean), final(killed)
    assert a["digest"] == b["digest"] and a["id"] == b["id"]
    # The damage was to the work folder only: every stored artifact verifies clean.
    check = cli("verify", "--store", killed)
    assert check.returncode == 0, check.stdout + check.stderr
    # What was built on the step-6 checkpoint is found from it.
    start = b["resumed_from"]["checkpoint"]
    down = cli("lineage", start, "--downstream", "--json", "--store", killed)
    assert down.returncode == 0, down.stderr
    graph = json.loads(down.stdout)
    assert b["id"] in graph["artifacts"]
    assert {"from": start, "to": b["id"], "input": "resumed_from"} in graph["edges"]
    # So is the checkpoint the resumed attempt committed (steps 12 and 18 were registered
    # before the damage, from the same bytes; step 24 is new).
    shown = cli("show", "train.ckpt:latest", "--json", "--store", killed)
    newest = json.loads(shown.stdout)
    assert newest["step"] == 24 and newest["resumed_from"] == {"step": 6, "checkpoint": start}, newest
    assert {"from": start, "to": newest["id"], "input": "resumed_from"} in graph["edges"]
