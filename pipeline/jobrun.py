"""The job side of a Slurm run: `python -m pipeline.jobrun --store S --run-dir R --stage X`.

Each stage job's batch script execs this.  It

1. reloads the spec exactly as submitted (TOML text + `--set` overrides) from R;
2. re-decides the stage now that its upstream jobs have finished: the upstream stages
   are decided again (each must be cached by now) to get the input digests, so the
   fingerprint is the one the local executor computes; a cached stage exits 0;
3. runs it through the same `Engine.execute` as the local executor (stage lock,
   checkpoint registration, attempt records, commit), with `srun torchrun` launching
   the ranks;
4. on exit 75 (the trainer saved after SIGUSR2/SIGTERM) requeues its own job with
   `scontrol requeue`, so the next attempt resumes from that checkpoint; time-outs
   (the warning came close to the time limit) are bounded by `max_timeouts`, other
   preemptions by `max_preemptions`;
5. when Slurm requeued the job itself while the stage ran (a node of the allocation
   failed), records that requeue and leaves the outcome to the next attempt;
6. on any other failure records it, cancels the jobs downstream and exits non-zero
   (their `afterok` can then never be satisfied).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from artifacts.store import Store
from base.errors import RunError, UserError
from pipeline.bind import BoundStage, bind
from pipeline.engine import Engine, StageResult, noted
from pipeline.executors import slurm
from pipeline.plan import Decision, decide, unselected_input
from pipeline.program import EXIT_PREEMPTED
from pipeline.report import Reporter
from pipeline.spec import PipelineSpec
from pipeline.submission import Submission

# A warning this close to the time limit (beyond the signal lead) means "time-out".
TIMEOUT_MARGIN_S = 30
REQUEUE_WAIT_S = 120


def resolve_inputs(
    store: Store, spec: PipelineSpec, bound: dict[str, BoundStage], stage: str, selected: set[str]
) -> dict[str, dict]:
    """The output manifest of every stage `stage` depends on, decided afresh."""
    done: dict[str, dict] = {}
    ups = spec.upstream_of({stage}) - {stage}
    for name in [n for n in spec.topo_order() if n in ups]:
        if name not in selected:
            done[name] = unselected_input(store, name)
            continue
        d = decide(store, spec, bound[name], done)
        if d.action != "cached":
            raise RunError(
                f"upstream stage {name} has no intact artifact for fingerprint "
                f"{d.fingerprint[:12]} ({'; '.join(d.reasons)})"
            )
        done[name] = d.artifact
    return done


def decide_own(store: Store, sub: Submission, spec: PipelineSpec, b: BoundStage, inputs: dict[str, dict]) -> Decision:
    d = decide(store, spec, b, inputs)
    # --force means "once per submission": an artifact this submission already
    # committed (before a requeue, or by a concurrent job) is not recomputed.
    if d.action == "cached" and b.name in sub.data["force"] and d.artifact["created"] < sub.data["created"]:
        d = decide(store, spec, b, inputs, forced=True)
    return d


def classify(sub: Submission, stage: str, job_id: str) -> str:
    """ "timeout" when the warning came at the end of the time limit, else "preempt"."""
    left = slurm.time_left_s(job_id) if job_id else None
    lead = sub.stages[stage].get("signal_lead", 0)
    return "timeout" if left is not None and left <= lead + TIMEOUT_MARGIN_S else "preempt"


def try_requeue(sub: Submission, stage: str, result: StageResult, executor, note=lambda text: None) -> str | None:
    """Requeue this job to resume; returns why not, or None once requeued."""
    if sub.cancelled:
        return "cancelled (brainwam cancel): not requeued"
    job_id = executor.job_id
    if not job_id:
        return "not inside a Slurm job: not requeued"
    kind = classify(sub, stage, job_id)
    past = [r for r in sub.requeues(stage) if r.get("kind") == kind]
    limit = sub.data["options"]["max_timeouts" if kind == "timeout" else "max_preemptions"]
    if len(past) >= limit:
        return f"{len(past)} requeues after a {kind} already (limit {limit}): not requeued"
    sub.add_requeue(
        stage,
        {"kind": kind, "job_id": job_id, "restart": executor.restart, "time": time.time(), "reason": result.reason},
    )
    # Slurm answers the requeue with SIGTERM to this very process, possibly before
    # `scontrol` returns: die of it at once, since the requeue hold only starts once
    # the batch step is gone (handled, it would linger until KillWait's SIGKILL).
    previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    note(f"requeued job {job_id} ({kind}): the next attempt resumes from the saved checkpoint")
    try:
        slurm.requeue(job_id)
    except RunError as exc:
        signal.signal(signal.SIGTERM, previous)
        return f"requeue refused: {exc}"
    return None


def requeued_by_slurm(sub: Submission, stage: str, result: StageResult, executor, note=lambda text: None) -> bool:
    """True when Slurm itself has requeued this job while the stage ran: a node of the
    allocation failed (NODE_FAIL with --requeue: the survivors get SIGTERM), or an
    operator ran `scontrol requeue`.  The job's restart count has then moved past ours.
    The requeue is recorded, with the failed nodes, for `brainwam status`."""
    if not executor.job_id:
        return False
    state = slurm.job_states([executor.job_id])[executor.job_id]
    if state.restarts <= executor.restart:
        return False
    try:
        lost = slurm.failed_nodes(slurm.allocation_hosts())
    except RunError:
        lost = {}  # requeued all the same; only which node is unknown
    kind = "node_fail" if lost else "requeued"
    sub.add_requeue(
        stage,
        {
            "kind": kind,
            "job_id": executor.job_id,
            "restart": executor.restart,
            "time": time.time(),
            "nodes": lost,
            "reason": result.reason,
        },
    )
    what = ", ".join(f"node {n} failed ({s})" for n, s in sorted(lost.items())) or "no failed node"
    note(f"Slurm requeued job {executor.job_id} ({what}): the next attempt resumes from the last checkpoint")
    return True


def record_silent_requeue(sub: Submission, stage: str, executor) -> None:
    """A restarted job whose attempt before left no requeue record died with it (its
    batch node failed, or it was killed before it could write): say so for `status`."""
    before = executor.restart - 1
    if before < 0 or any(r.get("restart") == before for r in sub.requeues(stage)):
        return
    sub.add_requeue(
        stage,
        {
            "kind": "lost",
            "job_id": executor.job_id,
            "restart": before,
            "time": time.time(),
            "nodes": {},
            "reason": "it left no record (its batch node failed, or it was killed)",
        },
    )


def run(store_root: Path, run_dir: Path, stage: str) -> int:
    store = Store(store_root)
    sub = Submission.load(run_dir)
    reporter = Reporter(stream=sys.stdout)
    if stage not in sub.stages:
        raise UserError(f"{run_dir}: stage {stage!r} is not part of this submission")
    spec = sub.load_spec()
    bound = bind(spec)
    executor = slurm.SrunExecutor()
    engine = Engine(
        store,
        spec,
        bound,
        executor,
        force=sub.data["force"],
        only=sub.data["only"],
        downstream=sub.data["downstream"],
        reporter=reporter,
        argv=sub.data["argv"],
        run_id=sub.run_id,
    )

    def on_signal(signum, _frame):
        # Time limit, scancel or a preemption warning sent to the batch step: pass the
        # same signal on (the ranks save at the step boundary), then decide below.
        executor.forward = signum
        engine.stop.set()

    for sig in (signal.SIGTERM, signal.SIGUSR2, signal.SIGINT):
        signal.signal(sig, on_signal)

    def finish(result: StageResult, rc: int) -> int:
        sub.write_result(stage, result, job_id=executor.job_id, restart=executor.restart)
        reporter.done(stage, result)
        if result.status == "failed":
            downstream = sub.downstream_jobs(stage)
            if downstream:
                reporter.note(
                    stage, "cancelling downstream jobs " + ", ".join(f"{n}={j}" for n, j in sorted(downstream.items()))
                )
                slurm.scancel(list(downstream.values()))
        return rc

    if sub.cancelled:
        return finish(StageResult("skipped", reason="cancelled (brainwam cancel)"), 1)
    record_silent_requeue(sub, stage, executor)
    b = bound[stage]
    try:
        inputs = resolve_inputs(store, spec, bound, stage, sub.selected(spec))
        d = decide_own(store, sub, spec, b, inputs)
    except UserError as exc:
        return finish(StageResult("failed", reason=str(exc), bad_input=True), 2)
    except RunError as exc:
        return finish(StageResult("failed", reason=str(exc)), 1)
    sub.write_stage_state(
        stage,
        {
            "fingerprint": d.fingerprint,
            "action": d.action,
            "reasons": d.reasons,
            "work_dir": str(store.work_dir(stage, d.fingerprint)) if d.fingerprint else None,
            "job_id": executor.job_id,
            "restart": executor.restart,
            "time": time.time(),
        },
    )
    if d.action == "cached":
        return finish(
            StageResult("cached", d.artifact["id"], "; ".join(d.reasons), **noted(d.artifact)),
            0,
        )
    if engine.stop.is_set():
        # Warned before anything ran: nothing to save, but the same way out (requeue).
        result = StageResult("failed", reason="preempted before the stage started", exit_code=EXIT_PREEMPTED)
    else:
        reporter.started(stage, d)
        result = engine.execute(b, d)
    if result.status != "failed":
        return finish(result, 0)
    if requeued_by_slurm(sub, stage, result, executor, note=lambda text: reporter.note(stage, text)):
        # Not this attempt's outcome to report: the next attempt resumes and reports.
        return EXIT_PREEMPTED
    if result.exit_code == EXIT_PREEMPTED:
        why_not = try_requeue(sub, stage, result, executor, note=lambda text: reporter.note(stage, text))
        if why_not is None:
            # `scontrol requeue` ends this job: wait for its SIGTERM rather than exit first.
            time.sleep(REQUEUE_WAIT_S)
            return EXIT_PREEMPTED
        result.reason = f"{result.reason}; {why_not}"
    return finish(result, 2 if result.bad_input else 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pipeline.jobrun")
    parser.add_argument("--store", required=True, type=Path)
    parser.add_argument("--run-dir", required=True, type=Path)
    parser.add_argument("--stage", required=True)
    args = parser.parse_args(argv)
    try:
        return run(args.store, args.run_dir, args.stage)
    except (UserError, RunError) as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
