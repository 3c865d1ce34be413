"""bench_latency: timed settings, backbone pass counts, the joined table, the plot."""

from __future__ import annotations

import json

import pytest

import stages.bench_latency as bl
from base.errors import UserError
from drive.report.latency import table_lines
from drive.report.summary import read_report
from tests.eval.conftest import artifact, make_ctx

KS = [0, 1, 3]


@pytest.fixture(scope="module")
def bench(eval_data, eval_report, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "out"
    report_dir, _ = eval_report
    inputs = {"model": artifact("model", "checkpoint", eval_data.model),
              "report": artifact("eval", "report", report_dir)}
    import torch

    threads = torch.get_num_threads()
    try:
        summary = bl.main(make_ctx(bl.PROGRAM, {"video_steps": KS, "warmup": 1, "repeats": 3, "threads": 1,
                                                 "joint_steps": 4},
                                   inputs, out))
    finally:
        torch.set_num_threads(threads)           # the stage sets it for its whole process
    return out, summary, read_report(report_dir)


def test_every_setting_is_timed_with_its_statistics(bench):
    out, summary, _ = bench
    data = json.loads((out / "latency.json").read_text())
    settings = [(r["schedule"], r["video_steps"], r["cache"]) for r in data["rows"]]
    assert settings == [("async", k, c) for k in KS for c in (True, False)] + [("joint", 4, True), ("joint", 4, False)]
    for r in data["rows"]:
        assert len(r["times_ms"]) == 3 and r["min_ms"] <= r["p50_ms"] <= r["p90_ms"] <= max(r["times_ms"])
        assert r["mean_ms"] == pytest.approx(sum(r["times_ms"]) / 3) and r["peak_memory_mb"] > 0
    assert (data["device"], data["timer"], data["threads"], data["dtype"]) == ("cpu", "wall_clock", 1, "float32")
    assert (data["warmup"], data["repeats"], data["batch_size"], data["report_model_matches"]) == (1, 3, 1, True)
    assert summary["async@1/cached/p50_ms"] == data["rows"][2]["p50_ms"]


def test_caching_runs_one_video_pass_per_video_step_and_the_prefix_once(bench):
    out, _, _ = bench
    rows = {(r["schedule"], r["video_steps"], r["cache"]): r for r in json.loads((out / "latency.json").read_text())["rows"]}
    for k in KS:
        cached, full = rows[("async", k, True)], rows[("async", k, False)]
        # k denoising passes plus the recording pass of the first action step.
        assert cached["video_backbone_passes"] == k + 1 and cached["vlm_backbone_passes"] == 1
        assert full["video_backbone_passes"] == k + 3 and full["vlm_backbone_passes"] == 3
        assert cached["layer_counts"]["wam_expert_layer"] == full["layer_counts"]["wam_expert_layer"]
    # Joint: the video is denoised at every one of its 4 steps; only the prefix is cached.
    joint = rows[("joint", 4, True)]
    assert (joint["video_backbone_passes"], joint["vlm_backbone_passes"], joint["action_steps"]) == (4, 1, 4)
    assert rows[("joint", 4, False)]["vlm_backbone_passes"] == 4


def test_the_table_joins_eval_scores_and_the_plot_is_written(bench):
    out, _, report = bench
    md = (out / "latency.md").read_text()
    data = json.loads((out / "latency.json").read_text())
    lines = table_lines(data, report)
    assert [(ln["schedule"], ln["video_steps"]) for ln in lines] == [("async", 0), ("async", 1), ("async", 3),
                                                                      ("joint", 4)]
    k0 = next(r for r in report["rows"] if r["method"] == "brainwam" and r["video_steps"] == 0)
    row0 = next(ln for ln in md.splitlines() if ln.startswith("| async | 0 |")).split("|")
    assert row0[6].strip() == f"{100 * k0['pdms']:.1f}" and row0[7].strip() == f"{100 * k0['epdms']:.1f}"
    row1 = next(ln for ln in md.splitlines() if ln.startswith("| async | 1 |")).split("|")
    assert row1[6].strip() == "–"                     # the report has no 1-step row
    assert lines[0]["speedup"] == pytest.approx(lines[0]["recomputed_p50_ms"] / lines[0]["cached_p50_ms"])
    assert (out / "latency_vs_score.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_settings_are_refused(eval_data, tmp_path):
    inputs = {"model": artifact("model", "checkpoint", eval_data.model)}
    for params, msg in (({"video_steps": [5]}, "video_steps: 5"), ({"repeats": 0}, "repeats: must be >= 1"),
                        ({"threads": -1}, "threads: must be >= 0"),
                        ({"joint_steps": 0}, "joint_steps: must be >= 1")):
        with pytest.raises(UserError, match=msg):
            bl.main(make_ctx(bl.PROGRAM, params, inputs, tmp_path / "x"))


def test_percentile_interpolates():
    assert bl.percentile([4.0, 1.0, 3.0, 2.0], 50) == 2.5
    assert bl.percentile([1.0, 2.0, 3.0, 4.0, 5.0], 90) == pytest.approx(4.6)
    assert bl.percentile([7.0], 90) == 7.0
