"""smoke_train that fails at `gate_step` while the file `gate` exists.

A failure that persists across attempts until the test removes the file: the rerun
then resumes from the checkpoints the failed attempt left.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.program import Param, Program, StageContext
from stages import smoke_train

PROGRAM = Program(
    name="t_gated_train",
    output_kind="checkpoint",
    inputs=smoke_train.PROGRAM.inputs,
    params={**smoke_train.PROGRAM.params,
            "gate": Param(str, "", "fail while this file exists"),
            "gate_step": Param(int, -1, "the step that fails")},
    resumable=True,
)


def main(ctx: StageContext) -> dict:
    from stages.trainer import TrainConfig, train

    params = PROGRAM.resolve_params(ctx.params, f"stage {ctx.stage}.params")
    gate, gate_step = params.pop("gate"), params.pop("gate_step")
    ctx.params = params
    task = smoke_train.build_task(ctx)
    inner = task.step

    def step(model, batch, info):
        if info.micro == 0 and info.step == gate_step and gate and Path(gate).exists():
            raise RuntimeError(f"gate {gate} is closed at step {info.step}")
        return inner(model, batch, info)

    task.step = step
    cfg = TrainConfig(steps=params["steps"], save_every=params["save_every"],
                      keep_last=params["keep_last"], grad_clip=params["grad_clip"],
                      progress_every_s=1.0)
    return train(ctx, cfg, task)
