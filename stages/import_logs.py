"""Bring a folder of recorded MCAP logs into the store as a `log-set` artifact.

This is how real driving data enters a pipeline (the synthetic world is the other way):
every `*.mcap` below `path` is hard-linked (or copied across filesystems) into the
artifact and listed in `log_set.json` with its size and sha256.  The logs are not
parsed here; `cache_latents` validates each one and can skip bad ones with a reason.
The stage's fingerprint includes the names, sizes and mtimes of the source files, so
adding or changing a log makes the import run again.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from pipeline.errors import UserError
from pipeline.program import Param, Program, StageContext

LOG_SET_FILE = "log_set.json"


def _source_logs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*.mcap") if p.is_file())


def observe(params: dict[str, Any]) -> dict:
    folder = Path(params["path"])
    if not folder.is_dir():
        return {"missing": str(folder)}
    return {"files": [[p.relative_to(folder).as_posix(), p.stat().st_size, p.stat().st_mtime_ns]
                      for p in _source_logs(folder)]}


PROGRAM = Program(
    name="import_logs",
    output_kind="log-set",
    params={"path": Param(str, "", "folder holding the recorded .mcap logs (searched recursively)")},
    doc="Imports recorded MCAP logs as a log-set artifact.",
    observe=observe,
)


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json
    from artifacts.hashing import sha256_file

    if not ctx.is_rank0:
        return {}
    folder = Path(ctx.params["path"])
    if not ctx.params["path"] or not folder.is_dir():
        raise UserError(f"stage {ctx.stage}: params.path: {str(folder)!r} is not a folder of logs")
    logs = _source_logs(folder)
    if not logs:
        raise UserError(f"stage {ctx.stage}: params.path: no .mcap files below {folder}")
    entries = []
    for src in logs:
        rel = src.relative_to(folder).as_posix()
        dst = ctx.out_dir / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
        entries.append({"file": rel, "log_id": Path(rel).stem, "bytes": dst.stat().st_size,
                        "sha256": sha256_file(dst)})
    write_json(ctx.out_dir / LOG_SET_FILE, {
        "format": "brainwam.log-set", "version": 1, "source": str(folder.resolve()),
        "logs": entries,
    })
    return {"logs": len(entries), "bytes": sum(e["bytes"] for e in entries)}
