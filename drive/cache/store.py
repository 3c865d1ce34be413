"""The merged latent cache on disk: one raw array file per key plus `index.json`.

Layout of a cache folder:
    index.json          format, version, layout, rows (token, log, split, time), per-key
                        file/shape/dtype/sha256, shards and their row ranges, the VAE,
                        and `text`: the text encoder, the table's files and its entries
                        (text digest, text, token count)
    skipped.json        every log left out, with the reason
    <key>.bin           [N, ...] C-order little-endian array per row key
    text_features.bin   [K, text_len, text_dim] float32: umT5 features of the K distinct
                        instruction texts (sorted by digest), zero past each text's tokens
    text_index.bin      [N] int64: each row's entry in that table

Opening maps every file as a tensordict `MemoryMappedTensor` (no copy, no decode) and
checks the files against the torchrl spec of the layout; a random batch is then a
memory gather.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from artifacts.atomic import fsync_dir, tmp_name, write_json
from artifacts.hashing import CHUNK
from base.errors import CorruptArtifactError, UserError
from base.sample import SampleContract
from drive.cache.contract import (
    ROW_KEYS,
    SAMPLE_KEYS,
    TEXT_KEY,
    TextRows,
    check_layout,
    check_values,
    decode_instruction,
)
from drive.cache.shards import SHARD_META, shard_name
from drive.cache.text import FrozenTextEncoder, clean_text, load_text_encoder, text_digest

FORMAT = "brainwam-latent-cache"
VERSION = 2  # 2: umT5 text features (text_features.bin, text_index.bin, index "text")
INDEX = "index.json"
SKIPPED = "skipped.json"
TEXT_FEATURES = "text_features.bin"
TEXT_INDEX = "text_index.bin"
VALUE_CHECK_ROWS = 64


def _np_dtype(dtype: torch.dtype) -> np.dtype:
    return np.dtype(str(dtype).removeprefix("torch."))


def _write_array(path: Path, array: np.ndarray) -> dict:
    """An array as a raw little-endian file (temporary name, fsync, rename); its description."""
    tmp = tmp_name(path)
    data = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    return {
        "file": path.name,
        "shape": list(array.shape),
        "dtype": str(array.dtype),
        "sha256": hashlib.sha256(data).hexdigest(),
    }


def write_text_table(out_dir: Path, layout: SampleContract, encoder: FrozenTextEncoder) -> dict:
    """Encode every distinct instruction of the merged rows once; the index's `text` section.

    Texts are the rows' instructions, cleaned as Wan cleans a prompt; the table holds them
    sorted by digest (so it depends on the set of texts only), each row points at its entry.
    """
    if encoder.dim != layout.text_dim or encoder.max_length != layout.text_len:
        raise UserError(
            f"text encoder: gives [{encoder.max_length}, {encoder.dim}] features, the {layout.name} "
            f"layout stores [{layout.text_len}, {layout.text_dim}]"
        )
    raw = np.fromfile(out_dir / "instruction.bin", dtype=np.uint8)
    raw = raw.reshape(-1, layout.shapes()["instruction"][0][0])
    distinct, inverse = np.unique(raw, axis=0, return_inverse=True) if len(raw) else (raw, np.zeros(0, dtype=np.int64))
    texts = [clean_text(decode_instruction(row)) for row in distinct]
    keys = [text_digest(t) for t in texts]
    order = sorted(set(zip(keys, texts)))
    entry = {k: i for i, (k, _) in enumerate(order)}
    t = time.perf_counter()
    feats, counts = encoder.encode([text for _, text in order])
    encode_s = time.perf_counter() - t
    index = np.asarray([entry[keys[int(u)]] for u in np.asarray(inverse).reshape(-1)], dtype=np.int64)
    return {
        "encoder": encoder.describe(),
        "max_length": layout.text_len,
        "dim": layout.text_dim,
        "count": len(order),
        "features": _write_array(out_dir / TEXT_FEATURES, feats.numpy().astype(np.float32)),
        "index": _write_array(out_dir / TEXT_INDEX, index),
        "entries": [{"sha256": k, "text": text, "tokens": int(n)} for (k, text), n in zip(order, counts.tolist())],
        "encode_s": encode_s,
    }


def merge_shards(
    shard_root: Path,
    metas: list[dict],
    out_dir: Path,
    layout: SampleContract,
    header: dict,
    text_encoder: FrozenTextEncoder | None = None,
) -> dict:
    """Concatenate complete shards (in shard order) into `out_dir`; return the index.

    Each shard file is streamed and re-hashed on the way, so a shard damaged after it
    was marked complete cannot slip into the artifact.  Then the distinct instructions
    are encoded once (`text_encoder`; None: the seeded random umT5 of the layout) into
    the text table.  The index is written last.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    metas = sorted(metas, key=lambda m: m["shard"])
    shapes = layout.shapes()
    total = sum(m["count"] for m in metas)
    keys = {}
    for key in ROW_KEYS:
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
        keys[key] = {
            "file": final.name,
            "shape": [total, *shape],
            "dtype": str(dtype).removeprefix("torch."),
            "sha256": whole.hexdigest(),
        }
    rows, shard_rows, skipped, start = [], [], [], 0
    for meta in metas:
        rows.extend(meta["rows"])
        shard_rows.append({"shard": meta["shard"], "logs": meta["logs"], "rows": [start, start + meta["count"]]})
        start += meta["count"]
        skipped.extend(meta["skipped"])
    splits: dict[str, int] = {}
    for row in rows:
        splits[row["split"]] = splits.get(row["split"], 0) + 1
    text = write_text_table(out_dir, layout, text_encoder or load_text_encoder(None, layout))
    encode_s = text.pop("encode_s")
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
        "text": text,
        **header,
    }
    write_json(out_dir / SKIPPED, sorted(skipped, key=lambda s: s["log"]))
    write_json(out_dir / INDEX, index)
    fsync_dir(out_dir)
    return {**index, "text_encode_s": encode_s}


@dataclass
class LatentCache:
    """An opened cache: memory-mapped arrays, row metadata and split selection."""

    path: Path
    index: dict
    layout: SampleContract
    arrays: dict[str, torch.Tensor]  # row keys: memory maps; `text_features`: a TextRows view

    @classmethod
    def open(cls, path: Path | str, check_rows: int = VALUE_CHECK_ROWS) -> LatentCache:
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
            raise UserError(
                f"{where}: {INDEX} format {index.get('format')!r} v{index.get('version')}, "
                f"expected {FORMAT!r} v{VERSION}"
            )
        try:
            layout = SampleContract.from_json(index["layout"])
            count = int(index["count"])
            keys = index["keys"]
        except (KeyError, TypeError, ValueError) as exc:
            raise CorruptArtifactError(f"{where}: {INDEX} lacks {exc}") from None
        if len(index.get("rows", [])) != count:
            raise CorruptArtifactError(f"{where}: {INDEX} has {len(index.get('rows', []))} rows, count {count}")

        def mapped(name: str, info: dict) -> torch.Tensor:
            file = path / info["file"]
            dtype = getattr(torch, info["dtype"], None)
            if not isinstance(dtype, torch.dtype):
                raise UserError(f"{where}: key {name!r} has unknown dtype {info['dtype']!r}")
            shape = torch.Size(info["shape"])
            want = int(np.prod(shape)) * _np_dtype(dtype).itemsize
            if not file.is_file() or file.stat().st_size != want:
                size = file.stat().st_size if file.is_file() else "missing"
                raise CorruptArtifactError(f"{where}: key {name!r} file {file.name} is {size} bytes, expected {want}")
            if want == 0:
                return torch.empty(shape, dtype=dtype)
            return MemoryMappedTensor.from_filename(str(file), dtype=dtype, shape=shape)

        arrays = {}
        for key, info in keys.items():
            if int(info["shape"][0]) != count:
                raise UserError(f"{where}: key {key!r} has {info['shape'][0]} rows, index says {count}")
            arrays[key] = mapped(key, info)
        arrays[TEXT_KEY] = cls._text_rows(index, count, where, mapped)
        check_layout(arrays, layout, where)
        rows = None
        if count and check_rows > 0:
            rows = torch.unique(torch.linspace(0, count - 1, min(count, check_rows)).round().long())
        check_values(arrays, layout, where, rows=rows)
        return cls(path, index, layout, arrays)

    @staticmethod
    def _text_rows(index: dict, count: int, where: str, mapped) -> TextRows:
        try:
            text = index["text"]
            table = mapped(TEXT_KEY, text["features"])
            rows = mapped("text_index", text["index"])
            entries = int(text["count"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CorruptArtifactError(f"{where}: {INDEX} text section lacks {exc}") from None
        if rows.ndim != 1 or rows.shape[0] != count or rows.dtype != torch.int64 or table.shape[0] != entries:
            raise CorruptArtifactError(
                f"{where}: text table {list(table.shape)} / index {list(rows.shape)} do not "
                f"match {entries} entries and {count} rows"
            )
        if count and (int(rows.min()) < 0 or int(rows.max()) >= entries):
            raise CorruptArtifactError(f"{where}: {TEXT_INDEX} points outside the {entries} text entries")
        return TextRows(table, rows)

    def __len__(self) -> int:
        return int(self.index["count"])

    @property
    def texts(self) -> list[dict]:
        """The text table's entries: {sha256, text, tokens}, in table order."""
        return list(self.index["text"]["entries"])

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
        """A batch: fresh tensors copied out of the maps, in the order of `rows`.

        The instruction's text features travel with it: asking for `instruction` also
        gives `text_features`."""
        rows = torch.as_tensor(rows, dtype=torch.long)
        keys = tuple(keys)
        if "instruction" in keys and TEXT_KEY not in keys:
            keys += (TEXT_KEY,)
        return {k: self.arrays[k][rows] for k in keys}
