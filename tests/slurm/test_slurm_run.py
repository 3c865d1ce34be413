"""Pipelines through a real Slurm: the same artifacts as the local executor, a
preemption that requeues and resumes bit-identical, independent stages running at the
same time, a failure that stops its dependents, cancel, and a rerun that resubmits
only what is not cached."""

from __future__ import annotations

import json
import re
import shutil
import threading
from pathlib import Path

import pytest

from tests.plugins.bwfault import is_held, release
from tests.slurm.conftest import (
    brainwam,
    finish,
    job_id_of,
    run,
    running_jobs,
    show,
    wait_for,
)

pytestmark = pytest.mark.process  # every test here starts processes


@pytest.fixture(scope="module")
def reference(slurm, tmp_path_factory):
    """The `smoke` spec run locally and through Slurm, side by side."""
    root = tmp_path_factory.mktemp("smoke")
    local, cluster = root / "local", root / "slurm"
    procs = {
        "local": brainwam("run", "smoke", "--store", local, "--json", "--quiet"),
        "slurm": brainwam("run", "smoke", "--executor", "slurm", "--store", cluster, "--json"),
    }
    results = {k: finish(p) for k, p in procs.items()}
    for name, res in results.items():
        assert res.rc == 0, f"{name}: {res.err}"
    return {
        "local": local,
        "slurm": cluster,
        "local_json": results["local"].json(),
        "slurm_json": results["slurm"].json(),
        "slurm_err": results["slurm"].err,
    }


def test_smoke_through_slurm_matches_local(reference):
    by_slurm, by_local = reference["slurm_json"]["stages"], reference["local_json"]["stages"]
    assert {k: v["status"] for k, v in by_slurm.items()} == {"data": "ran", "train": "ran", "report": "ran"}
    jobs = {k: v["job_id"] for k, v in by_slurm.items()}
    assert len(set(jobs.values())) == 3 and all(jobs.values())
    for stage in ("data", "train", "report"):
        a = show(reference["slurm"], f"{stage}:latest")
        b = show(reference["local"], f"{stage}:latest")
        assert a["fingerprint"] == b["fingerprint"], stage
        assert a["digest"] == b["digest"], stage
        assert a["id"] == by_slurm[stage]["artifact"] == by_local[stage]["artifact"]
        assert a["environment"]["executor"] == "slurm" and b["environment"]["executor"] == "local"
        [attempt] = a["attempts"]
        assert attempt["slurm_job_id"] == jobs[stage] and attempt["exit_code"] == 0
        log = reference["slurm"] / attempt["log"]
        assert log.is_file() and log.parent.name == "logs"
    final_a = show(reference["slurm"], "train:latest")["files"]["model.safetensors"]
    final_b = show(reference["local"], "train:latest")["files"]["model.safetensors"]
    assert final_a["sha256"] == final_b["sha256"]

    # The DAG became afterok dependencies; each job's script asks for the warning signal
    # and requeue, and its 2-rank torchrun ran under srun with c10d rendezvous.
    [sub_dir] = (reference["slurm"] / "slurm").iterdir()
    sub = json.loads((sub_dir / "submission.json").read_text())
    assert sub["stages"]["train"]["depends_on_jobs"] == [jobs["data"]]
    assert sorted(sub["stages"]["report"]["depends_on_jobs"]) == sorted([jobs["data"], jobs["train"]])
    script = (sub_dir / "scripts" / "train.sbatch").read_text()
    for flag in ("--signal=USR2@", "--requeue", "--open-mode=append", "--cpus-per-task=2", "--time=00:10:00"):
        assert flag in script
    attempt_log = (reference["slurm"] / show(reference["slurm"], "train:latest")["attempts"][0]["log"]).read_text()
    launch = attempt_log.splitlines()[0]
    for part in (
        "+ srun ",
        "--nproc-per-node 2",
        "--rdzv-backend c10d",
        f"--rdzv-id {jobs['train']}-0",
        "SIGUSR2",
        "-m pipeline.entry",
    ):
        assert part in launch, launch
    assert (sub_dir / "logs" / "train.out").read_text().count("== job") == 1

    # A rerun through Slurm submits nothing.
    res = run("run", "smoke", "--executor", "slurm", "--store", reference["slurm"], "--json")
    assert res.rc == 0, res.err
    again = res.json()["stages"]
    assert {k: (v["status"], v["job_id"]) for k, v in again.items()} == {k: ("cached", None) for k in again}


def held_smoke_spec(folder: Path, events: Path, step: int) -> Path:
    """The built-in `smoke` spec with its train stage run by t_gated_train (smoke_train with
    the fault knobs of tests.plugins.bwfault), both ranks holding at the start of `step`.
    Another program, so the stage trains again; the trained bytes are the same."""
    from pipeline.spec import read_spec_text

    _, text = read_spec_text("smoke")
    text, programs = re.subn(r'(\[stages\.train\]\nprogram = )"smoke_train"', r'\1"t_gated_train"', text)
    text, holds = re.subn(
        r"(\[stages\.train\]\n(?:.*\n)*?params = \{ )", rf'\1hold_at_step = {step}, hold_dir = "{events}", ', text
    )
    assert programs == holds == 1, text
    path = folder / "smoke.toml"
    path.write_text(text)
    return path


def test_preempted_job_requeues_and_resumes_bit_identical(reference, tmp_path):
    store = reference["slurm"]
    ref_train, ref_report = show(store, "train:latest"), show(store, "report:latest")
    events = tmp_path / "events"
    spec = held_smoke_spec(tmp_path, events, 11)  # checkpoint 10 committed, both ranks in step 11
    proc = brainwam("run", spec, "--executor", "slurm", "--store", store, "--json")
    wait_for("both ranks holding in step 11", lambda: is_held(events, "train", 11, 2), proc=proc)
    job = job_id_of("bw-smoke-train")
    assert job
    assert run_cmd(["scancel", "--signal=USR2", job]) == 0  # ends the hold: saved at the end of step 11
    res = finish(proc)
    assert res.rc == 0, res.err
    stages = res.json()["stages"]
    assert stages["data"]["status"] == "cached"
    assert stages["train"]["status"] == "resumed", stages["train"]
    assert stages["train"]["resumed_from_step"] == 11
    # Same weights, so the report's fingerprint is the reference's: it stays cached.
    assert (stages["report"]["status"], stages["report"]["artifact"]) == ("cached", ref_report["id"])

    final = show(store, "train:latest")
    assert final["files"]["model.safetensors"]["sha256"] == ref_train["files"]["model.safetensors"]["sha256"]
    attempts = final["attempts"]
    assert [a["exit_code"] for a in attempts] == [75, 0]
    assert [a["slurm_restart_count"] for a in attempts] == [0, 1]
    assert {a["slurm_job_id"] for a in attempts} == {job}
    assert final["resumed_from"]["step"] == stages["train"]["resumed_from_step"]
    assert final["resumed_from"]["checkpoint"]

    status = run("status", spec, "--store", store, "--json")
    assert status.rc == 0, status.err
    train = status.json()["stages"]["train"]
    assert (train["status"], train["requeues"], train["job_id"]) == ("resumed", 1, job)
    text = run("status", spec, "--store", store)
    assert text.rc == 0 and "requeued 1x" in text.out
    log = Path(train["log"]).read_text()
    assert log.count("== job") == 2 and "requeued job" in log


SPEC = """
[pipeline]
name = "par"
seed = 3

[stages.data]
program = "smoke_data"
params = {{ samples = 128 }}
resources = {{ time_limit = "00:05:00" }}

[stages.wam]
program = "t_gated_train"
inputs = {{ dataset = "data" }}
params = {{ steps = 16, save_every = 4, batch_size = 16, hold_at_step = 9, hold_dir = "{events}" }}
resources = {{ nproc_per_node = 1, cpus_per_task = 1, time_limit = "00:05:00" }}

[stages.vla]
program = "t_gated_train"
inputs = {{ dataset = "data" }}
params = {{ steps = 16, save_every = 4, batch_size = 16, hold_at_step = 9, hold_dir = "{events}", gate = "{gate}", gate_step = 10 }}
resources = {{ nproc_per_node = 1, cpus_per_task = 1, time_limit = "00:05:00" }}

[stages.report]
program = "smoke_report"
inputs = {{ model = "vla", data = "data" }}
resources = {{ time_limit = "00:05:00" }}
"""


def test_parallel_stages_failure_cancel_and_resubmit(slurm, tmp_path):
    gate, events = tmp_path / "gate", tmp_path / "events"
    gate.write_text("closed")
    spec = tmp_path / "par.toml"
    spec.write_text(SPEC.format(gate=gate, events=events))
    store = tmp_path / "store"

    # 1: wam and vla run at the same time (both hold in step 9 until the watcher has seen
    # them running together); vla fails at step 10, report never starts.
    seen: list[set[str]] = []
    stop = threading.Event()

    def watch():
        while not stop.wait(0.3):
            seen.append(running_jobs())
            both_held = is_held(events, "wam", 9, 1) and is_held(events, "vla", 9, 1)
            if {"bw-par-wam", "bw-par-vla"} <= seen[-1] and both_held:
                release(events)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    res = run("run", spec, "--executor", "slurm", "--store", store, "--json")
    stop.set()
    watcher.join()
    assert res.rc == 1, res.err
    first = res.json()["stages"]
    assert {k: v["status"] for k, v in first.items()} == {
        "data": "ran",
        "wam": "ran",
        "vla": "failed",
        "report": "skipped",
    }
    assert "upstream vla failed" in first["report"]["reason"]
    assert any({"bw-par-wam", "bw-par-vla"} <= names for names in seen), seen
    sub1 = _submission(store, res.json()["run_id"])
    assert not (sub1 / "stages" / "report.json").exists()  # its job never started
    assert not (store / "work" / "report").exists()

    # 2: gate still closed; resubmit without waiting, then cancel while vla holds in step 9
    # (resumed from 8): only vla and report get jobs, the cancel leaves a consistent store
    # and no requeue.
    shutil.rmtree(events)  # markers and release of part 1
    res = run("run", spec, "--executor", "slurm", "--store", store, "--json", "--no-wait")
    assert res.rc == 0, res.err
    second = res.json()
    assert {k: v["status"] for k, v in second["stages"].items()} == {
        "data": "cached",
        "wam": "cached",
        "vla": "submitted",
        "report": "submitted",
    }
    assert second["stages"]["data"]["job_id"] is None and second["stages"]["vla"]["job_id"]
    refused = run("run", spec, "--executor", "slurm", "--store", store)
    assert refused.rc == 1 and "already has jobs in flight" in refused.err
    sub2 = _submission(store, second["run_id"])
    wait_for("vla running", lambda: (sub2 / "stages" / "vla.json").exists())
    wait_for("vla holding in step 9", lambda: is_held(events, "vla", 9, 1))
    res = run("cancel", spec, "--store", store, "--json")
    assert res.rc == 0, res.err
    assert set(res.json()["cancelled"]) == {"vla", "report"}
    status = run("status", spec, "--store", store, "--json").json()
    assert status["cancelled"] and status["run_id"] == second["run_id"]
    assert {k: v["status"] for k, v in status["stages"].items()} == {
        "data": "cached",
        "wam": "cached",
        "vla": "failed",
        "report": "skipped",
    }
    assert status["stages"]["vla"]["requeues"] == 0
    assert run("verify", "--store", store).rc == 0

    # 3: gate open, hold released; the rerun resubmits vla (resuming) and report, nothing else.
    gate.unlink()
    release(events)
    res = run("run", spec, "--executor", "slurm", "--store", store, "--json")
    assert res.rc == 0, res.err
    third = res.json()["stages"]
    assert {k: v["status"] for k, v in third.items()} == {
        "data": "cached",
        "wam": "cached",
        "vla": "resumed",
        "report": "ran",
    }
    assert third["vla"]["resumed_from_step"] >= 8
    assert [k for k, v in third.items() if v["job_id"]] == ["vla", "report"]
    vla = show(store, "vla:latest")
    assert len(vla["attempts"]) >= 2 and vla["attempts"][-1]["exit_code"] == 0
    assert vla["attempts"][0]["exit_code"] not in (0, 75)


def test_rejected_sbatch_takes_back_the_jobs_already_submitted(slurm, tmp_path):
    from pipeline.executors.slurm import job_states

    store = tmp_path / "store"
    res = run(
        "run", "smoke", "--executor", "slurm", "--store", store, "--set", "train.resources.partition=nope", "--quiet"
    )
    assert res.rc == 2 and res.err.count("\n") == 1, res.err
    assert "sbatch train.sbatch:" in res.err and "partition" in res.err.lower()
    [sub_dir] = (store / "slurm").iterdir()
    sub = json.loads((sub_dir / "submission.json").read_text())
    data_job = sub["stages"]["data"]["job_id"]
    assert data_job and sub["stages"]["train"]["job_id"] is None
    assert (sub_dir / "CANCELLED").exists()
    wait_for("the data job cancelled", lambda: job_states([data_job])[data_job].state == "CANCELLED", timeout=30)


def _submission(store: Path, run_id: str) -> Path:
    return store / "slurm" / run_id


def run_cmd(cmd: list[str]) -> int:
    import subprocess

    return subprocess.run(cmd, capture_output=True, timeout=30).returncode
