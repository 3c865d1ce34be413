"""The merged latent cache on disk: one raw array file per key plus `index.json`.

Layout of a cache folder:
    index.json          format, version, layout, rows (token, log, split, time), per-key
                        file/shape/dtype/sha256, shards and their row ranges, the VAE
    skipped.json        every log left out, with the reason
    <key>.bin           [N, ...] C-order little-endian array per sample key

Opening maps every file as a tensordict `MemoryMappedTensor` (no copy, no decode) and
checks the files against the torchrl spec of the layout; a random batch is then a
memory gather.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from artifacts.atomic import fsync_dir, tmp_name, write_json
from drive.cache.contract import SAMPLE_KEYS, CacheLayout, check_layout, check_values
from artifacts.hashing import CHUNK
from drive.cache.shards import SHARD_META, shard_name
from pipeline.errors import CorruptArtifactError, UserError

FORMAT = "brainwam-latent-cache"
VERSION = 1
INDEX = "index.json"
SKIPPED = "skipped.json"
VALUE_CHECK_ROWS = 64


def _np_dtype(dtype: torch.dtype) -> np.dtype:
    return np.dtype(str(dtype).removeprefix("torch."))


def merge_shards(shard_root: Path, metas: list[dict], out_dir: Path, layout: CacheLayout,
                 header: dict) -> dict:
    """Concatenate complete shards (in shard order) into `out_dir`; return the index.

    Each shard file is streamed and re-hashed on the way, so a shard damaged after it
    was marked complete cannot slip into the artifact.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    metas = sorted(metas, key=lambda m: m["shard"])
    shapes = layout.shapes()
    total = sum(m["count"] for m in metas)
    keys = {}
    for key in SAMPLE_KEYS:
        final = out_dir / f"{key}.bin"
        tmp = tmp_name(final)
        whole = hashlib.sha256()
        with open(tmp, "wb") as dst:
            for meta in metas:
                src_path = shard_root / shard_name(meta["shard"]) / f"{key}.bin"
                part = hashlib.sha256()
                with open(src_path, "rb") as src:
                    while block := src.read(CHUNK):
                        part.update(block)
                        whole.update(block)
                        dst.write(block)
                if part.hexdigest() != meta["files"][key]["sha256"]:
                    tmp.unlink(missing_ok=True)
                    raise CorruptArtifactError(f"{src_path}: sha256 differs from its {SHARD_META}")
            dst.flush()
            os.fsync(dst.fileno())
        tmp.replace(final)
        shape, dtype = shapes[key]
        keys[key] = {"file": final.name, "shape": [total, *shape], "dtype": str(dtype).removeprefix("torch."),
                     "sha256": whole.hexdigest()}
    rows, shard_rows, skipped, start = [], [], [], 0
    for meta in metas:
        rows.extend(meta["rows"])
        shard_rows.append({"shard": meta["shard"], "logs": meta["logs"], "rows": [start, start + meta["count"]]})
        start += meta["count"]
        skipped.extend(meta["skipped"])
    splits: dict[str, int] = {}
    for row in rows:
        splits[row["split"]] = splits.get(row["split"], 0) + 1
    index = {
        "format": FORMAT,
        "version": VERSION,
        "layout": layout.to_json(),
        "count": total,
        "keys": keys,
        "rows": rows,
        "splits": dict(sorted(splits.items())),
        "shards": shard_rows,
        "skipped": len(skipped),
        **header,
    }
    write_json(out_dir / SKIPPED, sorted(skipped, key=lambda s: s["log"]))
    write_json(out_dir / INDEX, index)
    fsync_dir(out_dir)
    return index


@dataclass
class LatentCache:
    """An opened cache: memory-mapped arrays, row metadata and split selection."""

    path: Path
    index: dict
    layout: CacheLayout
    arrays: dict[str, torch.Tensor]

    @classmethod
    def open(cls, path: Path | str, check_rows: int = VALUE_CHECK_ROWS) -> "LatentCache":
        """Map a cache and check it against the sample contract.

        Shapes and dtypes are checked for every key; values (bounds, one-hot command)
        on `check_rows` evenly spaced rows (all rows when `check_rows` <= 0).
        """
        from tensordict import MemoryMappedTensor

        path = Path(path)
        where = f"latent cache {path}"
        try:
            index = json.loads((path / INDEX).read_text())
        except FileNotFoundError:
            raise UserError(f"{where}: no {INDEX}") from None
        except ValueError as exc:
            raise CorruptArtifactError(f"{where}: {INDEX} is not JSON ({exc})") from None
        if index.get("format") != FORMAT or index.get("version") != VERSION:
            raise UserError(f"{where}: {INDEX} format {index.get('format')!r} v{index.get('version')}, "
                            f"expected {FORMAT!r} v{VERSION}")
        try:
            layout = CacheLayout.from_json(index["layout"])
            count = int(index["count"])
            keys = index["keys"]
        except (KeyError, TypeError, ValueError) as exc:
            raise CorruptArtifactError(f"{where}: {INDEX} lacks {exc}") from None
        if len(index.get("rows", [])) != count:
            raise CorruptArtifactError(f"{where}: {INDEX} has {len(index.get('rows', []))} rows, count {count}")
        arrays = {}
        for key, info in keys.items():
            file = path / info["file"]
            dtype = getattr(torch, info["dtype"], None)
            if not isinstance(dtype, torch.dtype):
                raise UserError(f"{where}: key {key!r} has unknown dtype {info['dtype']!r}")
            shape = torch.Size(info["shape"])
            want = int(np.prod(shape)) * _np_dtype(dtype).itemsize
            if not file.is_file() or file.stat().st_size != want:
                size = file.stat().st_size if file.is_file() else "missing"
                raise CorruptArtifactError(f"{where}: key {key!r} file {file.name} is {size} bytes, expected {want}")
            if shape[0] != count:
                raise UserError(f"{where}: key {key!r} has {shape[0]} rows, index says {count}")
            if want == 0:
                arrays[key] = torch.empty(shape, dtype=dtype)
            else:
                arrays[key] = MemoryMappedTensor.from_filename(str(file), dtype=dtype, shape=shape)
        check_layout(arrays, layout, where)
        rows = None
        if count and check_rows > 0:
            rows = torch.unique(torch.linspace(0, count - 1, min(count, check_rows)).round().long())
        check_values(arrays, layout, where, rows=rows)
        return cls(path, index, layout, arrays)

    def __len__(self) -> int:
        return int(self.index["count"])

    @property
    def tokens(self) -> list[str]:
        return [r["token"] for r in self.index["rows"]]

    @property
    def skipped(self) -> list[dict]:
        return json.loads((self.path / SKIPPED).read_text())

    def rows_of(self, split: str | None) -> torch.Tensor:
        """Row numbers of one split (all rows for None), in cache order."""
        if split is None:
            return torch.arange(len(self))
        known = set(self.index["splits"]) | {"train", "val", "test"}
        if split not in known:
            raise UserError(f"latent cache {self.path}: unknown split {split!r}; has {sorted(self.index['splits'])}")
        return torch.tensor([i for i, r in enumerate(self.index["rows"]) if r["split"] == split], dtype=torch.long)

    def gather(self, rows: torch.Tensor, keys: tuple[str, ...] = SAMPLE_KEYS) -> dict[str, torch.Tensor]:
        """A batch: fresh tensors copied out of the maps, in the order of `rows`."""
        rows = torch.as_tensor(rows, dtype=torch.long)
        return {k: self.arrays[k][rows] for k in keys}

    def as_tensordict(self):
        from tensordict import TensorDict

        return TensorDict(dict(self.arrays), batch_size=[len(self)])
