"""train_wam with the fault knobs of tests.plugins.bwfault.faults."""

from __future__ import annotations

from pipeline.program import StageContext
from stages import train_wam

from .faults import fault_program, run_with_faults

PROGRAM = fault_program("t_fault_wam", train_wam.PROGRAM)


def main(ctx: StageContext) -> dict:
    return run_with_faults(ctx, PROGRAM, train_wam.main)
