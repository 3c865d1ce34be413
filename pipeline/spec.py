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

    [stages.coord]
    program = "train_coord"
    matrix = { seed = [0, 1, 2] }          # one stage per value: coord@0, coord@1, coord@2
    inputs = { wam = "wam@${seed}" }       # `${key}`: this expansion's matrix value

    [stages.table]
    program = "compare_reports"
    inputs = { brainwam = "eval@*" }       # a gather: inputs brainwam@0, brainwam@1, ...

A matrix stage expands, before anything else sees the spec, into one ordinary stage per
combination of its matrix values; the rest of the pipeline knows only the expanded
stages (docs/pipeline.md, "Matrix stages").  Every error names the file and the dotted
key and is raised as a `SpecError`.
"""

from __future__ import annotations

import difflib
import itertools
import re
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources as importlib_resources
from pathlib import Path
from typing import Any

from base.errors import SpecError
from pipeline import site

PINNED_RE = re.compile(r"^[A-Za-z0-9_.\-@=,+]+:(latest|v\d+)$|^[0-9a-f]{16}$")
STAGE_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]*$")
TIME_RE = re.compile(r"^(\d+-)?\d{1,2}:\d{2}:\d{2}$")

# Matrix expansion.  A written stage name cannot contain MATRIX_SEP, so an expanded name
# (`coord@0`, `coord@seed=0,lr=0.001`) never clashes with a written one.
MATRIX_SEP = "@"
GATHER = "@*"  # `inputs = { x = "stage@*" }`: every expansion of a matrix stage
MATRIX_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
NAME_PART_RE = re.compile(r"^[A-Za-z0-9_.+\-]+$")  # what a value may render to in a name
# `${key}`; `$${...}` is the literal text `${...}`; a `${` without `}` is an error.
INTERP_RE = re.compile(r"\$(\$?)\{([^}]*)(\}?)")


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

    def cpus_per_node(self) -> int:
        """The CPUs a node's ranks hold: `cpus_per_task` (one task per node runs torchrun),
        or else one core per rank."""
        return self.cpus_per_task or self.nproc_per_node

    def rank_threads(self) -> int:
        """Each rank's intra-op threads: its share of the node's CPUs, at least one."""
        return max(1, self.cpus_per_node() // self.nproc_per_node)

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
    seed: int | None = None  # the stage's own seed; None: the pipeline's
    table: str = ""  # the [stages.NAME] it came from, when a matrix expanded it
    matrix: dict[str, Any] = field(default_factory=dict)  # this expansion's values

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
    groups: dict[str, list[str]] = field(default_factory=dict)  # matrix stage -> its expansions

    def seed_of(self, name: str) -> int:
        """The seed stage `name` runs with: its own, else the pipeline's."""
        own = self.stages[name].seed
        return self.seed if own is None else own

    def resolve_names(self, names, prefix: str = "") -> list[str]:
        """Stage names as given on the command line: a matrix stage's name stands for
        all its expansions.  An unknown name is an error starting with `prefix`
        (formatted with the name: "--force {name}: ")."""
        out: list[str] = []
        for name in names:
            found = [name] if name in self.stages else self.groups.get(name)
            if found is None:
                hint = closest(name, [*self.stages, *self.groups])
                raise SpecError(
                    f"{prefix.format(name=name)}no stage {name!r} in {self.source}"
                    + (f" (did you mean {hint!r}?)" if hint else "")
                )
            out.extend(n for n in found if n not in out)
        return out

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


class GatherableInputs(dict):
    """A program's declared inputs, where `NAME@TAIL` is one more instance of input NAME.

    A gather (`inputs = { brainwam = "eval@*" }`) hands a program one input per expansion
    of a matrix stage, named `brainwam@0`, `brainwam@1`, ...  A program that takes such
    families declares its inputs as `GatherableInputs({...})`; binding then looks up
    `brainwam@0` as `brainwam` (its kinds, its optionality), and the program finds every
    instance in `ctx.inputs`.  A program with a plain dict refuses gathers by name.  Binding
    checks a required input by its plain name, so a gatherable input is declared optional."""

    def __contains__(self, name) -> bool:
        return super().__contains__(self._declared(name))

    def __getitem__(self, name):
        return super().__getitem__(self._declared(name))

    def get(self, name, default=None):
        return super().get(self._declared(name), default)

    def _declared(self, name):
        if isinstance(name, str) and not super().__contains__(name):
            base, sep, tail = name.partition(MATRIX_SEP)
            if sep and tail:
                return base
        return name


PIPELINE_KEYS = {"name", "seed", "description"}
STAGE_KEYS = {"program", "inputs", "params", "resources", "frozen", "description", "matrix", "seed"}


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


# -- matrix expansion ----------------------------------------------------------------------


def render(value: Any) -> str:
    """A matrix value as text, in a stage name or inside an interpolated string."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def _matrix_combinations(raw: Any, where: str) -> list[dict[str, Any]]:
    """Every combination of a stage's matrix values: the first key varies slowest."""
    if not isinstance(raw, dict):
        raise SpecError(f"{where}: expected a table of value lists, e.g. matrix = {{ seed = [0, 1, 2] }}")
    if not raw:
        raise SpecError(f"{where}: empty matrix (give at least one key with a list of values)")
    for key, values in raw.items():
        at = f"{where}.{key}"
        if not MATRIX_KEY_RE.match(key):
            raise SpecError(f"{at}: a matrix key is letters, digits and '_', not starting with a digit")
        if not isinstance(values, list):
            raise SpecError(f"{at}: expected a list of values, got {type(values).__name__} {values!r}")
        if not values:
            raise SpecError(f"{at}: empty list (the stage would expand to no stages)")
        named: dict[str, Any] = {}
        for i, value in enumerate(values):
            if not isinstance(value, (str, int, float)):  # bool is an int
                raise SpecError(
                    f"{at}[{i}]: a matrix value is a string, number or boolean, got {type(value).__name__} {value!r}"
                )
            if key == "seed" and (isinstance(value, bool) or not isinstance(value, int)):
                raise SpecError(f"{at}[{i}]: a seed is an integer, got {value!r}")
            text = render(value)
            if not NAME_PART_RE.match(text):
                raise SpecError(
                    f"{at}[{i}]: {value!r} cannot be part of a stage name (letters, digits, '_', '-', '.', '+')"
                )
            if text in named:
                raise SpecError(f"{at}: {named[text]!r} and {value!r} would both name the stage ...@{text}")
            named[text] = value
    keys = list(raw)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(raw[k] for k in keys))]


def expanded_name(table: str, combo: dict[str, Any]) -> str:
    """`coord@0` for a one-key matrix; `coord@seed=0,lr=0.001` (matrix key order) for more."""
    if len(combo) == 1:
        return f"{table}{MATRIX_SEP}{render(next(iter(combo.values())))}"
    return table + MATRIX_SEP + ",".join(f"{k}={render(v)}" for k, v in combo.items())


def _matrix_value(key: str, combo: dict[str, Any], where: str) -> Any:
    if key in combo:
        return combo[key]
    if not combo:
        raise SpecError(f"{where}: ${{{key}}} names a matrix key, but this stage has no matrix")
    hint = closest(key, combo)
    raise SpecError(
        f"{where}: ${{{key}}}: no matrix key {key!r}"
        + (f" (did you mean {hint!r}?)" if hint else f"; this stage's matrix has {', '.join(combo)}")
    )


def interpolate(value: Any, combo: dict[str, Any], where: str) -> Any:
    """`value` with each `${key}` replaced by this expansion's matrix value, in strings at
    any depth of lists and tables.  A string that is exactly `${key}` takes the value
    itself (an integer stays an integer); inside longer text the value is rendered."""
    if isinstance(value, list):
        return [interpolate(v, combo, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {k: interpolate(v, combo, f"{where}.{k}") for k, v in value.items()}
    if not isinstance(value, str) or "${" not in value:
        return value
    whole = INTERP_RE.fullmatch(value)
    if whole and not whole[1] and whole[3]:
        return _matrix_value(whole[2], combo, where)

    def one(m: re.Match) -> str:
        if m[1]:
            return "${" + m[2] + m[3]
        if not m[3]:
            raise SpecError(f"{where}: '${{' without a closing '}}' in {value!r} (write '$${{' for the text '${{')")
        return render(_matrix_value(m[2], combo, where))

    return INTERP_RE.sub(one, value)


def _stage_spec(name: str, table: str, body: dict, combo: dict[str, Any], where: str) -> StageSpec:
    """One stage from its table, with this expansion's matrix values filled in."""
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
    resolved_inputs = {}
    for key, ref in inputs.items():
        ref = interpolate(ref, combo, f"{where}.inputs.{key}")
        if not isinstance(ref, str):
            raise SpecError(f"{where}.inputs.{key}: expected a stage or ref, got {type(ref).__name__} {ref!r}")
        resolved_inputs[key] = ref
    if "seed" in combo:
        seed = combo["seed"]
    else:
        seed = interpolate(body.get("seed"), combo, f"{where}.seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise SpecError(f"{where}.seed: expected int, got {seed!r}")
    return StageSpec(
        name=name,
        program=program,
        inputs=resolved_inputs,
        params=interpolate(dict(params), combo, f"{where}.params"),
        resources=Resources.parse(body.get("resources", {}), f"{where}.resources"),
        frozen=frozen,
        description=str(interpolate(str(body.get("description", "")), combo, f"{where}.description")),
        seed=seed,
        table=table,
        matrix=dict(combo),
    )


def _link_inputs(stage: StageSpec, stages: dict, groups: dict, source: str) -> dict[str, str]:
    """The stage's inputs with gathers (`stage@*`) expanded, each ref checked."""
    out: dict[str, str] = {}
    for input_name, ref in stage.inputs.items():
        where = f"{source}: stages.{stage.table or stage.name}.inputs.{input_name}"
        if stage.table and stage.table != stage.name:
            where += f" (in {stage.name})"
        if ref.endswith(GATHER):
            base = ref[: -len(GATHER)]
            if base not in groups:
                why = "has no matrix" if base in stages else "is not a stage of this spec"
                raise SpecError(f"{where}: {ref!r}: {base!r} {why}; '@*' gathers the stages of a matrix stage")
            for member in groups[base]:
                name = input_name + member[len(base) :]
                if name in stage.inputs or name in out:
                    raise SpecError(f"{where}: the gathered input {name!r} is also given by name")
                out[name] = member
        elif ref in stages or PINNED_RE.match(ref):
            out[input_name] = ref
        elif ref in groups:
            members = groups[ref]
            raise SpecError(
                f"{where}: {ref!r} is a matrix stage; name one of its stages ({', '.join(members[:3])}"
                f"{', ...' if len(members) > 3 else ''}), pair by key ({ref}@${{KEY}}) or gather them ({ref}@*)"
            )
        elif MATRIX_SEP in ref and ref.partition(MATRIX_SEP)[0] in groups:  # a value the matrix lacks
            base = ref.partition(MATRIX_SEP)[0]
            raise SpecError(f"{where}: {ref!r} is not a stage: {base!r} expands to {', '.join(groups[base])}")
        else:
            hint = closest(ref, [*stages, *groups])
            raise SpecError(
                f"{where}: {ref!r} is neither a "
                f"stage of this spec nor a pinned ref (STAGE:vN, STAGE:latest, artifact id)"
                + (f" (did you mean {hint!r}?)" if hint else "")
            )
    return out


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
    stages: dict[str, StageSpec] = {}
    groups: dict[str, list[str]] = {}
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
        if "matrix" not in body:
            stages[name] = _stage_spec(name, "", body, {}, where)
            continue
        combos = _matrix_combinations(body["matrix"], f"{where}.matrix")
        if "seed" in body and "seed" in combos[0]:
            raise SpecError(f"{where}.seed: the matrix sets this stage's seed (matrix.seed); give one or the other")
        groups[name] = []
        for combo in combos:
            full = expanded_name(name, combo)
            stages[full] = _stage_spec(full, name, body, combo, where)
            groups[name].append(full)
    for stage in stages.values():
        stage.inputs = _link_inputs(stage, stages, groups, source)
    spec = PipelineSpec(
        str(head.get("name", Path(source).stem)), source, seed, str(head.get("description", "")), stages, groups
    )
    spec.topo_order()  # raises on cycles
    return spec


def parse_value(raw: str) -> Any:
    """A --set value as TOML would read it (1, 1.5, true, "x", [1, 2]); else the string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _override_target(spec: PipelineSpec, item: str) -> tuple[str, str, str]:
    """(stage or matrix stage, key, value) of `STAGE.KEY=VALUE`.  An expanded name may
    hold '.' and '=' (`coord@lr=0.5`), so the longest known name the item starts with wins."""
    for name in sorted([*spec.stages, *spec.groups], key=len, reverse=True):
        if item.startswith(name + "."):
            key, sep, value = item[len(name) + 1 :].partition("=")
            if sep and key:
                return name, key, value
            break
    lhs, sep, value = item.partition("=")
    stage_name, dot, key = lhs.partition(".")
    if not sep or not dot or not key:
        raise SpecError(f"--set {item!r}: expected STAGE.KEY=VALUE")
    hint = closest(stage_name, [*spec.stages, *spec.groups])
    raise SpecError(
        f"--set {item!r}: no stage {stage_name!r} in {spec.source}" + (f" (did you mean {hint!r}?)" if hint else "")
    )


def apply_overrides(spec: PipelineSpec, overrides: list[str]) -> None:
    """Apply `STAGE.KEY=VALUE` overrides: KEY is a param, `resources.X`, `frozen` or
    `seed`.  A matrix stage's name sets the key in every one of its expansions."""
    for item in overrides:
        target, key, value = _override_target(spec, item)
        parsed = parse_value(value)
        for stage_name in spec.resolve_names([target]):
            _override(spec.stages[stage_name], item, key, value, parsed)


def _override(stage: StageSpec, item: str, key: str, value: str, parsed: Any) -> None:
    if key == "frozen":
        if not isinstance(parsed, bool):
            raise SpecError(f"--set {item!r}: frozen takes true or false")
        stage.frozen = parsed
    elif key == "seed":
        if isinstance(parsed, bool) or not isinstance(parsed, int):
            raise SpecError(f"--set {item!r}: seed takes an integer")
        if "seed" in stage.matrix:
            raise SpecError(f"--set {item!r}: the matrix sets the seed of {stage.name}")
        stage.seed = parsed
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
