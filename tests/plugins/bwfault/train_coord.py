"""train_coord with the fault knobs of tests.plugins.bwfault.faults."""

from __future__ import annotations

from pipeline.program import StageContext
from stages import train_coord

from .faults import fault_program, run_with_faults

PROGRAM = fault_program("t_fault_coord", train_coord.PROGRAM)


def main(ctx: StageContext) -> dict:
    return run_with_faults(ctx, PROGRAM, train_coord.main)
