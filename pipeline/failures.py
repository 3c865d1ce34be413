"""Why a stage attempt failed, read from what its launcher left behind.

torchrun exits 1 whatever its ranks did; the story is in the attempt's log (torchrun's
"Root Cause" block, the ranks' `[rankN]:`-prefixed tracebacks, srun's task messages)
and in the last state rank 0 wrote to progress.json.  `diagnose` turns those into one
`Failure`: the exit code, the rank and host that failed first, the signal or the
exception's last line, and the log's path.
"""

from __future__ import annotations

import json
import re
import signal
from dataclasses import dataclass
from pathlib import Path

from pipeline.program import EXIT_HALTED, EXIT_PREEMPTED

# A worker's own exception line, possibly behind torch's "[rank1]: " prefix.
_RANK_PREFIX = re.compile(r"^\[rank(\d+)\]:\s?")
_EXCEPTION = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt|Exit): \S")
# The fields of torchrun's failure summary (the block under "Root Cause").
_FIELD = re.compile(r"^\s+(time|host|rank|exitcode|error_file|traceback)\s*:\s*(.*)$")
# srun's word for a task that died: "srun: error: node2: task 1: Killed".
_SRUN_TASK = re.compile(r"^srun: error: (\S+): tasks? ([\d,-]+): (.+)$")


@dataclass
class Failure:
    exit_code: int
    log: Path
    rank: int | None = None
    host: str | None = None
    signal: str | None = None
    detail: str = ""  # the exception's last line, or what the stage said
    who: str = "rank"  # what died: a rank, or the launcher (torchrun agent, srun)

    def reason(self) -> str:
        if self.exit_code == EXIT_PREEMPTED:
            return f"preempted: {self.detail or 'saved a checkpoint'}; rerun to resume"
        if self.exit_code == EXIT_HALTED:
            return self.detail or "the stage halted itself; last good checkpoint kept"
        where = ""
        if self.who == "rank" and self.rank is not None:
            where = f"rank {self.rank}" + (f" on {self.host}" if self.host else "") + ": "
        elif self.who != "rank":
            where = f"{self.who}" + (f" on {self.host}" if self.host else "") + ": "
        what = f"killed by {self.signal}" if self.signal else ""
        if self.detail:
            what = f"{what}; {self.detail}" if what else self.detail
        return f"exit code {self.exit_code}: {where}{what or 'no message'} (log: {self.log})"

    def to_json(self) -> dict:
        return {
            "exit_code": self.exit_code,
            "rank": self.rank,
            "host": self.host,
            "signal": self.signal,
            "detail": self.detail,
            "who": self.who,
            "log": str(self.log),
        }


def signal_name(code: int) -> str | None:
    """SIGKILL for -9 (a Popen return code) and for 137 (a shell's 128 + 9)."""
    number = -code if code < 0 else code - 128 if 128 < code < 128 + 65 else None
    if number is None:
        return None
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def diagnose(launcher_rc: int, log_path: Path, progress_path: Path, *, launcher: str, stopping: bool) -> Failure:
    """What failed in an attempt whose launcher (torchrun, srun) returned `launcher_rc`
    (non-zero).  `stopping`: the engine had asked the stage to stop."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except FileNotFoundError:
        lines = []
    progress = _read_json(progress_path)
    root = _root_cause(lines)
    final_code = progress.get("exit_code") if progress.get("state") not in (None, "running") else None

    if final_code is not None:  # rank 0 said how it ended (preempted, non-finite, failed)
        failure = Failure(int(final_code), log_path, rank=0, detail=progress.get("message") or "")
        if failure.exit_code not in (EXIT_PREEMPTED, EXIT_HALTED) and not failure.detail:
            failure.detail = _exception(lines, 0)
        return failure
    if root:
        code = _int(root.get("exitcode"), launcher_rc)
        rank = _int(root.get("rank"), None)
        failure = Failure(
            code, log_path, rank=rank, host=root.get("host"), signal=signal_name(code) if code < 0 else None
        )
        failure.detail = _stage_error(lines) or _exception(lines, rank)
        return failure
    srun = _srun_task(lines)
    launcher_signal = signal_name(launcher_rc)
    if launcher_signal or srun:
        # The launcher itself died (an OOM killer, a lost node): its ranks die with it.
        host, said = srun if srun else (None, "")
        failure = Failure(launcher_rc, log_path, host=host, who=launcher)
        failure.signal = launcher_signal or _signal_in(said)
        failure.detail = _exception(lines, None) or ("" if failure.signal else said)
        if stopping and not _started(progress):
            failure.detail = "stopped during start-up, before the stage reported progress"
        return failure
    failure = Failure(launcher_rc, log_path, detail=_stage_error(lines) or _exception(lines, None))
    if stopping and not _started(progress) and not failure.detail:
        failure.detail = "stopped during start-up, before the stage reported progress"
    elif not failure.detail:
        failure.who, failure.detail = launcher, _last_line(lines)
    return failure


def _root_cause(lines: list[str]) -> dict[str, str]:
    """The fields of torchrun's "Root Cause (first observed failure)" entry."""
    for i, line in enumerate(lines):
        if line.startswith("Root Cause"):
            fields = {}
            for later in lines[i + 1 :]:
                m = _FIELD.match(later)
                if m:
                    fields[m.group(1)] = m.group(2).strip()
                elif later.startswith("===="):
                    break
            # "1 (local_rank: 1)" -> "1"; "-9 (pid: 123)  (SIGKILL)" -> "-9"
            return {k: v.split()[0] if k in ("rank", "exitcode") and v else v for k, v in fields.items()}
    return {}


def _exception(lines: list[str], rank: int | None) -> str:
    """The last exception line a worker printed (`rank`'s own first, then anyone's),
    never the launcher's ChildFailedError."""
    fallback = ""
    for line in reversed(lines):
        m = _RANK_PREFIX.match(line)
        text = line[m.end() :] if m else line
        if not _EXCEPTION.match(text) or "ChildFailedError" in text:
            continue
        if rank is None or (m and int(m.group(1)) == rank):
            return text.strip()
        fallback = fallback or text.strip()
    return fallback


def _stage_error(lines: list[str]) -> str:
    """A stage's own one-line error ("error: stage x: ...", see pipeline/entry.py)."""
    for line in reversed(lines):
        m = _RANK_PREFIX.match(line)
        text = line[m.end() :] if m else line
        if text.startswith("error:"):
            return text[len("error:") :].strip()
    return ""


def _srun_task(lines: list[str]) -> tuple[str, str] | None:
    for line in reversed(lines):
        m = _SRUN_TASK.match(line)
        if m:
            return m.group(1), m.group(3).strip()
    return None


def _signal_in(text: str) -> str | None:
    return {"Killed": "SIGKILL", "Terminated": "SIGTERM"}.get(text.strip())


def _started(progress: dict) -> bool:
    return bool(progress)


def _last_line(lines: list[str]) -> str:
    return next((ln.strip() for ln in reversed(lines) if ln.strip()), "")


def _int(text: str | None, default):
    try:
        return int(text) if text is not None else default
    except ValueError:
        return default


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return {}
