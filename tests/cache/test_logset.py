"""drive/logs/logset.py: reading a log set, the split assignment, and the one acceptance
contract both caches apply (fed real MCAP logs broken in several ways)."""

from __future__ import annotations

import hashlib
import json
import random
from collections import Counter
from pathlib import Path

import pytest

from base.errors import UserError
from drive.logs.cutting import scenes_from_log
from drive.logs.logset import assign_splits, open_log_set, split_counts
from drive.logs.scenes import SPLITS
from drive.world import generate
from tests.cache.test_cache_stages import context

# ----------------------------------------------------------------------- split assignment


@pytest.mark.parametrize("n", [3, 4, 8, 20])
def test_every_split_is_non_empty_for_every_seed(n):
    ids = [f"synth-s0-{i:05d}" for i in range(n)]
    want = split_counts(n)
    for seed in range(1001):
        got = assign_splits(ids, seed)
        assert Counter(got.values()) == want, (n, seed)
        assert set(got.values()) == set(SPLITS)


def test_split_sizes_follow_the_fractions():
    assert [split_counts(n) for n in (1, 2, 3, 4, 5, 8, 20)] == [
        {"train": 1, "val": 0, "test": 0},
        {"train": 2, "val": 0, "test": 0},
        {"train": 1, "val": 1, "test": 1},
        {"train": 2, "val": 1, "test": 1},
        {"train": 3, "val": 1, "test": 1},
        {"train": 6, "val": 1, "test": 1},
        {"train": 16, "val": 2, "test": 2},
    ]
    ids = [f"log-{i}" for i in range(997)]
    got = Counter(assign_splits(ids, 5).values())
    assert got == {"train": 797, "val": 100, "test": 100}  # 797.6 / 99.7 / 99.7: largest remainders
    assert all(abs(got[s] - f * 997) < 1 for s, f in zip(SPLITS, (0.8, 0.1, 0.1)))


def test_assignment_is_by_log_deterministic_and_independent_of_input_order():
    ids = [f"log-{i}" for i in range(50)]
    first = assign_splits(ids, 7)
    shuffled = ids[:]
    random.Random(1).shuffle(shuffled)
    assert assign_splits(shuffled, 7) == first
    assert assign_splits(ids, 8) != first  # the seed reshuffles
    # A log keeps its split when the set is listed again, and the split is a log's, never a frame's.
    assert all(assign_splits(ids, 7)[i] == first[i] for i in ids)


def test_fixed_splits_are_kept_and_the_free_logs_fill_the_rest():
    ids = [f"log-{i}" for i in range(100)]
    fixed = {f"log-{i}": "test" for i in range(30)}
    got = assign_splits(ids, 0, fixed)
    assert all(got[i] == "test" for i in fixed)
    assert Counter(got.values()) == {"train": 62, "val": 8, "test": 30}
    # Fixed test logs leave the splits they do not fill to the free ones, one at least.
    few = assign_splits(["a", "b", "c", "d", "e"], 3, {"a": "test", "b": "test", "c": "test"})
    assert Counter(few.values()) == {"test": 3, "train": 1, "val": 1}
    with pytest.raises(UserError, match="splits: log 'a' has split 'dev', not one of"):
        assign_splits(["a", "b"], 0, {"a": "dev"})


# ---------------------------------------------------------------------------- reading


def _manifest(folder: Path, logs: list[dict]) -> None:
    (folder / "log_set.json").write_text(
        json.dumps({"format": "brainwam.log-set", "version": 1, "source": "test", "logs": logs})
    )


def test_open_log_set_reads_entries_and_refuses_bad_ones(tmp_path):
    for name in ("a.mcap", "b.mcap", "sub/c.mcap"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x")
    _manifest(
        tmp_path,
        [
            {"file": "a.mcap", "log_id": "log-a", "split": "test", "tokens": ["t1", "t2"]},
            {"file": "sub/c.mcap", "log_id": "log-c"},
            {"file": "b.mcap", "log_id": "log-b"},
        ],
    )
    logs = open_log_set(tmp_path)
    assert list(logs) == ["a.mcap", "b.mcap", "sub/c.mcap"] and logs["sub/c.mcap"] == tmp_path / "sub/c.mcap"
    a = logs.entry("a.mcap")
    assert (a.log_id, a.split, a.tokens) == ("log-a", "test", frozenset({"t1", "t2"}))
    assert logs.entry("b.mcap").split is None and logs.entry("b.mcap").tokens is None
    assert logs.splits(0)["a.mcap"] == "test"
    manifest = tmp_path / "log_set.json"
    cases = [
        (
            [{"file": "a.mcap", "log_id": "same"}, {"file": "b.mcap", "log_id": "same"}],
            f"{manifest}: log_id 'same' is both a.mcap and b.mcap; a log may appear once",
        ),
        ([{"file": "gone.mcap", "log_id": "g"}], f"{manifest}: lists gone.mcap, which is not in the log set"),
        ([{"file": "a.mcap", "split": "dev"}], f"{manifest}: logs\\[0\\]: a.mcap: split 'dev' is not one of"),
        ([{"file": "a.mcap", "tokens": []}], "tokens must be a non-empty list of scene tokens"),
        ([{"file": "../a.mcap"}], "file '../a.mcap' is not a path inside the log set"),
    ]
    for entries, message in cases:
        _manifest(tmp_path, entries)
        with pytest.raises(UserError, match=message):
            open_log_set(tmp_path)
    manifest.write_text(json.dumps({"format": "other", "version": 1, "logs": []}))
    with pytest.raises(UserError, match="format 'other' v1, expected 'brainwam.log-set' v1"):
        open_log_set(tmp_path)
    manifest.unlink()  # a bare folder: every .mcap, ids from the stems
    bare = open_log_set(tmp_path)
    assert [e.log_id for e in bare.entries] == ["a", "b", "c"]


def test_duplicate_log_ids_stop_the_cache_stage_before_any_work(tmp_path):
    from stages import cache_latents

    for name in ("a.mcap", "b.mcap"):
        (tmp_path / name).write_bytes(b"x")
    _manifest(tmp_path, [{"file": "a.mcap", "log_id": "x"}, {"file": "b.mcap", "log_id": "x"}])
    for rank in (0, 1):  # each rank refuses the whole set alike
        ctx = context(tmp_path, cache_latents, tmp_path, f"dup{rank}")
        ctx.rank, ctx.world_size = rank, 2
        with pytest.raises(UserError, match="log_id 'x' is both a.mcap and b.mcap"):
            cache_latents.main(ctx)
        assert not ctx.checkpoint_dir.exists()


# ------------------------------------------------------------------ the shared contract


def _rewrite(src: Path, dst: Path, keep) -> None:
    """Copy `src` into `dst` message by message; keep(topic, schema, t_rel_s) -> schema name
    to write it under, or None to drop it.  Metadata (the log id) is copied."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start(profile="", library="tests")
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        schemas, channels, t0 = {}, {}, None
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            t0 = message.log_time if t0 is None else t0
            name = keep(channel.topic, schema.name, (message.log_time - t0) / 1e9)
            if name is None:
                continue
            if (name, schema.data) not in schemas:
                schemas[(name, schema.data)] = w.register_schema(name, schema.encoding, schema.data)
            if channel.topic not in channels:
                channels[channel.topic] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[(name, schema.data)]
                )
            w.add_message(channels[channel.topic], message.log_time, message.data, message.log_time)
        w.finish()


@pytest.fixture(scope="module")
def broken_set(tmp_path_factory) -> tuple[Path, dict]:
    """Seven logs of 7 s: three good ones (one with a token filter), then corrupt,
    truncated, wrong schema, and one cut to 5 s (no anchor with a full window)."""
    root = tmp_path_factory.mktemp("contract")
    src = root / "src"
    manifest = generate(src, 7, 7.0, 0, 2)
    out = root / "logs"
    out.mkdir()
    files = [e["file"] for e in manifest["logs"]]
    for name in files[:3]:
        (out / name).write_bytes((src / name).read_bytes())
    data = bytearray((src / files[3]).read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    (out / files[3]).write_bytes(bytes(data))
    whole = (src / files[4]).read_bytes()
    (out / files[4]).write_bytes(whole[: len(whole) // 2])
    _rewrite(src / files[5], out / files[5], lambda topic, s, t: "foxglove.PoseInFrame" if topic == "/tf" else s)
    _rewrite(src / files[6], out / files[6], lambda topic, s, t: s if t <= 5.0 else None)
    tokens = [s.token for s in scenes_from_log(out / files[0], log_split="val")]
    assert len(tokens) == 3  # anchors at 2.0, 2.5 and 3.0 s
    entries = []
    for e in manifest["logs"]:
        body = (out / e["file"]).read_bytes()
        entries.append(
            {"file": e["file"], "log_id": e["log_id"], "bytes": len(body), "sha256": hashlib.sha256(body).hexdigest()}
        )
    # Fixed splits, as an importer writes them; log 0 keeps two of its three scenes.
    entries[0].update(split="val", tokens=[tokens[0], tokens[2]])
    entries[1]["split"] = "test"
    _manifest(out, entries)
    return out, {"files": files, "kept": {tokens[0], tokens[2]}}


def test_both_caches_accept_and_skip_exactly_the_same_logs(tmp_path, broken_set):
    from drive.cache.store import LatentCache
    from drive.pdm.metric_cache import MetricCache
    from stages import cache_latents, metric_cache

    folder, info = broken_set
    files = info["files"]
    assert open_log_set(folder).splits(29) == {files[0]: "val", files[1]: "test", **{f: "train" for f in files[2:]}}
    latent_ctx = context(tmp_path, cache_latents, folder, "latent")
    latent = cache_latents.main(latent_ctx)
    metric_ctx = context(tmp_path, metric_cache, folder, "metric")
    metric = metric_cache.main(metric_ctx)
    assert latent["skipped"] == metric["skipped"]
    reasons = {r["item"]: r["reason"] for r in latent["skipped"]}
    assert sorted(reasons) == files[3:]
    assert "corrupt" in reasons[files[3]] and reasons[files[4]].startswith(f"{files[4]}: truncated")
    assert "schema 'foxglove.PoseInFrame', expected 'foxglove.FrameTransform'" in reasons[files[5]]
    assert reasons[files[6]].startswith(f"{files[6]}: no usable scene (")
    assert all(str(folder) not in r for r in reasons.values())
    # The same evaluation scenes in both: the token filter kept 2 of log 0's 3, log 1 gave 3.
    cache = LatentCache.open(latent_ctx.out_dir)
    held_out = {r["token"] for r in cache.index["rows"] if r["split"] in ("val", "test")}
    assert held_out == set(MetricCache(metric_ctx.out_dir).tokens)
    assert {r["token"] for r in cache.index["rows"] if r["log"] == files[0]} == info["kept"]
    assert latent["splits"] == {"train": 3, "val": 2, "test": 3} and metric["splits"] == {"val": 2, "test": 3}
    # Drop counts per log and in total, the same in both caches.
    assert latent["dropped"] == metric["dropped"] and latent["dropped"]["not in tokens"] == 1
    latent_logs = json.loads((latent_ctx.out_dir / "logs.json").read_text())
    metric_logs = MetricCache(metric_ctx.out_dir).index["logs"]
    strip = [{k: v for k, v in r.items() if k != "scenes"} for r in latent_logs]
    assert strip == [{k: v for k, v in r.items() if k != "scenes"} for r in metric_logs]
    assert next(r for r in latent_logs if r["log"] == files[6])["scenes"] == 0


def test_a_needed_split_left_empty_by_skips_fails_naming_it(tmp_path, broken_set):
    from stages import cache_latents, metric_cache

    folder, info = broken_set
    files = info["files"]
    logs = json.loads((folder / "log_set.json").read_text())["logs"]
    bad = tmp_path / "logs"
    bad.mkdir()
    for e in logs:
        (bad / e["file"]).symlink_to(folder / e["file"])
    logs[1]["split"], logs[4]["split"] = "train", "test"  # the truncated log is now the only test log
    _manifest(bad, logs)
    empty = rf"split 'test' came out empty; its logs: {files[4]} \(skipped\)"
    with pytest.raises(UserError, match=f"metric_cache: {empty}"):
        metric_cache.main(context(tmp_path, metric_cache, bad, "metric"))
    with pytest.raises(UserError, match=f"cache_latents: {empty}"):
        cache_latents.main(context(tmp_path, cache_latents, bad, "latent"))
