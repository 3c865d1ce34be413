"""bench_latency: timed settings, backbone pass counts, paired ratios, floors, FLOPs, the
joined table, the plot; the benchmark script (ops/bench/bench_latency.py) writes the
stage's outputs.  Nothing here asserts a duration: only how the figures are made."""

from __future__ import annotations

import json

import pytest

import model.latency as latency
import stages.bench_latency as bl
from base.errors import UserError
from drive.report.latency import latency_markdown, table_lines
from drive.report.summary import read_report
from ops.bench import bench_latency as script
from tests.eval.conftest import artifact, make_ctx

KS = [0, 1, 3]


@pytest.fixture(scope="module")
def bench(eval_data, eval_report, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "out"
    report_dir, _ = eval_report
    inputs = {
        "model": artifact("model", "checkpoint", eval_data.model),
        "report": artifact("eval", "report", report_dir),
    }
    import torch

    threads = torch.get_num_threads()
    try:
        summary = bl.main(
            make_ctx(
                bl.PROGRAM, {"video_steps": KS, "warmup": 1, "repeats": 3, "threads": 1, "joint_steps": 4}, inputs, out
            )
        )
    finally:
        torch.set_num_threads(threads)  # the stage sets it for its whole process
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
    assert data["cpu_clock"] == "process_time"
    assert (data["warmup"], data["repeats"], data["batch_size"], data["report_model_matches"]) == (1, 3, 1, True)
    assert summary["async@1/cached/p50_ms"] == data["rows"][2]["p50_ms"]


def test_caching_runs_one_video_pass_per_video_step_and_the_prefix_once(bench):
    out, _, _ = bench
    rows = {
        (r["schedule"], r["video_steps"], r["cache"]): r for r in json.loads((out / "latency.json").read_text())["rows"]
    }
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
    assert [(ln["schedule"], ln["video_steps"]) for ln in lines] == [
        ("async", 0),
        ("async", 1),
        ("async", 3),
        ("joint", 4),
    ]
    k0 = next(r for r in report["rows"] if r["method"] == "brainwam" and r["video_steps"] == 0)
    row0 = next(ln for ln in md.splitlines() if ln.startswith("| async | 0 |")).split("|")
    assert row0[6].strip() == f"{100 * k0['pdms']:.1f}" and row0[7].strip() == f"{100 * k0['epdms']:.1f}"
    row1 = next(ln for ln in md.splitlines() if ln.startswith("| async | 1 |")).split("|")
    assert row1[6].strip() == "–"  # the report has no 1-step row
    # the speed-up is paired: 1 / the median of the per-round ratios cached / recomputed
    rows = {(r["schedule"], r["video_steps"], r["cache"]): r for r in data["rows"]}
    c, r = rows[("async", 0, True)]["times_ms"], rows[("async", 0, False)]["times_ms"]
    ratios = sorted(a / b for a, b in zip(c, r))
    assert lines[0]["speedup"] == pytest.approx(1.0 / ratios[1])
    assert lines[0]["cached_over_recomputed"]["median"] == pytest.approx(ratios[1])
    assert (out / "latency_vs_score.png").read_bytes()[:4] == b"\x89PNG"


def test_rounds_are_paired_and_the_load_is_recorded(bench):
    out, _, _ = bench
    data = json.loads((out / "latency.json").read_text())
    timing = data["timing"]
    assert (timing["method"], timing["order"], timing["pairs"], timing["warmup"]) == ("paired", "rotate", 3, 1)
    # every setting, the three floor pieces and the matmul peak share the rounds
    assert timing["variants"] == [
        latency.setting_name(r["schedule"], r["video_steps"], r["cache"]) for r in data["rows"]
    ] + ["piece/wam_pass", "piece/vlm_prefix", "piece/expert_step", "peak/matmul"]
    for key in ("load_before", "load_after"):
        assert set(timing[key]) == {"load_avg_1min", "cores", "overloaded"}
    assert data["cores"] >= 1 and data["load_overloaded"] == (data["load_avg_1min"] > data["cores"])
    # tiny at batch 1: no goal over the matmul peak (it is set for small at the eval's batch)
    assert data["version"] == 2 and data["goals"] == {
        "latency_over_floor_max": 1.05,
        "peak_fraction_min": None,
        "peak_fraction_set_for": ">= 30 % for `small` at batch >= 8",
    }


def test_the_peak_goal_is_set_for_small_at_the_eval_batch_only():
    assert latency.peak_goal("small", 8) == latency.peak_goal("small", 16) == 0.30
    assert latency.peak_goal("small", 1) is None and latency.peak_goal("tiny", 8) is None


def test_the_floor_is_the_passes_times_the_pieces_of_the_same_round(bench):
    out, summary, _ = bench
    data = json.loads((out / "latency.json").read_text())
    pieces = data["pieces"]
    assert set(pieces) == {"wam_pass", "vlm_prefix", "expert_step"}
    assert pieces["wam_pass"]["layer_counts"] == {"video_layer": 2}  # the backbone alone
    assert pieces["vlm_prefix"]["layer_counts"] == {"vlm_layer": 2, "vlm_vision": 1}
    assert pieces["expert_step"]["layer_counts"] == {"wam_expert_layer": 2, "vla_expert_layer": 2}
    w, p, e = (pieces[n]["times_ms"] for n in ("wam_pass", "vlm_prefix", "expert_step"))
    for row in data["rows"]:
        assert row["action_steps"] == (4 if row["schedule"] == "joint" else 3)
        floors = [
            row["video_backbone_passes"] * a + row["vlm_backbone_passes"] * b + row["action_steps"] * c
            for a, b, c in zip(w, p, e)
        ]
        ratios = sorted(t / f for t, f in zip(row["times_ms"], floors))
        assert row["latency_over_floor"]["median"] == pytest.approx(ratios[1])
        assert (row["latency_over_floor"]["min"], row["latency_over_floor"]["max"]) == pytest.approx(
            (ratios[0], ratios[-1])
        )
        assert row["floor_ms"] == pytest.approx(sorted(floors)[1])
        # the same on CPU time (read beside the wall clock in the same rounds)
        cw, cp, ce = (pieces[n]["cpu_times_ms"] for n in ("wam_pass", "vlm_prefix", "expert_step"))
        cpu = row["cpu_time"]
        cpu_floors = [
            row["video_backbone_passes"] * a + row["vlm_backbone_passes"] * b + row["action_steps"] * c
            for a, b, c in zip(cw, cp, ce)
        ]
        assert len(cpu["times_ms"]) == 3 and cpu["p50_ms"] == pytest.approx(sorted(cpu["times_ms"])[1])
        assert cpu["latency_over_floor"]["median"] == pytest.approx(
            sorted(t / f for t, f in zip(cpu["times_ms"], cpu_floors))[1]
        )
        tag = latency.setting_name(row["schedule"], row["video_steps"], row["cache"])
        assert summary[f"{tag}/latency_over_floor"] == row["latency_over_floor"]["median"]


def test_flops_and_the_fraction_of_the_peak(bench):
    out, _, _ = bench
    data = json.loads((out / "latency.json").read_text())
    peak = data["peak"]
    assert peak["flops"] == 2 * 1024**3 and peak["best_gflop_per_s"] >= peak["gflop_per_s"] > 0
    by_cache = {True: [], False: []}
    for row in data["rows"]:
        by_cache[row["cache"]].append(row)
    for row in by_cache[False]:  # not counted: FlopCounterMode costs ~10x a call
        assert row["flops"] is None and row["gflop_per_s"] is None and row["peak_fraction"] is None
    flops = {row["video_steps"]: row["flops"] for row in by_cache[True] if row["schedule"] == "async"}
    assert flops[0] < flops[1] < flops[3]  # each video step adds a backbone pass
    # each video step adds exactly one WAM pass's FLOPs (the piece the floor counts per pass)
    assert flops[3] - flops[1] == 2 * data["pieces"]["wam_pass"]["flops"]
    for row in by_cache[True]:
        assert row["gflop_per_s"] == pytest.approx(row["flops"] / row["p50_ms"] / 1e6, rel=1e-6)
        f = row["peak_fraction"]
        assert 0 < f["min"] <= f["q1"] <= f["median"] <= f["q3"] <= f["max"]


def test_the_markdown_prints_the_goals_beside_the_figures(bench):
    out, _, _ = bench
    md = (out / "latency.md").read_text()
    assert "Latency / floor [IQR] (goal <= 1.05)" in md and "| % of peak [IQR] |" in md
    assert "% of peak [IQR] (goal" not in md  # no verdict where no peak goal is set
    assert "paired: 1 warm-up + 3 timed interleaved rounds" in md and "fewer than the 30 rounds" in md
    goals = [ln for ln in md.splitlines() if ln.startswith("- ")]
    assert goals[0].startswith("- cached <= recomputed for every k (paired median): wall clock: ")
    assert goals[1].startswith("- goal latency / floor <= 1.05 for every k: wall clock: ")
    assert goals[2].startswith("- planning, % of the matmul peak: wall clock: lowest ")
    assert goals[2].endswith("(its goal is set for >= 30 % for `small` at batch >= 8)")
    assert all("; CPU time: " in g for g in goals)
    data = json.loads((out / "latency.json").read_text())
    # where the goal is set, each cell and the summary carry its verdict
    goal_set = dict(data, goals=dict(data["goals"], peak_fraction_min=0.30))
    md_goal = latency_markdown(goal_set, None)
    assert "% of peak [IQR] (goal >= 30 %)" in md_goal
    [peak_line] = [ln for ln in md_goal.splitlines() if "of the matmul peak" in ln and ln.startswith("- ")]
    assert peak_line.startswith("- goal planning >= 30 % of the matmul peak for every k: wall clock: ")
    cached = [r for r in data["rows"] if r["schedule"] == "async" and r["cache"]]
    for clock, get in (
        ("wall clock", lambda r: r["latency_over_floor"]),
        ("CPU time", lambda r: r["cpu_time"]["latency_over_floor"]),
    ):
        worst = max(cached, key=lambda r, get=get: get(r)["median"])
        verdict = "met" if get(worst)["median"] <= 1.05 else "NOT met"
        assert f"{clock}: {verdict} (highest {get(worst)['median']:.2f} at k = {worst['video_steps']})" in goals[1]
    worst = min(cached, key=lambda r: r["peak_fraction"]["median"])
    verdict = "met" if worst["peak_fraction"]["median"] >= 0.30 else "NOT met"
    assert f"wall clock: {verdict} (lowest {100 * worst['peak_fraction']['median']:.1f} % at k = " in peak_line
    assert f"wall clock: lowest {100 * worst['peak_fraction']['median']:.1f} % at k = " in goals[2]


def test_a_loaded_machine_is_flagged_and_version_1_records_still_render():
    from drive.report.latency import latency_markdown

    row = {"schedule": "async", "video_steps": 0, "cache": True, "p50_ms": 10.0, "min_ms": 9.0}
    old = {
        "config": "tiny",
        "variant": "brainwam",
        "device_name": "CPU",
        "dtype": "float32",
        "threads": 1,
        "batch_size": 1,
        "action_steps": 3,
        "warmup": 2,
        "repeats": 10,
        "load_avg_1min": 3.5,
        "rows": [row, dict(row, cache=False, p50_ms=20.0)],
    }
    md = latency_markdown(old, None)
    assert "2 warm-up + 10 timed runs" in md and "Against the hardware" not in md
    assert table_lines(old, None)[0]["speedup"] == 2.0  # unpaired: the ratio of the p50s
    hot = dict(old, cores=2, load_overloaded=True)
    assert "load average 3.50 on 2 cores — WARNING: load above the core count" in latency_markdown(hot, None)


def test_bad_settings_are_refused(eval_data, tmp_path):
    inputs = {"model": artifact("model", "checkpoint", eval_data.model)}
    for params, msg in (
        ({"video_steps": [5]}, "video_steps: 5"),
        ({"repeats": 0}, "repeats: must be >= 1"),
        ({"threads": -1}, "threads: must be >= 0"),
        ({"joint_steps": 0}, "joint_steps: must be >= 1"),
    ):
        with pytest.raises(UserError, match=msg):
            bl.main(make_ctx(bl.PROGRAM, params, inputs, tmp_path / "x"))


def test_percentile_interpolates():
    assert latency.percentile([4.0, 1.0, 3.0, 2.0], 50) == 2.5
    assert latency.percentile([1.0, 2.0, 3.0, 4.0, 5.0], 90) == pytest.approx(4.6)
    assert latency.percentile([7.0], 90) == 7.0


def test_the_script_times_a_random_weight_model_and_writes_the_stage_outputs(eval_report, tmp_path, capsys):
    import torch

    report_dir, _ = eval_report
    args = ["--config", "tiny", "--video-steps", "0", "--joint-steps", "1", "--warmup", "0", "--repeats", "1"]
    threads = torch.get_num_threads()
    try:
        rc = script.main([*args, "--threads", "1", "--report", str(report_dir), "--out", str(tmp_path)])
    finally:
        torch.set_num_threads(threads)  # the script sets it for its whole process
    out, err = capsys.readouterr()
    assert rc == 0 and err.strip() == f"written: {tmp_path}"
    assert out.strip() == (tmp_path / "latency.md").read_text().strip() and "| async | 0 |" in out
    data = json.loads((tmp_path / "latency.json").read_text())
    assert [(r["schedule"], r["video_steps"], r["cache"]) for r in data["rows"]] == [
        ("async", 0, True),
        ("async", 0, False),
        ("joint", 1, True),
        ("joint", 1, False),
    ]
    assert (tmp_path / "latency_vs_score.png").read_bytes()[:4] == b"\x89PNG"
    assert script.main([*args, "--report", str(tmp_path / "none")]) == 2
    assert "no such report" in capsys.readouterr().err
