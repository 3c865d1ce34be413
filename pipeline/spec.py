"""Pipeline specs: TOML parsed into dataclasses and validated before anything runs.

    [pipeline]
    name = "tiny"
    seed = 0

    [stages.wam]
    program = "train_wam"
    inputs = { cache = "cache" }          # an upstream stage, or a pinned ref "wam:v3"
    params = { steps = 200 }
    resources = { nproc_per_node = 2, time_limit = "00:30:00" }
    frozen = false                         # true: never rerun, use the recorded artifact

Every error names the file and the dotted key and is raised as a `SpecError`.
"""

from __future__ import annotations

import difflib
import re
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources as importlib_resources
from pathlib import Path
from typing import Any

from base.errors import SpecError
from pipeline import site

PINNED_RE = re.compile(r"^[A-Za-z0-9_.\-]+:(latest|v\d+)$|^[0-9a-f]{16}$")
STAGE_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]*$")
TIME_RE = re.compile(r"^(\d+-)?\d{1,2}:\d{2}:\d{2}$")


def closest(word: str, candidates) -> str | None:
    found = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.5)
    return found[0] if found else None


def unknown_key_error(where: str, key: str, known) -> SpecError:
    hint = closest(key, known)
    suggestion = f" (did you mean {hint!r}?)" if hint else f"; known keys: {sorted(known)}"
    return SpecError(f"{where}: unknown key {key!r}{suggestion}")


@dataclass
class Resources:
    nproc_per_node: int = 1
    nodes: int = 1
    gpus_per_node: int = 0
    cpus_per_task: int = 0  # 0: let the executor decide
    mem: str = ""  # Slurm syntax, e.g. "64G"; "" = cluster default
    time_limit: str = "01:00:00"  # [D-]HH:MM:SS
    max_restarts: int = 0
    partition: str = ""
    account: str = ""
    qos: str = ""

    @classmethod
    def parse(cls, raw: Any, where: str) -> Resources:
        if not isinstance(raw, dict):
            raise SpecError(f"{where}: expected a table, got {type(raw).__name__}")
        known = {f.name: f for f in fields(cls)}
        values = {}
        for key, value in raw.items():
            if key not in known:
                raise unknown_key_error(where, key, known)
            expected = type(known[key].default)
            if not isinstance(value, expected) or isinstance(value, bool):
                raise SpecError(f"{where}.{key}: expected {expected.__name__}, got {value!r}")
            values[key] = value
        res = cls(**values)
        for key in ("nproc_per_node", "nodes"):
            if getattr(res, key) < 1:
                raise SpecError(f"{where}.{key}: must be >= 1, got {getattr(res, key)}")
        if not TIME_RE.match(res.time_limit):
            raise SpecError(f"{where}.time_limit: expected [D-]HH:MM:SS, got {res.time_limit!r}")
        return res

    @property
    def world_size(self) -> int:
        return self.nodes * self.nproc_per_node

    def time_limit_s(self) -> int:
        days, _, hms = self.time_limit.rpartition("-")
        h, m, s = (int(x) for x in hms.split(":"))
        return (int(days) if days else 0) * 86400 + h * 3600 + m * 60 + s


@dataclass
class StageSpec:
    name: str
    program: str
    inputs: dict[str, str] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)  # as given (not yet resolved)
    resources: Resources = field(default_factory=Resources)
    frozen: bool = False
    description: str = ""

    def upstream(self, stage_names) -> dict[str, str]:
        """input name -> upstream stage name, for inputs that refer to stages."""
        return {k: v for k, v in self.inputs.items() if v in stage_names}


@dataclass
class PipelineSpec:
    name: str
    source: str  # file path, or "builtin:<name>"
    seed: int
    description: str
    stages: dict[str, StageSpec]

    def topo_order(self) -> list[str]:
        order, state = [], {}

        def visit(name: str, path: list[str]) -> None:
            if state.get(name) == "done":
                return
            if state.get(name) == "visiting":
                cycle = path[path.index(name) :] + [name]
                raise SpecError(f"{self.source}: stages form a cycle: {' -> '.join(cycle)}")
            state[name] = "visiting"
            for up in self.stages[name].upstream(self.stages).values():
                visit(up, path + [name])
            state[name] = "done"
            order.append(name)

        for name in sorted(self.stages):
            visit(name, [])
        return order

    def upstream_of(self, names: set[str]) -> set[str]:
        """`names` and every stage they depend on, transitively."""
        out, frontier = set(names), list(names)
        while frontier:
            for up in self.stages[frontier.pop()].upstream(self.stages).values():
                if up not in out:
                    out.add(up)
                    frontier.append(up)
        return out

    def downstream_of(self, name: str) -> set[str]:
        out, frontier = {name}, [name]
        while frontier:
            cur = frontier.pop()
            for s in self.stages.values():
                if s.name not in out and cur in s.upstream(self.stages).values():
                    out.add(s.name)
                    frontier.append(s.name)
        return out


PIPELINE_KEYS = {"name", "seed", "description"}
STAGE_KEYS = {"program", "inputs", "params", "resources", "frozen", "description"}


def _builtin_spec_files() -> dict:
    """Spec name -> resource of every `SPEC.toml` in the packages the site declares."""
    found = {}
    for package in site.declared(site.SPECS).values():
        for p in importlib_resources.files(package).iterdir():
            if p.name.endswith(".toml"):
                found.setdefault(p.name[:-5], p)
    return found


def builtin_specs() -> list[str]:
    return sorted(_builtin_spec_files())


def read_spec_text(spec: str) -> tuple[str, str]:
    """(source label, TOML text) for a path or a built-in spec name."""
    path = Path(spec)
    if path.suffix == ".toml" or path.exists():
        try:
            return str(path), path.read_text()
        except FileNotFoundError:
            raise SpecError(f"{spec}: no such spec file") from None
    names = builtin_specs()
    if spec in names:
        text = _builtin_spec_files()[spec].read_text()
        return f"builtin:{spec}", text
    hint = closest(spec, names)
    raise SpecError(
        f"{spec}: not a spec file or built-in spec" + (f" (did you mean {hint!r}?)" if hint else f"; built-in: {names}")
    )


def parse_spec(source: str, text: str) -> PipelineSpec:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: invalid TOML: {exc}") from None
    for key in raw:
        if key not in ("pipeline", "stages"):
            raise unknown_key_error(source, key, ("pipeline", "stages"))
    head = raw.get("pipeline", {})
    for key in head:
        if key not in PIPELINE_KEYS:
            raise unknown_key_error(f"{source}: pipeline", key, PIPELINE_KEYS)
    seed = head.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise SpecError(f"{source}: pipeline.seed: expected int, got {seed!r}")
    stages_raw = raw.get("stages")
    if not isinstance(stages_raw, dict) or not stages_raw:
        raise SpecError(f"{source}: no [stages.NAME] tables")
    stages = {}
    for name, body in stages_raw.items():
        where = f"{source}: stages.{name}"
        if not STAGE_NAME_RE.match(name):
            raise SpecError(f"{where}: stage names are letters, digits, '_' and '-'")
        if not isinstance(body, dict):
            raise SpecError(f"{where}: expected a table")
        for key in body:
            if key not in STAGE_KEYS:
                raise unknown_key_error(where, key, STAGE_KEYS)
        if "program" not in body:
            raise SpecError(f"{where}: missing key 'program'")
        program = body["program"]
        inputs = body.get("inputs", {})
        params = body.get("params", {})
        frozen = body.get("frozen", False)
        if not isinstance(program, str):
            raise SpecError(f"{where}.program: expected a string")
        if not isinstance(inputs, dict) or not all(isinstance(v, str) for v in inputs.values()):
            raise SpecError(f"{where}.inputs: expected a table of strings")
        if not isinstance(params, dict):
            raise SpecError(f"{where}.params: expected a table")
        if not isinstance(frozen, bool):
            raise SpecError(f"{where}.frozen: expected true or false")
        stages[name] = StageSpec(
            name=name,
            program=program,
            inputs=dict(inputs),
            params=dict(params),
            resources=Resources.parse(body.get("resources", {}), f"{where}.resources"),
            frozen=frozen,
            description=str(body.get("description", "")),
        )
    spec = PipelineSpec(
        str(head.get("name", Path(source).stem)), source, seed, str(head.get("description", "")), stages
    )
    for stage in stages.values():
        for input_name, ref in stage.inputs.items():
            if ref not in stages and not PINNED_RE.match(ref):
                hint = closest(ref, stages)
                raise SpecError(
                    f"{source}: stages.{stage.name}.inputs.{input_name}: {ref!r} is neither a "
                    f"stage of this spec nor a pinned ref (STAGE:vN, STAGE:latest, artifact id)"
                    + (f" (did you mean {hint!r}?)" if hint else "")
                )
    spec.topo_order()  # raises on cycles
    return spec


def parse_value(raw: str) -> Any:
    """A --set value as TOML would read it (1, 1.5, true, "x", [1, 2]); else the string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def apply_overrides(spec: PipelineSpec, overrides: list[str]) -> None:
    """Apply `STAGE.KEY=VALUE` overrides: KEY is a param, `resources.X` or `frozen`."""
    for item in overrides:
        lhs, sep, value = item.partition("=")
        stage_name, dot, key = lhs.partition(".")
        if not sep or not dot or not key:
            raise SpecError(f"--set {item!r}: expected STAGE.KEY=VALUE")
        if stage_name not in spec.stages:
            hint = closest(stage_name, spec.stages)
            raise SpecError(
                f"--set {item!r}: no stage {stage_name!r} in {spec.source}"
                + (f" (did you mean {hint!r}?)" if hint else "")
            )
        stage = spec.stages[stage_name]
        parsed = parse_value(value)
        if key == "frozen":
            if not isinstance(parsed, bool):
                raise SpecError(f"--set {item!r}: frozen takes true or false")
            stage.frozen = parsed
        elif key.startswith("resources."):
            merged = {f.name: getattr(stage.resources, f.name) for f in fields(Resources)}
            sub = key.split(".", 1)[1]
            if sub not in merged:
                raise unknown_key_error(f"--set {item!r}: resources", sub, merged)
            merged[sub] = value if isinstance(merged[sub], str) else parsed
            stage.resources = Resources.parse(merged, f"--set {item!r}: resources")
        else:
            # The param's declared type decides how a bare word is read (checked later).
            stage.params[key] = ("__raw__", value, parsed)


def load_spec(spec: str, overrides: list[str] | None = None) -> PipelineSpec:
    source, text = read_spec_text(spec)
    parsed = parse_spec(source, text)
    apply_overrides(parsed, overrides or [])
    return parsed
