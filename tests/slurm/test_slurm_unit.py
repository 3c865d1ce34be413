"""The Slurm executor's pieces that need no controller: batch scripts from resources,
the srun/torchrun launch line, job outcomes from Slurm states, the requeue budget, and
the command line's answers when Slurm is absent."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from artifacts.store import Store
from pipeline import jobrun
from pipeline.engine import StageResult
from pipeline.executors import slurm
from pipeline.executors.slurm import JobState, Resources, SrunExecutor
from pipeline.submission import Submission, outcome, spec_key

GPU = Resources(
    nproc_per_node=8,
    nodes=2,
    gpus_per_node=8,
    cpus_per_task=64,
    mem="480G",
    time_limit="1-00:00:00",
    partition="gpu",
    account="proj",
    qos="high",
)


def test_sbatch_directives_follow_resources(tmp_path):
    lines = slurm.sbatch_directives(
        GPU, job_name="bw-x-wam", output=tmp_path / "o.out", chdir=tmp_path, signal_lead=slurm.default_signal_lead(GPU)
    )
    assert all(line.startswith("#SBATCH --") for line in lines)
    flags = {line.split()[1] for line in lines}
    for flag in (
        "--job-name=bw-x-wam",
        "--nodes=2",
        "--ntasks-per-node=1",
        "--cpus-per-task=64",
        "--gpus-per-node=8",
        "--mem=480G",
        "--time=1-00:00:00",
        "--partition=gpu",
        "--account=proj",
        "--qos=high",
        "--signal=USR2@300",
        "--requeue",
        "--open-mode=append",
        f"--output={tmp_path / 'o.out'}",
        "--kill-on-invalid-dep=yes",
    ):
        assert flag in flags, flag
    small = Resources(nproc_per_node=2, time_limit="00:01:40")
    flags = {
        line.split()[1]
        for line in slurm.sbatch_directives(
            small, job_name="j", output=tmp_path / "o", chdir=tmp_path, signal_lead=slurm.default_signal_lead(small)
        )
    }
    assert "--cpus-per-task=2" in flags and "--signal=USR2@10" in flags
    assert not any(f.startswith(("--gpus", "--mem", "--partition", "--account", "--qos")) for f in flags)
    assert slurm.default_signal_lead(Resources(time_limit="00:20:00")) == 120


@pytest.mark.process
def test_rendered_script_is_valid_bash(tmp_path):
    store = tmp_path / "my store"
    text = slurm.render_script(
        GPU,
        job_name="bw-x-wam",
        output=tmp_path / "o.out",
        chdir=tmp_path,
        signal_lead=90,
        store=store,
        run_dir=store / "slurm" / "r1",
        stage="wam",
        python="/opt/py/bin/python",
        setup="source /etc/site.sh",
    )
    assert text.startswith("#!/bin/bash\n")
    assert "#SBATCH --signal=USR2@90" in text and "source /etc/site.sh" in text
    assert (
        f"exec /opt/py/bin/python -m pipeline.jobrun --store '{store}' --run-dir '{store}/slurm/r1' --stage wam" in text
    )
    script = tmp_path / "job.sbatch"
    script.write_text(text)
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    # sbatch stops reading directives at the first command: all of them come first.
    lines = text.splitlines()
    first_cmd = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    assert all(i < first_cmd for i, ln in enumerate(lines) if ln.startswith("#SBATCH"))


def test_srun_torchrun_launch_line(monkeypatch, tmp_path):
    from pipeline.executors.base import StageJob

    monkeypatch.setenv("SLURM_JOB_ID", "42")
    monkeypatch.setenv("SLURM_RESTART_COUNT", "2")
    monkeypatch.setenv("SLURM_JOB_NODELIST", "gpu[01-02]")
    ex = SrunExecutor(head="gpu01", port=29400)
    job = StageJob("wam", "f" * 64, tmp_path, tmp_path / "context.json", tmp_path / "a.log", GPU, 1)
    cmd = ex.command(job)
    assert cmd[0] == "srun"
    assert {
        "--nodes=2",
        "--ntasks=2",
        "--ntasks-per-node=1",
        "--cpus-per-task=64",
        "--gpus-per-node=8",
        "--kill-on-bad-exit=1",
    } <= set(cmd)
    joined = " ".join(cmd)
    for part in (
        "-m torch.distributed.run --nnodes 2 --nproc-per-node 8",
        "--rdzv-backend c10d --rdzv-endpoint gpu01:29400 --rdzv-id 42-2",
        "--signals-to-handle SIGTERM,SIGINT,SIGHUP,SIGQUIT,SIGUSR2",
        f"--log-dir {job.log_path.with_suffix('.torchrun')} -m pipeline.entry",
        f"-m pipeline.entry --context {tmp_path / 'context.json'}",
    ):
        assert part in joined, part
    assert ex.attempt_info() == {"slurm_job_id": "42", "slurm_restart_count": 2, "nodes": "gpu[01-02]"}


@pytest.mark.parametrize(
    "text,seconds",
    [
        ("5:00", 300),
        ("1:02:03", 3723),
        ("2-00:00:01", 172801),
        ("0:09", 9),
        ("INVALID", None),
        ("UNLIMITED", None),
        ("", None),
    ],
)
def test_parse_duration(text, seconds):
    assert slurm.parse_duration(text) == seconds


def _submission(tmp_path) -> Submission:
    store = Store(tmp_path / "store")
    stages = {
        "a": {"depends_on": [], "job_id": "1", "status": "submitted", "signal_lead": 30},
        "b": {"depends_on": ["a"], "job_id": "2", "status": "submitted"},
        "c": {"depends_on": ["b"], "job_id": "3", "status": "submitted"},
        "d": {
            "depends_on": [],
            "job_id": None,
            "status": "cached",
            "artifact": "x" * 16,
            "reason": "fingerprint matches d:v1",
        },
    }
    sub = Submission.create(
        store,
        {
            "run_id": "r1",
            "created": 0.0,
            "stages": stages,
            "options": {"max_timeouts": 2, "max_preemptions": 5},
            "force": [],
            "only": [],
            "downstream": [],
        },
    )
    sub.save()
    return Submission.load(sub.dir)


def test_outcomes_from_results_and_job_states(tmp_path):
    sub = _submission(tmp_path)
    live = JobState("1", "RUNNING")
    assert outcome(sub, "a", {}, live) is None
    assert outcome(sub, "d", {}, None).status == "cached"
    sub.write_result("a", StageResult("failed", reason="exit code 1: boom", exit_code=1))
    a = outcome(sub, "a", {}, JobState("1", "FAILED"))
    assert (a.status, a.reason, a.exit_code) == ("failed", "exit code 1: boom", 1)
    # Pending on a dependency that can never be met, or removed by Slurm: skipped.
    b = outcome(sub, "b", {"a": a}, JobState("2", "PENDING", "DependencyNeverSatisfied"))
    assert (b.status, b.reason) == ("skipped", "upstream a failed")
    assert outcome(sub, "c", {"b": b}, JobState("3", "CANCELLED")).reason == "upstream b skipped"
    assert outcome(sub, "b", {"a": a}, JobState("2", "PENDING", "Dependency")) is None
    # A job gone without a result is a failure that points at its log.
    lost = outcome(sub, "b", {}, JobState("2", "UNKNOWN"))
    assert lost.status == "failed" and str(sub.log_path("b")) in lost.reason
    sub.mark_cancelled()
    assert outcome(sub, "b", {}, JobState("2", "CANCELLED")).reason == "cancelled (brainwam cancel)"
    assert sub.downstream_jobs("a") == {"b": "2", "c": "3"}


class _FakeJob:
    job_id, restart = "7", 0


def test_requeue_budget_bounds_timeouts_not_preemptions(tmp_path, monkeypatch):
    sub = _submission(tmp_path)
    calls = []
    monkeypatch.setattr(slurm, "requeue", calls.append)
    preempted = StageResult("failed", reason="preempted", exit_code=75)
    left = {"s": 20}
    monkeypatch.setattr(slurm, "time_left_s", lambda job: left["s"])
    assert jobrun.classify(sub, "a", "7") == "timeout"  # 20 s left, lead 30
    for _ in range(2):
        assert jobrun.try_requeue(sub, "a", preempted, _FakeJob()) is None
    why = jobrun.try_requeue(sub, "a", preempted, _FakeJob())
    assert why == "2 requeues after a timeout already (limit 2): not requeued"
    left["s"] = 3000  # far from the limit
    assert jobrun.classify(sub, "a", "7") == "preempt"
    assert jobrun.try_requeue(sub, "a", preempted, _FakeJob()) is None
    assert calls == ["7", "7", "7"]
    assert [r["kind"] for r in sub.requeues("a")] == ["timeout", "timeout", "preempt"]
    sub.mark_cancelled()
    assert "cancelled" in jobrun.try_requeue(sub, "a", preempted, _FakeJob())
    assert len(calls) == 3


def test_spec_snapshot_round_trip(tmp_path):
    from pipeline.bind import bind
    from pipeline.spec import apply_overrides, parse_spec, read_spec_text

    source, text = read_spec_text("smoke")
    overrides = ["train.steps=12", "train.resources.nproc_per_node=1"]
    spec = parse_spec(source, text)
    apply_overrides(spec, overrides)
    store = Store(tmp_path / "store")
    sub = Submission.create(
        store,
        {
            "run_id": "r2",
            "created": 1.0,
            "stages": {},
            "spec": {"source": source, "key": spec_key(source), "text": text, "overrides": overrides},
            "force": [],
            "only": [],
            "downstream": [],
        },
    )
    sub.save()
    again = Submission.load(sub.dir).load_spec()
    assert again.source == "builtin:smoke"
    a, b = bind(spec), bind(again)
    assert {k: v.params for k, v in a.items()} == {k: v.params for k, v in b.items()}
    assert again.stages["train"].resources.nproc_per_node == 1
    assert Submission.latest(store, "builtin:smoke").run_id == "r2"
    assert spec_key("x.toml") == str(Path("x.toml").resolve())


def test_cli_without_slurm_says_so(cli, monkeypatch, tmp_path):
    empty = tmp_path / "bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    res = cli("run", "smoke", "--executor", "slurm")
    assert res.rc == 2 and res.err.count("\n") == 1
    assert "--executor slurm: Slurm client commands (sbatch, sinfo) are not installed" in res.err
    for command in ("status", "cancel"):
        res = cli(command, "smoke")
        assert res.rc == 2 and "no Slurm submission of this spec" in res.err
    res = cli("run", "smoke", "--executor", "nope")
    assert res.rc == 2 and "invalid choice" in res.err
