"""Run smoke_train as a real torchrun job, the way the engine launches it."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.program import StageContext
from tests.plugins.bwfault import programs_env, wait_held
from tests.plugins.bwfault.faults import FAULT_PARAMS

SIGNALS = "SIGTERM,SIGINT,SIGHUP,SIGQUIT,SIGUSR2"
SEED = 7

# One parameter set for every run whose final weights are compared; the knobs that do
# not change the numbers (save cadence, a hold, fail_at_step) vary per test.
BASE = {"steps": 12, "batch_size": 8, "samples": 64, "hidden": 16, "save_every": 3, "lr": 0.02}


@dataclass
class Job:
    """One stage folder: context.json, out/, checkpoints/, logs."""

    root: Path
    proc: subprocess.Popen | None = None

    @property
    def ckpt(self) -> Path:
        return self.root / "checkpoints"

    @property
    def out(self) -> Path:
        return self.root / "out"

    @property
    def context(self) -> Path:
        return self.root / "context.json"

    @property
    def events(self) -> Path:
        """The hold's marker and release files."""
        return self.root / "events"

    def ctx(self, params: dict) -> StageContext:
        # smoke_train itself, or its fault-injection wrapper when a fault knob is given.
        program = "t_fault_smoke" if set(params) & set(FAULT_PARAMS) else "smoke_train"
        return StageContext("smoke", program, dict(params), SEED, {}, self.root, self.out, self.ckpt)

    def hold(self, step: int) -> dict:
        """Params that hold every rank at the start of `step` until released (or signalled)."""
        return {"hold_at_step": step, "hold_dir": str(self.events)}

    def wait_held(self, step: int, ranks: int = 2) -> None:
        try:
            wait_held(
                self.events, "smoke", step, ranks, proc=self.proc, timeout=60, describe=lambda: self.log_text()[-3000:]
            )
        except AssertionError:
            if self.proc.poll() is None:
                self.kill_group()
            raise

    def write(self, params: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        self.context.write_text(json.dumps(self.ctx({**BASE, **params}).to_json()))

    def start(self, params: dict, nproc: int = 2, max_restarts: int = 0) -> subprocess.Popen:
        self.write(params)
        shutil.rmtree(self.out, ignore_errors=True)  # the engine clears out/ per attempt
        self.ckpt.mkdir(parents=True, exist_ok=True)
        self.log = self.root / f"attempt-{len(list(self.root.glob('attempt-*.log'))) + 1}.log"
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nnodes",
            "1",
            "--nproc-per-node",
            str(nproc),
            "--max-restarts",
            str(max_restarts),
            "--monitor-interval",
            "0.2",
            "--signals-to-handle",
            SIGNALS,
            "--log-dir",
            str(self.root / "torchrun"),  # not a torchelastic_* folder in the temp dir
            "-m",
            "pipeline.entry",
            "--context",
            str(self.context),
        ]
        # TORCH_DISABLE_SHARE_RDZV_TCP_STORE: with the agent's shared store, a restarted
        # group can read the dead workers' gloo addresses (keys are not prefixed per
        # round) and hang or fail to connect; a store per round avoids that.
        env = {
            **os.environ,
            **programs_env(),
            "PYTHONUNBUFFERED": "1",
            "TORCH_ELASTIC_SHUTDOWN_TIMEOUT": "20",
            "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1",
        }
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        return self.proc

    def wait(self, timeout: float = 90) -> int:
        assert self.proc is not None
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill_group()
            raise

    def run(self, params: dict, nproc: int = 2, max_restarts: int = 0) -> int:
        self.start(params, nproc, max_restarts)
        return self.wait()

    def tree(self) -> list[int]:
        """torchrun and every process below it (workers run in sessions of their own)."""
        assert self.proc is not None
        return [self.proc.pid, *descendants(self.proc.pid)]

    def freeze(self) -> list[int]:
        pids = self.tree()
        for pid in pids:
            _signal(pid, signal.SIGSTOP)
        return pids

    def thaw(self, pids: list[int]) -> None:
        for pid in pids:
            _signal(pid, signal.SIGCONT)

    def run_here(self, params: dict) -> dict:
        """Run one rank in this process (what a 1-rank torchrun job does); returns the summary."""
        from stages.smoke_train import main

        shutil.rmtree(self.out, ignore_errors=True)
        return main(self.ctx({**BASE, **params}))

    def kill_group(self, pids: list[int] | None = None) -> None:
        """SIGKILL torchrun's process group and all its workers, as a node loss would."""
        assert self.proc is not None
        pids = pids or self.freeze()  # frozen first so nothing restarts or commits meanwhile
        _signal(-os.getpgid(self.proc.pid), signal.SIGKILL)
        for pid in pids:
            _signal(pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(_alive(pid) for pid in pids[1:]) and time.monotonic() < deadline:
            time.sleep(0.02)

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")

    def steps(self) -> list[int]:
        from artifacts.checkpoint import CheckpointManager

        return CheckpointManager(self.ckpt).complete_steps()

    def summary(self) -> dict:
        return json.loads((self.out / "run" / "summary.json").read_text())

    def progress(self) -> dict:
        return json.loads((self.root / "progress.json").read_text())

    def model_bytes(self) -> bytes:
        return (self.out / "model.safetensors").read_bytes()

    def clone(self, root: Path) -> Job:
        """A new stage folder holding a copy of this one's checkpoints."""
        shutil.copytree(self.ckpt, root / "checkpoints")
        return Job(root)


def descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _signal(pid: int, sig: int) -> None:
    try:
        if pid < 0:
            os.killpg(-pid, sig)
        else:
            os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"
