"""Progress of long stages and the run summary: what a stage reports (progress.json),
what `brainwam run` prints of it, and the table at the end."""

from __future__ import annotations

import io
import json
from types import SimpleNamespace

from pipeline.program import StageContext
from pipeline.report import Reporter


def context(tmp_path, rank=0):
    return StageContext(
        "cache", "cache_latents", {}, 0, {}, tmp_path, tmp_path / "out", tmp_path / "ckpt", rank=rank, world_size=2
    )


def test_progress_writes_done_total_rate_and_eta(tmp_path, monkeypatch):
    clock = iter([100.0, 102.0, 102.5, 104.0])
    monkeypatch.setattr("pipeline.program.time.monotonic", lambda: next(clock))
    ctx = context(tmp_path)
    ctx.progress(0, 4, "logs")
    first = json.loads((tmp_path / "progress.json").read_text())
    assert first == {"done": 0, "total": 4, "unit": "logs", "rate": 0.0, "eta_s": None, "state": "running"}
    metrics = ctx.progress(1, 4, "logs")  # 2 s in: 0.5 logs/s, 3 to go
    second = json.loads((tmp_path / "progress.json").read_text())
    assert (second["done"], second["rate"], second["eta_s"]) == (1, 0.5, 6.0)
    assert metrics == {"logs_per_s": 0.5, "seconds": 2.0}
    ctx.progress(2, 4, "logs")  # 0.5 s after the last write: not written
    assert json.loads((tmp_path / "progress.json").read_text())["done"] == 1
    ctx.progress(4, 4, "logs")  # the end is always written
    assert json.loads((tmp_path / "progress.json").read_text())["done"] == 4


def test_a_new_unit_starts_its_own_clock_and_other_ranks_write_nothing(tmp_path, monkeypatch):
    clock = iter([0.0, 10.0, 10.0, 12.0])
    monkeypatch.setattr("pipeline.program.time.monotonic", lambda: next(clock))
    ctx = context(tmp_path)
    ctx.progress(0, 2, "batches")
    ctx.progress(2, 2, "batches")
    ctx.progress(0, 8, "scenes")
    assert ctx.progress(4, 8, "scenes")["scenes_per_s"] == 2.0
    other = context(tmp_path / "r1", rank=1)
    (tmp_path / "r1").mkdir()
    monkeypatch.setattr("pipeline.program.time.monotonic", lambda: 5.0)
    other.progress(1, 2, "logs")
    assert not (tmp_path / "r1" / "progress.json").exists()


def test_run_output_shows_items_and_eta_and_ends_with_a_summary_table(tmp_path, monkeypatch):
    stream = io.StringIO()
    reporter = Reporter(stream=stream)
    (tmp_path / "a.json").write_text(json.dumps({"done": 3, "total": 8, "unit": "logs", "rate": 1.5, "eta_s": 75}))
    (tmp_path / "b.json").write_text(json.dumps({"step": 40, "total": 100, "loss": 0.25, "eta_s": 3700}))
    reporter.watch("cache", tmp_path / "a.json")
    reporter.watch("train", tmp_path / "b.json")
    reporter.tick()
    lines = stream.getvalue().splitlines()
    assert "  cache: 3/8 logs (1.5/s) eta 1m15s" in lines
    assert "  train: step 40/100 loss 0.25 eta 1h01m" in lines
    results = {
        "cache": SimpleNamespace(status="ran", wall_s=12.34, artifact="0123456789abcdef"),
        "train": SimpleNamespace(status="cached", wall_s=None, artifact="fedcba9876543210"),
    }
    reporter.summary(["cache", "train", "eval"], results)
    table = stream.getvalue().split("run summary", 1)[1]
    rows = [line.split() for line in table.splitlines() if line.strip() and not set(line.strip()) <= {"─", " "}]
    assert rows[0] == ["stage", "status", "wall", "artifact"]
    assert rows[1:] == [["cache", "ran", "12.3", "s", "0123456789abcdef"], ["train", "cached", "-", "fedcba9876543210"]]
