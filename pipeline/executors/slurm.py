"""Slurm: the batch script of a stage job, the Slurm commands, and the job-side executor.

The submit side (`pipeline.submission`) renders one batch script per stage from
`pipeline/executors/stage.sbatch.tmpl` and submits it with `sbatch --dependency=afterok:...`.
Inside the job, `pipeline.jobrun` runs the stage through `SrunExecutor`, which starts
one torchrun agent per node with `srun` and a c10d rendezvous on the allocation's first
node.  Plain sbatch/srun/scontrol/squeue/scancel are used, nothing else.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass
from importlib import resources as importlib_resources
from pathlib import Path
from string import Template

from base.errors import RunError, UserError
from pipeline.executors.base import FORWARDED_SIGNALS, Executor, StageJob, run_logged
from pipeline.spec import Resources

# Job states in which a job may still start or is running (squeue's long names).
LIVE_STATES = {
    "PENDING",
    "CONFIGURING",
    "RUNNING",
    "COMPLETING",
    "REQUEUED",
    "REQUEUE_HOLD",
    "REQUEUE_FED",
    "RESIZING",
    "SUSPENDED",
    "STAGE_OUT",
    "SIGNALING",
}
COMMAND_TIMEOUT_S = 60


class SlurmError(RunError):
    """A Slurm command failed for a reason that is not the user's input."""


def slurm_unavailable() -> str | None:
    """Why Slurm cannot be used from here, or None when a controller answers."""
    if shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        return "Slurm client commands (sbatch, sinfo) are not installed"
    try:
        out = subprocess.run(["sinfo", "-h", "-o", "%a"], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return "sinfo did not answer within 20 s"
    if out.returncode != 0:
        msg = (out.stderr.strip().splitlines() or ["no output"])[-1]
        return f"no Slurm controller answers (sinfo: {msg})"
    if "up" not in out.stdout.split():
        return "Slurm answers but has no partition that is up"
    return None


def _run(cmd: list[str], what: str) -> str:
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S)
    except FileNotFoundError:
        raise SlurmError(f"{what}: {cmd[0]} not found (is Slurm installed here?)") from None
    except subprocess.TimeoutExpired:
        raise SlurmError(f"{what}: {cmd[0]} gave no answer in {COMMAND_TIMEOUT_S} s") from None
    if out.returncode != 0:
        msg = " ".join(out.stderr.split()) or f"exit code {out.returncode}"
        raise SlurmError(f"{what}: {msg}")
    return out.stdout


# -- the batch script -------------------------------------------------------------------


def default_signal_lead(resources: Resources) -> int:
    """Seconds before the time limit at which the job is warned (SIGUSR2) to save:
    a tenth of the limit, at least 10 s, at most 300 s (a large model's collective
    save on a shared filesystem can take minutes)."""
    return max(10, min(300, resources.time_limit_s() // 10))


def sbatch_directives(resources: Resources, *, job_name: str, output: Path, chdir: Path, signal_lead: int) -> list[str]:
    """The `#SBATCH` lines for a stage with these resources."""
    r = resources
    lines = [
        f"--job-name={job_name}",
        f"--nodes={r.nodes}",
        "--ntasks-per-node=1",
        f"--cpus-per-task={r.cpus_per_node()}",
        f"--time={r.time_limit}",
        # The warning reaches the job steps (torchrun agents), which forward it to the ranks.
        f"--signal=USR2@{signal_lead}",
        "--requeue",
        "--open-mode=append",
        f"--output={output}",
        f"--chdir={chdir}",
        "--export=ALL",
        # A dependent whose upstream failed is removed instead of pending forever.
        "--kill-on-invalid-dep=yes",
    ]
    if r.gpus_per_node:
        lines.append(f"--gpus-per-node={r.gpus_per_node}")
    for key, flag in (("mem", "--mem"), ("partition", "--partition"), ("account", "--account"), ("qos", "--qos")):
        value = getattr(r, key)
        if value:
            lines.append(f"{flag}={value}")
    return [f"#SBATCH {line}" for line in lines]


def template_text() -> str:
    return importlib_resources.files("pipeline.executors").joinpath("stage.sbatch.tmpl").read_text()


def render_script(
    resources: Resources,
    *,
    job_name: str,
    output: Path,
    chdir: Path,
    signal_lead: int,
    store: Path,
    run_dir: Path,
    stage: str,
    python: str = sys.executable,
    setup: str = "",
) -> str:
    """The batch script of one stage job (see pipeline/executors/stage.sbatch.tmpl)."""
    directives = sbatch_directives(resources, job_name=job_name, output=output, chdir=chdir, signal_lead=signal_lead)
    return Template(template_text()).substitute(
        directives="\n".join(directives),
        setup=setup,
        python=shlex.quote(python),
        store=shlex.quote(str(store)),
        run_dir=shlex.quote(str(run_dir)),
        stage=shlex.quote(stage),
    )


def site_setup() -> str:
    """Shell lines sourced by every job before the stage runs ($BRAINWAM_SLURM_SETUP
    names a file: module loads, NCCL settings)."""
    path = os.environ.get("BRAINWAM_SLURM_SETUP")
    if not path:
        return ""
    if not Path(path).is_file():
        raise UserError(f"$BRAINWAM_SLURM_SETUP: {path}: no such file")
    return f"source {shlex.quote(str(Path(path).resolve()))}"


def site_sbatch_args() -> list[str]:
    """Extra sbatch flags for every job ($BRAINWAM_SLURM_SBATCH_ARGS, shell words)."""
    return shlex.split(os.environ.get("BRAINWAM_SLURM_SBATCH_ARGS", ""))


# -- Slurm commands ---------------------------------------------------------------------


def dependency_arg(job_ids: list[str]) -> list[str]:
    return [f"--dependency=afterok:{':'.join(job_ids)}"] if job_ids else []


def sbatch(script: Path, depends_on: list[str], extra: list[str] | None = None) -> str:
    """Submit a batch script; returns the job id."""
    cmd = ["sbatch", "--parsable", *dependency_arg(depends_on), *(extra or []), str(script)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S)
    except FileNotFoundError:
        raise UserError("--executor slurm: sbatch not found (is Slurm installed here?)") from None
    except subprocess.TimeoutExpired:
        raise SlurmError(f"sbatch {script}: no answer in {COMMAND_TIMEOUT_S} s") from None
    if out.returncode != 0:
        # Rejections (unknown partition, account, too many GPUs) are the spec's doing.
        msg = " ".join(out.stderr.split()) or f"exit code {out.returncode}"
        raise UserError(f"sbatch {script.name}: {msg}")
    job_id = out.stdout.strip().split(";")[0]
    if not re.fullmatch(r"\d+", job_id):
        raise SlurmError(f"sbatch {script.name}: unexpected answer {out.stdout.strip()!r}")
    return job_id


@dataclass
class JobState:
    job_id: str
    state: str  # PENDING, RUNNING, COMPLETED, FAILED, CANCELLED, TIMEOUT, ... or UNKNOWN
    reason: str = ""
    exit_code: str = ""
    restarts: int = 0

    @property
    def live(self) -> bool:
        return self.state in LIVE_STATES


def _parse_scontrol(text: str) -> dict[str, str]:
    fields = {}
    for token in text.split():
        key, sep, value = token.partition("=")
        if sep:
            fields[key] = value
    return fields


def job_states(job_ids: list[str]) -> dict[str, JobState]:
    """Current state of each job; a job the controller no longer knows is UNKNOWN."""
    out: dict[str, JobState] = {}
    for job_id in job_ids:
        res = subprocess.run(
            ["scontrol", "-o", "show", "job", job_id], capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S
        )
        if res.returncode != 0 or not res.stdout.strip():
            out[job_id] = JobState(job_id, "UNKNOWN", "not known to the controller")
            continue
        f = _parse_scontrol(res.stdout.splitlines()[0])
        out[job_id] = JobState(
            job_id,
            f.get("JobState", "UNKNOWN"),
            f.get("Reason", ""),
            f.get("ExitCode", ""),
            int(f.get("Restarts", "0") or 0),
        )
    return out


def time_left_s(job_id: str) -> int | None:
    """Seconds until the job's time limit (None when unknown or unlimited)."""
    try:
        text = _run(["squeue", "-h", "-j", job_id, "-o", "%L"], f"squeue -j {job_id}").strip()
    except SlurmError:
        return None
    return parse_duration(text)


def parse_duration(text: str) -> int | None:
    """Slurm's [D-][HH:]MM:SS (as squeue prints it) in seconds; None for INVALID/UNLIMITED."""
    m = re.fullmatch(r"(?:(\d+)-)?(?:(\d+):)?(\d+):(\d+)", text.strip())
    if not m:
        return None
    d, h, mnt, s = (int(g) if g else 0 for g in m.groups())
    return ((d * 24 + h) * 60 + mnt) * 60 + s


def scancel(job_ids: list[str], sig: str | None = None) -> None:
    if not job_ids:
        return
    cmd = ["scancel", *([f"--signal={sig}"] if sig else []), *job_ids]
    subprocess.run(cmd, capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S)


def requeue(job_id: str) -> None:
    _run(["scontrol", "requeue", job_id], f"scontrol requeue {job_id}")


def allocation_hosts() -> list[str]:
    """The hosts of the current allocation, first one first."""
    nodelist = os.environ.get("SLURM_JOB_NODELIST") or os.environ.get("SLURM_NODELIST")
    if not nodelist:
        return [socket.gethostname()]
    return _run(["scontrol", "show", "hostnames", nodelist], "scontrol show hostnames").split()


def failed_nodes(nodes: list[str]) -> dict[str, str]:
    """Which of these nodes the controller holds DOWN, failed or not responding, each
    with its state and reason (`down*: Not responding`); {} when it cannot say."""
    if not nodes:
        return {}
    try:
        text = _run(["sinfo", "-h", "-N", "-n", ",".join(nodes), "-o", "%N|%T|%E"], "sinfo -n")
    except SlurmError:
        return {}
    out = {}
    for line in text.splitlines():
        name, _, rest = line.partition("|")
        state, _, reason = rest.partition("|")
        # A trailing * is "not responding"; DOWN and FAIL(ING) take the node's jobs.
        if state.endswith("*") or state.rstrip("*").startswith(("down", "fail")):
            out[name] = state + (f": {reason}" if reason and reason != "none" else "")
    return out


def free_port() -> int:
    """A free TCP port on this host (the job script runs on the allocation's first
    node, which is where the c10d rendezvous store listens)."""
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


# -- the job-side executor --------------------------------------------------------------


class SrunExecutor(Executor):
    """Runs a stage attempt inside a Slurm allocation:

        srun --nodes N --ntasks-per-node 1 torchrun --nnodes N --nproc-per-node P
             --rdzv-backend c10d --rdzv-endpoint HEAD:PORT --rdzv-id JOB-RESTART
             --signals-to-handle ...,SIGUSR2 -m pipeline.entry --context F

    The rendezvous id includes the restart count so ranks of an earlier attempt can
    never join a later one.
    """

    name = "slurm"
    launcher = "srun step"

    def __init__(self, head: str | None = None, port: int | None = None):
        self.head = head
        self.port = port
        self.forward = signal.SIGTERM  # what to send srun when asked to stop
        self.job_id = os.environ.get("SLURM_JOB_ID", "")
        self.restart = int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0)

    def command(self, job: StageJob) -> list[str]:
        r = job.resources
        # By name: every node must resolve it to an address the others reach.
        head = self.head or allocation_hosts()[0]
        port = self.port or free_port()
        return [
            "srun",
            f"--nodes={r.nodes}",
            f"--ntasks={r.nodes}",
            "--ntasks-per-node=1",
            f"--cpus-per-task={r.cpus_per_node()}",
            # Stated again for the step: it does not inherit the job's GPUs everywhere.
            *([f"--gpus-per-node={r.gpus_per_node}"] if r.gpus_per_node else []),
            "--kill-on-bad-exit=1",
            "--unbuffered",
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nnodes",
            str(r.nodes),
            "--nproc-per-node",
            str(r.nproc_per_node),
            "--rdzv-backend",
            "c10d",
            "--rdzv-endpoint",
            f"{head}:{port}",
            "--rdzv-id",
            f"{self.job_id or 'local'}-{self.restart}",
            "--max-restarts",
            str(r.max_restarts),
            "--signals-to-handle",
            FORWARDED_SIGNALS,
            "--log-dir",
            str(job.launcher_log_dir()),
            *job.worker_command(),
        ]

    def attempt_info(self) -> dict:
        return {
            "slurm_job_id": self.job_id,
            "slurm_restart_count": self.restart,
            "nodes": os.environ.get("SLURM_JOB_NODELIST", ""),
        }

    def run(self, job: StageJob, stop: threading.Event) -> int:
        # srun forwards the signal to every torchrun agent, which forwards it to its ranks.
        return run_logged(self.command(job), job, stop, self.forward, echo=True)
