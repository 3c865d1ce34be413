"""The run ledger, read back: `STORE/runs/<run-id>.json`, which the engine rewrites as
each stage starts and ends (pipeline/engine.py), says what a local run covered, what it
is running and how each stage ended.  `brainwam status SPEC` answers from the latest
ledger of SPEC when that run is newer than its latest Slurm submission.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

from artifacts.locks import process_alive


def spec_key(source: str) -> str:
    """What identifies "the same pipeline" for status and cancel: a built-in name, or
    the spec file's absolute path."""
    return source if source.startswith("builtin:") else str(Path(source).resolve())


def latest_run(runs_dir: Path, key: str) -> dict | None:
    """The newest ledger of a local run of the spec `key` (by start time), with its
    path, or None."""
    best = None
    for path in sorted(Path(runs_dir).glob("*.json")):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # a torn ledger of a crash: another run's, or none
        if not isinstance(data, dict) or not data.get("spec") or data.get("executor") == "slurm":
            continue  # a Slurm run's ledger: its submission tells more (pipeline/submission.py)
        if (data.get("spec_key") or spec_key(data["spec"])) != key:
            continue
        data["_path"], data["_started"] = str(path), data.get("started") or data.get("time") or 0.0
        if best is None or data["_started"] > best["_started"]:
            best = data
    return best


def run_state(data: dict) -> str:
    """finished | stopped (SIGNAL) | running | ended without finishing (the engine died)."""
    if data.get("finished"):
        return f"stopped ({data['stop_signal']})" if data.get("stop_signal") else "finished"
    if data.get("host") != socket.gethostname():
        return f"running on {data.get('host')} (not finished)"
    if process_alive(data):
        return f"stopping ({data['stop_signal']})" if data.get("stop_signal") else "running"
    return f"ended without finishing (engine pid {data.get('pid')} dead)"


def local_status(data: dict) -> dict:
    """Each stage of a local run as `brainwam status` tells it: its state (done,
    running, pending: not started yet, not run: the run ended first) and result."""
    state = run_state(data)
    live = state.startswith(("running", "stopping"))
    results = data.get("stages") or {}
    running = set(data.get("running") or ())
    names = list(data.get("planned") or ()) or list(results)
    names += [n for n in results if n not in names]
    stages = {}
    for name in names:
        res = results.get(name)
        if res is not None:
            st = "done"
        elif name in running and live:
            st = "running"
        else:
            st = "pending" if live else "not run"
        stages[name] = {
            "state": st,
            "status": res["status"] if res else st,
            "artifact": res.get("artifact") if res else None,
            "reason": res.get("reason", "") if res else "",
            "resumed_from_step": res.get("resumed_from_step") if res else None,
        }
    return {
        "run_id": data.get("run_id"),
        "spec": data.get("spec"),
        "executor": data.get("executor", "local"),
        "ledger": data.get("_path"),
        "host": data.get("host"),
        "pid": data.get("pid"),
        "state": state,
        "stages": stages,
    }
