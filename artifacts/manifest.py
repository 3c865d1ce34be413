"""The manifest: what an artifact is, what made it, and every file with its digest.

`MANIFEST.json` at an artifact's root is the source of truth about it.  The artifact's
`digest` covers its payload files only; files under `run/` (metrics, event files,
logs) are kept and verified but left out of the digest, so a rerun that produces the
same bytes at a different speed is recognised as the same result downstream.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from artifacts.hashing import DigestCache, sha256_file, sha256_json

MANIFEST = "MANIFEST.json"
RUN_RECORDS = "run"
SCHEMA_VERSION = 1


def list_files(root: Path) -> list[str]:
    """Relative paths of every regular file below `root`, sorted, manifest excluded."""
    out = []
    for dirpath, dirs, files in os.walk(root):
        dirs.sort()
        for name in files:
            rel = os.path.relpath(os.path.join(dirpath, name), root)
            if rel != MANIFEST:
                out.append(rel.replace(os.sep, "/"))
    return sorted(out)


def hash_files(root: Path, cache: DigestCache | None = None) -> dict[str, dict]:
    entries = {}
    for rel in list_files(root):
        path = root / rel
        digest = cache.digest(path) if cache else sha256_file(path)
        entries[rel] = {"sha256": digest, "size": path.stat().st_size}
    return entries


def payload_digest(files: dict[str, dict]) -> str:
    payload = [
        [rel, f["sha256"], f["size"]]
        for rel, f in sorted(files.items())
        if not (rel == RUN_RECORDS or rel.startswith(RUN_RECORDS + "/"))
    ]
    return sha256_json(payload)


def artifact_id(kind: str, stage: str, fingerprint: str, digest: str) -> str:
    return sha256_json([kind, stage, fingerprint, digest])[:16]


def check_files(root: Path, files: dict[str, dict], cache: DigestCache | None) -> list[str]:
    """Problems with the files of an artifact: each names the path.

    With a cache, files whose stat is unchanged since they were hashed are trusted
    (fast, for planning); without one every file is re-read (`verify`).
    """
    problems = []
    for rel, meta in sorted(files.items()):
        path = root / rel
        try:
            st = os.stat(path)  # one stat per file: a cached check is all stats
        except OSError:
            st = None
        if st is None or not stat.S_ISREG(st.st_mode):
            problems.append(f"{path}: missing")
            continue
        if st.st_size != meta["size"]:
            problems.append(f"{path}: size {st.st_size} != recorded {meta['size']}")
            continue
        digest = cache.digest(path, st) if cache else sha256_file(path)
        if digest != meta["sha256"]:
            problems.append(f"{path}: sha256 mismatch (content changed)")
    extra = set(list_files(root)) - set(files)
    problems.extend(f"{root / rel}: not in manifest" for rel in sorted(extra))
    return problems


def identity(m: dict) -> dict:
    """What names an artifact in every listing (diff, lineage): from its manifest, or from
    the input record a consumer's manifest keeps of it."""
    return {
        "id": m["id"],
        "ref": f"{m['stage']}:v{m['version']}",
        "stage": m["stage"],
        "version": m["version"],
        "kind": m["kind"],
        "digest": m["digest"],
    }
