"""Spec validation: every error is exit 2 and one line naming file, stage and key."""

from __future__ import annotations

import pytest

GOOD = """
[pipeline]
name = "t"
seed = 3

[stages.a]
program = "t_echo"
params = { value = 2 }

[stages.b]
program = "t_echo"
inputs = { src = "a" }

[stages.r]
program = "t_report"
inputs = { data = "b" }
"""


def spec_file(tmp_path, text: str):
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


def one_line_error(result) -> str:
    assert result.rc == 2, (result.out, result.err)
    lines = [ln for ln in result.err.splitlines() if ln.strip()]
    assert len(lines) == 1, result.err
    assert "Traceback" not in result.err
    return lines[0]


def test_good_spec_plans(tmp_path, cli, plugins):
    res = cli("plan", spec_file(tmp_path, GOOD), "--json")
    assert res.rc == 0, res.err
    stages = res.json()["stages"]
    assert stages["a"]["action"] == "run" and stages["b"]["action"] == "wait"


@pytest.mark.parametrize(
    "mutation, expected",
    [
        (
            ('program = "t_echo"\nparams = { value = 2 }', 'program = "t_echo"\nparms = { value = 2 }'),
            ["stages.a", "unknown key 'parms'", "did you mean 'params'"],
        ),
        (("params = { value = 2 }", "params = { valeu = 2 }"), ["stages.a.params.valeu", "did you mean 'value'"]),
        (("params = { value = 2 }", 'params = { value = "two" }'), ["stages.a.params.value", "expected int", "'two'"]),
        (
            ('program = "t_report"', 'program = "t_reprot"'),
            ["stages.r.program", "unknown program 't_reprot'", "did you mean 't_report'"],
        ),
        (('inputs = { data = "b" }', "inputs = { }"), ["stages.r.inputs", "missing input 'data'"]),
        (('inputs = { data = "b" }', 'inputs = { data = "bb" }'), ["stages.r.inputs.data", "'bb'", "did you mean 'b'"]),
        (
            ("[stages.r]", '[stages.c]\nprogram = "t_echo"\ninputs = { src = "r" }\n\n[stages.r]'),
            ["stages.c.inputs.src", "produces a report", "expects a dataset"],
        ),
        (
            ('[stages.a]\nprogram = "t_echo"', '[stages.a]\nprogram = "t_echo"\ninputs = { src = "b" }'),
            ["cycle", "a -> b -> a"],
        ),
        (("seed = 3", "seed = 3.5"), ["pipeline.seed", "expected int"]),
        (
            ("[stages.r]", '[stages.r]\nresources = { nproc_per_node = "2" }'),
            ["stages.r.resources.nproc_per_node", "expected int"],
        ),
        (
            ("[stages.r]", "[stages.r]\nresources = { gpus = 8 }"),
            ["stages.r.resources", "unknown key 'gpus'", "gpus_per_node"],
        ),
        (("[stages.r]", '[stages.r]\nresources = { time_limit = "90 minutes" }'), ["stages.r.resources.time_limit"]),
        (('name = "t"', 'name = "t"\nsed = 1'), ["pipeline", "unknown key 'sed'", "'seed'"]),
        (("[stages.a]", "[stages.a"), ["invalid TOML"]),
    ],
)
def test_spec_errors_are_one_line(tmp_path, cli, plugins, mutation, expected):
    old, new = mutation
    assert old in GOOD
    path = spec_file(tmp_path, GOOD.replace(old, new, 1))
    line = one_line_error(cli("plan", path))
    assert str(path) in line or "cycle" in line
    for fragment in expected:
        assert fragment in line, line


def test_pinned_ref_kind_and_existence(tmp_path, cli, plugins):
    text = GOOD.replace('inputs = { data = "b" }', 'inputs = { data = "b:v7" }')
    line = one_line_error(cli("plan", spec_file(tmp_path, text)))
    assert "stages.r.inputs.data" in line and "no artifact b:v7" in line


@pytest.mark.process
def test_set_overrides_are_typed(tmp_path, cli, plugins):
    path = spec_file(tmp_path, GOOD)
    assert cli("run", path, "--only", "a", "--set", "a.value=5", "--set", "a.scale=2", "--set", "a.label=123").rc == 0
    shown = cli("show", "a:latest", "--json").json()
    assert shown["params"] == {"value": 5, "scale": 2.0, "label": "123", "fail": False, "sleep": 0.0}
    for bad, fragment in [
        ("a.value=five", "expected int"),
        ("zz.value=1", "no stage 'zz'"),
        ("a.vlue=1", "did you mean 'value'"),
        ("a=1", "STAGE.KEY=VALUE"),
        ("a.resources.nodes=0", "must be >= 1"),
    ]:
        line = one_line_error(cli("plan", path, "--set", bad))
        assert fragment in line, line


def test_unknown_flag_and_builtin_name(cli):
    line = one_line_error(cli("run", "tiny", "--no-such-flag"))
    assert "--no-such-flag" in line
    line = one_line_error(cli("plan", "smoek"))
    assert "did you mean 'smoke'" in line
