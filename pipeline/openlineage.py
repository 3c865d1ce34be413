"""OpenLineage run events for artifacts, written with the official client.

`brainwam lineage REF --openlineage PATH` writes the events of REF and everything
upstream of it, one JSON event a line; `emit_stage` and `emit_failed_attempt` send the
events of stage attempts as they end, when `BRAINWAM_OPENLINEAGE` (a file) or the
client's own `OPENLINEAGE_URL` / `OPENLINEAGE_CONFIG` is set.

The mapping, from what a manifest records:

- job: one per stage, namespace `brainwam`, name `<pipeline>.<stage>`; facets `jobType`
  and `brainwam_code` (program, commit, dirty, code digest);
- run: one per stage attempt, a START event at its start and COMPLETE, FAIL (non-zero
  exit, with `errorMessage`) or ABORT (killed with the engine: no exit recorded; timed at
  the next attempt's start, the first moment it is known to have ended) at its end.
  The runId is a UUID5 of (stage, fingerprint, attempt number, start time), all known
  while the attempt runs, so live events and a later export agree and an attempt listed
  by two manifests keeps one id.  Facets: `parent` (the `brainwam run` that ran it, job
  `<pipeline>`), `processing_engine`, `brainwam_params`, `brainwam_attempt`;
- datasets: artifacts, namespace `brainwam://<store path>`, name `<stage>:v<version>`,
  facets `version` (the artifact id) and `brainwam_artifact` (id, kind, payload sha256).
  The inputs are the upstream artifacts; the COMPLETE event's output is the artifact.

An artifact's runs are its trailing attempts: the one that committed it and those since
the previous successful attempt of the same work folder.  Earlier attempts are
described with the artifact's own record (params, code), which the shared fingerprint
makes the same in all that can change the result.  An artifact with no recorded attempt
(a checkpoint registered while its stage ran) gets one run timed at its commit.

The client is imported only when events are made: planning and `brainwam run` without
an emitter never load it.
"""

from __future__ import annotations

import fcntl
import logging
import os
import threading
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from artifacts.store import Store
from base.errors import UserError
from pipeline.program import EXIT_BAD_INPUT, EXIT_HALTED, EXIT_PREEMPTED

if TYPE_CHECKING:
    from pipeline.bind import BoundStage
    from pipeline.plan import Decision
    from pipeline.spec import PipelineSpec

log = logging.getLogger(__name__)

NAMESPACE = "brainwam"
PRODUCER = "urn:brainwam:pipeline"
ENV_FILE = "BRAINWAM_OPENLINEAGE"
_RUN_IDS = uuid.uuid5(uuid.NAMESPACE_URL, "urn:brainwam:openlineage:run")
_IMPORT = threading.Lock()
_EXIT_NAMES = {EXIT_BAD_INPUT: "bad input", EXIT_HALTED: "halted", EXIT_PREEMPTED: "preempted"}

# The JSON Schemas of our own facets (each a facet of the spec's kind: RunFacet, ...).
_SPEC = "https://openlineage.io/spec/2-0-2/OpenLineage.json#/$defs/"
_FACET_URN = "urn:brainwam:openlineage:facets:1-0-0:"
ARTIFACT_FACET = _FACET_URN + "BrainwamArtifactDatasetFacet"
CODE_FACET = _FACET_URN + "BrainwamCodeJobFacet"
PARAMS_FACET = _FACET_URN + "BrainwamParamsRunFacet"
ATTEMPT_FACET = _FACET_URN + "BrainwamAttemptRunFacet"
_SHA256 = {"type": "string", "pattern": "^[0-9a-f]{64}$"}


def _facet_schema(url: str, base: str, properties: dict, required: list[str]) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": url,
        "allOf": [{"$ref": _SPEC + base}, {"type": "object", "properties": properties, "required": required}],
    }


FACET_SCHEMAS = {
    ARTIFACT_FACET: _facet_schema(
        ARTIFACT_FACET,
        "DatasetFacet",
        {
            "artifactId": {"type": "string", "pattern": "^[0-9a-f]{16}$"},
            "kind": {"type": "string"},
            "stage": {"type": "string"},
            "version": {"type": "integer", "minimum": 1},
            "sha256": {**_SHA256, "description": "the artifact's payload digest (its manifest's `digest`)"},
        },
        ["artifactId", "kind", "stage", "version", "sha256"],
    ),
    CODE_FACET: _facet_schema(
        CODE_FACET,
        "JobFacet",
        {
            "program": {"type": "string"},
            "commit": {"type": "string"},
            "dirty": {"type": "boolean"},
            "codeDigest": {**_SHA256, "description": "digest of the program's source files"},
        },
        ["program", "codeDigest"],
    ),
    PARAMS_FACET: _facet_schema(
        PARAMS_FACET,
        "RunFacet",
        {"params": {"type": "object"}, "seed": {"type": "integer"}, "fingerprint": {"type": "string"}},
        ["params", "fingerprint"],
    ),
    ATTEMPT_FACET: _facet_schema(
        ATTEMPT_FACET,
        "RunFacet",
        {
            "attempt": {"type": "integer", "minimum": 1},
            "executor": {"type": "string"},
            "engineRunId": {"type": "string"},
            "exitCode": {"type": "integer"},
            "log": {"type": "string", "description": "the attempt's log, relative to the store"},
            "failure": {"type": "object"},
            "details": {"type": "object", "description": "what the executor recorded (Slurm job id, ...)"},
        },
        ["attempt"],
    ),
}


# -- export -----------------------------------------------------------------------------


def export(store: Store, ref: str, path: Path | str) -> tuple[int, int]:
    """Write the events of REF and its upstream to exactly `path` (replaced whole).

    Returns (events, artifacts)."""
    _load_client()
    from openlineage.client.transport.file import FileConfig, FileTransport

    path = Path(path)
    if not path.parent.is_dir():
        raise UserError(f"--openlineage {path}: folder {path.parent} does not exist")
    manifests = upstream(store, store.get(ref))
    events = [e for m in manifests for e in events_of(store, m)]
    # append=True: the transport writes to exactly this path (otherwise it adds a
    # timestamp per event); a temporary file renamed over `path` replaces it whole.
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        transport = FileTransport(FileConfig(log_file_path=str(tmp), append=True))
        tmp.touch()
        for event in events:
            transport.emit(event)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # the transport wraps its OSErrors
        raise UserError(f"--openlineage {path}: cannot write it ({exc})") from None
    finally:
        tmp.unlink(missing_ok=True)
    return len(events), len(manifests)


def upstream(store: Store, root: dict) -> list[dict]:
    """`root` and the manifests upstream of it, inputs before the artifacts made from them.
    An input no longer in the store stays an input dataset, with no runs of its own."""
    order: list[dict] = []
    seen: set[str] = set()

    def visit(m: dict) -> None:
        seen.add(m["id"])
        for inp in m.get("inputs", []):
            if inp["id"] not in seen and store.path_of(inp["id"]).is_dir():
                visit(store.get(inp["id"]))
        order.append(m)

    visit(root)
    return order


# -- live emission ------------------------------------------------------------------------


def _load_client() -> None:
    """Import the client's modules, one thread at a time: two stages ending side by side
    that import it for the first time together trip over its package's circular imports."""
    with _IMPORT:
        import openlineage.client  # noqa: F401
        import openlineage.client.event_v2
        import openlineage.client.facet_v2
        import openlineage.client.transport.file  # noqa: F401


def emit_stage(store: Store, manifest: dict, attempts: list[dict] | None = None) -> None:
    """Send the events of the attempt that committed `manifest` (and of the attempts
    killed just before it, which sent none) when an emitter is configured.  `attempts`:
    the work folder's attempt records (default: the manifest's).  Never raises."""
    _emit(manifest.get("stage"), lambda: (manifest, attempts or manifest.get("attempts") or []), store)


def emit_failed_attempt(
    store: Store, spec: PipelineSpec, bound: BoundStage, decision: Decision, attempts: list[dict]
) -> None:
    """Send START and FAIL for the attempt that just failed (the last of `attempts`).
    Never raises."""
    _emit(bound.name, lambda: (_record(spec, bound, decision), attempts), store)


def _emit(stage: str | None, what: Callable[[], tuple[dict, list[dict]]], store: Store) -> None:
    try:
        if not _configured():
            return
        _load_client()
        send = _live_target()
        if send is None:
            return
        record, attempts = what()
        if not attempts:
            return
        # This attempt and the killed ones just before it: a failed attempt sent its own.
        first = len(attempts) - 1
        while first > 0 and attempts[first - 1].get("exit_code") is None:
            first -= 1
        send(events_of(store, record, attempts, only=range(first, len(attempts))))
    except Exception as exc:  # lineage is a by-product: it never fails a stage
        detail = " ".join(str(exc).split()) or type(exc).__name__
        log.warning("openlineage: events of stage %s not sent: %s", stage, detail)


def _configured() -> bool:
    if os.environ.get("OPENLINEAGE_DISABLED", "").strip().lower() == "true":
        return False
    return any(os.environ.get(v) for v in (ENV_FILE, "OPENLINEAGE_URL", "OPENLINEAGE_CONFIG"))


def _live_target() -> Callable[[list], None] | None:
    """Where live events go: the file `$BRAINWAM_OPENLINEAGE`, else the client's own
    configuration when `OPENLINEAGE_URL` or `OPENLINEAGE_CONFIG` is set; None: nowhere."""
    if not _configured():
        return None
    if path := os.environ.get(ENV_FILE):
        return lambda events: _append(Path(path), events)
    if os.environ.get("OPENLINEAGE_URL") or os.environ.get("OPENLINEAGE_CONFIG"):
        client = _client(os.environ.get("OPENLINEAGE_URL"), os.environ.get("OPENLINEAGE_CONFIG"))

        def send(events: list) -> None:
            for event in events:
                client.emit(event)

        return send
    return None


@lru_cache(maxsize=4)
def _client(_url: str | None, _config: str | None):
    """The client configured the client's way (its YAML file, its env variables); one
    per process and configuration."""
    from openlineage.client import OpenLineageClient

    with _IMPORT:  # it may import its transports now
        return OpenLineageClient()


def _append(path: Path, events: list) -> None:
    """Append through the client's file transport; stages finishing side by side (threads,
    Slurm jobs) take turns through a lock on the file."""
    from openlineage.client.transport.file import FileConfig, FileTransport

    transport = FileTransport(FileConfig(log_file_path=str(path), append=True))
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        for event in events:
            transport.emit(event)


def _record(spec: PipelineSpec, b: BoundStage, d: Decision) -> dict:
    """What the manifest would have recorded, for an attempt that committed nothing."""
    from pipeline.provenance import environment, git_state

    return {
        "stage": b.name,
        "fingerprint": d.fingerprint,
        "program": b.program.name,
        "params": b.params,
        "seed": spec.seed_of(b.name),
        "spec": {"name": spec.name},
        "inputs": [
            {"name": n, **{k: m[k] for k in ("id", "kind", "stage", "version", "digest")}}
            for n, m in sorted(d.inputs.items())
        ],
        "code": {**git_state(), "digest": d.code["digest"]},
        "environment": environment(),
    }


# -- events ------------------------------------------------------------------------------


def events_of(store: Store, m: dict, attempts: list[dict] | None = None, only: range | None = None) -> list:
    """The RunEvents of an artifact's runs (or, for `m` without an id, of the attempts of
    a stage that committed nothing): START and the end event of each."""
    from openlineage.client.event_v2 import InputDataset, Job, OutputDataset, Run, RunEvent, RunState
    from openlineage.client.facet_v2 import error_message_run, job_type_job

    if attempts is None:
        attempts = own_attempts(m)
    namespace = dataset_namespace(store)
    inputs = [InputDataset(namespace, dataset_name(i), facets=_dataset_facets(i)) for i in m.get("inputs", [])]
    outputs = [OutputDataset(namespace, dataset_name(m), facets=_dataset_facets(m))] if "id" in m else []
    spec_name = (m.get("spec") or {}).get("name")
    code = m.get("code") or {}
    job = Job(
        NAMESPACE,
        job_name(m),
        facets={
            "jobType": job_type_job.JobTypeJobFacet(
                processingType="BATCH", integration="BRAINWAM", jobType="STAGE", producer=PRODUCER
            ),
            "brainwam_code": _custom(
                CODE_FACET,
                program=m.get("program") or m["stage"],
                commit=code.get("commit"),
                dirty=code.get("dirty"),
                codeDigest=code.get("digest"),
            ),
        },
    )
    events = []
    for index in only if only is not None else range(len(attempts)):
        a = attempts[index]
        end = _end_time(attempts, index)
        run_facets = _run_facets(m, a, spec_name)
        run_id = run_uuid(m["stage"], m["fingerprint"], a)
        events.append(
            RunEvent(
                eventType=RunState.START,
                eventTime=iso(a["started"]),
                run=Run(run_id, facets=run_facets),
                job=job,
                inputs=inputs,
                outputs=[],
                producer=PRODUCER,
            )
        )
        state, end_facets = RunState.COMPLETE, dict(run_facets)
        if a.get("exit_code") is None:
            state = RunState.ABORT
        elif a["exit_code"] != 0:
            state = RunState.FAIL
            end_facets["errorMessage"] = error_message_run.ErrorMessageRunFacet(
                message=failure_message(a), programmingLanguage="python", producer=PRODUCER
            )
        events.append(
            RunEvent(
                eventType=state,
                eventTime=iso(end),
                run=Run(run_id, facets=end_facets),
                job=job,
                inputs=inputs,
                outputs=outputs if state == RunState.COMPLETE else [],
                producer=PRODUCER,
            )
        )
    return events


def own_attempts(m: dict) -> list[dict]:
    """The attempts that led to this artifact: the last recorded one, and those before it
    back to the previous successful attempt (which made an earlier artifact)."""
    attempts = m.get("attempts")
    if not attempts:
        t = m.get("created")
        return [{"attempt": 1, "started": m.get("started", t), "ended": t, "exit_code": 0, "run_id": m.get("run_id")}]
    first = len(attempts) - 1
    while first > 0 and attempts[first - 1].get("exit_code") != 0:
        first -= 1
    return attempts[first:]


def _end_time(attempts: list[dict], index: int) -> float:
    a = attempts[index]
    if a.get("ended") is not None:
        return a["ended"]
    later = [b["started"] for b in attempts[index + 1 :]]
    return later[0] if later else a["started"]


def _run_facets(m: dict, a: dict, spec_name: str | None) -> dict:
    from openlineage.client.constants import __version__ as client_version
    from openlineage.client.facet_v2 import parent_run, processing_engine_run

    known = {"attempt", "executor", "run_id", "started", "ended", "exit_code", "log", "failure"}
    facets: dict[str, Any] = {}
    if a.get("run_id") and spec_name:
        facets["parent"] = parent_run.ParentRunFacet(
            run=parent_run.Run(runId=str(uuid.uuid5(_RUN_IDS, f"brainwam-run/{a['run_id']}"))),
            job=parent_run.Job(namespace=NAMESPACE, name=spec_name),
            producer=PRODUCER,
        )
    facets["processing_engine"] = processing_engine_run.ProcessingEngineRunFacet(
        version=(m.get("environment") or {}).get("brainwam") or "unknown",
        name="brainwam",
        openlineageAdapterVersion=client_version,
        producer=PRODUCER,
    )
    facets["brainwam_params"] = _custom(
        PARAMS_FACET, params=m.get("params", {}), seed=m.get("seed"), fingerprint=m["fingerprint"]
    )
    facets["brainwam_attempt"] = _custom(
        ATTEMPT_FACET,
        attempt=a["attempt"],
        executor=a.get("executor"),
        engineRunId=a.get("run_id"),
        exitCode=a.get("exit_code"),
        log=a.get("log"),
        failure=a.get("failure"),
        details={k: v for k, v in sorted(a.items()) if k not in known} or None,
    )
    return facets


def _dataset_facets(a: dict) -> dict:
    """The same facets whether the artifact is an output or an input (`a`: a manifest or
    a manifest's input record, which share these keys)."""
    from openlineage.client.facet_v2 import dataset_version_dataset

    return {
        "version": dataset_version_dataset.DatasetVersionDatasetFacet(datasetVersion=a["id"], producer=PRODUCER),
        "brainwam_artifact": _custom(
            ARTIFACT_FACET,
            artifactId=a["id"],
            kind=a["kind"],
            stage=a["stage"],
            version=a["version"],
            sha256=a["digest"],
        ),
    }


def _custom(schema_url: str, **fields) -> dict:
    # A plain dict is a facet to the client's serializer; None values are left out.
    return {"_producer": PRODUCER, "_schemaURL": schema_url, **{k: v for k, v in fields.items() if v is not None}}


def failure_message(a: dict) -> str:
    rc = a["exit_code"]
    failure = a.get("failure") or {}
    what = [f"exit code {rc}" + (f" ({_EXIT_NAMES[rc]})" if rc in _EXIT_NAMES else "")]
    if failure.get("signal"):
        what.append(f"killed by {failure['signal']}")
    if failure.get("detail"):
        what.append(str(failure["detail"]))
    if a.get("log"):
        what.append(f"log: {a['log']}")
    return "; ".join(what)


def job_name(m: dict) -> str:
    spec_name = (m.get("spec") or {}).get("name")
    return f"{spec_name}.{m['stage']}" if spec_name else m["stage"]


def dataset_name(a: dict) -> str:
    return f"{a['stage']}:v{a['version']}"


def dataset_namespace(store: Store) -> str:
    return "brainwam://" + store.root.resolve().as_posix()


def run_uuid(stage: str, fingerprint: str, attempt: dict) -> str:
    return str(uuid.uuid5(_RUN_IDS, f"{stage}/{fingerprint}/{attempt['attempt']}/{attempt['started']!r}"))


def iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="microseconds")
