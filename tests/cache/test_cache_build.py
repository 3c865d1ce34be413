"""Building the latent cache: contents, contract checks, determinism, resume, skip mode, ranks."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from base.errors import UserError
from drive.cache.build import BuildConfig, build_cache
from drive.cache.contract import check_layout, decode_instruction
from drive.cache.frames import decode_resized
from drive.cache.shards import shard_name
from drive.cache.store import LatentCache
from drive.cache.vae import load_vae
from drive.logs.logset import LogSet
from model import get_config
from tests.cache.cache_scenes import SCENES_PER_LOG, FixtureReader, make_scene, write_logs

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
TINY = get_config("tiny").data


@pytest.fixture(scope="module")
def vae():
    return load_vae(None, TINY)


def digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def build(tmp: Path, names: list[str], vae, tag: str = "run", shard_dir: Path | None = None, **kw):
    logs = write_logs(tmp / "logs", names)
    config = BuildConfig(TINY, **{"on_bad_log": "skip", **kw.pop("config", {})})
    summary = build_cache(
        logs,
        tmp / tag,
        shard_dir or tmp / f"{tag}-shards",
        config,
        input_digest="fixture",
        vae=vae,
        echo=lambda m: None,
        **kw,
    )
    return summary, tmp / tag


def test_build_stores_every_contract_key_from_the_scenes(tmp_path, vae):
    summary, out = build(tmp_path, ["log-a", "log-b"], vae, reader=FixtureReader())
    cache = LatentCache.open(out)
    assert len(cache) == summary["samples"] == 2 * SCENES_PER_LOG
    assert summary["shards_computed"] == [0, 1] and summary["shards_reused"] == []
    assert summary["frames"] == 2 * SCENES_PER_LOG * (TINY.clip_frames + 1)
    assert cache.arrays["video_latents"].shape == (6, 48, 3, 4, 8)
    assert cache.arrays["images"].shape == (6, 1, 3, 64, 128)
    # Row 4 is log-b's scene 1: every key equals what the scene and the VAE give directly.
    scene = make_scene("log-b", 1)
    row = cache.gather(torch.tensor([4]))
    assert cache.tokens[4] == scene.token
    assert decode_instruction(row["instruction"][0]) == scene.instruction
    assert torch.equal(row["target"][0], torch.from_numpy(scene.target))
    assert torch.equal(row["ego_history"][0], torch.from_numpy(scene.ego_history))
    assert torch.equal(row["ego_status"][0], torch.from_numpy(scene.ego_status))
    front = decode_resized(scene.images["front"], TINY.image_hw, "test")
    assert torch.equal(row["images"][0, 0], torch.from_numpy(front).permute(2, 0, 1))
    clip = np.stack([decode_resized(j, TINY.frame_hw, "t") for j in (scene.images["front"], *scene.future_front)])
    # Encoded alone vs. in a batch of 3: equal up to float reassociation.
    torch.testing.assert_close(row["video_latents"], vae.encode(clip[None]), rtol=1e-4, atol=1e-4)
    # Latents are normalised: roughly zero-mean, unit-scale over the cache.
    lat = cache.arrays["video_latents"]
    assert abs(float(lat.mean())) < 0.5 and 0.3 < float(lat.std()) < 3.0
    assert set(cache.index["splits"]) <= {"train", "val", "test"}
    assert sum(cache.index["splits"].values()) == len(cache)


def test_small_layout_keeps_three_views_in_order(tmp_path):
    layout = get_config("small").data
    small_vae = load_vae(None, layout)
    logs = write_logs(tmp_path / "logs", ["log-a"])
    build_cache(
        logs,
        tmp_path / "out",
        tmp_path / "shards",
        BuildConfig(layout),
        input_digest="x",
        vae=small_vae,
        echo=lambda m: None,
        reader=FixtureReader(views=("front", "left", "right"), hw=(128, 256), scenes=1),
    )
    cache = LatentCache.open(tmp_path / "out")
    assert cache.arrays["video_latents"].shape == (1, 48, 3, 8, 16)
    assert cache.arrays["images"].shape == (1, 3, 3, 128, 256)
    scene = make_scene("log-a", 0, ("front", "left", "right"), (128, 256))
    left = decode_resized(scene.images["left"], (128, 256), "t")
    assert torch.equal(cache.arrays["images"][0, 1], torch.from_numpy(left).permute(2, 0, 1))


@pytest.mark.parametrize("mode", ["skip", "fail"])
def test_missing_view_is_an_error_naming_the_camera_in_either_mode(tmp_path, vae, mode):
    # The log passed the shared contract: skipping it here alone would make the caches disagree.
    logs = write_logs(tmp_path / "logs", ["log-a", "log-b"])
    config = BuildConfig(get_config("small").data, on_bad_log=mode)
    with pytest.raises(UserError, match="log-a.mcap: scene .* has no left camera"):
        build_cache(
            logs,
            tmp_path / "out",
            tmp_path / "shards",
            config,
            input_digest="x",
            vae=vae,
            echo=lambda m: None,
            reader=FixtureReader(hw=(128, 256)),
        )
    assert not (tmp_path / "out" / "index.json").exists()


def test_contract_specs_catch_a_wrong_shape_and_bad_values(tmp_path, vae):
    _, out = build(tmp_path, ["log-a"], vae, reader=FixtureReader())
    LatentCache.open(out)
    # A target with 7 poses instead of 8: the index and the file agree, the contract does not.
    index = json.loads((out / "index.json").read_text())
    n = index["count"]
    target = np.fromfile(out / "target.bin", dtype=np.float32).reshape(n, 8, 3)[:, :7]
    target.tofile(out / "target.bin")
    index["keys"]["target"]["shape"] = [n, 7, 3]
    (out / "index.json").write_text(json.dumps(index))
    with pytest.raises(UserError, match=r"key 'target' has per-sample shape \[7, 3\], expected \[8, 3\]"):
        LatentCache.open(out)
    # Direct check of a batch with the wrong dtype.
    batch = {k: torch.zeros((2, *s), dtype=d) for k, (s, d) in TINY.shapes().items()}
    batch["images"] = batch["images"].float()
    with pytest.raises(UserError, match="key 'images' has dtype torch.float32, expected torch.uint8"):
        check_layout(batch, TINY, "batch")


def test_contract_specs_catch_non_finite_and_non_one_hot_rows(tmp_path, vae):
    _, out = build(tmp_path, ["log-a"], vae, reader=FixtureReader())
    status = np.memmap(out / "ego_status.bin", dtype=np.float32, mode="r+", shape=(SCENES_PER_LOG, 8))
    status[2, 0] = np.nan
    status.flush()
    with pytest.raises(UserError, match="key 'ego_status' row 2 is outside the contract's bounds"):
        LatentCache.open(out)
    status[2, 0] = 3.0
    status[2, 4:] = (1, 1, 0, 0)
    status.flush()
    with pytest.raises(UserError, match="key 'ego_status' row 2: driving command is not one-hot"):
        LatentCache.open(out)


def test_same_inputs_give_identical_cache_bytes(tmp_path, vae):
    _, first = build(tmp_path / "a", ["log-a", "bad-b", "log-c"], vae, reader=FixtureReader())
    # A fresh VAE instance (same fixed seed) and a different folder: same bytes.
    _, second = build(tmp_path / "b", ["log-a", "bad-b", "log-c"], load_vae(None, TINY), reader=FixtureReader())
    assert digests(first) == digests(second)
    # six row arrays, text_features.bin, text_index.bin, index.json, skipped.json, logs.json
    assert len(digests(first)) == 11


def test_skip_mode_records_the_bad_log_and_completes_the_rest(tmp_path, vae):
    summary, out = build(tmp_path, ["log-a", "bad-b", "log-c"], vae, reader=FixtureReader())
    cache = LatentCache.open(out)
    skipped = json.loads((out / "skipped.json").read_text())
    assert [s["log"] for s in skipped] == ["bad-b.mcap"]
    assert summary["skipped"] == [{"item": "bad-b.mcap", "reason": skipped[0]["reason"]}]
    assert skipped[0]["reason"] == (
        "bad-b.mcap: topic /cam_front/image_rect_compressed at log time 11000000000 ns: JPEG does not decode"
    )  # the log's name, not a path
    # The bad log failed half-way; none of its scenes made it in, every other scene did.
    logs = [r["log"] for r in cache.index["rows"]]
    assert logs == ["log-a.mcap"] * SCENES_PER_LOG + ["log-c.mcap"] * SCENES_PER_LOG
    assert cache.index["skipped"] == 1
    # Per-log records: split, scenes held, the cutter's anchors and drops, the skip reason.
    records = {r["log"]: r for r in json.loads((out / "logs.json").read_text())}
    assigned = LogSet.from_paths({n: tmp_path / n for n in records}).splits(0)
    assert sorted(assigned.values()) == ["test", "train", "val"]  # three logs, one split each
    assert [r["split"] for r in cache.index["rows"]] == [assigned["log-a.mcap"]] * 3 + [assigned["log-c.mcap"]] * 3
    assert records["log-a.mcap"] == {
        "log": "log-a.mcap",
        "log_id": "log-a",
        "split": assigned["log-a.mcap"],
        "scenes": SCENES_PER_LOG,
        "anchors": SCENES_PER_LOG,
        "dropped": {},
        "skipped": None,
    }
    assert records["bad-b.mcap"]["scenes"] == 0 and records["bad-b.mcap"]["skipped"] == skipped[0]["reason"]


def test_drop_counts_per_log_and_in_total(tmp_path, vae):
    summary, out = build(tmp_path, ["log-a", "log-b"], vae, reader=FixtureReader(), config={"stride": 2})
    records = json.loads((out / "logs.json").read_text())
    assert [(r["scenes"], r["anchors"], r["dropped"]) for r in records] == [(2, 3, {"stride": 1})] * 2
    assert summary["anchors"] == 6 and summary["dropped"] == {"stride": 2} and summary["samples"] == 4


def test_a_log_without_usable_scenes_is_skipped_naming_the_drops(tmp_path, vae):
    summary, out = build(tmp_path, ["log-a", "empty-b"], vae, reader=FixtureReader())
    assert summary["skipped"] == [
        {"item": "empty-b.mcap", "reason": "empty-b.mcap: no usable scene (3 anchors, dropped: future past log end 3)"}
    ]
    assert len(LatentCache.open(out)) == SCENES_PER_LOG


def test_all_skipped_or_over_budget_fails_and_writes_no_cache(tmp_path, vae):
    with pytest.raises(
        UserError,
        match=r"cache_latents: all 2 logs were skipped, nothing to commit "
        r"\(first: bad-a.mcap: topic",
    ):
        build(tmp_path / "all", ["bad-a", "empty-b"], vae, reader=FixtureReader())
    assert not (tmp_path / "all" / "run").exists()
    with pytest.raises(UserError, match=r"cache_latents: 1 of 2 logs skipped, over max_skipped = '0' \(at most 0\)"):
        build(tmp_path / "zero", ["log-a", "bad-b"], vae, reader=FixtureReader(), config={"max_skipped": "0"})
    with pytest.raises(UserError, match=r"2 of 4 logs skipped, over max_skipped = '25%' \(at most 1\)"):
        build(
            tmp_path / "pct",
            ["log-a", "bad-b", "bad-c", "log-d"],
            vae,
            reader=FixtureReader(),
            config={"max_skipped": "25%"},
        )
    summary, _ = build(
        tmp_path / "ok",
        ["log-a", "bad-b", "log-c", "log-d"],
        vae,
        reader=FixtureReader(),
        config={"max_skipped": "25%"},
    )
    assert [r["item"] for r in summary["skipped"]] == ["bad-b.mcap"]
    with pytest.raises(UserError, match=r"cache_latents.max_skipped: 'some' is not a skip budget"):
        BuildConfig(TINY, max_skipped="some")


def test_a_required_split_that_comes_out_empty_names_the_split(tmp_path, vae):
    every = {"required_splits": ("train", "val", "test")}
    # Two logs cannot cover three splits: stopped before any work.
    with pytest.raises(
        UserError,
        match=r"cache_latents: split 'val' gets no log: the 2 logs are assigned "
        r"train 2, val 0, test 0",
    ):
        build(tmp_path / "two", ["log-a", "log-b"], vae, reader=FixtureReader(), config=every)
    # Three logs get one split each; the bad one's split then holds no scene.
    logs = write_logs(tmp_path / "three" / "logs", ["log-a", "bad-b", "log-c"])
    split_of_bad = LogSet.from_paths(logs).splits(0)["bad-b.mcap"]
    with pytest.raises(
        UserError,
        match=rf"cache_latents: split '{split_of_bad}' came out empty; "
        r"its logs: bad-b.mcap \(skipped\)",
    ):
        build_cache(
            logs,
            tmp_path / "three" / "out",
            tmp_path / "three" / "shards",
            BuildConfig(TINY, on_bad_log="skip", **every),
            input_digest="x",
            vae=vae,
            echo=lambda m: None,
            reader=FixtureReader(),
        )
    assert not (tmp_path / "three" / "out" / "index.json").exists()


def test_fail_mode_stops_naming_the_log_and_time(tmp_path, vae):
    with pytest.raises(UserError, match=r"log-bad.mcap: topic /cam_front/image_rect_compressed at log time"):
        build(tmp_path, ["log-a", "log-bad"], vae, reader=FixtureReader(), config={"on_bad_log": "fail"})
    # Nothing half-written: the failing shard left no folder, complete or partial.
    assert sorted(p.name for p in (tmp_path / "run-shards").iterdir()) == [shard_name(0)]


def _runner(args: list[str]) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(HERE / "cache_runner.py"), *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=240)


@pytest.mark.process
def test_killed_build_recomputes_only_unfinished_shards(tmp_path, vae):
    names = ["log-a", "log-b", "log-c", "log-d"]
    logs_dir = tmp_path / "logs"
    write_logs(logs_dir, names)
    shards = tmp_path / "shards"
    killed = _runner([str(logs_dir), str(tmp_path / "out"), str(shards), "--die-at", "log-c"])
    assert killed.returncode == 137, killed.stderr
    # Shards 0 and 1 were committed; the kill hit shard 2 mid-way and left only a partial.
    left = sorted(p.name for p in shards.iterdir() if p.name.startswith("shard-"))
    assert left[:2] == [shard_name(0), shard_name(1)]
    assert [n for n in left[2:] if not n.startswith(f"{shard_name(2)}.partial-")] == []
    assert len(left) == 3 and not (tmp_path / "out" / "index.json").exists()
    reader = FixtureReader()
    summary = build_cache(
        {p.name: p for p in sorted(logs_dir.glob("*.mcap"))},
        tmp_path / "out",
        shards,
        BuildConfig(TINY, on_bad_log="skip"),
        input_digest="fixture",
        vae=vae,
        echo=lambda m: None,
        reader=reader,
    )
    assert summary["shards_reused"] == [0, 1]
    assert summary["shards_computed"] == [2, 3]
    assert reader.opened == ["log-c", "log-d"]  # logs a and b were not read again
    assert not list(shards.glob("*.partial-*"))
    _, clean = build(tmp_path / "clean", names, vae, reader=FixtureReader())
    assert digests(tmp_path / "out") == digests(clean)


def test_a_damaged_complete_shard_is_recomputed(tmp_path, vae):
    shards = tmp_path / "shards"
    build(tmp_path, ["log-a", "log-b"], vae, shard_dir=shards, reader=FixtureReader())
    target = shards / shard_name(1) / "images.bin"
    data = bytearray(target.read_bytes())
    data[10] ^= 0xFF
    target.write_bytes(bytes(data))
    reader = FixtureReader()
    summary, out = build(tmp_path, ["log-a", "log-b"], vae, tag="again", shard_dir=shards, reader=reader)
    assert summary["shards_reused"] == [0] and summary["shards_computed"] == [1]
    assert reader.opened == ["log-b"]
    LatentCache.open(out)
