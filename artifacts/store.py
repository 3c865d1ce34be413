"""The artifact store: immutable artifact directories, versions, aliases and an index.

Layout under the store root:

    artifacts/<id>/            one immutable artifact; MANIFEST.json is its truth
    artifacts/.tmp-*           a commit in progress (never looks complete; gc drops it)
    work/<stage>/<fp16>/       a stage's work directory: out/, checkpoints/, logs/
    locks/                     cross-host lock files
    runs/                      the run ledger (one JSON per `brainwam run`)
    cache/digests.json         stat-keyed digest cache (an optimisation)
    index.sqlite               query index, rebuilt from the manifests when out of step

An artifact's id is a hash of (kind, stage, fingerprint, payload digest), so committing
the same result twice is a no-op.  Versions `vN` count per stage in commit order;
`STAGE:latest` is the highest.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import sqlite3
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from artifacts.atomic import disk_full, fsync_dir, fsync_tree, no_space_errno, write_json
from artifacts.hashing import DigestCache
from artifacts.locks import FileLock
from artifacts.manifest import (
    MANIFEST,
    SCHEMA_VERSION,
    artifact_id,
    check_files,
    hash_files,
    payload_digest,
)
from base.errors import CorruptArtifactError, DiskFullError, UserError


class DamagedSourceError(UserError):
    """What was to be committed failed its `check` (a checkpoint whose files do not match
    their recorded digests)."""


DEFAULT_STORE = "brainwam-store"
REF_RE = re.compile(r"^(?P<stage>[A-Za-z0-9_.\-@=,+]+):(?P<alias>latest|v(?P<n>\d+))$")
ID_RE = re.compile(r"^[0-9a-f]{16}$")


def default_store_path() -> Path:
    return Path(os.environ.get("BRAINWAM_STORE") or DEFAULT_STORE)


class Store:
    def __init__(self, root: Path | str | None = None, *, create: bool = True):
        """`create`: make the store's folders if missing (commands that write); a
        read-only command passes False and is refused a store that does not exist."""
        # Absolute, so the paths a stage's context.json names hold in a rank started from
        # another folder (a Slurm step, a rerun by hand).
        self.root = (Path(root) if root is not None else default_store_path()).absolute()
        if self.root.exists() and not self.root.is_dir():
            raise UserError(f"--store {self.root}: not a folder")
        if not create and not (self.root / "artifacts").is_dir():
            raise UserError(f"--store {self.root}: no artifact store there (nothing has run with it)")
        self.artifacts_dir = self.root / "artifacts"
        self.work_root = self.root / "work"
        self.locks_dir = self.root / "locks"
        self.runs_dir = self.root / "runs"
        for d in (self.artifacts_dir, self.work_root, self.locks_dir, self.runs_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.digests = DigestCache(self.root / "cache" / "digests.json")
        self._index_synced = False
        self.unreadable: list[str] = []

    # -- locking -------------------------------------------------------------------
    @contextmanager
    def locked(self) -> Iterator[None]:
        """The store-wide lock, held briefly around commits and index writes."""
        lock = FileLock(self.locks_dir / "store.lock", what="the store")
        lock.acquire(timeout=300)
        try:
            yield
        finally:
            lock.release()

    def stage_lock(self, stage: str, fingerprint: str) -> FileLock:
        return FileLock(
            self.locks_dir / f"stage-{stage}-{fingerprint[:16]}.lock", what=f"stage {stage} ({fingerprint[:12]})"
        )

    # -- index -----------------------------------------------------------------------
    def _db(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.root / "index.sqlite", timeout=30)
        db.execute(
            "CREATE TABLE IF NOT EXISTS artifacts (id TEXT PRIMARY KEY, stage TEXT, version INT,"
            " kind TEXT, fingerprint TEXT, digest TEXT, created REAL)"
        )
        return db

    def _sync_index(self, force: bool = False) -> None:
        """Bring the index in step with the manifests on disk (the source of truth)."""
        if self._index_synced and not force:
            return
        on_disk = {p.name for p in self.artifacts_dir.iterdir() if ID_RE.match(p.name)}
        try:
            db = self._db()
            indexed = {row[0] for row in db.execute("SELECT id FROM artifacts")}
        except sqlite3.DatabaseError:
            (self.root / "index.sqlite").unlink(missing_ok=True)
            db = self._db()
            indexed = set()
        with db:
            for gone in indexed - on_disk:
                db.execute("DELETE FROM artifacts WHERE id = ?", (gone,))
            self.unreadable = []
            for new in sorted(on_disk - indexed):
                try:
                    m = self._read_manifest(new)
                except CorruptArtifactError as exc:
                    self.unreadable.append(str(exc))  # `verify` reports it
                    continue
                db.execute(
                    "INSERT OR REPLACE INTO artifacts VALUES (?,?,?,?,?,?,?)",
                    (m["id"], m["stage"], m["version"], m["kind"], m["fingerprint"], m["digest"], m["created"]),
                )
        db.close()
        self._index_synced = True

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        self._sync_index()
        db = self._db()
        try:
            return list(db.execute(sql, args))
        finally:
            db.close()

    # -- reading ---------------------------------------------------------------------
    def path_of(self, artifact_id: str) -> Path:
        return self.artifacts_dir / artifact_id

    def _read_manifest(self, artifact_id: str) -> dict:
        path = self.path_of(artifact_id) / MANIFEST
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise CorruptArtifactError(f"{path}: manifest missing") from None
        except ValueError as exc:
            raise CorruptArtifactError(f"{path}: manifest is not valid JSON ({exc})") from None

    def get(self, ref: str) -> dict:
        """Resolve an artifact id, `STAGE:latest` or `STAGE:vN` to its manifest."""
        if ID_RE.match(ref):
            if self.path_of(ref).is_dir():
                return self._read_manifest(ref)
            raise UserError(f"no artifact {ref} in the store {self.root}")
        m = REF_RE.match(ref)
        if not m:
            raise UserError(f"{ref!r} is not an artifact id, STAGE:latest or STAGE:vN")
        stage = m["stage"]
        if m["alias"] == "latest":
            rows = self._query("SELECT id FROM artifacts WHERE stage = ? ORDER BY version DESC LIMIT 1", (stage,))
        else:
            rows = self._query("SELECT id FROM artifacts WHERE stage = ? AND version = ?", (stage, int(m["n"])))
        if not rows:
            raise UserError(f"no artifact {ref} in store {self.root}")
        return self._read_manifest(rows[0][0])

    def find(self, stage: str, fingerprint: str) -> dict | None:
        rows = self._query(
            "SELECT id FROM artifacts WHERE stage = ? AND fingerprint = ? ORDER BY version DESC", (stage, fingerprint)
        )
        return self._read_manifest(rows[0][0]) if rows else None

    def latest(self, stage: str) -> dict | None:
        rows = self._query("SELECT id FROM artifacts WHERE stage = ? ORDER BY version DESC LIMIT 1", (stage,))
        return self._read_manifest(rows[0][0]) if rows else None

    def all(self) -> list[dict]:
        """Every readable manifest; unreadable ones are listed in `self.unreadable`."""
        out = []
        for (aid,) in self._query("SELECT id FROM artifacts ORDER BY stage, version"):
            try:
                out.append(self._read_manifest(aid))
            except CorruptArtifactError as exc:
                if str(exc) not in self.unreadable:
                    self.unreadable.append(str(exc))
        return out

    # -- verification ------------------------------------------------------------------
    def check(self, manifest: dict, full: bool = False) -> list[str]:
        """Problems with an artifact's files; `full` re-reads every byte."""
        problems = check_files(self.path_of(manifest["id"]), manifest["files"], None if full else self.digests)
        if not full:
            self._save_digests()
        return problems

    def _save_digests(self) -> None:
        # An optimisation: on a full disk the digests are computed again next time.
        with contextlib.suppress(DiskFullError):
            self.digests.save()

    def _damaged(self, artifact_id: str) -> bool:
        try:
            return bool(self.check(self._read_manifest(artifact_id)))
        except CorruptArtifactError:
            return True

    # -- writing -----------------------------------------------------------------------
    def commit(
        self,
        src: Path,
        *,
        kind: str,
        stage: str,
        fingerprint: str,
        record: dict,
        copy: bool = False,
        check: Callable[[Path], list[str]] | None = None,
    ) -> tuple[dict, bool]:
        """Make `src` an artifact.  Returns (manifest, created).

        `src` is moved into the store, or copied with `copy` (checkpoints the trainer
        still owns: bytes, never a hard link, so damage to the work folder cannot reach
        the store).  `check`, given, looks at what arrived (the copy) first; a problem
        raises `DamagedSourceError` and nothing is committed.  `record` carries the
        lineage fields (params, inputs, code, environment, times, metrics, attempts...).
        """
        src = Path(src)
        final: Path | None = None
        tmp = self.artifacts_dir / f".tmp-{uuid.uuid4().hex[:16]}"
        try:
            if copy:
                _copy_tree(src, tmp)
            else:
                os.rename(src, tmp)
            problems = check(tmp) if check is not None else []
            if problems:
                raise DamagedSourceError(problems[0].replace(str(tmp), str(src)))
            files = hash_files(tmp, self.digests)
            digest = payload_digest(files)
            aid = artifact_id(kind, stage, fingerprint, digest)
            final = self.path_of(aid)
            with self.locked():
                if final.is_dir():
                    if not self._damaged(aid):
                        shutil.rmtree(tmp) if copy else os.rename(tmp, src)
                        return self._read_manifest(aid), False
                    # Same result, but the stored copy is damaged: set it aside (gc
                    # removes it) and commit the fresh bytes as a new version.
                    os.rename(final, self.artifacts_dir / f".tmp-corrupt-{aid}-{uuid.uuid4().hex[:6]}")
                self._index_synced = False
                rows = self._query("SELECT MAX(version) FROM artifacts WHERE stage = ?", (stage,))
                version = (rows[0][0] or 0) + 1
                manifest = {
                    "schema": SCHEMA_VERSION,
                    "id": aid,
                    "kind": kind,
                    "stage": stage,
                    "version": version,
                    "fingerprint": fingerprint,
                    "digest": digest,
                    "created": _now(),
                    **record,
                    "files": files,
                }
                write_json(tmp / MANIFEST, manifest)
                fsync_tree(tmp)
                os.rename(tmp, final)
                fsync_dir(self.artifacts_dir)
                # Committed.  The digest cache and the index are derived from the
                # manifests, so a full disk from here on costs only their upkeep.
                for rel in files:
                    self.digests.remember(final / rel, files[rel]["sha256"])
                self._save_digests()
                try:
                    db = self._db()
                    try:
                        with db:
                            db.execute(
                                "INSERT OR REPLACE INTO artifacts VALUES (?,?,?,?,?,?,?)",
                                (aid, stage, version, kind, fingerprint, digest, manifest["created"]),
                            )
                    finally:
                        db.close()
                except sqlite3.OperationalError as exc:
                    if getattr(exc, "sqlite_errorcode", None) != sqlite3.SQLITE_FULL:
                        raise
                    self._index_synced = False  # the next query re-reads the manifests
                return manifest, True
        except (OSError, DiskFullError) as exc:
            code = no_space_errno(exc)
            if code is None:
                raise
            raise disk_full(final or src, code, what=f"artifact {stage}") from exc
        finally:
            if tmp.exists() and not copy and not src.exists():
                # Moved in but not committed: the stage's output goes back where it
                # was, so a failed commit loses nothing (a rerun commits it).
                (tmp / MANIFEST).unlink(missing_ok=True)
                with contextlib.suppress(OSError):
                    os.rename(tmp, src)
            elif tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def delete(self, artifact_id: str) -> None:
        """Remove an artifact (gc only): renamed aside first so it never looks half-there."""
        path = self.path_of(artifact_id)
        aside = self.artifacts_dir / f".tmp-deleting-{artifact_id}-{uuid.uuid4().hex[:6]}"
        with self.locked():
            os.rename(path, aside)
            self._index_synced = False
            db = self._db()
            with db:
                db.execute("DELETE FROM artifacts WHERE id = ?", (artifact_id,))
            db.close()
        shutil.rmtree(aside, ignore_errors=True)

    def work_dir(self, stage: str, fingerprint: str) -> Path:
        return self.work_root / stage / fingerprint[:16]


def _copy_tree(src: Path, dst: Path) -> None:
    """Copy every file of `src` into `dst` (bytes, not links)."""
    for dirpath, _dirs, files in os.walk(src):
        rel = os.path.relpath(dirpath, src)
        target = dst / rel if rel != "." else dst
        target.mkdir(parents=True, exist_ok=True)
        for name in files:
            if name == MANIFEST:
                continue
            shutil.copyfile(os.path.join(dirpath, name), target / name)


def _now() -> float:
    import time

    return time.time()
