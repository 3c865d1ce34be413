"""Comparing eval reports: the rows of an ablation table over their seeds.

Each row is one or more eval_async reports (one per training seed) of the same scenes.
Per row: every score's mean over seeds, for PDMS and EPDMS a 95 % bootstrap interval over
scenes and seeds (`stats.bootstrap` on the per-scene scores of each report's
scenes.json), each seed's value, and the paired differences to constant velocity (each
seed's plans against the constant-velocity plans of the same report, scene by scene) and
to the ego-status MLP row when the table has one (seed s of a row against seed s of the
MLP; a one-seed side against every seed of the other).  The same rows are computed again
over two subsets of the scenes, as the eval report has them: the scenes NAVSIM's filter
keeps and the camera-event scenes (`drive.report.filter`), read from the per-scene flags of
scenes.json.  Where the records name each scene's log, every paired difference is given a
second time with whole logs resampled instead of scenes (`stats.log_bootstrap`): the
scenes of one log are far from independent.  The reference planners come from the first
report.  The `compare_reports`
stage reads the reports and writes what `compare` and `comparison_markdown` return.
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
MLP_ROW = "ego_mlp"  # and against this row, where the table has it
HEADLINE = ("pdms", "epdms")  # the scores with intervals, per-seed values and differences
DIFFERENCES = (f"vs_{REFERENCE}", f"vs_{MLP_ROW}")
BY_LOG = "_by_log"  # the key suffix of a difference with logs resampled
SUBSET_KEYS = ("per_seed", "intervals", *DIFFERENCES, *(d + BY_LOG for d in DIFFERENCES))  # a subset row's keys


def _is_mlp(row: dict) -> bool:
    return row["kind"] == "row" and row["input"] == MLP_ROW


@dataclass(frozen=True)
class ReportScenes:
    """A report's scenes.json: per-scene scores by (method, video_steps), the scenes of
    each subset (None where the report's records do not carry its flag), and each scene's
    log (None where the records do not name it)."""

    scores: dict[tuple[str, int | None], dict[str, dict[str, float]]]
    subsets: dict[str, frozenset[str] | None]
    logs: dict[str, str] | None = None


def _tail_order(tail: str) -> tuple:
    return (0, int(tail), "") if re.fullmatch(r"-?\d+", tail) else (1, 0, tail)


def read_scene_scores(path: Path, where: str) -> ReportScenes:
    """A report's scenes.json: (method, video_steps) -> token -> scores (NaN for null),
    and the tokens of each subset.

    Only what comparing needs is required of a record: a string token and method, an
    integer or null video_steps, and numbers or null for the headline scores; other
    columns may come and go between report versions (a missing score reads as NaN).  A
    record's `navsim_filter` (bool) and `events` (list of names) put its scene in the
    subsets; a report whose records lack one has no such subset.  A record's `log` (a
    string) names its scene's log."""
    from base.errors import UserError
    from drive.report.filter import CAMERA_EVENTS
    from drive.report.jsonfile import read_json
    from drive.report.metrics import SCORE_KEYS

    file = path / "scenes.json"
    data = read_json(file, f"compare_reports: {where}: {file}", "missing (the intervals need per-scene scores)")
    records = data.get("records") if isinstance(data, dict) else None
    if not isinstance(records, list):
        raise UserError(f"compare_reports: {where}: {file}: key 'records' missing or not a list")
    out: dict[tuple[str, int | None], dict[str, dict[str, float]]] = {}
    kept: dict[str, bool] | None = {}
    camera: dict[str, bool] | None = {}
    logs: dict[str, str] | None = {}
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
        flag, events = rec.get("navsim_filter"), rec.get("events")
        if flag is not None and not isinstance(flag, bool):
            raise UserError(f"{at}.navsim_filter: expected true, false or null, got {flag!r}")
        if events is not None and not (isinstance(events, list) and all(isinstance(e, str) for e in events)):
            raise UserError(f"{at}.events: expected a list of event names, got {events!r}")
        if kept is not None:
            kept = None if flag is None else _same_flag(kept, rec["token"], flag, f"{at}.navsim_filter")
        if camera is not None:
            on = None if events is None else bool(set(events) & set(CAMERA_EVENTS))
            camera = None if on is None else _same_flag(camera, rec["token"], on, f"{at}.events")
        log = rec.get("log")
        if log is not None and not isinstance(log, str):
            raise UserError(f"{at}.log: expected a log name, got {log!r}")
        if logs is not None:
            logs = None if log is None else _same_flag(logs, rec["token"], log, f"{at}.log")
    return ReportScenes(
        out,
        {
            "filtered": None if kept is None else frozenset(t for t, v in kept.items() if v),
            "camera_events": None if camera is None else frozenset(t for t, v in camera.items() if v),
        },
        logs,
    )


def _same_flag(flags: dict, token: str, value, where: str) -> dict:
    """`flags` with the scene's flag (or log); every method's record of a scene must agree."""
    from base.errors import UserError

    if flags.setdefault(token, value) != value:
        raise UserError(f"{where}: scene {token} is {value} here and {flags[token]} in another method's record")
    return flags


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


def _row_stats(
    model: list[dict], references: dict[str, list[dict] | None], tokens: list[str], logs: dict[str, str] | None
) -> dict:
    """Means, per-seed values, intervals and the paired differences (`vs_<reference>`, None
    where the table has no such reference for the row) of one row over its seeds; with
    `logs`, each difference again with logs resampled (`vs_<reference>_by_log`)."""
    from drive.report.metrics import SCORE_KEYS
    from drive.report.stats import bootstrap, paired_difference

    out: dict = {"per_seed": {}, "intervals": {}}
    for key in SCORE_KEYS:
        m = _matrix(model, tokens, key)
        seed_means = [_mean(row) for row in m]
        # A seed with no score for a key (EC nowhere) leaves that key's mean undefined.
        out[key] = float("nan") if any(math.isnan(v) for v in seed_means) else sum(seed_means) / len(seed_means)
        if key in HEADLINE:
            out["per_seed"][key] = seed_means
            out["intervals"][key] = bootstrap(m).to_json()
    # Scenes resampled, and with logs, whole logs resampled too.
    ways = {"": None} if logs is None else {"": None, BY_LOG: [logs[t] for t in tokens]}
    for name, reference in references.items():
        pairs = (
            None
            if reference is None
            else {key: (_matrix(model, tokens, key), _matrix(reference, tokens, key)) for key in HEADLINE}
        )
        for suffix, by in ways.items():
            out[f"vs_{name}{suffix}"] = (
                None
                if pairs is None
                else {key: paired_difference(a, b, logs=by).to_json() for key, (a, b) in pairs.items()}
            )
    return out


def _paired_seeds(seeds: list[str], mlp_seeds: list[str], mlp: list[dict]) -> list[dict] | None:
    """The MLP row's seeds to pair with a row of `seeds`: seed s with seed s, or a one-seed
    side with every seed of the other; None where the seeds cannot be paired."""
    if len(mlp) == 1 or len(seeds) == 1 or seeds == mlp_seeds:
        return mlp
    return None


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
    scenes: dict[str, ReportScenes] | None = None,
    row_names: dict[str, str] | None = None,
    rows_of: dict[str, tuple[str, str]] | None = None,
) -> dict:
    """Rows of the comparison: one per row of inputs (in ROWS order, each over its seeds),
    then the first report's reference planners; and the same rows over each subset of
    the scenes.  `scenes[input]` is the input's `read_scene_scores`; `where[input]` names
    its artifact in errors; `row_names[row]` overrides a row's label; `rows_of[input]` is
    its (row, seed label) (default: the input's name is its row, of one seed)."""
    from base.errors import UserError
    from drive.report.filter import CAMERA_EVENTS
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
    tokens = _tokens(scenes[first_name].scores)
    entries = []  # (row record without stats, per-seed scores, per-seed CV scores or None)
    for row_name in order:
        spec = ROWS[row_name]
        k = video_steps if spec.method == "brainwam" else None
        model, refs, labels = [], [], []
        for name in families[row_name]:
            rep, got = reports[name], scenes[name]
            other_cache = rep.get("inputs", {}).get("metric_cache", {}).get("id")
            if rep["scenes"] != first["scenes"] or other_cache != cache_id or _tokens(got.scores) != tokens:
                raise UserError(
                    f"compare_reports: input {name} ({where[name]}) scored other scenes than input "
                    f"{first_name} ({rep['scenes']} vs {first['scenes']} scenes, metric cache "
                    f"{other_cache} vs {cache_id})"
                )
            if got.logs != scenes[first_name].logs:
                raise UserError(
                    f"compare_reports: input {name} ({where[name]}) names other logs for its scenes than "
                    f"input {first_name}"
                )
            for subset, held in got.subsets.items():
                theirs = scenes[first_name].subsets[subset]
                if held is not None and theirs is not None and held != theirs:
                    raise UserError(
                        f"compare_reports: input {name} ({where[name]}) puts other scenes in its {subset} "
                        f"subset than input {first_name} ({len(held)} vs {len(theirs)} scenes)"
                    )
            summary_row = find_row(rep, spec.method, k)
            per_scene = got.scores.get((spec.method, k))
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
            refs.append(got.scores.get((REFERENCE, None)))
            labels.append(rows_of[name][1])
        variant = reports[families[row_name][0]].get("variant") if spec.method == "brainwam" else None
        label = (row_names or {}).get(row_name) or spec.label or VARIANT_NAMES.get(variant, str(variant))
        meta = {
            "kind": "row",
            "input": row_name,
            "inputs": families[row_name],
            "label": label,
            "variant": variant,
            "video_steps": k,
            "paper_pdms": spec.paper_pdms,
            "seeds": labels,
            "report_seeds": [reports[n].get("seed") for n in families[row_name]],
        }
        entries.append((meta, model, None if any(r is None for r in refs) else refs))
    taken = {"brainwam", *(ROWS[r].method for r in order)}
    first_scores = scenes[first_name].scores
    for base in first["rows"]:
        method = base["method"]
        if method in taken:
            continue
        per_scene = first_scores.get((method, base.get("video_steps")))
        if per_scene is None:
            raise UserError(f"compare_reports: input {first_name} ({where[first_name]}): no per-scene {method} scores")
        reference = first_scores.get((REFERENCE, None))
        meta = {
            "kind": "planner",
            "input": first_name,
            "inputs": [first_name],
            "label": method,
            "variant": None,
            "video_steps": None,
            "paper_pdms": None,
            "seeds": [rows_of[first_name][1]],
            "report_seeds": [first.get("seed")],
        }
        entries.append((meta, [per_scene], None if method == REFERENCE or reference is None else [reference]))
    mlp = next(((m["seeds"], model) for m, model, _ in entries if _is_mlp(m)), None)

    def stats(meta: dict, model: list[dict], cv: list[dict] | None, over: list[str]) -> dict:
        vs_mlp = None if mlp is None or _is_mlp(meta) else _paired_seeds(meta["seeds"], *mlp)
        return _row_stats(model, {REFERENCE: cv, MLP_ROW: vs_mlp}, over, scenes[first_name].logs)

    what = {  # the eval report's subsets of the scenes (ReportScenes.subsets)
        "filtered": "kept by the NAVSIM filter",
        "camera_events": f"with a camera event ({' ∪ '.join(CAMERA_EVENTS)})",
    }
    subsets = {}
    for subset, description in what.items():
        held = scenes[first_name].subsets[subset]
        over = None if held is None else sorted(held)
        subsets[subset] = {
            "what": description,
            "scenes": None if over is None else len(over),
            "rows": []
            if over is None
            else [
                {"kind": meta["kind"], "input": meta["input"], "label": meta["label"], "seeds": meta["seeds"]}
                | {k: v for k, v in stats(meta, model, cv, over).items() if k in SUBSET_KEYS}
                for meta, model, cv in entries
            ],
        }
    return {
        "format": "brainwam-comparison",
        "version": 4,
        "scenes": first["scenes"],
        "logs": None if scenes[first_name].logs is None else len(set(scenes[first_name].logs.values())),
        "video_steps": video_steps,
        "metric_cache": cache_id,
        "rows": [meta | stats(meta, model, cv, tokens) for meta, model, cv in entries],
        "subsets": subsets,
    }


def _seed_values(r: dict, key: str) -> str:
    from drive.report.tables import pct

    return ", ".join(f"{s}: {pct(v)}" if s else pct(v) for s, v in zip(r["seeds"], r["per_seed"][key]))


def _diff(r: dict, reference: str, key: str, suffix: str = "") -> str:
    from drive.report.stats import fmt_interval

    return fmt_interval((r.get(f"vs_{reference}{suffix}") or {}).get(key), signed=True)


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
    has_mlp = any(_is_mlp(r) for r in comp["rows"])
    refs = [(REFERENCE, "CV"), *([(MLP_ROW, "MLP")] if has_mlp else [])]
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
        seeds_body.append(
            [
                label,
                str(len(r["seeds"])),
                _seed_values(r, "pdms"),
                _seed_values(r, "epdms"),
                *(_diff(r, ref, key) for ref, _ in refs for key in HEADLINE),
            ]
        )
    deltas = [f"Δ{key.upper()} vs {short}" for _, short in refs for key in HEADLINE]
    seeds_header = ["Method", "Seeds", "PDMS per seed", "EPDMS per seed", *deltas]
    against = "constant velocity (CV)" + (" and to the ego-status MLP (MLP)" if has_mlp else "")
    mlp_note = " (seed s against the MLP's seed s; a one-seed row against every MLP seed)" if has_mlp else ""
    out = (
        f"# {title}\n\n{comp['scenes']} scenes, models at {comp['video_steps']} video steps; scores x 100. "
        f"PDMS and EPDMS: mean over seeds [95 % bootstrap interval over scenes and seeds]; "
        f"the other scores: mean over seeds.\n\n{markdown_table(header, body)}\n"
        f"## Seeds, and the paired differences to {against}\n\n"
        f"Each seed's mean over the scenes; Δ: the row minus the reference on the same scenes{mlp_note} "
        f"[95 % paired bootstrap interval].\n\n{markdown_table(seeds_header, seeds_body)}"
    )
    unpaired = [
        NAMES.get(r["label"], r["label"])
        for r in comp["rows"]
        if has_mlp and r[f"vs_{MLP_ROW}"] is None and not _is_mlp(r)
    ]
    if unpaired:
        out += f"\nNo Δ vs MLP for {', '.join(unpaired)}: their seeds are not the MLP's, nor is either side one seed.\n"
    for subset in comp["subsets"].values():
        if subset["scenes"] is None:
            out += f"\n## Scenes {subset['what']}\n\nNot in the reports (their scenes.json has no such flag).\n"
            continue
        sub_body = [
            [
                NAMES.get(r["label"], r["label"]),
                fmt_interval(r["intervals"]["pdms"]),
                fmt_interval(r["intervals"]["epdms"]),
                *(_diff(r, ref, key) for ref, _ in refs for key in HEADLINE),
            ]
            for r in subset["rows"]
        ]
        out += (
            f"\n## The {subset['scenes']} of {comp['scenes']} scenes {subset['what']}\n\n"
            f"{markdown_table(['Method', 'PDMS', 'EPDMS', *deltas], sub_body)}"
        )
    if comp.get("logs"):
        out += _by_log_markdown(comp, refs)
    return out


def _by_log_markdown(comp: dict, refs: list[tuple[str, str]]) -> str:
    """The PDMS differences again, over all scenes and each subset, with logs resampled."""
    from drive.report.tables import NAMES, markdown_table

    parts = [("all", comp["scenes"], comp["rows"])] + [
        (name, sub["scenes"], sub["rows"]) for name, sub in comp["subsets"].items() if sub["scenes"] is not None
    ]
    header = ["Method", *(f"Δ PDMS vs {short}, {name} ({n})" for name, n, _ in parts for _, short in refs)]
    body = []
    for i, r in enumerate(comp["rows"]):
        cells = [NAMES.get(r["label"], r["label"])]
        for _, _, rows in parts:
            cells += [_diff(rows[i], ref, "pdms", BY_LOG) for ref, _ in refs]
        body.append(cells)
    return (
        f"\n## The paired differences with whole logs resampled ({comp['logs']} logs)\n\n"
        "The scenes of one log share its layout, traffic and event, so they are not independent; here each "
        "bootstrap draw resamples the logs (and the seeds), not the scenes: the interval for another set of "
        "logs like these.\n\n" + markdown_table(header, body)
    )
