"""Garbage collection: abandoned temporary dirs, finished work dirs, old checkpoints.

Never removed: a stage's final artifacts, any artifact another artifact lists as an
input, the newest `keep` checkpoints of each run, and anything under a live lock.
"""

from __future__ import annotations

import shutil
from collections import defaultdict
from pathlib import Path

from artifacts.store import Store


def collect(store: Store, keep: int = 2, dry_run: bool = False) -> list[str]:
    removed: list[str] = []
    for tmp in store.artifacts_dir.glob(".tmp-*"):
        removed.append(str(tmp))
        if not dry_run:
            shutil.rmtree(tmp, ignore_errors=True)
    manifests = store.all()
    referenced = {i["id"] for m in manifests for i in m.get("inputs", [])}
    referenced |= {
        m["resumed_from"]["checkpoint"]
        for m in manifests
        if m.get("resumed_from") and m["resumed_from"].get("checkpoint")
    }
    finals = {
        (m["stage"], m["fingerprint"])
        for m in manifests
        if m["kind"] != "checkpoint" or not m["stage"].endswith(".ckpt")
    }
    runs: dict[tuple, list[dict]] = defaultdict(list)
    for m in manifests:
        if m["stage"].endswith(".ckpt"):
            runs[(m["stage"], m["fingerprint"])].append(m)
    for ckpts in runs.values():
        ckpts.sort(key=lambda m: m.get("step", 0))
        for m in ckpts[:-keep] if keep > 0 else ckpts:
            if m["id"] in referenced:
                continue
            removed.append(f"{m['stage']}:v{m['version']} (step {m.get('step')})")
            if not dry_run:
                store.delete(m["id"])
    for stage_dir in store.work_root.iterdir() if store.work_root.exists() else []:
        for work in stage_dir.iterdir():
            if _finished(store, stage_dir.name, work, finals) and not _locked(store, stage_dir.name, work):
                removed.append(str(work))
                if not dry_run:
                    shutil.rmtree(work, ignore_errors=True)
    return removed


def _finished(store: Store, stage: str, work: Path, finals: set) -> bool:
    return any(s == stage and fp.startswith(work.name) for s, fp in finals)


def _locked(store: Store, stage: str, work: Path) -> bool:
    lock = store.locks_dir / f"stage-{stage}-{work.name}.lock"
    from artifacts.locks import FileLock

    return FileLock(lock).held_by_someone()
