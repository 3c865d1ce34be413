"""How a stage program declares itself to the engine, and what it gets when it runs.

A stage program is a module under `stages/` that defines, at module level:

    PROGRAM = Program(
        name="train_wam",
        output_kind="checkpoint",
        inputs={"cache": Input("latent-cache")},
        params={"steps": Param(int, 1000, "optimizer steps")},
    )

    def main(ctx: StageContext) -> dict: ...   # returns a metrics summary

A program that needs things outside the store (a dataset root, a pretrained folder) may
also declare `preflight=`: params -> one `(param, problem)` pair per path that is not
there (`need_folder`, `need_file` below), stat calls only.  Planning runs it for every
stage that may run, before any stage starts (pipeline/plan.py: `check_preflight`).

Modules keep their heavy imports (torch, model code) inside functions so that planning,
which imports every program's declaration, stays fast.  The engine launches `main`
under torchrun through `pipeline.entry`; `main` reads inputs only through
`ctx.inputs[...]` and writes only below `ctx.out_dir` (the payload that becomes the
artifact) and `ctx.checkpoint_dir` (persistent across attempts, for resume).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from base.errors import SpecError
from pipeline import collector, site

PARAM_TYPES = (int, float, str, bool, list)

# Exit codes a stage process uses to tell the engine how it ended.
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2  # a UserError inside the stage (corrupt input, bad data)
# The stage stopped itself on a condition a restart would meet again (its progress
# record's message says which, e.g. a training run's non-finite loss); it kept its last
# good checkpoint, and the engine does not restart it.
EXIT_HALTED = 65
EXIT_PREEMPTED = 75  # saved on a signal; rerun resumes (EX_TEMPFAIL)


@dataclass(frozen=True)
class Param:
    """A typed stage parameter with its default.

    `affects_result=False` declares a param that cannot change the stage's output payload
    (checkpoint, validation and log cadence, retention, progress): it is kept out of the
    fingerprint, so changing it keeps a cached artifact and resumes an interrupted run."""

    type: type
    default: Any
    doc: str = ""
    choices: tuple | None = None
    affects_result: bool = True

    def check(self, value: Any, where: str) -> Any:
        """Return `value` coerced to this param's type, or raise naming `where`."""
        if self.type is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        ok = isinstance(value, self.type) and not (self.type in (int, float) and isinstance(value, bool))
        if not ok:
            raise SpecError(f"{where}: expected {self.type.__name__}, got {type(value).__name__} {value!r}")
        if self.choices is not None and value not in self.choices:
            raise SpecError(f"{where}: {value!r} is not one of {list(self.choices)}")
        return value


@dataclass(frozen=True)
class Input:
    """A named input a program needs: an artifact of one of `kinds`."""

    kinds: tuple[str, ...] | str
    doc: str = ""
    optional: bool = False

    @property
    def kind_set(self) -> tuple[str, ...]:
        return (self.kinds,) if isinstance(self.kinds, str) else tuple(self.kinds)


@dataclass(frozen=True)
class ParamSpace:
    """A family of dotted params `PREFIX.KEY` whose keys the program knows, not the pipeline.

    Declared in a program's `params` as `"PREFIX.*": ParamSpace(...)`.  A stage that gives
    `PREFIX.KEY` gets the Param `resolve(KEY)` returns, checked like any other; a key no
    stage gives is absent from its params, so declaring a space changes no fingerprint."""

    resolve: Callable[[str], Param | str | None]  # KEY -> its Param; None: unknown; a str: why it cannot be set
    keys: Callable[[], Iterable[str]]  # every settable KEY, for "did you mean"
    # resolved params -> [(param, problem)]: what one key's type cannot say (a range, a
    # combination); run at bind time, only for a stage that gives a key of this space.
    check: Callable[[dict[str, Any]], list[tuple[str, str]]] | None = None
    doc: str = ""


@dataclass(frozen=True)
class Program:
    name: str
    output_kind: str
    inputs: dict[str, Input] = field(default_factory=dict)
    params: dict[str, Param] = field(default_factory=dict)  # and "PREFIX.*": ParamSpace entries
    doc: str = ""
    # Payload files (text) printed at the end of `brainwam run`: a report's tables.
    show: tuple[str, ...] = ()
    # For programs that read from outside the store (an import): params -> a JSON-able
    # version of what they would read (e.g. file names, sizes, mtimes).  It enters the
    # fingerprint, so new or changed source files make the stage run again.
    observe: Callable[[dict[str, Any]], Any] | None = None
    # params -> [(param, problem)], one per path the stage needs that is not there
    # (`need_folder`, `need_file`); cheap (stat calls, nothing read), because `plan`
    # runs it for every stage that may run before any stage starts.
    preflight: Callable[[dict[str, Any]], list[tuple[str, str]]] | None = None

    # The ParamSpaces, by prefix (taken out of `params` at construction).
    spaces: dict[str, ParamSpace] = field(default_factory=dict)

    def __post_init__(self) -> None:
        params, spaces = {}, dict(self.spaces)
        for key, value in self.params.items():
            if isinstance(value, ParamSpace):
                if not key.endswith(".*"):
                    raise TypeError(f"program {self.name}: a ParamSpace is declared as 'PREFIX.*', not {key!r}")
                spaces[key[:-2]] = value
            else:
                params[key] = value
        object.__setattr__(self, "params", params)
        object.__setattr__(self, "spaces", spaces)

    def declared(self, key: str, where: str) -> Param:
        """The Param of `key`, a plain param or `PREFIX.KEY` of a space; else a SpecError
        naming `where` (the closest known key, or why the key cannot be set)."""
        from pipeline.spec import unknown_key_error

        if key in self.params:
            return self.params[key]
        prefix, dot, sub = key.partition(".")
        space = self.spaces.get(prefix) if dot else None
        if space is None:
            raise unknown_key_error(where, key, [*self.params, *(f"{p}.*" for p in self.spaces)])
        found = space.resolve(sub)
        if isinstance(found, str):
            raise SpecError(f"{where}: {key!r} cannot be set: {found}")
        if found is None:
            raise unknown_key_error(where, key, [f"{prefix}.{k}" for k in space.keys()])
        return found

    def resolve_params(self, given: dict[str, Any], where: str) -> dict[str, Any]:
        """Defaults overlaid with `given`, each checked; unknown keys suggest the closest.
        Keys of a space are present only when given."""
        resolved = {k: p.default for k, p in self.params.items()}
        used = set()
        for key, value in given.items():
            resolved[key] = self.declared(key, f"{where}.{key}").check(value, f"{where}.{key}")
            if key not in self.params:
                used.add(key.partition(".")[0])
        for prefix in sorted(used):
            check = self.spaces[prefix].check
            for key, problem in check(resolved) if check else []:
                raise SpecError(f"{where}.{key}: {problem}")
        return resolved

    def bound_to(self, params: dict[str, Any]) -> Program:
        """This program with the Param of each space key in `params` declared as a plain
        param (what the planner reads a bound stage's params against)."""
        spaced = {k: self.declared(k, k) for k in params if k not in self.params}
        return dataclasses.replace(self, params={**self.params, **spaced}) if spaced else self


def need_folder(param: str, path: str | Path, *, required: str = "") -> list[tuple[str, str]]:
    """`[(param, problem)]` unless `path` is a folder; [] when it is.  An empty `path` is
    fine (the param is optional) unless `required` says what it should name."""
    if not str(path):
        return [(param, f"not set: give {required}")] if required else []
    p = Path(path)
    if p.is_dir():
        return []
    return [(param, f"{p}: not a folder" if p.exists() else f"{p}: no such folder")]


def need_file(param: str, path: str | Path) -> list[tuple[str, str]]:
    """`[(param, problem)]` unless `path` is a file; [] when it is or `path` is empty."""
    if not str(path):
        return []
    p = Path(path)
    if p.is_file():
        return []
    return [(param, f"{p}: not a file" if p.exists() else f"{p}: no such file")]


@dataclass(frozen=True)
class LoadedProgram:
    program: Program
    module: str
    main: Callable[[StageContext], dict | None]


def registered_programs() -> dict[str, str]:
    """The programs installed packages declare (pipeline.site) plus those named in
    $BRAINWAM_PROGRAMS ("name=module,...") — how a site adds its own without installing."""
    programs = dict(site.declared(site.PROGRAMS))
    for item in filter(None, os.environ.get("BRAINWAM_PROGRAMS", "").split(",")):
        name, sep, module = item.strip().partition("=")
        if not sep or not name or not module:
            raise SpecError(f"$BRAINWAM_PROGRAMS: {item!r} is not name=module")
        programs[name] = module
    return programs


def load_program(name: str, where: str) -> LoadedProgram:
    """Import a program by registered name; `where` names the spec location on error."""
    from pipeline.spec import closest

    programs = registered_programs()
    module_name = programs.get(name)
    if module_name is None:
        hint = closest(name, programs)
        raise SpecError(
            f"{where}: unknown program {name!r}"
            + (f" (did you mean {hint!r}?)" if hint else f"; known: {sorted(programs)}")
        )
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise SpecError(f"{where}: program {name!r}: cannot import {module_name} ({exc})") from None
    program = getattr(module, "PROGRAM", None)
    main = getattr(module, "main", None)
    if not isinstance(program, Program) or not callable(main):
        raise SpecError(f"{where}: module {module_name} does not define PROGRAM and main()")
    return LoadedProgram(program, module_name, main)


@dataclass(frozen=True)
class InputArtifact:
    """A committed, verified artifact handed to a stage."""

    name: str
    id: str
    kind: str
    stage: str
    version: int
    digest: str
    path: Path
    manifest: dict

    def file(self, relpath: str) -> Path:
        return self.path / relpath


@dataclass
class StageContext:
    """Everything a stage program may touch."""

    stage: str
    program: str
    params: dict[str, Any]
    seed: int
    inputs: dict[str, InputArtifact]
    work_dir: Path
    out_dir: Path
    checkpoint_dir: Path
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    extra: dict[str, Any] = field(default_factory=dict)
    _progress: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)  # unit, start, last write

    @property
    def is_rank0(self) -> bool:
        return self.rank == 0

    @property
    def run_dir(self) -> Path:
        """Run records (metrics, event files): kept in the artifact, outside its digest."""
        return self.out_dir / "run"

    def log(self, message: str) -> None:
        """The one path for a stage's own output lines: stderr, which the engine shows live
        and keeps in the attempt's log file.  Lines name the stage (and the rank when
        there are several)."""
        who = f"{self.stage}: rank {self.rank}" if self.world_size > 1 else self.stage
        print(f"{who}: {message}", file=sys.stderr, flush=True)

    def progress(
        self,
        done: int,
        total: int,
        unit: str,
        *,
        every_s: float = 1.0,
        state: str = "running",
        force: bool = False,
        **fields: Any,
    ) -> dict[str, float]:
        """Rank 0's items done of its `total` (`unit`: "logs", "scenes", "steps"...), with
        the rate and an ETA, in `progress.json` for the engine (at most once per `every_s`,
        and always at the end or when `force`d).  A new unit starts a new phase and its
        clock.  Returns the phase's rate and elapsed seconds, which belong in the metrics.

        The one schema of progress.json: `done`, `total`, `unit`, `rate` (items/s),
        `eta_s` (None when unknown), `state` ("running", "done", or how the stage stopped:
        "preempted", "halted"...), and the `fields` a stage adds, which win over the
        computed ones.  The engine reads `exit_code` and `message` (how a stopped stage
        ended and why, one line), `signal` (the signal a preempted stage saved on) and
        `resumed_from` (the checkpoint step the attempt resumed from)."""
        collector.startup_done()  # the rank's start-up ends here (pipeline/collector.py)
        now = time.monotonic()
        if self._progress.get("unit") != unit:  # a new phase: its own clock
            self._progress.update(unit=unit, start=now, last=float("-inf"))
        elapsed = now - self._progress["start"]
        rate = done / elapsed if done and elapsed > 0 else 0.0
        if self.is_rank0 and (force or done >= total or now - self._progress["last"] >= every_s):
            self._progress["last"] = now
            eta = (total - done) / rate if rate > 0 else None
            record = {
                "done": done,
                "total": total,
                "unit": unit,
                "rate": round(rate, 3),
                "eta_s": None if eta is None else round(eta, 1),
                "state": state,
                **fields,
            }
            self.work_dir.mkdir(parents=True, exist_ok=True)
            tmp = self.work_dir / "progress.json.tmp"
            tmp.write_text(json.dumps(record))
            os.replace(tmp, self.work_dir / "progress.json")  # a reader never sees half a record
        return {f"{unit}_per_s": round(rate, 3), "seconds": round(elapsed, 3)}

    def to_json(self) -> dict:
        return {
            "stage": self.stage,
            "program": self.program,
            "params": self.params,
            "seed": self.seed,
            "inputs": {
                k: {
                    "name": a.name,
                    "id": a.id,
                    "kind": a.kind,
                    "stage": a.stage,
                    "version": a.version,
                    "digest": a.digest,
                    "path": str(a.path),
                }
                for k, a in self.inputs.items()
            },
            "work_dir": str(self.work_dir),
            "out_dir": str(self.out_dir),
            "checkpoint_dir": str(self.checkpoint_dir),
            "extra": self.extra,
        }

    @classmethod
    def from_json(cls, data: dict) -> StageContext:
        inputs = {}
        for key, a in data["inputs"].items():
            path = Path(a["path"])
            manifest = json.loads((path / "MANIFEST.json").read_text())
            inputs[key] = InputArtifact(
                a["name"], a["id"], a["kind"], a["stage"], a["version"], a["digest"], path, manifest
            )
        return cls(
            stage=data["stage"],
            program=data["program"],
            params=data["params"],
            seed=data["seed"],
            inputs=inputs,
            work_dir=Path(data["work_dir"]),
            out_dir=Path(data["out_dir"]),
            checkpoint_dir=Path(data["checkpoint_dir"]),
            rank=int(os.environ.get("RANK", 0)),
            world_size=int(os.environ.get("WORLD_SIZE", 1)),
            local_rank=int(os.environ.get("LOCAL_RANK", 0)),
            extra=data.get("extra", {}),
        )
