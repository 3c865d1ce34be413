"""Run a bound spec: decide each stage as its inputs become known, launch what must
run (independent stages side by side while worker slots allow), commit outputs as
artifacts, register checkpoints as they complete, and record the run in the ledger.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import socket
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from artifacts.atomic import write_json
from artifacts.checkpoint import DAMAGED_SUFFIX, checkpoint_problems, complete_steps, mark_registered, step_dir
from artifacts.locks import identity
from artifacts.store import DamagedSourceError, Store
from base.errors import RunError, UserError
from pipeline.bind import BoundStage
from pipeline.executors.base import Executor, StageJob
from pipeline.failures import diagnose
from pipeline.ledger import spec_key
from pipeline.openlineage import emit_failed_attempt, emit_stage
from pipeline.plan import Decision, decide, observed_source, plan, select, unselected_input
from pipeline.program import EXIT_BAD_INPUT, EXIT_HALTED, EXIT_PREEMPTED, InputArtifact, StageContext
from pipeline.provenance import environment, git_state
from pipeline.report import Reporter
from pipeline.skips import from_metrics as skipped_of
from pipeline.skips import left_out_of
from pipeline.spec import PipelineSpec

CHECKPOINT_POLL_S = 0.5


@dataclass
class StageResult:
    status: str  # ran | cached | resumed | failed | stopped | skipped
    artifact: str | None = None
    reason: str = ""
    resumed_from_step: int | None = None
    bad_input: bool = False
    checkpoints: list[str] = field(default_factory=list)
    exit_code: int | None = None  # the stage process's exit code when it failed
    # What the stage left out ({item, reason} records, see pipeline/skips.py); None for
    # stages that do not report skips, so their JSON has no `skipped` key.
    skipped: list[dict] | None = None
    # Parts of kept inputs it left out ({what, count, detail, first, more}, see
    # pipeline/skips.py); None for stages that report none.
    left_out: list[dict] | None = None
    wall_s: float | None = None  # seconds this run spent on it (None: not run)
    # The step its last attempt ended at and the signal it saved on (its progress record),
    # when the attempt failed: a stage stopped on a signal saved there and resumes from it.
    stop_step: int | None = None
    stop_signal: str | None = None

    def to_json(self) -> dict:
        out = {
            "status": self.status,
            "artifact": self.artifact,
            "reason": self.reason,
            "resumed_from_step": self.resumed_from_step,
            "wall_s": self.wall_s,
        }
        if self.skipped is not None:
            out["skipped"] = self.skipped
        if self.left_out is not None:
            out["left_out"] = self.left_out
        if self.status == "stopped":
            out["stopped_at_step"] = self.stop_step
        return out


class Engine:
    def __init__(
        self,
        store: Store,
        spec: PipelineSpec,
        bound: dict[str, BoundStage],
        executor: Executor,
        *,
        force=(),
        only=(),
        downstream=(),
        reporter: Reporter | None = None,
        argv: list[str] | None = None,
        run_id: str | None = None,
    ):
        self.store, self.spec, self.bound, self.executor = store, spec, bound, executor
        self.force, self.only, self.downstream = set(force), list(only), list(downstream)
        self.reporter = reporter or Reporter()
        self.stop = threading.Event()
        self.stop_signal: str | None = None  # the signal that stopped the run (see request_stop)
        self.run_id = (
            run_id or time.strftime("%Y%m%d-%H%M%S") + f"-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        )
        self.argv = argv or []
        self.started = time.time()
        self._planned: list[str] = []  # the stages this run covers, in order (the ledger)
        self._running: set[str] = set()

    def request_stop(self, signal_name: str) -> None:
        """Stop the run on `signal_name` (SIGINT, SIGTERM, ...): running stages are
        asked to save and exit, nothing new starts; a rerun resumes."""
        self.stop_signal = self.stop_signal or signal_name
        self.stop.set()

    def _as_stopped(self, result: StageResult) -> StageResult:
        """A stage that ended because it was stopped on a signal (the run's own stop,
        or its ranks saved on one sent to them) is "stopped", not "failed"."""
        if result.status != "failed" or result.bad_input or result.exit_code in (None, EXIT_HALTED):
            return result
        if result.exit_code != EXIT_PREEMPTED and not self.stop.is_set():
            return result
        sig = self.stop_signal or result.stop_signal or "a signal"
        if result.exit_code == EXIT_PREEMPTED and result.stop_step is not None:
            reason = f"stopped at step {result.stop_step} ({sig}); rerun to resume"
        else:
            reason = f"stopped ({sig}) before it finished; rerun to run it again"
        return dataclasses.replace(result, status="stopped", reason=reason)

    # -- the scheduling loop -------------------------------------------------------------
    def run(self) -> dict[str, StageResult]:
        # What every stage that may run needs outside the store is there (a SpecError,
        # exit 2, otherwise), checked before anything starts or the ledger is written.
        plan(
            self.store,
            self.spec,
            self.bound,
            force=sorted(self.force),
            only=self.only,
            downstream=self.downstream,
            strict=False,
        )
        selected = select(self.spec, self.only, self.downstream)
        results: dict[str, StageResult] = {}
        done: dict[str, dict] = {}
        needed = self.spec.upstream_of(selected)
        pending = [n for n in self.spec.topo_order() if n in needed]
        self._planned = list(pending)
        running: dict[Future, tuple[str, int]] = {}
        started: dict[str, float] = {}
        used = 0
        self._ledger(results, final=False)
        with ThreadPoolExecutor(max_workers=max(1, len(pending))) as pool:
            while pending or running:
                for name in list(pending):
                    b = self.bound[name]
                    failed_up = [
                        u
                        for u in b.upstream.values()
                        if u in results and results[u].status in ("failed", "stopped", "skipped")
                    ]
                    if failed_up or (self.stop.is_set() and name in selected):
                        why = (
                            f"upstream {failed_up[0]} {results[failed_up[0]].status}"
                            if failed_up
                            else f"not started: run stopped ({self.stop_signal or 'a signal'})"
                        )
                        results[name] = StageResult("skipped", reason=why)
                        self.reporter.done(name, results[name])
                        pending.remove(name)
                        continue
                    if not all(u in done for u in b.upstream.values()):
                        continue
                    if name not in selected:
                        try:
                            latest = unselected_input(self.store, name)
                        except UserError as exc:
                            results[name] = StageResult("failed", reason=str(exc), bad_input=True)
                            self.reporter.done(name, results[name])
                            pending.remove(name)
                            continue
                        results[name] = StageResult(
                            "cached",
                            latest["id"],
                            "not selected: using its latest artifact",
                            **noted(latest),
                        )
                        done[name] = latest
                        self.reporter.done(name, results[name])
                        pending.remove(name)
                        continue
                    try:
                        d = decide(self.store, self.spec, b, done, forced=name in self.force)
                    except UserError as exc:
                        results[name] = StageResult("failed", reason=str(exc), bad_input=True)
                        self.reporter.done(name, results[name])
                        pending.remove(name)
                        continue
                    if d.action == "cached":
                        results[name] = StageResult(
                            "cached",
                            d.artifact["id"],
                            "; ".join(d.reasons),
                            **noted(d.artifact),
                        )
                        done[name] = d.artifact
                        self.reporter.done(name, results[name])
                        pending.remove(name)
                        continue
                    need = min(b.spec.resources.cpus_per_node(), self.executor.slots())
                    if running and used + need > self.executor.slots():
                        continue
                    used += need
                    pending.remove(name)
                    self.reporter.started(name, d)
                    started[name] = time.monotonic()
                    running[pool.submit(self.execute, b, d)] = (name, need)
                    self._running.add(name)
                    self._ledger(results, final=False)
                if not running:
                    if pending and not self.stop.is_set():
                        continue
                    break
                finished, _ = wait(list(running), timeout=0.5, return_when=FIRST_COMPLETED)
                self.reporter.tick()
                for fut in finished:
                    name, need = running.pop(fut)
                    self._running.discard(name)
                    used -= need
                    result = self._as_stopped(fut.result())
                    result.wall_s = round(time.monotonic() - started[name], 3)
                    results[name] = result
                    if result.status in ("ran", "resumed", "cached"):
                        done[name] = self.store.get(result.artifact)
                    self.reporter.done(name, result)
                    self._ledger(results, final=False)
        self._ledger(results, final=True)
        return results

    # -- one stage -------------------------------------------------------------------------
    def execute(self, b: BoundStage, d: Decision) -> StageResult:
        """Run one decided stage under its lock and commit its artifact: what the
        scheduling loop does for each stage, and what a Slurm job does for its own."""
        lock = self.store.stage_lock(b.name, d.fingerprint)
        lock.acquire(
            on_wait=lambda _owner: self.reporter.note(
                b.name, f"waiting: another run holds this stage ({_holders(lock.processes())})"
            )
        )
        try:
            existing = self.store.find(b.name, d.fingerprint)
            if existing is not None and b.name not in self.force and not self.store.check(existing):
                return StageResult(
                    "cached",
                    existing["id"],
                    "committed by a concurrent run",
                    **noted(existing),
                )
            for name, manifest in d.inputs.items():
                problems = self.store.check(manifest)
                if problems:
                    return StageResult("failed", reason=f"input {name} is corrupt: {problems[0]}", bad_input=True)
            return self._attempt(b, d, lock)
        finally:
            lock.release()

    def _attempt(self, b: BoundStage, d: Decision, lock) -> StageResult:
        work = self.store.work_dir(b.name, d.fingerprint)
        out, ckpt, logs = work / "out", work / "checkpoints", work / "logs"
        shutil.rmtree(out, ignore_errors=True)
        for p in (out, ckpt, logs):
            p.mkdir(parents=True, exist_ok=True)
        inputs = {
            name: InputArtifact(
                name, m["id"], m["kind"], m["stage"], m["version"], m["digest"], self.store.path_of(m["id"]), m
            )
            for name, m in d.inputs.items()
        }
        ctx = StageContext(
            b.name,
            b.program.name,
            b.params,
            self.spec.seed_of(b.name),
            inputs,
            work,
            out,
            ckpt,
            # Each rank lists itself in the stage lock (pipeline/entry.py).
            extra={
                "run_id": self.run_id,
                "fingerprint": d.fingerprint,
                "lock": str(lock.path),
                "lock_token": lock.token,
                # The watcher below registers every checkpoint; retention waits for it.
                "registers_checkpoints": True,
            },
        )
        write_json(work / "context.json", ctx.to_json())
        attempt = len(list(logs.glob("attempt-*.log"))) + 1
        job = StageJob(
            b.name,
            d.fingerprint,
            work,
            work / "context.json",
            logs / f"attempt-{attempt}.log",
            b.spec.resources,
            attempt,
            on_spawn=lock.add_worker,
        )
        watcher = _CheckpointWatcher(self, b, d, ckpt, self.reporter)
        # Before progress.json goes: checkpoints a previous attempt committed while no
        # engine watched are registered with the resume step that attempt reported.
        watcher.start()
        try:
            (work / "progress.json").unlink(missing_ok=True)  # it speaks for this attempt only
            started = time.time()
            record = {
                "attempt": attempt,
                "executor": self.executor.name,
                "run_id": self.run_id,
                "started": started,
                "ended": None,
                "exit_code": None,
                "log": str(job.log_path.relative_to(self.store.root)),
                **self.executor.attempt_info(),
            }
            _append_jsonl(work / "attempts.jsonl", record)  # a killed attempt leaves this much
            self.reporter.watch(b.name, work / "progress.json")
            rc = self.executor.run(job, self.stop)
        finally:
            watcher.finish()
            self.reporter.unwatch(b.name)
        ended = time.time()
        if rc != 0:
            failure = diagnose(
                rc, job.log_path, work / "progress.json", launcher=self.executor.launcher, stopping=self.stop.is_set()
            )
            _append_jsonl(
                work / "attempts.jsonl",
                {**record, "ended": ended, "exit_code": failure.exit_code, "failure": failure.to_json()},
            )
            emit_failed_attempt(self.store, self.spec, b, d, _read_attempts(work / "attempts.jsonl"))
            progress = _read_json(work / "progress.json")
            return StageResult(
                "failed",
                reason=failure.reason(),
                bad_input=failure.exit_code == EXIT_BAD_INPUT,
                checkpoints=watcher.registered,
                exit_code=failure.exit_code,
                stop_step=progress.get("done") if progress.get("unit") == "steps" else None,
                stop_signal=progress.get("signal"),
            )
        _append_jsonl(work / "attempts.jsonl", {**record, "ended": ended, "exit_code": rc})
        try:
            manifest, _ = self._commit_output(b, d, out, ended, watcher)
        except RunError as exc:  # a full disk: nothing committed; the rerun resumes from the last checkpoint
            _append_jsonl(work / "attempts.jsonl", {**record, "ended": ended, "exit_code": 0, "commit_error": str(exc)})
            return StageResult("failed", reason=str(exc), checkpoints=watcher.registered)
        emit_stage(self.store, manifest, _read_attempts(work / "attempts.jsonl"))
        status = "resumed" if manifest.get("resumed_from") else "ran"
        resumed_from = (manifest.get("resumed_from") or {}).get("step")
        reason = f"from step {resumed_from}" if resumed_from else "; ".join(d.reasons)
        return StageResult(
            status,
            manifest["id"],
            reason,
            resumed_from,
            checkpoints=watcher.registered,
            **noted(manifest),
        )

    def _commit_output(self, b: BoundStage, d: Decision, out: Path, ended: float, watcher) -> tuple[dict, bool]:
        work = out.parent
        summary = _read_json(out / "run" / "summary.json")
        env_record = _read_json(out / "run" / "environment.json")
        attempts = _read_attempts(work / "attempts.jsonl")
        resumed_from = summary.get("resumed_from_step")
        return self.store.commit(
            out,
            kind=b.program.output_kind,
            stage=b.name,
            fingerprint=d.fingerprint,
            record={
                **self._lineage_record(b, d),
                "environment": {
                    **environment(),
                    **env_record,
                    "world_size": b.spec.resources.world_size,
                    "nodes": b.spec.resources.nodes,
                    "executor": self.executor.name,
                },
                "started": attempts[0]["started"],
                "ended": ended,
                "metrics": summary,
                "attempts": attempts,
                "resumed_from": watcher.checkpoint_for(resumed_from) if resumed_from else None,
                "checkpoints": watcher.registered,
            },
        )

    def _lineage_record(self, b: BoundStage, d: Decision) -> dict:
        return {
            "program": b.program.name,
            "params": b.params,
            "seed": self.spec.seed_of(b.name),
            "spec": {"source": self.spec.source, "name": self.spec.name},
            "inputs": [
                {
                    "name": n,
                    "id": m["id"],
                    "kind": m["kind"],
                    "stage": m["stage"],
                    "version": m["version"],
                    "digest": m["digest"],
                }
                for n, m in sorted(d.inputs.items())
            ],
            "code": {**git_state(), "digest": d.code["digest"], "files": d.code["files"]},
            "source": observed_source(b),
            "run_id": self.run_id,
        }

    def _ledger(self, results: dict[str, StageResult], final: bool) -> None:
        write_json(
            self.store.runs_dir / f"{self.run_id}.json",
            {
                "run_id": self.run_id,
                "spec": self.spec.source,
                "spec_key": spec_key(self.spec.source),
                "argv": self.argv,
                "executor": self.executor.name,
                **identity(),  # host, boot id, pid, start time: whether the run still runs
                "finished": final,
                "started": self.started,
                "time": time.time(),
                "stop_signal": self.stop_signal,
                "planned": self._planned,
                "running": sorted(self._running),
                "stages": {k: v.to_json() for k, v in results.items()},
            },
        )


# The fields a store commit writes itself; the rest of a manifest is the caller's record.
_STORE_FIELDS = ("schema", "id", "kind", "stage", "version", "fingerprint", "digest", "created", "files")


class _CheckpointWatcher:
    """Registers each complete checkpoint of a running stage as an artifact."""

    def __init__(self, engine: Engine, b: BoundStage, d: Decision, ckpt: Path, reporter: Reporter):
        self.engine, self.b, self.d, self.ckpt, self.reporter = engine, b, d, ckpt, reporter
        self.registered: list[str] = []
        self._by_step: dict[int, str] = {}
        self._damaged: set[int] = set()  # named once; the trainer sets them aside at resume
        self._set_aside: set[str] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        for manifest in self._known():
            self._by_step[manifest["step"]] = manifest["id"]

    def _known(self) -> list[dict]:
        return [
            m
            for m in self.engine.store.all()
            if m["stage"] == f"{self.b.name}.ckpt" and m["fingerprint"] == self.d.fingerprint
        ]

    def start(self) -> None:
        # Checkpoints committed while no engine watched (ranks that outlived a killed
        # engine) are registered before the new attempt's retention can remove them.
        self._repair_stored()
        self._sweep()
        self._thread.start()

    def _repair_stored(self) -> None:
        """A registered checkpoint whose stored copy is damaged is committed again from
        the work folder while an intact folder of that step is there (the store sets the
        damaged copy aside; the bytes, hence the id, are the same, and so is the record);
        otherwise it is named, and `verify` names it too."""
        store = self.engine.store
        for step, aid in sorted(self._by_step.items()):
            old = store.get(aid)
            problems = store.check(old)
            if not problems:
                continue
            folder = step_dir(self.ckpt, step)
            what = f"stored checkpoint step {step} is damaged: {problems[0]}"
            if not folder.is_dir() or checkpoint_problems(folder):
                self.reporter.note(self.b.name, f"{what}; no intact copy left to repair it from")
                continue
            try:
                manifest, _ = store.commit(
                    folder,
                    kind="checkpoint",
                    stage=old["stage"],
                    fingerprint=old["fingerprint"],
                    copy=True,
                    check=checkpoint_problems,
                    record={k: v for k, v in old.items() if k not in _STORE_FIELDS},
                )
            except (FileNotFoundError, DamagedSourceError, RunError) as exc:
                self.reporter.note(self.b.name, f"{what}; not repaired: {exc}")
                continue
            self.reporter.note(
                self.b.name, f"{what}; repaired from {folder.name} as {manifest['stage']}:v{manifest['version']}"
            )

    def finish(self) -> None:
        self._stop.set()
        self._thread.join()
        self._sweep()

    def _name_set_aside(self) -> None:
        """One line for each checkpoint the stage's resume set aside as damaged."""
        for folder in sorted(self.ckpt.glob(f"step-*{DAMAGED_SUFFIX}")):
            if folder.name in self._set_aside:
                continue
            self._set_aside.add(folder.name)
            problems = checkpoint_problems(folder)
            why = problems[0] if problems else "its files no longer match their digests"
            self.reporter.note(self.b.name, f"damaged checkpoint set aside as {folder.name}, not resumed from: {why}")

    def checkpoint_for(self, step: int) -> dict:
        return {"step": step, "checkpoint": self._by_step.get(step)}

    def _resumed_from(self, step: int) -> dict | None:
        """The checkpoint the attempt that wrote `step` resumed from, as its progress
        record says (None for a fresh start, or a record from no such attempt)."""
        start = _read_json(self.ckpt.parent / "progress.json").get("resumed_from")
        if not isinstance(start, int) or not 0 < start < step:
            return None
        return self.checkpoint_for(start)

    def _loop(self) -> None:
        while not self._stop.wait(CHECKPOINT_POLL_S):
            self._sweep()

    def _sweep(self) -> None:
        self._name_set_aside()
        for step in complete_steps(self.ckpt):
            if step in self._by_step or step in self._damaged:
                if step in self._by_step:  # registered by an earlier engine: retention may go on
                    mark_registered(self.ckpt, step, self._by_step[step])
                continue
            folder = step_dir(self.ckpt, step)
            try:
                manifest, _ = self.engine.store.commit(
                    folder,
                    kind="checkpoint",
                    stage=f"{self.b.name}.ckpt",
                    fingerprint=self.d.fingerprint,
                    copy=True,
                    check=checkpoint_problems,  # on the copy: what the store would hold
                    record={
                        **self.engine._lineage_record(self.b, self.d),
                        "step": step,
                        "environment": environment(),
                        "resumed_from": self._resumed_from(step),
                    },
                )
            except FileNotFoundError:
                continue  # removed by retention while we looked; a newer one exists
            except DamagedSourceError as exc:
                if folder.is_dir():  # else retention removed it mid-copy
                    self._damaged.add(step)
                    mark_registered(self.ckpt, step, None, damaged=str(exc))  # never to be registered
                    self.reporter.note(self.b.name, f"checkpoint step {step} not registered, damaged: {exc}")
                continue
            except RunError as exc:  # a full disk: the next sweep tries again
                self.reporter.note(self.b.name, f"checkpoint step {step} not registered yet: {exc}")
                return
            self._by_step[step] = manifest["id"]
            mark_registered(self.ckpt, step, manifest["id"])  # the store holds it: retention may delete it
            self.registered.append(manifest["id"])
            self.reporter.note(self.b.name, f"checkpoint step {step} -> {self.b.name}.ckpt:v{manifest['version']}")


def noted(manifest: dict) -> dict:
    """A committed stage's skip and left_out records (from its metrics), as StageResult
    keywords."""
    metrics = manifest.get("metrics")
    return {"skipped": skipped_of(metrics), "left_out": left_out_of(metrics)}


def _holders(procs: list[dict]) -> str:
    """The processes holding a lock, a dead one named as dead (an engine killed while
    its ranks run on keeps the lock through them)."""
    return (
        ", ".join(
            f"{p.get('role')} pid {p.get('pid')} on {p.get('host')}{' (dead)' if p.get('alive') is False else ''}"
            for p in procs
        )
        or "none left"
    )


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return {}


def _append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _read_attempts(path: Path) -> list[dict]:
    """One record per attempt: the latest line written for each attempt number (an
    attempt killed with the engine keeps `exit_code: null`)."""
    by_attempt: dict[int, dict] = {}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a torn last line from a crash
        by_attempt[rec["attempt"]] = rec
    return [by_attempt[k] for k in sorted(by_attempt)]
