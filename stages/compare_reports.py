"""Stage `compare_reports`: several eval reports -> one comparison table (the ablation table).

Each input is an eval_async report of one variant; the input's name gives its row
label (`vla_only` -> "VLA-only", ...). From each report the model's row at
`video_steps` is taken; the reference planners come from the first report. Reports
must have scored the same scenes (same metric-cache artifact and scene count),
otherwise the rows would not be comparable. The paper's PDMS for the row is shown
beside the measured one where the paper gives it.

Artifact: comparison.json, comparison.md.
"""

from __future__ import annotations

from pipeline.program import Input, Param, Program, StageContext

# Input name -> (row label, the paper's NAVSIM v1 PDMS for that row or None).
ROWS: dict[str, tuple[str, float | None]] = {
    "vla_only": ("VLA-only", 86.1),
    "wam_only": ("WAM-only", 88.1),
    "tri_mot": ("Tri-MoT", 87.8),
    "cab_only": ("CAB-only", 88.7),
    "cif_only": ("CIF-only", 88.5),
    "full_finetune": ("BrainWAM, stage 3 full fine-tuning", 88.8),
    "brainwam": ("BrainWAM (stage 3 frozen)", 89.5),
    "ego_both": ("BrainWAM, ego token in both experts", None),
    "other_1": ("", None),
    "other_2": ("", None),
    "other_3": ("", None),
    "other_4": ("", None),
}

PROGRAM = Program(
    name="compare_reports",
    show=("comparison.md",),
    output_kind="comparison",
    inputs={
        name: Input("report", f"eval report of the {label or 'extra'} row", optional=True)
        for name, (label, _) in ROWS.items()
    },
    params={
        "video_steps": Param(int, 2, "take each model's row at this many video steps"),
        "title": Param(str, "Ablations", "table title"),
    },
    doc="One comparison table (PDMS, EPDMS and sub-metrics) over several eval reports.",
)


def compare(reports: dict[str, dict], video_steps: int, where: dict[str, str]) -> dict:
    """Rows of the comparison: one per report (in ROWS order), then the first report's baselines."""
    from base.errors import UserError
    from drive.report.summary import find_row
    from drive.report.tables import VARIANT_NAMES

    if not reports:
        raise UserError(f"compare_reports: no report inputs given (name at least one of {', '.join(ROWS)})")
    names = [n for n in ROWS if n in reports]
    first = reports[names[0]]
    cache_id = first.get("inputs", {}).get("metric_cache", {}).get("id")
    rows = []
    for name in names:
        rep = reports[name]
        if rep["scenes"] != first["scenes"] or rep.get("inputs", {}).get("metric_cache", {}).get("id") != cache_id:
            raise UserError(
                f"compare_reports: input {name} ({where[name]}) scored other scenes than input "
                f"{names[0]} ({rep['scenes']} vs {first['scenes']} scenes, metric cache "
                f"{rep.get('inputs', {}).get('metric_cache', {}).get('id')} vs {cache_id})"
            )
        row = find_row(rep, "brainwam", video_steps)
        if row is None:
            have = sorted(r["video_steps"] for r in rep["rows"] if r["method"] == "brainwam")
            raise UserError(
                f"compare_reports: input {name} ({where[name]}) has no model row at "
                f"{video_steps} video steps (has {have})"
            )
        label, paper = ROWS[name]
        label = label or VARIANT_NAMES.get(rep.get("variant"), str(rep.get("variant")))
        rows.append(
            {
                "input": name,
                "label": label,
                "variant": rep.get("variant"),
                "video_steps": video_steps,
                "paper_pdms": paper,
                **{k: v for k, v in row.items() if k not in ("method", "video_steps")},
            }
        )
    for base in first["rows"]:
        if base["method"] != "brainwam":
            rows.append(
                {
                    "input": names[0],
                    "label": base["method"],
                    "variant": None,
                    "video_steps": None,
                    "paper_pdms": None,
                    **{k: v for k, v in base.items() if k not in ("method", "video_steps")},
                }
            )
    return {
        "format": "brainwam-comparison",
        "version": 1,
        "scenes": first["scenes"],
        "video_steps": video_steps,
        "metric_cache": cache_id,
        "rows": rows,
    }


def comparison_markdown(comp: dict, title: str) -> str:
    from drive.report.metrics import V1_TABLE, V2_TABLE
    from drive.report.tables import NAMES, markdown_table, pct

    header = [
        "Method",
        "Paper PDMS",
        "PDMS",
        "EPDMS",
        *(t for t, _ in V1_TABLE[:-1]),
        *(f"v2 {t}" for t, _ in V2_TABLE[:-1]),
    ]
    body = []
    for r in comp["rows"]:
        label = NAMES.get(r["label"], r["label"])
        paper = "–" if r["paper_pdms"] is None else f"{r['paper_pdms']:.1f}"
        body.append(
            [
                label,
                paper,
                pct(r["pdms"]),
                pct(r["epdms"]),
                *(pct(r[k]) for _, k in V1_TABLE[:-1]),
                *(pct(r[k]) for _, k in V2_TABLE[:-1]),
            ]
        )
    return (
        f"# {title}\n\n{comp['scenes']} scenes, models at {comp['video_steps']} video steps; "
        f"scores x 100.\n\n{markdown_table(header, body)}"
    )


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json, write_text
    from drive.report.summary import json_safe, read_report

    if not ctx.is_rank0:
        return {}
    reports = {name: read_report(a.path) for name, a in ctx.inputs.items()}
    where = {name: f"{a.stage}:v{a.version}" for name, a in ctx.inputs.items()}
    comp = compare(reports, ctx.params["video_steps"], where)
    comp["inputs"] = {k: {"id": a.id, "stage": a.stage, "version": a.version} for k, a in ctx.inputs.items()}
    md = comparison_markdown(comp, ctx.params["title"])
    write_json(ctx.out_dir / "comparison.json", json_safe(comp))
    write_text(ctx.out_dir / "comparison.md", md)
    print(md, flush=True)
    return json_safe(
        {f"{r['input']}/pdms" if r["variant"] is not None else f"{r['label']}/pdms": r["pdms"] for r in comp["rows"]}
    )
