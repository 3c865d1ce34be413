"""Real torchrun jobs (2 CPU ranks, gloo): kill, preempt, NaN, restart, reshard."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from safetensors.torch import load_file

from artifacts.checkpoint import COMMIT_FILE
from pipeline.program import EXIT_HALTED, EXIT_PREEMPTED
from tests.plugins.bwfault import programs_env

from .jobs import BASE, Job


def metrics(job: Job) -> list[dict]:
    return [json.loads(x) for x in (job.out / "run" / "metrics.jsonl").read_text().splitlines()]


def test_reference_run_checkpoints_and_outputs(reference: Job):
    summary = reference.summary()
    assert summary["step"] == BASE["steps"] and summary["world_size"] == 2
    assert summary["resumed_from_step"] is None
    assert summary["checkpoints_saved"] == [3, 6, 9, 12]
    assert reference.steps() == [9, 12]  # keep_last=2
    commit = json.loads((reference.ckpt / "step-000000012" / COMMIT_FILE).read_text())
    assert commit["step"] == 12 and commit["world_size"] == 2 and commit["time"] > 0
    shards = sorted(p.name for p in (reference.ckpt / "step-000000012").glob("*.distcp"))
    assert shards == ["__0_0.distcp", "__1_0.distcp"]
    assert reference.progress()["state"] == "done"
    lines = (reference.out / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == list(range(1, 13))


@pytest.mark.process
def test_sigkill_after_checkpoint_then_rerun_is_bit_identical(reference: Job, killed: Job, tmp_path):
    job = killed.clone(tmp_path)
    assert job.steps() == [3]
    assert job.run({}) == 0, job.log_text()[-3000:]  # smoke_train itself, no fault knobs
    assert job.summary()["resumed_from_step"] == 3
    assert job.model_bytes() == reference.model_bytes()
    # Steps run after the last checkpoint were recomputed; the metrics hold each once.
    ours, ref = (metrics(j) for j in (job, reference))
    assert [r["step"] for r in ours] == list(range(1, 13))
    assert [r["loss"] for r in ours] == [r["loss"] for r in ref]


@pytest.mark.process
def test_sigkill_during_checkpoint_write_never_counts(tmp_path):
    job = Job(tmp_path)
    params = {"hidden": 256, "save_every": 1, "steps": 60, "keep_last": 3}
    job.start(params)
    caught = None
    deadline = time.monotonic() + 60
    while caught is None and time.monotonic() < deadline:
        partial = [p for p in job.ckpt.glob("step-*.partial")] if job.ckpt.exists() else []
        if partial:
            frozen = job.freeze()  # then make sure it is still mid-write
            if partial[0].exists():
                caught = partial[0]
                job.kill_group(frozen)
                break
            job.thaw(frozen)
        assert job.proc.poll() is None, job.log_text()[-3000:]
        time.sleep(0.0005)
    assert caught is not None, "never saw a checkpoint being written"
    step = int(caught.name[len("step-") : -len(".partial")])
    assert step not in job.steps()
    assert not (job.ckpt / caught.name[: -len(".partial")]).exists()
    complete = job.steps()
    for s in complete:
        assert (job.ckpt / f"step-{s:09d}" / COMMIT_FILE).is_file()
    # Rerun on one rank in this process (cheaper than another torchrun job).
    summary = job.run_here({**params, "steps": max(complete, default=0) + 2})
    assert summary["resumed_from_step"] == (max(complete) if complete else None)
    assert not list(job.ckpt.glob("*.partial"))


@pytest.mark.process
def test_sigusr2_saves_at_step_boundary_and_resumes_bit_identical(reference: Job, tmp_path):
    job = Job(tmp_path)
    job.start(job.hold(5))
    job.wait_held(5)  # both ranks inside step 5: the signal is acted on at its end
    job.proc.send_signal(signal.SIGUSR2)  # to torchrun only; it forwards to the workers
    rc = job.wait()
    assert rc != 0  # torchrun itself exits 1 after forwarding a signal
    progress = job.progress()
    assert progress["state"] == "preempted" and progress["exit_code"] == EXIT_PREEMPTED
    assert progress["done"] == 5 and progress["unit"] == "steps" and progress["signal"] == "SIGUSR2"
    assert "preempted by SIGUSR2 at step 5" in job.log_text()
    assert job.steps() == [3, 5]
    assert job.run({}) == 0, job.log_text()[-3000:]
    assert job.summary()["resumed_from_step"] == 5
    assert job.model_bytes() == reference.model_bytes()


@pytest.mark.process
def test_nan_exits_65_names_the_step_and_keeps_earlier_checkpoints(tmp_path):
    job = Job(tmp_path)
    job.write({"nan_at_step": 5, "save_every": 2})
    env = {**{k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}, **programs_env()}
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.entry", "--context", str(job.context)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == EXIT_HALTED, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "non-finite loss at step 5" in errors[0], proc.stderr[-2000:]
    assert "last checkpoint step-000000004 kept" in errors[0]
    assert job.steps() == [2, 4]
    assert job.progress()["state"] == "nonfinite" and job.progress()["exit_code"] == EXIT_HALTED
    assert not (job.out / "model.safetensors").exists()


@pytest.mark.process
def test_max_restarts_recovers_from_failure_within_the_run(reference: Job, tmp_path):
    job = Job(tmp_path)
    rc = job.run({"fail_at_step": 5}, max_restarts=1)
    assert rc == 0, job.log_text()[-3000:]
    assert "deliberate failure on rank 1" in job.log_text()
    assert job.summary()["resumed_from_step"] == 3
    assert job.model_bytes() == reference.model_bytes()


def test_resume_two_ranks_on_one_rank(reference: Job, killed: Job, tmp_path, capsys):
    job = killed.clone(tmp_path)
    start = max(job.steps())
    summary = job.run_here({})  # one rank, no process group
    err = capsys.readouterr().err
    assert "saved with 2 ranks, resuming on 1" in err and "re-derived" in err
    assert summary["resumed_from_step"] == start and summary["world_size"] == 1
    assert summary["samples_seen"] == BASE["steps"] * BASE["batch_size"]
    # Same global batches, so the same optimisation up to float summation order.
    ours, ref = load_file(str(job.out / "model.safetensors")), load_file(str(reference.out / "model.safetensors"))
    assert ours.keys() == ref.keys()
    for key in ref:
        torch.testing.assert_close(ours[key], ref[key], rtol=1e-4, atol=1e-5)
