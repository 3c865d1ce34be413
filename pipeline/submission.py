"""A pipeline run on Slurm, seen from the submitting side.

`brainwam run SPEC --executor slurm` decides every stage it can (its inputs known and
cached), submits each stage that is not cached as its own job, with
`--dependency=afterok:<upstream job ids>` for the stages whose inputs are still being
computed, and then (unless `--no-wait`) follows the jobs until every stage has an
outcome.  Each job re-decides its stage when it starts (`pipeline.jobrun`): a
downstream fingerprint depends on the upstream's output digest, known only then.

Everything about one submission lives in the store, so any machine that mounts it can
follow, inspect or cancel the run:

    STORE/slurm/<run-id>/submission.json     the resolved spec (its TOML text and the
                                             --set overrides), flags, and per stage its
                                             job id, upstream stages and submit outcome
    STORE/slurm/<run-id>/scripts/<stage>.sbatch
    STORE/slurm/<run-id>/logs/<stage>.out    the job's own log, appended across requeues
    STORE/slurm/<run-id>/stages/<stage>.json what the job decided (fingerprint, work dir)
    STORE/slurm/<run-id>/results/<stage>.json the stage's outcome, written by its job
    STORE/slurm/<run-id>/requeues/<stage>.jsonl one line per requeue (preempt|timeout;
                                             node_fail|requeued: by Slurm; lost: unreported)
    STORE/slurm/<run-id>/CANCELLED           `brainwam cancel` was here: no requeues
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from artifacts.atomic import write_json, write_text
from artifacts.store import Store
from base.errors import RunError, UserError
from pipeline.bind import BoundStage
from pipeline.engine import StageResult
from pipeline.executors import slurm
from pipeline.plan import decide, plan, select, unselected_input
from pipeline.report import Reporter
from pipeline.spec import PipelineSpec, apply_overrides, parse_spec

POLL_S = 1.0
DEPENDENCY_NEVER = "DependencyNeverSatisfied"


@dataclass
class SlurmOptions:
    wait: bool = True
    signal_lead: int | None = None  # None: a tenth of each stage's time limit (10..300 s)
    max_timeouts: int = 3  # requeues after a time-limit warning, per stage
    max_preemptions: int = 20  # requeues after any other USR2 (preemption), per stage


def spec_key(source: str) -> str:
    """What identifies "the same pipeline" for status and cancel: a built-in name, or
    the spec file's absolute path."""
    return source if source.startswith("builtin:") else str(Path(source).resolve())


class Submission:
    def __init__(self, run_dir: Path, data: dict):
        self.dir = Path(run_dir)
        self.data = data

    # -- files ------------------------------------------------------------------------
    @classmethod
    def create(cls, store: Store, record: dict) -> Submission:
        run_dir = store.root.resolve() / "slurm" / record["run_id"]
        for sub in ("scripts", "logs", "stages", "results", "requeues"):
            (run_dir / sub).mkdir(parents=True, exist_ok=True)
        return cls(run_dir, record)

    @classmethod
    def load(cls, run_dir: Path) -> Submission:
        path = Path(run_dir) / "submission.json"
        try:
            return cls(Path(run_dir), json.loads(path.read_text()))
        except FileNotFoundError:
            raise UserError(f"{path}: no such submission") from None
        except ValueError as exc:
            raise UserError(f"{path}: not valid JSON ({exc})") from None

    @classmethod
    def latest(cls, store: Store, key: str) -> Submission | None:
        """The newest submission of the spec `key` in this store."""
        best = None
        for path in sorted((store.root / "slurm").glob("*/submission.json")):
            try:
                data = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            if data.get("spec", {}).get("key") == key and (best is None or data["created"] > best.data["created"]):
                best = cls(path.parent, data)
        return best

    def save(self) -> None:
        write_json(self.dir / "submission.json", self.data)

    @property
    def run_id(self) -> str:
        return self.data["run_id"]

    @property
    def stages(self) -> dict[str, dict]:
        return self.data["stages"]

    @property
    def cancelled(self) -> bool:
        return (self.dir / "CANCELLED").exists()

    def mark_cancelled(self) -> None:
        write_text(self.dir / "CANCELLED", f"{time.time()}\n")

    def script_path(self, stage: str) -> Path:
        return self.dir / "scripts" / f"{stage}.sbatch"

    def log_path(self, stage: str) -> Path:
        return self.dir / "logs" / f"{stage}.out"

    def write_result(self, stage: str, result: StageResult, **extra) -> None:
        write_json(
            self.dir / "results" / f"{stage}.json",
            {
                **result.to_json(),
                "bad_input": result.bad_input,
                "exit_code": result.exit_code,
                "time": time.time(),
                **extra,
            },
        )

    def result(self, stage: str) -> dict | None:
        return _read_json(self.dir / "results" / f"{stage}.json")

    def write_stage_state(self, stage: str, record: dict) -> None:
        write_json(self.dir / "stages" / f"{stage}.json", record)

    def stage_state(self, stage: str) -> dict | None:
        return _read_json(self.dir / "stages" / f"{stage}.json")

    def add_requeue(self, stage: str, record: dict) -> None:
        path = self.dir / "requeues" / f"{stage}.jsonl"
        with open(path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def requeues(self, stage: str) -> list[dict]:
        path = self.dir / "requeues" / f"{stage}.jsonl"
        try:
            lines = path.read_text().splitlines()
        except FileNotFoundError:
            return []
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except ValueError:
                continue  # a torn last line
        return out

    # -- the spec as submitted ----------------------------------------------------------
    def load_spec(self) -> PipelineSpec:
        s = self.data["spec"]
        spec = parse_spec(s["source"], s["text"])
        apply_overrides(spec, s["overrides"])
        return spec

    def selected(self, spec: PipelineSpec) -> set[str]:
        return select(spec, self.data["only"], self.data["downstream"])

    def job_ids(self) -> dict[str, str]:
        return {n: r["job_id"] for n, r in self.stages.items() if r.get("job_id")}

    def downstream_jobs(self, stage: str) -> dict[str, str]:
        """Job ids of the stages that depend on `stage`, directly or not."""
        out, frontier = {}, [stage]
        while frontier:
            cur = frontier.pop()
            for name, rec in self.stages.items():
                if cur in rec.get("depends_on", []) and name not in out:
                    if rec.get("job_id"):
                        out[name] = rec["job_id"]
                    frontier.append(name)
        return out


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return None


def _run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + f"-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


# -- submitting ----------------------------------------------------------------------------


def in_flight(store: Store, key: str) -> tuple[Submission | None, dict[str, str]]:
    """The latest submission of this spec and its jobs that are still live."""
    sub = Submission.latest(store, key)
    if sub is None or not sub.job_ids():
        return sub, {}
    pending = {n: j for n, j in sub.job_ids().items() if sub.result(n) is None}
    states = slurm.job_states(list(pending.values())) if pending else {}
    return sub, {n: j for n, j in pending.items() if states[j].live}


def submit(
    store: Store,
    spec: PipelineSpec,
    bound: dict[str, BoundStage],
    spec_text: str,
    overrides: list[str],
    *,
    force=(),
    only=(),
    downstream=(),
    options: SlurmOptions | None = None,
    reporter: Reporter | None = None,
    argv: list[str] | None = None,
) -> tuple[Submission, dict[str, StageResult]]:
    """Decide what can be decided now and submit a job for every other stage.

    Returns the submission and the outcomes already known (cached stages, stages
    refused at submit time and their dependents)."""
    options = options or SlurmOptions()
    reporter = reporter or Reporter()
    why = slurm.slurm_unavailable()
    if why:
        raise UserError(f"--executor slurm: {why}")
    for name in force:
        if name not in spec.stages:
            raise UserError(f"--force {name}: no stage {name!r} in {spec.source}")
    key = spec_key(spec.source)
    previous, live = in_flight(store, key)
    if live:
        jobs = ", ".join(f"{n}={j}" for n, j in sorted(live.items()))
        raise RunError(
            f"{spec.source} already has jobs in flight in {store.root} "
            f"(run {previous.run_id}: {jobs}); follow them with `brainwam status`, "
            f"or stop them with `brainwam cancel`"
        )
    # What every stage that may run needs outside the store is there, checked on this
    # host (a shared filesystem's paths) before a job is submitted or anything written.
    plan(store, spec, bound, force=list(force), only=list(only), downstream=list(downstream), strict=False)
    selected = select(spec, list(only), list(downstream))
    needed = spec.upstream_of(selected)
    sub = Submission.create(
        store,
        {
            "run_id": _run_id(),
            "created": time.time(),
            "store": str(store.root.resolve()),
            "spec": {
                "source": spec.source,
                "key": key,
                "name": spec.name,
                "text": spec_text,
                "overrides": list(overrides),
            },
            "force": list(force),
            "only": list(only),
            "downstream": list(downstream),
            "options": {"max_timeouts": options.max_timeouts, "max_preemptions": options.max_preemptions},
            "argv": argv or [],
            "host": socket.gethostname(),
            "cwd": os.getcwd(),
            "python": sys.executable,
            "stages": {},
        },
    )
    results: dict[str, StageResult] = {}
    done: dict[str, dict] = {}
    submitted: list[str] = []
    try:
        for name in [n for n in spec.topo_order() if n in needed]:
            b = bound[name]
            rec = sub.stages[name] = {"depends_on": sorted(set(b.upstream.values())), "job_id": None}
            known = _known_at_submit(store, spec, b, rec, selected, results, done, forced=name in force)
            if known is not None:
                results[name] = known
                rec.update(status=known.status, artifact=known.artifact, reason=known.reason)
                reporter.done(name, known)
                continue
            _submit_stage(sub, store, spec, b, rec, options)
            submitted.append(name)
            sub.save()
            deps = rec["depends_on_jobs"]
            after = f" after {', '.join(deps)}" if deps else ""
            reporter.note(name, f"submitted job {rec['job_id']}{after} ({rec['reason']})")
    except BaseException:
        # Half a pipeline must not run on its own: take back what was submitted.
        slurm.scancel([sub.stages[n]["job_id"] for n in submitted])
        sub.mark_cancelled()
        sub.save()
        raise
    sub.save()
    write_ledger(store, sub, results, final=not submitted)
    return sub, results


def _known_at_submit(
    store: Store,
    spec: PipelineSpec,
    b: BoundStage,
    rec: dict,
    selected: set[str],
    results: dict[str, StageResult],
    done: dict[str, dict],
    *,
    forced: bool,
) -> StageResult | None:
    """The stage's outcome if it is known before any job runs (cached, not selected,
    refused, below a refused stage); None when it needs a job.  Fills `done` with the
    manifests of stages whose output is known, and `rec` with why it runs."""
    ups = rec["depends_on"]
    bad_up = [u for u in ups if u in results and results[u].status in ("failed", "skipped")]
    if bad_up:
        return StageResult("skipped", reason=f"upstream {bad_up[0]} {results[bad_up[0]].status}")
    try:
        if b.name not in selected:
            done[b.name] = unselected_input(store, b.name)
            return StageResult("cached", done[b.name]["id"], "not selected: using its latest artifact")
        if not all(u in done for u in ups):
            rec["reason"] = (
                f"waits for {', '.join(u for u in ups if u not in done)}; reruns only if their output changes"
            )
            return None
        d = decide(store, spec, b, done, forced=forced)
    except UserError as exc:
        return StageResult("failed", reason=str(exc), bad_input=True)
    if d.action == "cached":
        done[b.name] = d.artifact
        return StageResult("cached", d.artifact["id"], "; ".join(d.reasons))
    rec.update(reason="; ".join(d.reasons), resume_step=d.resume_step)
    return None


def _submit_stage(
    sub: Submission, store: Store, spec: PipelineSpec, b: BoundStage, rec: dict, options: SlurmOptions
) -> None:
    """Write the stage's batch script and sbatch it after its upstream jobs."""
    deps = [sub.stages[u]["job_id"] for u in rec["depends_on"] if sub.stages[u].get("job_id")]
    lead = options.signal_lead or slurm.default_signal_lead(b.spec.resources)
    script = slurm.render_script(
        b.spec.resources,
        job_name=f"bw-{spec.name}-{b.name}",
        output=sub.log_path(b.name),
        chdir=Path.cwd(),
        signal_lead=lead,
        store=store.root.resolve(),
        run_dir=sub.dir,
        stage=b.name,
        setup=slurm.site_setup(),
    )
    write_text(sub.script_path(b.name), script)
    rec.update(status="submitted", signal_lead=lead, depends_on_jobs=deps)
    rec["job_id"] = slurm.sbatch(sub.script_path(b.name), deps, slurm.site_sbatch_args())


# -- following -----------------------------------------------------------------------------


def outcome(
    sub: Submission, name: str, known: dict[str, StageResult], state: slurm.JobState | None
) -> StageResult | None:
    """A stage's outcome, or None while its job may still run.  `known` holds the
    outcomes of its upstream stages (stages are visited in topological order)."""
    rec = sub.stages[name]
    if rec.get("status") != "submitted":
        return StageResult(rec["status"], rec.get("artifact"), rec.get("reason", ""))
    res = sub.result(name)
    if res is not None:
        return StageResult(
            res["status"],
            res.get("artifact"),
            res.get("reason", ""),
            res.get("resumed_from_step"),
            bad_input=res.get("bad_input", False),
            exit_code=res.get("exit_code"),
            skipped=res.get("skipped"),
            left_out=res.get("left_out"),
        )
    bad_up = [u for u in rec.get("depends_on", []) if u in known and known[u].status in ("failed", "skipped")]
    if state is not None and state.live and not (bad_up and state.reason == DEPENDENCY_NEVER):
        return None
    if bad_up:
        return StageResult("skipped", reason=f"upstream {bad_up[0]} {known[bad_up[0]].status}")
    if sub.cancelled:
        return StageResult("skipped", reason="cancelled (brainwam cancel)")
    what = state.state if state else "UNKNOWN"
    return StageResult(
        "failed", reason=f"job {rec['job_id']} ended {what} without a result (log: {sub.log_path(name)})"
    )


def poll(sub: Submission, spec: PipelineSpec) -> tuple[dict[str, StageResult], dict[str, slurm.JobState]]:
    """Every stage's outcome so far and the Slurm state of the jobs still open."""
    open_jobs = {n: r["job_id"] for n, r in sub.stages.items() if r.get("job_id") and sub.result(n) is None}
    states = slurm.job_states(list(open_jobs.values())) if open_jobs else {}
    known: dict[str, StageResult] = {}
    for name in [n for n in spec.topo_order() if n in sub.stages]:
        job = sub.stages[name].get("job_id")
        res = outcome(sub, name, known, states.get(job) if job else None)
        if res is not None:
            known[name] = res
    return known, {n: states[j] for n, j in open_jobs.items()}


def wait(store: Store, sub: Submission, reporter: Reporter | None = None) -> dict[str, StageResult]:
    """Follow the jobs until every stage has an outcome; stray dependents of a failed
    stage are cancelled here too."""
    reporter = reporter or Reporter()
    spec = sub.load_spec()
    told: dict[str, str] = {}
    announced = {n for n, r in sub.stages.items() if r.get("status") != "submitted"}
    while True:
        known, states = poll(sub, spec)
        for name, st in states.items():
            label = st.state + (f" ({st.reason})" if st.reason not in ("", "None") else "")
            if told.get(name) != label:
                told[name] = label
                reporter.note(name, f"job {st.job_id} {label}")
            info = sub.stage_state(name)
            if st.state == "RUNNING" and info and info.get("work_dir"):
                reporter.watch(name, Path(info["work_dir"]) / "progress.json")
        for name, res in known.items():
            if name in announced:
                continue
            announced.add(name)
            reporter.unwatch(name)
            reporter.done(name, res)
            if res.status == "skipped" and name in states and states[name].live:
                slurm.scancel([states[name].job_id])
        reporter.tick()
        if len(known) == len(sub.stages):
            write_ledger(store, sub, known, final=True)
            return {n: known[n] for n in sub.stages}
        time.sleep(POLL_S)


def write_ledger(store: Store, sub: Submission, results: dict[str, StageResult], final: bool) -> None:
    write_json(
        store.runs_dir / f"{sub.run_id}.json",
        {
            "run_id": sub.run_id,
            "spec": sub.data["spec"]["source"],
            "argv": sub.data["argv"],
            "executor": "slurm",
            "host": sub.data["host"],
            "pid": os.getpid(),
            "finished": final,
            "time": time.time(),
            "submission": str(sub.dir),
            "jobs": sub.job_ids(),
            "stages": {k: v.to_json() for k, v in results.items()},
        },
    )


# -- status and cancel -----------------------------------------------------------------------


def status(store: Store, key: str) -> dict:
    """Each stage of the latest submission of this spec: job id, Slurm state, outcome."""
    sub = Submission.latest(store, key)
    if sub is None:
        raise UserError(f"{key}: no Slurm submission of this spec in store {store.root}")
    spec = sub.load_spec()
    known, states = poll(sub, spec)
    stages = {}
    for name, rec in sub.stages.items():
        st = states.get(name)
        res = known.get(name)
        info = sub.stage_state(name) or {}
        requeues = sub.requeues(name)
        history = [requeue_text(r) for r in requeues]
        stages[name] = {
            "job_id": rec.get("job_id"),
            "state": st.state if st else ("DONE" if rec.get("job_id") else None),
            "slurm_reason": st.reason if st else None,
            "status": res.status if res else ("running" if st and st.state == "RUNNING" else "pending"),
            "artifact": res.artifact if res else None,
            # What happened on the way, after the outcome's reason: the text form shows it.
            "reason": "; ".join(t for t in [res.reason if res else rec.get("reason", ""), *history] if t),
            "fingerprint": info.get("fingerprint"),
            "requeues": len(requeues),
            "requeue_history": requeues,
            "log": str(sub.log_path(name)) if rec.get("job_id") else None,
        }
    return {
        "run_id": sub.run_id,
        "spec": sub.data["spec"]["source"],
        "submission": str(sub.dir),
        "cancelled": sub.cancelled,
        "stages": stages,
    }


def requeue_text(record: dict) -> str:
    """One requeue as `brainwam status` tells it: why, and which job attempt."""
    kind = record.get("kind")
    where = f"job {record.get('job_id')} restart {record.get('restart')}"
    if kind == "node_fail":
        nodes = ", ".join(f"{n} {s}" for n, s in sorted((record.get("nodes") or {}).items()))
        return f"requeued by Slurm after node failure ({nodes}; {where})"
    if kind == "requeued":
        return f"requeued by Slurm ({where})"
    if kind == "lost":
        return f"restarted by Slurm; {where}: {record.get('reason')}"
    return f"requeued after a {'time-limit warning' if kind == 'timeout' else 'preemption'} ({where})"


def cancel(store: Store, key: str, timeout_s: float = 300.0) -> dict[str, str]:
    """Cancel the live jobs of the latest submission of this spec and wait until they
    have ended.  The marker is written first, so a job that saves on the way out does
    not requeue itself; running stages get SIGTERM from Slurm, save at the step
    boundary and leave a checkpoint the next `brainwam run` resumes from."""
    sub, live = in_flight(store, key)
    if sub is None:
        raise UserError(f"{key}: no Slurm submission of this spec in store {store.root}")
    sub.mark_cancelled()
    slurm.scancel(list(live.values()))
    deadline = time.monotonic() + timeout_s
    while live:
        states = slurm.job_states(list(live.values()))
        if not any(st.live for st in states.values()):
            break
        if time.monotonic() > deadline:
            raise RunError(
                f"cancelled jobs still running after {timeout_s:.0f} s: "
                + ", ".join(j for j, st in states.items() if st.live)
            )
        time.sleep(POLL_S)
    return live
