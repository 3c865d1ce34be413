"""Progress of long stages and the run summary: what a stage reports (progress.json),
what `brainwam run` prints of it, and the table at the end."""

from __future__ import annotations

import io
import json
from types import SimpleNamespace

import pytest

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
    (tmp_path / "b.json").write_text(
        json.dumps({"done": 40, "total": 100, "unit": "steps", "loss": 0.25, "eta_s": 3700})
    )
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


def test_world_generate_shows_logs_done_and_a_rerun_at_another_speed_is_the_same_artifact(tmp_path):
    from artifacts.atomic import write_json
    from artifacts.store import Store
    from stages.world_generate import PROGRAM, main

    params = PROGRAM.resolve_params({"logs": 2, "seconds": 7.0, "workers": 1}, "stage world")
    store = Store(tmp_path / "store")
    ids = []
    for run in ("a", "b"):
        root = tmp_path / run
        ctx = StageContext("world", "world_generate", params, 3, {}, root / "work", root / "out", root / "ckpt")
        metrics = main(ctx)
        progress = json.loads((root / "work" / "progress.json").read_text())
        assert (progress["done"], progress["total"], progress["unit"]) == (2, 2, "logs")
        assert metrics["throughput"]["logs_per_s"] > 0 and metrics["throughput"]["wall_s"] > 0
        if run == "b":  # a rerun at another speed: its run records differ for certain
            metrics["throughput"] = {"logs_per_s": 0.001, "wall_s": 2000.0}
        write_json(ctx.run_dir / "summary.json", metrics)  # where pipeline.entry puts them
        manifest, created = store.commit(
            ctx.out_dir, kind="log-set", stage="world", fingerprint="f" * 64, record={"metrics": metrics}
        )
        assert "run/summary.json" in manifest["files"]
        ids.append((manifest["id"], manifest["digest"], created))
    assert ids[0][:2] == ids[1][:2] and ids[0][2] and not ids[1][2]  # recognised as the same result
    # The artifact keeps the first run's records: the rerun's committed nothing.
    kept = json.loads((store.path_of(ids[0][0]) / "MANIFEST.json").read_text())["metrics"]
    assert kept["throughput"]["logs_per_s"] > 0.001


def test_caching_stages_show_progress_and_carry_throughput_outside_the_digest(tmp_path):
    from artifacts.atomic import write_json
    from artifacts.store import Store
    from drive.world import generate
    from pipeline.program import InputArtifact
    from stages import cache_latents, metric_cache

    generate(tmp_path / "logs", 4, 8.0, 0, 1)
    logs = InputArtifact("logs", "logset-1", "log-set", "world", 1, "digest-logs", tmp_path / "logs", {})
    store = Store(tmp_path / "store")

    def run(program, name: str) -> tuple[dict, dict]:
        root = tmp_path / name
        params = program.PROGRAM.resolve_params({}, f"stage {name}")
        ctx = StageContext(name, program.PROGRAM.name, params, 29, {"logs": logs}, root, root / "out", root / "ckpt")
        metrics = program.main(ctx)
        write_json(ctx.run_dir / "summary.json", metrics)
        manifest, _ = store.commit(
            ctx.out_dir, kind=program.PROGRAM.output_kind, stage="s", fingerprint=name[:5], record={"metrics": metrics}
        )
        return metrics, {**json.loads((root / "progress.json").read_text()), "id": manifest["id"]}

    for program, unit, key, count in (
        (cache_latents, "shards", "samples_per_s", "samples"),
        (metric_cache, "logs", "scenes_per_s", "scenes"),
    ):
        name = program.PROGRAM.name
        metrics, progress = run(program, f"{name[:5]}-a")
        assert (progress["done"], progress["total"], progress["unit"]) == (4, 4, unit)  # a shard a log
        t = metrics["throughput"]
        assert t[key] == pytest.approx(metrics[count] / t["wall_s"], rel=1e-2) and t[key] > 0
        again, second = run(program, f"{name[:5]}-b")
        assert set(again["throughput"]) == set(t) and second["id"] == progress["id"]  # the same artifact
