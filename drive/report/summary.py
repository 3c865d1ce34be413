"""`report.json`, the machine-readable summary at an eval report's root.

    {"format": "brainwam-eval-report", "version": 1, "scenes": N,
     "rows": [{"method": "brainwam" | "constant_velocity" | "human" | "pdm_closed",
               "video_steps": k | null, "scenes": n, "pdms": ..., "epdms": ..., "nc": ..., ...}],
     ...run facts (model, variant, action steps, inputs)}

Scores are fractions in [0, 1]; a score that no scene could give (EC with no earlier
frame anywhere) is null. Sub-metric keys are listed in `drive.report.metrics`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from base.errors import UserError
from drive.report.metrics import SCORE_KEYS, V1_KEYS, V2_KEYS, mean_rows
from drive.report.score import BASELINES, Method

FORMAT = "brainwam-eval-report"
VERSION = 1
REPORT_JSON = "report.json"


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


def build_report(per_scene: dict[Method, list[dict[str, float]]], scenes: int, facts: dict) -> dict:
    rows = []
    for method in sorted(per_scene, key=method_order):
        name, k = method
        rows.append(
            {"method": name, "video_steps": k, "scenes": len(per_scene[method]), **mean_rows(per_scene[method])}
        )
    return json_safe(
        {
            "format": FORMAT,
            "version": VERSION,
            "scenes": int(scenes),
            "rows": rows,
            "metrics": {"v1": list(V1_KEYS), "v2": list(V2_KEYS), "row_keys": list(SCORE_KEYS)},
            **facts,
        }
    )


def _number(value: Any, where: str) -> float:
    if value is None:
        return float("nan")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{where}: expected a number or null, got {type(value).__name__}")
    return float(value)


def read_report(path: str | Path) -> dict:
    """A validated report.json (a file, or a report artifact folder); scores as floats (NaN for null)."""
    path = Path(path)
    if path.is_dir():
        path = path / REPORT_JSON
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: no such report") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
        raise UserError(f"{path}: not a {FORMAT} v{VERSION} report")
    rows = data.get("rows")
    if not isinstance(rows, list) or not rows:
        raise UserError(f"{path}: key 'rows' missing or empty")
    if not isinstance(data.get("scenes"), int) or data["scenes"] < 1:
        raise UserError(f"{path}: key 'scenes' must be a positive integer")
    out_rows = []
    for i, row in enumerate(rows):
        where = f"{path}: rows[{i}]"
        if not isinstance(row, dict) or not isinstance(row.get("method"), str):
            raise UserError(f"{where}: key 'method' missing or not a string")
        k = row.get("video_steps")
        if k is not None and (isinstance(k, bool) or not isinstance(k, int)):
            raise UserError(f"{where}.video_steps: expected an integer or null")
        clean = dict(row)
        for key in SCORE_KEYS:
            if key not in row:
                raise UserError(f"{where}: missing key {key!r}")
            clean[key] = _number(row[key], f"{where}.{key}")
        out_rows.append(clean)
    return {**data, "rows": out_rows}


def find_row(report: dict, method: str, video_steps: int | None) -> dict | None:
    for row in report["rows"]:
        if row["method"] == method and row.get("video_steps") == video_steps:
            return row
    return None
