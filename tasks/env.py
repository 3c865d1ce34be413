"""The training loop's `RunEnv` of a stage: its folders, seed, placement and exit codes.

Every training program builds it once from its StageContext and hands it to
`training.loop.train` (and to what else needs the placement).
"""

from __future__ import annotations

from pipeline.program import EXIT_HALTED, EXIT_PREEMPTED, StageContext


def run_env(ctx: StageContext):
    """The RunEnv of this stage process (its rank, world size and device worked out here)."""
    from training.device import placement
    from training.env import RunEnv

    return RunEnv(
        name=ctx.stage,
        seed=ctx.seed,
        out_dir=ctx.out_dir,
        checkpoint_dir=ctx.checkpoint_dir,
        work_dir=ctx.work_dir,
        placement=placement(ctx.local_rank),
        log=ctx.log,
        progress=ctx.progress,
        exit_preempted=EXIT_PREEMPTED,
        exit_nonfinite=EXIT_HALTED,  # the pipeline's word for a stage that stopped itself
        # Under an engine, retention deletes only what it has registered (docs/checkpoints.md).
        registers_checkpoints=bool(ctx.extra.get("registers_checkpoints")),
    )
