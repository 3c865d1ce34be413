"""Building a latent cache from a set of logs, on one rank or many.

Every rank takes a disjoint, round-robin set of shards (fixed groups of sorted logs),
skips those already complete from an earlier attempt (same fingerprint, files verify),
builds the rest into the persistent shard folder, and reports what it reused and what it
computed.  The ranks then agree that all succeeded (a collective that doubles as the
barrier) and rank 0 concatenates the shards into the output folder with an index.

Every log goes through the acceptance contract of drive/logs/logset.py (the one the metric
cache applies too) before any of it is written, so a log that fails half-way (corrupt
JPEG at minute 3) leaves nothing behind: in "skip" mode it is recorded with its reason,
in "fail" mode the build stops with that reason.  A log that passed the contract but
that this cache cannot use (a camera the layout needs) is an error in either mode:
skipping it here alone would make the two caches disagree.  Skips are bounded by
`max_skipped` (pipeline/skips.py) and checked on every rank before the merge.

The instructions' umT5 features are not part of a shard: rank 0 encodes every distinct
text once while merging (drive/cache/text.py), so the shards and their fingerprints do
not depend on the text encoder.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from artifacts.atomic import write_json
from artifacts.rank_parts import build_by_rank
from base.errors import UserError
from base.ranks import Ranks
from base.sample import SampleContract
from drive.cache.contract import ROW_KEYS
from drive.cache.samples import decode_scene
from drive.cache.shards import (
    SHARD_META,
    LogSamples,
    ShardWriter,
    clean_partials,
    complete_shard,
    plan_shards,
    shard_name,
    shards_of_rank,
)
from drive.cache.store import FORMAT, VERSION, merge_shards
from drive.cache.text import FrozenTextEncoder, check_text_encoder_path, load_text_encoder
from drive.cache.vae import FrozenVae, load_vae
from drive.logs.logset import (
    CutLog,
    LogSet,
    accept_log,
    as_log_set,
    dropped_totals,
    log_record,
    require_scenes,
    require_splits,
)
from drive.logs.reader import LogError
from drive.logs.scenes import SPLITS
from pipeline import skips

ON_BAD_LOG = ("skip", "fail")
REPORTS = "reports"
LOGS_FILE = "logs.json"  # per-log records (split, scenes, drops, skip) in a shard and the cache


@dataclass(frozen=True)
class BuildConfig:
    """Everything that determines the cache's bytes (besides the logs themselves)."""

    layout: SampleContract
    vae_path: str = ""
    text_encoder_path: str = ""  # local umT5 folder (diffusers Wan2.2 layout); "": the seeded random one
    split_seed: int = 0
    stride: int = 1
    logs_per_shard: int = 1
    encode_batch: int = 4
    on_bad_log: str = "fail"
    device: str = "cpu"  # "cpu" or "cuda" (this rank's GPU): the bytes depend on it
    cpu_threads: int = 1  # intra-op threads for CPU encoding (so do they)
    splits: tuple[str, ...] = SPLITS  # splits whose scenes are cached
    required_splits: tuple[str, ...] = ()  # splits that must come out non-empty (the stage: all of `splits`)
    max_skipped: str = skips.ANY  # pipeline/skips.py: "any", a count or "P%"

    def __post_init__(self) -> None:
        if self.on_bad_log not in ON_BAD_LOG:
            raise UserError(f"cache_latents: on_bad_log {self.on_bad_log!r} is not one of {list(ON_BAD_LOG)}")
        bad = [s for s in self.splits if s not in SPLITS]
        if bad or not self.splits or len(set(self.splits)) != len(self.splits):
            raise UserError(f"cache_latents: splits {list(self.splits)} must be a non-empty subset of {list(SPLITS)}")
        if not set(self.required_splits) <= set(self.splits):
            raise UserError(
                f"cache_latents: required splits {list(self.required_splits)} are not all cached ({list(self.splits)})"
            )
        skips.parse_budget(self.max_skipped, "cache_latents.max_skipped")
        for name in ("stride", "logs_per_shard", "encode_batch", "cpu_threads"):
            if getattr(self, name) < 1:
                raise UserError(f"cache_latents: {name} must be >= 1, got {getattr(self, name)}")

    def to_json(self) -> dict:
        data = asdict(self)
        data["layout"] = self.layout.to_json()
        return data


@dataclass
class Timings:
    """Where a rank's time went: JPEG decode + resize, VAE encode, shard writes."""

    decode_s: float = 0.0
    encode_s: float = 0.0
    write_s: float = 0.0
    frames: int = 0  # images decoded (clip frames and VLM views)
    samples: int = 0

    def add(self, other: Timings) -> None:
        for k, v in asdict(other).items():
            setattr(self, k, getattr(self, k) + v)


def shard_fingerprint(
    config: BuildConfig,
    vae: FrozenVae,
    input_digest: str,
    logs: list[str],
    sizes: dict[str, int],
    log_set: LogSet,
    splits: dict[str, str],
) -> str:
    build = config.to_json()
    del build["max_skipped"], build["required_splits"]  # whether to commit, never a shard's bytes
    # The text features are made at the merge: a shard's bytes never depend on them.
    del build["text_encoder_path"], build["layout"]["text_dim"], build["layout"]["text_len"]
    payload = {
        "format": [FORMAT, VERSION],
        "config": build,
        "vae": vae.digest,
        "input": input_digest,
        "logs": [[name, sizes[name], splits[name], sorted(log_set.entry(name).tokens or ())] for name in logs],
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def encode_log(
    log_set: LogSet,
    name: str,
    split: str,
    vae: FrozenVae,
    config: BuildConfig,
    reader: CutLog | None,
    timings: Timings,
    stats: dict,
) -> LogSamples:
    """All samples of one log.  A log failing the shared contract raises its LogError (skip
    or fail); one this cache cannot decode raises a UserError (always a failure)."""
    layout = config.layout
    tokens, splits, stamps, latents = [], [], [], []
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ROW_KEYS if k != "video_latents"}
    clips: list[np.ndarray] = []

    def flush() -> None:
        if clips:
            t = time.perf_counter()
            latents.append(vae.encode(np.stack(clips)).numpy())
            timings.encode_s += time.perf_counter() - t
            clips.clear()

    t = time.perf_counter()
    scenes = accept_log(log_set.entry(name), split, stride=config.stride, stats=stats, cut=reader)
    if split not in config.splits:
        scenes = []  # accepted like in every cache, but not a split this one keeps
    for scene in scenes:
        decoded = decode_scene(scene, layout, name)
        clips.append(decoded.clip)
        for key, value in decoded.arrays.items():
            columns[key].append(value)
        tokens.append(scene.token)
        splits.append(scene.split)
        stamps.append(int(scene.timestamp_ns))
        timings.frames += layout.clip_frames + len(layout.views)
        timings.decode_s += time.perf_counter() - t
        if len(clips) == config.encode_batch:
            flush()
        t = time.perf_counter()
    timings.decode_s += time.perf_counter() - t  # the last scene's bookkeeping
    flush()
    arrays = {}
    shapes = layout.shapes()
    for key in ROW_KEYS:
        shape, dtype = shapes[key]
        np_dtype = np.dtype(str(dtype).removeprefix("torch."))
        if key == "video_latents":
            arrays[key] = np.concatenate(latents) if latents else np.zeros((0, *shape), np_dtype)
        else:
            arrays[key] = np.stack(columns[key]) if columns[key] else np.zeros((0, *shape), np_dtype)
    timings.samples += len(tokens)
    return LogSamples(name, arrays, tokens, splits, stamps)


def build_shard(
    index: int,
    logs: list[str],
    log_set: LogSet,
    splits: dict[str, str],
    root: Path,
    fingerprint: str,
    vae: FrozenVae,
    config: BuildConfig,
    reader: CutLog | None,
    timings: Timings,
    echo: Callable[[str], None],
) -> None:
    clean_partials(root, index)
    writer = ShardWriter(root, index, config.layout, fingerprint, logs)
    records = []
    try:
        for name in logs:
            stats: dict = {}
            entry = log_set.entry(name)
            try:
                samples = encode_log(log_set, name, splits[name], vae, config, reader, timings, stats)
            except LogError as exc:
                if config.on_bad_log == "fail":
                    raise
                reason = str(exc)  # one line naming the log (accept_log)
                writer.skip(name, reason)
                records.append(log_record(entry, splits[name], 0, stats, reason))
                echo(f"skipped log {name}: {reason}")
                continue
            t = time.perf_counter()
            writer.add(samples)
            records.append(log_record(entry, splits[name], samples.count, stats))
            timings.write_s += time.perf_counter() - t
        t = time.perf_counter()
        final = writer.commit()
        # Beside the committed shard; a shard without it (a crash in between) is rebuilt.
        write_json(final / LOGS_FILE, {"fingerprint": fingerprint, "logs": records})
        timings.write_s += time.perf_counter() - t
    except BaseException:
        writer.abort()
        raise


def _records(root: Path, index: int, fingerprint: str, meta: dict | None = None) -> tuple[dict, list[dict]] | None:
    """A shard's metadata and per-log records when both are of this build (files unchecked)."""
    folder = root / shard_name(index)
    try:
        meta = meta or json.loads((folder / SHARD_META).read_text())
        logs = json.loads((folder / LOGS_FILE).read_text())
    except (OSError, ValueError):
        return None
    if (
        meta.get("fingerprint") != fingerprint
        or logs.get("fingerprint") != fingerprint
        or [r["log"] for r in logs.get("logs", [])] != meta["logs"]
    ):
        return None
    return meta, logs["logs"]


def _complete(root: Path, index: int, fingerprint: str, config: BuildConfig) -> tuple[dict, list[dict]] | None:
    """A reusable shard (complete, of this build, every file verified) with its records, or None."""
    meta = complete_shard(root, index, fingerprint, config.layout)
    return None if meta is None else _records(root, index, fingerprint, meta)


@dataclass
class RankReport:
    rank: int
    world_size: int
    reused: list[int] = field(default_factory=list)
    computed: list[int] = field(default_factory=list)
    timings: Timings = field(default_factory=Timings)


def build_cache(
    logs: LogSet | dict[str, Path],
    out_dir: Path,
    shard_root: Path,
    config: BuildConfig,
    *,
    input_digest: str,
    rank: int = 0,
    world_size: int = 1,
    ranks: Ranks | None = None,
    reader: CutLog | None = None,
    echo: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    vae: FrozenVae | None = None,
    local_rank: int = 0,
    text_encoder: FrozenTextEncoder | None = None,
) -> dict | None:
    """Build this rank's shards, agree, check the skips and splits (every rank), and
    (rank 0) merge, encoding the distinct instructions once; rank 0 returns the summary.
    `reader` replaces the log opener and scene cutter of the contract (tests); a plain
    name -> path mapping is a set whose log ids are the file stems.  `vae` and
    `text_encoder` replace the ones the config names (tests)."""
    ranks = ranks or Ranks()
    echo = echo or (lambda msg: print(f"cache_latents: rank {rank}: {msg}", file=sys.stderr, flush=True))
    log_set = as_log_set(logs)
    if not log_set:
        raise UserError("cache_latents: the log set holds no .mcap logs")
    splits = log_set.splits(config.split_seed)
    require_splits(splits, config.required_splits, "cache_latents")
    if text_encoder is None and config.text_encoder_path:
        check_text_encoder_path(config.text_encoder_path, config.layout)  # before hours of VAE work
    device = f"cuda:{local_rank}" if config.device == "cuda" else "cpu"
    vae = vae or load_vae(config.vae_path or None, config.layout, device, config.cpu_threads)
    shards = plan_shards(list(log_set), config.logs_per_shard)
    sizes = {name: path.stat().st_size for name, path in log_set.items()}
    prints = [shard_fingerprint(config, vae, input_digest, group, sizes, log_set, splits) for group in shards]
    report = RankReport(rank, world_size)

    def build(i: int) -> None:
        if _complete(shard_root, i, prints[i], config) is not None:
            report.reused.append(i)
            echo(f"{shard_name(i)} reused ({', '.join(shards[i])})")
            return
        build_shard(i, shards[i], log_set, splits, shard_root, prints[i], vae, config, reader, report.timings, echo)
        report.computed.append(i)
        echo(f"{shard_name(i)} computed ({', '.join(shards[i])})")

    parts = build_by_rank(
        shards_of_rank(len(shards), rank, world_size),
        build,
        lambda: {"rank": rank, "reused": report.reused, "computed": report.computed, "timings": asdict(report.timings)},
        shard_root / REPORTS,
        rank=rank,
        world_size=world_size,
        ranks=ranks,
        who="cache_latents",
        progress=progress,
    )
    # Every rank reads every shard's records, so all of them stop alike on a bad outcome
    # (the merge re-hashes the files; no rank needs to here).
    metas, records = [], []
    for i in range(len(shards)):
        done = _records(shard_root, i, prints[i])
        if done is None:
            raise UserError(f"cache_latents: {shard_root / shard_name(i)} does not match this build")
        metas.append(done[0])
        records += done[1]
    skipped = [skips.record(r["log"], r["skipped"]) for r in records if r["skipped"]]
    skips.check(
        skipped,
        len(log_set),
        skips.parse_budget(config.max_skipped, "cache_latents.max_skipped"),
        what="logs",
        where="cache_latents",
    )
    counts: dict[str, int] = {}
    for meta in metas:
        for row in meta["rows"]:
            counts[row["split"]] = counts.get(row["split"], 0) + 1
    require_scenes(counts, config.required_splits, records, "cache_latents")
    if rank != 0:
        return None
    if text_encoder is None:
        text_encoder = load_text_encoder(config.text_encoder_path or None, config.layout, device, config.cpu_threads)
        if not config.text_encoder_path:
            echo("text features from the seeded random umT5 stand-in (no text_encoder_path)")
    return _merge(parts, metas, records, skipped, shards, shard_root, out_dir, config, vae, text_encoder)


def _merge(
    parts: list[dict],
    metas: list[dict],
    records: list[dict],
    skipped: list[dict],
    shards: list[list[str]],
    shard_root: Path,
    out_dir: Path,
    config: BuildConfig,
    vae: FrozenVae,
    text_encoder: FrozenTextEncoder,
) -> dict:
    total = Timings()
    reused: list[int] = []
    computed: list[int] = []
    for rep in parts:
        reused += rep["reused"]
        computed += rep["computed"]
        total.add(Timings(**rep["timings"]))
    t = time.perf_counter()
    build = config.to_json()
    del build["vae_path"]  # the VAE is identified by its digest, not where it lives
    del build["text_encoder_path"]  # so is the text encoder (index "text.encoder")
    del build["max_skipped"], build["required_splits"]  # checks that let the build through change no byte
    header = {"vae": vae.describe(), "build": build}
    index = merge_shards(shard_root, metas, out_dir, config.layout, header, text_encoder)
    write_json(out_dir / LOGS_FILE, sorted(records, key=lambda r: r["log"]))
    merge_s = time.perf_counter() - t
    busy = total.decode_s + total.encode_s + total.write_s
    return {
        "samples": index["count"],
        "splits": index["splits"],
        "shards": len(shards),
        "shards_reused": sorted(reused),
        "shards_computed": sorted(computed),
        "logs": len(records),
        skips.METRICS_KEY: sorted(skipped, key=lambda r: r["item"]),
        "anchors": sum(r["anchors"] for r in records),
        "dropped": dropped_totals(records),
        "frames": total.frames,
        "frames_per_s": total.frames / busy if busy > 0 else 0.0,
        "decode_s": total.decode_s,
        "encode_s": total.encode_s,
        "write_s": total.write_s,
        "merge_s": merge_s,
        "texts": index["text"]["count"],
        "text_features_sha256": index["text"]["features"]["sha256"],
        "text_encoder": index["text"]["encoder"]["digest"],
        "text_encode_s": index["text_encode_s"],
        "world_size": len(parts),
    }
