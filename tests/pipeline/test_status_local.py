"""`brainwam status SPEC` answers for local runs too: the latest run of SPEC as its
ledger in STORE/runs records it (each stage's state and result, and whether the run
finished, was stopped, still runs or lost its engine)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from artifacts.locks import identity
from artifacts.store import Store
from pipeline.ledger import spec_key

SPEC = """
[pipeline]
name = "st"
seed = 1

[stages.a]
program = "t_echo"
params = { value = 2 }

[stages.b]
program = "t_echo"
inputs = { src = "a" }
params = { value = 3 }
"""


def ledger(store: Path, spec: Path, run_id: str, **fields) -> None:
    """A ledger as pipeline/engine.py writes it."""
    record = {
        "run_id": run_id,
        "spec": str(spec),
        "spec_key": spec_key(str(spec)),
        "executor": "local",
        **identity(),
        "finished": False,
        "started": time.time(),
        "time": time.time(),
        "stop_signal": None,
        "planned": ["a", "b"],
        "running": [],
        "stages": {},
        **fields,
    }
    Store(store).runs_dir.joinpath(f"{run_id}.json").write_text(json.dumps(record))


def test_a_running_local_run(tmp_path, cli):
    spec = tmp_path / "st.toml"
    spec.write_text(SPEC)
    ran = {"status": "ran", "artifact": "a-1", "reason": "new", "resumed_from_step": None}
    ledger(cli.store, spec, "r1", running=["b"], stages={"a": ran})  # the engine: this live process
    res = cli("status", spec, "--json")
    assert res.rc == 0, res.err
    report = res.json()
    assert (report["run_id"], report["executor"], report["state"]) == ("r1", "local", "running")
    assert report["stages"]["a"] == {**ran, "state": "done"}
    assert (report["stages"]["b"]["state"], report["stages"]["b"]["status"]) == ("running", "running")
    text = cli("status", spec)
    assert text.rc == 0 and text.out.splitlines()[0].endswith(": running"), text.out
    assert text.out.splitlines()[1].split()[:4] == ["a", "done", "ran", "a-1"]


def test_the_latest_run_counts_and_a_dead_engine_is_named(tmp_path, cli):
    spec = tmp_path / "st.toml"
    spec.write_text(SPEC)
    ledger(cli.store, spec, "old", started=1.0, finished=True)
    # The newest run's engine died (its pid's start time is not the one recorded).
    ledger(cli.store, spec, "new", start_time=identity()["start_time"] + 1, running=["a"])
    report = cli("status", spec, "--json").json()
    assert report["run_id"] == "new"
    assert report["state"] == f"ended without finishing (engine pid {identity()['pid']} dead)"
    assert {n: s["state"] for n, s in report["stages"].items()} == {"a": "not run", "b": "not run"}


def test_a_stopped_run(tmp_path, cli):
    spec = tmp_path / "st.toml"
    spec.write_text(SPEC)
    stopped = {"status": "stopped", "artifact": None, "reason": "stopped at step 9 (SIGINT); rerun to resume"}
    skipped = {"status": "skipped", "artifact": None, "reason": "upstream a stopped"}
    ledger(cli.store, spec, "r", finished=True, stop_signal="SIGINT", stages={"a": stopped, "b": skipped})
    res = cli("status", spec)
    assert res.rc == 0, res.err
    lines = res.out.splitlines()
    assert lines[0].endswith(": stopped (SIGINT)")
    assert lines[1].split() == "a done stopped - stopped at step 9 (SIGINT); rerun to resume".split()


def test_another_specs_run_is_not_this_ones(tmp_path, cli):
    spec, other = tmp_path / "st.toml", tmp_path / "other.toml"
    spec.write_text(SPEC)
    ledger(cli.store, other, "r")
    res = cli("status", spec)
    assert res.rc == 2 and "no Slurm submission of this spec, nor a local run of it" in res.err


@pytest.mark.process
def test_status_after_a_local_run(tmp_path, cli, plugins):
    spec = tmp_path / "st.toml"
    spec.write_text(SPEC)
    run = cli("run", spec, "--json", "--set", "b.fail=true")
    assert run.rc == 2
    res = cli("status", spec, "--json")
    assert res.rc == 0, res.err
    report = res.json()
    assert report["state"] == "finished" and report["executor"] == "local"
    a, b = report["stages"]["a"], report["stages"]["b"]
    assert (a["state"], a["status"], a["artifact"]) == ("done", "ran", run.json()["stages"]["a"]["artifact"])
    assert (b["state"], b["status"]) == ("done", "failed") and "told to fail" in b["reason"]
    assert b["reason"] == run.json()["stages"]["b"]["reason"]
