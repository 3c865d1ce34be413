"""Per-shard cache files and their atomic completion.

A shard is a fixed group of logs (independent of the world size, so the same shard
always holds the same bytes).  Its arrays are raw C-order little-endian files, one per
row key (the text features are encoded once per cache, at the merge), plus `shard.json` (rows, per-file sha256, skipped logs, fingerprint).  The
shard is built in `shard-NNNNN.partial-XXXX/`, fsynced, then renamed to `shard-NNNNN/`:
a folder with that name is complete by construction, and a killed run leaves only
`.partial-*` leftovers, which the next run deletes.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from artifacts.atomic import fsync_dir, fsync_tree, write_json
from artifacts.hashing import sha256_file
from base.sample import SampleContract
from drive.cache.contract import ROW_KEYS

SHARD_META = "shard.json"


def shard_name(index: int) -> str:
    return f"shard-{index:05d}"


def plan_shards(logs: list[str], logs_per_shard: int) -> list[list[str]]:
    """Sorted logs cut into consecutive groups of `logs_per_shard`."""
    ordered = sorted(logs)
    return [ordered[i : i + logs_per_shard] for i in range(0, len(ordered), logs_per_shard)]


def shards_of_rank(num_shards: int, rank: int, world_size: int) -> list[int]:
    """Round-robin: disjoint across ranks, together all shards."""
    return list(range(rank, num_shards, world_size))


@dataclass
class LogSamples:
    """All samples of one log, stacked per key, with their row metadata."""

    log: str
    arrays: dict[str, np.ndarray]
    tokens: list[str]
    splits: list[str]
    timestamps: list[int]

    @property
    def count(self) -> int:
        return len(self.tokens)


@dataclass
class ShardWriter:
    """Appends whole logs to a shard under construction, then commits it."""

    root: Path
    index: int
    layout: SampleContract
    fingerprint: str
    logs: list[str]
    _tmp: Path = field(init=False)
    _rows: list[dict] = field(init=False, default_factory=list)
    _skipped: list[dict] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        self._tmp = self.root / f"{shard_name(self.index)}.partial-{uuid.uuid4().hex[:8]}"
        self._tmp.mkdir()
        for key in ROW_KEYS:
            (self._tmp / f"{key}.bin").touch()

    def add(self, samples: LogSamples) -> None:
        shapes = self.layout.shapes()
        for key in ROW_KEYS:
            arr = samples.arrays[key]
            shape, dtype = shapes[key]
            want_dtype = np.dtype(str(dtype).removeprefix("torch."))
            if arr.dtype != want_dtype or tuple(arr.shape[1:]) != shape or arr.shape[0] != samples.count:
                raise ValueError(
                    f"{samples.log}: {key} is {arr.dtype} {list(arr.shape)}, expected {want_dtype} [{samples.count}, {shape}]"
                )
            with open(self._tmp / f"{key}.bin", "ab") as f:
                f.write(np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<"), copy=False).tobytes())
        for token, split, ts in zip(samples.tokens, samples.splits, samples.timestamps):
            self._rows.append({"token": token, "log": samples.log, "split": split, "timestamp_ns": int(ts)})

    def skip(self, log: str, reason: str) -> None:
        self._skipped.append({"log": log, "reason": reason})

    def commit(self) -> Path:
        files = {}
        for key in ROW_KEYS:
            path = self._tmp / f"{key}.bin"
            files[key] = {"file": path.name, "sha256": sha256_file(path), "bytes": path.stat().st_size}
        write_json(
            self._tmp / SHARD_META,
            {
                "shard": self.index,
                "fingerprint": self.fingerprint,
                "logs": self.logs,
                "count": len(self._rows),
                "rows": self._rows,
                "skipped": self._skipped,
                "files": files,
            },
        )
        fsync_tree(self._tmp)
        final = self.root / shard_name(self.index)
        if final.exists():  # an older, mismatched shard: replace it
            shutil.rmtree(final)
        os.replace(self._tmp, final)
        fsync_dir(self.root)
        return final

    def abort(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)


def clean_partials(root: Path, index: int) -> None:
    """Delete a killed attempt's leftovers of one shard."""
    if root.is_dir():
        for leftover in root.glob(f"{shard_name(index)}.partial-*"):
            shutil.rmtree(leftover, ignore_errors=True)


def complete_shard(root: Path, index: int, fingerprint: str, layout: SampleContract) -> dict | None:
    """The shard's metadata if it is complete, matches `fingerprint` and its files verify."""
    folder = root / shard_name(index)
    try:
        meta = json.loads((folder / SHARD_META).read_text())
    except (OSError, ValueError):
        return None
    if meta.get("fingerprint") != fingerprint or meta.get("shard") != index:
        return None
    shapes = layout.shapes()
    for key in ROW_KEYS:
        info = meta.get("files", {}).get(key)
        path = folder / f"{key}.bin"
        shape, dtype = shapes[key]
        row_bytes = int(np.prod(shape)) * np.dtype(str(dtype).removeprefix("torch.")).itemsize
        if info is None or not path.is_file() or path.stat().st_size != meta["count"] * row_bytes:
            return None
        if sha256_file(path) != info["sha256"]:
            return None
    return meta
