"""The umT5 text features of the latent cache: the encoder (random and `from_pretrained`),
one encoding per distinct text, the table in the cache, its manifest and lineage."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from base.errors import UserError
from drive.cache.build import BuildConfig, build_cache
from drive.cache.contract import ROW_KEYS, TEXT_KEY
from drive.cache.shards import LogSamples, ShardWriter
from drive.cache.store import TEXT_FEATURES, TEXT_INDEX, LatentCache, merge_shards
from drive.cache.text import (
    FrozenTextEncoder,
    check_text_encoder_path,
    clean_text,
    load_text_encoder,
    save_text_encoder,
    text_digest,
)
from drive.logs.scenes import instruction_bytes
from model import get_config
from tests.cache.cache_scenes import FixtureReader, write_logs

TINY = get_config("tiny").data
TEXTS = ["turn left at the next junction", "go straight", "turn right after the crosswalk"]


@pytest.fixture(scope="module")
def encoder() -> FrozenTextEncoder:
    return load_text_encoder(None, TINY)


class CountingEncoder(FrozenTextEncoder):
    """Records every text it is asked to encode."""

    calls: list[str]

    def encode(self, texts):
        self.calls.extend(texts)
        return super().encode(texts)


def counting(enc: FrozenTextEncoder) -> CountingEncoder:
    spy = CountingEncoder(enc.model, enc.tokenizer, enc.max_length, enc.source, enc.digest, enc.device, enc.threads)
    spy.calls = []
    return spy


def write_cache(folder: Path, instructions: list[str], encoder: FrozenTextEncoder | None) -> Path:
    """A one-shard cache whose rows carry `instructions` (everything else plausible)."""
    rows = len(instructions)
    shapes = TINY.shapes()
    rng = np.random.default_rng(0)
    arrays = {}
    for key in ROW_KEYS:
        shape, dtype = shapes[key]
        np_dtype = np.dtype(str(dtype).removeprefix("torch."))
        arrays[key] = (
            (rng.standard_normal((rows, *shape)) * 0.1).astype(np_dtype)
            if np_dtype.kind == "f"
            else rng.integers(0, 255, (rows, *shape)).astype(np_dtype)
        )
    arrays["instruction"] = np.stack([instruction_bytes(t) for t in instructions])
    arrays["ego_status"][:, 4:] = 0
    arrays["ego_status"][:, 5] = 1
    writer = ShardWriter(folder / "shards", 0, TINY, "fp", ["log"])
    writer.add(LogSamples("log", arrays, [f"tok{i}" for i in range(rows)], ["train"] * rows, list(range(rows))))
    writer.commit()
    meta = json.loads((folder / "shards" / "shard-00000" / "shard.json").read_text())
    merge_shards(folder / "shards", [meta], folder / "cache", TINY, {}, encoder)
    return folder / "cache"


# ------------------------------------------------------------------------ the encoder


def test_features_follow_wans_padding_and_the_byte_tokenizer(encoder):
    feats, counts = encoder.encode(TEXTS)
    assert feats.shape == (3, TINY.text_len, TINY.text_dim) and feats.dtype == torch.float32
    # Byte-level: UTF-8 bytes + </s>; features past them are zero, the rest are not.
    assert counts.tolist() == [len(t.encode()) + 1 for t in TEXTS]
    for f, n in zip(feats, counts.tolist()):
        assert f[n:].abs().sum() == 0 and (f[:n].abs().sum(-1) > 0).all()
    # What WanPipeline._get_t5_prompt_embeds does, by hand: tokenizer, encoder with the mask, cut.
    tok = encoder.tokenizer(
        [TEXTS[1]],
        padding="max_length",
        max_length=TINY.text_len,
        truncation=True,
        add_special_tokens=True,
        return_attention_mask=True,
        return_tensors="pt",
    )
    with torch.no_grad():
        hidden = encoder.model(tok.input_ids, tok.attention_mask).last_hidden_state[0]
    n = int(tok.attention_mask.sum())
    torch.testing.assert_close(feats[1, :n], hidden[:n], rtol=0, atol=0)
    # A text longer than text_len is cut, </s> kept.
    _, long_counts = encoder.encode(["x" * 200])
    assert long_counts.tolist() == [TINY.text_len]
    assert type(encoder.model).__name__ == "UMT5EncoderModel" and encoder.dim == 32
    assert load_text_encoder(None, TINY).digest == encoder.digest  # fixed seed


def test_umt5_round_trips_through_from_pretrained_in_the_wan_layout(tmp_path, encoder):
    root = save_text_encoder(encoder, tmp_path / "Wan2.2-tiny")
    assert (root / "text_encoder" / "config.json").is_file() and (root / "tokenizer").is_dir()
    loaded = load_text_encoder(str(root), TINY)
    assert loaded.describe()["source"] == "pretrained" and loaded.describe()["class"] == "UMT5EncoderModel"
    assert loaded.describe()["tokenizer"] == "ByT5Tokenizer"
    want, want_n = encoder.encode(TEXTS)
    got, got_n = loaded.encode(TEXTS)
    assert torch.equal(got, want) and torch.equal(got_n, want_n)
    # The text_encoder folder itself works too (its tokenizer in ../tokenizer); same digest.
    direct = load_text_encoder(str(root / "text_encoder"), TINY)
    assert torch.equal(direct.encode(TEXTS)[0], want) and direct.digest == loaded.digest
    # Other weights: another digest.
    other = tmp_path / "other"
    shutil.copytree(root, other)
    config = json.loads((other / "text_encoder" / "config.json").read_text())
    config["layer_norm_epsilon"] = 1e-5
    (other / "text_encoder" / "config.json").write_text(json.dumps(config))
    assert load_text_encoder(str(other), TINY).digest != loaded.digest


def test_bad_text_encoder_folders_are_one_line_errors(tmp_path, encoder):
    with pytest.raises(UserError, match="no such folder"):
        check_text_encoder_path(tmp_path / "missing", TINY)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match=r"no config.json \(nor text_encoder/config.json\)"):
        check_text_encoder_path(tmp_path / "empty", TINY)
    root = save_text_encoder(encoder, tmp_path / "wan")
    with pytest.raises(UserError, match="d_model is 32, the small model's text_dim is 64"):
        check_text_encoder_path(root, get_config("small").data)
    shutil.rmtree(root / "tokenizer")
    with pytest.raises(UserError, match="no tokenizer files"):
        check_text_encoder_path(root, TINY)


# ------------------------------------------------------------------------ the cache


def test_each_distinct_text_is_encoded_once_and_rows_share_its_features(tmp_path, encoder):
    # 9 rows, 3 texts; row 4 differs from TEXTS[0] only in whitespace, which Wan's cleaning removes.
    instructions = [TEXTS[i % 3] for i in range(9)]
    instructions[3] = "turn  left at the next junction "
    spy = counting(encoder)
    cache = LatentCache.open(write_cache(tmp_path, instructions, spy))
    assert sorted(spy.calls) == sorted(TEXTS)  # each text once, in one merge
    text = cache.index["text"]
    assert text["count"] == 3 and [e["text"] for e in cache.texts] == [
        t for _, t in sorted((text_digest(t), t) for t in TEXTS)
    ]
    assert [e["sha256"] for e in cache.texts] == sorted(text_digest(t) for t in TEXTS)
    assert text["encoder"]["source"] == "random" and text["encoder"]["digest"] == encoder.digest
    # Rows reference their entry; a batch carries the entry's features.
    batch = cache.gather(torch.arange(9))
    want, _ = encoder.encode([clean_text(t) for t in instructions])
    assert torch.equal(batch[TEXT_KEY], want)
    assert torch.equal(batch[TEXT_KEY][0], batch[TEXT_KEY][3]) and torch.equal(batch[TEXT_KEY][1], batch[TEXT_KEY][7])
    # The files are what the index says (and so what the artifact's manifest hashes).
    for info, name in ((text["features"], TEXT_FEATURES), (text["index"], TEXT_INDEX)):
        assert info["file"] == name
        assert info["sha256"] == hashlib.sha256((cache.path / name).read_bytes()).hexdigest()
    assert text["features"]["shape"] == [3, TINY.text_len, TINY.text_dim] and text["index"]["shape"] == [9]


def test_the_instructions_features_travel_with_it_and_are_checked_on_open(tmp_path, encoder):
    out = write_cache(tmp_path, [TEXTS[0], TEXTS[1]], encoder)
    cache = LatentCache.open(out)
    # Asking for the instruction (as evaluation does, without naming the features) brings them.
    keys = ("video_latents", "images", "instruction", "ego_history", "ego_status")
    assert set(cache.gather(torch.tensor([1, 0]), keys)) == {*keys, TEXT_KEY}
    assert set(cache.gather(torch.tensor([1]), ("target",))) == {"target"}
    assert cache.arrays[TEXT_KEY].shape == (2, TINY.text_len, TINY.text_dim)
    # A non-finite feature is caught naming the key and the entry.
    feats = np.memmap(out / TEXT_FEATURES, dtype=np.float32, mode="r+", shape=(2, TINY.text_len, TINY.text_dim))
    feats[1, 0, 0] = np.nan
    feats.flush()
    with pytest.raises(UserError, match="key 'text_features' text entry 1 is outside the contract's bounds"):
        LatentCache.open(out)
    # An index pointing outside the table is a corrupt artifact.
    feats[1, 0, 0] = 0.0
    feats.flush()
    np.array([0, 5], dtype="<i8").tofile(out / TEXT_INDEX)
    with pytest.raises(UserError, match="points outside the 2 text entries"):
        LatentCache.open(out)


def test_a_cache_of_another_format_version_is_refused(tmp_path, encoder):
    out = write_cache(tmp_path, [TEXTS[0]], encoder)
    index = json.loads((out / "index.json").read_text())
    index["version"] = 1
    (out / "index.json").write_text(json.dumps(index))
    with pytest.raises(UserError, match=r"format 'brainwam-latent-cache' v1, expected 'brainwam-latent-cache' v2"):
        LatentCache.open(out)


def test_another_text_encoder_reuses_every_shard_and_changes_only_the_text_table(tmp_path, encoder):
    from drive.cache.vae import load_vae

    vae = load_vae(None, TINY)
    logs = write_logs(tmp_path / "logs", ["log-a", "log-b"])
    shards = tmp_path / "shards"
    run = dict(input_digest="fixture", vae=vae, echo=lambda m: None)
    first = build_cache(logs, tmp_path / "a", shards, BuildConfig(TINY), reader=FixtureReader(), **run)
    other = save_text_encoder(encoder, tmp_path / "wan")
    config = json.loads((other / "text_encoder" / "config.json").read_text())
    config["layer_norm_epsilon"] = 1e-2
    (other / "text_encoder" / "config.json").write_text(json.dumps(config))
    second = build_cache(
        logs, tmp_path / "b", shards, BuildConfig(TINY, text_encoder_path=str(other)), reader=FixtureReader(), **run
    )
    assert second["shards_reused"] == [0, 1] and second["shards_computed"] == []
    assert first["texts"] == second["texts"] == 6  # every fixture scene has its own text
    assert first["text_features_sha256"] != second["text_features_sha256"]
    for key in ROW_KEYS:
        assert (tmp_path / "a" / f"{key}.bin").read_bytes() == (tmp_path / "b" / f"{key}.bin").read_bytes()
    a, b = (LatentCache.open(tmp_path / x) for x in ("a", "b"))
    assert a.index["text"]["encoder"]["source"] == "random" and b.index["text"]["encoder"]["source"] == "pretrained"
    assert "text_encoder_path" not in b.index["build"]  # a path is no part of the bytes


def test_the_cached_text_sizes_are_the_dits():
    for name in ("tiny", "small", "paper"):
        cfg = get_config(name)
        assert cfg.data.text_dim == cfg.video.text_dim, name
    paper = get_config("paper").data
    assert (paper.text_dim, paper.text_len) == (4096, 512)  # umT5-xxl, Wan's 512


# ------------------------------------------------------------------------ through the engine

SPEC = """
[pipeline]
name = "text"
seed = 0

[stages.logs]
program = "import_logs"
params = {{ path = "{src}" }}

[stages.cache_latents]
program = "cache_latents"
inputs = {{ logs = "logs" }}
params = {{ text_encoder_path = "{text}", splits = ["train"] }}
"""


@pytest.mark.process
def test_text_features_are_in_the_artifacts_manifest_and_lineage(tmp_path, cli, encoder):
    src = tmp_path / "recorded"
    assert cli("world", "generate", "--out", src, "--logs", "1", "--seconds", "7").rc == 0
    text_dir = save_text_encoder(encoder, tmp_path / "Wan2.2-tiny")
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(src=src, text=text_dir))
    res = cli("run", spec, "--json")
    assert res.rc == 0, res.err[-3000:]
    manifest = cli("show", "cache_latents:latest", "--json").json()
    text = manifest["metrics"]
    files = manifest["files"]
    assert {TEXT_FEATURES, TEXT_INDEX, "index.json"} <= set(files)
    assert files[TEXT_FEATURES]["sha256"] == text["text_features_sha256"]
    assert text["text_encoder"] == load_text_encoder(str(text_dir), TINY).digest  # the folder's files
    # The world's instructions repeat: fewer texts than rows, each encoded once.
    assert 0 < text["texts"] < text["samples"]
    # Lineage: the cache node's digest covers the text table (its manifest's payload).
    graph = cli("lineage", "cache_latents:latest", "--json").json()
    node = graph["artifacts"][graph["root"]]
    assert node["digest"] == manifest["digest"] and node["params"]["text_encoder_path"] == str(text_dir)
    from artifacts.manifest import payload_digest

    assert payload_digest(files) == manifest["digest"]
    changed = {**files, TEXT_FEATURES: {**files[TEXT_FEATURES], "sha256": "0" * 64}}
    assert payload_digest(changed) != manifest["digest"]
