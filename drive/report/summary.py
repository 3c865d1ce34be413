"""`report.json`, the machine-readable summary at an eval report's root.

    {"format": "brainwam-eval-report", "version": 2, "scenes": N,
     "rows": [ROW, ...],                    one per method, every scene
     "filtered": {"threshold": 0.8, "counts": {"total", "kept", "dropped_trivial",
                  "dropped_unsolvable", "dropped_unscored"}, "rows": [ROW, ...]},
     "events": {"tagged": bool, "names": [...], "scenes": {event: n},
                "rows": [{"method", "video_steps", "by_event": {event: {"scenes", "pdms", "epdms"}}}]},
     "camera_events": {"events": [...], "scenes": n, "rows": [ROW, ...]},
     "ec": {"bounds": {signal: bound}, "rows": [{"method", "video_steps", "scored", "failed",
            "over_bound": {signal: n}, "failed_where_human_passes"}]},
     "by_log": {"logs": [{"log", "stratum", "scenes", "kept"}],       (when the scenes' logs are known)
                "rows": [{"method", "video_steps", "reference",
                          "all": {"pdms": IV, "epdms": IV}, "kept": {...},   logs resampled
                          "per_log": {log: {"all": {"pdms", "epdms"}, "kept": {...}}}}]},
     ...run facts (model, variant, action steps, inputs)}

    ROW = {"method": "brainwam" | "constant_velocity" | ..., "video_steps": k | null,
           "scenes": n, "pdms": ..., "epdms": ..., "nc": ..., ...every key of SCORE_KEYS,
           "intervals": {"pdms": IV, "epdms": IV},
           "differences": {"constant_velocity": {"pdms": IV, "epdms": IV}, "ego_status_mlp": {...}}}
    IV = {"mean", "lo", "hi", "n", "seeds"}   (drive.report.stats.Interval)

Scores are fractions in [0, 1]; a score that no scene could give (EC with no earlier
frame anywhere) is null, and so is an interval over no scene.  An interval is the 95 %
percentile bootstrap over the row's scenes; a difference is the row minus the reference
row over the scenes both scored, with its paired bootstrap interval, for each reference
in REFERENCES that the report has (never a row against itself).  `filtered` holds the
same rows over the scenes NAVSIM's filter keeps (`drive.report.filter`); `events` and
`camera_events` over the scenes tagged with events.  `by_log` repeats the differences that
the acceptance order names (each BrainWAM row against each reference, the ego-status MLP
against constant velocity) with whole logs resampled instead of scenes, and each log's
own mean difference.  `ec` says, per method, which of EC's four bounds its failures
cross (a failure may cross several) and how many fall on scenes where the human passes.
Version 1 reports (rows without intervals, no subsets) and version 2 reports (no EC
signals: they read as NaN, and no `ec` section) are still read.  Sub-metric keys are
listed in `drive.report.metrics`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from base.errors import UserError
from drive.report.filter import CAMERA_EVENTS, THRESHOLD, FilterResult, event_mask, event_names, navsim_filter
from drive.report.jsonfile import read_json
from drive.report.metrics import EC_DETAIL_KEYS, EC_SIGNALS, HEADLINE_KEYS, SCORE_KEYS, V1_KEYS, V2_KEYS, mean_rows
from drive.report.score import BASELINES, Method
from drive.report.stats import DRAWS, LEVEL, bootstrap, log_bootstrap, paired_difference

FORMAT = "brainwam-eval-report"
VERSION = 3  # 2: per-row intervals and differences, the filtered rows, event subsets; 3: EC's signals
READABLE = (1, 2, 3)
REPORT_JSON = "report.json"
# Rows every other row is compared with, scene by scene, where the report has them.
REFERENCES: tuple[str, ...] = ("constant_velocity", "ego_status_mlp")
_COL = {key: i for i, key in enumerate(SCORE_KEYS)}


def json_safe(value: Any) -> Any:
    """NaN and infinities as null, so the file is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def method_order(method: Method) -> tuple:
    name, k = method
    base = BASELINES.index(name) if name in BASELINES else -1
    return (base, name, -1 if k is None else k)


def scene_matrix(rows: Sequence[Mapping[str, float] | None]) -> np.ndarray:
    """[N, len(SCORE_KEYS)] from flat per-scene rows; None (the method had no plan) is a NaN row."""
    out = np.full((len(rows), len(SCORE_KEYS)), np.nan)
    for i, row in enumerate(rows):
        if row is not None:
            out[i] = [float(row[k]) for k in SCORE_KEYS]
    return out


def _check(per_scene: Mapping[Method, np.ndarray], scenes: int) -> None:
    for method, m in per_scene.items():
        if np.shape(m) != (scenes, len(SCORE_KEYS)):
            raise ValueError(
                f"build_report: {method} scores are {list(np.shape(m))}, not [{scenes}, {len(SCORE_KEYS)}]"
            )


def scene_filter(per_scene: Mapping[Method, np.ndarray], scenes: int, threshold: float = THRESHOLD) -> FilterResult:
    """NAVSIM's filter from the report's own constant-velocity and human v1 PDMS (a
    missing row leaves every scene unscored)."""
    nan = np.full(scenes, np.nan)

    def pdms(name: str) -> np.ndarray:
        m = per_scene.get((name, None))
        return nan if m is None else np.asarray(m)[:, _COL["pdms"]]

    return navsim_filter(pdms("constant_velocity"), pdms("human"), threshold)


def summary_rows(per_scene: Mapping[Method, np.ndarray], mask: np.ndarray | None = None) -> list[dict]:
    """One row per method over the scenes in `mask` (all if None): per-key means, the
    headline intervals and the paired differences to each reference present."""
    refs = {name: per_scene[(name, None)] for name in REFERENCES if (name, None) in per_scene}
    sel = slice(None) if mask is None else np.asarray(mask, dtype=bool)
    rows = []
    for method in sorted(per_scene, key=method_order):
        name, k = method
        m = np.asarray(per_scene[method])[sel]
        scored = ~np.isnan(m).all(axis=1)
        means = mean_rows([dict(zip(SCORE_KEYS, r)) for r in m[scored].tolist()])
        row: dict[str, Any] = {"method": name, "video_steps": k, "scenes": int(scored.sum()), **means}
        row["intervals"] = {key: bootstrap(m[:, _COL[key]]).to_json() for key in HEADLINE_KEYS}
        row["differences"] = {
            ref: {
                key: paired_difference(m[:, _COL[key]], np.asarray(other)[sel][:, _COL[key]]).to_json()
                for key in HEADLINE_KEYS
            }
            for ref, other in refs.items()
            if method != (ref, None)
        }
        rows.append(row)
    return rows


def _by_log_pairs(per_scene: Mapping[Method, np.ndarray]) -> list[tuple[Method, str]]:
    """(row, reference) pairs of the by-log section: each BrainWAM row against each
    reference, then the ego-status MLP against constant velocity."""
    refs = [name for name in REFERENCES if (name, None) in per_scene]
    pairs = [(m, ref) for m in sorted(per_scene, key=method_order) if m[0] == "brainwam" for ref in refs]
    if ("ego_status_mlp", None) in per_scene and "constant_velocity" in refs:
        pairs.append((("ego_status_mlp", None), "constant_velocity"))
    return pairs


def _mean_or_none(values: np.ndarray) -> float | None:
    values = values[~np.isnan(values)]
    return float(values.mean()) if len(values) else None


def by_log_section(
    per_scene: Mapping[Method, np.ndarray], logs: Sequence[str], keep: np.ndarray, strata: Sequence[str | None]
) -> dict:
    """The acceptance-order differences with logs as the resampled unit, and per log."""
    logs = np.asarray([str(x) for x in logs])
    keep = np.asarray(keep, dtype=bool)
    stratum: dict[str, str | None] = {}
    for log, st in zip(logs.tolist(), strata):
        stratum.setdefault(log, st)
    names = sorted(stratum)
    rows = []
    for method, ref in _by_log_pairs(per_scene):
        diff = np.asarray(per_scene[method]) - np.asarray(per_scene[(ref, None)])
        cols = {key: diff[:, _COL[key]] for key in HEADLINE_KEYS}
        rows.append(
            {
                "method": method[0],
                "video_steps": method[1],
                "reference": ref,
                "all": {key: log_bootstrap(v, logs).to_json() for key, v in cols.items()},
                "kept": {key: log_bootstrap(v[keep], logs[keep]).to_json() for key, v in cols.items()},
                "per_log": {
                    log: {
                        part: {key: _mean_or_none(v[(logs == log) & sel]) for key, v in cols.items()}
                        for part, sel in (("all", np.ones_like(keep)), ("kept", keep))
                    }
                    for log in names
                },
            }
        )
    return {
        "logs": [
            {
                "log": log,
                "stratum": stratum[log],
                "scenes": int((logs == log).sum()),
                "kept": int(((logs == log) & keep).sum()),
            }
            for log in names
        ],
        "rows": rows,
    }


def event_rows(per_scene: Mapping[Method, np.ndarray], events: Sequence[Sequence[str]], names: list[str]) -> list[dict]:
    """Per method, each event's subset: its scene count and headline intervals."""
    masks = {e: event_mask(events, [e]) for e in names}
    out = []
    for method in sorted(per_scene, key=method_order):
        m = np.asarray(per_scene[method])
        by_event = {}
        for e, mask in masks.items():
            ivs = {key: bootstrap(m[mask, _COL[key]]).to_json() for key in HEADLINE_KEYS}
            by_event[e] = {"scenes": ivs["pdms"]["n"], **ivs}
        out.append({"method": method[0], "video_steps": method[1], "by_event": by_event})
    return out


def ec_section(per_scene: Mapping[Method, np.ndarray]) -> dict:
    """Per method, over the scenes where EC is scored: how many fail it, how many of those
    cross each bound, and how many fail where the human passes."""
    from drive.pdm.comfort import ExtendedComfortBounds

    bounds = ExtendedComfortBounds()
    human = per_scene.get(("human", None))
    rows = []
    for method in sorted(per_scene, key=method_order):
        m = np.asarray(per_scene[method])
        ec = m[:, _COL["v2_ec"]]
        scored = ~np.isnan(ec)
        failed = scored & (ec == 0.0)
        row: dict[str, Any] = {
            "method": method[0],
            "video_steps": method[1],
            "scored": int(scored.sum()),
            "failed": int(failed.sum()),
            "over_bound": {
                signal: int((failed & (m[:, _COL[key]] > getattr(bounds, signal))).sum())
                for signal, key in zip(EC_SIGNALS, EC_DETAIL_KEYS)
            },
        }
        if human is not None and method != ("human", None):
            row["failed_where_human_passes"] = int((failed & (np.asarray(human)[:, _COL["v2_ec"]] == 1.0)).sum())
        rows.append(row)
    return {"bounds": {signal: getattr(bounds, signal) for signal in EC_SIGNALS}, "rows": rows}


def build_report(
    per_scene: Mapping[Method, np.ndarray],
    scenes: int,
    facts: dict,
    *,
    navsim: FilterResult | None = None,
    events: Sequence[Sequence[str]] | None = None,
    logs: Sequence[str] | None = None,
    strata: Sequence[str | None] | None = None,
) -> dict:
    """The report of scene-aligned scores: `per_scene[method]` is [scenes, len(SCORE_KEYS)]
    (NaN rows where the method had no plan).  `navsim`: the filter's outcome (computed from
    the constant-velocity and human rows when None); `events`: each scene's event names
    (None: the metric cache records none); `logs` and `strata`: each scene's log and its
    stratum (the by-log section is there only with `logs`)."""
    _check(per_scene, scenes)
    navsim = navsim if navsim is not None else scene_filter(per_scene, scenes)
    if len(navsim.reasons) != scenes:
        raise ValueError(f"build_report: the filter judged {len(navsim.reasons)} scenes, not {scenes}")
    if events is not None and len(events) != scenes:
        raise ValueError(f"build_report: events of {len(events)} scenes, not {scenes}")
    tagged = events is not None
    events = [tuple(e) for e in events] if tagged else [()] * scenes
    names = event_names(events) if tagged else []
    camera = event_mask(events, CAMERA_EVENTS)
    if logs is not None and len(logs) != scenes:
        raise ValueError(f"build_report: logs of {len(logs)} scenes, not {scenes}")
    by_log = {}
    if logs is not None:
        strata = list(strata) if strata is not None else [None] * scenes
        by_log = {"by_log": by_log_section(per_scene, logs, navsim.keep, strata)}
    return json_safe(
        {
            "format": FORMAT,
            "version": VERSION,
            "scenes": int(scenes),
            "rows": summary_rows(per_scene),
            "filtered": {
                "rule": "drop constant_velocity PDMS > threshold (trivial) or human PDMS < threshold (unsolvable)",
                "threshold": navsim.threshold,
                "counts": navsim.counts(),
                "rows": summary_rows(per_scene, navsim.keep),
            },
            "events": {
                "tagged": tagged,
                "names": names,
                "scenes": {e: int(event_mask(events, [e]).sum()) for e in names},
                "rows": event_rows(per_scene, events, names),
            },
            "camera_events": {
                "events": list(CAMERA_EVENTS),
                "scenes": int(camera.sum()),
                "rows": summary_rows(per_scene, camera),
            },
            "ec": ec_section(per_scene),
            **by_log,
            "intervals": {"level": LEVEL, "draws": DRAWS, "method": "percentile bootstrap over scenes"},
            "metrics": {"v1": list(V1_KEYS), "v2": list(V2_KEYS), "row_keys": list(SCORE_KEYS)},
            **facts,
        }
    )


# --------------------------------------------------------------------------------- read


def _number(value: Any, where: str) -> float:
    if value is None:
        return float("nan")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{where}: expected a number or null, got {type(value).__name__}")
    return float(value)


def _count(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise UserError(f"{where}: expected a non-negative integer, got {value!r}")
    return value


def _dict(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise UserError(f"{where}: missing or not an object")
    return value


def _list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise UserError(f"{where}: missing or not a list")
    return value


def _interval(value: Any, where: str) -> dict:
    d = _dict(value, where)
    if not all(k in d for k in ("mean", "lo", "hi", "n", "seeds")):
        raise UserError(f"{where}: needs keys 'mean', 'lo', 'hi', 'n', 'seeds'")
    out = {k: _number(d[k], f"{where}.{k}") for k in ("mean", "lo", "hi")}
    out["n"] = _count(d.get("n"), f"{where}.n")
    out["seeds"] = _count(d.get("seeds"), f"{where}.seeds")
    return out


def _method(row: Any, where: str) -> dict:
    if not isinstance(row, dict) or not isinstance(row.get("method"), str):
        raise UserError(f"{where}: key 'method' missing or not a string")
    k = row.get("video_steps")
    if k is not None and (isinstance(k, bool) or not isinstance(k, int)):
        raise UserError(f"{where}.video_steps: expected an integer or null")
    return dict(row)


def _row(row: Any, where: str, version: int) -> dict:
    clean = _method(row, where)
    for key in SCORE_KEYS:
        if version < 3 and key in EC_DETAIL_KEYS:
            clean[key] = float("nan")  # not recorded before version 3
            continue
        if key not in row:
            raise UserError(f"{where}: missing key {key!r}")
        clean[key] = _number(row[key], f"{where}.{key}")
    if version >= 2:
        clean["scenes"] = _count(row.get("scenes"), f"{where}.scenes")
        ivs = _dict(row.get("intervals"), f"{where}.intervals")
        clean["intervals"] = {key: _interval(ivs.get(key), f"{where}.intervals.{key}") for key in HEADLINE_KEYS}
        diffs = _dict(row.get("differences"), f"{where}.differences")
        clean["differences"] = {
            ref: {
                key: _interval(_dict(d, f"{where}.differences.{ref}").get(key), f"{where}.differences.{ref}.{key}")
                for key in HEADLINE_KEYS
            }
            for ref, d in diffs.items()
        }
    return clean


def _rows(value: Any, where: str, version: int) -> list[dict]:
    return [_row(r, f"{where}[{i}]", version) for i, r in enumerate(_list(value, where))]


def _subsets(data: dict, path: Path) -> dict:
    """The version-2 sections, validated; scores as floats (NaN for null)."""
    where = f"{path}: filtered"
    filtered = _dict(data.get("filtered"), where)
    threshold = _number(filtered.get("threshold"), f"{where}.threshold")
    counts = _dict(filtered.get("counts"), f"{where}.counts")
    keys = ("total", "kept", "dropped_trivial", "dropped_unsolvable", "dropped_unscored")
    counts = {k: _count(counts.get(k), f"{where}.counts.{k}") for k in keys}
    if counts["total"] != data["scenes"] or sum(counts[k] for k in keys[1:]) != counts["total"]:
        raise UserError(f"{where}.counts: kept and dropped do not add up to the report's {data['scenes']} scenes")
    out = {"filtered": {**filtered, "threshold": threshold, "counts": counts}}
    out["filtered"]["rows"] = _rows(filtered.get("rows"), f"{where}.rows", data["version"])

    where = f"{path}: events"
    events = _dict(data.get("events"), where)
    if not isinstance(events.get("tagged"), bool):
        raise UserError(f"{where}.tagged: expected true or false")
    names = _list(events.get("names"), f"{where}.names")
    if not all(isinstance(n, str) for n in names):
        raise UserError(f"{where}.names: expected event names")
    per_event = _dict(events.get("scenes"), f"{where}.scenes")
    ev_rows = []
    for i, row in enumerate(_list(events.get("rows"), f"{where}.rows")):
        w = f"{where}.rows[{i}]"
        clean = _method(row, w)
        by = _dict(row.get("by_event"), f"{w}.by_event")
        clean["by_event"] = {}
        for name in names:
            cell = _dict(by.get(name), f"{w}.by_event.{name}")
            clean["by_event"][name] = {
                "scenes": _count(cell.get("scenes"), f"{w}.by_event.{name}.scenes"),
                **{key: _interval(cell.get(key), f"{w}.by_event.{name}.{key}") for key in HEADLINE_KEYS},
            }
        ev_rows.append(clean)
    out["events"] = {
        **events,
        "scenes": {n: _count(per_event.get(n), f"{where}.scenes.{n}") for n in names},
        "rows": ev_rows,
    }

    where = f"{path}: camera_events"
    camera = _dict(data.get("camera_events"), where)
    out["camera_events"] = {
        **camera,
        "scenes": _count(camera.get("scenes"), f"{where}.scenes"),
        "rows": _rows(camera.get("rows"), f"{where}.rows", data["version"]),
    }
    if data["version"] >= 3:
        out["ec"] = _ec(data.get("ec"), f"{path}: ec")
    return out


def _ec(value: Any, where: str) -> dict:
    ec = _dict(value, where)
    given = _dict(ec.get("bounds"), f"{where}.bounds")
    bounds = {}
    for s in EC_SIGNALS:
        bounds[s] = _number(given.get(s), f"{where}.bounds.{s}")
        if math.isnan(bounds[s]):
            raise UserError(f"{where}.bounds.{s}: expected a number, got null")
    rows = []
    for i, row in enumerate(_list(ec.get("rows"), f"{where}.rows")):
        w = f"{where}.rows[{i}]"
        clean = _method(row, w)
        for key in ("scored", "failed"):
            clean[key] = _count(row.get(key), f"{w}.{key}")
        over = _dict(row.get("over_bound"), f"{w}.over_bound")
        clean["over_bound"] = {s: _count(over.get(s), f"{w}.over_bound.{s}") for s in EC_SIGNALS}
        if "failed_where_human_passes" in row:
            clean["failed_where_human_passes"] = _count(
                row["failed_where_human_passes"], f"{w}.failed_where_human_passes"
            )
        rows.append(clean)
    return {**ec, "bounds": bounds, "rows": rows}


def read_report(path: str | Path) -> dict:
    """A validated report.json (a file, or a report artifact folder); scores as floats (NaN
    for null).  Version 1 reports have no intervals, differences or subsets."""
    path = Path(path)
    if path.is_dir():
        path = path / REPORT_JSON
    data = read_json(path, str(path), "no such report")
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") not in READABLE:
        raise UserError(f"{path}: not a {FORMAT} report of version {' or '.join(map(str, READABLE))}")
    version = data["version"]
    rows = data.get("rows")
    if not isinstance(rows, list) or not rows:
        raise UserError(f"{path}: key 'rows' missing or empty")
    if isinstance(data.get("scenes"), bool) or not isinstance(data.get("scenes"), int) or data["scenes"] < 1:
        raise UserError(f"{path}: key 'scenes' must be a positive integer")
    out = {**data, "rows": _rows(rows, f"{path}: rows", version)}
    if version >= 2:
        out.update(_subsets(data, path))
    return out


def find_row(report: dict, method: str, video_steps: int | None, section: str | None = None) -> dict | None:
    """The row of (method, video_steps) in `rows`, or in a section's rows ("filtered", "camera_events")."""
    rows = report["rows"] if section is None else report.get(section, {}).get("rows", [])
    for row in rows:
        if row["method"] == method and row.get("video_steps") == video_steps:
            return row
    return None
