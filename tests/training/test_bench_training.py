"""ops/bench/bench_training.py runs end to end at the smallest sizes and reports every
ratio paired, with its goal (no timed assertion: the figures themselves are not checked)."""

from __future__ import annotations

import json

import torch

from ops.bench import bench_training


def test_bench_reports_paired_ratios_flops_and_goals(cache_dir, capsys):
    threads = torch.get_num_threads()
    args = ["--configs", "tiny", "--batch", "4", "--pairs", "2", "--warmup", "0", "--cache", str(cache_dir)]
    args += ["--overhead-steps", "1,2", "--stage-steps", "1"]
    try:
        assert bench_training.main([*args, "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert bench_training.main(args) == 0
        text = capsys.readouterr().out
    finally:
        torch.set_num_threads(threads)

    [s] = out["stage3"]
    assert s["pairs"] == 2 and {len(v) for v in s["times_ms"].values()} == {2}
    assert set(s["variants"]) == {"frozen", "full", "forward floor", "peak/matmul"}
    frozen, full, floor = s["variants"]["frozen"], s["variants"]["full"], s["variants"]["forward floor"]
    assert 0 < frozen["trainable"] < full["trainable"]
    # full fine-tuning computes the weight gradients the frozen step skips; the floor is
    # the forward alone, which the frozen step runs before its backward
    assert 0 < floor["flops"] < frozen["flops"] < full["flops"]
    assert s["variants"]["peak/matmul"]["flops"] == 2 * 1024**3
    for clock in ("wall", "cpu"):
        assert s["frozen_over_full"][clock]["n"] == 2
        assert s["floor_over_full"][clock]["n"] == s["frozen_over_floor"][clock]["n"] == 2
        assert frozen["peak_fraction"][clock]["n"] == 2
    assert s["goals"] == {"frozen_over_full_max": 0.5, "peak_fraction_min": None}  # the peak goal is small's

    o = out["overhead"]
    assert o["steps"] == [1, 2] and o["goal_per_step_max"] == 1.05
    assert set(o["wall"]["medians_s"]) == {"trainer/1", "trainer/2", "bare/1", "bare/2"}
    assert o["cpu"]["whole_run_ratio"]["n"] == 2
    assert set(out["stages"]) == {"train_wam", "train_vla", "train_coord"}

    assert "frozen / full, paired (wall clock):" in text and "goal <= 0.50" in text
    assert "forward floor / full (CPU time):" in text
    assert "trainer / bare, per step, paired (CPU time):" in text and "goal <= 1.05" in text
    assert "load average" in text


def overhead_report(times: dict[str, list[float]]) -> tuple[dict, str]:
    """The overhead figures of paired runs of 1 and 2 steps with these times, and the report."""
    from base.timing import LoadNote, PairedResult

    load = LoadNote(1.0, 2)
    wall = bench_training.overhead_figures(PairedResult(times, 0, "interleaved", load, load), 1, 2)
    o = {"config": "tiny", "stage": "train_coord (frozen)", "batch": 4, "steps": [1, 2], "pairs": 2}
    o |= {"load_text": "load", "wall": wall, "cpu": wall, "goal_per_step_max": 1.05}
    out = {"torch": "x", "threads": 1, "batch": 4, "pairs": 2, "warmup": 0, "cpu": "", "overhead": o}
    return wall, bench_training.report(out)


def test_overhead_ratio_uses_only_the_pairs_that_resolved_a_step():
    # Pair 0: the extra step cost the bare loop 0.1 s and the trainer 0.2 s.  Pair 1: the
    # longer bare run was faster (noise), so it resolves no step and is left out.
    wall, text = overhead_report(
        {"trainer/1": [1.0, 1.0], "trainer/2": [1.2, 1.3], "bare/1": [0.9, 0.9], "bare/2": [1.0, 0.8]}
    )
    assert wall["per_step_pairs_resolved"] == 1
    assert wall["per_step_ratio"]["n"] == 1 and abs(wall["per_step_ratio"]["median"] - 2.0) < 1e-9
    assert "per step, paired (wall clock): 2.000 (IQR 2.000-2.000, 2.000-2.000) over 1 of 2 pairs" in text


def test_overhead_without_a_resolved_pair_is_reported_unmeasured_not_a_crash():
    wall, text = overhead_report(
        {"trainer/1": [1.0, 1.0], "trainer/2": [1.2, 1.3], "bare/1": [0.9, 0.9], "bare/2": [0.9, 0.8]}
    )
    assert wall["per_step_ratio"] is None and wall["per_step_pairs_resolved"] == 0
    assert "per step, paired (wall clock): unmeasured: no pair timed the extra step above the noise" in text
