"""Progress and throughput of eval_async: the scoring callback's counts, the figures in
the metrics, and that they leave the artifact's digest alone."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import stages.eval_async as ev
from drive.report.metrics import SCORE_KEYS
from drive.report.score import BASELINES, link_previous, score_scenes
from tests.eval.conftest import EVAL_KS, LOGS, eval_inputs, make_ctx


def linked(metric):
    return link_previous([(t, metric.entry(t)["log"], metric.entry(t)["timestamp_ns"] / 1e9) for t in metric.tokens])


def test_scoring_reports_every_scene_of_its_positions_and_ends_at_the_total(eval_data):
    from drive.pdm.metric_cache import MetricCache

    metric = MetricCache(eval_data.metric)
    scenes = linked(metric)
    ks = [0, 2]
    methods = [("brainwam", k) for k in ks] + [(b, None) for b in BASELINES]
    plans = np.zeros((len(scenes), len(ks), 8, 3))  # standing still: any plan scores
    positions = [0, 2, 3, 6]
    calls = []
    out = score_scenes(
        metric, scenes, plans, ks, methods, positions, True, on_progress=lambda d, t: calls.append((d, t))
    )
    assert calls == [(d, len(positions)) for d in range(len(positions) + 1)]
    scored = [i for i in range(len(scenes)) if np.any(out[i] != 0)]
    assert scored == positions and out.shape == (len(scenes), len(methods), len(SCORE_KEYS))
    calls.clear()
    score_scenes(metric, scenes, plans, ks, methods, [], True, on_progress=lambda d, t: calls.append((d, t)))
    assert calls == [(0, 0)]  # nothing to score still ends at its total


def test_eval_metrics_carry_plan_and_score_throughput_per_rank_and_progress_ends_scored(eval_report):
    out, summary = eval_report
    n = LOGS * 4
    t = summary["throughput"]
    assert t["plan_scenes_per_s"] == pytest.approx(n / t["plan_s"], rel=1e-3)
    assert t["score_scenes_per_s"] == pytest.approx(n / t["score_s"], rel=1e-3)
    (rank,) = t["per_rank"]  # one rank: it planned and scored every scene
    assert rank["rank"] == 0 and rank["scenes"] == n
    for phase in ("plan", "score"):
        assert 0 < rank[f"{phase}_s"] <= t[f"{phase}_s"]
        assert rank[f"{phase}_scenes_per_s"] == pytest.approx(n / rank[f"{phase}_s"], rel=1e-3)
    progress = json.loads((out.parent / f"{out.name}-work" / "progress.json").read_text())
    assert (progress["done"], progress["total"], progress["unit"]) == (n, n, "scenes")


def test_a_second_eval_run_is_the_same_artifact_although_its_metrics_differ(eval_data, eval_report, tmp_path):
    from artifacts.atomic import write_json
    from artifacts.store import Store

    first, first_summary = eval_report
    again = tmp_path / "again"
    summary = ev.main(
        make_ctx(ev.PROGRAM, {"video_steps": EVAL_KS, "plots": 2, "batch_size": 3}, eval_inputs(eval_data), again)
    )
    assert set(summary["throughput"]) == set(first_summary["throughput"])
    summary["throughput"]["score_scenes_per_s"] = -1.0  # a record no real run has: they differ for certain
    store = Store(tmp_path / "store")
    made = []
    for out, metrics in ((first, first_summary), (again, summary)):
        copy = tmp_path / f"commit-{len(made)}"
        shutil.copytree(out, copy)  # the session's report stays in place for other tests
        write_json(copy / "run" / "summary.json", metrics)  # where pipeline.entry puts them
        manifest, created = store.commit(
            copy, kind="report", stage="eval", fingerprint="e" * 64, record={"metrics": metrics}
        )
        made.append((manifest["id"], manifest["digest"], created))
    assert made[0][:2] == made[1][:2] and made[0][2] and not made[1][2]
