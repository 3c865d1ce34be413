"""Building a latent cache from a set of logs, on one rank or many.

Every rank takes a disjoint, round-robin set of shards (fixed groups of sorted logs),
skips those already complete from an earlier attempt (same fingerprint, files verify),
builds the rest into the persistent shard folder, and reports what it reused and what it
computed.  The ranks then agree that all succeeded (a collective that doubles as the
barrier) and rank 0 concatenates the shards into the output folder with an index.

Ingestion reads each log completely before any of it is written, so a log that fails
half-way (corrupt JPEG at minute 3) leaves nothing behind: in "skip" mode it is recorded
with its reason, in "fail" mode the build stops with that reason.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Protocol

import numpy as np
import torch

from artifacts.atomic import write_json
from drive.cache.contract import SAMPLE_KEYS, CacheLayout
from drive.cache.samples import decode_scene
from drive.cache.shards import (LogSamples, ShardWriter, clean_partials, complete_shard,
                                plan_shards, shard_name, shards_of_rank)
from drive.cache.store import FORMAT, VERSION, merge_shards
from drive.cache.vae import FrozenVae, load_vae
from pipeline.errors import UserError

ON_BAD_LOG = ("skip", "fail")
REPORTS = "reports"


@dataclass(frozen=True)
class BuildConfig:
    """Everything that determines the cache's bytes (besides the logs themselves)."""

    layout: CacheLayout
    vae_path: str = ""
    split_seed: int = 0
    stride: int = 1
    logs_per_shard: int = 1
    encode_batch: int = 4
    on_bad_log: str = "fail"
    device: str = "cpu"            # "cpu" or "cuda" (this rank's GPU): the bytes depend on it
    cpu_threads: int = 1           # intra-op threads for CPU encoding (so do they)

    def __post_init__(self) -> None:
        if self.on_bad_log not in ON_BAD_LOG:
            raise UserError(f"cache_latents: on_bad_log {self.on_bad_log!r} is not one of {list(ON_BAD_LOG)}")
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
    frames: int = 0            # images decoded (clip frames and VLM views)
    samples: int = 0

    def add(self, other: "Timings") -> None:
        for k, v in asdict(other).items():
            setattr(self, k, getattr(self, k) + v)


class Collective(Protocol):
    def any_failed(self, failed: bool) -> bool:
        """Every rank calls it; True when any rank failed.  Acts as a barrier."""


class SingleProcess:
    def any_failed(self, failed: bool) -> bool:
        return failed


class TorchDistributed:
    """The agreement over an initialised torch.distributed group (gloo or NCCL)."""

    def any_failed(self, failed: bool) -> bool:
        import torch.distributed as dist

        flag = torch.tensor([1 if failed else 0], dtype=torch.int64)
        if dist.get_backend() == "nccl":
            flag = flag.cuda()
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())


ReadScenes = Callable[[Path, int, int], Iterable]


def read_scenes(path: Path, split_seed: int, stride: int) -> Iterable:
    from drive.scenes import scenes_from_log

    return scenes_from_log(path, split_seed=split_seed, stride=stride)


def shard_fingerprint(config: BuildConfig, vae: FrozenVae, input_digest: str, logs: list[str],
                      sizes: dict[str, int]) -> str:
    payload = {
        "format": [FORMAT, VERSION],
        "config": config.to_json(),
        "vae": vae.digest,
        "input": input_digest,
        "logs": [[name, sizes[name]] for name in logs],
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def encode_log(path: Path, name: str, vae: FrozenVae, config: BuildConfig, reader: ReadScenes,
               timings: Timings) -> LogSamples:
    """All samples of one log; raises the reader's (or decoder's) UserError unchanged."""
    layout = config.layout
    tokens, splits, stamps, latents = [], [], [], []
    columns: dict[str, list[np.ndarray]] = {k: [] for k in SAMPLE_KEYS if k != "video_latents"}
    clips: list[np.ndarray] = []

    def flush() -> None:
        if clips:
            t = time.perf_counter()
            latents.append(vae.encode(np.stack(clips)).numpy())
            timings.encode_s += time.perf_counter() - t
            clips.clear()

    t = time.perf_counter()
    for scene in reader(path, config.split_seed, config.stride):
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
    timings.decode_s += time.perf_counter() - t     # reading the log's tail
    flush()
    arrays = {}
    for key, (shape, dtype) in layout.shapes().items():
        np_dtype = np.dtype(str(dtype).removeprefix("torch."))
        if key == "video_latents":
            arrays[key] = np.concatenate(latents) if latents else np.zeros((0, *shape), np_dtype)
        else:
            arrays[key] = np.stack(columns[key]) if columns[key] else np.zeros((0, *shape), np_dtype)
    timings.samples += len(tokens)
    return LogSamples(name, arrays, tokens, splits, stamps)


def build_shard(index: int, logs: list[str], paths: dict[str, Path], root: Path, fingerprint: str,
                vae: FrozenVae, config: BuildConfig, reader: ReadScenes, timings: Timings,
                echo: Callable[[str], None]) -> None:
    clean_partials(root, index)
    writer = ShardWriter(root, index, config.layout, fingerprint, logs)
    try:
        for name in logs:
            try:
                samples = encode_log(paths[name], name, vae, config, reader, timings)
            except UserError as exc:
                if config.on_bad_log == "fail":
                    raise
                reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                # Name the log, not where this machine keeps it: same logs, same bytes.
                reason = reason.replace(str(paths[name]), name)
                writer.skip(name, reason)
                echo(f"cache_latents: skipped log {name}: {reason}")
                continue
            t = time.perf_counter()
            writer.add(samples)
            timings.write_s += time.perf_counter() - t
        t = time.perf_counter()
        writer.commit()
        timings.write_s += time.perf_counter() - t
    except BaseException:
        writer.abort()
        raise


@dataclass
class RankReport:
    rank: int
    world_size: int
    reused: list[int] = field(default_factory=list)
    computed: list[int] = field(default_factory=list)
    timings: Timings = field(default_factory=Timings)


def build_cache(logs: dict[str, Path], out_dir: Path, shard_root: Path, config: BuildConfig, *,
                input_digest: str, rank: int = 0, world_size: int = 1,
                collective: Collective | None = None, reader: ReadScenes = read_scenes,
                echo: Callable[[str], None] | None = None, vae: FrozenVae | None = None,
                local_rank: int = 0) -> dict | None:
    """Build this rank's shards, agree, and (rank 0) merge; rank 0 returns the summary."""
    collective = collective or SingleProcess()
    echo = echo or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if not logs:
        raise UserError("cache_latents: the log set holds no .mcap logs")
    device = f"cuda:{local_rank}" if config.device == "cuda" else "cpu"
    vae = vae or load_vae(config.vae_path or None, config.layout, device, config.cpu_threads)
    shards = plan_shards(list(logs), config.logs_per_shard)
    sizes = {name: path.stat().st_size for name, path in logs.items()}
    prints = [shard_fingerprint(config, vae, input_digest, group, sizes) for group in shards]
    report = RankReport(rank, world_size)
    error: UserError | None = None
    try:
        for i in shards_of_rank(len(shards), rank, world_size):
            if complete_shard(shard_root, i, prints[i], config.layout) is not None:
                report.reused.append(i)
                echo(f"cache_latents: rank {rank}: {shard_name(i)} reused ({', '.join(shards[i])})")
                continue
            build_shard(i, shards[i], logs, shard_root, prints[i], vae, config, reader, report.timings, echo)
            report.computed.append(i)
            echo(f"cache_latents: rank {rank}: {shard_name(i)} computed ({', '.join(shards[i])})")
    except UserError as exc:
        error = exc
    if error is None:
        write_json(shard_root / REPORTS / f"rank-{rank}-of-{world_size}.json", {
            "rank": rank, "reused": report.reused, "computed": report.computed,
            "timings": asdict(report.timings)})
    failed = collective.any_failed(error is not None)
    if error is not None:
        raise error
    if failed:
        raise UserError("cache_latents: another rank failed on bad input (see its error line)")
    if rank != 0:
        return None
    return _merge(shards, prints, shard_root, out_dir, config, vae, world_size)


def _merge(shards: list[list[str]], prints: list[str], shard_root: Path, out_dir: Path,
           config: BuildConfig, vae: FrozenVae, world_size: int) -> dict:
    metas = []
    for i in range(len(shards)):
        meta = json.loads((shard_root / shard_name(i) / "shard.json").read_text())
        if meta["fingerprint"] != prints[i]:
            raise UserError(f"cache_latents: {shard_root / shard_name(i)} does not match this build")
        metas.append(meta)
    total = Timings()
    reused: list[int] = []
    computed: list[int] = []
    for r in range(world_size):
        rep = json.loads((shard_root / REPORTS / f"rank-{r}-of-{world_size}.json").read_text())
        reused += rep["reused"]
        computed += rep["computed"]
        total.add(Timings(**rep["timings"]))
    t = time.perf_counter()
    build = config.to_json()
    del build["vae_path"]        # the VAE is identified by its digest, not where it lives
    header = {"vae": vae.describe(), "build": build}
    index = merge_shards(shard_root, metas, out_dir, config.layout, header)
    merge_s = time.perf_counter() - t
    skipped = [s for m in metas for s in m["skipped"]]
    busy = total.decode_s + total.encode_s + total.write_s
    return {
        "samples": index["count"],
        "splits": index["splits"],
        "shards": len(shards),
        "shards_reused": sorted(reused),
        "shards_computed": sorted(computed),
        "skipped_logs": sorted(s["log"] for s in skipped),
        "frames": total.frames,
        "frames_per_s": total.frames / busy if busy > 0 else 0.0,
        "decode_s": total.decode_s,
        "encode_s": total.encode_s,
        "write_s": total.write_s,
        "merge_s": merge_s,
        "world_size": world_size,
    }
