"""Fingerprints and the decision for each stage: cached, or run and why.

A stage's fingerprint hashes its program, the code version of the modules that program
imports, its resolved params that can change its result (`Param.affects_result`), its
seed (the stage's own, else the pipeline's: `PipelineSpec.seed_of`), and the payload
digests of its input artifacts.  A stage is cached when an artifact with its fingerprint
exists and its files are intact; otherwise the reasons compare it with the stage's latest
artifact.

Before anything runs, every stage that may run (`run`, or `wait` on one that runs) has
its program's `preflight` checked: the paths it needs outside the store (a dataset root,
a pretrained folder).  A missing one is one line naming the spec, the stage, the param
and the path (exit 2), from `plan` and from `run` alike.  Cached stages are not checked:
they will not read those paths again.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from artifacts.checkpoint import complete_steps
from artifacts.hashing import sha256_json
from artifacts.store import Store
from base.errors import SpecError, UserError
from pipeline.bind import BoundStage
from pipeline.codeversion import CodeIndex, code_version
from pipeline.spec import PipelineSpec


@dataclass
class Decision:
    stage: str
    # "cached" | "run" | "wait" (on an upstream that runs); "failed" (cannot be decided:
    # reasons[0] says why) only in a lenient plan (`plan(strict=False)`).
    action: str
    reasons: list[str] = field(default_factory=list)
    fingerprint: str | None = None
    artifact: dict | None = None  # the cached (or frozen) artifact's manifest
    inputs: dict[str, dict] = field(default_factory=dict)  # input name -> manifest
    code: dict | None = None
    resume_step: int | None = None

    def to_json(self) -> dict:
        return {
            "action": self.action,
            "reasons": self.reasons,
            "fingerprint": self.fingerprint,
            "artifact": self.artifact["id"] if self.artifact else None,
            "resume_step": self.resume_step,
        }


def observed_source(bound: BoundStage) -> str | None:
    """Digest of what a program reads from outside the store, if it declares that."""
    if bound.program.observe is None:
        return None
    return sha256_json(bound.program.observe(bound.params))


def result_params(bound: BoundStage) -> dict:
    """The params that can change the stage's output: the fingerprint's."""
    return {k: v for k, v in bound.params.items() if bound.program.params[k].affects_result}


def inert_changes(old_params: dict, bound: BoundStage) -> list[str]:
    """'save_every 3000 -> 100' for each changed param that cannot change the result."""
    return [
        f"{k} {old_params[k]!r} -> {v!r}"
        for k, v in sorted(bound.params.items())
        if not bound.program.params[k].affects_result and k in old_params and old_params[k] != v
    ]


def fingerprint(bound: BoundStage, seed: int, code: dict, inputs: dict[str, dict]) -> str:
    record = {
        "program": bound.program.name,
        "code": code["digest"],
        "params": result_params(bound),
        "seed": seed,
        "inputs": {k: m["digest"] for k, m in sorted(inputs.items())},
    }
    source = observed_source(bound)
    if source is not None:
        record["source"] = source
    return sha256_json(record)


def resolve_pinned(store: Store, bound: BoundStage, source: str) -> dict[str, dict]:
    out = {}
    for name, ref in bound.pinned.items():
        where = f"{source}: stages.{bound.name}.inputs.{name}"
        try:
            manifest = store.get(ref)
        except UserError as exc:
            raise SpecError(f"{where}: {exc}") from None
        wanted = bound.program.inputs[name].kind_set
        if manifest["kind"] not in wanted:
            raise SpecError(
                f"{where}: {ref} is a {manifest['kind']}, but {bound.program.name} expects a {' or '.join(wanted)}"
            )
        out[name] = manifest
    return out


def _diff_reasons(prev: dict, bound: BoundStage, seed: int, code: dict, inputs: dict[str, dict]) -> list[str]:
    reasons = []
    if prev.get("program") != bound.program.name:
        reasons.append(f"program changed ({prev.get('program')} -> {bound.program.name})")
    old_params = {
        k: v
        for k, v in prev.get("params", {}).items()
        if k not in bound.program.params or bound.program.params[k].affects_result
    }
    new_params = result_params(bound)
    changed = sorted(k for k in set(old_params) | set(new_params) if old_params.get(k) != new_params.get(k))
    if changed:
        reasons.append(
            "params changed: " + ", ".join(f"{k} ({old_params.get(k)!r} -> {new_params.get(k)!r})" for k in changed)
        )
    if prev.get("seed") != seed:
        reasons.append(f"seed changed ({prev.get('seed')} -> {seed})")
    old_files = prev.get("code", {}).get("files", {})
    files = sorted(f for f in set(old_files) | set(code["files"]) if old_files.get(f) != code["files"].get(f))
    if files:
        reasons.append("code changed: " + ", ".join(files))
    old_inputs = {i["name"]: i["digest"] for i in prev.get("inputs", [])}
    names = sorted(
        n for n in set(old_inputs) | set(inputs) if old_inputs.get(n) != (inputs[n]["digest"] if n in inputs else None)
    )
    if names:
        reasons.append("inputs changed: " + ", ".join(names))
    if prev.get("source") != observed_source(bound):
        reasons.append("source files changed")
    return reasons or ["fingerprint changed"]


def decide(
    store: Store, spec: PipelineSpec, bound: BoundStage, upstream_done: dict[str, dict], *, forced: bool = False
) -> Decision:
    """Decide one stage whose upstream stages are all resolved in `upstream_done`
    (stage -> manifest of its output)."""
    name = bound.name
    if bound.spec.frozen:
        latest = store.latest(name)
        if latest is None:
            raise SpecError(
                f"{spec.source}: stages.{name}: frozen, but the store has no artifact for it yet (run it once unfrozen)"
            )
        problems = store.check(latest)
        if problems:
            raise UserError(f"frozen stage {name}: {problems[0]}")
        return Decision(name, "cached", ["frozen: using the recorded artifact"], latest["fingerprint"], latest)
    inputs = {k: upstream_done[up] for k, up in bound.upstream.items()}
    inputs.update(resolve_pinned(store, bound, spec.source))
    index = code_index(store)
    code = code_version(bound.module, index)
    index.save()
    seed = spec.seed_of(name)
    fp = fingerprint(bound, seed, code, inputs)
    decision = Decision(name, "run", [], fp, None, inputs, code)
    existing = store.find(name, fp)
    if existing is not None:
        problems = store.check(existing)
        if problems:
            decision.reasons.append(f"output missing or corrupt: {problems[0]}")
        elif forced:
            decision.reasons.append("forced")
        else:
            decision.action, decision.artifact = "cached", existing
            decision.reasons.append(f"fingerprint matches {name}:v{existing['version']}")
            decision.reasons.extend(_inert_note(inert_changes(existing.get("params", {}), bound)))
            return decision
    elif forced:
        decision.reasons.append("forced")
    if existing is None:
        prev = store.latest(name)
        decision.reasons.extend(
            ["new: no artifact for this stage yet"] if prev is None else _diff_reasons(prev, bound, seed, code, inputs)
        )
    decision.resume_step = latest_complete_step(store, name, fp)
    if decision.resume_step is not None:
        decision.reasons.append(f"resumes from step {decision.resume_step}")
        decision.reasons.extend(_inert_note(inert_changes(_attempt_params(store, name, fp), bound)))
    return decision


def _inert_note(changes: list[str]) -> list[str]:
    return [f"{', '.join(changes)}: does not change the result"] if changes else []


def _attempt_params(store: Store, stage: str, fp: str) -> dict:
    """The params of the last attempt in the stage's work directory (its context.json)."""
    try:
        return json.loads((store.work_dir(stage, fp) / "context.json").read_text()).get("params", {})
    except (OSError, ValueError):
        return {}


_CODE_INDEXES: dict[Path, CodeIndex] = {}


def code_index(store: Store) -> CodeIndex:
    """The store's index of source files (imports and digests), one per process."""
    path = store.root / "cache" / "code-index.json"
    if path not in _CODE_INDEXES:
        _CODE_INDEXES[path] = CodeIndex(path)
    return _CODE_INDEXES[path]


def latest_complete_step(store: Store, stage: str, fp: str) -> int | None:
    steps = complete_steps(store.work_dir(stage, fp) / "checkpoints")
    return steps[-1] if steps else None


def unselected_input(store: Store, name: str) -> dict:
    """The artifact a stage outside the selection contributes: its latest one."""
    latest = store.latest(name)
    if latest is None:
        raise SpecError(
            f"stage {name} is needed as an input but is outside the selection and has no artifact yet; run it first"
        )
    return latest


def select(spec: PipelineSpec, only: list[str], downstream: list[str]) -> set[str]:
    """The stages a run may execute; the rest are taken from the store as they are.
    A matrix stage's name stands for all its expansions."""
    only, downstream = spec.resolve_names(only), spec.resolve_names(downstream)
    if only:
        return set(only)
    if downstream:
        out = set()
        for name in downstream:
            out |= spec.downstream_of(name)
        return out
    return set(spec.stages)


def plan(
    store: Store,
    spec: PipelineSpec,
    bound: dict[str, BoundStage],
    *,
    force: list[str] = (),
    only: list[str] = (),
    downstream: list[str] = (),
    strict: bool = True,
) -> dict[str, Decision]:
    """What a run would do, without side effects; then `check_preflight` of it.

    A stage below one that runs cannot know its input digests yet: it is reported as
    `wait`; at run time it reruns only if that upstream's output actually changed.
    `strict=False` (the engine's check before it starts) records a stage that cannot be
    decided as `failed` instead of raising: the run reports it in its place, and the
    stages below it are `wait`, so they are still checked.
    """
    selected = select(spec, list(only), list(downstream))
    force = set(spec.resolve_names(force, "--force {name}: "))
    decisions: dict[str, Decision] = {}
    done: dict[str, dict] = {}
    needed = spec.upstream_of(selected)
    for name in [n for n in spec.topo_order() if n in needed]:
        b = bound[name]
        try:
            if name not in selected:
                latest = unselected_input(store, name)
                decisions[name] = Decision(
                    name, "cached", ["not selected: using its latest artifact"], latest["fingerprint"], latest
                )
                done[name] = latest
                continue
            # Each upstream once, however many inputs it feeds (a gather and a plain input).
            pending = [up for up in dict.fromkeys(b.upstream.values()) if up not in done]
            if pending:
                decisions[name] = Decision(
                    name, "wait", [f"waits for {', '.join(pending)}; reruns only if their output changes"]
                )
                continue
            d = decide(store, spec, b, done, forced=name in force)
        except UserError as exc:
            if strict:
                raise
            decisions[name] = Decision(name, "failed", [str(exc)])
            continue
        decisions[name] = d
        if d.action == "cached":
            done[name] = d.artifact
    check_preflight(spec, bound, decisions)
    return decisions


def check_preflight(spec: PipelineSpec, bound: dict[str, BoundStage], decisions: dict[str, Decision]) -> None:
    """Every path a stage that may run needs (its program's `preflight`), in topological
    order: the first missing one is a SpecError (exit 2) naming the spec, the stage, the
    param and the path, with the other stage.params that miss theirs after it."""
    problems = [
        (name, param, text)
        for name in spec.topo_order()
        if name in decisions and decisions[name].action in ("run", "wait") and bound[name].program.preflight
        for param, text in bound[name].program.preflight(bound[name].params)
    ]
    if not problems:
        return
    (stage, param, text), rest = problems[0], problems[1:]
    also = f" (also missing: {', '.join(f'{s}.{p}' for s, p, _ in rest)})" if rest else ""
    raise SpecError(f"{spec.source}: stages.{stage}.params.{param}: {text}{also}")
