"""The eval_async stage on a generated world: report layout, consistency, pairing, refusals."""

from __future__ import annotations

import csv
import json
import math

import pytest

import stages.eval_async as ev
from base.errors import UserError
from drive.report.metrics import EC_SIGNALS, SCORE_KEYS
from drive.report.summary import read_report
from tasks.planning import plan_batches, waves
from tests.eval.conftest import EVAL_KS as KS
from tests.eval.conftest import LOGS, eval_inputs, make_ctx


@pytest.fixture
def evaluated(eval_report):
    return eval_report


def test_report_json_has_every_method_and_sub_metric(evaluated, eval_data):
    from drive.pdm.metric_cache import MetricCache

    out, summary = evaluated
    raw = json.loads((out / "report.json").read_text())
    n = len(MetricCache(eval_data.metric))
    assert raw["scenes"] == n and n == LOGS * 4
    methods = [(r["method"], r["video_steps"]) for r in raw["rows"]]
    assert methods == [
        ("brainwam", 0),
        ("brainwam", 2),
        ("brainwam", 3),
        ("constant_velocity", None),
        ("human", None),
        ("pdm_closed", None),
    ]
    for row in raw["rows"]:
        assert set(SCORE_KEYS) <= set(row) and row["scenes"] == n
        for key in ("pdms", "epdms", "nc", "dac", "ttc", "c", "ep", "v2_tlc", "v2_lk", "v2_hc"):
            assert 0.0 <= row[key] <= 1.0
    assert (raw["config"], raw["variant"], raw["action_steps"], raw["video_steps"]) == ("tiny", "brainwam", 3, KS)
    assert raw["inputs"]["model"]["id"] == "model-id" and raw["inputs"]["metric_cache"]["kind"] == "metric-cache"
    assert summary["human/pdms"] == pytest.approx(raw["rows"][4]["pdms"])
    # The logged expert drives well on the generated world; the untrained model does not.
    # (The second log is a bend with oncoming traffic, where NAVSIM's straight-ahead TTC
    # projection flags the expert in 3 of its 4 scenes: PDMS 0.55 there, 0.96 elsewhere.)
    human = read_report(out)["rows"][4]
    assert human["pdms"] > 0.7 and human["nc"] == 1.0 and human["dac"] == 1.0
    assert raw["rows"][0]["pdms"] < human["pdms"]


def test_ec_signals_decide_ec_and_the_ec_section_counts_them(evaluated):
    from drive.pdm.comfort import ExtendedComfortBounds

    out, _ = evaluated
    report = read_report(out)
    bounds = ExtendedComfortBounds()
    records = json.loads((out / "scenes.json").read_text())["records"]
    scored = [r for r in records if r["v2_ec"] is not None]
    assert scored and len(scored) < len(records)  # each log's first scene has no EC
    for r in records:
        signals = [r[f"v2_ec_{s}"] for s in EC_SIGNALS]
        if r["v2_ec"] is None:
            assert signals == [None] * 4
        else:  # EC passes iff every signal is within its bound
            assert r["v2_ec"] == float(all(v <= getattr(bounds, s) for s, v in zip(EC_SIGNALS, signals)))
    for row in report["ec"]["rows"]:
        mine = [r for r in scored if (r["method"], r["video_steps"]) == (row["method"], row["video_steps"])]
        assert row["scored"] == len(mine) and row["failed"] == sum(r["v2_ec"] == 0.0 for r in mine)
        for s in EC_SIGNALS:
            assert row["over_bound"][s] == sum(r["v2_ec"] == 0.0 and r[f"v2_ec_{s}"] > getattr(bounds, s) for r in mine)
    assert "## EC: which bounds the failures cross" in (out / "tables.md").read_text()


def test_rows_are_per_scene_means_and_tables_show_them(evaluated):
    out, _ = evaluated
    report = read_report(out)
    with open(out / "scenes.csv", newline="") as f:
        lines = list(csv.DictReader(f))
    assert len(lines) == report["scenes"] * len(report["rows"])
    for row in report["rows"]:
        mine = [
            ln
            for ln in lines
            if ln["method"] == row["method"]
            and ln["video_steps"] == ("" if row["video_steps"] is None else str(row["video_steps"]))
        ]
        assert len(mine) == report["scenes"]
        for key in ("pdms", "epdms", "ep", "v2_ttc"):
            assert row[key] == pytest.approx(sum(float(m[key]) for m in mine) / len(mine))
    scenes = json.loads((out / "scenes.json").read_text())
    assert len(scenes["records"]) == len(lines) and scenes["columns"][:5] == [
        "token",
        "log",
        "timestamp_s",
        "method",
        "video_steps",
    ]
    tables = (out / "tables.md").read_text()
    human = next(r for r in report["rows"] if r["method"] == "human")
    v1_line = next(ln for ln in tables.splitlines() if ln.startswith("| Human"))  # the v1 table, all scenes
    iv = human["intervals"]["pdms"]
    pdms_cell = v1_line.split("|")[8].strip()
    assert pdms_cell == f"{100 * human['pdms']:.1f} [{100 * iv['lo']:.1f}, {100 * iv['hi']:.1f}]"
    assert "| NC | DAC | TTC | C | EP | PDMS | Δ vs CV |" in tables
    assert "| NC | DAC | DDC | TLC | EP | TTC | LK | HC | EC | EPDMS | Δ vs CV |" in tables


def test_the_navsim_filter_follows_the_scene_scores(evaluated, eval_data):
    # The filter is judged on the report's own constant-velocity and human PDMS, scene by
    # scene; the filtered rows are the means over the kept scenes.  Events and strata are
    # the metric cache's.
    from drive.pdm.metric_cache import MetricCache
    from drive.report.filter import CAMERA_EVENTS

    out, _ = evaluated
    cache = MetricCache(eval_data.metric)
    report = read_report(out)
    records = json.loads((out / "scenes.json").read_text())["records"]
    by = {(r["token"], r["method"], r["video_steps"]): r for r in records}
    tokens = sorted({r["token"] for r in records})
    kept = []
    for t in tokens:
        cv, human = by[(t, "constant_velocity", None)]["pdms"], by[(t, "human", None)]["pdms"]
        expected = None if cv <= 0.8 and human >= 0.8 else ("trivial" if cv > 0.8 else "unsolvable")
        for rec in (r for r in records if r["token"] == t):
            assert rec["filter_reason"] == expected and rec["navsim_filter"] is (expected is None)
            assert rec["events"] == list(cache.events(t)) and rec["stratum"] == cache.stratum(t)
        if expected is None:
            kept.append(t)
    counts = report["filtered"]["counts"]
    assert counts["total"] == report["scenes"] == len(tokens) and counts["kept"] == len(kept)
    assert counts["dropped_unscored"] == 0
    for row in report["filtered"]["rows"]:
        mine = [by[(t, row["method"], row["video_steps"])]["pdms"] for t in kept]
        assert row["scenes"] == len(kept)
        if kept:
            assert row["pdms"] == pytest.approx(sum(mine) / len(mine), abs=1e-12)
        else:
            assert math.isnan(row["pdms"])
    model = next(r for r in report["rows"] if r["method"] == "brainwam")
    cv = [by[(t, "constant_velocity", None)]["pdms"] for t in tokens]
    own = [by[(t, "brainwam", model["video_steps"])]["pdms"] for t in tokens]
    diff = model["differences"]["constant_velocity"]["pdms"]
    assert diff["n"] == len(tokens) and diff["lo"] <= diff["mean"] <= diff["hi"]
    assert diff["mean"] == pytest.approx((sum(own) - sum(cv)) / len(tokens), abs=1e-12)
    camera = [t for t in tokens if set(cache.events(t)) & set(CAMERA_EVENTS)]
    assert report["events"]["tagged"] and report["camera_events"]["scenes"] == len(camera)
    tables = (out / "tables.md").read_text()
    assert f"### NAVSIM v1 (PDMS), {len(kept)} of {len(tokens)} scenes kept by the NAVSIM filter" in tables
    if not any(cache.events(t) for t in tokens):
        assert "No evaluated scene's future overlaps an event window" in tables
    else:
        assert f"## Camera events (red_light ∪ pedestrian_crossing ∪ braking_lead; {len(camera)} scenes)" in tables


def test_ec_pairs_each_scene_with_the_frame_before_it(evaluated):
    out, _ = evaluated
    records = json.loads((out / "scenes.json").read_text())["records"]
    human = sorted((r for r in records if r["method"] == "human"), key=lambda r: (r["log"], r["timestamp_s"]))
    firsts = {r["log"]: r["token"] for r in reversed(human)}
    for r in human:
        if r["token"] in firsts.values():
            assert r["v2_ec"] is None  # no earlier frame: EC carries no weight
        else:
            assert r["v2_ec"] is not None and 0.0 <= r["v2_ec"] <= 1.0


def test_bev_plots_of_sample_scenes(evaluated):
    out, _ = evaluated
    report = json.loads((out / "report.json").read_text())
    assert len(report["plots"]) == 2
    for token in report["plots"]:
        data = (out / "plots" / f"{token}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_cached_features_give_the_same_plans_and_reruns_are_identical(eval_data, tmp_path):
    # With the prefix mask the cache is exact, so recomputing every step scores the same.
    rows = {}
    for cache in (True, False):
        out = tmp_path / f"c{cache}"
        ev.main(
            make_ctx(
                ev.PROGRAM,
                {"video_steps": [1], "plots": 0, "max_scenes": 3, "cache": cache},
                eval_inputs(eval_data),
                out,
            )
        )
        rows[cache] = read_report(out)["rows"]
        assert not (out / "plots").exists()
    for a, b in zip(rows[True], rows[False]):
        for key in SCORE_KEYS:
            assert (math.isnan(a[key]) and math.isnan(b[key])) or a[key] == pytest.approx(b[key], abs=1e-9), key
    assert read_report(tmp_path / "cTrue")["scenes"] == 3


def test_bad_params_and_mismatched_inputs_are_refused(eval_data, tmp_path):
    import model
    from model.persist import save_model

    inputs = eval_inputs(eval_data)
    with pytest.raises(UserError, match=r"video_steps: 4 is not an integer in 0\.\.3"):
        ev.main(make_ctx(ev.PROGRAM, {"video_steps": [0, 4]}, inputs, tmp_path / "a"))
    with pytest.raises(UserError, match="given twice"):
        ev.main(make_ctx(ev.PROGRAM, {"video_steps": [1, 1]}, inputs, tmp_path / "b"))
    small = tmp_path / "small-model"
    save_model(small, model.build("small", seed=0), "small", "brainwam", seed=0)
    with pytest.raises(UserError, match="key 'video_latents' is torch.float32 \\[48, 3, 4, 8\\], model config small"):
        ev.main(make_ctx(ev.PROGRAM, {}, eval_inputs(eval_data, small), tmp_path / "c"))


def test_a_scene_missing_from_the_latent_cache_is_named(eval_data, tmp_path):
    import shutil

    metric = tmp_path / "metric"
    shutil.copytree(eval_data.metric, metric)
    index = json.loads((metric / "index.json").read_text())
    token, entry = next(iter(index["scenes"].items()))
    index["scenes"]["feedfacefeedface"] = dict(entry)
    (metric / "index.json").write_text(json.dumps(index))
    inputs = eval_inputs(eval_data)
    inputs["metric_cache"] = inputs["metric_cache"].__class__(**{**inputs["metric_cache"].__dict__, "path": metric})
    with pytest.raises(UserError, match="no sample for scene feedfacefeedface"):
        ev.main(make_ctx(ev.PROGRAM, {}, inputs, tmp_path / "out"))


def test_waves_put_every_scene_after_its_previous_frame():
    from drive.report.score import EvalScene

    scenes = [
        EvalScene("a0", "a", 0.0),
        EvalScene("a1", "a", 0.5, "a0"),
        EvalScene("a2", "a", 1.0, "a1"),
        EvalScene("b0", "b", 0.0),
        EvalScene("b1", "b", 0.5, "b0"),
        EvalScene("b5", "b", 3.0),
    ]
    assert waves(scenes) == [[0, 3, 5], [1, 4], [2]]
    assert plan_batches(scenes, 2, warm=True) == [[[0, 3], [5]], [[1, 4]], [[2]]]
    assert plan_batches(scenes, 4, warm=False) == [[[0, 1, 2, 3], [4, 5]]]


def test_warm_start_steps_are_checked(eval_data, tmp_path):
    with pytest.raises(UserError, match=r"warm_start_steps: must be in 0\.\.2"):
        ev.main(
            make_ctx(ev.PROGRAM, {"action_steps": 3, "warm_start_steps": 3}, eval_inputs(eval_data), tmp_path / "w")
        )
