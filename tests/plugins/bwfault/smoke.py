"""smoke_train with the fault knobs of tests.plugins.bwfault.faults."""

from __future__ import annotations

from pipeline.program import StageContext
from stages import smoke_train

from .faults import fault_program, run_with_faults

PROGRAM = fault_program("t_fault_smoke", smoke_train.PROGRAM)


def main(ctx: StageContext) -> dict:
    return run_with_faults(ctx, PROGRAM, smoke_train.main)
