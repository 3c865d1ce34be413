"""A program's param space (`"PREFIX.*": ParamSpace(...)`): dotted params whose keys the
program resolves, not the pipeline.  A stage that gives none has exactly the params (and
fingerprint) it would have without the space."""

from __future__ import annotations

import pytest

from base.errors import SpecError
from pipeline.bind import BoundStage
from pipeline.plan import fingerprint, result_params
from pipeline.program import Param, ParamSpace, Program
from pipeline.spec import StageSpec

KNOWN = {"a.width": Param(int, None), "a.rate": Param(float, None), "mode": Param(str, None, choices=("x", "y"))}


def _resolve(key: str):
    if key == "locked":
        return "the stage's own param sets it"
    return KNOWN.get(key)


def _check(p: dict) -> list[tuple[str, str]]:
    width = p.get("cfg.a.width")
    return [("cfg.a.width", f"must be even, got {width}")] if width is not None and width % 2 else []


PLAIN = {"steps": Param(int, 10, "steps"), "cfg": Param(str, "tiny", "config name")}
SPACE = ParamSpace(_resolve, lambda: list(KNOWN), check=_check)


def program(with_space: bool = True) -> Program:
    params = {**PLAIN, "cfg.*": SPACE} if with_space else dict(PLAIN)
    return Program(name="toy", output_kind="thing", params=params)


def bound(prog: Program, given: dict) -> BoundStage:
    params = prog.resolve_params(given, "spec: stages.s.params")
    return BoundStage(StageSpec(name="s", program="toy"), prog.bound_to(params), "toy", params, {}, {})


def fp(b: BoundStage) -> str:
    return fingerprint(b, 0, {"digest": "code"}, {})


def test_the_space_is_kept_apart_from_the_plain_params():
    prog = program()
    assert set(prog.params) == {"steps", "cfg"} and set(prog.spaces) == {"cfg"}
    with pytest.raises(TypeError, match="PREFIX"):
        Program(name="toy", output_kind="thing", params={"cfg": SPACE})


def test_no_space_key_given_changes_neither_params_nor_fingerprint():
    with_space, without = bound(program(), {"steps": 3}), bound(program(False), {"steps": 3})
    assert with_space.params == without.params == {"steps": 3, "cfg": "tiny"}
    assert with_space.program.params == without.program.params
    assert fp(with_space) == fp(without)


def test_a_space_key_is_typed_and_enters_the_fingerprint():
    base = bound(program(), {})
    b = bound(program(), {"cfg.a.rate": 1, "cfg.a.width": 4})
    assert b.params["cfg.a.rate"] == 1.0 and isinstance(b.params["cfg.a.rate"], float)
    assert result_params(b) == {"steps": 10, "cfg": "tiny", "cfg.a.rate": 1.0, "cfg.a.width": 4}
    assert fp(b) != fp(base) and fp(b) != fp(bound(program(), {"cfg.a.rate": 2.0, "cfg.a.width": 4}))


@pytest.mark.parametrize(
    "given, fragment",
    [
        ({"cfg.a.widht": 4}, "stages.s.params.cfg.a.widht: unknown key 'cfg.a.widht' (did you mean 'cfg.a.width'?)"),
        ({"cfg.a.width": "wide"}, "stages.s.params.cfg.a.width: expected int, got str 'wide'"),
        ({"cfg.mode": "z"}, "stages.s.params.cfg.mode: 'z' is not one of ['x', 'y']"),
        ({"cfg.locked": 1}, "stages.s.params.cfg.locked: 'cfg.locked' cannot be set: the stage's own param sets it"),
        ({"cfg.a.width": 3}, "stages.s.params.cfg.a.width: must be even, got 3"),
        ({"cgf.a.width": 3}, "unknown key 'cgf.a.width'; known keys: ['cfg', 'cfg.*', 'steps']"),
    ],
)
def test_space_errors_are_one_line_naming_stage_and_key(given, fragment):
    with pytest.raises(SpecError) as err:
        program().resolve_params(given, "spec: stages.s.params")
    assert fragment in str(err.value) and "\n" not in str(err.value)
