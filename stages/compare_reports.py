"""Stage `compare_reports`: several eval reports -> one comparison table (the ablation table).

Each input is an eval_async report of one row; the input's name gives its row label
(`vla_only` -> "VLA-only", ...). A row may hold several reports, one per training seed:
a spec gathers them (`brainwam = "eval_brainwam@*"` gives the inputs `brainwam@0`,
`brainwam@1`, ...), and every `ROW@TAIL` input is one seed of row ROW (a plain `ROW`
input is a row of one seed).

From each report the model's row at `video_steps` is taken (the `ego_mlp` row takes the
report's `ego_status_mlp` row instead); the reference planners come from the first
report. Reports must have scored the same scenes (same metric-cache artifact, scene count
and scene tokens), otherwise the rows would not be comparable. Per row: every score's
mean over seeds, for PDMS and EPDMS a 95 % bootstrap interval over scenes and seeds
(`drive.report.stats.bootstrap` on the per-scene scores of each report's scenes.json),
each seed's value, and the paired differences to constant velocity (each seed's plans
against the constant-velocity plans of the same report, scene by scene) and, where an
`ego_mlp` row is given, to the ego-status MLP (seed s against its seed s). The same
rows follow over the scenes NAVSIM's filter keeps and over the camera-event scenes, as
each report's scenes.json flags them. The paper's PDMS for the row is shown beside the
measured one where the paper gives it.

Artifact: comparison.json, comparison.md.
"""

from __future__ import annotations

from pathlib import Path

from drive.report.compare import ROWS, compare, comparison_markdown, read_scene_scores, row_labels
from pipeline.program import Input, Param, Program, StageContext
from pipeline.spec import MATRIX_SEP, GatherableInputs

PROGRAM = Program(
    name="compare_reports",
    show=("comparison.md",),
    output_kind="comparison",
    # ROW@TAIL inputs (a gather over a matrix stage) are seeds of ROW.
    inputs=GatherableInputs(
        {
            name: Input("report", f"eval report(s) of the {row.label or 'extra'} row", optional=True)
            for name, row in ROWS.items()
        }
    ),
    params={
        "video_steps": Param(int, 2, "take each model's row at this many video steps"),
        "title": Param(str, "Ablations", "table title"),
        "labels": Param(
            list,
            [],
            'row labels the spec gives, "ROW=LABEL" (an other_* row is else named by its variant)',
        ),
    },
    doc="One comparison table (PDMS, EPDMS and sub-metrics; mean over seeds, 95 % intervals) over eval reports.",
)


def row_of(input_name: str) -> tuple[str, str]:
    """(row, seed label) of an input name: `brainwam@1` -> ("brainwam", "1")."""
    row, _, tail = input_name.partition(MATRIX_SEP)
    return row, tail


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json, write_text
    from drive.report.summary import json_safe, read_report

    if not ctx.is_rank0:
        return {}
    reports = {name: read_report(a.path) for name, a in ctx.inputs.items()}
    where = {name: f"{a.stage}:v{a.version}" for name, a in ctx.inputs.items()}
    scenes = {name: read_scene_scores(Path(a.path), f"input {name} ({where[name]})") for name, a in ctx.inputs.items()}
    labels = row_labels(ctx.params["labels"], f"stage {ctx.stage}.params.labels")
    rows_of = {name: row_of(name) for name in ctx.inputs}
    comp = compare(reports, ctx.params["video_steps"], where, scenes, labels, rows_of)
    comp["inputs"] = {k: {"id": a.id, "stage": a.stage, "version": a.version} for k, a in ctx.inputs.items()}
    md = comparison_markdown(comp, ctx.params["title"])
    write_json(ctx.out_dir / "comparison.json", json_safe(comp))
    write_text(ctx.out_dir / "comparison.md", md)
    print(md, flush=True)
    summary = {}
    for r in comp["rows"]:
        key = r["input"] if r["kind"] == "row" else r["label"]
        iv = r["intervals"]["pdms"]
        summary.update({f"{key}/pdms": r["pdms"], f"{key}/pdms_lo": iv["lo"], f"{key}/pdms_hi": iv["hi"]})
    return json_safe(summary)
