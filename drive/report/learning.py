"""A training stage's learning curves: the validation table and the plot.

`learning_table` and `write_learning_plot` turn a stage's validation records (val.jsonl:
val loss, and with scoring val PDMS, ADE and FDE) into the markdown table its artifact
shows (`learning.md`) and the plot beside its loss curves (`run/learning_curve.png`).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

LEARNING_TABLE = "learning.md"  # in out/: the artifact's table (brainwam shows it)
LEARNING_PLOT = "learning_curve.png"  # in out/run/, beside metrics.jsonl and tb/


def _cell(value, digits: int, scale: float = 1.0) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    return f"{scale * value:.{digits}f}"


def learning_table(stage: str, records: list[dict], chosen: dict, scored_scenes: int | None) -> str:
    """Markdown: one row per validation (step, val loss, val PDMS, ADE, FDE), the exported
    one ticked.  `records` are val.jsonl records; `chosen` the trainer's selection."""
    from drive.report.markdown import markdown_table

    rule = {"val_pdms": "the best val PDMS; ties: the lower val loss", "val_loss": "the lowest val loss"}
    head = (
        f"## {stage}: validation curve\n\n"
        f"Exported: the weights after step {chosen['step']} ({rule.get(chosen['metric'], chosen['metric'])}).\n"
    )
    if scored_scenes:
        head += (
            f"Val PDMS (NAVSIM v1, x 100) and ADE/FDE (metres, to the human trajectory) over "
            f"{scored_scenes} val scenes.\n"
        )
    head += "\n"
    body = [
        [
            str(r["step"]),
            _cell(r.get("val_loss"), 4),
            _cell(r.get("val_pdms"), 1, 100.0),
            _cell(r.get("val_ade"), 3),
            _cell(r.get("val_fde"), 3),
            "✓" if r["step"] == chosen["step"] else "",
        ]
        for r in records
    ]
    return head + markdown_table(["step", "val loss", "val PDMS", "ADE (m)", "FDE (m)", "chosen"], body)


def write_learning_plot(path: Path, stage: str, records: list[dict], train: list[dict], chosen_step: int) -> None:
    """A PNG of the learning curves: train and val loss (log scale), and, when scored, val
    PDMS and ADE/FDE against the step; the exported step marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from artifacts.atomic import write_bytes

    scored = any(r.get("val_pdms") is not None for r in records)
    fig, axes = plt.subplots(1, 3 if scored else 1, figsize=(13 if scored else 5, 3.6), squeeze=False)
    axes = axes[0]
    steps = [r["step"] for r in records]
    ax = axes[0]
    if train:
        ax.plot([r["step"] for r in train], [r["loss"] for r in train], color="0.7", lw=0.8, label="train loss")
    ax.plot(steps, [r["val_loss"] for r in records], "o-", color="C0", label="val loss")
    ax.set_yscale("log")
    ax.set_ylabel("loss")
    if scored:
        axes[1].plot(steps, [100.0 * r["val_pdms"] for r in records], "o-", color="C2", label="val PDMS")
        axes[1].set_ylabel("PDMS (NAVSIM v1)")
        axes[2].plot(steps, [r["val_ade"] for r in records], "o-", color="C1", label="ADE")
        axes[2].plot(steps, [r["val_fde"] for r in records], "s--", color="C3", label="FDE")
        axes[2].set_ylabel("metres")
    for a in axes:
        a.axvline(chosen_step, color="k", ls=":", lw=1, label=f"exported (step {chosen_step})")
        a.set_xlabel("step")
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    fig.suptitle(f"{stage}: learning curves", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    write_bytes(Path(path), buf.getvalue())
