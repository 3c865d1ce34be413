"""Running a training task through the shared loop and recording its validations.

Every training stage (the three BrainWAM stages and the ego-status MLP) trains through
`train_and_record`, chooses its exported weights by `selection_for` and reports its
validation curve with `val_summary`, so every learned row of a report is made alike.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from pipeline.program import StageContext
from tasks.params import train_config

# Receives a stage's TrainTask and returns the one to train: the seam through which test
# plugins wrap `step` to inject faults (a hold at a step, a failure, a NaN).
WrapTask = Callable[[Any], Any]


def selection_for(scorer) -> Any:
    """Export the best val PDMS (ties: the lower val loss) when scoring, else the best val loss."""
    from training.selection import Selection

    if scorer is not None:
        return Selection(by=(("val_pdms", "max"), ("val_loss", "min")))
    return Selection(by=(("val_loss", "min"),))


def train_and_record(ctx: StageContext, env, task, val_log, scorer) -> tuple[dict[str, Any], list[dict]]:
    """Train `task` with the shared loop; rank 0 then writes run/val.jsonl, learning.md and
    the learning-curve plot.  Returns the trainer's summary and the validation records."""
    from artifacts.atomic import write_text
    from training.loop import train
    from training.validation import VAL_FILE

    try:
        summary = train(env, train_config(ctx.params), task)
        history = val_log.history()
        if ctx.is_rank0:
            ctx.run_dir.mkdir(parents=True, exist_ok=True)
            write_text(ctx.run_dir / VAL_FILE, "".join(json.dumps(r, sort_keys=True) + "\n" for r in history))
            write_learning_curves(ctx, history, summary["selection"], scorer.scenes if scorer else None)
    finally:
        val_log.close()
    return summary, history


def write_learning_curves(ctx: StageContext, history: list[dict], chosen: dict, scored: int | None) -> None:
    """Rank 0: learning.md (the validation table) and run/learning_curve.png."""
    from artifacts.atomic import write_text
    from drive.report.learning import LEARNING_PLOT, LEARNING_TABLE, learning_table, write_learning_plot
    from training.reporting import train_records

    write_text(ctx.out_dir / LEARNING_TABLE, learning_table(ctx.stage, history, chosen, scored))
    write_learning_plot(ctx.run_dir / LEARNING_PLOT, ctx.stage, history, train_records(ctx.run_dir), chosen["step"])


def val_summary(history: list[dict], val_samples: int) -> dict[str, Any]:
    """The validation curve's ends, for a training stage's summary."""
    first, last = history[0], history[-1]
    return {
        "val_samples": val_samples,
        "val_loss_initial": first["val_loss"],
        "val_loss_initial_step": first["step"],
        "val_loss_final": last["val_loss"],
        "val_loss_final_step": last["step"],
        "val_loss_ratio": last["val_loss"] / first["val_loss"] if first["val_loss"] else None,
    }
