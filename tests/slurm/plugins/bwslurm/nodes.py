"""t_gated_train that first prints, from every rank, the host it runs on: the multi-node
tests read in the attempt log that the ranks really ran on different nodes."""

from __future__ import annotations

import dataclasses
import socket
import sys

from pipeline.program import StageContext

from . import gated

PROGRAM = dataclasses.replace(gated.PROGRAM, name="t_node_train")


def main(ctx: StageContext) -> dict:
    # One write, newline included: both ranks' output reaches one log through srun, and
    # print's separate write of the newline let another rank's line land in between.
    sys.stdout.write(f"rank {ctx.rank} of {ctx.world_size} on host {socket.gethostname()}\n")
    sys.stdout.flush()
    return gated.main(ctx)
