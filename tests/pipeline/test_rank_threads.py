"""Each rank the local executor starts uses its share of the stage's CPUs, not every core:
the engine packs stages by their CPUs, and two 1-rank stages whose torch each took every
core would spin against each other.  A user's OMP_NUM_THREADS wins."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.executors.base import StageJob
from pipeline.executors.local import LocalExecutor
from pipeline.spec import Resources

# torch uses at most one thread per core, so the counts asked for stay within CI's two.
SCRIPT = "import os, torch\nprint('threads', os.environ['LOCAL_RANK'], torch.get_num_threads(), flush=True)\n"


@dataclass
class ScriptJob(StageJob):
    """A job whose ranks run `script` instead of a stage program."""

    script: Path | None = None

    def worker_command(self) -> list[str]:
        return [str(self.script)]


def _threads_per_rank(tmp_path: Path, name: str, resources: Resources) -> list[int]:
    script = tmp_path / "threads.py"
    script.write_text(SCRIPT)
    job = ScriptJob(
        stage=name,
        fingerprint="0",
        work_dir=tmp_path,
        context_path=tmp_path / "unused.json",
        log_path=tmp_path / f"{name}.log",
        resources=resources,
        attempt=1,
        script=script,
    )
    assert LocalExecutor(slots=2).run(job, threading.Event()) == 0, job.log_path.read_text()[-2000:]
    lines = [line.split() for line in job.log_path.read_text().splitlines() if line.startswith("threads ")]
    return [int(threads) for _, _, threads in sorted(lines)]


def test_cpus_and_threads_follow_the_resources():
    assert (Resources().cpus_per_node(), Resources().rank_threads()) == (1, 1)
    assert Resources(nproc_per_node=2).rank_threads() == 1
    assert Resources(nproc_per_node=1, cpus_per_task=8).rank_threads() == 8
    assert Resources(nproc_per_node=8, cpus_per_task=64).rank_threads() == 8
    assert Resources(nproc_per_node=2, cpus_per_task=3).rank_threads() == 1  # a whole share each


@pytest.mark.process
def test_a_one_rank_stage_uses_one_thread_unless_it_holds_more_cpus(tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert _threads_per_rank(tmp_path, "one", Resources(nproc_per_node=1)) == [1]
    assert _threads_per_rank(tmp_path, "wide", Resources(nproc_per_node=1, cpus_per_task=2)) == [2]
    assert _threads_per_rank(tmp_path, "two", Resources(nproc_per_node=2, cpus_per_task=4)) == [2, 2]


@pytest.mark.process
def test_the_users_omp_num_threads_wins(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert _threads_per_rank(tmp_path, "user", Resources(nproc_per_node=1)) == [2]
