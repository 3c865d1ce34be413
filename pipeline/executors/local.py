"""Run a stage on this machine under torchrun (c10d rendezvous on a free local port)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

from pipeline.executors.base import FORWARDED_SIGNALS, Executor, StageJob


class LocalExecutor(Executor):
    name = "local"

    def __init__(self, slots: int | None = None):
        env_slots = os.environ.get("BRAINWAM_LOCAL_SLOTS")
        self._slots = slots or (int(env_slots) if env_slots else (os.cpu_count() or 1))

    def slots(self) -> int:
        return self._slots

    def command(self, job: StageJob) -> list[str]:
        r = job.resources
        return [
            sys.executable, "-m", "torch.distributed.run",
            "--standalone", "--nnodes", "1",
            "--nproc-per-node", str(r.nproc_per_node),
            "--max-restarts", str(r.max_restarts),
            "--signals-to-handle", FORWARDED_SIGNALS,
            *job.worker_command(),
        ]

    def run(self, job: StageJob, stop: threading.Event) -> int:
        env = {**os.environ, "PYTHONUNBUFFERED": "1",
               # A restarted worker group must not reuse the agent's store: in torch
               # 2.13 it can read the dead workers' gloo addresses and hang or refuse.
               "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1", **job.env}
        job.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(job.log_path, "ab") as log:
            proc = subprocess.Popen(self.command(job), stdout=log, stderr=subprocess.STDOUT,
                                    env=env, cwd=os.getcwd(), start_new_session=True)
            if job.on_spawn:
                job.on_spawn(proc.pid)
            signalled = False
            while True:
                try:
                    return proc.wait(timeout=0.2)
                except subprocess.TimeoutExpired:
                    pass
                if stop.is_set() and not signalled:
                    # torchrun forwards SIGTERM; the trainer saves and exits "preempted".
                    proc.send_signal(signal.SIGTERM)
                    signalled = True
