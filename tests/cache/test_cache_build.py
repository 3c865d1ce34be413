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

from tests.cache.cache_scenes import SCENES_PER_LOG, FixtureReader, make_scene, write_logs
from drive.cache.build import BuildConfig, build_cache
from drive.cache.contract import LAYOUTS, check_layout, decode_instruction
from drive.cache.frames import decode_resized
from drive.cache.shards import shard_name
from drive.cache.store import LatentCache
from drive.cache.vae import load_vae
from pipeline.errors import UserError

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
TINY = LAYOUTS["tiny"]


@pytest.fixture(scope="module")
def vae():
    return load_vae(None, TINY)


def digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def build(tmp: Path, names: list[str], vae, tag: str = "run", shard_dir: Path | None = None, **kw):
    logs = write_logs(tmp / "logs", names)
    config = BuildConfig(TINY, **{"on_bad_log": "skip", **kw.pop("config", {})})
    summary = build_cache(logs, tmp / tag, shard_dir or tmp / f"{tag}-shards", config, input_digest="fixture",
                          vae=vae, echo=lambda m: None, **kw)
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
    layout = LAYOUTS["small"]
    small_vae = load_vae(None, layout)
    logs = write_logs(tmp_path / "logs", ["log-a"])
    build_cache(logs, tmp_path / "out", tmp_path / "shards", BuildConfig(layout), input_digest="x",
                vae=small_vae, echo=lambda m: None, reader=FixtureReader(views=("front", "left", "right"),
                                                                         hw=(128, 256), scenes=1))
    cache = LatentCache.open(tmp_path / "out")
    assert cache.arrays["video_latents"].shape == (1, 48, 3, 8, 16)
    assert cache.arrays["images"].shape == (1, 3, 3, 128, 256)
    scene = make_scene("log-a", 0, ("front", "left", "right"), (128, 256))
    left = decode_resized(scene.images["left"], (128, 256), "t")
    assert torch.equal(cache.arrays["images"][0, 1], torch.from_numpy(left).permute(2, 0, 1))


def test_missing_view_is_a_bad_log_naming_the_camera(tmp_path, vae):
    logs = write_logs(tmp_path / "logs", ["log-a"])
    config = BuildConfig(LAYOUTS["small"], on_bad_log="fail")
    with pytest.raises(UserError, match="log-a.mcap: scene .* has no left camera"):
        build_cache(logs, tmp_path / "out", tmp_path / "shards", config, input_digest="x", vae=vae,
                    echo=lambda m: None, reader=FixtureReader(hw=(128, 256)))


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
    assert len(digests(first)) == 8          # six arrays, index.json, skipped.json


def test_skip_mode_records_the_bad_log_and_completes_the_rest(tmp_path, vae):
    summary, out = build(tmp_path, ["log-a", "bad-b", "log-c"], vae, reader=FixtureReader())
    cache = LatentCache.open(out)
    assert summary["skipped_logs"] == ["bad-b.mcap"]
    skipped = json.loads((out / "skipped.json").read_text())
    assert [s["log"] for s in skipped] == ["bad-b.mcap"]
    assert "log time 11000000000 ns" in skipped[0]["reason"] and "JPEG does not decode" in skipped[0]["reason"]
    assert str(tmp_path) not in skipped[0]["reason"]        # names the log, not this machine's path
    # The bad log failed half-way; none of its scenes made it in, every other scene did.
    logs = [r["log"] for r in cache.index["rows"]]
    assert logs == ["log-a.mcap"] * SCENES_PER_LOG + ["log-c.mcap"] * SCENES_PER_LOG
    assert cache.index["skipped"] == 1


def test_fail_mode_stops_naming_the_log_and_time(tmp_path, vae):
    with pytest.raises(UserError, match=r"log-bad.mcap: topic /cam_front/image_rect_compressed at log time"):
        build(tmp_path, ["log-a", "log-bad"], vae, reader=FixtureReader(), config={"on_bad_log": "fail"})
    # Nothing half-written: the failing shard left no folder, complete or partial.
    assert sorted(p.name for p in (tmp_path / "run-shards").iterdir()) == [shard_name(0)]


def _runner(args: list[str]) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(HERE / "cache_runner.py"), *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=240)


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
    summary = build_cache({p.name: p for p in sorted(logs_dir.glob("*.mcap"))}, tmp_path / "out", shards,
                          BuildConfig(TINY, on_bad_log="skip"), input_digest="fixture", vae=vae,
                          echo=lambda m: None, reader=reader)
    assert summary["shards_reused"] == [0, 1]
    assert summary["shards_computed"] == [2, 3]
    assert reader.opened == ["log-c", "log-d"]              # logs a and b were not read again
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
