"""Bind a parsed spec to its programs: resolve params, check inputs and their kinds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from base.errors import SpecError
from pipeline.program import Program, load_program
from pipeline.spec import PipelineSpec, StageSpec, unknown_key_error


@dataclass
class BoundStage:
    spec: StageSpec
    program: Program
    module: str
    params: dict[str, Any]
    upstream: dict[str, str]  # input name -> upstream stage
    pinned: dict[str, str]  # input name -> pinned artifact ref

    @property
    def name(self) -> str:
        return self.spec.name


def _given_params(stage: StageSpec, program: Program, where: str) -> dict[str, Any]:
    given = {}
    for key, value in stage.params.items():
        if isinstance(value, tuple) and len(value) == 3 and value[0] == "__raw__":
            declared = program.declared(key, f"--set {stage.name}.{key}")
            value = value[1] if declared.type is str else value[2]
        given[key] = value
    return given


def bind(spec: PipelineSpec) -> dict[str, BoundStage]:
    bound: dict[str, BoundStage] = {}
    for name in spec.topo_order():
        stage = spec.stages[name]
        where = f"{spec.source}: stages.{name}"
        loaded = load_program(stage.program, f"{where}.program")
        program = loaded.program
        params = program.resolve_params(_given_params(stage, program, where), f"{where}.params")
        program = program.bound_to(params)  # a space key given (`model.flow.lambda_pred`): a param of this stage
        for input_name in stage.inputs:
            if input_name not in program.inputs:
                raise unknown_key_error(f"{where}.inputs", input_name, program.inputs)
        for input_name, decl in program.inputs.items():
            if input_name not in stage.inputs and not decl.optional:
                raise SpecError(
                    f"{where}.inputs: missing input {input_name!r} "
                    f"(program {program.name} needs a {' or '.join(decl.kind_set)})"
                )
        upstream = stage.upstream(spec.stages)
        for input_name, up in upstream.items():
            produced = bound[up].program.output_kind
            wanted = program.inputs[input_name].kind_set
            if produced not in wanted:
                raise SpecError(
                    f"{where}.inputs.{input_name}: stage {up!r} produces a {produced}, "
                    f"but {program.name} expects a {' or '.join(wanted)}"
                )
        pinned = {k: v for k, v in stage.inputs.items() if k not in upstream}
        bound[name] = BoundStage(stage, program, loaded.module, params, upstream, pinned)
    return bound
