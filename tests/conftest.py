"""Shared fixtures: the `brainwam` CLI in-process and as a real subprocess; the markers.

Every test is `unit` unless marked `process` (it starts processes: torchrun, the CLI,
DataLoader workers, Slurm jobs).  `bash ops/test.sh -m unit` is the fast loop.  A unit
test that starts a process fails at once, naming the marker it needs, so the split stays
true as tests change."""

from __future__ import annotations

import json
import multiprocessing.process
import os
import signal
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# The test workers and every process they start share the machine's cores: one intra-op
# thread each, as torchrun gives its ranks when it starts more than one.  Set before any
# test module imports torch.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@dataclass
class Result:
    rc: int
    out: str
    err: str

    def json(self):
        return json.loads(self.out)


@pytest.fixture
def cli(capsys, tmp_path):
    """Run `brainwam ARGS` in this process (fast); `--store` defaults to a temp store."""
    from pipeline.cli import main

    store = tmp_path / "store"

    def run(*args: str, store_dir: Path | None = None) -> Result:
        saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2)}
        argv = [*map(str, args)]
        if "--store" not in argv and argv and argv[0] not in ("world", "params"):
            argv += ["--store", str(store_dir or store)]
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else 2
        finally:
            for s, h in saved.items():
                signal.signal(s, h)
        captured = capsys.readouterr()
        return Result(rc, captured.out, captured.err)

    run.store = store
    return run


def run_cli_process(args: list[str], env: dict | None = None, timeout: float = 300) -> Result:
    """Run `python -m pipeline.cli ARGS` as a real process."""
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        env={**os.environ, **(env or {})},
    )
    return Result(proc.returncode, proc.stdout, proc.stderr)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("process") is None:
            item.add_marker(pytest.mark.unit)
    if hasattr(config, "workerinput"):  # a pytest-xdist worker (ops/test.sh runs -n auto)
        schedule_for_workers(items)


def shared_scope(item: pytest.Item) -> str:
    """The folder whose session fixture the test uses (the Slurm clusters, the training
    run, the caches): its tests run in one worker, so each fixture is built once and the
    Slurm tests never overlap.  Otherwise its module: module fixtures are built once too.
    (`_fixtureinfo` is pytest's; pytest is pinned in pyproject.toml.)"""
    for defs in item._fixtureinfo.name2fixturedefs.values():
        for fixturedef in defs:
            if fixturedef.scope == "session" and fixturedef.baseid:
                return fixturedef.baseid
    return item.nodeid.split("::")[0]


def schedule_for_workers(items: list[pytest.Item]) -> None:
    """Group the tests for `--dist loadgroup` and put the groups with the most process
    tests (by far the slowest) first, so no long group starts last."""
    scope = {item: shared_scope(item) for item in items}
    weight = Counter(scope[item] for item in items if item.get_closest_marker("process"))
    for item in items:
        item.add_marker(pytest.mark.xdist_group(scope[item]))
    items.sort(key=lambda item: -weight[scope[item]])  # stable: the order within a group holds


@pytest.fixture(autouse=True)
def _unit_tests_start_no_process(request, monkeypatch):
    if request.node.get_closest_marker("unit") is None:
        return

    def refuse(*_args, **_kwargs):
        pytest.fail(f"{request.node.nodeid} starts a process: mark it `process` (pytest.mark.process)")

    # Process starts, not multiprocessing's resource tracker (a helper that tqdm's lock
    # may start, once per session, in whichever test comes first).
    monkeypatch.setattr(subprocess.Popen, "_execute_child", refuse)
    monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", refuse)
    monkeypatch.setattr(os, "fork", refuse)
