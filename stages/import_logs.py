"""Bring a folder of recorded MCAP logs into the store as a `log-set` artifact.

This is how real driving data enters a pipeline (the synthetic world is the other way):
every `*.mcap` below `path` is copied into the artifact - bytes, never a hard link, so
rewriting a recording in place cannot change what the store holds - and listed in
`log_set.json` with its log id, size and sha256.  Each file is hashed before the copy
and again where it landed; a source that changes meanwhile is a one-line error.  The
logs are not parsed here beyond their `log-info` metadata (the log id); the caches
validate each one and skip bad ones with a reason (drive/logs/logset.py).  The stage's
fingerprint includes the names, sizes and mtimes of the source files, so adding or
changing a log makes the import run again.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from base.errors import UserError
from pipeline.program import Param, Program, StageContext, need_folder

# The log-set manifest; drive/logs/logset.py is its reader.  Kept free of drive imports so
# that edits to the log reader or the scene cutter do not make imports run again.
LOG_SET_FILE = "log_set.json"
LOG_SET_FORMAT = "brainwam.log-set"
LOG_SET_VERSION = 1
LOG_INFO_METADATA = "log-info"  # drive.logs.reader.LOG_INFO_METADATA
COPY_CHUNK = 8 << 20


def _source_logs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*.mcap") if p.is_file())


def observe(params: dict[str, Any]) -> dict:
    folder = Path(params["path"])
    if not folder.is_dir():
        return {"missing": str(folder)}
    return {
        "files": [
            [p.relative_to(folder).as_posix(), p.stat().st_size, p.stat().st_mtime_ns] for p in _source_logs(folder)
        ]
    }


PROGRAM = Program(
    name="import_logs",
    output_kind="log-set",
    params={"path": Param(str, "", "folder holding the recorded .mcap logs (searched recursively)")},
    doc="Imports recorded MCAP logs as a log-set artifact.",
    observe=observe,
    preflight=lambda params: need_folder("path", params["path"], required="the folder of recorded .mcap logs"),
)


def copy_file(src: Path, dst: Path) -> None:
    """A plain streaming copy, fsynced: `dst` is a new inode with its own bytes."""
    with open(src, "rb") as fin, open(dst, "xb") as fout:
        buf = bytearray(COPY_CHUNK)
        view = memoryview(buf)
        while n := fin.readinto(buf):
            fout.write(view[:n])
        fout.flush()
        os.fsync(fout.fileno())


def log_id_of(path: Path) -> str:
    """The log id a reader will see: `log-info`'s `log_id` (read from the summary's
    metadata index, without reading the messages), else the file's stem.  A file whose
    summary cannot be read keeps its stem; the caches will report what is wrong with it."""
    from mcap.reader import SeekingReader
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f).get_summary()
            for index in summary.metadata_indexes if summary is not None else ():
                if index.name != LOG_INFO_METADATA:
                    continue
                f.seek(index.offset)
                record = next(StreamReader(f, skip_magic=True).records)
                if isinstance(record, Metadata) and record.metadata.get("log_id"):
                    return str(record.metadata["log_id"])
    except Exception:  # noqa: BLE001 - any damage: the stem, and the caches say why
        pass
    return path.stem


def import_file(src: Path, dst: Path, where: str) -> dict:
    """Copy one log and prove the copy: the source's hash before copying must equal the
    hash of what landed.  Returns its size and sha256."""
    from artifacts.hashing import sha256_file

    before_stat = src.stat()
    before = sha256_file(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    copy_file(src, dst)
    landed = sha256_file(dst)
    after_stat = src.stat()
    if landed != before or (after_stat.st_size, after_stat.st_mtime_ns) != (
        before_stat.st_size,
        before_stat.st_mtime_ns,
    ):
        raise UserError(
            f"{where}: {src} changed while it was imported (sha256 {before[:12]} before the copy, "
            f"{landed[:12]} copied); import it again once it is complete"
        )
    here, there = os.stat(dst), before_stat
    if (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino) or here.st_nlink != 1:
        raise UserError(f"{where}: {dst} shares its inode with another file; the store keeps its own copy")
    return {"bytes": here.st_size, "sha256": landed}


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json

    if not ctx.is_rank0:
        return {}
    where = f"stage {ctx.stage}"
    folder = Path(ctx.params["path"])
    if not ctx.params["path"] or not folder.is_dir():
        raise UserError(f"{where}: params.path: {str(folder)!r} is not a folder of logs")
    logs = _source_logs(folder)
    if not logs:
        raise UserError(f"{where}: params.path: no .mcap files below {folder}")
    entries, by_id = [], {}
    for src in logs:
        rel = src.relative_to(folder).as_posix()
        log_id = log_id_of(src)
        if log_id in by_id:
            # Two files of one log would give every scene token twice downstream.
            raise UserError(
                f"{where}: {folder}: {by_id[log_id]} and {rel} are the same log (log_id {log_id!r}); keep one"
            )
        by_id[log_id] = rel
        entries.append({"file": rel, "log_id": log_id, **import_file(src, ctx.out_dir / rel, where)})
    write_json(
        ctx.out_dir / LOG_SET_FILE,
        {
            "format": LOG_SET_FORMAT,
            "version": LOG_SET_VERSION,
            "source": str(folder.resolve()),
            "logs": entries,
        },
    )
    return {"logs": len(entries), "bytes": sum(e["bytes"] for e in entries)}
