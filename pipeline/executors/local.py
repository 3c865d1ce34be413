"""Run a stage on this machine under torchrun (c10d rendezvous on a free local port)."""

from __future__ import annotations

import os
import signal
import sys
import threading

from pipeline.executors.base import FORWARDED_SIGNALS, Executor, StageJob, run_logged


class LocalExecutor(Executor):
    name = "local"
    launcher = "torchrun agent"

    def __init__(self, slots: int | None = None):
        env_slots = os.environ.get("BRAINWAM_LOCAL_SLOTS")
        self._slots = slots or (int(env_slots) if env_slots else (os.cpu_count() or 1))

    def slots(self) -> int:
        return self._slots

    def command(self, job: StageJob) -> list[str]:
        r = job.resources
        return [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nnodes",
            "1",
            "--nproc-per-node",
            str(r.nproc_per_node),
            "--max-restarts",
            str(r.max_restarts),
            "--signals-to-handle",
            FORWARDED_SIGNALS,
            "--log-dir",
            str(job.launcher_log_dir()),
            *job.worker_command(),
        ]

    def run(self, job: StageJob, stop: threading.Event) -> int:
        # torchrun forwards SIGTERM to the ranks.
        return run_logged(self.command(job), job, stop, signal.SIGTERM)
