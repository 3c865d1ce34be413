"""Markdown tables in the paper's layout (scores x 100, one decimal).

NAVSIM v1: Method | Video steps | NC DAC TTC C EP | PDMS
NAVSIM v2: Method | Video steps | NC DAC DDC TLC EP TTC LK HC EC | EPDMS
"""

from __future__ import annotations

import math

from drive.report.metrics import V1_TABLE, V2_TABLE

NAMES = {
    "brainwam": "BrainWAM",
    "constant_velocity": "Constant velocity",
    "human": "Human (expert)",
    "pdm_closed": "PDM-Closed",
}
VARIANT_NAMES = {
    "brainwam": "BrainWAM",
    "wam-only": "WAM-only",
    "vla-only": "VLA-only",
    "tri-mot": "Tri-MoT",
    "cab-only": "CAB-only",
    "cif-only": "CIF-only",
}


def pct(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{100.0 * float(value):.1f}"


def method_name(row: dict, variant: str | None = None) -> str:
    if row["method"] == "brainwam" and variant:
        return VARIANT_NAMES.get(variant, variant)
    return NAMES.get(row["method"], row["method"])


def markdown_table(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"


def score_table(rows: list[dict], layout, variant: str | None = None) -> str:
    header = ["Method", "Video steps", *(title for title, _ in layout)]
    body = []
    for row in rows:
        k = row.get("video_steps")
        body.append(
            [method_name(row, variant), "–" if k is None else str(k), *(pct(row.get(key)) for _, key in layout)]
        )
    return markdown_table(header, body)


def paper_tables(report: dict) -> str:
    """Both tables of one eval report as a markdown document."""
    variant = report.get("variant")
    n = report["scenes"]
    return (
        f"# Evaluation: {n} scenes, {report.get('action_steps', '?')} action steps\n\n"
        f"## NAVSIM v1 (PDMS)\n\n{score_table(report['rows'], V1_TABLE, variant)}\n"
        f"## NAVSIM v2 (EPDMS)\n\n{score_table(report['rows'], V2_TABLE, variant)}"
    )
