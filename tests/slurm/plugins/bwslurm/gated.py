"""smoke_train that fails at `gate_step` while the file `gate` exists, with the fault
knobs of tests.plugins.bwfault too: the Slurm tests' one wrapper of smoke_train.

The gate is a failure that persists across attempts until the test removes the file:
the rerun then resumes from the checkpoints the failed attempt left.  A hold
(`hold_at_step`, `hold_dir`) stops every rank at a known step until the test releases it
or a preemption signal arrives.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pipeline.program import Param, Program, StageContext
from stages import smoke_train
from tests.plugins.bwfault.faults import FAULT_PARAMS, Faults

PROGRAM = Program(
    name="t_gated_train",
    output_kind="checkpoint",
    inputs=smoke_train.PROGRAM.inputs,
    params={
        **smoke_train.PROGRAM.params,
        **FAULT_PARAMS,
        "gate": Param(str, "", "fail while this file exists"),
        "gate_step": Param(int, -1, "the step that fails"),
    },
)


def main(ctx: StageContext) -> dict:
    params = PROGRAM.resolve_params(ctx.params, f"stage {ctx.stage}.params")
    gate, gate_step = params.pop("gate"), params.pop("gate_step")
    faults = Faults(ctx.stage, **{key: params.pop(key) for key in FAULT_PARAMS})
    ctx.params = params

    def wrap_task(task):
        task = faults.wrap(task)
        inner = task.step

        def step(model, batch, info):
            if info.micro == 0 and info.step == gate_step and gate and Path(gate).exists():
                raise RuntimeError(f"gate {gate} is closed at step {info.step}")
            return inner(model, batch, info)

        return dataclasses.replace(task, step=step)

    return smoke_train.main(ctx, wrap_task=wrap_task)
