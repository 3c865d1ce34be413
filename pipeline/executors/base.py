"""The executor interface."""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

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
    on_spawn: Callable[[int], None] | None = None   # told the pid of each launched process

    def worker_command(self) -> list[str]:
        return ["-m", "pipeline.entry", "--context", str(self.context_path)]


class Executor(ABC):
    name: str = "?"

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
