"""Comparing eval reports: the rows of an ablation table over their seeds.

Each row is one or more eval_async reports (one per training seed) of the same scenes.
Per row: every score's mean over seeds, for PDMS and EPDMS a 95 % bootstrap interval over
scenes and seeds (`stats.bootstrap` on the per-scene scores of each report's
scenes.json), each seed's value, and the paired difference to constant velocity (each
seed's plans against the constant-velocity plans of the same report, scene by scene).
The reference planners come from the first report.  The `compare_reports` stage reads
the reports and writes what `compare` and `comparison_markdown` return.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Row:
    label: str  # "" for the other_* rows: the report's variant name
    paper_pdms: float | None  # the paper's NAVSIM v1 PDMS for the row
    method: str = "brainwam"  # the report row it takes (a trained baseline's for ego_mlp)


# Input name -> row, in table order.
ROWS: dict[str, Row] = {
    "vla_only": Row("VLA-only", 86.1),
    "wam_only": Row("WAM-only", 88.1),
    "tri_mot": Row("Tri-MoT", 87.8),
    "cab_only": Row("CAB-only", 88.7),
    "cif_only": Row("CIF-only", 88.5),
    "full_finetune": Row("BrainWAM, stage 3 full fine-tuning", 88.8),
    "brainwam": Row("BrainWAM (stage 3 frozen)", 89.5),
    "ego_both": Row("BrainWAM, ego token in both experts", None),
    "ego_mlp": Row("Ego-status MLP", None, "ego_status_mlp"),
    "other_1": Row("", None),
    "other_2": Row("", None),
    "other_3": Row("", None),
    "other_4": Row("", None),
}
REFERENCE = "constant_velocity"  # the paired differences are against this planner
HEADLINE = ("pdms", "epdms")  # the scores with intervals, per-seed values and differences


def _tail_order(tail: str) -> tuple:
    return (0, int(tail), "") if re.fullmatch(r"-?\d+", tail) else (1, 0, tail)


def read_scene_scores(path: Path, where: str) -> dict[tuple[str, int | None], dict[str, dict[str, float]]]:
    """A report's scenes.json as (method, video_steps) -> token -> scores (NaN for null).

    Only what comparing needs is required of a record: a string token and method, an
    integer or null video_steps, and numbers or null for the headline scores; other
    columns may come and go between report versions (a missing score reads as NaN)."""
    from base.errors import UserError
    from drive.report.jsonfile import read_json
    from drive.report.metrics import SCORE_KEYS

    file = path / "scenes.json"
    data = read_json(file, f"compare_reports: {where}: {file}", "missing (the intervals need per-scene scores)")
    records = data.get("records") if isinstance(data, dict) else None
    if not isinstance(records, list):
        raise UserError(f"compare_reports: {where}: {file}: key 'records' missing or not a list")
    out: dict[tuple[str, int | None], dict[str, dict[str, float]]] = {}
    for i, rec in enumerate(records):
        at = f"compare_reports: {where}: {file}: records[{i}]"
        if not isinstance(rec, dict) or not isinstance(rec.get("token"), str) or not isinstance(rec.get("method"), str):
            raise UserError(f"{at}: expected a record with a string 'token' and 'method'")
        k = rec.get("video_steps")
        if k is not None and (isinstance(k, bool) or not isinstance(k, int)):
            raise UserError(f"{at}.video_steps: expected an integer or null, got {k!r}")
        scores = {}
        for key in SCORE_KEYS:
            value = rec.get(key)
            if key in HEADLINE and key not in rec:
                raise UserError(f"{at}: missing key {key!r}")
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise UserError(f"{at}.{key}: expected a number or null, got {value!r}")
            scores[key] = float("nan") if value is None else float(value)
        by_token = out.setdefault((rec["method"], k), {})
        if rec["token"] in by_token:
            raise UserError(f"{at}: a second record of scene {rec['token']} for {rec['method']} at {k}")
        by_token[rec["token"]] = scores
    return out


def _tokens(scenes: dict) -> list[str]:
    seen: dict[str, None] = {}
    for by_token in scenes.values():
        seen.update(dict.fromkeys(by_token))
    return sorted(seen)


def _matrix(per_seed: list[dict[str, dict[str, float]]], tokens: list[str], key: str):
    """[seeds, scenes] of one score; NaN where a seed's method has no plan for a scene."""
    import numpy as np

    nan = float("nan")
    return np.array([[s.get(t, {}).get(key, nan) for t in tokens] for s in per_seed], dtype=np.float64)


def _mean(values) -> float:
    kept = [float(v) for v in values if not math.isnan(float(v))]
    return sum(kept) / len(kept) if kept else float("nan")


def _row_stats(model: list[dict], reference: list[dict] | None, tokens: list[str]) -> dict:
    """Means, per-seed values, intervals and the paired difference of one row over its seeds."""
    from drive.report.metrics import SCORE_KEYS
    from drive.report.stats import bootstrap, paired_difference

    out: dict = {"per_seed": {}, "intervals": {}, "vs_constant_velocity": None}
    for key in SCORE_KEYS:
        m = _matrix(model, tokens, key)
        seed_means = [_mean(row) for row in m]
        # A seed with no score for a key (EC nowhere) leaves that key's mean undefined.
        out[key] = float("nan") if any(math.isnan(v) for v in seed_means) else sum(seed_means) / len(seed_means)
        if key in HEADLINE:
            out["per_seed"][key] = seed_means
            out["intervals"][key] = bootstrap(m).to_json()
    if reference is not None:
        out["vs_constant_velocity"] = {
            key: paired_difference(_matrix(model, tokens, key), _matrix(reference, tokens, key)).to_json()
            for key in HEADLINE
        }
    return out


def row_labels(items: list, where: str) -> dict[str, str]:
    """The `labels` param ("ROW=LABEL" strings) as row -> label; a one-line error naming
    the bad item."""
    from base.errors import UserError

    out = {}
    for item in items:
        row, sep, label = item.partition("=") if isinstance(item, str) else ("", "", "")
        if not sep or row.strip() not in ROWS or not label.strip():
            raise UserError(f'{where}: {item!r} is not "ROW=LABEL" with ROW one of {", ".join(ROWS)}')
        out[row.strip()] = label.strip()
    return out


def compare(
    reports: dict[str, dict],
    video_steps: int,
    where: dict[str, str],
    scenes: dict[str, dict] | None = None,
    row_names: dict[str, str] | None = None,
    rows_of: dict[str, tuple[str, str]] | None = None,
) -> dict:
    """Rows of the comparison: one per row of inputs (in ROWS order, each over its seeds),
    then the first report's reference planners.  `scenes[input]` is the input's
    `read_scene_scores`; `where[input]` names its artifact in errors; `row_names[row]`
    overrides a row's label; `rows_of[input]` is its (row, seed label) (default: the
    input's name is its row, of one seed)."""
    from base.errors import UserError
    from drive.report.summary import find_row
    from drive.report.tables import VARIANT_NAMES

    if not reports:
        raise UserError(f"compare_reports: no report inputs given (name at least one of {', '.join(ROWS)})")
    if scenes is None:
        raise UserError("compare_reports: the per-scene scores of the reports are needed (scenes.json)")
    rows_of = rows_of or {name: (name, "") for name in reports}
    families: dict[str, list[str]] = {}
    for name in reports:
        row, _ = rows_of[name]
        if row not in ROWS:
            raise UserError(f"compare_reports: input {name}: no row {row!r} (rows: {', '.join(ROWS)})")
        families.setdefault(row, []).append(name)
    order = [r for r in ROWS if r in families]
    for r in order:
        families[r].sort(key=lambda n: _tail_order(rows_of[n][1]))
    first_name = families[order[0]][0]
    first = reports[first_name]
    cache_id = first.get("inputs", {}).get("metric_cache", {}).get("id")
    tokens = _tokens(scenes[first_name])
    rows = []
    for row_name in order:
        spec = ROWS[row_name]
        k = video_steps if spec.method == "brainwam" else None
        model, refs, labels = [], [], []
        for name in families[row_name]:
            rep = reports[name]
            other_cache = rep.get("inputs", {}).get("metric_cache", {}).get("id")
            if rep["scenes"] != first["scenes"] or other_cache != cache_id or _tokens(scenes[name]) != tokens:
                raise UserError(
                    f"compare_reports: input {name} ({where[name]}) scored other scenes than input "
                    f"{first_name} ({rep['scenes']} vs {first['scenes']} scenes, metric cache "
                    f"{other_cache} vs {cache_id})"
                )
            summary_row = find_row(rep, spec.method, k)
            per_scene = scenes[name].get((spec.method, k))
            if summary_row is None or per_scene is None:
                if k is None:
                    raise UserError(
                        f"compare_reports: input {name} ({where[name]}) has no {spec.method} row "
                        f"(was it evaluated with that baseline?)"
                    )
                have = sorted(r["video_steps"] for r in rep["rows"] if r["method"] == spec.method)
                raise UserError(
                    f"compare_reports: input {name} ({where[name]}) has no model row at "
                    f"{video_steps} video steps (has {have})"
                )
            for key in HEADLINE:  # scenes.json and report.json must tell the same story
                mean = _mean(s[key] for s in per_scene.values())
                if not (math.isnan(mean) and math.isnan(summary_row[key])) and not abs(mean - summary_row[key]) < 1e-9:
                    raise UserError(
                        f"compare_reports: input {name} ({where[name]}): scenes.json gives {spec.method} {key} "
                        f"{mean!r}, report.json {summary_row[key]!r}"
                    )
            model.append(per_scene)
            refs.append(scenes[name].get((REFERENCE, None)))
            labels.append(rows_of[name][1])
        reference = None if any(r is None for r in refs) else refs
        variant = reports[families[row_name][0]].get("variant") if spec.method == "brainwam" else None
        label = (row_names or {}).get(row_name) or spec.label or VARIANT_NAMES.get(variant, str(variant))
        rows.append(
            {
                "kind": "row",
                "input": row_name,
                "inputs": families[row_name],
                "label": label,
                "variant": variant,
                "video_steps": k,
                "paper_pdms": spec.paper_pdms,
                "seeds": labels,
                "report_seeds": [reports[n].get("seed") for n in families[row_name]],
                **_row_stats(model, reference, tokens),
            }
        )
    taken = {"brainwam", *(ROWS[r].method for r in order)}
    for base in first["rows"]:
        method = base["method"]
        if method in taken:
            continue
        per_scene = scenes[first_name].get((method, base.get("video_steps")))
        if per_scene is None:
            raise UserError(f"compare_reports: input {first_name} ({where[first_name]}): no per-scene {method} scores")
        reference = scenes[first_name].get((REFERENCE, None))
        rows.append(
            {
                "kind": "planner",
                "input": first_name,
                "inputs": [first_name],
                "label": method,
                "variant": None,
                "video_steps": None,
                "paper_pdms": None,
                "seeds": [rows_of[first_name][1]],
                "report_seeds": [first.get("seed")],
                **_row_stats([per_scene], None if method == REFERENCE or reference is None else [reference], tokens),
            }
        )
    return {
        "format": "brainwam-comparison",
        "version": 2,
        "scenes": first["scenes"],
        "video_steps": video_steps,
        "metric_cache": cache_id,
        "rows": rows,
    }


def _seed_values(r: dict, key: str) -> str:
    from drive.report.tables import pct

    return ", ".join(f"{s}: {pct(v)}" if s else pct(v) for s, v in zip(r["seeds"], r["per_seed"][key]))


def comparison_markdown(comp: dict, title: str) -> str:
    from drive.report.metrics import V1_TABLE, V2_TABLE
    from drive.report.stats import fmt_interval
    from drive.report.tables import NAMES, markdown_table, pct

    header = [
        "Method",
        "Paper PDMS",
        "PDMS",
        "EPDMS",
        *(t for t, _ in V1_TABLE[:-1]),
        *(f"v2 {t}" for t, _ in V2_TABLE[:-1]),
    ]
    body, seeds_body = [], []
    for r in comp["rows"]:
        label = NAMES.get(r["label"], r["label"])
        paper = "–" if r["paper_pdms"] is None else f"{r['paper_pdms']:.1f}"
        body.append(
            [
                label,
                paper,
                fmt_interval(r["intervals"]["pdms"]),
                fmt_interval(r["intervals"]["epdms"]),
                *(pct(r[k]) for _, k in V1_TABLE[:-1]),
                *(pct(r[k]) for _, k in V2_TABLE[:-1]),
            ]
        )
        diff = r["vs_constant_velocity"] or {}
        seeds_body.append(
            [
                label,
                str(len(r["seeds"])),
                _seed_values(r, "pdms"),
                _seed_values(r, "epdms"),
                fmt_interval(diff.get("pdms")),
                fmt_interval(diff.get("epdms")),
            ]
        )
    seeds_header = ["Method", "Seeds", "PDMS per seed", "EPDMS per seed", "ΔPDMS vs CV", "ΔEPDMS vs CV"]
    return (
        f"# {title}\n\n{comp['scenes']} scenes, models at {comp['video_steps']} video steps; scores x 100. "
        f"PDMS and EPDMS: mean over seeds [95 % bootstrap interval over scenes and seeds]; "
        f"the other scores: mean over seeds.\n\n{markdown_table(header, body)}\n"
        f"## Seeds, and the paired difference to constant velocity (CV)\n\n"
        f"Each seed's mean over the scenes; Δ: the row minus constant velocity on the same scenes "
        f"[95 % paired bootstrap interval].\n\n{markdown_table(seeds_header, seeds_body)}"
    )
