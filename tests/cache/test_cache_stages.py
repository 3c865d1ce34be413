"""The `cache_latents` and `metric_cache` stage programs on real generated MCAP logs."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from base.errors import UserError
from drive.cache.loader import CacheLoader
from drive.cache.store import LatentCache
from drive.logs.logset import assign_splits
from drive.pdm.metric_cache import MetricCache
from drive.world import generate
from pipeline.program import InputArtifact, StageContext
from stages import cache_latents, metric_cache

REPO = Path(__file__).resolve().parents[2]
# The world fixes each log's split in log_set.json (stratified): with world seed 0, log 0 is
# test, 2 val, and 1, 3 train. The caches take those whatever their split seed; this one's
# hash split (which imported logs without a fixed split get) would differ.
SPLIT_SEED = 29


@pytest.fixture(scope="module")
def log_set(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("logset") / "logs"
    manifest = generate(folder, 4, 8.0, 0, 1)
    # Four logs: 2 / 1 / 1 by the fractions (largest remainder, one per split at least).
    assert {e["log_id"]: e["split"] for e in manifest["logs"]} == {
        "synth-s0-00000": "test",
        "synth-s0-00001": "train",
        "synth-s0-00002": "val",
        "synth-s0-00003": "train",
    }
    assert assign_splits([e["log_id"] for e in manifest["logs"]], SPLIT_SEED) == {
        "synth-s0-00000": "test",
        "synth-s0-00001": "val",
        "synth-s0-00002": "train",
        "synth-s0-00003": "train",
    }
    return folder


def context(tmp: Path, program, logs: Path, name: str, **params) -> StageContext:
    out, ckpt = tmp / f"{name}-out", tmp / f"{name}-ckpt"
    out.mkdir(parents=True, exist_ok=True)
    art = InputArtifact("logs", "logset-1", "log-set", "world", 1, "digest-logs", logs, {})
    resolved = program.PROGRAM.resolve_params(params, f"stage {name}")
    return StageContext(
        stage=name,
        program=program.PROGRAM.name,
        params=resolved,
        seed=SPLIT_SEED,
        inputs={"logs": art},
        work_dir=tmp / name,
        out_dir=out,
        checkpoint_dir=ckpt,
    )


def digests(folder: Path) -> dict[str, str]:
    """Payload digests; `run/` holds run records, outside an artifact's digest."""
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.relative_to(folder).parts[0] != "run"
    }


def test_cache_latents_stage_builds_resumes_and_feeds_the_loader(tmp_path, log_set):
    ctx = context(tmp_path, cache_latents, log_set, "cache")
    summary = cache_latents.main(ctx)
    cache = LatentCache.open(ctx.out_dir)
    assert summary["samples"] == len(cache) > 0 and summary["shards_computed"] == [0, 1, 2, 3]
    assert set(cache.index["splits"]) == {"train", "val", "test"}
    assert cache.arrays["video_latents"].shape[1:] == (48, 3, 4, 8)
    assert cache.index["vae"]["source"] == "random" and cache.index["vae"]["seed"] == 22_050
    assert summary["frames"] == len(cache) * 10 and summary["frames_per_s"] > 0
    # A rerun in the same checkpoint folder reuses every shard and gives the same bytes.
    again = context(tmp_path, cache_latents, log_set, "cache")
    again.out_dir = tmp_path / "cache-out-2"
    second = cache_latents.main(again)
    assert second["shards_reused"] == [0, 1, 2, 3] and second["shards_computed"] == []
    assert digests(ctx.out_dir) == digests(again.out_dir)
    loader = CacheLoader(cache, 2, seed=1, split="train")
    batch = next(iter(loader))
    assert batch["video_latents"].shape == (2, 48, 3, 4, 8) and batch["images"].dtype == torch.uint8
    # The instructions' umT5 features: one table entry per distinct text, each row's in its batch.
    assert batch["text_features"].shape == (2, 64, 32) and batch["text_features"].dtype == torch.float32
    texts = {bytes(r.tolist()).rstrip(b"\0") for r in cache.arrays["instruction"]}
    assert summary["texts"] == cache.index["text"]["count"] == len(texts) < len(cache)
    train_logs = {r["log"] for r in cache.index["rows"] if r["split"] == "train"}
    assert train_logs == {"synth-s0-00001.mcap", "synth-s0-00003.mcap"}  # the fixed splits
    assert summary["skipped"] == [] and summary["logs"] == 4
    # The cutter's per-log counts: 8 s logs at 2 Hz have 17 anchors, 5 with the full 6 s window.
    records = json.loads((ctx.out_dir / "logs.json").read_text())
    assert [(r["anchors"], r["scenes"], sum(r["dropped"].values())) for r in records] == [(17, 5, 12)] * 4
    assert summary["anchors"] == 68 and sum(summary["dropped"].values()) == 48


def test_a_truncated_log_is_skipped_with_the_readers_reason(tmp_path, log_set):
    folder = tmp_path / "logs"
    folder.mkdir()
    manifest = json.loads((log_set / "log_set.json").read_text())
    for entry in manifest["logs"][:1] + manifest["logs"][2:]:
        (folder / entry["file"]).write_bytes((log_set / entry["file"]).read_bytes())
    data = (log_set / manifest["logs"][1]["file"]).read_bytes()  # a train log: the other train log remains
    (folder / manifest["logs"][1]["file"]).write_bytes(data[: len(data) // 2])
    (folder / "log_set.json").write_text(json.dumps(manifest))
    ctx = context(tmp_path, cache_latents, folder, "cache")
    summary = cache_latents.main(ctx)
    cache = LatentCache.open(ctx.out_dir)
    reason = cache.skipped[0]["reason"]
    assert summary["skipped"] == [{"item": "synth-s0-00001.mcap", "reason": reason}]
    assert reason.startswith("synth-s0-00001.mcap: truncated") and str(folder) not in reason
    assert {r["log"] for r in cache.index["rows"]} == {
        "synth-s0-00000.mcap",
        "synth-s0-00002.mcap",
        "synth-s0-00003.mcap",
    }
    failing = context(tmp_path, cache_latents, folder, "strict", on_bad_log="fail")
    with pytest.raises(UserError, match="synth-s0-00001.mcap"):
        cache_latents.main(failing)


def test_a_manifest_naming_a_missing_log_is_bad_input(tmp_path, log_set):
    folder = tmp_path / "logs"
    folder.mkdir()
    manifest = json.loads((log_set / "log_set.json").read_text())
    (folder / "log_set.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="log_set.json: lists synth-s0-00000.mcap, which is not in the log set"):
        cache_latents.main(context(tmp_path, cache_latents, folder, "cache"))


def test_metric_cache_stage_covers_the_evaluation_scenes_of_the_latent_cache(tmp_path, log_set):
    latents = context(tmp_path, cache_latents, log_set, "cache")
    cache_latents.main(latents)
    cache = LatentCache.open(latents.out_dir)
    ctx = context(tmp_path, metric_cache, log_set, "metric")
    summary = metric_cache.main(ctx)
    metrics = MetricCache(ctx.out_dir)
    eval_tokens = {r["token"] for r in cache.index["rows"] if r["split"] in ("val", "test")}
    assert set(metrics.tokens) == eval_tokens and summary["scenes"] == len(eval_tokens)
    assert summary["splits"] == {"test": metrics.index["splits"]["test"], "val": metrics.index["splits"]["val"]}
    token = metrics.tokens_of("val")[0]
    inputs = metrics.load(token)
    assert inputs.pdm_closed_trajectory.shape == (8, 3) and len(inputs.map.drivable_areas) > 0
    row = cache.tokens.index(token)
    assert torch.allclose(torch.from_numpy(inputs.human_future).float(), cache.arrays["target"][row])


@pytest.mark.process
def test_two_torchrun_ranks_split_the_shards_and_merge_the_same_bytes(tmp_path, log_set):
    folder = tmp_path / "logs"
    folder.mkdir()
    manifest = json.loads((log_set / "log_set.json").read_text())
    for entry in manifest["logs"]:
        (folder / entry["file"]).write_bytes((log_set / entry["file"]).read_bytes())
    bad = folder / manifest["logs"][3]["file"]  # a train log: the other train log remains
    bad.write_bytes(bad.read_bytes()[:5000])
    (folder / "log_set.json").write_text(json.dumps(manifest))
    (folder / "MANIFEST.json").write_text("{}")
    ctx = context(tmp_path, cache_latents, folder, "ranks")
    (tmp_path / "context.json").write_text(json.dumps(ctx.to_json()))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node=2",
            f"--log-dir={tmp_path / 'torchrun'}",
            "-m",
            "pipeline.entry",
            "--context",
            str(tmp_path / "context.json"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((ctx.out_dir / "run" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["shards_computed"] == [0, 1, 2, 3]
    assert [r["item"] for r in summary["skipped"]] == ["synth-s0-00003.mcap"]
    # Round-robin: rank 0 built shards 0 and 2, rank 1 shards 1 and 3 (the bad log, skipped there).
    assert "rank 0: shard-00000 computed" in proc.stderr and "rank 0: shard-00002 computed" in proc.stderr
    assert "rank 1: shard-00001 computed" in proc.stderr and "rank 1: shard-00003 computed" in proc.stderr
    assert "rank 1: shard-00000" not in proc.stderr
    single = context(tmp_path, cache_latents, folder, "single")
    cache_latents.main(single)
    assert digests(ctx.out_dir) == digests(single.out_dir)
    assert len(LatentCache.open(ctx.out_dir)) == len(LatentCache.open(single.out_dir)) > 0
