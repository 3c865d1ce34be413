"""OpenLineage export (`brainwam lineage REF --openlineage PATH`) and the live emitter.

Every event is validated against the OpenLineage spec's JSON Schema.  No PyPI package
ships the spec's JSON files, so the schema is built from the official client's generated
model (openlineage-python's `openlineage.client.generated`, which its maintainers
generate from those files): each class is the `$defs` entry its `_get_schema()` names,
its fields the properties, a field without a default required, and the client's
generated validators give the formats (date-time, uri, uuid).  The one thing the model
cannot say is that the fields the client fills in itself (`producer`, `schemaURL`,
`_producer`, `_schemaURL`) are required: that is stated here.  Each facet is validated
against the schema its `_schemaURL` names, so custom facets meet the base facet schema
and their own (`pipeline.openlineage.FACET_SCHEMAS`).
"""

from __future__ import annotations

import copy
import importlib
import json
import logging
import pkgutil
import re
import shutil
import types
import typing
import uuid
from datetime import datetime
from enum import Enum
from pathlib import Path
from types import SimpleNamespace

import attr
import pytest
from jsonschema import Draft202012Validator, FormatChecker, ValidationError
from referencing import Registry
from referencing.exceptions import Unresolvable
from referencing.jsonschema import DRAFT202012

from artifacts.store import Store
from pipeline import openlineage as ol
from tests.conftest import REPO, run_cli_process

CORE = "https://openlineage.io/spec/2-0-2/OpenLineage.json#/$defs/"
# Filled in by the client itself, so its model gives them defaults; the spec requires them.
SPEC_REQUIRED = {"producer", "schemaURL", "_producer", "_schemaURL"}
_FORMAT_OF_VALIDATOR = (("UUID", "uuid"), ("isoparse", "date-time"), ("urlparse", "uri"))

# -- the spec's schema, from the client's generated model ------------------------------------


def _format_of(validator) -> str | None:
    names: set[str] = set()
    for fn in getattr(validator, "_validators", None) or ([validator] if validator else []):
        names |= set(getattr(getattr(fn, "__code__", None), "co_names", ()))
    return next((fmt for name, fmt in _FORMAT_OF_VALIDATOR if name in names), None)


def _type_schema(t) -> dict:
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin in (types.UnionType, typing.Union):
        rest = [a for a in args if a is not type(None)]
        return _type_schema(rest[0]) if len(rest) == 1 else {"anyOf": [_type_schema(a) for a in rest]}
    if origin is list:
        return {"type": "array", "items": _type_schema(args[0])}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1])}
    if origin is typing.Literal:
        return {"enum": list(args)}
    if t is typing.Any:
        return {}
    if isinstance(t, type) and issubclass(t, Enum):
        return {"type": "string", "enum": [m.value for m in t]}
    simple = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if t in simple:
        return {"type": simple[t]}
    if attr.has(t):
        return {"$ref": t._get_schema()} if "_get_schema" in t.__dict__ else _class_schema(t)
    raise AssertionError(f"no JSON Schema type for {t!r}")


def _class_schema(cls) -> dict:
    hints = typing.get_type_hints(cls)
    properties, required = {}, []
    for f in attr.fields(cls):
        prop = _type_schema(hints[f.name])
        if fmt := _format_of(f.validator):
            prop = {**prop, "format": fmt}
        properties[f.name] = prop
        if f.default is attr.NOTHING or f.name in SPEC_REQUIRED:
            required.append(f.name)
    return {"type": "object", "properties": properties, "required": required}


def spec_registry() -> Registry:
    import openlineage.client.generated as generated

    docs: dict[str, dict] = {}
    for info in pkgutil.iter_modules(generated.__path__):
        module = importlib.import_module(f"{generated.__name__}.{info.name}")
        for cls in vars(module).values():
            if isinstance(cls, type) and attr.has(cls) and cls.__module__ == module.__name__:
                if "_get_schema" in cls.__dict__:
                    base, _, pointer = cls._get_schema().partition("#")
                    docs.setdefault(base, {})[pointer.rsplit("/", 1)[-1]] = _class_schema(cls)
    resources = [(base, DRAFT202012.create_resource({"$id": base, "$defs": defs})) for base, defs in docs.items()]
    resources += [(url, DRAFT202012.create_resource(schema)) for url, schema in ol.FACET_SCHEMAS.items()]
    return Registry().with_resources(resources)


FORMATS = FormatChecker(formats=())  # jsonschema checks uri and date-time only with extras


@FORMATS.checks("uuid", raises=ValueError)
def _uuid_format(value) -> bool:
    return not isinstance(value, str) or str(uuid.UUID(value)) == value.lower()


@FORMATS.checks("date-time", raises=ValueError)
def _date_time_format(value) -> bool:  # RFC 3339: a time and an offset
    if not isinstance(value, str):
        return True
    shape = r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)"
    return bool(re.fullmatch(shape, value)) and datetime.fromisoformat(value) is not None


@FORMATS.checks("uri")
def _uri_format(value) -> bool:  # RFC 3986: a scheme, then no blanks
    return not isinstance(value, str) or bool(re.fullmatch(r"[A-Za-z][A-Za-z0-9+.-]*:\S+", value))


@pytest.fixture(scope="module")
def registry() -> Registry:
    return spec_registry()


def facets_of(event: dict) -> list[dict]:
    out = list(event["run"].get("facets", {}).values()) + list(event["job"].get("facets", {}).values())
    for ds in event.get("inputs", []) + event.get("outputs", []):
        for key in ("facets", "inputFacets", "outputFacets"):
            out += list(ds.get(key, {}).values())
    return out


def validate(event: dict, registry: Registry) -> None:
    """The event against its schema, and each facet against the schema it names."""
    assert event["schemaURL"] == CORE + "RunEvent"
    Draft202012Validator({"$ref": event["schemaURL"]}, registry=registry, format_checker=FORMATS).validate(event)
    for facet in facets_of(event):
        try:
            registry.resolver().lookup(facet["_schemaURL"])
        except Unresolvable:
            raise AssertionError(f"facet schema {facet['_schemaURL']} is neither the spec's nor ours") from None
        Draft202012Validator({"$ref": facet["_schemaURL"]}, registry=registry, format_checker=FORMATS).validate(facet)


def read_events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def seconds(stamp: str) -> float:
    return datetime.fromisoformat(stamp).timestamp()


def by_run(events: list[dict]) -> dict[str, list[dict]]:
    runs: dict[str, list[dict]] = {}
    for e in events:
        runs.setdefault(e["run"]["runId"], []).append(e)
    return runs


# -- a store written directly (no process) ---------------------------------------------------

CODE = {"commit": "ab" * 20, "dirty": False, "digest": "cd" * 32, "files": {}}


def attempt(n: int, started: float, ended: float | None, rc: int | None) -> dict:
    return {"attempt": n, "executor": "local", "run_id": "run-1", "started": started, "ended": ended, "exit_code": rc}


def commit(store: Store, tmp: Path, stage: str, attempts: list[dict], inputs=(), payload: str = "x") -> dict:
    src = tmp / f"src-{stage}-{payload}"
    src.mkdir()
    (src / "value.txt").write_text(payload)
    record = {
        "program": f"p_{stage}",
        "params": {"value": len(payload), "label": payload},
        "seed": 7,
        "spec": {"source": "syn.toml", "name": "syn"},
        "inputs": [{"name": n, **{k: m[k] for k in ("id", "kind", "stage", "version", "digest")}} for n, m in inputs],
        "code": CODE,
        "environment": {"brainwam": "0.1.0"},
        "run_id": attempts[-1]["run_id"],
        "started": attempts[0]["started"],
        "ended": attempts[-1]["ended"],
        "attempts": attempts,
    }
    manifest, _ = store.commit(src, kind="dataset", stage=stage, fingerprint=stage * 8, record=record)
    return manifest


@pytest.fixture
def synthetic(tmp_path):
    """data -> train -> report (report also reads data); train's first attempt was
    killed with the engine, its second failed."""
    store = Store(tmp_path / "store")
    data = commit(store, tmp_path, "data", [attempt(1, 1000.25, 1010.5, 0)])
    failure = {"exit_code": 1, "detail": "RuntimeError: out of cheese", "signal": None}
    train_attempts = [
        attempt(1, 1100.0, None, None),
        {**attempt(2, 1200.0, 1230.125, 1), "failure": failure},
        {**attempt(3, 1300.0, 1350.0, 0), "slurm_job_id": "42"},
    ]
    train = commit(store, tmp_path, "train", train_attempts, inputs=[("dataset", data)])
    report = commit(store, tmp_path, "report", [attempt(1, 1400.0, 1401.0, 0)], [("data", data), ("model", train)])
    return SimpleNamespace(store=store, data=data, train=train, report=report, root=tmp_path)


def test_export_is_valid_exactly_path_and_reproducible(synthetic, registry):
    out = synthetic.root / "export"
    out.mkdir()
    path = out / "lineage.jsonl"
    assert ol.export(synthetic.store, "report:latest", path) == (10, 3)
    assert [p.name for p in out.iterdir()] == ["lineage.jsonl"]  # no timestamped siblings
    first = path.read_bytes()
    events = read_events(path)
    for event in events:
        validate(event, registry)
    path.write_text("stale\n")
    ol.export(synthetic.store, "report:latest", path)  # replaced whole, byte for byte
    assert path.read_bytes() == first
    assert [p.name for p in out.iterdir()] == ["lineage.jsonl"]


def test_runs_states_times_and_datasets(synthetic, registry):
    path = synthetic.root / "lineage.jsonl"
    ol.export(synthetic.store, "report:latest", path)
    events = read_events(path)
    assert [e["job"]["name"] for e in events[::2]] == ["syn.data"] + ["syn.train"] * 3 + ["syn.report"]
    runs = by_run(events)
    assert len(runs) == 5 and all(str(uuid.UUID(r)) == r for r in runs)
    for pair in runs.values():
        assert [e["eventType"] for e in pair][0] == "START" and len(pair) == 2
    killed, failed, done = (runs[e["run"]["runId"]] for e in events[2:8:2])
    # START at the recorded start; a killed attempt ends when the next one starts.
    assert [(e["eventType"], seconds(e["eventTime"])) for e in killed] == [("START", 1100.0), ("ABORT", 1200.0)]
    assert [(e["eventType"], seconds(e["eventTime"])) for e in failed] == [("START", 1200.0), ("FAIL", 1230.125)]
    assert [(e["eventType"], seconds(e["eventTime"])) for e in done] == [("START", 1300.0), ("COMPLETE", 1350.0)]
    error = failed[1]["run"]["facets"]["errorMessage"]
    assert error["programmingLanguage"] == "python" and "exit code 1" in error["message"]
    assert "out of cheese" in error["message"]
    assert "errorMessage" not in failed[0]["run"]["facets"]
    assert done[1]["run"]["facets"]["brainwam_attempt"]["details"] == {"slurm_job_id": "42"}
    # Outputs only on COMPLETE; the artifact's digest, id and version are the manifest's.
    assert all(e["outputs"] == [] for e in events if e["eventType"] != "COMPLETE")
    namespace = "brainwam://" + synthetic.store.root.resolve().as_posix()
    outputs = {}
    for e in (e for e in events if e["eventType"] == "COMPLETE"):
        [ds] = e["outputs"]
        outputs[ds["name"]] = ds
        assert ds["namespace"] == namespace
    for m in (synthetic.data, synthetic.train, synthetic.report):
        ds = outputs[f"{m['stage']}:v{m['version']}"]
        facet = ds["facets"]["brainwam_artifact"]
        assert (facet["sha256"], facet["artifactId"], facet["kind"]) == (m["digest"], m["id"], "dataset")
        assert ds["facets"]["version"]["datasetVersion"] == m["id"]
    # Inputs are upstream outputs, described alike; every run of a stage reads the same.
    report_inputs = {ds["name"]: ds for ds in events[-1]["inputs"]}
    assert set(report_inputs) == {"data:v1", "train:v1"}
    for name, ds in report_inputs.items():
        assert (ds["namespace"], ds["facets"]) == (namespace, outputs[name]["facets"])
    assert all([ds["name"] for ds in e["inputs"]] == ["data:v1"] for e in events[2:8])
    code = events[0]["job"]["facets"]["brainwam_code"]
    assert (code["commit"], code["dirty"], code["codeDigest"]) == (CODE["commit"], False, CODE["digest"])
    params = events[0]["run"]["facets"]["brainwam_params"]
    assert params == {**params, "params": {"value": 1, "label": "x"}, "seed": 7, "fingerprint": "data" * 8}


def test_an_artifact_owns_its_attempts_since_the_previous_success(synthetic):
    """A forced rerun of the same fingerprint lists every attempt of its work folder; the
    one that made v1 is v1's run, not v2's."""
    store, tmp = synthetic.store, synthetic.root
    first = synthetic.data["attempts"][0]
    v2 = commit(store, tmp, "data", [first, attempt(2, 2000.0, 2001.0, 1), attempt(3, 2100.0, 2102.0, 0)], payload="y")
    assert v2["version"] == 2
    ol.export(store, "data:v2", tmp / "v2.jsonl")
    ol.export(store, "data:v1", tmp / "v1.jsonl")
    v2_runs, v1_runs = by_run(read_events(tmp / "v2.jsonl")), by_run(read_events(tmp / "v1.jsonl"))
    assert [r[1]["eventType"] for r in v2_runs.values()] == ["FAIL", "COMPLETE"]
    assert [r[1]["eventType"] for r in v1_runs.values()] == ["COMPLETE"]
    assert not set(v1_runs) & set(v2_runs)
    [v1_done] = v1_runs.values()
    assert v1_done[1]["outputs"][0]["name"] == "data:v1"


def test_derived_schema_states_the_spec(registry):
    resolver = registry.resolver()

    def schema(url):
        return resolver.lookup(url).contents

    event = schema(CORE + "RunEvent")
    assert set(event["required"]) == {"eventTime", "producer", "schemaURL", "run", "job"}
    assert event["properties"]["eventTime"]["format"] == "date-time"
    assert event["properties"]["eventType"]["enum"] == ["START", "RUNNING", "COMPLETE", "ABORT", "FAIL", "OTHER"]
    assert schema(CORE + "Run")["properties"]["runId"] == {"type": "string", "format": "uuid"}
    base = schema(CORE + "BaseFacet")
    assert set(base["required"]) == {"_producer", "_schemaURL"}
    assert base["properties"]["_schemaURL"]["format"] == "uri"
    error = schema("https://openlineage.io/spec/facets/1-0-1/ErrorMessageRunFacet.json#/$defs/ErrorMessageRunFacet")
    assert set(error["required"]) == {"_producer", "_schemaURL", "message", "programmingLanguage"}


def _break(path: str, value=None, delete: bool = False):
    def apply(event):
        *parents, last = path.split("/")
        node = event
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if delete:
            del node[last]
        else:
            node[last] = value

    return apply


@pytest.mark.parametrize(
    "breakage",
    [
        _break("eventTime", delete=True),
        _break("eventTime", "1970-01-01"),  # no time
        _break("producer", "not a uri"),
        _break("eventType", "DONE"),
        _break("run/runId", "run-1"),
        _break("job/name", delete=True),
        _break("run/facets/brainwam_params/_producer", delete=True),  # a custom facet's base
        _break("job/facets/brainwam_code/_schemaURL", delete=True),
        _break("run/facets/brainwam_params/fingerprint", delete=True),  # a custom facet's own
        _break("run/facets/errorMessage/programmingLanguage", delete=True),  # a spec facet
        _break("run/facets/processing_engine/version", 2),
        _break("run/facets/brainwam_attempt/_schemaURL", "urn:brainwam:unknown"),
        _break("inputs/0/facets/brainwam_artifact/sha256", "beef"),
    ],
)
def test_the_validation_rejects(breakage, synthetic, registry):
    path = synthetic.root / "lineage.jsonl"
    ol.export(synthetic.store, "train:latest", path)
    [fail] = [e for e in read_events(path) if e["eventType"] == "FAIL"]
    validate(fail, registry)
    broken = copy.deepcopy(fail)
    breakage(broken)
    with pytest.raises((ValidationError, AssertionError)):
        validate(broken, registry)


def test_cli_openlineage_flag(synthetic, cli, registry):
    path = synthetic.root / "cli.jsonl"
    res = cli("lineage", "train:latest", "--openlineage", path, store_dir=synthetic.store.root)
    assert res.rc == 0, res.err
    assert f"wrote 8 OpenLineage events (2 artifacts) to {path}" in res.out
    assert len(read_events(path)) == 8
    bad = cli(
        "lineage", "train:latest", "--openlineage", synthetic.root / "nope" / "x.jsonl", store_dir=synthetic.store.root
    )
    assert bad.rc == 2 and bad.err.count("\n") == 1 and "nope" in bad.err


def test_emit_stage_sends_the_committing_attempt(synthetic, registry, monkeypatch):
    live = synthetic.root / "live.jsonl"
    monkeypatch.setenv(ol.ENV_FILE, str(live))
    ol.emit_stage(synthetic.store, synthetic.train)  # its failed attempt sent its own events
    ol.emit_stage(synthetic.store, synthetic.report)
    path = synthetic.root / "export.jsonl"
    ol.export(synthetic.store, "report:latest", path)
    exported = read_events(path)
    assert read_events(live) == exported[6:10]  # train's last run, then report's
    monkeypatch.setenv("OPENLINEAGE_DISABLED", "true")
    ol.emit_stage(synthetic.store, synthetic.report)
    assert len(read_events(live)) == 4


def test_emit_stage_without_an_emitter_does_nothing(synthetic, monkeypatch):
    for var in (ol.ENV_FILE, "OPENLINEAGE_URL", "OPENLINEAGE_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(ol, "events_of", None)  # would fail if called
    ol.emit_stage(synthetic.store, synthetic.train)


def test_a_failing_emitter_logs_one_line_and_raises_nothing(synthetic, monkeypatch, caplog):
    monkeypatch.setenv(ol.ENV_FILE, str(synthetic.root / "missing" / "live.jsonl"))
    with caplog.at_level(logging.WARNING, logger="pipeline.openlineage"):
        ol.emit_stage(synthetic.store, synthetic.train)
    [record] = caplog.records
    message = record.getMessage()
    assert "\n" not in message and "stage train" in message and "live.jsonl" in message


def test_emit_through_the_clients_own_config(synthetic, registry, monkeypatch):
    """OPENLINEAGE_CONFIG: the client's YAML config picks the transport (here its file
    transport; an HTTP one would take OPENLINEAGE_URL the same way)."""
    target = synthetic.root / "client.jsonl"
    config = synthetic.root / "openlineage.yml"
    config.write_text(
        f"transport:\n  type: file\n  log_file_path: {target}\n  append: true\n"
        "facets:\n  source_code_location:\n    disabled: true\n"
    )
    monkeypatch.delenv(ol.ENV_FILE, raising=False)
    monkeypatch.setenv("OPENLINEAGE_CONFIG", str(config))
    ol.emit_stage(synthetic.store, synthetic.report)
    events = read_events(target)
    assert [e["eventType"] for e in events] == ["START", "COMPLETE"]
    for event in events:
        validate(event, registry)


# -- a real run ----------------------------------------------------------------------------------

PLUGINS = Path(__file__).parent / "plugins"
GATE = '''"""Fails while the file named by `gate` exists (the test removes it to let it pass)."""

from pathlib import Path

from pipeline.program import Input, Param, Program, StageContext

PROGRAM = Program(
    name="t_gate",
    output_kind="dataset",
    inputs={"src": Input("dataset"), "extra": Input("dataset")},
    params={"gate": Param(str, "")},
)


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json

    if Path(ctx.params["gate"]).exists():
        raise RuntimeError(f"gate {ctx.params['gate']} is closed")
    write_json(ctx.out_dir / "value.json", {"value": 1})
    return {}
'''
SPEC = """
[pipeline]
name = "ol"
seed = 3

[stages.a]
program = "t_echo"
params = {{ value = 2 }}

[stages.c]
program = "t_echo"
params = {{ value = 5 }}

[stages.g]
program = "t_gate"
inputs = {{ src = "a", extra = "c" }}
params = {{ gate = "{gate}" }}

[stages.r]
program = "t_report"
inputs = {{ data = "g" }}
"""


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    """`brainwam run` twice with the live emitter on: g fails at first (its gate file
    exists), then passes."""
    root = tmp_path_factory.mktemp("ol-run")
    plugins = root / "plugins"
    shutil.copytree(PLUGINS, plugins, ignore=shutil.ignore_patterns("__pycache__"))
    (plugins / "bwtest" / "gate.py").write_text(GATE)
    live, gate, store = root / "live.jsonl", root / "gate", root / "store"
    env = {
        "PYTHONPATH": f"{plugins}:{REPO}",
        "BRAINWAM_PROGRAMS": "t_echo=bwtest.echo,t_report=bwtest.report,t_gate=bwtest.gate",
        "BRAINWAM_LOCAL_SLOTS": "2",
        ol.ENV_FILE: str(live),
    }
    gate.touch()
    spec = root / "ol.toml"
    spec.write_text(SPEC.format(gate=gate))
    first = run_cli_process(["run", spec, "--store", store, "--json", "--quiet"], env)
    assert first.rc == 1, first.err
    assert "openlineage:" not in first.err  # the emitter warns on stderr when it fails
    assert {k: v["status"] for k, v in first.json()["stages"].items()} == {
        "a": "ran",
        "c": "ran",
        "g": "failed",
        "r": "skipped",
    }
    live_after_first = read_events(live)
    gate.unlink()
    second = run_cli_process(["run", spec, "--store", store, "--json", "--quiet"], env)
    assert second.rc == 0, second.err
    assert "openlineage:" not in second.err
    statuses = {k: v["status"] for k, v in second.json()["stages"].items()}
    assert statuses == {"a": "cached", "c": "cached", "g": "ran", "r": "ran"}
    return SimpleNamespace(root=root, store=store, env=env, live=live, live_after_first=live_after_first)


def export_cli(real_run, name: str) -> Path:
    out = real_run.root / name
    out.mkdir()
    path = out / "out.jsonl"
    res = run_cli_process(["lineage", "r:latest", "--store", real_run.store, "--openlineage", path], real_run.env)
    assert res.rc == 0, res.err
    assert [p.name for p in out.iterdir()] == ["out.jsonl"]
    return path


@pytest.mark.process
def test_export_of_a_real_run(real_run, registry):
    path = export_cli(real_run, "export")
    events = read_events(path)
    for event in events:
        validate(event, registry)
    assert export_cli(real_run, "again").read_bytes() == path.read_bytes()

    store = Store(real_run.store)
    m = {s: store.get(f"{s}:latest") for s in "acgr"}
    runs = by_run(events)
    assert all([e["eventType"] for e in pair][0] == "START" and len(pair) == 2 for pair in runs.values())
    jobs: dict[str, list[str]] = {}
    for pair in runs.values():
        jobs.setdefault(pair[0]["job"]["name"], []).append(pair[1]["eventType"])
    assert jobs == {"ol.a": ["COMPLETE"], "ol.c": ["COMPLETE"], "ol.g": ["FAIL", "COMPLETE"], "ol.r": ["COMPLETE"]}

    # The times are the manifest's attempt records.
    g_runs = [pair for pair in runs.values() if pair[0]["job"]["name"] == "ol.g"]
    assert len(m["g"]["attempts"]) == 2
    for pair, a in zip(g_runs, m["g"]["attempts"], strict=True):
        assert abs(seconds(pair[0]["eventTime"]) - a["started"]) < 1e-6
        assert abs(seconds(pair[1]["eventTime"]) - a["ended"]) < 1e-6
    message = g_runs[0][1]["run"]["facets"]["errorMessage"]["message"]
    assert "exit code 1" in message and "is closed" in message

    # Datasets: each output carries its manifest's digest; inputs chain to outputs.
    outputs, seen = {}, set()
    for e in events:
        for ds in e["inputs"]:
            assert ds["name"] in seen, f"{ds['name']} read before it was written"
            assert ds["facets"] == outputs[ds["name"]]["facets"]
        for ds in e["outputs"]:
            outputs[ds["name"]] = ds
            seen.add(ds["name"])
    for stage, manifest in m.items():
        facet = outputs[f"{stage}:v{manifest['version']}"]["facets"]["brainwam_artifact"]
        assert (facet["sha256"], facet["artifactId"]) == (manifest["digest"], manifest["id"])
    last = {pair[0]["job"]["name"]: pair[1] for pair in runs.values()}
    assert sorted(ds["name"] for ds in last["ol.g"]["inputs"]) == ["a:v1", "c:v1"]
    assert [ds["name"] for ds in last["ol.r"]["inputs"]] == ["g:v1"]
    assert last["ol.a"]["inputs"] == []
    # The parent is the `brainwam run` that ran the attempt.
    parents = {job: e["run"]["facets"]["parent"]["run"]["runId"] for job, e in last.items()}
    assert parents["ol.a"] == parents["ol.c"] == g_runs[0][1]["run"]["facets"]["parent"]["run"]["runId"]
    assert parents["ol.g"] == parents["ol.r"] != parents["ol.a"]


@pytest.mark.process
def test_live_events_of_a_real_run(real_run, registry):
    """The engine sent each attempt's events as it ended: the same events an export
    writes afterwards, each once."""
    first = [(e["job"]["name"], e["eventType"]) for e in real_run.live_after_first]
    assert sorted(first) == sorted(
        [(f"ol.{s}", t) for s in "ac" for t in ("START", "COMPLETE")] + [("ol.g", "START"), ("ol.g", "FAIL")]
    )
    live = read_events(real_run.live)
    for event in live:
        validate(event, registry)
    exported = read_events(export_cli(real_run, "compare"))

    def canonical(events):
        return sorted(json.dumps(e, sort_keys=True) for e in events)

    assert canonical(live) == canonical(exported)
