"""Per-scene scores as CSV (one line per scene and method) and JSON."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from artifacts.atomic import write_json, write_text
from drive.report.metrics import SCORE_KEYS
from drive.report.summary import json_safe

COLUMNS = ("token", "log", "timestamp_s", "method", "video_steps", *SCORE_KEYS)


def scene_records(per_scene: list[dict]) -> list[dict]:
    """Records sorted by (log, time, method order as given)."""
    return sorted(per_scene, key=lambda r: (r["log"], r["timestamp_s"], r["token"]))


def write_scene_tables(out_dir: Path, records: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for rec in json_safe(records):
        w.writerow({k: ("" if rec.get(k) is None else rec.get(k)) for k in COLUMNS})
    write_text(out_dir / "scenes.csv", buf.getvalue())
    write_json(out_dir / "scenes.json", json_safe({"columns": list(COLUMNS), "records": records}))
