"""The executor interface."""

from __future__ import annotations

import os
import shlex
import subprocess
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.spec import Resources

# torchrun forwards these to the workers; SIGUSR2 is the preemption warning
# (without it in the list the agent dies on SIGUSR2 and orphans the workers).
FORWARDED_SIGNALS = "SIGTERM,SIGINT,SIGHUP,SIGQUIT,SIGUSR2"


@dataclass
class StageJob:
    stage: str
    fingerprint: str
    work_dir: Path
    context_path: Path
    log_path: Path
    resources: Resources
    attempt: int
    env: dict[str, str] = field(default_factory=dict)
    on_spawn: Callable[[int], None] | None = None  # told the pid of each launched process

    def worker_command(self) -> list[str]:
        return ["-m", "pipeline.entry", "--context", str(self.context_path)]

    def launcher_log_dir(self) -> Path:
        """Where torchrun keeps its per-rank folders (and a failed rank's error file): beside
        the attempt's log, in the stage's own work directory.  Left to itself torchrun
        makes a `torchelastic_*` folder in the system's temp directory at every launch
        and never removes it."""
        return self.log_path.with_suffix(".torchrun")


class Executor(ABC):
    name: str = "?"
    launcher: str = "launcher"  # what starts the ranks, as failure reasons name it

    @abstractmethod
    def run(self, job: StageJob, stop: threading.Event) -> int:
        """Run one attempt to completion and return its exit code.

        When `stop` is set the executor asks the stage to save and exit (SIGTERM), so
        that a rerun resumes from that checkpoint.
        """

    def attempt_info(self) -> dict:
        """Extra fields for the attempt record (a Slurm job id, its restart count)."""
        return {}

    def slots(self) -> int:
        """How many worker processes may run at once (stages are packed into these)."""
        return 1 << 30


def worker_env(job: StageJob) -> dict[str, str]:
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        # A restarted worker group must not reuse the agent's store: in torch 2.13
        # it can read the dead workers' gloo addresses and hang or refuse.
        "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1",
    }
    # A rank uses its share of the stage's CPUs, as the stages are packed by them: left
    # alone, a 1-rank stage's torch takes every core, and two such stages side by side
    # spin against each other at a tenth of the speed.  A user's OMP_NUM_THREADS wins.
    env.setdefault("OMP_NUM_THREADS", str(job.resources.rank_threads()))
    return {**env, **job.env}


def run_logged(cmd: list[str], job: StageJob, stop: threading.Event, stop_signal: int, echo: bool = False) -> int:
    """Run `cmd` in its own session with output appended to the attempt's log; when
    `stop` is set, send `stop_signal` once (the launcher forwards it to the ranks, which
    save at the next step boundary and exit "preempted")."""
    job.log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(job.log_path, "ab") as log:
        if echo:
            log.write(f"+ {shlex.join(cmd)}\n".encode())
            log.flush()
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=worker_env(job), cwd=os.getcwd(), start_new_session=True
        )
        if job.on_spawn:
            job.on_spawn(proc.pid)
        signalled = False
        while True:
            try:
                return proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass
            if stop.is_set() and not signalled:
                proc.send_signal(stop_signal)
                signalled = True
