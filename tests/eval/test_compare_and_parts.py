"""compare_reports, and the report building blocks: rows, means, EC links, tables, report.json checks."""

from __future__ import annotations

import json
import math
import shutil

import pytest

import stages.compare_reports as cr
from base.errors import UserError
from drive.report.metrics import SCORE_KEYS, V1_KEYS, V2_KEYS, flat_row, mean_rows
from drive.report.score import link_previous
from drive.report.summary import build_report, json_safe, read_report
from drive.report.tables import paper_tables, pct
from stages.eval_async import batches, pick_plot_scenes
from tests.eval.conftest import artifact, make_ctx


def scores(v: float, ec: float = float("nan")):
    v1 = {k: v for k in V1_KEYS}
    v2 = {k: v for k in V2_KEYS} | {"ec": ec, "nc": 1.0}
    return v1, v2


def test_flat_rows_keep_v1_unprefixed_and_v2_prefixed():
    v1, v2 = scores(0.5)
    v1["nc"] = 0.0
    row = flat_row(v1, v2)
    assert list(row) == list(SCORE_KEYS)
    assert (row["nc"], row["v2_nc"], row["pdms"], row["epdms"]) == (0.0, 1.0, 0.5, 0.5)
    assert math.isnan(row["v2_ec"])


def test_means_skip_nan_and_the_report_is_strict_json():
    rows = [flat_row(*scores(0.2)), flat_row(*scores(0.6, ec=0.5)), flat_row(*scores(1.0, ec=1.0))]
    m = mean_rows(rows)
    assert m["pdms"] == pytest.approx(0.6) and m["v2_ec"] == pytest.approx(0.75)
    report = build_report(
        {("brainwam", 1): rows[:1], ("human", None): rows, ("brainwam", 0): rows},
        3,
        {"variant": "brainwam", "action_steps": 3},
    )
    assert [(r["method"], r["video_steps"]) for r in report["rows"]] == [
        ("brainwam", 0),
        ("brainwam", 1),
        ("human", None),
    ]
    assert report["rows"][1]["v2_ec"] is None  # only NaN there -> null
    text = json.dumps(report, allow_nan=False)
    assert json.loads(text)["scenes"] == 3
    assert json_safe([float("inf"), 1.0]) == [None, 1.0]
    tables = paper_tables(report)
    assert "| BrainWAM | 1 | 100.0 | 20.0 | 20.0 | 20.0 | 20.0 | 20.0 |" in tables
    assert pct(None) == "–" and pct(0.8951) == "89.5"


def test_frames_link_to_their_predecessor_within_a_log():
    scenes = link_previous(
        [("c", "L1", 11.0), ("a", "L1", 10.0), ("b", "L1", 10.5), ("d", "L2", 10.5), ("e", "L2", 12.0)]
    )
    assert [(s.token, s.previous) for s in scenes] == [("a", None), ("b", "a"), ("c", "b"), ("d", None), ("e", None)]


def test_batches_and_plot_picks():
    assert [list(b) for b in batches(7, 3)] == [[0, 1, 2], [3, 4, 5], [6]]
    assert pick_plot_scenes(10, 3) == [0, 4, 9] or pick_plot_scenes(10, 3) == [0, 5, 9]
    assert pick_plot_scenes(2, 5) == [0, 1] and pick_plot_scenes(5, 0) == [] and pick_plot_scenes(5, 1) == [0]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(format="x"), "not a brainwam-eval-report"),
        (lambda d: d.update(rows=[]), "'rows' missing or empty"),
        (lambda d: d.update(scenes=0), "'scenes' must be a positive integer"),
        (lambda d: d["rows"][1].pop("epdms"), r"rows\[1\]: missing key 'epdms'"),
        (lambda d: d["rows"][0].update(pdms="high"), r"rows\[0\].pdms: expected a number"),
        (lambda d: d["rows"][0].update(video_steps=1.5), r"rows\[0\].video_steps"),
    ],
)
def test_a_malformed_report_is_refused_naming_the_key(eval_report, tmp_path, edit, message):
    data = json.loads((eval_report[0] / "report.json").read_text())
    edit(data)
    (tmp_path / "report.json").write_text(json.dumps(data))
    with pytest.raises(UserError, match=message):
        read_report(tmp_path)
    (tmp_path / "report.json").write_text("{")
    with pytest.raises(UserError, match="not valid JSON"):
        read_report(tmp_path / "report.json")


def test_compare_reports_builds_one_table(eval_report, tmp_path):
    report_dir, _ = eval_report
    inputs = {
        "brainwam": artifact("eval_brainwam", "report", report_dir),
        "vla_only": artifact("eval_vla", "report", report_dir),
    }
    summary = cr.main(make_ctx(cr.PROGRAM, {"video_steps": 2}, inputs, tmp_path / "out"))
    comp = json.loads((tmp_path / "out" / "comparison.json").read_text())
    labels = [r["label"] for r in comp["rows"]]
    assert labels == ["VLA-only", "BrainWAM (stage 3 frozen)", "constant_velocity", "human", "pdm_closed"]
    src = read_report(report_dir)
    k2 = next(r for r in src["rows"] if r["method"] == "brainwam" and r["video_steps"] == 2)
    assert comp["rows"][0]["pdms"] == pytest.approx(k2["pdms"]) and comp["rows"][0]["paper_pdms"] == 86.1
    assert summary["vla_only/pdms"] == pytest.approx(k2["pdms"])
    md = (tmp_path / "out" / "comparison.md").read_text()
    assert "| VLA-only | 86.1 |" in md and "| Human (expert) | – |" in md


def test_compare_reports_refuses_incomparable_inputs(eval_report, tmp_path):
    report_dir, _ = eval_report
    other = tmp_path / "other"
    shutil.copytree(report_dir, other)
    data = json.loads((other / "report.json").read_text())
    data["inputs"]["metric_cache"]["id"] = "another-cache"
    (other / "report.json").write_text(json.dumps(data))
    good = artifact("eval_a", "report", report_dir)
    with pytest.raises(UserError, match="input brainwam .* scored other scenes than input cab_only"):
        cr.main(
            make_ctx(
                cr.PROGRAM, {}, {"brainwam": good, "cab_only": artifact("eval_b", "report", other)}, tmp_path / "o1"
            )
        )
    with pytest.raises(UserError, match=r"no model row at 1 video steps \(has \[0, 2, 3\]\)"):
        cr.main(make_ctx(cr.PROGRAM, {"video_steps": 1}, {"brainwam": good}, tmp_path / "o2"))
    with pytest.raises(UserError, match="no report inputs"):
        cr.main(make_ctx(cr.PROGRAM, {}, {}, tmp_path / "o3"))
