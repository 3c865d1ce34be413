"""Markdown tables in the paper's layout (scores x 100, one decimal), with intervals.

NAVSIM v1: Method | Video steps | NC DAC TTC C EP | PDMS [95 % CI] | Δ vs CV | Δ vs ego-MLP
NAVSIM v2: Method | Video steps | NC DAC DDC TLC EP TTC LK HC EC | EPDMS [95 % CI] | Δ ...

Each table is printed for all scenes and for the scenes NAVSIM's filter keeps, with the
scene count in its heading; then PDMS per event subset and the camera-event rows, and the
acceptance-order differences with whole logs resampled, per log.  A Δ column appears for
each reference row the report has (drive.report.summary.REFERENCES).
"""

from __future__ import annotations

import math

from drive.report.filter import CAMERA_EVENTS
from drive.report.markdown import markdown_table
from drive.report.metrics import V1_TABLE, V2_TABLE
from drive.report.stats import DRAWS, LEVEL, fmt_interval
from drive.report.summary import REFERENCES

NAMES = {
    "brainwam": "BrainWAM",
    "constant_velocity": "Constant velocity",
    "ego_status_mlp": "Ego-status MLP",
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
SHORT = {"constant_velocity": "CV", "ego_status_mlp": "ego-MLP"}


def pct(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{100.0 * float(value):.1f}"


def method_name(row: dict, variant: str | None = None) -> str:
    if row["method"] == "brainwam" and variant:
        return VARIANT_NAMES.get(variant, variant)
    return NAMES.get(row["method"], row["method"])


def score_cell(row: dict, key: str) -> str:
    """'91.2 [89.0, 93.1]': the row's mean with its interval (the mean alone without one)."""
    iv = row.get("intervals", {}).get(key)
    if iv is None or pct(row.get(key)) == "–":
        return pct(row.get(key))
    return fmt_interval({**iv, "mean": row[key]})


def references(rows: list[dict]) -> list[str]:
    """Reference rows (in REFERENCES order) that some row is compared with."""
    seen = {ref for row in rows for ref in row.get("differences", {})}
    return [ref for ref in REFERENCES if ref in seen]


def score_table(rows: list[dict], layout, variant: str | None = None) -> str:
    """The paper's columns; the headline (last) column with its interval, then one Δ column
    per reference row."""
    refs = references(rows)
    *subs, (headline, key) = layout
    header = [
        "Method",
        "Video steps",
        *(title for title, _ in subs),
        headline,
        *(f"Δ vs {SHORT.get(r, r)}" for r in refs),
    ]
    body = []
    for row in rows:
        k = row.get("video_steps")
        diffs = row.get("differences", {})
        body.append(
            [
                method_name(row, variant),
                "–" if k is None else str(k),
                *(pct(row.get(sub)) for _, sub in subs),
                score_cell(row, key),
                *(fmt_interval(diffs.get(r, {}).get(key), signed=True) for r in refs),
            ]
        )
    return markdown_table(header, body)


def _pair(rows: list[dict], variant: str | None, scenes: str, level: str = "##") -> str:
    return (
        f"{level} NAVSIM v1 (PDMS), {scenes}\n\n{score_table(rows, V1_TABLE, variant)}\n"
        f"{level} NAVSIM v2 (EPDMS), {scenes}\n\n{score_table(rows, V2_TABLE, variant)}"
    )


def filter_line(counts: dict, threshold: float) -> str:
    return (
        f"NAVSIM filter (threshold {threshold:g}): {counts['kept']} of {counts['total']} scenes kept; "
        f"dropped {counts['dropped_trivial']} trivial (constant velocity PDMS > {threshold:g}), "
        f"{counts['dropped_unsolvable']} unsolvable (human PDMS < {threshold:g})"
        + (f", {counts['dropped_unscored']} unscored" if counts["dropped_unscored"] else "")
        + "."
    )


def event_table(events: dict, variant: str | None) -> str:
    names = events["names"]
    header = ["Method", "Video steps", *(f"{e} ({events['scenes'][e]})" for e in names)]
    body = []
    for row in events["rows"]:
        k = row.get("video_steps")
        cells = []
        for e in names:
            cell = row["by_event"][e]
            cells.append(fmt_interval(cell["pdms"]) if cell["scenes"] else "–")
        body.append([method_name(row, variant), "–" if k is None else str(k), *cells])
    return markdown_table(header, body)


def camera_table(rows: list[dict], variant: str | None) -> str:
    refs = references(rows)
    header = [
        "Method",
        "Video steps",
        "PDMS",
        "EPDMS",
        *(f"Δ PDMS vs {SHORT.get(r, r)}" for r in refs),
        *(f"Δ EPDMS vs {SHORT.get(r, r)}" for r in refs),
    ]
    body = []
    for row in rows:
        k = row.get("video_steps")
        diffs = row.get("differences", {})
        body.append(
            [
                method_name(row, variant),
                "–" if k is None else str(k),
                score_cell(row, "pdms"),
                score_cell(row, "epdms"),
                *(fmt_interval(diffs.get(r, {}).get("pdms"), signed=True) for r in refs),
                *(fmt_interval(diffs.get(r, {}).get("epdms"), signed=True) for r in refs),
            ]
        )
    return markdown_table(header, body)


def ec_table(ec: dict, variant: str | None) -> str:
    """Per method: EC's failures over the scenes it scores, and the bounds they cross."""
    signals = list(ec["bounds"])
    header = [
        "Method",
        "Video steps",
        "EC scored",
        "EC failed",
        *(f"over {s.replace('_', ' ')} ({ec['bounds'][s]:g})" for s in signals),
        "failed where the human passes",
    ]
    body = []
    for row in ec["rows"]:
        k = row.get("video_steps")
        body.append(
            [
                method_name(row, variant),
                "–" if k is None else str(k),
                str(row["scored"]),
                str(row["failed"]),
                *(str(row["over_bound"][s]) for s in signals),
                str(row["failed_where_human_passes"]) if "failed_where_human_passes" in row else "–",
            ]
        )
    return markdown_table(header, body)


def _signed_pct(value: float | None) -> str:
    return "–" if value is None else f"{100.0 * float(value):+.1f}"


def _difference_name(row: dict, variant: str | None) -> str:
    k = row.get("video_steps")
    steps = "" if k is None else f" ({k} video steps)"
    return f"{method_name(row, variant)}{steps} − {NAMES.get(row['reference'], row['reference'])}"


def by_log_tables(by_log: dict, variant: str | None, scenes: int, kept: int) -> str:
    """The differences with logs resampled, then per log those of the first BrainWAM row."""
    logs = by_log["logs"]
    rows = by_log["rows"]
    text = (
        f"## By log: the differences with whole logs resampled ({len(logs)} logs)\n\n"
        "The scenes of one log share its layout, traffic and event, so they are not independent: the "
        "intervals above resample scenes, these resample whole logs, the interval for another set of "
        "logs like these.\n\n"
        + markdown_table(
            ["Difference", f"Δ PDMS, all {scenes}", f"Δ EPDMS, all {scenes}", f"Δ PDMS, {kept} kept"],
            [
                [
                    _difference_name(r, variant),
                    fmt_interval(r["all"]["pdms"], signed=True),
                    fmt_interval(r["all"]["epdms"], signed=True),
                    fmt_interval(r["kept"]["pdms"], signed=True),
                ]
                for r in rows
            ],
        )
    )
    first = [r for r in rows if r["method"] == "brainwam"]
    first = [r for r in first if r["video_steps"] == first[0]["video_steps"]] if first else rows[:1]
    if not first:
        return text
    header = ["Log", "Stratum", "Scenes", "Kept"]
    for r in first:
        ref = SHORT.get(r["reference"], r["reference"])
        header += [f"Δ PDMS vs {ref}, all", f"Δ PDMS vs {ref}, kept"]
    body = []
    for log in logs:
        cells = [log["log"], log["stratum"] or "–", str(log["scenes"]), str(log["kept"])]
        for r in first:
            own = r["per_log"][log["log"]]
            cells += [_signed_pct(own["all"]["pdms"]), _signed_pct(own["kept"]["pdms"])]
        body.append(cells)
    label = method_name(first[0], variant)
    k = first[0].get("video_steps")
    return (
        text + f"\nPer log, {label}{'' if k is None else f' ({k} video steps)'}: its mean PDMS difference "
        "over the log's scenes, and over those the filter kept.\n\n" + markdown_table(header, body)
    )


def paper_tables(report: dict) -> str:
    """Every table of one eval report as a markdown document (version 1 reports: the two
    tables over all scenes, without intervals)."""
    variant = report.get("variant")
    n = report["scenes"]
    head = f"# Evaluation: {n} scenes, {report.get('action_steps', '?')} action steps\n\n"
    if "filtered" not in report:
        return head + _pair(report["rows"], variant, f"{n} scenes")
    filtered = report["filtered"]
    counts = filtered["counts"]
    parts = [
        head + f"Scores x 100. Brackets: {100 * LEVEL:g} % percentile bootstrap interval over scenes ({DRAWS} draws). "
        "Δ: the row minus the named row, paired over the scenes both scored.\n\n"
        + _pair(report["rows"], variant, f"all {n} scenes"),
        f"## NAVSIM filter\n\n{filter_line(counts, filtered['threshold'])}\n\n"
        + _pair(filtered["rows"], variant, f"{counts['kept']} of {n} scenes kept by the NAVSIM filter", "###"),
    ]
    events = report["events"]
    if not events["tagged"]:
        parts.append("## Events\n\nThe metric cache records no events per scene (built before event tagging).\n")
    elif not any(events["scenes"].values()):
        parts.append("## Events\n\nNo evaluated scene's future overlaps an event window of its log.\n")
    else:
        camera = report["camera_events"]
        parts.append(
            "## Events: PDMS per event subset (its scene count beside each event)\n\n" + event_table(events, variant)
        )
        parts.append(
            f"## Camera events ({' ∪ '.join(CAMERA_EVENTS)}; {camera['scenes']} scenes)\n\n"
            + camera_table(camera["rows"], variant)
        )
    if report.get("ec", {}).get("rows"):
        parts.append(
            "## EC: which bounds the failures cross\n\nEC compares each plan with the same method's plan 0.5 s "
            "earlier: the RMS difference of acceleration, jerk, yaw rate and yaw acceleration, each against its "
            "bound. A failure may cross several bounds.\n\n" + ec_table(report["ec"], variant)
        )
    if report.get("by_log", {}).get("rows"):
        parts.append(by_log_tables(report["by_log"], variant, n, counts["kept"]))
    return "\n".join(parts)
