"""File digests, with a stat-keyed cache so unchanged files are not re-read.

A cached digest is trusted only while the file's size, mtime and inode are unchanged;
`verify` always re-reads.  The cache is an optimisation, never a source of truth.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from pathlib import Path

from artifacts.atomic import write_json

CHUNK = 1 << 20


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_json(obj) -> str:
    return sha256_bytes(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode())


def stat_key(path: Path) -> list[int]:
    st = os.stat(path)
    return [st.st_size, st.st_mtime_ns, st.st_ino]


class DigestCache:
    """Digests keyed by absolute path and stat; persisted as one JSON file."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._dirty = False
        try:
            self._entries: dict[str, list] = json.loads(self.path.read_text())
        except (FileNotFoundError, ValueError):
            self._entries = {}

    def digest(self, path: Path, st: os.stat_result | None = None) -> str:
        key = os.path.abspath(path)
        st = st or os.stat(path)
        stat = [st.st_size, st.st_mtime_ns, st.st_ino]
        with self._lock:
            hit = self._entries.get(key)
        if hit is not None and hit[:3] == stat:
            return hit[3]
        value = sha256_file(path)
        with self._lock:
            self._entries[key] = [*stat, value]
            self._dirty = True
        return value

    def remember(self, path: Path, digest: str) -> None:
        with self._lock:
            self._entries[os.path.abspath(path)] = [*stat_key(path), digest]
            self._dirty = True

    def save(self) -> None:
        with self._lock:
            if not self._dirty:
                return
            entries = {k: v for k, v in self._entries.items() if os.path.exists(k)}
            self._dirty = False
        write_json(self.path, entries)
